//! A client that does not keep `then_direction` (a restarted daemon, a stateless script):
//! after a launch answer it flies the follow leg and asks again where the leg ended, through
//! `homeward plan`'s JSON interface. Every answer must make progress from there, and the
//! homing must arrive within the leg cap (issue 13, item 1).

use homeward::plan_service::answer;
use homeward::planner::flight::first_crossing;
use homeward::planner::{EnuM, MappedPath, PathPos, UnitDir};
use proptest::prelude::*;
use serde_json::{Value, json};

/// Legs a stateless homing may take.
const MAX_LEGS: usize = 300;

/// The issue's map: ten keyframes, goal first.
const ISSUE13_KEYFRAMES: [[f64; 2]; 10] = [
    [1238.1700209144997, 2576.1809954486844],
    [2608.590297769427, 2022.4747334509248],
    [883.813789656091, 4296.87844390978],
    [1334.3332607461527, 1849.6504689632836],
    [909.9579710870942, 2833.5580802032205],
    [4389.802011107887, 3222.8371190109697],
    [1686.536354627488, 2214.7972475047713],
    [999.6528473830684, 4731.485424547312],
    [783.1254270680798, 850.0379388644608],
    [254.0900724467171, 3366.002096656038],
];

fn pt(v: &Value) -> Option<EnuM> {
    Some(EnuM::new(v.get(0)?.as_f64()?, v.get(1)?.as_f64()?))
}

/// Flies a stateless homing: every request names only the map, the position and its edge.
/// `errors` are the heading errors of the shortcuts in turn, as fractions of alpha. Returns
/// the legs flown, or what went wrong.
fn fly_stateless(
    keyframes: &[[f64; 2]],
    start: PathPos,
    alpha_deg: f64,
    errors: &[f64],
    monotone: bool,
) -> Result<usize, String> {
    let map = MappedPath::new(keyframes.iter().map(|p| EnuM::new(p[0], p[1])).collect())
        .map_err(|e| e.to_string())?;
    let alpha_rad = alpha_deg.to_radians();
    let goal = map.goal();
    // Rounding of the JSON round trip and of the projection on the edge.
    let tol_m = 1e-9 * map.extent_m().max(map.goal().max_abs());
    let mut at = start;
    let mut trail = Vec::new();
    for leg in 0..MAX_LEGS {
        if let Some(prev) = trail_dist(&trail)
            && monotone
            && at.pos.dist(goal) > prev + tol_m
        {
            return Err(format!(
                "leg {leg}: the answer took the vehicle farther from the goal ({} m -> {} m):\n{}",
                prev,
                at.pos.dist(goal),
                trail
                    .iter()
                    .map(|t| t.1.as_str())
                    .collect::<Vec<_>>()
                    .join("\n")
            ));
        }
        let req = json!({
            "keyframes": keyframes, "position": [at.pos.x, at.pos.y],
            "edge": at.seg, "alpha_deg": alpha_deg,
        });
        let v: Value =
            serde_json::from_str(&answer(&req.to_string())).map_err(|e| e.to_string())?;
        trail.push((at.pos.dist(goal), format!("{at:?} -> {v}")));
        match v["leg"].as_str() {
            Some("arrived") => return Ok(leg),
            Some("follow") => {
                let wps = v["waypoints"]
                    .as_array()
                    .ok_or("follow without waypoints")?;
                let end = wps
                    .last()
                    .and_then(pt)
                    .ok_or("follow without a last waypoint")?;
                let edge = v["end_edge"].as_u64().ok_or("follow without end_edge")? as usize;
                // Zero up to the rounding of the JSON round trip (a few units in the last
                // place), away from the goal.
                let zero_m = 1e-12 * map.extent_m().max(goal.max_abs());
                if end.dist(at.pos) <= zero_m && wps.len() == 1 && end.dist(goal) > tol_m {
                    return Err(format!(
                        "leg {leg}: zero-length follow from {at:?}: {v}\n{}",
                        trail
                            .iter()
                            .map(|t| t.1.as_str())
                            .collect::<Vec<_>>()
                            .join("\n")
                    ));
                }
                at = PathPos {
                    pos: end,
                    seg: edge,
                };
            }
            Some("shortcut") => {
                let d = pt(&v["direction"]).ok_or("shortcut without direction")?;
                let dir = UnitDir { x: d.x, y: d.y };
                let e = errors[leg % errors.len()] * alpha_rad;
                let c = first_crossing(&map, &at, dir.rotated(e))
                    .ok_or_else(|| format!("leg {leg}: shortcut missed the map: {v}"))?;
                at = c.at;
            }
            _ => {
                return Err(format!(
                    "leg {leg}: {v}\n{}",
                    trail
                        .iter()
                        .map(|t| t.1.as_str())
                        .collect::<Vec<_>>()
                        .join("\n")
                ));
            }
        }
    }
    Err(format!(
        "no arrival within {MAX_LEGS} legs:\n{}",
        trail[trail.len().saturating_sub(6)..]
            .iter()
            .map(|t| t.1.as_str())
            .collect::<Vec<_>>()
            .join("\n")
    ))
}

