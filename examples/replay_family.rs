//! Replays one homing of a study family with a constant heading-error fraction, printing legs.
//! `cargo run --release --example replay_family -- FAMILY SEED VERTICES FRACTION [STRATEGY]`
use ::homeward::planner::flight::first_crossing;
use ::homeward::planner::{DriftBound, Leg, MappedPath, Strategy};
use ::homeward::study::{GraphFamily, family_graph};

fn main() {
    let a: Vec<String> = std::env::args().collect();
    let fam = GraphFamily::parse(&a[1]).expect("family");
    let seed: u64 = a[2].parse().expect("seed");
    let n: usize = a[3].parse().expect("vertices");
    let frac: f64 = a[4].parse().expect("fraction");
    let strategy: Strategy = a
        .get(5)
        .map_or("homeward", String::as_str)
        .parse()
        .expect("strategy");
    let map = MappedPath::new(family_graph(fam, seed, 0, n, 500.0)).expect("map");
    let drift = DriftBound::from_ratio(0.05).expect("drift");
    let g = map.goal();
    let mut at = map.end();
    for leg in 0..400 {
        let st = strategy.step(&map, &at, drift).expect("step");
        println!(
            "{leg}: at ({:.2},{:.2}) seg {} dist {:.2} -> {:?} {}",
            at.pos.x - g.x,
            at.pos.y - g.y,
            at.seg,
            at.pos.dist(g),
            st.case,
            match &st.leg {
                Leg::Follow { waypoints, end } => format!(
                    "follow {} to ({:.2},{:.2}) then {:?}",
                    waypoints.len(),
                    end.pos.x - g.x,
                    end.pos.y - g.y,
                    st.then.is_some()
                ),
                l => format!("{l:?}"),
            }
        );
        match st.leg {
            Leg::Arrived => break,
            Leg::Follow { end, .. } => {
                at = end;
                if let Some(d) = st.then {
                    at = first_crossing(&map, &at, d.rotated(frac * drift.alpha_rad()))
                        .expect("crossing")
                        .at;
                }
            }
            Leg::Shortcut { direction } => {
                at = first_crossing(&map, &at, direction.rotated(frac * drift.alpha_rad()))
                    .expect("crossing")
                    .at
            }
        }
    }
}
