//! Vision against small sequences of the SITL camera renderer (rendered once into the
//! cargo target's temporary directory and reused; ~1 min the first time).

use homeward::vision::camera::CameraModel;
use homeward::vision::config::VisionConfig;
use homeward::vision::eval::{InputErrors, RelocRun, load_truth, map_leg, run_reloc, run_vo};
use homeward::vision::keyframes::{KeyframeMap, OrbExtractor};
use homeward::vision::reloc::{Outcome, Prior, Rejection, Relocalizer};
use homeward::vision::source::{FrameSource, ImageDirSource, SitlStreamSource};
use homeward::vision::vo::VisualOdometry;
use opencv::prelude::*;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The quick scenario set (vo0, map0, cross0), rendered once.
fn scenarios() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("vision-quick");
        let st = Command::new("python3")
            .arg(root().join("benches/vision_scenarios.py"))
            .arg(&dir)
            .arg("--quick")
            .stdout(Stdio::null())
            .status()
            .expect("python3");
        assert!(st.success(), "rendering the scenarios failed");
        dir
    })
}

#[test]
fn image_directory_replays_every_frame_with_its_timestamp() {
    let dir = scenarios().join("vo0");
    let truth = load_truth(&dir.join("truth.jsonl")).unwrap();
    let mut src = ImageDirSource::open(&dir).unwrap();
    assert_eq!(src.len(), truth.len());
    let mut last = 0;
    let mut n = 0;
    while let Some(f) = src.next_frame().unwrap() {
        assert_eq!(f.t_us, truth[&f.seq].t_us);
        assert!(f.t_us > last);
        last = f.t_us;
        assert_eq!(
            (f.image.cols(), f.image.rows(), f.image.channels()),
            (640, 480, 1)
        );
        n += 1;
    }
    assert_eq!(n, truth.len());
}

#[test]
fn odometry_follows_a_rendered_leg_within_the_drift_target() {
    let cfg = VisionConfig::sitl_default();
    let r = run_vo(&scenarios().join("vo0"), &cfg, InputErrors::default()).unwrap();
    assert!(r.path_m > 70.0, "{r:?}");
    // Target: 2 % mean; one short leg gets some slack, but not an order of magnitude.
    assert!(r.drift_pct < 3.0, "{r:?}");
    assert_eq!(r.lost, 0, "{r:?}");
    // A 5 % height error must show as ~5 % of scale error: the metric scale really comes
    // from the height.
    let bad = InputErrors {
        height_scale_error: 0.05,
        ..InputErrors::default()
    };
    let r = run_vo(&scenarios().join("vo0"), &cfg, bad).unwrap();
    assert!(r.drift_pct > 3.5 && r.drift_pct < 6.5, "{r:?}");
}

#[test]
fn an_odometry_step_no_vehicle_flies_is_refused() {
    // One frame of the leg gets a roll 5 deg off (as a frame matched to the wrong attitude
    // sample in a hard turn): projected with it, the ground moves about 3.5 m at 40 m, in
    // 1/15 s, and a reference started on it would keep the error. The odometry must coast
    // over it, not jump (PX4 SIH, 2026-12-22: a 14 m jump in 0.4 s left the homing 13 m
    // off). (At 15 deg the tracks disagree and the frame is simply lost.)
    let cfg = VisionConfig::sitl_default();
    let dir = scenarios().join("vo0");
    let truth = load_truth(&dir.join("truth.jsonl")).unwrap();
    let mut src = ImageDirSource::open(&dir).unwrap();
    let cam = CameraModel::new(&cfg.camera).unwrap();
    let mut vo: Option<VisualOdometry> = None;
    let (mut n, mut refused, mut worst_jump_m) = (0usize, 0usize, 0.0f64);
    let mut prev: Option<[f64; 2]> = None;
    while let Some(f) = src.next_frame().unwrap() {
        let Some(t) = truth.get(&f.seq) else { continue };
        let vo = vo.get_or_insert_with(|| VisualOdometry::new(cfg.vo.clone(), cam.clone(), t.xy()));
        let mut pose = t.pose();
        if n == 40 {
            pose.attitude.roll += 5f64.to_radians();
        }
        let step = vo.process(&f.image, &pose).unwrap();
        refused += usize::from(step.implausible);
        if let Some(p) = prev {
            worst_jump_m =
                worst_jump_m.max((p[0] - step.position_m[0]).hypot(p[1] - step.position_m[1]));
        }
        prev = Some(step.position_m);
        n += 1;
    }
    assert!(n > 60, "{n} frames");
    assert!(
        refused >= 1,
        "the step was not refused (worst jump {worst_jump_m:.2} m)"
    );
    assert!(
        worst_jump_m < 2.0,
        "worst frame-to-frame jump {worst_jump_m:.2} m"
    );
    // The rest of the leg is still tracked within the drift target.
    let r = run_vo(&dir, &cfg, InputErrors::default()).unwrap();
    assert_eq!(r.lost, 0, "{r:?}");
}

