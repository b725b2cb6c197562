//! [`VisionSource`]: the daemon's [`PositionSource`] made of the camera, the odometry, the
//! keyframe map and relocalization, all on one vision thread (never on the async runtime).
//!
//! Inputs: frames from a [`FrameSource`] (read by the thread), and poses fed by the daemon
//! through [`PoseFeed`] (attitude, height above ground, and the GPS position while it is
//! good), stamped on the autopilot clock the frames are stamped on. The thread interpolates
//! the pose of each frame's instant ([`PoseBuffer`]).
//!
//! * GPS good: frames become keyframes by ground overlap (georeferenced with the GPS
//!   position); the odometry runs all the time, in its own (translated) frame.
//! * Outage: the estimate is `at + (odometry now - odometry at the last good GPS time)`; the
//!   uncertainty grows by `vo.sigma_per_m` per metre flown; relocalization is tried every
//!   `query_every` frames inside the drift gate; a fix moves the estimate and resets the
//!   distance since the last fix.

use super::VisionError;
use super::camera::CameraModel;
use super::config::VisionConfig;
use super::geometry::AttitudeRad;
use super::keyframes::{KeyframeMap, OrbExtractor};
use super::reloc::{Outcome, Prior, Relocalizer};
use super::source::FrameSource;
use super::vo::{FramePose, VisualOdometry};
use crate::daemon::estimator::{Estimate, Output, PositionSource};
use crate::planner::EnuM;
use std::collections::VecDeque;
use std::sync::mpsc;
use std::thread::JoinHandle;

/// One pose from the autopilot.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseSample {
    /// Autopilot time since boot, microseconds (`time_boot_ms` x 1000).
    pub t_us: u64,
    /// Daemon time when it arrived, seconds (maps frame times onto the daemon clock).
    pub daemon_s: f64,
    /// Attitude.
    pub attitude: AttitudeRad,
    /// Lens height above ground, metres.
    pub height_m: f64,
    /// Horizontal position in the home frame while GPS is good; `None` during an outage.
    pub gps_m: Option<EnuM>,
}

/// Recent poses, interpolated to a frame's time (no extrapolation beyond 100 ms).
#[derive(Debug, Default)]
pub struct PoseBuffer {
    q: VecDeque<PoseSample>,
}

impl PoseBuffer {
    /// Adds a sample (a clock that goes back restarts the buffer); keeps 5 s.
    pub fn push(&mut self, s: PoseSample) {
        if self.q.back().is_some_and(|b| s.t_us < b.t_us) {
            self.q.clear();
        }
        self.q.push_back(s);
        while self.q.front().is_some_and(|f| s.t_us - f.t_us > 5_000_000) {
            self.q.pop_front();
        }
    }

    /// The pose at `t_us`: linear between the samples around it (angles the short way),
    /// or the newest one if `t_us` is at most 100 ms after it. GPS is interpolated only if
    /// both samples have it.
    pub fn at(&self, t_us: u64) -> Option<PoseSample> {
        let i = self.q.iter().position(|s| s.t_us >= t_us);
        let Some(i) = i else {
            let b = self.q.back()?;
            return (t_us - b.t_us <= 100_000).then_some(*b);
        };
        let b = self.q[i];
        if b.t_us == t_us || i == 0 {
            return (b.t_us == t_us).then_some(b);
        }
        let a = self.q[i - 1];
        let w = (t_us - a.t_us) as f64 / (b.t_us - a.t_us) as f64;
        let l = |x: f64, y: f64| x + (y - x) * w;
        let ang =
            |x: f64, y: f64| super::geometry::wrap_pi(x + super::geometry::wrap_pi(y - x) * w);
        Some(PoseSample {
            t_us,
            daemon_s: l(a.daemon_s, b.daemon_s),
            attitude: AttitudeRad {
                roll: ang(a.attitude.roll, b.attitude.roll),
                pitch: ang(a.attitude.pitch, b.attitude.pitch),
                yaw: ang(a.attitude.yaw, b.attitude.yaw),
            },
            height_m: l(a.height_m, b.height_m),
            gps_m: match (a.gps_m, b.gps_m) {
                (Some(p), Some(q)) => Some(EnuM::new(l(p.x, q.x), l(p.y, q.y))),
                _ => None,
            },
        })
    }
}

