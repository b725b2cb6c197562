//! Planning-step latency on random-walk flight paths of 10 to 100 000 keyframes, from the
//! GPS-loss point at the end of the path (the paper's strategy), plus the crossing search a
//! flown shortcut needs, in the line model and with a 5 m footprint corridor, and the
//! corridor's safety check, and the geometric map's culling at its default limit (50 000
//! keyframes culled to 45 000 in the control loop). Run: `cargo bench --bench planner`.

use criterion::{BenchmarkId, Criterion, black_box, criterion_group, criterion_main};
use homeward::daemon::map::{Keyframe, cull};
use homeward::geo::{Enu3M, LocalFrame};
use homeward::planner::corridor;
use homeward::planner::flight::{first_crossing, first_reloc};
use homeward::planner::{DriftBound, Leg, MappedPath, Strategy};
use homeward::study::random_walk_path;
use std::time::Duration;

fn bench_step(c: &mut Criterion) {
    let drift = DriftBound::from_ratio(0.05).expect("valid drift");
    let mut group = c.benchmark_group("paper_step_random_walk");
    for &n in &[10usize, 100, 1_000, 10_000, 100_000] {
        // 5 m between keyframes, heading changing up to 0.3 rad per keyframe.
        let map = MappedPath::new(random_walk_path(42, n, 5.0, 0.3)).expect("finite path");
        let start = map.end();
        if n >= 10_000 {
            group
                .sample_size(20)
                .measurement_time(Duration::from_secs(8));
        }
        group.bench_with_input(BenchmarkId::from_parameter(n), &n, |b, _| {
            b.iter(|| Strategy::Paper.step(black_box(&map), black_box(&start), drift))
        });
    }
    group.finish();

    let mut group = c.benchmark_group("first_crossing_random_walk");
    for &n in &[100usize, 10_000, 100_000] {
        let map = MappedPath::new(random_walk_path(42, n, 5.0, 0.3)).expect("finite path");
        let start = map.end();
        let Ok(step) = Strategy::Paper.step(&map, &start, drift) else {
            continue;
        };
        let Leg::Shortcut { direction } = step.leg else {
            continue;
        };
        group.bench_with_input(BenchmarkId::from_parameter(n), &n, |b, _| {
            b.iter(|| first_crossing(black_box(&map), black_box(&start), direction))
        });
    }
    group.finish();

    // The footprint corridor, w = 5 m (one keyframe spacing).
    let mut group = c.benchmark_group("first_reloc_w5_random_walk");
    for &n in &[100usize, 10_000] {
        let map = MappedPath::new(random_walk_path(42, n, 5.0, 0.3)).expect("finite path");
        let start = map.end();
        let Some(direction) = (map.goal() - start.pos).direction() else {
            continue;
        };
        group.bench_with_input(BenchmarkId::from_parameter(n), &n, |b, _| {
            b.iter(|| first_reloc(black_box(&map), black_box(&start), direction, 5.0))
        });
    }
    group.finish();
    let mut group = c.benchmark_group("corridor_closes_w5_random_walk");
    for &n in &[100usize, 10_000] {
        let map = MappedPath::new(random_walk_path(42, n, 5.0, 0.3)).expect("finite path");
        let start = map.end();
        let Some(direction) = (map.goal() - start.pos).direction() else {
            continue;
        };
        let half = drift.planning_half_angle_rad();
        group.bench_with_input(BenchmarkId::from_parameter(n), &n, |b, _| {
            b.iter(|| corridor::closes(black_box(&map), black_box(&start), direction, half, 5.0))
        });
    }
    group.finish();
}

fn bench_cull(c: &mut Criterion) {
    let home = homeward::geo::LatLonDeg {
        lat_deg: 47.4,
        lon_deg: 8.5,
        alt_m: 500.0,
    };
    let frame = LocalFrame::new(home);
    let keyframes = |pts: Vec<homeward::planner::EnuM>| -> Vec<Keyframe> {
        pts.into_iter()
            .map(|p| {
                let enu = Enu3M {
                    east_m: p.x,
                    north_m: p.y,
                    up_m: 30.0,
                };
                Keyframe {
                    wall_s: 0.0,
                    position: frame.to_geodetic(&enu),
                    enu,
                    roll_rad: 0.0,
                    pitch_rad: 0.0,
                    yaw_rad: 0.0,
                }
            })
            .collect()
    };
    let mut group = c.benchmark_group("map_cull_50001_to_45000");
    group.sample_size(10);
    // A wandering path (0.3 rad of heading change per keyframe) and a lawnmower survey.
    let walk = keyframes(random_walk_path(7, 50_001, 5.0, 0.3));
    let mower = keyframes(
        (0..50_001u32)
            .map(|i| {
                let (leg, j) = (i / 101, i % 101);
                let n = 5.0 * f64::from(j);
                homeward::planner::EnuM::new(
                    20.0 * f64::from(leg),
                    if leg % 2 == 0 { n } else { 500.0 - n },
                )
            })
            .collect(),
    );
    for (name, kfs) in [("random_walk", walk), ("lawnmower", mower)] {
        group.bench_function(name, |b| {
            b.iter_batched(
                || kfs.clone(),
                |mut k| {
                    cull(&mut k, 45_000, 5.0);
                    k.len()
                },
                criterion::BatchSize::LargeInput,
            )
        });
    }
    group.finish();
}

criterion_group!(benches, bench_step, bench_cull);
criterion_main!(benches);