#[test]
fn a_crossing_relocalizes_accurately_and_the_gate_rejects_a_far_estimate() {
    let cfg = VisionConfig::sitl_default();
    let cam = CameraModel::new(&cfg.camera).unwrap();
    let mut map = KeyframeMap::new(cfg.map.clone());
    let mut orb = OrbExtractor::new(cfg.map.features, cam.clone()).unwrap();
    let path_m = map_leg(&scenarios().join("map0"), &cfg, &mut map, &mut orb).unwrap();
    assert!(map.len() >= 4, "{} keyframes over {path_m} m", map.len());
    let mib_per_km = map.bytes() as f64 / 1_048_576.0 / (path_m / 1000.0);
    assert!(mib_per_km < 2.0, "{mib_per_km} MiB/km");

    let mut reloc = Relocalizer::new(
        cfg.reloc.clone(),
        OrbExtractor::new(cfg.map.features, cam).unwrap(),
    );
    let run = RelocRun {
        prior_offset_m: [3.0, -2.0],
        since_fix0_m: 150.0,
        query_every: 3,
        apply_fixes: true,
        errors: Default::default(),
    };
    let q = run_reloc(&scenarios().join("cross0"), &cfg, &map, &mut reloc, run).unwrap();
    let eligible = q.iter().filter(|r| r.eligible).count();
    let good: Vec<f64> = q
        .iter()
        .filter(|r| r.eligible)
        .filter_map(|r| r.err_m)
        .collect();
    assert!(eligible >= 5, "{q:?}");
    assert!(
        good.len() * 10 >= eligible * 8,
        "recall {} / {eligible}",
        good.len()
    );
    assert!(good.iter().all(|&e| e < 1.5), "{good:?}");
    assert!(
        q.iter().filter_map(|r| r.err_m).all(|e| e < 3.0),
        "a false fix: {q:?}"
    );

    // The same frames with the estimate 25 m off and a fresh fix (gate 3 m): the match
    // verifies, but outside the drift bound, so it must be refused.
    let dir = scenarios().join("cross0");
    let truth = load_truth(&dir.join("truth.jsonl")).unwrap();
    let mut src = ImageDirSource::open(&dir).unwrap();
    let (mut outside, mut fixes) = (0, 0);
    while let Some(f) = src.next_frame().unwrap() {
        let t = truth[&f.seq];
        if f.seq % 5 != 0 {
            continue;
        }
        let prior = Prior {
            estimate_m: [t.x_e_m + 25.0, t.y_n_m],
            since_fix_m: 0.0,
        };
        match reloc.query(&map, &f.image, &t.pose(), &prior).unwrap() {
            Outcome::Fix(_) => fixes += 1,
            Outcome::Rejected(Rejection::OutsideGate {
                distance_m, gate_m, ..
            }) => {
                assert!(
                    distance_m > gate_m && (distance_m - 25.0).abs() < 2.0,
                    "{distance_m}"
                );
                outside += 1;
            }
            Outcome::Rejected(_) => {}
        }
    }
    assert_eq!(fixes, 0);
    assert!(outside >= 3, "the gate never had to act: {outside}");
}