enum Cmd {
    Pose(PoseSample),
    Begin { at: EnuM, at_time_s: f64 },
    End,
}

/// Feeds poses to a [`VisionSource`]'s thread; cheap to clone.
#[derive(Debug, Clone)]
pub struct PoseFeed(mpsc::Sender<Cmd>);

impl std::fmt::Debug for Cmd {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Cmd")
    }
}

impl PoseFeed {
    /// Sends one pose (dropped silently if the vision thread has stopped).
    pub fn send(&self, s: PoseSample) {
        let _ = self.0.send(Cmd::Pose(s));
    }
}

/// Counters for reports.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct VisionStats {
    /// Frames processed.
    pub frames: u64,
    /// Frames without a pose at their time (skipped).
    pub no_pose: u64,
    /// Keyframes in the map.
    pub keyframes: usize,
    /// Relocalization queries, fixes, gate rejections.
    pub queries: u64,
    /// Fixes emitted.
    pub fixes: u64,
    /// Verified candidates refused by the drift gate.
    pub gate_rejections: u64,
}

/// Relocalization frequency: every n-th frame during an outage.
const QUERY_EVERY: u64 = 4;

struct Worker {
    cfg: VisionConfig,
    poses: PoseBuffer,
    vo: VisualOdometry,
    /// Odometry positions by daemon time (for the position at the last good GPS time).
    vo_history: VecDeque<(f64, [f64; 2])>,
    map: KeyframeMap,
    map_orb: OrbExtractor,
    reloc: Relocalizer,
    /// During an outage: estimate = offset + odometry.
    outage: Option<OutageState>,
    stats: VisionStats,
}

struct OutageState {
    offset: [f64; 2],
    since_fix_m: f64,
    sigma0_m: f64,
    last_distance_m: f64,
    last_pos: [f64; 2],
}

impl Worker {
    fn command(&mut self, c: Cmd) {
        match c {
            Cmd::Pose(p) => self.poses.push(p),
            Cmd::Begin { at, at_time_s } => {
                let vo_at = self
                    .vo_history
                    .iter()
                    .min_by(|a, b| (a.0 - at_time_s).abs().total_cmp(&(b.0 - at_time_s).abs()))
                    .map(|h| h.1)
                    .unwrap_or(self.vo.position_m());
                let now = self.vo.position_m();
                let moved = (now[0] - vo_at[0]).hypot(now[1] - vo_at[1]);
                self.outage = Some(OutageState {
                    offset: [at.x - vo_at[0], at.y - vo_at[1]],
                    since_fix_m: moved,
                    sigma0_m: 1.0,
                    last_distance_m: f64::NAN,
                    last_pos: now,
                });
            }
            Cmd::End => self.outage = None,
        }
    }

