//! The paper's guarantees as executable checks on random maps (proptest):
//! * Lemma 1 / Lemma 2 / Theorem 1: the step loop arrives within a bounded number of legs;
//! * every shortcut is safe: for every heading error in [-alpha, alpha] (both extremes, zero
//!   and samples) the drifted ray crosses the mapped path;
//! * every follow leg lies on mapped edges.
//!
//! Maps are drawn on a coarse grid on purpose, so that duplicate keyframes, collinear runs,
//! zero-length edges and rays through vertices are common, and are shifted to 1e6 m and
//! scaled down to millimetres to exercise rounding.

use homeward::planner::flight::first_crossing;
use homeward::planner::geom::project_on_segment;
use homeward::planner::{DriftBound, EnuM, Leg, MappedPath, PathPos, Strategy as Planner};
use proptest::prelude::*;
use proptest::test_runner::TestCaseError;

const MAX_LEGS: usize = 300;

/// A map: keyframes on a 0..grid integer lattice (degenerate on purpose) or uniform floats,
/// then scaled and shifted.
fn map_strategy() -> impl Strategy<Value = Vec<EnuM>> {
    let grid_pts = (2usize..14, 3u32..25).prop_flat_map(|(n, grid)| {
        prop::collection::vec((0..grid, 0..grid), n).prop_map(|v| {
            v.into_iter()
                .map(|(x, y)| EnuM::new(x as f64, y as f64))
                .collect::<Vec<_>>()
        })
    });
    let float_pts = (2usize..40).prop_flat_map(|n| {
        prop::collection::vec((0.0..100.0f64, 0.0..100.0f64), n).prop_map(|v| {
            v.into_iter()
                .map(|(x, y)| EnuM::new(x, y))
                .collect::<Vec<_>>()
        })
    });
    let walk = (5usize..60, any::<u64>()).prop_map(|(n, seed)| random_walk(n, seed));
    let shape = prop_oneof![3 => grid_pts, 2 => float_pts, 1 => walk];
    let scale = prop_oneof![Just(1.0), Just(1e-4), Just(37.0)];
    let offset = prop_oneof![Just(EnuM::new(0.0, 0.0)), Just(EnuM::new(1e6, -1e6))];
    (shape, scale, offset).prop_map(|(pts, k, o)| pts.into_iter().map(|p| o + p * k).collect())
}

fn random_walk(n: usize, seed: u64) -> Vec<EnuM> {
    // A deterministic heading random walk with 10 m steps (a flight with turns).
    let mut s = seed | 1;
    let mut next = || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    let (mut p, mut h) = (EnuM::new(0.0, 0.0), next() * std::f64::consts::TAU);
    let mut out = vec![p];
    for _ in 1..n {
        h += (next() - 0.5) * 2.0;
        p = p + EnuM::new(h.cos(), h.sin()) * 10.0;
        out.push(p);
    }
    out
}

fn alpha_strategy() -> impl Strategy<Value = f64> {
    prop_oneof![Just(0.05f64.atan().to_degrees()), Just(10.0), 0.05..60.0f64]
}

/// Heading errors as a fraction of alpha: extremes often.
fn error_strategy() -> impl Strategy<Value = Vec<f64>> {
    prop::collection::vec(
        prop_oneof![Just(-1.0), Just(1.0), Just(0.0), -1.0..=1.0f64],
        MAX_LEGS,
    )
}

/// Every piece of the follow leg (from the current position through the waypoints) lies on
/// one mapped segment: both its ends are on that segment, up to the rounding of junctions.
fn on_edges(map: &MappedPath, from: &PathPos, waypoints: &[EnuM]) -> bool {
    let pts = map.points();
    let tol = 1e3 * map.snap_eps_m() + 1e-12 * map.extent_m();
    let on = |x: EnuM, j: usize| project_on_segment(x, pts[j], pts[j + 1]).0.dist(x) <= tol;
    let mut prev = from.pos;
    for &w in waypoints {
        if !(0..map.segment_count()).any(|j| on(prev, j) && on(w, j)) {
            return false;
        }
        prev = w;
    }
    true
}