/// Distance to the goal at the last decision point.
fn trail_dist(trail: &[(f64, String)]) -> Option<f64> {
    trail.last().map(|t| t.0)
}

#[test]
fn issue13_launch_point_of_the_10_keyframe_map_is_not_a_fixed_point() {
    let start = PathPos {
        pos: EnuM::new(1148.2936981045104, 2860.2199367864055),
        seg: 2,
    };
    for errors in [[0.0], [1.0], [-1.0], [1.0 / 3.0], [-2.0 / 3.0]] {
        let legs = fly_stateless(&ISSUE13_KEYFRAMES, start, 2.862405226, &errors, true);
        assert!(legs.is_ok(), "errors {errors:?}: {legs:?}");
    }
}

/// Maps with duplicate keyframes, collinear runs and rays through vertices (a coarse grid),
/// or uniform floats; scaled to kilometres.
fn map_strategy() -> impl Strategy<Value = Vec<[f64; 2]>> {
    let grid_pts = (2usize..14, 3u32..25).prop_flat_map(|(n, grid)| {
        prop::collection::vec((0..grid, 0..grid), n)
            .prop_map(|v| v.into_iter().map(|(x, y)| [x as f64, y as f64]).collect())
    });
    let float_pts = (2usize..40).prop_flat_map(|n| {
        prop::collection::vec((0.0..100.0f64, 0.0..100.0f64), n)
            .prop_map(|v| v.into_iter().map(|(x, y)| [x, y]).collect())
    });
    let shape = prop_oneof![1 => grid_pts, 2 => float_pts];
    let scale = prop_oneof![Just(1.0), Just(50.0)];
    (shape, scale).prop_map(|(pts, k): (Vec<[f64; 2]>, f64)| {
        pts.into_iter().map(|p| [p[0] * k, p[1] * k]).collect()
    })
}

/// The heading errors the planner's progress rule is checked at, as fractions of alpha
/// (`costed::SAMPLES` = 7, evenly spaced, extremes included).
fn sampled_error() -> impl Strategy<Value = f64> {
    (-3i32..=3).prop_map(|k| f64::from(k) / 3.0)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 300, ..ProptestConfig::default() })]

    /// A client that ignores `then_direction` arrives within the leg cap, whatever the
    /// heading errors, and no follow leg has zero length.
    #[test]
    fn a_client_ignoring_then_direction_arrives(
        keyframes in map_strategy(),
        alpha_deg in prop_oneof![Just(0.05f64.atan().to_degrees()), 0.5..30.0f64],
        errors in prop::collection::vec(prop_oneof![Just(-1.0), Just(1.0), Just(0.0), -1.0..=1.0f64], 1..20),
    ) {
        let n = keyframes.len();
        let start = PathPos {
            pos: EnuM::new(keyframes[n - 1][0], keyframes[n - 1][1]),
            seg: n - 2,
        };
        let r = fly_stateless(&keyframes, start, alpha_deg, &errors, false);
        prop_assert!(r.is_ok(), "{}", r.unwrap_err());
    }

    /// At the heading errors the progress rule samples, no answer of a stateless homing
    /// takes the vehicle farther from the goal than it was when it asked. (Between samples a
    /// landing may lie a little farther: the rule is checked at the samples only.)
    #[test]
    fn a_stateless_homing_never_recedes_at_sampled_errors(
        keyframes in map_strategy(),
        alpha_deg in prop_oneof![Just(0.05f64.atan().to_degrees()), 0.5..30.0f64],
        errors in prop::collection::vec(sampled_error(), 1..20),
    ) {
        let n = keyframes.len();
        let start = PathPos {
            pos: EnuM::new(keyframes[n - 1][0], keyframes[n - 1][1]),
            seg: n - 2,
        };
        let r = fly_stateless(&keyframes, start, alpha_deg, &errors, true);
        prop_assert!(r.is_ok(), "{}", r.unwrap_err());
    }
}

/// Found by [`a_client_ignoring_then_direction_arrives`] before the fix: a shortcut lands
/// on edge 2, whose re-plan is a launch farther from the goal, whose re-plan (without its
/// `then_direction`) is a shortcut back to edge 2, and so on: no arrival within the leg cap.
#[test]
fn stateless_launch_loop_on_a_6_keyframe_map_at_16_56_deg() {
    let keyframes = [
        [2375.969582588074, 1608.6993355072714],
        [4606.617780689624, 2425.6705744484225],
        [3511.254359519052, 3446.616699280205],
        [864.7371426528327, 1930.613032418467],
        [4328.5558403986815, 1213.291419686099],
        [75.58620042867527, 2179.2921431914083],
    ];
    let start = PathPos {
        pos: EnuM::new(keyframes[5][0], keyframes[5][1]),
        seg: 4,
    };
    for errors in [[-1.0], [0.0], [1.0]] {
        let legs = fly_stateless(&keyframes, start, 16.5598088540165, &errors, false);
        assert!(legs.is_ok(), "errors {errors:?}: {legs:?}");
    }
}
