//! The drift area and the paper's temporary graph G_t, evaluated with exact predicates.
//!
//! A [`Cone`] is the drift area of eqs. 1-3: apex at the start `v_s`, axis along the target
//! ray `r`, bounded by the left ray `r_l` (axis rotated by `+alpha`) and the right ray `r_r`
//! (`-alpha`). Each boundary ray is represented by the apex and one far point; every
//! in/out/on decision is the exact sign of an orientation against those two lines, so the
//! decisions are mutually consistent even where rounding would make naive tests disagree.
//!
//! [`scan`] walks the mapped path once from the goal outward and answers the two questions
//! of the paper's flowchart for this cone, without building G_t explicitly:
//! * *direct connection*: does the mapped way home from the start stay inside the cone?
//! * *ray-to-ray connection*: is there a piece of the path inside the cone that joins a point
//!   on `r_l` to a point on `r_r`, and is it valid (close to the goal by eq. 6, or in the
//!   component of G_t that holds the goal)?
//!
//! G_t's vertices are the path's vertices inside the (closed) cone plus the points where the
//! path meets a boundary ray; its edges are the pieces of path between them that lie inside.
//! One deliberate difference from the paper's wording, for safety in degenerate geometry:
//! the apex itself is not part of any connecting piece. A piece of path that passes exactly
//! through the start point does not guarantee that a drifted ray crosses it anywhere but at
//! the start, so such pieces are split there.

use super::geom::{EnuM, UnitDir, orient, project_on_segment, wrap_pi};
use super::path::{MappedPath, PathPos};

/// Where a point lies against the closed cone.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Class {
    /// Outside the closed cone.
    Out,
    /// Strictly inside.
    In,
    /// On the left boundary ray, ahead of the apex.
    Left,
    /// On the right boundary ray, ahead of the apex.
    Right,
    /// The apex (the start point) itself.
    Apex,
}

impl Class {
    fn on_boundary(self) -> bool {
        matches!(self, Class::Left | Class::Right | Class::Apex)
    }
}

/// A drift area (see the module docs).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Cone {
    /// The start `v_s`.
    pub apex: EnuM,
    /// A far point on the left boundary ray `r_l`.
    pub left_far: EnuM,
    /// A far point on the right boundary ray `r_r`.
    pub right_far: EnuM,
    /// Vertices the rotate case put on a boundary ray: the direction of the vertex from the
    /// apex, as an angle from `angle_ref` (bit-exact, as computed by the rotation list), for
    /// the left and the right ray. Such a vertex is *on* that ray, whatever the last bit of
    /// the rotated far point says.
    pub pins: Pins,
    /// Points within this distance of the apex are the apex, metres
    /// ([`MappedPath::snap_eps_m`]). A barrier must keep clear of it: a crossing that close
    /// to the origin is not representable as a point of its own.
    pub apex_eps_m: f64,
}

/// See [`Cone::pins`].
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(crate) struct Pins {
    /// Reference direction of the pin angles (the initial target ray).
    pub angle_ref: Option<UnitDir>,
    /// Angle of the vertices pinned to the left ray, radians.
    pub left: Option<f64>,
    /// Angle of the vertices pinned to the right ray, radians.
    pub right: Option<f64>,
}

impl Cone {
    /// The cone at `apex` around `axis` with half-angle `half_angle_rad` (< pi/2). `far_m`
    /// must exceed the distance from the apex to every point of the map (the crossing tests
    /// rely on it) and should be large against the coordinates ([`MappedPath::far_m`]).
    pub fn new(
        apex: EnuM,
        axis: UnitDir,
        half_angle_rad: f64,
        far_m: f64,
        apex_eps_m: f64,
    ) -> Self {
        let far = far_m.max(f64::MIN_POSITIVE);
        Self {
            apex,
            left_far: apex + axis.rotated(half_angle_rad).scaled(far),
            right_far: apex + axis.rotated(-half_angle_rad).scaled(far),
            pins: Pins::default(),
            apex_eps_m,
        }
    }

    /// Is `v` the apex, up to [`Cone::apex_eps_m`]?
    #[inline]
    fn is_apex(&self, v: EnuM) -> bool {
        let d = v - self.apex;
        let e = self.apex_eps_m;
        v == self.apex || (d.x.abs() <= e && d.y.abs() <= e && d.norm() <= e)
    }

