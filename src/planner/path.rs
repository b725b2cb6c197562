//! The mapped path: keyframe positions joined in flight order (the paper's graph G), and
//! positions on it.

use super::PlanError;
use super::geom::{EnuM, orient, project_on_segment};
use super::network::Network;
use std::sync::OnceLock;

/// Largest coordinate accepted, metres. Local frames are anchored at home; anything beyond a
/// million kilometres is corrupt input, and keeping coordinates bounded keeps every product in
/// the orientation predicate far from overflow.
pub const MAX_COORD_M: f64 = 1e9;

/// The paper's graph G: keyframe positions in flight order, each joined to its predecessor.
///
/// Invariants: at least one point; every coordinate finite with magnitude <= [`MAX_COORD_M`].
/// `points()[0]` is the goal (take-off point). Zero-length edges (repeated keyframes) are allowed.
#[derive(Debug, Clone)]
pub struct MappedPath {
    /// Keyframe positions, goal first.
    pts: Vec<EnuM>,
    /// `cum_m[i]`: length along the path from the goal to `pts[i]`, metres.
    cum_m: Vec<f64>,
    /// Axis-aligned bounding box: (min, max) corners.
    bbox: (EnuM, EnuM),
    /// The junction network, built on first use.
    network: OnceLock<Network>,
}

/// A position on the mapped path: on segment `seg` (from `points()[seg]` to
/// `points()[seg + 1]`), so that the mapped way home is `pos`, `points()[seg]`, ..., `points()[0]`.
/// For a one-point map, `seg` is 0 and `pos` is the goal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PathPos {
    /// Where the vehicle is, metres.
    pub pos: EnuM,
    /// Index of the segment it lies on.
    pub seg: usize,
}

impl MappedPath {
    /// Validates and indexes keyframe positions (goal first).
    pub fn new(pts: Vec<EnuM>) -> Result<Self, PlanError> {
        validate(&pts)?;
        let mut cum_m = Vec::with_capacity(pts.len());
        let mut acc = 0.0;
        cum_m.push(0.0);
        for w in pts.windows(2) {
            acc += w[0].dist(w[1]);
            cum_m.push(acc);
        }
        let mut lo = pts[0];
        let mut hi = pts[0];
        for p in &pts {
            lo = EnuM::new(lo.x.min(p.x), lo.y.min(p.y));
            hi = EnuM::new(hi.x.max(p.x), hi.y.max(p.y));
        }
        Ok(Self {
            pts,
            cum_m,
            bbox: (lo, hi),
            network: OnceLock::new(),
        })
    }

    /// Validates keyframe positions (goal first) and indexes them without the ones that do not
    /// shape the path: repeats of the previous keyframe, and keyframes exactly (by the exact
    /// orientation predicate) on the straight line between their kept neighbours and strictly
    /// between them. The mapped geometry is unchanged: the same points in the same order, the
    /// same length along the path. The goal and the last keyframe are always kept.
    ///
    /// Returns the map and, for each of its keyframes, the index of the input keyframe it is
    /// (increasing). Input segment `k` lies on map segment [`Thinning::segment_of`]`(k)`.
    pub fn thinned(pts: Vec<EnuM>) -> Result<(Self, Thinning), PlanError> {
        validate(&pts)?;
        let n = pts.len();
        // Reserved in full: untouched capacity costs no memory, regrowing costs copies.
        let mut kept: Vec<EnuM> = Vec::with_capacity(n);
        let mut orig: Vec<usize> = Vec::with_capacity(n);
        for (i, &p) in pts.iter().enumerate() {
            if let Some(&last) = kept.last() {
                if p == last && i + 1 < n {
                    continue; // a repeat (the last keyframe replaces its repeats below)
                }
                if p == last && kept.len() > 1 {
                    // The last keyframe repeats the one kept before: keep the later index.
                    if let Some(o) = orig.last_mut() {
                        *o = i;
                    }
                    continue;
                }
            }
            // Drop the previous kept keyframe if it lies strictly inside kept[-2] .. p.
            if kept.len() >= 2 && orig.last().is_some_and(|&o| o != 0) {
                let (a, b) = (kept[kept.len() - 2], kept[kept.len() - 1]);
                if orient(a, b, p) == 0.0 && (b - a).dot(p - b) > 0.0 {
                    kept.pop();
                    orig.pop();
                }
            }
            kept.push(p);
            orig.push(i);
        }
        let map = Self::new(kept)?;
        Ok((map, Thinning { orig, input_len: n }))
    }

