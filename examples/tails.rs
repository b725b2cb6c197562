//! Which planner decisions make the tail of Table 1? For each graph of a data set, fly the
//! runs and record whether any run used a goal-connected-but-not-close barrier.
use ::homeward::planner::flight::first_crossing;
use ::homeward::planner::*;
use ::homeward::study::*;
use rand::{Rng, SeedableRng};
fn main() {
    let a: Vec<String> = std::env::args().collect();
    let (n, side, seed): (usize, f64, u64) = (
        a[1].parse().unwrap(),
        a[2].parse().unwrap(),
        a[3].parse().unwrap(),
    );
    let drift = DriftBound::from_ratio(0.05).unwrap();
    let mut rows = vec![];
    for g in 0..1000 {
        let pts = random_graph(seed, g, n, side);
        let map = MappedPath::new(pts.clone()).unwrap();
        let direct = pts[0].dist(pts[n - 1]);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1000 + g as u64);
        let (mut sum, mut overshoot_legs, mut rotated_legs, mut legs) = (0.0, 0, 0, 0);
        for _ in 0..100 {
            let mut at = map.end();
            let mut d = 0.0;
            loop {
                let st = Strategy::Paper.step(&map, &at, drift).unwrap();
                legs += 1;
                if st.rotation_rad != 0.0 {
                    rotated_legs += 1;
                }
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
                        if let Some(b) = st.barrier {
                            if b.goal_connected && !b.close {
                                overshoot_legs += 1;
                            }
                        }
                        let e = rng.gen_range(-drift.alpha_rad()..=drift.alpha_rad());
                        let c = first_crossing(&map, &at, direction.rotated(e)).unwrap();
                        d += c.dist_m;
                        at = c.at;
                    }
                }
            }
            sum += d;
        }
        rows.push((
            sum / 100.0 / direct,
            overshoot_legs > 0,
            rotated_legs as f64 / legs as f64,
        ));
    }
    rows.sort_by(|a, b| a.0.total_cmp(&b.0));
    let p95 = rows[950].0;
    let tail: Vec<_> = rows.iter().filter(|r| r.0 >= p95).collect();
    let all_over = rows.iter().filter(|r| r.1).count();
    let tail_over = tail.iter().filter(|r| r.1).count();
    println!(
        "graphs with a goal-connected, not close barrier in some run: {all_over}/1000; in the top 5 %: {tail_over}/{}",
        tail.len()
    );
    // Ratio quantiles without those graphs
    let rest: Vec<f64> = rows.iter().filter(|r| !r.1).map(|r| r.0).collect();
    println!(
        "without them: n {} p50 {:.3} p95 {:.3} p99 {:.3}",
        rest.len(),
        quantile(&rest, 0.5),
        quantile(&rest, 0.95),
        quantile(&rest, 0.99)
    );
}
