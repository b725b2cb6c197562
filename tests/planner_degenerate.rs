//! Degenerate geometry: each case gives a correct leg or a typed error, never a panic, and
//! the homing loop arrives, safely at both drift extremes. Named after the case.

use homeward::planner::flight::first_crossing;
use homeward::planner::{Case, DriftBound, EnuM, Leg, MappedPath, PlanError, Strategy};
use homeward::study::{fly_home_with, random_graph};

fn p(x: f64, y: f64) -> EnuM {
    EnuM::new(x, y)
}

fn drift() -> DriftBound {
    DriftBound::from_ratio(0.05).expect("5 % is a valid drift")
}

/// Flies home with the heading error alternating between the extremes, checking every
/// shortcut at -alpha, 0 and +alpha first. Returns (distance flown, legs).
fn fly_extremes(pts: Vec<EnuM>) -> (f64, usize) {
    let map = MappedPath::new(pts).expect("valid map");
    let alpha = drift().alpha_rad();
    // Check safety of every shortcut on the way, whichever extreme is flown.
    for flip in [1.0, -1.0] {
        let mut at = map.end();
        for _ in 0..500 {
            let step = Strategy::Paper.step(&map, &at, drift()).expect("a leg");
            match step.leg {
                Leg::Arrived => break,
                Leg::Follow { end, .. } => at = end,
                Leg::Shortcut { direction } => {
                    for e in [-alpha, 0.0, alpha] {
                        assert!(
                            first_crossing(&map, &at, direction.rotated(e)).is_some(),
                            "miss at {e} from {at:?}"
                        );
                    }
                    at = first_crossing(&map, &at, direction.rotated(flip * alpha))
                        .expect("crossing")
                        .at;
                }
            }
        }
    }
    let mut sign = 1.0;
    let out = fly_home_with(&map, map.end(), Strategy::Paper, drift(), || {
        sign = -sign;
        sign * alpha
    })
    .expect("arrives");
    (out.dist_m, out.legs)
}

#[test]
fn duplicate_keyframes() {
    let (d, _) = fly_extremes(vec![
        p(0., 0.),
        p(0., 0.),
        p(40., 0.),
        p(40., 0.),
        p(40., 50.),
        p(40., 50.),
        p(0., 60.),
    ]);
    assert!(d >= 60.0 - 1e-9);
}

#[test]
fn collinear_path_is_a_direct_connection() {
    let map = MappedPath::new(vec![p(0., 0.), p(10., 0.), p(20., 0.), p(30., 0.)]).expect("map");
    let step = Strategy::Paper
        .step(&map, &map.end(), drift())
        .expect("leg");
    assert_eq!(step.case, Case::Direct);
    assert_eq!(
        step.leg,
        Leg::Follow {
            waypoints: vec![p(20., 0.), p(10., 0.), p(0., 0.)],
            end: homeward::planner::PathPos {
                pos: p(0., 0.),
                seg: 0
            }
        }
    );
}

#[test]
fn path_folded_back_onto_itself() {
    // Out east and back west over the same line; the start lies on the first edge too.
    let (d, _) = fly_extremes(vec![p(0., 0.), p(30., 0.), p(10., 0.)]);
    assert!(d <= 50.0 + 1e-9, "{d}");
}

#[test]
fn zero_length_edges_only() {
    let (map, at) =
        MappedPath::with_gps_loss_point(vec![p(5., 5.), p(5., 5.)], p(5., 5.)).expect("map");
    assert_eq!(
        Strategy::Paper.step(&map, &at, drift()).expect("leg").leg,
        Leg::Arrived
    );
}

#[test]
fn position_at_the_goal() {
    let (map, at) =
        MappedPath::with_gps_loss_point(vec![p(0., 0.), p(10., 0.), p(10., 10.)], p(0., 0.))
            .expect("map");
    assert_eq!(
        Strategy::Paper.step(&map, &at, drift()).expect("leg").leg,
        Leg::Arrived
    );
}

#[test]
fn path_through_the_goal_again() {
    let (d, _) = fly_extremes(vec![p(0., 0.), p(50., 50.), p(-50., -50.), p(60., -40.)]);
    assert!(d.is_finite());
}