    /// The same cone with vertices pinned to its boundary rays.
    pub fn with_pins(mut self, pins: Pins) -> Self {
        self.pins = pins;
        self
    }

    /// Is `v` (with orientation `o` against the line to `far`) a vertex pinned at `pin`?
    #[inline]
    fn pinned(&self, v: EnuM, o: f64, far: EnuM, pin: Option<f64>) -> bool {
        let (Some(angle), Some(reference)) = (pin, self.pins.angle_ref) else {
            return false;
        };
        // Cheap filter first: only points within a hair of the boundary line can be pinned.
        let d = v - self.apex;
        let f = far - self.apex;
        let scale = (d.x.abs() + d.y.abs()) * (f.x.abs() + f.y.abs());
        o.abs() <= 1e-9 * scale && reference.angle_to(d) == angle
    }

    /// Orientation values of `v` against the left and the right boundary lines.
    #[inline]
    fn orients(&self, v: EnuM) -> (f64, f64) {
        (
            orient(self.apex, self.left_far, v),
            orient(self.apex, self.right_far, v),
        )
    }

    #[inline]
    fn class_of(&self, v: EnuM, ol: f64, or: f64) -> Class {
        // Inside the cone: right of (or on) the left line and left of (or on) the right line.
        // With a half-angle below pi/2 this intersection of half-planes is exactly the cone.
        if self.is_apex(v) {
            Class::Apex
        } else if self.pinned(v, ol, self.left_far, self.pins.left) {
            Class::Left
        } else if self.pinned(v, or, self.right_far, self.pins.right) {
            Class::Right
        } else if ol < 0.0 && or > 0.0 {
            Class::In
        } else if ol == 0.0 && or > 0.0 {
            Class::Left
        } else if or == 0.0 && ol < 0.0 {
            Class::Right
        } else {
            Class::Out
        }
    }

    /// Class of one point.
    pub fn classify(&self, v: EnuM) -> Class {
        let (ol, or) = self.orients(v);
        self.class_of(v, ol, or)
    }

    /// Points where the open segment `p..q` (endpoints excluded) meets the boundary: at most
    /// one on each ray and the apex, with their parameter along the segment. Sorted by it.
    fn interior_events(
        &self,
        p: EnuM,
        q: EnuM,
        (olp, orp): (f64, f64),
        (olq, orq): (f64, f64),
        out: &mut [(f64, Class); 3],
    ) -> usize {
        let mut n = 0;
        if p == q {
            return 0;
        }
        let s = self.apex;
        let crosses_left = (olp < 0.0 && olq > 0.0) || (olp > 0.0 && olq < 0.0);
        let crosses_right = (orp < 0.0 && orq > 0.0) || (orp > 0.0 && orq < 0.0);
        let e = self.apex_eps_m;
        let near_box = s.x >= p.x.min(q.x) - e
            && s.x <= p.x.max(q.x) + e
            && s.y >= p.y.min(q.y) - e
            && s.y <= p.y.max(q.y) + e;
        if !(crosses_left || crosses_right || near_box) || self.is_apex(p) || self.is_apex(q) {
            // Nothing to meet, or a segment from the apex: it meets the boundary lines there.
            return 0;
        }
        if near_box {
            let (closest, t) = project_on_segment(s, p, q);
            if self.is_apex(closest) || (orient(p, q, s) == 0.0 && t > 0.0 && t < 1.0) {
                // The segment passes through the apex (up to rounding): it meets the boundary
                // lines there, and a flown ray cannot use it as a barrier.
                out[0] = (t, Class::Apex);
                return 1;
            }
        }
        let os = orient(p, q, s);
        if os != 0.0 {
            // A strict crossing of a boundary line is on the ray (ahead of the apex) iff the
            // segment's line separates the apex from that line's far point.
            if crosses_left {
                let of = orient(p, q, self.left_far);
                if (os > 0.0) != (of > 0.0) || of == 0.0 {
                    out[n] = (olp / (olp - olq), Class::Left);
                    n += 1;
                }
            }
            if crosses_right {
                let of = orient(p, q, self.right_far);
                if (os > 0.0) != (of > 0.0) || of == 0.0 {
                    out[n] = (orp / (orp - orq), Class::Right);
                    n += 1;
                }
            }
        }
        out[..n].sort_by(|a, b| a.0.total_cmp(&b.0));
        n
    }
}

