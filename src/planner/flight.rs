//! Where a ray from a position on the map first crosses the mapped path: what a vehicle
//! flying a shortcut with a constant heading experiences (the line model: relocalization
//! happens where the flown line meets a mapped segment), and where it first relocalizes with
//! a footprint corridor of radius w ([`first_reloc`]).
//!
//! # The corridor crossing (w > 0)
//! The camera sees the ground within w of the vehicle. The *corridor* of a segment is the set
//! of points within w of it (a stadium: convex). A shortcut from `s` relocalizes at the first
//! point `s + t u`, `t > 0`, where either
//! 1. the ray crosses a mapped segment, exactly as in the line model ([`first_crossing`]:
//!    the start's own segment and segments through `s` are ignored), or
//! 2. the ray *enters* the corridor of a segment whose corridor does not contain `s`.
//!
//! A segment within w of the start is the neighbourhood the vehicle leaves from: it sees it
//! already, so coming nearer is no new sighting. Its corridor is convex and contains `s`, so
//! a straight ray never re-enters it after leaving: for such a segment only rule 1 (flying
//! over it) relocalizes. The relocalization point is `r = s + t u`. From there the vehicle
//! flies localized to the closest point `m` of the segment that relocalized it (`|r - m|` =
//! w for a corridor entry, 0 for a crossing) and plans again from `m`; [`Crossing::dist_m`]
//! counts both pieces. Rule 1 alone is the line model; rule 2 can only end a leg earlier, so
//! every shortcut safe in the line model is safe with any w. With w = 0, rule 2 adds nothing
//! and [`first_reloc`] *is* [`first_crossing`] (same code path, bit-identical results).

use super::geom::{EnuM, UnitDir, orient, project_on_segment};
use super::path::{MappedPath, PathPos};

/// The first point where a flown ray meets the mapped path (or, with a footprint corridor,
/// where it relocalizes and the map point it then flies to).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Crossing {
    /// The point, on the segment it names: where the next step is planned.
    pub at: PathPos,
    /// Distance flown from the ray's origin to `at`, metres: along the ray to the
    /// relocalization point, plus `snap_m`.
    pub dist_m: f64,
    /// Where the vehicle relocalized (equal to `at.pos` in the line model).
    pub seen_at: EnuM,
    /// Localized flight from `seen_at` to `at.pos`, metres (0 in the line model).
    pub snap_m: f64,
}

/// The first crossing of the ray from `from.pos` along `dir` with a mapped segment, ignoring
/// the segment `from` lies on (a ray from a point of a line meets it only there) and segments
/// through the origin up to rounding ([`MappedPath::snap_eps_m`]; the planner does not use
/// them as barriers either). Intersections are decided with exact orientation predicates; a
/// crossing within rounding of a vertex ahead is snapped to it.
/// A segment collinear with the ray counts at its near end, or at its far end when the ray
/// starts on it (the vehicle flies along it, localized, and leaves it there).
pub fn first_crossing(map: &MappedPath, from: &PathPos, dir: UnitDir) -> Option<Crossing> {
    first_crossing_where(map, from, dir, |_| true)
}