#[test]
fn sitl_stream_delivers_the_rendered_frames_in_order() {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("vision-stream");
    std::fs::create_dir_all(&dir).unwrap();
    let truth_path = dir.join("truth.jsonl");
    let mut child = Command::new("python3")
        .arg(root().join("sitl/camera_renderer.py"))
        .args([
            "--leg",
            "straight",
            "--length-m",
            "8",
            "--height-m",
            "40",
            "--speed-m-s",
            "8",
        ])
        .args([
            "--rate-hz",
            "20",
            "--tcp-port",
            "0",
            "--wait-client-s",
            "20",
            "--log-level",
            "WARNING",
        ])
        .arg("--truth-out")
        .arg(&truth_path)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("python3");
    let stdout = child.stdout.take().unwrap();
    let mut lines = BufReader::new(stdout).lines();
    let deadline = Instant::now() + Duration::from_secs(30);
    let mut port = None;
    while Instant::now() < deadline {
        let Some(Ok(line)) = lines.next() else { break };
        let v: serde_json::Value = serde_json::from_str(&line).unwrap_or_default();
        if v["event"] == "listening" {
            port = v["tcp_port"].as_u64();
            break;
        }
    }
    let Some(port) = port else {
        child.kill().ok();
        panic!("no listening event");
    };
    let mut src =
        SitlStreamSource::connect(&format!("127.0.0.1:{port}"), Duration::from_secs(5)).unwrap();
    let mut got = Vec::new();
    while let Some(f) = src.next_frame_timeout(Duration::from_secs(10)).unwrap() {
        assert_eq!((f.image.cols(), f.image.rows()), (640, 480));
        got.push((f.seq, f.t_us));
    }
    child.wait().ok();
    let truth = load_truth(&truth_path).unwrap();
    assert!(got.len() >= 15, "{got:?}");
    for (seq, t) in &got {
        assert_eq!(truth[seq].t_us, *t);
    }
    assert!(got.windows(2).all(|w| w[1].0 > w[0].0 && w[1].1 > w[0].1));
    assert_eq!(src.protocol_errors(), 0);
}

/// Replays `map0` with GPS, then `cross0` without, feeding each frame's pose to the
/// VisionSource just before handing the frame over; before the first outage frame it waits
/// until the test has called `begin_outage`.
struct Replay {
    frames: Vec<(PathBuf, bool)>,
    inner: Option<(
        ImageDirSource,
        std::collections::HashMap<u64, homeward::vision::eval::TruthRow>,
        bool,
    )>,
    feed: Option<homeward::vision::position_source::PoseFeed>,
    at_outage: std::sync::mpsc::Sender<homeward::vision::eval::TruthRow>,
    go: std::sync::mpsc::Receiver<()>,
    /// Frames of the outage leg (seq from its first frame) that the camera drops: their
    /// poses still arrive, the images do not.
    drop_outage: std::ops::Range<u64>,
    /// First seq of the leg being replayed.
    leg_first_seq: u64,
}

impl FrameSource for Replay {
    fn describe(&self) -> String {
        "replay".into()
    }
    fn next_frame(
        &mut self,
    ) -> Result<Option<homeward::vision::source::Frame>, homeward::vision::VisionError> {
        use homeward::vision::position_source::PoseSample;
        loop {
            if self.inner.is_none() {
                if self.frames.is_empty() {
                    return Ok(None);
                }
                let (dir, gps) = self.frames.remove(0);
                let truth = load_truth(&dir.join("truth.jsonl"))?;
                self.inner = Some((ImageDirSource::open(&dir)?, truth, gps));
                let first = truth_first(&self.inner.as_ref().unwrap().1);
                self.leg_first_seq = first.seq;
                if !gps {
                    self.at_outage.send(first).ok();
                    self.go.recv().ok();
                }
            }
            let (src, truth, gps) = self.inner.as_mut().unwrap();
            match src.next_frame()? {
                None => self.inner = None,
                Some(f) => {
                    let t = truth[&f.seq];
                    let p = t.pose();
                    if let Some(feed) = &self.feed {
                        feed.send(PoseSample {
                            t_us: t.t_us,
                            daemon_s: t.t_us as f64 * 1e-6,
                            attitude: p.attitude,
                            height_m: p.height_m,
                            alt_m: p.alt_m,
                            gps_m: gps.then(|| homeward::planner::EnuM::new(t.x_e_m, t.y_n_m)),
                        });
                    }
                    if !*gps && self.drop_outage.contains(&(f.seq - self.leg_first_seq)) {
                        continue;
                    }
                    return Ok(Some(f));
                }
            }
        }
    }
}

fn truth_first(
    t: &std::collections::HashMap<u64, homeward::vision::eval::TruthRow>,
) -> homeward::vision::eval::TruthRow {
    *t.values().min_by_key(|r| r.seq).unwrap()
}

type TruthByT = std::collections::HashMap<u64, homeward::vision::eval::TruthRow>;