/// Angles of the map's vertices seen from one start, computed once and shared by all the
/// rotated cones of that start, so that a cone only evaluates exact predicates near its own
/// angular range. Floating-point angles are accurate to ~1e-15 rad; the filter's guard is
/// 1e-7 rad, so it never discards what the exact predicates would keep.
#[derive(Debug, Clone)]
pub(crate) struct AngleTable {
    /// Angle of each vertex from the initial target ray, radians in (-pi, pi].
    pub phi: Vec<f64>,
    /// The vertex is within rounding of the start (its angle means nothing).
    pub near_apex: Vec<bool>,
}

impl AngleTable {
    /// The table for the start `s` with initial target ray `axis0`.
    pub fn new(pts: &[EnuM], s: EnuM, axis0: UnitDir, eps_m: f64) -> Self {
        let mut phi = Vec::with_capacity(pts.len());
        let mut near_apex = Vec::with_capacity(pts.len());
        for &v in pts {
            let d = v - s;
            phi.push(axis0.angle_to(d));
            near_apex.push(d.x.abs() <= 2.0 * eps_m && d.y.abs() <= 2.0 * eps_m);
        }
        Self { phi, near_apex }
    }
}

/// The angular range of one cone against an [`AngleTable`].
#[derive(Debug, Clone, Copy)]
pub(crate) struct ConeFilter<'a> {
    table: &'a AngleTable,
    /// Rotation of the cone's axis from the initial target ray, radians.
    beta_rad: f64,
    /// Half-angle plus guard, radians.
    reach_rad: f64,
}

const FILTER_GUARD_RAD: f64 = 1e-7;

impl<'a> ConeFilter<'a> {
    /// The filter of the cone rotated by `beta_rad` with half-angle `half_rad`.
    pub fn new(table: &'a AngleTable, beta_rad: f64, half_rad: f64) -> Self {
        Self {
            table,
            beta_rad,
            reach_rad: half_rad + FILTER_GUARD_RAD,
        }
    }

    /// Can vertex `i` be anything but outside the cone?
    #[inline]
    fn vertex_may_touch(&self, i: usize) -> bool {
        self.table.near_apex[i]
            || wrap_pi(self.table.phi[i] - self.beta_rad).abs() <= self.reach_rad
    }

    /// Can segment `i` (vertex `i` to `i + 1`) meet the cone?
    #[inline]
    fn segment_may_touch(&self, i: usize) -> bool {
        use std::f64::consts::TAU;
        if self.vertex_may_touch(i) || self.vertex_may_touch(i + 1) {
            return true;
        }
        let a = wrap_pi(self.table.phi[i] - self.beta_rad);
        let sweep = wrap_pi(self.table.phi[i + 1] - self.table.phi[i]);
        if sweep.abs() > std::f64::consts::PI - 1e-3 {
            return true; // passes close to the apex: the short way round is ambiguous
        }
        let (lo, hi) = if sweep >= 0.0 {
            (a, a + sweep)
        } else {
            (a + sweep, a)
        };
        let c = self.reach_rad;
        [0.0, TAU, -TAU].iter().any(|k| lo + k <= c && hi + k >= -c)
    }
}

/// A piece of mapped path inside the cone joining its two boundary rays.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Barrier {
    /// Every vertex of the piece is closer to the goal than the start is (eq. 6).
    pub close: bool,
    /// The piece lies in the component of G_t that holds the goal.
    pub goal_connected: bool,
    /// Where the piece starts and ends along the path (segment index + fraction).
    pub from_t: f64,
    /// See `from_t`.
    pub to_t: f64,
}

/// What one cone offers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum ConeVerdict {
    /// The mapped way home lies inside the cone.
    Direct,
    /// A valid ray-to-ray connection.
    RayToRay(Barrier),
    /// Neither.
    Nothing,
}

/// Is the mapped way home from `start` inside the closed cone? (Convexity: it is iff every
/// vertex on it is.)
pub(crate) fn way_home_inside(
    map: &MappedPath,
    start: &PathPos,
    cone: &Cone,
    filter: Option<&ConeFilter>,
) -> bool {
    map.points()[..=start.seg]
        .iter()
        .enumerate()
        .all(|(i, &v)| {
            filter.is_none_or(|f| f.vertex_may_touch(i)) && cone.classify(v) != Class::Out
        })
}