/// Flies the homing loop, checking every leg. Returns the number of legs.
fn check_homing(
    strategy: Planner,
    pts: Vec<EnuM>,
    alpha_deg: f64,
    errors: &[f64],
) -> Result<usize, TestCaseError> {
    let map = MappedPath::new(pts).map_err(|e| TestCaseError::fail(e.to_string()))?;
    let drift = DriftBound::from_deg(alpha_deg).map_err(|e| TestCaseError::fail(e.to_string()))?;
    let alpha = drift.alpha_rad();
    let mut at = map.end();
    for (leg, &frac) in errors.iter().enumerate() {
        let step = strategy
            .step(&map, &at, drift)
            .map_err(|e| TestCaseError::fail(format!("leg {leg} at {at:?}: {e}")))?;
        match step.leg {
            Leg::Arrived => return Ok(leg),
            Leg::Follow { waypoints, end } => {
                prop_assert!(
                    on_edges(&map, &at, &waypoints),
                    "follow leg off the map from {at:?}: {waypoints:?}"
                );
                prop_assert_eq!(waypoints.last().copied(), Some(end.pos));
                at = end;
                if let Some(direction) = step.then {
                    for k in -8..=8 {
                        let e = alpha * k as f64 / 8.0;
                        prop_assert!(
                            first_crossing(&map, &at, direction.rotated(e)).is_some(),
                            "committed shortcut misses"
                        );
                    }
                    match first_crossing(&map, &at, direction.rotated(alpha * frac)) {
                        Some(c) => at = c.at,
                        None => return Err(TestCaseError::fail("committed shortcut missed")),
                    }
                }
            }
            Leg::Shortcut { direction } => {
                if strategy == Planner::Paper {
                    prop_assert!(
                        step.rotation_rad.abs() <= drift.planning_half_angle_rad() * (1.0 + 1e-12)
                    );
                }
                for k in -8..=8 {
                    let e = alpha * k as f64 / 8.0;
                    prop_assert!(
                        first_crossing(&map, &at, direction.rotated(e)).is_some(),
                        "shortcut from {at:?} along {direction:?} misses the map at heading error {e} rad (alpha {alpha})"
                    );
                }
                let c = first_crossing(&map, &at, direction.rotated(alpha * frac));
                prop_assert!(c.is_some());
                if let Some(c) = c {
                    at = c.at;
                }
            }
        }
    }
    Err(TestCaseError::fail(format!(
        "no arrival within {} legs",
        errors.len()
    )))
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 400, ..ProptestConfig::default() })]

    #[test]
    fn paper_arrives_safely(pts in map_strategy(), alpha_deg in alpha_strategy(), errors in error_strategy()) {
        check_homing(Planner::Paper, pts, alpha_deg, &errors)?;
    }

    #[test]
    fn homeward_arrives_safely(pts in map_strategy(), alpha_deg in alpha_strategy(), errors in error_strategy()) {
        check_homing(Planner::Homeward, pts, alpha_deg, &errors)?;
    }

    #[test]
    fn retrace_pruned_is_never_longer_than_retrace(pts in map_strategy(), alpha_deg in alpha_strategy()) {
        let map = MappedPath::new(pts.clone()).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let legs = check_homing(Planner::RetracePruned, pts, alpha_deg, &[0.0; 3])?;
        prop_assert!(legs <= 1);
        let pruned = map.network().dist_home_m(&map, &map.end());
        prop_assert!(pruned <= map.way_home_length_m(&map.end()) * (1.0 + 1e-12) + 1e-9);
        prop_assert!(pruned + 1e-9 >= map.goal().dist(map.end().pos) * (1.0 - 1e-12));
    }

    #[test]
    fn retrace_arrives_in_one_leg_on_the_map(pts in map_strategy(), alpha_deg in alpha_strategy()) {
        let legs = check_homing(Planner::Retrace, pts, alpha_deg, &[0.0; 3])?;
        prop_assert!(legs <= 1);
    }

    #[test]
    fn relocalization_requests_on_any_edge_plan_safely(
        pts in map_strategy(), alpha_deg in alpha_strategy(), edge_frac in 0.0..1.0f64, t in 0.0..=1.0f64,
        errors in error_strategy(), homeward in any::<bool>(),
    ) {
        let strategy = if homeward { Planner::Homeward } else { Planner::Paper };
        let map = MappedPath::new(pts.clone()).map_err(|e| TestCaseError::fail(e.to_string()))?;
        prop_assume!(map.segment_count() > 0);
        let edge = ((map.segment_count() as f64 * edge_frac) as usize).min(map.segment_count() - 1);
        let (a, b) = (pts[edge], pts[edge + 1]);
        let at = map.locate_on_edge(edge, a + (b - a) * t).map_err(|e| TestCaseError::fail(e.to_string()))?;
        // Plan from there on the map truncated after the edge's far end is the same problem
        // as a GPS loss at that point only if it is the end; here the whole map stays.
        let drift = DriftBound::from_deg(alpha_deg).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let mut at = at;
        let mut arrived = false;
        for &frac in errors.iter() {
            let step = strategy.step(&map, &at, drift).map_err(|e| TestCaseError::fail(format!("{at:?}: {e}")))?;
            match step.leg {
                Leg::Arrived => { arrived = true; break; }
                Leg::Follow { waypoints, end } => {
                    prop_assert!(on_edges(&map, &at, &waypoints));
                    at = end;
                    if let Some(direction) = step.then {
                        for e in [-1.0, 0.0, 1.0] {
                            prop_assert!(first_crossing(&map, &at, direction.rotated(e * drift.alpha_rad())).is_some());
                        }
                        match first_crossing(&map, &at, direction.rotated(frac * drift.alpha_rad())) {
                            Some(c) => at = c.at,
                            None => return Err(TestCaseError::fail("committed shortcut missed")),
                        }
                    }
                }
                Leg::Shortcut { direction } => {
                    for e in [-1.0, 0.0, 1.0] {
                        prop_assert!(first_crossing(&map, &at, direction.rotated(e * drift.alpha_rad())).is_some());
                    }
                    match first_crossing(&map, &at, direction.rotated(frac * drift.alpha_rad())) {
                        Some(c) => at = c.at,
                        None => return Err(TestCaseError::fail("missed the map")),
                    }
                }
            }
        }
        prop_assert!(arrived, "no arrival");
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 200, ..ProptestConfig::default() })]

    /// The study's other families (surveys, missions, orbits): every strategy arrives safely.
    #[test]
    fn study_families_arrive_safely(
        seed in any::<u64>(), family in 0usize..4, vertices in 2usize..30, homeward in any::<bool>(),
        errors in error_strategy(),
    ) {
        let name = homeward::study::GraphFamily::NAMES[family];
        let fam = homeward::study::GraphFamily::parse(name).expect("known family");
        let pts = homeward::study::family_graph(fam, seed, 0, vertices, 500.0);
        let strategy = if homeward { Planner::Homeward } else { Planner::Paper };
        check_homing(strategy, pts, 0.05f64.atan().to_degrees(), &errors)?;
    }
}

