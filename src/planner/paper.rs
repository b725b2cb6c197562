//! Section 4 of the seed paper: drift-bounded shortcuts, faithfully.
//!
//! From the start `v_s` the target ray `r` points at the goal; the drift area is the cone
//! between `r_l` and `r_r` (eqs. 1-3). The flowchart (Fig. 3):
//! 1. *Direct connection*: the mapped way home lies inside the drift area: follow it.
//! 2. *Ray-to-ray connection*: a piece of mapped path inside the drift area joins `r_l` to
//!    `r_r` and is valid (all its vertices closer to the goal than the start, eq. 6, or in
//!    the goal's component of G_t): fly the target ray; the drift decides where the path is
//!    crossed, and the next step starts there.
//! 3. *Rotate ray directions*: otherwise, the first time for this start, collect every angle
//!    that puts `r_l` or `r_r` on a vertex of G, keep those with |angle| <= alpha (the goal
//!    stays in the drift area), sort by |angle|; then, one angle per iteration, rotate the
//!    initial rays by it and try cases 1 and 2 again.

use super::cone::{AngleTable, Cone, ConeFilter, ConeVerdict, Pins, scan};
use super::{
    BarrierInfo, Case, DriftBound, EnuM, Leg, MappedPath, PathPos, PlanError, Step, UnitDir,
};

/// One planning step of the paper's algorithm from `at` (not the goal).
pub fn step(map: &MappedPath, at: &PathPos, drift: DriftBound) -> Result<Step, PlanError> {
    step_capped(map, at, drift, usize::MAX)
}

/// [`step`], trying at most `max_cones` drift areas: when none of them is a direct or a
/// ray-to-ray connection, the answer is the mapped way home (case `fallback`, safe). The
/// rotation list holds up to two entries per keyframe near the line home, so on a map with
/// thousands of keyframes in that direction (a survey seen from its far end) the full list
/// costs keyframes x keyframes; [`super::costed`] takes the paper's leg as one candidate among
/// many and caps it.
pub(crate) fn step_capped(
    map: &MappedPath,
    at: &PathPos,
    drift: DriftBound,
    max_cones: usize,
) -> Result<Step, PlanError> {
    let s = at.pos;
    let Some(axis0) = (map.goal() - s).direction() else {
        return Ok(Step {
            leg: Leg::Arrived,
            case: Case::Arrived,
            rotation_rad: 0.0,
            cones_tried: 0,
            barrier: None,
            then: None,
            origin: None,
        });
    };
    let far_m = map.far_m(s);
    let half_rad = drift.planning_half_angle_rad();
    let mut cones_tried = 0;
    let mut try_cone = |beta_rad: f64, pins: Pins, filter: Option<&ConeFilter>| -> Option<Step> {
        let axis = axis0.rotated(beta_rad);
        let cone = Cone::new(s, axis, half_rad, far_m, map.snap_eps_m()).with_pins(pins);
        cones_tried += 1;
        let mut barrier = None;
        let (leg, case) = match scan(map, at, &cone, true, filter) {
            ConeVerdict::Direct => (
                Leg::Follow {
                    waypoints: map.way_home(at),
                    end: PathPos {
                        pos: map.goal(),
                        seg: 0,
                    },
                },
                Case::Direct,
            ),
            ConeVerdict::RayToRay(b) => {
                barrier = Some(BarrierInfo {
                    from_t: b.from_t.min(b.to_t),
                    to_t: b.from_t.max(b.to_t),
                    close: b.close,
                    goal_connected: b.goal_connected,
                });
                (Leg::Shortcut { direction: axis }, Case::RayToRay)
            }
            ConeVerdict::Nothing => return None,
        };
        Some(Step {
            leg,
            case,
            rotation_rad: beta_rad,
            cones_tried,
            barrier,
            then: None,
            origin: None,
        })
    };
    if let Some(step) = try_cone(0.0, Pins::default(), None) {
        return Ok(step);
    }
    // Case 3. The vertex angles serve both the rotation list and the cones' filter.
    let table = AngleTable::new(map.points(), s, axis0, map.snap_eps_m());
    for rot in rotations(map.points(), &table.phi, s, axis0, half_rad)
        .into_iter()
        .take(max_cones.saturating_sub(1))
    {
        let filter = ConeFilter::new(&table, rot.beta_rad, half_rad);
        if let Some(step) = try_cone(rot.beta_rad, rot.pins, Some(&filter)) {
            return Ok(step);
        }
    }
    // The paper's proof (Lemma 2) says this is unreachable; in degenerate geometry (mapped
    // edges overlapping at the start, a map that folds back on itself) it is not. Following
    // the mapped way home is always safe: do that, and say so.
    Ok(Step {
        leg: Leg::Follow {
            waypoints: map.way_home(at),
            end: PathPos {
                pos: map.goal(),
                seg: 0,
            },
        },
        case: Case::Fallback,
        rotation_rad: 0.0,
        cones_tried,
        barrier: None,
        then: None,
        origin: None,
    })
}

/// One entry of case 3's list.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Rotation {
    /// Rotation of the initial rays, radians, counter-clockwise positive.
    pub beta_rad: f64,
    /// The vertices it puts on the boundary rays.
    pub pins: Pins,
}