    /// The map of a GPS-loss request: the keyframes, plus the GPS-loss position joined to the
    /// last keyframe unless it equals it. Returns the map and the start on it.
    pub fn with_gps_loss_point(
        mut keyframes: Vec<EnuM>,
        position: EnuM,
    ) -> Result<(Self, PathPos), PlanError> {
        check_position(position)?;
        if keyframes.is_empty() {
            return Err(PlanError::EmptyMap);
        }
        if keyframes.last() != Some(&position) {
            keyframes.push(position);
        }
        let map = Self::new(keyframes)?;
        let start = map.end();
        Ok((map, start))
    }

    /// The junction network of the path (built on first use, then cached).
    pub fn network(&self) -> &Network {
        self.network.get_or_init(|| Network::new(self))
    }

    /// The keyframe positions, goal first.
    pub fn points(&self) -> &[EnuM] {
        &self.pts
    }

    /// Number of segments (keyframes minus one).
    pub fn segment_count(&self) -> usize {
        self.pts.len() - 1
    }

    /// The goal: the first keyframe (take-off point).
    pub fn goal(&self) -> EnuM {
        self.pts[0]
    }

    /// The last keyframe as a position on the path.
    pub fn end(&self) -> PathPos {
        PathPos {
            pos: self.pts[self.pts.len() - 1],
            seg: self.pts.len().saturating_sub(2),
        }
    }

    /// Bounding box (min corner, max corner), metres.
    pub fn bbox(&self) -> (EnuM, EnuM) {
        self.bbox
    }

    /// Distance from `p` to the farthest point of the bounding box, metres: an upper bound on
    /// the distance from `p` to any point of the map.
    pub fn reach_from(&self, p: EnuM) -> f64 {
        let (lo, hi) = self.bbox;
        let dx = (p.x - lo.x).abs().max((p.x - hi.x).abs());
        let dy = (p.y - lo.y).abs().max((p.y - hi.y).abs());
        dx.hypot(dy)
    }

    /// A distance for the far points of rays cast from `from`, metres: beyond every point of
    /// the map, and large against the coordinates' magnitude, so that the rounding of
    /// `from + direction * far` turns the direction by no more than a few 1e-16 rad even for a
    /// millimetre mission a thousand kilometres from the origin.
    pub fn far_m(&self, from: EnuM) -> f64 {
        let (lo, hi) = self.bbox;
        let mag = lo.max_abs().max(hi.max_abs()).max(from.max_abs());
        4.0 * self.reach_from(from).max(mag).max(f64::MIN_POSITIVE)
    }

    /// Side of the bounding box's largest dimension, metres.
    pub fn extent_m(&self) -> f64 {
        let (lo, hi) = self.bbox;
        (hi.x - lo.x).max(hi.y - lo.y)
    }

    /// A length below which two points on this map are the same point up to rounding, metres:
    /// a few units in the last place of the coordinates (and a 1e-15 of the extent).
    pub fn snap_eps_m(&self) -> f64 {
        let (lo, hi) = self.bbox;
        let mag = lo.max_abs().max(hi.max_abs());
        8.0 * f64::EPSILON * mag + 1e-15 * self.extent_m()
    }