/// Incremental state of the walk along the path.
struct Walk {
    /// Squared distance start-goal, m²: the bound of eq. 6.
    goal_d2: f64,
    goal: EnuM,
    prev: Option<Class>,
    /// A component of G_t is open (the walk is inside the cone, past any apex).
    open: bool,
    /// The open component is the goal's.
    open_has_goal: bool,
    /// The last boundary touch in the open component: side, squared distance bound of the
    /// piece since it, and where it was.
    last_touch: Option<(Class, f64, f64)>,
    /// The first valid barrier found.
    found: Option<Barrier>,
    /// Whether only valid barriers are wanted (the paper), or any barrier (for diagnostics).
    require_valid: bool,
}

impl Walk {
    fn visit(&mut self, class: Class, point: EnuM, t: f64, is_goal: bool) {
        if let Some(prev) = self.prev {
            let piece_inside = prev == Class::In
                || class == Class::In
                || (prev.on_boundary() && class.on_boundary());
            if !piece_inside {
                self.open = false;
                self.last_touch = None;
            }
        }
        self.prev = Some(class);
        match class {
            Class::Out | Class::Apex => {
                self.open = false;
                self.last_touch = None;
            }
            Class::In | Class::Left | Class::Right => {
                if !self.open {
                    self.open = true;
                    self.open_has_goal = is_goal;
                }
                let d2 = (point - self.goal).norm2();
                if class == Class::In {
                    if let Some(touch) = self.last_touch.as_mut() {
                        touch.1 = touch.1.max(d2);
                    }
                    return;
                }
                if let Some((side, max_d2, from_t)) = self.last_touch
                    && side != class
                {
                    let close = max_d2.max(d2) < self.goal_d2;
                    let valid = close || self.open_has_goal;
                    if self.found.is_none() && (valid || !self.require_valid) {
                        self.found = Some(Barrier {
                            close,
                            goal_connected: self.open_has_goal,
                            from_t,
                            to_t: t,
                        });
                    }
                }
                self.last_touch = Some((class, d2, t));
            }
        }
    }
}

/// Evaluates one cone for a start on the map (see the module docs). `require_valid`: only
/// barriers that are close or connected to the goal count (the paper's rule).
pub(crate) fn scan(
    map: &MappedPath,
    start: &PathPos,
    cone: &Cone,
    require_valid: bool,
    filter: Option<&ConeFilter>,
) -> ConeVerdict {
    if way_home_inside(map, start, cone, filter) {
        return ConeVerdict::Direct;
    }
    match find_barrier(map, start, cone, require_valid, filter) {
        Some(b) => ConeVerdict::RayToRay(b),
        None => ConeVerdict::Nothing,
    }
}