#[test]
fn coordinates_of_a_million_metres() {
    for i in 0..20 {
        let pts = random_graph(11, i, 10, 500.0);
        let (d0, _) = fly_extremes(pts.clone());
        let shifted: Vec<EnuM> = pts.iter().map(|&q| q + p(1e6, -1e6)).collect();
        let (d1, _) = fly_extremes(shifted);
        // Same problem up to rounding of the shifted coordinates.
        assert!((d1 - d0).abs() <= 1e-3 * d0, "graph {i}: {d0} vs {d1}");
    }
}

#[test]
fn missions_of_a_few_millimetres() {
    for i in 0..20 {
        let pts: Vec<EnuM> = random_graph(12, i, 10, 500.0)
            .iter()
            .map(|&q| q * 1e-5)
            .collect();
        let (d, _) = fly_extremes(pts.clone());
        let far: Vec<EnuM> = pts.iter().map(|&q| q + p(1e6, 1e6)).collect();
        let (d_far, _) = fly_extremes(far);
        assert!(d > 0.0 && d_far > 0.0 && d < 0.05, "graph {i}: {d} {d_far}");
    }
}

#[test]
fn bad_input_gives_typed_errors() {
    assert_eq!(MappedPath::new(vec![]).unwrap_err(), PlanError::EmptyMap);
    assert!(matches!(
        MappedPath::new(vec![p(f64::INFINITY, 0.)]),
        Err(PlanError::BadCoordinate { .. })
    ));
    assert!(matches!(
        MappedPath::with_gps_loss_point(vec![], p(0., 0.)),
        Err(PlanError::EmptyMap)
    ));
    assert!(matches!(
        DriftBound::from_deg(f64::NAN),
        Err(PlanError::BadAlpha { .. })
    ));
    assert!(matches!(
        DriftBound::from_deg(90.0),
        Err(PlanError::BadAlpha { .. })
    ));
    assert!(matches!(
        "nope".parse::<Strategy>(),
        Err(PlanError::UnknownStrategy(_))
    ));
}

/// Found by `study_families_arrive_safely`: an orbit flown 1.5 turns crosses itself; with the
/// heading error always at -alpha the paper's legs zigzag between the two crossing edges in
/// ever smaller steps towards the junction (312 legs). The progress rule stops the creep.
#[test]
fn orbit_junction_creep_regression() {
    use homeward::study::{GraphFamily, family_graph};
    let map = MappedPath::new(family_graph(
        GraphFamily::Orbit,
        4593382715518930004,
        0,
        27,
        500.0,
    ))
    .expect("map");
    let alpha = drift().alpha_rad();
    let out =
        fly_home_with(&map, map.end(), Strategy::Homeward, drift(), || -alpha).expect("arrives");
    assert!(out.legs <= 100, "{} legs", out.legs);
}

/// The fleet benchmark's polygon mission 1016 (`scripts/bench-homing`, seed 1, run 16): the
/// daemon's request after a fix 19.6 m from home. The planner answered a launch 6 cm from
/// home with a committed shortcut, which the vehicle flew 151 m away from home before the
/// drift bound tripped. No launch point may lie that close to the goal.
#[test]
fn no_launch_next_to_the_goal_polygon_1016() {
    let req = include_str!("data/plan-request-polygon-1016.json");
    let answer: serde_json::Value =
        serde_json::from_str(&homeward::plan_service::answer(req.trim())).expect("JSON answer");
    assert!(answer.get("error").is_none(), "{answer}");
    if answer["case"] == "launch" {
        let last = answer["waypoints"]
            .as_array()
            .and_then(|w| w.last())
            .and_then(|p| p.as_array())
            .expect("waypoints");
        let (x, y) = (
            last[0].as_f64().unwrap_or(0.0),
            last[1].as_f64().unwrap_or(0.0),
        );
        assert!(
            x.hypot(y) >= 5.0,
            "launch {:.2} m from home: {answer}",
            x.hypot(y)
        );
    }
}
