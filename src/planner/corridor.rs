//! The safety check of a drift area closed by the footprint corridor.
//!
//! With a relocalization radius w > 0 ([`super::Footprint`]), a shortcut from `s` relocalizes
//! where its ray crosses a mapped segment (the line model) or enters the corridor (points
//! within w) of a segment not within w of `s` ([`super::flight::first_reloc`]). The corridor
//! of a segment not within w of `s` is a convex stadium that does not contain `s`: the
//! headings whose ray enters it form one angular interval, between the two tangents from `s`.
//! The headings whose ray crosses a segment (not through `s`) form the interval the segment
//! subtends. A drift area is closed when the union of these intervals covers it: then every
//! heading in it relocalizes, at a finite distance (within w of the map's bounding box).
//!
//! Margins, so that the flown rays at exactly +-alpha relocalize whatever the rounding: the
//! drift area checked is the planning half-angle ([`super::DriftBound::planning_half_angle_rad`]);
//! stadium intervals are computed for a radius `w (1 - 1e-9) - 1e3 snap_eps` (the flight model
//! uses w), and crossing intervals are narrowed by 1e-9 rad at each end. Angles are floats
//! (accurate to ~1e-15 rad for the exact differences `p - s`), far inside those margins.
//!
//! This is a sufficient condition, not the line model's exact predicate: pieces of path that
//! close a drift area exactly at a vertex on a boundary ray are left to [`super::cone`], which
//! the planner asks first.

use super::flight::near_start;
use super::geom::{EnuM, UnitDir, orient, project_on_segment, wrap_pi};
use super::path::{MappedPath, PathPos};
use std::f64::consts::TAU;

/// Narrowing of each crossing interval, radians.
const CROSSING_GUARD_RAD: f64 = 1e-9;

/// Does every heading within `half_rad` of `axis`, flown from `from`, relocalize with a
/// footprint of radius `reloc_radius_m` (see the module docs)? `half_rad` < pi/2.
pub fn closes(
    map: &MappedPath,
    from: &PathPos,
    axis: UnitDir,
    half_rad: f64,
    reloc_radius_m: f64,
) -> bool {
    let w = reloc_radius_m;
    let eps = map.snap_eps_m();
    let w_in = w * (1.0 - 1e-9) - 1e3 * eps;
    if w_in.is_nan() || w_in <= 0.0 {
        return false;
    }
    let s = from.pos;
    let pts = map.points();
    let mut spans: Vec<(f64, f64)> = Vec::new();
    let mut add = |lo: f64, hi: f64| {
        for k in [0.0, TAU, -TAU] {
            let (a, b) = ((lo + k).max(-half_rad), (hi + k).min(half_rad));
            if a <= b {
                spans.push((a, b));
            }
        }
    };
    for k in 0..map.segment_count() {
        if k == from.seg {
            continue;
        }
        let (p, q) = (pts[k], pts[k + 1]);
        let (dp, dq) = (p - s, q - s);
        let tp = axis.angle_to(dp);
        let tq = tp + wrap_pi(axis.angle_to(dq) - tp);
        if near_start(map, s, k, w) {
            // Only a crossing relocalizes on it (rule 1), as in `first_crossing`, which
            // ignores segments through the origin up to rounding.
            if p == q || orient(p, q, s) == 0.0 || project_on_segment(s, p, q).0.dist(s) <= eps {
                continue;
            }
            let (lo, hi) = (tp.min(tq), tp.max(tq));
            if hi - lo > 2.0 * CROSSING_GUARD_RAD {
                add(lo + CROSSING_GUARD_RAD, hi - CROSSING_GUARD_RAD);
            }
        } else {
            // Entering its corridor (rule 2): both ends are farther than w from `s`.
            let bp = (w_in / dp.norm()).min(1.0).asin();
            let bq = (w_in / dq.norm()).min(1.0).asin();
            add((tp - bp).min(tq - bq), (tp + bp).max(tq + bq));
        }
    }
    covered(&mut spans, half_rad)
}

/// Do the closed intervals cover [-half, half]?
fn covered(spans: &mut [(f64, f64)], half: f64) -> bool {
    spans.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut reach = -half;
    for &(lo, hi) in spans.iter() {
        if lo > reach {
            return false;
        }
        reach = reach.max(hi);
        if reach >= half {
            return true;
        }
    }
    false
}

/// Distance from `p` to the mapped path, metres (for tests and diagnostics).
pub fn dist_to_map_m(map: &MappedPath, p: EnuM) -> f64 {
    let pts = map.points();
    if pts.len() == 1 {
        return p.dist(pts[0]);
    }
    pts.windows(2)
        .map(|w| project_on_segment(p, w[0], w[1]).0.dist(p))
        .fold(f64::INFINITY, f64::min)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planner::flight::first_reloc;

    fn p(x: f64, y: f64) -> EnuM {
        EnuM::new(x, y)
    }

    #[test]
    fn a_goal_edge_beside_the_line_home_closes_the_corridor_but_not_the_line() {
        // Start 100 m east of the goal; the goal's edge runs north from it: the line model
        // has nothing across the way home, the 5 m corridor of the goal's edge catches every
        // heading within 2.86 degrees (5 m of lateral drift at 100 m).
        let map = MappedPath::new(vec![p(0., 0.), p(0., 50.), p(100., 50.), p(100., 0.)]).unwrap();
        let start = map.end();
        let west = UnitDir { x: -1.0, y: 0.0 };
        let half = 0.05f64.atan() * (1.0 + 1e-9);
        assert!(!closes(&map, &start, west, half, 0.0));
        assert!(!closes(&map, &start, west, half, 4.0));
        assert!(closes(&map, &start, west, half, 5.1));
        for k in -8..=8 {
            let e = 0.05f64.atan() * k as f64 / 8.0;
            let c = first_reloc(&map, &start, west.rotated(e), 5.1).expect("relocalizes");
            // Relocalized 5.1 m east of the goal's edge, then flown to it, near the goal.
            assert!(c.at.seg == 0 && (c.snap_m - 5.1).abs() < 1e-9, "{c:?}");
            assert!(c.at.pos.dist(map.goal()) <= 5.0, "{c:?}");
        }
    }

    #[test]
    fn gaps_are_not_covered() {
        let mut spans = vec![(-1.0, -0.1), (0.1, 1.0)];
        assert!(!covered(&mut spans, 0.5));
        let mut spans = vec![(0.0, 1.0), (-1.0, 0.0)];
        assert!(covered(&mut spans, 0.5));
    }
}