/// [`first_crossing`] counting only the segments `counts` accepts (by index).
pub fn first_crossing_where(
    map: &MappedPath,
    from: &PathPos,
    dir: UnitDir,
    counts: impl Fn(usize) -> bool,
) -> Option<Crossing> {
    let s = from.pos;
    let pts = map.points();
    let far = s + dir.scaled(map.far_m(s));
    let eps = map.snap_eps_m();
    let along = |x: EnuM| (x - s).x * dir.x + (x - s).y * dir.y;
    let mut best: Option<Crossing> = None;
    let consider = |x: EnuM, seg: usize, best: &mut Option<Crossing>| {
        let d = along(x);
        if d > 0.0 && best.is_none_or(|b| d < b.dist_m) {
            *best = Some(Crossing {
                at: PathPos { pos: x, seg },
                dist_m: d,
                seen_at: x,
                snap_m: 0.0,
            });
        }
    };
    let mut o_prev = orient(s, far, pts[0]);
    for (j, w) in pts.windows(2).enumerate() {
        let (p, q) = (w[0], w[1]);
        let o1 = o_prev;
        let o2 = orient(s, far, q);
        o_prev = o2;
        if j == from.seg || (o1 > 0.0 && o2 > 0.0) || (o1 < 0.0 && o2 < 0.0) || !counts(j) {
            continue;
        }
        if o1 == 0.0 && o2 == 0.0 {
            let (dp, dq) = (along(p), along(q));
            let (near, far_end) = if dp <= dq { (p, q) } else { (q, p) };
            if along(near) > 0.0 {
                consider(near, j, &mut best);
            } else {
                consider(far_end, j, &mut best);
            }
            continue;
        }
        // A crossing lies between the segment's ends along the ray (up to rounding, far
        // inside `slack`): a segment wholly behind the origin, or wholly beyond the best
        // crossing so far, cannot give the answer. (Pure speed: the exact tests below would
        // reject it too.)
        let (ap, aq) = (along(p), along(q));
        let slack = 1e-9 * (ap.abs() + aq.abs()) + eps;
        if ap.max(aq) < -slack || best.is_some_and(|b| ap.min(aq) > b.dist_m + slack) {
            continue;
        }
        let o3 = orient(p, q, s);
        if o3 == 0.0 {
            continue; // the segment's line passes through the origin: contact there
        }
        let o4 = orient(p, q, far);
        if (o3 > 0.0 && o4 > 0.0) || (o3 < 0.0 && o4 < 0.0) {
            continue; // the line is met behind the origin
        }
        if within(project_on_segment(s, p, q).0, s, eps) {
            continue; // the segment passes through the origin up to rounding: contact there
        }
        let x = if o1 == 0.0 {
            p
        } else if o2 == 0.0 {
            q
        } else {
            let t = o1 / (o1 - o2);
            let x = p + (q - p) * t;
            if within(x, p, eps) && along(p) > 0.0 {
                p
            } else if within(x, q, eps) && along(q) > 0.0 {
                q
            } else {
                x
            }
        };
        consider(x, j, &mut best);
    }
    best
}

/// `a.dist(b) <= eps`, exactly, without the square root when a coordinate alone decides it
/// (the distance is never below the larger coordinate difference, also in floating point).
#[inline]
fn within(a: EnuM, b: EnuM, eps: f64) -> bool {
    let d = a - b;
    d.x.abs() <= eps && d.y.abs() <= eps && d.norm() <= eps
}

/// Is segment `k` within `w` of `s` (its corridor contains `s`)? The one predicate the
/// flight model and the planner's corridor check share.
#[inline]
pub fn near_start(map: &MappedPath, s: EnuM, k: usize, w: f64) -> bool {
    let pts = map.points();
    within(project_on_segment(s, pts[k], pts[k + 1]).0, s, w)
}

/// Where a shortcut from `from` along `dir` relocalizes with a footprint of radius
/// `reloc_radius_m` (w, >= 0): see the module docs for the definition. `None` if it never
/// does. With w = 0 this is [`first_crossing`].
pub fn first_reloc(
    map: &MappedPath,
    from: &PathPos,
    dir: UnitDir,
    reloc_radius_m: f64,
) -> Option<Crossing> {
    if reloc_radius_m <= 0.0 {
        return first_crossing(map, from, dir);
    }
    first_reloc_where(map, from, from.pos, dir, reloc_radius_m, |_| true)
}

/// [`first_reloc`] for a piece of a leg: the ray starts at `from` (possibly off the map,
/// `seg: usize::MAX`), the leg at `leg_start` (which decides the neighbourhood left from);
/// only segments `counts` accepts relocalize.
pub fn first_reloc_where(
    map: &MappedPath,
    from: &PathPos,
    leg_start: EnuM,
    dir: UnitDir,
    reloc_radius_m: f64,
    counts: impl Fn(usize) -> bool,
) -> Option<Crossing> {
    let line = first_crossing_where(map, from, dir, &counts);
    let w = reloc_radius_m;
    if w <= 0.0 {
        return line;
    }
    let pts = map.points();
    let s = from.pos;
    let mut best: Option<(f64, usize)> = None;
    for k in 0..map.segment_count() {
        if !counts(k) || near_start(map, leg_start, k, w) {
            continue;
        }
        let bound = best.map_or(line.map_or(f64::INFINITY, |c| c.dist_m), |b| b.0);
        if let Some(t) = stadium_entry(pts[k] - s, pts[k + 1] - s, dir, w, bound)
            && t < bound
        {
            best = Some((t, k));
        }
    }
    let Some((t, k)) = best else {
        return line;
    };
    let r = s + dir.scaled(t);
    let (m, _) = project_on_segment(r, pts[k], pts[k + 1]);
    let snap_m = r.dist(m);
    Some(Crossing {
        at: PathPos { pos: m, seg: k },
        dist_m: t + snap_m,
        seen_at: r,
        snap_m,
    })
}