// ---- The footprint corridor (reloc_radius_m = w > 0) ----

use homeward::planner::Footprint;
use homeward::planner::corridor::dist_to_map_m;
use homeward::planner::flight::first_reloc;

/// w as a share of the map's extent: small, typical, wide, and anything up to a fifth.
fn w_share_strategy() -> impl Strategy<Value = f64> {
    prop_oneof![Just(0.005), Just(0.02), Just(0.1), 0.0001..0.2f64]
}

/// Checks one shortcut from `at` along `direction` with the corridor: every heading error
/// from -alpha to +alpha (17, extremes included) relocalizes before going beyond the map's
/// far bound (`reach_from + w`), at a point within w of the map, and the landing is on the
/// map within w of it.
fn check_corridor_shortcut(
    map: &MappedPath,
    at: &PathPos,
    direction: homeward::planner::UnitDir,
    alpha: f64,
    w: f64,
) -> Result<(), TestCaseError> {
    let far_bound_m = map.reach_from(at.pos) + w;
    let tol = 1e3 * map.snap_eps_m() + 1e-9 * (w + map.extent_m());
    for k in -8..=8 {
        let e = alpha * k as f64 / 8.0;
        let Some(c) = first_reloc(map, at, direction.rotated(e), w) else {
            return Err(TestCaseError::fail(format!(
                "shortcut from {at:?} along {direction:?} never relocalizes at heading error {e} rad (alpha {alpha}, w {w})"
            )));
        };
        let ray_m = c.dist_m - c.snap_m;
        prop_assert!(
            ray_m <= far_bound_m * (1.0 + 1e-9),
            "beyond the far bound: {c:?}"
        );
        prop_assert!(
            dist_to_map_m(map, c.seen_at) <= w + tol,
            "relocalized farther than w from the map: {c:?}"
        );
        prop_assert!(c.snap_m <= w + tol && dist_to_map_m(map, c.at.pos) <= tol);
    }
    Ok(())
}

