//! Where a ray from a position on the map first crosses the mapped path: what a vehicle
//! flying a shortcut with a constant heading experiences (the line model: relocalization
//! happens where the flown line meets a mapped segment).

use super::geom::{EnuM, UnitDir, orient, project_on_segment};
use super::path::{MappedPath, PathPos};

/// The first point where a flown ray meets the mapped path.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Crossing {
    /// The point, on the segment it names.
    pub at: PathPos,
    /// Distance flown from the ray's origin, metres.
    pub dist_m: f64,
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
        let o3 = orient(p, q, s);
        if o3 == 0.0 || project_on_segment(s, p, q).0.dist(s) <= eps {
            continue; // the segment passes through the origin (up to rounding): contact there
        }
        let o4 = orient(p, q, far);
        if (o3 > 0.0 && o4 > 0.0) || (o3 < 0.0 && o4 < 0.0) {
            continue; // the line is met behind the origin
        }
        let x = if o1 == 0.0 {
            p
        } else if o2 == 0.0 {
            q
        } else {
            let t = o1 / (o1 - o2);
            let x = p + (q - p) * t;
            if x.dist(p) <= eps && along(p) > 0.0 {
                p
            } else if x.dist(q) <= eps && along(q) > 0.0 {
                q
            } else {
                x
            }
        };
        consider(x, j, &mut best);
    }
    best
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