    /// Locates a relocalization point given as lying on segment `edge`. The position is
    /// projected on the segment; it must lie on it up to rounding (a millionth of the map's
    /// extent), else the request is inconsistent and is refused.
    pub fn locate_on_edge(&self, edge: usize, position: EnuM) -> Result<PathPos, PlanError> {
        check_position(position)?;
        // `edge` comes from requests: `edge + 1` would wrap at usize::MAX.
        if edge >= self.pts.len().saturating_sub(1) {
            return Err(PlanError::EdgeOutOfRange {
                edge,
                segments: self.segment_count(),
            });
        }
        let (a, b) = (self.pts[edge], self.pts[edge + 1]);
        let (on, _) = project_on_segment(position, a, b);
        let off_m = on.dist(position);
        let tol_m = 1e-6 * self.extent_m() + 1e3 * self.snap_eps_m();
        if off_m > tol_m {
            return Err(PlanError::NotOnEdge { edge, off_m, tol_m });
        }
        Ok(PathPos { pos: on, seg: edge })
    }

    /// Length of the mapped way home from `at`, metres.
    pub fn way_home_length_m(&self, at: &PathPos) -> f64 {
        self.cum_m[at.seg] + at.pos.dist(self.pts[at.seg])
    }

    /// Length along the path from the goal to keyframe `i`, metres.
    pub fn cum_length_m(&self, i: usize) -> f64 {
        self.cum_m[i]
    }

    /// Waypoints of the mapped way home from `at`: `points()[seg]` down to the goal, without
    /// repeated points and without `at.pos` itself. Empty when `at.pos` is the goal and the
    /// path goes nowhere.
    pub fn way_home(&self, at: &PathPos) -> Vec<EnuM> {
        let mut out: Vec<EnuM> = Vec::with_capacity(at.seg + 1);
        let mut last = at.pos;
        for i in (0..=at.seg).rev() {
            let p = self.pts[i];
            if p != last {
                out.push(p);
                last = p;
            }
        }
        out
    }
}

/// Every keyframe finite and within [`MAX_COORD_M`], at least one.
fn validate(pts: &[EnuM]) -> Result<(), PlanError> {
    if pts.is_empty() {
        return Err(PlanError::EmptyMap);
    }
    for (i, p) in pts.iter().enumerate() {
        if !p.is_finite() || p.max_abs() > MAX_COORD_M {
            return Err(PlanError::BadCoordinate {
                field: format!("keyframes[{i}]"),
                value: *p,
            });
        }
    }
    Ok(())
}

/// Which input keyframes a thinned map kept ([`MappedPath::thinned`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Thinning {
    /// For each keyframe of the map, the index of the input keyframe it is (increasing; the
    /// first is 0, the last is the input's last).
    orig: Vec<usize>,
    /// Keyframes in the input.
    input_len: usize,
}

impl Thinning {
    /// Keyframes in the input.
    pub fn input_len(&self) -> usize {
        self.input_len
    }

    /// Keyframes kept.
    pub fn kept_len(&self) -> usize {
        self.orig.len()
    }

    /// The map segment input segment `k` (from input keyframe `k` to `k + 1`) lies on, or
    /// `None` if the input has no segment `k`.
    pub fn segment_of(&self, k: usize) -> Option<usize> {
        if k >= self.input_len.saturating_sub(1) {
            return None;
        }
        // The last kept keyframe at or before input keyframe k starts the map segment.
        let j = self.orig.partition_point(|&o| o <= k).saturating_sub(1);
        Some(j.min(self.orig.len().saturating_sub(2)))
    }

    /// The input segment that holds `pos`, a point of map segment `seg`: the first of the
    /// input segments thinned into `seg` whose closest point to `pos` is nearest.
    /// `input` is the input keyframes the map was thinned from.
    pub fn input_segment(&self, input: &[EnuM], seg: usize, pos: EnuM) -> usize {
        let (Some(&from), Some(&to)) = (self.orig.get(seg), self.orig.get(seg + 1)) else {
            return 0;
        };
        let mut best = (f64::INFINITY, from);
        for k in from..to.min(input.len().saturating_sub(1)) {
            let d = project_on_segment(pos, input[k], input[k + 1]).0.dist(pos);
            if d < best.0 {
                best = (d, k);
                if d == 0.0 {
                    break;
                }
            }
        }
        best.1
    }
}