/// Flies the homing loop of `strategy` with footprint radius `w`, checking every shortcut
/// with [`check_corridor_shortcut`]. Returns the number of legs, or `None` without arrival.
fn check_corridor_homing(
    strategy: Planner,
    map: &MappedPath,
    drift: DriftBound,
    w: f64,
    errors: &[f64],
) -> Result<Option<usize>, TestCaseError> {
    let fp = Footprint::new(w).map_err(|e| TestCaseError::fail(e.to_string()))?;
    let alpha = drift.alpha_rad();
    let mut at = map.end();
    // Where the last shortcut relocalized, when off the map (the planner is told).
    let mut seen_at: Option<EnuM> = None;
    for (leg, &frac) in errors.iter().enumerate() {
        let step = match seen_at.take() {
            Some(r) => {
                let tol = 1e3 * map.snap_eps_m() + 1e-9 * (w + map.extent_m());
                prop_assert!(
                    r.dist(at.pos) <= w + tol,
                    "relocalized farther than w from the map point"
                );
                strategy.step_fix(map, &at, r, drift, fp)
            }
            None => strategy.step_in(map, &at, drift, fp),
        }
        .map_err(|e| TestCaseError::fail(format!("leg {leg} at {at:?}: {e}")))?;
        let direction = match step.leg {
            Leg::Arrived => return Ok(Some(leg)),
            Leg::Follow { waypoints, end } => {
                prop_assert!(on_edges(map, &at, &waypoints), "follow leg off the map");
                at = end;
                match step.then {
                    Some(d) => d,
                    None => continue,
                }
            }
            Leg::Shortcut { direction } => {
                if let Some(o) = step.origin {
                    // Flown from the relocalization point, off the map.
                    at = PathPos {
                        pos: o,
                        seg: usize::MAX,
                    };
                }
                direction
            }
        };
        check_corridor_shortcut(map, &at, direction, alpha, w)?;
        match first_reloc(map, &at, direction.rotated(alpha * frac), w) {
            Some(c) => {
                at = c.at;
                if c.snap_m > 0.0 {
                    seen_at = Some(c.seen_at);
                }
            }
            None => return Err(TestCaseError::fail("missed the corridor")),
        }
    }
    Ok(None)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 300, ..ProptestConfig::default() })]

    /// `homeward` counting on the corridor: every shortcut relocalizes at every heading in the
    /// drift area, and the homing arrives within the leg cap.
    #[test]
    fn homeward_with_corridor_arrives_safely(
        pts in map_strategy(), alpha_deg in alpha_strategy(), share in w_share_strategy(),
        errors in error_strategy(),
    ) {
        let map = MappedPath::new(pts).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let drift = DriftBound::from_deg(alpha_deg).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let w = share * map.extent_m();
        let legs = check_corridor_homing(Planner::Homeward, &map, drift, w, &errors)?;
        prop_assert!(legs.is_some(), "no arrival within {} legs (w {w})", errors.len());
    }

    /// The paper's legs (planned in the line model) stay safe when flown with a corridor: a
    /// crossing relocalizes in both models. (Arrival is not claimed: the paper's convergence
    /// argument rests on where the line model lands; see docs/strategies.md.)
    #[test]
    fn paper_legs_stay_safe_with_a_corridor(
        pts in map_strategy(), alpha_deg in alpha_strategy(), share in w_share_strategy(),
        errors in prop::collection::vec(-1.0..=1.0f64, 40),
    ) {
        let map = MappedPath::new(pts).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let drift = DriftBound::from_deg(alpha_deg).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let w = share * map.extent_m();
        check_corridor_homing(Planner::Paper, &map, drift, w, &errors)?;
    }

    /// The corridor never relocalizes later than the line model (rule 1 is the line model),
    /// and where it relocalizes earlier it is exactly on entering the corridor of a segment
    /// not within w of the start: at distance w from it, with every sampled point of the ray
    /// before it farther than w from every such segment.
    #[test]
    fn the_corridor_relocalizes_at_first_entry(
        pts in map_strategy(), share in w_share_strategy(), edge_frac in 0.0..1.0f64,
        t in 0.0..=1.0f64, heading in 0.0..std::f64::consts::TAU,
    ) {
        let map = MappedPath::new(pts.clone()).map_err(|e| TestCaseError::fail(e.to_string()))?;
        prop_assume!(map.segment_count() > 0);
        let edge = ((map.segment_count() as f64 * edge_frac) as usize).min(map.segment_count() - 1);
        let at = map.locate_on_edge(edge, pts[edge] + (pts[edge + 1] - pts[edge]) * t)
            .map_err(|e| TestCaseError::fail(e.to_string()))?;
        let w = share * map.extent_m();
        let dir = homeward::planner::UnitDir { x: heading.cos(), y: heading.sin() };
        let line = first_crossing(&map, &at, dir);
        let Some(c) = first_reloc(&map, &at, dir, w) else {
            prop_assert!(line.is_none(), "the corridor missed what the line model crossed");
            return Ok(());
        };
        let ray_m = c.dist_m - c.snap_m;
        if let Some(l) = line {
            prop_assert!(ray_m <= l.dist_m * (1.0 + 1e-12) + 1e-12, "later than the line model: {c:?} vs {l:?}");
        }
        if c.snap_m > 0.0 {
            let (p, q) = (pts[c.at.seg], pts[c.at.seg + 1]);
            let d = project_on_segment(c.seen_at, p, q).0.dist(c.seen_at);
            let tol = 1e-6 * w + 1e3 * map.snap_eps_m();
            prop_assert!((d - w).abs() <= tol, "entered at {d} m, not w = {w}");
            let far: Vec<usize> = (0..map.segment_count())
                .filter(|&k| project_on_segment(at.pos, pts[k], pts[k + 1]).0.dist(at.pos) > w)
                .collect();
            prop_assert!(far.contains(&c.at.seg), "relocalized on a segment within w of the start");
            for i in 1..64 {
                let x = at.pos + dir.scaled(ray_m * i as f64 / 64.0);
                for &k in &far {
                    let dk = project_on_segment(x, pts[k], pts[k + 1]).0.dist(x);
                    prop_assert!(dk > w - tol, "inside the corridor of {k} before the entry: {dk} at {x:?}");
                }
            }
        }
    }

    /// w = 0 is the line model: the same relocalization and the same planning step, on random
    /// maps from random relocalization points.
    #[test]
    fn zero_radius_is_the_line_model(
        pts in map_strategy(), alpha_deg in alpha_strategy(), edge_frac in 0.0..1.0f64,
        t in 0.0..=1.0f64, heading in 0.0..std::f64::consts::TAU, strategy in 0usize..4,
    ) {
        let map = MappedPath::new(pts.clone()).map_err(|e| TestCaseError::fail(e.to_string()))?;
        prop_assume!(map.segment_count() > 0);
        let edge = ((map.segment_count() as f64 * edge_frac) as usize).min(map.segment_count() - 1);
        let at = map.locate_on_edge(edge, pts[edge] + (pts[edge + 1] - pts[edge]) * t)
            .map_err(|e| TestCaseError::fail(e.to_string()))?;
        let dir = homeward::planner::UnitDir { x: heading.cos(), y: heading.sin() };
        prop_assert_eq!(first_reloc(&map, &at, dir, 0.0), first_crossing(&map, &at, dir));
        let drift = DriftBound::from_deg(alpha_deg).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let s: Planner = Planner::NAMES[strategy].parse().map_err(|e: homeward::planner::PlanError| TestCaseError::fail(e.to_string()))?;
        let line = s.step(&map, &at, drift);
        let zero = s.step_in(&map, &at, drift, Footprint::new(0.0).map_err(|e| TestCaseError::fail(e.to_string()))?);
        prop_assert_eq!(line, zero);
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 600, ..ProptestConfig::default() })]

    /// After a corridor relocalization (a random shortcut from a random point of the map),
    /// `homeward` told where the vehicle is: a shortcut it answers from the relocalization
    /// point relocalizes at every heading in its drift area, like any other.
    #[test]
    fn shortcuts_from_a_relocalization_point_are_safe(
        pts in map_strategy(), alpha_deg in alpha_strategy(), share in w_share_strategy(),
        edge_frac in 0.0..1.0f64, t in 0.0..=1.0f64, heading in 0.0..std::f64::consts::TAU,
    ) {
        let map = MappedPath::new(pts.clone()).map_err(|e| TestCaseError::fail(e.to_string()))?;
        prop_assume!(map.segment_count() > 0);
        let edge = ((map.segment_count() as f64 * edge_frac) as usize).min(map.segment_count() - 1);
        let start = map.locate_on_edge(edge, pts[edge] + (pts[edge + 1] - pts[edge]) * t)
            .map_err(|e| TestCaseError::fail(e.to_string()))?;
        let w = share * map.extent_m();
        let dir = homeward::planner::UnitDir { x: heading.cos(), y: heading.sin() };
        let Some(c) = first_reloc(&map, &start, dir, w) else { return Ok(()) };
        prop_assume!(c.snap_m > 0.0);
        let drift = DriftBound::from_deg(alpha_deg).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let fp = Footprint::new(w).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let step = Planner::Homeward.step_fix(&map, &c.at, c.seen_at, drift, fp)
            .map_err(|e| TestCaseError::fail(e.to_string()))?;
        if let (Leg::Shortcut { direction }, Some(o)) = (&step.leg, step.origin) {
            prop_assert_eq!(o, c.seen_at);
            let from = PathPos { pos: o, seg: usize::MAX };
            check_corridor_shortcut(&map, &from, *direction, drift.alpha_rad(), w)?;
        } else {
            prop_assert!(step.origin.is_none());
        }
    }
}