/// The first barrier of the cone along the path from the goal (see [`scan`]).
pub(crate) fn find_barrier(
    map: &MappedPath,
    start: &PathPos,
    cone: &Cone,
    require_valid: bool,
    filter: Option<&ConeFilter>,
) -> Option<Barrier> {
    let pts = map.points();
    let goal = map.goal();
    let mut walk = Walk {
        goal_d2: (start.pos - goal).norm2(),
        goal,
        prev: None,
        open: false,
        open_has_goal: false,
        last_touch: None,
        found: None,
        require_valid,
    };
    let vertex_relevant = |i: usize| filter.is_none_or(|f| f.vertex_may_touch(i));
    // Orientations of the previous vertex, computed only where the cone can be met.
    let mut o_prev = vertex_relevant(0).then(|| cone.orients(pts[0]));
    let class0 = o_prev.map_or(Class::Out, |(ol, or)| cone.class_of(pts[0], ol, or));
    walk.visit(class0, pts[0], 0.0, true);
    let mut events = [(0.0, Class::Out); 3];
    for (i, w) in pts.windows(2).enumerate() {
        let (p, q) = (w[0], w[1]);
        let segment_relevant = i == start.seg || filter.is_none_or(|f| f.segment_may_touch(i));
        if !segment_relevant {
            // Neither the segment nor its far vertex can meet the cone.
            walk.visit(Class::Out, q, (i + 1) as f64, false);
            o_prev = None;
            continue;
        }
        let o_p = o_prev.unwrap_or_else(|| cone.orients(p));
        let o_q = cone.orients(q);
        let n = if i == start.seg {
            // The start's own segment passes through the apex (the start may lie a rounding
            // error off it): it meets the boundary lines there and nowhere else.
            let s = start.pos;
            if s != p && s != q {
                events[0] = (
                    (s - p).norm() / (q - p).norm().max(f64::MIN_POSITIVE),
                    Class::Apex,
                );
                1
            } else {
                0
            }
        } else {
            cone.interior_events(p, q, o_p, o_q, &mut events)
        };
        for &(t, class) in &events[..n] {
            walk.visit(class, p + (q - p) * t, i as f64 + t, false);
        }
        walk.visit(cone.class_of(q, o_q.0, o_q.1), q, (i + 1) as f64, false);
        if walk.found.is_some() {
            break;
        }
        o_prev = Some(o_q);
    }
    walk.found
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(x: f64, y: f64) -> EnuM {
        EnuM::new(x, y)
    }

    fn north_cone(apex: EnuM, half_deg: f64) -> Cone {
        Cone::new(
            apex,
            UnitDir { x: 0.0, y: 1.0 },
            half_deg.to_radians(),
            400.0,
            1e-12,
        )
    }

    #[test]
    fn classification_of_points() {
        let c = north_cone(p(0., 0.), 45.0);
        assert_eq!(c.classify(p(0., 1.)), Class::In);
        assert_eq!(c.classify(p(0., -1.)), Class::Out);
        assert_eq!(c.classify(p(2., 1.)), Class::Out);
        assert_eq!(c.classify(p(0., 0.)), Class::Apex);
        // The far points are on their rays by construction.
        assert_eq!(c.classify(c.left_far), Class::Left);
        assert_eq!(c.classify(c.right_far), Class::Right);
    }

    #[test]
    fn a_segment_across_the_cone_is_a_barrier() {
        // goal (0, 10); path: goal -> far west -> far east (crosses the cone at y=5) -> start.
        let map = MappedPath::new(vec![
            p(0., 10.),
            p(-20., 10.),
            p(-20., 5.),
            p(20., 5.),
            p(20., 0.),
            p(0., 0.),
        ])
        .unwrap();
        let start = map.end();
        let c = north_cone(p(0., 0.), 10.0);
        let b = find_barrier(&map, &start, &c, true, None).expect("barrier");
        assert!(b.close && !b.goal_connected);
        assert!(b.from_t > 2.0 && b.to_t < 3.0);
    }

    #[test]
    fn a_piece_through_the_apex_is_not_a_barrier() {
        // The segment across the cone passes exactly through the start.
        let map = MappedPath::new(vec![
            p(0., 10.),
            p(-20., 10.),
            p(-20., 0.),
            p(20., 0.),
            p(20., -5.),
            p(0., 0.),
        ])
        .unwrap();
        let start = map.end();
        let c = north_cone(p(0., 0.), 10.0);
        assert_eq!(find_barrier(&map, &start, &c, false, None), None);
    }

    #[test]
    fn a_far_barrier_needs_the_goal_connection() {
        // A 45-degree cone with exact far points; the goal lies on the left ray (as after the
        // rotation of Lemma 2). The barrier at y=30 is far from the goal (not close).
        let c = Cone {
            apex: p(0., 0.),
            left_far: p(-400., 400.),
            right_far: p(400., 400.),
            pins: Pins::default(),
            apex_eps_m: 1e-12,
        };
        let connected = MappedPath::new(vec![
            p(-10., 10.),
            p(0., 30.),
            p(50., 30.),
            p(50., -10.),
            p(0., 0.),
        ])
        .unwrap();
        assert_eq!(c.classify(connected.goal()), Class::Left);
        let b = find_barrier(&connected, &connected.end(), &c, true, None).expect("barrier");
        assert!(b.goal_connected && !b.close);
        let detached = MappedPath::new(vec![
            p(-10., 10.),
            p(-30., 10.),
            p(-50., 40.),
            p(50., 40.),
            p(50., -10.),
            p(0., 0.),
        ])
        .unwrap();
        assert_eq!(
            find_barrier(&detached, &detached.end(), &c, true, None),
            None
        );
        let any =
            find_barrier(&detached, &detached.end(), &c, false, None).expect("invalid barrier");
        assert!(!any.close && !any.goal_connected);
    }
}
