//! Tuning experiments for the homeward strategy: ratio quantiles for parameter sets.
//! `cargo run --release --example tune -- VERTICES SIDE_M SEED GRAPHS RUNS ACCEPT RATIO LAUNCH AIMS`
//! (ACCEPT 0 flies the paper's strategy instead). Heading errors per graph from seed 1000 + graph.
use ::homeward::planner::costed::{Params, step_with};
use ::homeward::planner::flight::first_crossing;
use ::homeward::planner::*;
use ::homeward::study::*;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;
fn main() {
    let a: Vec<String> = std::env::args().collect();
    let (n, side, seed, graphs, runs): (usize, f64, u64, usize, usize) = (
        a[1].parse().unwrap(),
        a[2].parse().unwrap(),
        a[3].parse().unwrap(),
        a[4].parse().unwrap(),
        a[5].parse().unwrap(),
    );
    let p = Params {
        accept_ratio: a[6].parse().unwrap(),
        shortcut_ratio_estimate: a[7].parse().unwrap(),
        launch_points: a[8].parse().unwrap(),
        aim_nodes: a[9].parse().unwrap(),
        ..Params::default()
    };
    let drift = DriftBound::from_ratio(0.05).unwrap();
    let t = std::time::Instant::now();
    let mut ratios: Vec<(f64, usize)> = (0..graphs)
        .into_par_iter()
        .map(|g| {
            let pts = random_graph(seed, g, n, side);
            let map = MappedPath::new(pts.clone()).unwrap();
            let direct = pts[0].dist(pts[n - 1]);
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1000 + g as u64);
            let mut sum = 0.0;
            for _ in 0..runs {
                let mut at = map.end();
                let mut d = 0.0;
                for _ in 0..2000 {
                    let st = if p.accept_ratio > 0.0 {
                        step_with(&map, &at, drift, ::homeward::planner::Footprint::LINE, &p)
                            .unwrap()
                    } else {
                        Strategy::Paper.step(&map, &at, drift).unwrap()
                    };
                    match st.leg {
                        Leg::Arrived => break,
                        Leg::Follow { waypoints, end } => {
                            let mut l = at.pos;
                            for w in waypoints {
                                d += l.dist(w);
                                l = w;
                            }
                            at = end;
                        }
                        Leg::Shortcut { direction } => {
                            let e = rng.gen_range(-drift.alpha_rad()..=drift.alpha_rad());
                            let c = first_crossing(&map, &at, direction.rotated(e)).expect("safe");
                            d += c.dist_m;
                            at = c.at;
                        }
                    }
                }
                sum += d;
            }
            (sum / runs as f64 / direct, g)
        })
        .collect();
    ratios.sort_by(|a, b| a.0.total_cmp(&b.0));
    let worst: Vec<usize> = ratios.iter().rev().take(5).map(|r| r.1).collect();
    let ratios: Vec<f64> = ratios.iter().map(|r| r.0).collect();
    println!(
        "{:?} -> p50 {:.4} p95 {:.4} p99 {:.4} max {:.3} in {:.1?} worst {:?}",
        &a[6..],
        quantile(&ratios, 0.5),
        quantile(&ratios, 0.95),
        quantile(&ratios, 0.99),
        ratios.last().unwrap(),
        t.elapsed(),
        worst
    );
}