fn check_position(p: EnuM) -> Result<(), PlanError> {
    if !p.is_finite() || p.max_abs() > MAX_COORD_M {
        return Err(PlanError::BadCoordinate {
            field: "position".into(),
            value: p,
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(x: f64, y: f64) -> EnuM {
        EnuM::new(x, y)
    }

    #[test]
    fn gps_loss_point_is_joined_unless_it_is_the_last_keyframe() {
        let (m, s) =
            MappedPath::with_gps_loss_point(vec![p(0., 0.), p(1., 0.)], p(1., 1.)).unwrap();
        assert_eq!(m.points().len(), 3);
        assert_eq!(
            s,
            PathPos {
                pos: p(1., 1.),
                seg: 1
            }
        );
        let (m, s) =
            MappedPath::with_gps_loss_point(vec![p(0., 0.), p(1., 0.)], p(1., 0.)).unwrap();
        assert_eq!(m.points().len(), 2);
        assert_eq!(s.seg, 0);
        assert_eq!(m.way_home(&s), vec![p(0., 0.)]);
    }

    #[test]
    fn way_home_skips_repeated_keyframes() {
        let m =
            MappedPath::new(vec![p(0., 0.), p(0., 0.), p(1., 0.), p(1., 0.), p(2., 0.)]).unwrap();
        let s = PathPos {
            pos: p(1.5, 0.),
            seg: 3,
        };
        assert_eq!(m.way_home(&s), vec![p(1., 0.), p(0., 0.)]);
        assert!((m.way_home_length_m(&s) - 1.5).abs() < 1e-12);
    }

    #[test]
    fn thinning_drops_repeats_and_straight_through_keyframes_only() {
        let input = vec![
            p(0., 0.),
            p(0., 0.),
            p(1., 0.),
            p(2., 0.),
            p(2., 0.),
            p(1., 0.), // folds back: kept
            p(1., 1.),
            p(1., 2.),
            p(1., 3.),
        ];
        let (m, t) = MappedPath::thinned(input.clone()).unwrap();
        assert_eq!(m.points(), &[p(0., 0.), p(2., 0.), p(1., 0.), p(1., 3.)]);
        let full = MappedPath::new(input.clone()).unwrap();
        assert_eq!(
            m.way_home_length_m(&m.end()),
            full.way_home_length_m(&full.end())
        );
        // Input segments 0..=2 lie on map segment 0, 3 (zero length, at the fold) and 4 on
        // 1, 5..=7 on 2.
        let segs: Vec<_> = (0..9).map(|k| t.segment_of(k)).collect();
        assert_eq!(
            segs,
            [0, 0, 0, 1, 1, 2, 2, 2]
                .map(Some)
                .into_iter()
                .chain([None])
                .collect::<Vec<_>>()
        );
        assert_eq!(t.input_segment(&input, 2, p(1., 2.5)), 7);
        assert_eq!(t.kept_len(), 4);
        assert_eq!(t.input_len(), 9);
    }

    #[test]
    fn bad_input_is_named() {
        assert!(matches!(MappedPath::new(vec![]), Err(PlanError::EmptyMap)));
        let e = MappedPath::new(vec![p(0., 0.), p(f64::NAN, 0.)]).unwrap_err();
        assert!(e.to_string().contains("keyframes[1]"), "{e}");
        let m = MappedPath::new(vec![p(0., 0.), p(1., 0.)]).unwrap();
        assert!(matches!(
            m.locate_on_edge(1, p(0.5, 0.)),
            Err(PlanError::EdgeOutOfRange { .. })
        ));
        assert!(matches!(
            m.locate_on_edge(0, p(0.5, 0.3)),
            Err(PlanError::NotOnEdge { .. })
        ));
        assert_eq!(m.locate_on_edge(0, p(0.5, 0.)).unwrap().pos, p(0.5, 0.));
    }
}