    fn frame(
        &mut self,
        f: super::source::Frame,
        out: &mpsc::Sender<Output>,
    ) -> Result<(), VisionError> {
        let Some(p) = self.poses.at(f.t_us) else {
            self.stats.no_pose += 1;
            return Ok(());
        };
        self.stats.frames += 1;
        let pose = FramePose {
            t_us: f.t_us,
            attitude: p.attitude,
            height_m: p.height_m,
        };
        let step = self.vo.process(&f.image, &pose)?;
        self.vo_history.push_back((p.daemon_s, step.position_m));
        while self
            .vo_history
            .front()
            .is_some_and(|h| p.daemon_s - h.0 > 10.0)
        {
            self.vo_history.pop_front();
        }
        let Some(o) = self.outage.as_mut() else {
            if let Some(g) = p.gps_m {
                self.map
                    .offer(&mut self.map_orb, &f.image, &pose, [g.x, g.y])?;
                self.stats.keyframes = self.map.len();
            }
            return Ok(());
        };
        let moved = (step.position_m[0] - o.last_pos[0]).hypot(step.position_m[1] - o.last_pos[1]);
        o.last_pos = step.position_m;
        o.since_fix_m += moved;
        let _ = o.last_distance_m;
        let position = [
            o.offset[0] + step.position_m[0],
            o.offset[1] + step.position_m[1],
        ];
        let mut est = Estimate {
            time_s: p.daemon_s,
            position: EnuM::new(position[0], position[1]),
            vel_m_s: EnuM::new(step.vel_m_s[0], step.vel_m_s[1]),
            sigma_m: o.sigma0_m + self.cfg.vo.sigma_per_m * o.since_fix_m,
            since_fix_m: o.since_fix_m,
        };
        if self.stats.frames % QUERY_EVERY == 0 {
            self.stats.queries += 1;
            let prior = Prior {
                estimate_m: position,
                since_fix_m: o.since_fix_m,
            };
            match self.reloc.query(&self.map, &f.image, &pose, &prior)? {
                Outcome::Fix(fix) => {
                    o.offset = [
                        fix.position_m[0] - step.position_m[0],
                        fix.position_m[1] - step.position_m[1],
                    ];
                    o.since_fix_m = 0.0;
                    o.sigma0_m = fix.sigma_m;
                    est.position = EnuM::new(fix.position_m[0], fix.position_m[1]);
                    est.sigma_m = fix.sigma_m;
                    est.since_fix_m = 0.0;
                    self.stats.fixes += 1;
                    let _ = out.send(Output::Fix(est));
                    return Ok(());
                }
                Outcome::Rejected(super::reloc::Rejection::OutsideGate {
                    distance_m,
                    gate_m,
                    ..
                }) => {
                    self.stats.gate_rejections += 1;
                    tracing::info!(
                        distance_m,
                        gate_m,
                        "vision: verified match outside the drift gate refused"
                    );
                }
                Outcome::Rejected(_) => {}
            }
        }
        let _ = out.send(Output::Estimate(est));
        Ok(())
    }
}

/// The vision position source (see the module docs).
pub struct VisionSource {
    cmd: mpsc::Sender<Cmd>,
    out: mpsc::Receiver<Output>,
    stats: mpsc::Receiver<VisionStats>,
    /// The latest counters from the thread.
    pub last_stats: VisionStats,
    thread: Option<JoinHandle<Result<(), VisionError>>>,
}

impl std::fmt::Debug for VisionSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VisionSource")
            .field("stats", &self.last_stats)
            .finish()
    }
}