/// Maps `map0` with GPS, then flies `cross0` without (begun 4 m off), the camera dropping
/// the outage frames `drop`; returns the outputs, the counters and the truth by time.
fn fly_outage(
    drop: std::ops::Range<u64>,
) -> (
    Vec<homeward::daemon::estimator::Output>,
    homeward::vision::position_source::VisionStats,
    TruthByT,
) {
    use homeward::daemon::estimator::PositionSource;
    use homeward::vision::position_source::VisionSource;
    let (at_tx, at_rx) = std::sync::mpsc::channel();
    let (go_tx, go_rx) = std::sync::mpsc::channel();
    let (feed_tx, feed_rx) = std::sync::mpsc::channel();
    // The replay needs the feed, which exists only once the source has started: hand it
    // over through a channel on the first call.
    struct Late(
        Replay,
        std::sync::mpsc::Receiver<homeward::vision::position_source::PoseFeed>,
    );
    impl FrameSource for Late {
        fn describe(&self) -> String {
            self.0.describe()
        }
        fn next_frame(
            &mut self,
        ) -> Result<Option<homeward::vision::source::Frame>, homeward::vision::VisionError>
        {
            if self.0.feed.is_none() {
                self.0.feed = self.1.recv().ok();
            }
            self.0.next_frame()
        }
    }
    let replay = Replay {
        frames: vec![
            (scenarios().join("map0"), true),
            (scenarios().join("cross0"), false),
        ],
        inner: None,
        feed: None,
        at_outage: at_tx,
        go: go_rx,
        drop_outage: drop,
        leg_first_seq: 0,
    };
    let (mut vs, feed) = VisionSource::start(
        VisionConfig::sitl_default(),
        Box::new(Late(replay, feed_rx)),
    )
    .unwrap();
    feed_tx.send(feed).unwrap();
    let first = at_rx
        .recv_timeout(Duration::from_secs(120))
        .expect("mapping finished");
    assert!(vs.poll(0.0).is_empty(), "no output while GPS is good");
    // GPS lost at the crossing leg's first frame; the last good position is 4 m off.
    let at = homeward::planner::EnuM::new(first.x_e_m + 3.0, first.y_n_m - 2.6);
    vs.begin_outage(at, first.t_us as f64 * 1e-6, first.t_us as f64 * 1e-6);
    go_tx.send(()).unwrap();
    let deadline = Instant::now() + Duration::from_secs(120);
    let mut out = Vec::new();
    while vs.running() && Instant::now() < deadline {
        out.extend(vs.poll(0.0));
        std::thread::sleep(Duration::from_millis(20));
    }
    out.extend(vs.poll(0.0));
    let stats = vs.last_stats;
    vs.join().unwrap();
    let truth = load_truth(&scenarios().join("cross0").join("truth.jsonl")).unwrap();
    let by_t: TruthByT = truth.values().map(|r| (r.t_us, *r)).collect();
    (out, stats, by_t)
}

fn split_outputs(
    out: &[homeward::daemon::estimator::Output],
) -> (
    Vec<homeward::daemon::estimator::Estimate>,
    Vec<homeward::daemon::estimator::Estimate>,
) {
    use homeward::daemon::estimator::Output;
    let fixes = out
        .iter()
        .filter_map(|o| match o {
            Output::Fix(f) => Some(*f),
            _ => None,
        })
        .collect();
    let ests = out
        .iter()
        .filter_map(|o| match o {
            Output::Estimate(e) => Some(*e),
            _ => None,
        })
        .collect();
    (ests, fixes)
}

#[test]
fn vision_source_maps_with_gps_then_estimates_and_fixes_during_the_outage() {
    let (out, stats, by_t) = fly_outage(0..0);
    assert!(stats.keyframes >= 4, "{stats:?}");
    assert_eq!(stats.gaps, 0);
    let err = |e: &homeward::daemon::estimator::Estimate| {
        let t = by_t[&((e.time_s * 1e6).round() as u64)];
        (e.position.x - t.x_e_m).hypot(e.position.y - t.y_n_m)
    };
    let (ests, fixes) = split_outputs(&out);
    assert!(ests.len() > 50, "{} estimates", ests.len());
    // A fix names the vision keyframe it matched (for the flight record); odometry none.
    assert!(fixes.iter().all(|f| f.matched_keyframe.is_some()));
    assert!(ests.iter().all(|e| e.matched_keyframe.is_none()));
    assert!(!fixes.is_empty(), "no fix: {stats:?}");
    for f in &fixes {
        assert!(err(f) < 1.5, "fix {f:?} is {} m off", err(f));
        assert_eq!(f.since_fix_m, 0.0);
    }
    // Before the first fix the estimate carries the 4 m start error; after it, the error
    // is that of the fix plus the odometry's.
    let t_fix = fixes[0].time_s;
    let before = ests
        .iter()
        .filter(|e| e.time_s < t_fix)
        .map(&err)
        .fold(0.0, f64::max);
    let after = ests
        .iter()
        .filter(|e| e.time_s > t_fix)
        .map(&err)
        .fold(0.0, f64::max);
    assert!(before > 3.0 && after < 2.0, "before {before} after {after}");
    // The uncertainty grows with distance between fixes.
    let s: Vec<f64> = ests
        .iter()
        .filter(|e| e.time_s < t_fix)
        .map(|e| e.sigma_m)
        .collect();
    assert!(
        s.windows(2).all(|w| w[1] >= w[0]) && s.last() > s.first(),
        "{s:?}"
    );
}

