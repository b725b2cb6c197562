//! Planning-step latency on random-walk flight paths of 10 to 100 000 keyframes, from the
//! GPS-loss point at the end of the path (the paper's strategy), plus the crossing search a
//! flown shortcut needs, in the line model and with a 5 m footprint corridor, and the
//! corridor's safety check. Run: `cargo bench --bench planner`.

use criterion::{BenchmarkId, Criterion, black_box, criterion_group, criterion_main};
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

criterion_group!(benches, bench_step);
criterion_main!(benches);