impl VisionSource {
    /// Starts the vision thread reading `source`. The thread ends when the source ends or
    /// the `VisionSource` is dropped.
    pub fn start(
        cfg: VisionConfig,
        mut source: Box<dyn FrameSource>,
    ) -> Result<(Self, PoseFeed), VisionError> {
        cfg.validate()?;
        let cam = CameraModel::new(&cfg.camera)?;
        let mut worker = Worker {
            poses: PoseBuffer::default(),
            vo: VisualOdometry::new(cfg.vo.clone(), cam.clone(), [0.0, 0.0]),
            vo_history: VecDeque::new(),
            map: KeyframeMap::new(cfg.map.clone()),
            map_orb: OrbExtractor::new(cfg.map.features, cam.clone())?,
            reloc: Relocalizer::new(cfg.reloc.clone(), OrbExtractor::new(cfg.map.features, cam)?),
            outage: None,
            stats: VisionStats::default(),
            cfg,
        };
        let (cmd_tx, cmd_rx) = mpsc::channel::<Cmd>();
        let (out_tx, out_rx) = mpsc::channel::<Output>();
        let (st_tx, st_rx) = mpsc::channel::<VisionStats>();
        let thread = std::thread::Builder::new()
            .name("vision".into())
            .spawn(move || -> Result<(), VisionError> {
                loop {
                    loop {
                        match cmd_rx.try_recv() {
                            Ok(c) => worker.command(c),
                            Err(mpsc::TryRecvError::Empty) => break,
                            Err(mpsc::TryRecvError::Disconnected) => return Ok(()),
                        }
                    }
                    let Some(f) = source.next_frame()? else {
                        return Ok(());
                    };
                    // Poses for this frame may still be in the channel.
                    while let Ok(c) = cmd_rx.try_recv() {
                        worker.command(c);
                    }
                    if let Err(e) = worker.frame(f, &out_tx) {
                        tracing::warn!(error = %e, "vision frame");
                    }
                    let _ = st_tx.send(worker.stats);
                }
            })
            .map_err(|e| VisionError::Io {
                what: "spawn vision thread".into(),
                source: e,
            })?;
        Ok((
            Self {
                cmd: cmd_tx.clone(),
                out: out_rx,
                stats: st_rx,
                last_stats: VisionStats::default(),
                thread: Some(thread),
            },
            PoseFeed(cmd_tx),
        ))
    }

    /// Whether the thread is still running.
    pub fn running(&self) -> bool {
        self.thread.as_ref().is_some_and(|t| !t.is_finished())
    }

    /// Waits for the thread (after the source ended) and returns its result.
    pub fn join(mut self) -> Result<(), VisionError> {
        match self.thread.take().map(JoinHandle::join) {
            Some(Ok(r)) => r,
            Some(Err(_)) => Err(VisionError::Frame {
                reason: "vision thread panicked".into(),
            }),
            None => Ok(()),
        }
    }
}

impl PositionSource for VisionSource {
    fn name(&self) -> &'static str {
        "vision"
    }

    fn set_map(&mut self, _points: &[EnuM]) {
        // Relocalization uses the descriptor keyframes the thread stores itself.
    }

    fn begin_outage(&mut self, at: EnuM, at_time_s: f64, now_s: f64) {
        let _ = now_s;
        let _ = self.cmd.send(Cmd::Begin { at, at_time_s });
    }

    fn end_outage(&mut self) {
        let _ = self.cmd.send(Cmd::End);
    }

    fn poll(&mut self, _now_s: f64) -> Vec<Output> {
        while let Ok(s) = self.stats.try_recv() {
            self.last_stats = s;
        }
        self.out.try_iter().collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn s(t_ms: u64, yaw: f64, gps: Option<f64>) -> PoseSample {
        PoseSample {
            t_us: t_ms * 1000,
            daemon_s: t_ms as f64 / 1000.0 + 5.0,
            attitude: AttitudeRad {
                roll: 0.0,
                pitch: 0.0,
                yaw,
            },
            height_m: 50.0,
            gps_m: gps.map(|x| EnuM::new(x, 0.0)),
        }
    }

    #[test]
    fn pose_buffer_interpolates_the_short_way_and_does_not_extrapolate_far() {
        let mut b = PoseBuffer::default();
        b.push(s(1000, 3.1, Some(0.0)));
        b.push(s(1100, -3.1, Some(10.0)));
        let p = b.at(1_050_000).unwrap();
        assert!(
            (p.attitude.yaw.abs() - std::f64::consts::PI).abs() < 1e-9,
            "{p:?}"
        );
        assert!((p.gps_m.unwrap().x - 5.0).abs() < 1e-9);
        assert!((p.daemon_s - 6.05).abs() < 1e-9);
        assert!(b.at(999_000).is_none());
        assert!(b.at(1_150_000).is_some());
        assert!(b.at(1_250_000).is_none());
        b.push(s(1200, 0.0, None));
        assert!(b.at(1_150_000).unwrap().gps_m.is_none());
    }
}