/// Distance along the unit ray from the origin to where it enters the set of points within
/// `w` of the segment `p..q` (coordinates relative to the ray's origin), if below `bound`.
/// 0 if the origin is inside already.
fn stadium_entry(p: EnuM, q: EnuM, u: UnitDir, w: f64, bound: f64) -> Option<f64> {
    // Quick reject: the stadium lies beyond the bound or entirely behind the origin.
    let (pu, qu) = (p.x * u.x + p.y * u.y, q.x * u.x + q.y * u.y);
    if pu.max(qu) < -w || pu.min(qu) - w > bound {
        return None;
    }
    let mut best: Option<f64> = None;
    let mut take = |t: f64| {
        if best.is_none_or(|b| t < b) {
            best = Some(t);
        }
    };
    for c in [p, q] {
        if let Some(t) = disc_entry(c, u, w) {
            take(t);
        }
    }
    let e = q - p;
    let len = e.norm();
    if len > 0.0 {
        let ex = EnuM::new(e.x / len, e.y / len);
        let n = EnuM::new(-ex.y, ex.x);
        // Origin in the segment's frame: along `a0`, across `b0`.
        let a0 = -p.dot(ex);
        let b0 = -p.dot(n);
        let ua = u.x * ex.x + u.y * ex.y;
        let ub = u.x * n.x + u.y * n.y;
        if b0.abs() <= w && (0.0..=len).contains(&a0) {
            return Some(0.0);
        }
        if b0.abs() > w && ub != 0.0 {
            // Through the long side nearer the origin.
            let side = w.copysign(b0);
            let t = (side - b0) / ub;
            let a = a0 + ua * t;
            if t > 0.0 && (0.0..=len).contains(&a) {
                take(t);
            }
        }
    }
    best
}

/// Distance along the unit ray from the origin to where it enters the disc of radius `w`
/// around `c` (relative to the origin); 0 if inside.
fn disc_entry(c: EnuM, u: UnitDir, w: f64) -> Option<f64> {
    let b = c.x * u.x + c.y * u.y;
    let c2 = c.norm2() - w * w;
    if c2 <= 0.0 {
        return Some(0.0);
    }
    if b <= 0.0 {
        return None;
    }
    let disc = b * b - c2;
    if disc < 0.0 {
        return None;
    }
    // The smaller root, in the form without cancellation.
    Some(c2 / (b + disc.sqrt()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(x: f64, y: f64) -> EnuM {
        EnuM::new(x, y)
    }

    #[test]
    fn finds_the_nearest_crossing_and_skips_the_own_segment() {
        let map = MappedPath::new(vec![
            p(0., 0.),
            p(-5., 5.),
            p(5., 5.),
            p(5., 10.),
            p(-5., 10.),
            p(-5., 20.),
            p(0., 20.),
        ])
        .unwrap();
        let from = map.end();
        let c = first_crossing(&map, &from, UnitDir { x: 0.0, y: -1.0 }).unwrap();
        assert_eq!(c.at.seg, 3);
        assert_eq!(c.at.pos, p(0., 10.));
        assert!((c.dist_m - 10.0).abs() < 1e-12);
    }

    #[test]
    fn a_ray_through_a_vertex_meets_it() {
        let map = MappedPath::new(vec![p(0., 0.), p(1., 1.), p(2., 0.), p(1., -5.)]).unwrap();
        let from = map.end();
        let c = first_crossing(&map, &from, (p(1., 1.) - p(1., -5.)).direction().unwrap()).unwrap();
        assert_eq!(c.at.pos, p(1., 1.));
    }

    #[test]
    fn a_ray_into_empty_space_meets_nothing() {
        let map = MappedPath::new(vec![p(0., 0.), p(1., 0.), p(1., 1.)]).unwrap();
        assert_eq!(
            first_crossing(&map, &map.end(), UnitDir { x: 0.0, y: 1.0 }),
            None
        );
    }
}