/// Case 3's list: every rotation of the initial rays that puts `r_l` (at `+half_rad`) or `r_r`
/// (at `-half_rad`) on a vertex, with |angle| <= `half_rad` (so the goal stays in the drift
/// area), sorted by |angle| (ties: clockwise first). Rotations by the same angle are merged.
///
/// `half_rad` is the planning half-angle ([`DriftBound::planning_half_angle_rad`]), slightly
/// wider than alpha: a ray of the planning cone put on a vertex leaves the flown extremes
/// (+-alpha) a small margin inside it.
pub(crate) fn rotations(
    pts: &[EnuM],
    phi: &[f64],
    s: EnuM,
    axis0: UnitDir,
    half_rad: f64,
) -> Vec<Rotation> {
    let mut out: Vec<Rotation> = Vec::new();
    for (&v, &phi) in pts.iter().zip(phi) {
        if v == s {
            continue;
        }
        // The goal's own angle is 0 up to rounding; the tolerance keeps both of its rotations.
        let bound = half_rad * (1.0 + 1e-12);
        let left = phi - half_rad;
        if left.abs() <= bound {
            out.push(Rotation {
                beta_rad: left,
                pins: Pins {
                    angle_ref: Some(axis0),
                    left: Some(phi),
                    right: None,
                },
            });
        }
        let right = phi + half_rad;
        if right.abs() <= bound {
            out.push(Rotation {
                beta_rad: right,
                pins: Pins {
                    angle_ref: Some(axis0),
                    left: None,
                    right: Some(phi),
                },
            });
        }
    }
    out.sort_by(|a, b| {
        a.beta_rad
            .abs()
            .total_cmp(&b.beta_rad.abs())
            .then(a.beta_rad.total_cmp(&b.beta_rad))
    });
    out.dedup_by(|later, kept| {
        if later.beta_rad != kept.beta_rad {
            return false;
        }
        kept.pins.left = kept.pins.left.or(later.pins.left);
        kept.pins.right = kept.pins.right.or(later.pins.right);
        true
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planner::Strategy;

    fn p(x: f64, y: f64) -> EnuM {
        EnuM::new(x, y)
    }

    fn drift5() -> DriftBound {
        DriftBound::from_ratio(0.05).unwrap()
    }

    #[test]
    fn on_the_first_edge_the_way_home_is_direct() {
        let map = MappedPath::new(vec![p(0., 0.), p(10., 0.)]).unwrap();
        let s = Strategy::Paper.step(&map, &map.end(), drift5()).unwrap();
        assert_eq!(s.case, Case::Direct);
        assert_eq!(
            s.leg,
            Leg::Follow {
                waypoints: vec![p(0., 0.)],
                end: PathPos {
                    pos: p(0., 0.),
                    seg: 0
                }
            }
        );
    }

    #[test]
    fn fig4b_a_crossing_edge_near_the_goal_gives_a_shortcut_at_the_goal() {
        // Start 100 m north of the goal; the path passes west-east 10 m north of the goal.
        let map = MappedPath::new(vec![
            p(0., 0.),
            p(-50., 0.),
            p(-50., 10.),
            p(50., 10.),
            p(50., 100.),
            p(0., 100.),
        ])
        .unwrap();
        let s = Strategy::Paper.step(&map, &map.end(), drift5()).unwrap();
        assert_eq!(s.case, Case::RayToRay);
        assert_eq!(s.rotation_rad, 0.0);
        match s.leg {
            Leg::Shortcut { direction } => {
                assert!(direction.x.abs() < 1e-12 && (direction.y + 1.0).abs() < 1e-12)
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn fig4c_an_open_drift_area_is_rotated() {
        // The path leaves the goal eastwards and comes back to the start from the east: nothing
        // closes the drift area around the direct line, so the rays are rotated until one lies
        // on a vertex of the path.
        let map = MappedPath::new(vec![p(0., 0.), p(30., 0.), p(30., 100.), p(0., 100.)]).unwrap();
        let s = Strategy::Paper.step(&map, &map.end(), drift5()).unwrap();
        assert!(s.cones_tried > 1, "{s:?}");
        assert_ne!(s.rotation_rad, 0.0);
        assert!(s.rotation_rad.abs() <= drift5().planning_half_angle_rad());
    }

    #[test]
    fn rotation_angles_are_bounded_sorted_and_include_the_goal_extremes() {
        let pts = [p(0., 0.), p(1., 50.), p(-3., 60.), p(0., 100.)];
        let a = 0.05f64.atan();
        let axis0 = UnitDir { x: 0.0, y: -1.0 };
        let phi: Vec<f64> = pts
            .iter()
            .map(|&v| axis0.angle_to(v - p(0., 100.)))
            .collect();
        let angles: Vec<f64> = rotations(&pts, &phi, p(0., 100.), axis0, a)
            .iter()
            .map(|r| r.beta_rad)
            .collect();
        assert!(angles.iter().all(|b| b.abs() <= a));
        assert!(angles.windows(2).all(|w| w[0].abs() <= w[1].abs()));
        assert!(angles.contains(&a) && angles.contains(&-a));
    }
}