#[test]
fn a_camera_gap_in_the_outage_is_coasted_across_not_frozen() {
    // The camera drops 1.2 s of frames early in the outage leg (before any fix), while the
    // poses go on: the odometry restarts after the gap, and the estimate must coast across
    // it on the last velocity (frozen, it would fall ~10 m behind) and count the distance.
    // 15 frames/s: frames 8..26 are 0.53-1.73 s into the leg.
    let (out, stats, by_t) = fly_outage(8..26);
    assert!(stats.gaps >= 1, "{stats:?}");
    let (ests, fixes) = split_outputs(&out);
    let err = |e: &homeward::daemon::estimator::Estimate| {
        let t = by_t[&((e.time_s * 1e6).round() as u64)];
        (e.position.x - t.x_e_m).hypot(e.position.y - t.y_n_m)
    };
    let t_fix = fixes.first().map_or(f64::INFINITY, |f| f.time_s);
    // The gap's edges: the last estimate before it and the first after.
    let gap = ests
        .windows(2)
        .find(|w| w[1].time_s - w[0].time_s > 0.5)
        .expect("a gap in the estimates");
    assert!(
        gap[1].time_s < t_fix,
        "the gap must come before the first fix"
    );
    let (before, after) = (err(&gap[0]), err(&gap[1]));
    assert!(
        (after - before).abs() < 2.0,
        "error {before:.2} m before the gap, {after:.2} m after"
    );
    let flown = gap[1].since_fix_m - gap[0].since_fix_m;
    let dt = gap[1].time_s - gap[0].time_s;
    assert!(
        flown > 0.6 * 10.0 * dt.min(1.5),
        "counted {flown:.1} m over {dt:.2} s"
    );
    assert!(gap[1].sigma_m > gap[0].sigma_m);
}

/// A camera that delivers a grey frame every `every` (or blocks for `every` once and then
/// every time: a camera that hangs).
struct Ticking {
    every: Duration,
    seq: u64,
}

impl homeward::vision::source::FrameSource for Ticking {
    fn describe(&self) -> String {
        "ticking test camera".into()
    }
    fn next_frame(
        &mut self,
    ) -> Result<Option<homeward::vision::source::Frame>, homeward::vision::VisionError> {
        std::thread::sleep(self.every);
        self.seq += 1;
        let cam = &VisionConfig::sitl_default().camera;
        let image = opencv::core::Mat::new_rows_cols_with_default(
            cam.height_px as i32,
            cam.width_px as i32,
            opencv::core::CV_8UC1,
            opencv::core::Scalar::all(128.0),
        )
        .map_err(|e| homeward::vision::VisionError::Frame {
            reason: e.to_string(),
        })?;
        Ok(Some(homeward::vision::source::Frame {
            seq: self.seq,
            t_us: self.seq * 66_666,
            image,
        }))
    }
}

#[test]
fn stopping_the_vision_source_ends_its_thread_within_the_limit() {
    use homeward::daemon::estimator::PositionSource;
    use homeward::vision::position_source::VisionSource;
    // Streaming at 15 frames/s: the thread sees the closed command channel after the
    // frame in hand and ends.
    let (mut vs, _feed) = VisionSource::start(
        VisionConfig::sitl_default(),
        Box::new(Ticking {
            every: Duration::from_millis(66),
            seq: 0,
        }),
    )
    .unwrap();
    std::thread::sleep(Duration::from_millis(300));
    assert!(vs.running());
    let t0 = Instant::now();
    assert!(vs.shutdown(Duration::from_secs(2)));
    assert!(!vs.running());
    assert!(t0.elapsed() < Duration::from_secs(2));
    // A camera that hangs in its read for 3 s: the wait is bounded.
    let (mut hung, _feed) = VisionSource::start(
        VisionConfig::sitl_default(),
        Box::new(Ticking {
            every: Duration::from_secs(3),
            seq: 0,
        }),
    )
    .unwrap();
    std::thread::sleep(Duration::from_millis(100));
    let t0 = Instant::now();
    assert!(!hung.shutdown(Duration::from_millis(200)));
    assert!(t0.elapsed() < Duration::from_secs(1));
}
