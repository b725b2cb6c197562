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
use super::config::{VisionConfig, apply_thread_nice};
use super::geometry::AttitudeRad;
use super::heading::{Correction, HeadingCalibration};
use super::keyframes::{KeyframeMap, OrbExtractor};
use super::reloc::{Outcome, Prior, Relocalizer};
use super::source::{FrameClock, FrameSource};
use super::store::VisionMapStore;
use super::vo::{FramePose, VisualOdometry};
use crate::geo::LatLonDeg;
use crate::planner::EnuM;
use crate::position::{Estimate, Output, PositionSource};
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
    /// Lens altitude above home, metres (NaN: unknown).
    pub alt_m: f64,
    /// Horizontal position in the home frame while GPS is good; `None` during an outage.
    pub gps_m: Option<EnuM>,
}

/// Samples a [`PoseBuffer`] holds at most, whatever their times say (5 s at 200 Hz): a stream
/// that repeats one timestamp cannot grow it.
pub const POSE_BUFFER_MAX: usize = 1000;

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
        while self.q.front().is_some_and(|f| s.t_us - f.t_us > 5_000_000)
            || self.q.len() > POSE_BUFFER_MAX
        {
            self.q.pop_front();
        }
    }

    /// Adds samples in order.
    pub fn extend(&mut self, samples: impl IntoIterator<Item = PoseSample>) {
        for s in samples {
            self.push(s);
        }
    }

    /// Samples held.
    pub fn len(&self) -> usize {
        self.q.len()
    }

    /// Whether no sample is held.
    pub fn is_empty(&self) -> bool {
        self.q.is_empty()
    }

    /// The autopilot time of a host instant (`daemon_us`, the daemon clock in
    /// microseconds): the offset is the largest `t_us - daemon_s` of the buffered samples,
    /// i.e. that of the sample delivered with the least delay. `None` without samples.
    pub fn autopilot_us(&self, daemon_us: u64) -> Option<u64> {
        let offset_us = self
            .q
            .iter()
            .map(|s| s.t_us as f64 - s.daemon_s * 1e6)
            .max_by(f64::total_cmp)?;
        let t = daemon_us as f64 + offset_us;
        (t >= 0.0).then_some(t as u64)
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
            alt_m: l(a.alt_m, b.alt_m),
            gps_m: match (a.gps_m, b.gps_m) {
                (Some(p), Some(q)) => Some(EnuM::new(l(p.x, q.x), l(p.y, q.y))),
                _ => None,
            },
        })
    }
}

/// Poses waiting for the vision thread at most (10 s at 50 Hz): while the thread is held up
/// (a slow frame, a camera re-open) newer poses beyond this are dropped and counted, so the
/// daemon's memory does not grow with a stuck camera.
pub const POSE_QUEUE: usize = 512;

/// Control from the daemon (rare: outage start and end, map opening), in order.
enum Cmd {
    Begin {
        at: EnuM,
        at_time_s: f64,
    },
    End,
    /// Keep the keyframes in `dir` (see [`super::store`]): load them if `reuse` and the home
    /// matches, else archive the old file and start empty.
    OpenMap {
        dir: std::path::PathBuf,
        home_deg: [f64; 2],
        reuse: bool,
        wall_s: f64,
    },
}

/// Feeds poses to a [`VisionSource`]'s thread over a bounded queue ([`POSE_QUEUE`]); cheap
/// to clone; never blocks.
#[derive(Debug, Clone)]
pub struct PoseFeed {
    tx: mpsc::SyncSender<PoseSample>,
    dropped: std::sync::Arc<std::sync::atomic::AtomicU64>,
}

impl std::fmt::Debug for Cmd {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Cmd")
    }
}

impl PoseFeed {
    /// Sends one pose; dropped (and counted in [`VisionStats::poses_dropped`]) when the
    /// queue is full, silently once the vision thread has stopped.
    pub fn send(&self, s: PoseSample) {
        if let Err(mpsc::TrySendError::Full(_)) = self.tx.try_send(s) {
            self.dropped
                .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        }
    }
}

/// Counters for reports.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct VisionStats {
    /// Frames processed.
    pub frames: u64,
    /// Frames refused (wrong size, a failed OpenCV call): not processed.
    pub frame_errors: u64,
    /// Frames the odometry tracked (not lost, not restarted).
    pub tracked: u64,
    /// Gaps in the frames during an outage that were coasted across.
    pub gaps: u64,
    /// Frames without a pose at their time (skipped).
    pub no_pose: u64,
    /// Frames whose tracked motion was faster than `vo.max_speed_m_s` (coasted instead).
    pub vo_implausible: u64,
    /// Keyframes in the map.
    pub keyframes: usize,
    /// Relocalization queries, fixes, gate rejections.
    pub queries: u64,
    /// Fixes emitted.
    pub fixes: u64,
    /// Verified candidates refused by the drift gate.
    pub gate_rejections: u64,
    /// Verified candidates refused for a rival consensus elsewhere (`reloc.ambiguity_ratio`).
    pub ambiguous: u64,
    /// Queries with no keyframe inside the gate.
    pub no_candidate: u64,
    /// Queries whose candidates all failed the verification (too few inliers, a low
    /// inlier ratio, or a rotation beyond `reloc.max_rotation_deg`).
    pub not_verified: u64,
    /// Those by their best candidate's inlier count: 0-4, 5-9, 10-19, 20 or more (20 or
    /// more: the inlier ratio failed). Near misses and no match at all look alike otherwise.
    pub not_verified_inliers: [u64; 4],
    /// Frames a live camera delivered while the pipeline was busy, dropped for a newer one.
    pub backlog_dropped: u64,
    /// Poses dropped because the queue to the thread was full ([`POSE_QUEUE`]).
    pub poses_dropped: u64,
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
    /// During an outage: the estimate from the odometry, anchored and corrected.
    outage: Option<OutageState>,
    stats: VisionStats,
    /// Velocity of the last tracked frame (for coasting across a gap), m/s.
    last_vel_m_s: [f64; 2],
    /// Where the keyframes are persisted (after the daemon said where).
    store: Option<VisionMapStore>,
    /// The odometry's heading and scale against GPS, learnt while GPS is good.
    heading: HeadingCalibration,
    /// Keyframes georeferenced before the heading calibration settled.
    georef: Georef,
    /// Notes for the flight record.
    notes: mpsc::Sender<Report>,
}

struct OutageState {
    /// Estimate = `anchor_m` + `correction` applied to (odometry - `anchor_vo_m`).
    anchor_m: [f64; 2],
    anchor_vo_m: [f64; 2],
    correction: Correction,
    since_fix_m: f64,
    sigma0_m: f64,
    last_pos: [f64; 2],
    /// Time of the last processed frame, autopilot microseconds.
    last_t_us: Option<u64>,
}

/// Keyframes and relocalization queries are georeferenced with the autopilot's yaw turned
/// by the heading calibration ([`super::heading`]), not with the raw yaw: on PX4 SIH the
/// yaw was 9 deg off the truth while mapping, which put the ground 30 m behind a tilted
/// keyframe (the downward camera looks back when the nose is down) 5 m to the side, and
/// every fix on that keyframe came out 5.8 m off (touchdown 9.4 m from home). The
/// calibration is a fit over the last ~50 m, so it lags the yaw error by about half that:
/// a keyframe is georeferenced with the calibration of the moment and turned again, once,
/// when this much more GPS travel went into the fit (the fit is then centred on it), or
/// when the outage begins, whichever comes first. Metres.
const GEOREF_LAG_M: f64 = 25.0;

/// A keyframe is written again only when its final rotation differs by more than this
/// from the one it was made with, radians (0.5 deg).
const GEOREF_MIN_TURN_RAD: f64 = 0.0087;

/// At most this many keyframes wait for their final georeference: without a heading
/// calibration (no GPS track long enough to fit) none is ever settled, and the oldest then
/// keep the rotation they were made with.
const GEOREF_MAX_PENDING: usize = 4096;

/// Keyframes waiting for their final georeference ([`GEOREF_LAG_M`]).
#[derive(Debug, Default)]
struct Georef {
    /// Their ids, the rotation they were made with (radians, counter-clockwise) and the
    /// calibration's travel then (metres); oldest first, at most [`GEOREF_MAX_PENDING`].
    pending: Vec<(u32, f64, f64)>,
}

impl Georef {
    /// Keyframe `id`, made with rotation `rot_rad` at calibration travel `at_m`, waits; the
    /// oldest beyond [`GEOREF_MAX_PENDING`] give up waiting.
    fn push(&mut self, id: u32, rot_rad: f64, at_m: f64) {
        self.pending.push((id, rot_rad, at_m));
        if self.pending.len() > GEOREF_MAX_PENDING {
            let over = self.pending.len() - GEOREF_MAX_PENDING;
            self.pending.drain(..over);
        }
    }
}

/// A fix fused with the odometry's estimate at the same frame (inverse-variance weights,
/// isotropic sigmas): right after another fix the odometry is as good as a fix and the two
/// are averaged, which cuts the fix noise the autopilot sees (measured on PX4 SIH: fixes
/// 1-2 m apart over home, a 6 m swing of the hover); after a long shortcut the odometry's
/// sigma is large and the fix is taken almost as it is. Consecutive fixes are not
/// independent (same keyframe, same attitude errors), so the odometry never counts for more
/// than the fix (weight of the fix >= 1/2) and the sigma never drops below the fix's / sqrt 2.
/// Returns the position and its sigma.
fn fuse_fix(
    predicted_m: [f64; 2],
    predicted_sigma_m: f64,
    fix: &super::reloc::RelocFix,
) -> ([f64; 2], f64) {
    let vf = fix.sigma_m.powi(2);
    let vp = predicted_sigma_m.powi(2).max(vf);
    if !(vp.is_finite() && vf > 0.0 && predicted_m.iter().all(|v| v.is_finite())) {
        return (fix.position_m, fix.sigma_m);
    }
    let w = vp / (vp + vf);
    (
        [
            predicted_m[0] + w * (fix.position_m[0] - predicted_m[0]),
            predicted_m[1] + w * (fix.position_m[1] - predicted_m[1]),
        ],
        (vp * vf / (vp + vf)).sqrt(),
    )
}

/// `pose` with its yaw turned by the heading correction `rot_rad` (counter-clockwise, east
/// towards north; yaw is clockwise from north).
fn georeferenced(pose: &FramePose, rot_rad: f64) -> FramePose {
    FramePose {
        attitude: AttitudeRad {
            yaw: pose.attitude.yaw - rot_rad,
            ..pose.attitude
        },
        ..*pose
    }
}

/// The odometry sample paired with the last good GPS position must be this close to it in
/// time (seconds), or the pairing counts as uncertain.
const MAX_PAIRING_S: f64 = 0.3;

impl Worker {
    fn command(&mut self, c: Cmd) {
        match c {
            Cmd::Begin { at, at_time_s } => {
                let nearest = self
                    .vo_history
                    .iter()
                    .min_by(|a, b| (a.0 - at_time_s).abs().total_cmp(&(b.0 - at_time_s).abs()))
                    .copied();
                let (vo_at, apart_s) = nearest.map_or((self.vo.position_m(), f64::INFINITY), |h| {
                    (h.1, (h.0 - at_time_s).abs())
                });
                let now = self.vo.position_m();
                let mut since_fix_m = (now[0] - vo_at[0]).hypot(now[1] - vo_at[1]);
                if apart_s > MAX_PAIRING_S {
                    // No odometry near the last good GPS time (the camera stalled): the
                    // pairing is off by up to the distance flown in between; count it as
                    // flown without a fix, which widens the drift gate and the sigma.
                    let speed = self.last_vel_m_s[0].hypot(self.last_vel_m_s[1]);
                    since_fix_m += speed * apart_s.min(10.0) + 5.0;
                }
                self.settle_georef(true);
                let correction = self.heading.correction().unwrap_or(Correction::IDENTITY);
                let _ = self.notes.send(Report::Note(serde_json::json!({
                    "odometry_correction": {"rot_deg": correction.rot_rad.to_degrees(), "scale": correction.scale},
                })));
                self.outage = Some(OutageState {
                    anchor_m: [at.x, at.y],
                    anchor_vo_m: vo_at,
                    correction,
                    since_fix_m,
                    sigma0_m: 1.0,
                    last_pos: now,
                    last_t_us: None,
                });
            }
            Cmd::End => self.outage = None,
            Cmd::OpenMap {
                dir,
                home_deg,
                reuse,
                wall_s,
            } => self.open_map(&dir, home_deg, reuse, wall_s),
        }
    }

    /// Appends keyframe `id` to the file (again, if it was georeferenced again).
    fn persist(&mut self, id: u32) {
        if let (Some(st), Some(kf)) = (self.store.as_mut(), self.map.get(id))
            && let Err(e) = st.append(kf)
        {
            // Kept in memory; the file stops here rather than going on with a hole.
            let note = serde_json::json!({"vision_map": st.path().display().to_string(), "error": format!("keyframe {id} not stored, persistence stopped: {e}")});
            self.store = None;
            let _ = self.notes.send(Report::Note(note));
        }
    }

    /// Gives the keyframes whose calibration is now centred on them
    /// ([`GEOREF_LAG_M`]) their final rotation; `now`: the outage begins, all of them with
    /// what there is.
    fn settle_georef(&mut self, now: bool) {
        if self.georef.pending.is_empty() {
            return; // the usual frame: nothing waits
        }
        let Some(c) = self.heading.correction() else {
            return;
        };
        let travel_m = self.heading.travel_m();
        let (due, wait): (Vec<_>, Vec<_>) = std::mem::take(&mut self.georef.pending)
            .into_iter()
            .partition(|&(_, _, at_m)| now || travel_m >= at_m + GEOREF_LAG_M);
        self.georef.pending = wait;
        if due.is_empty() {
            return;
        }
        let mut turned = Vec::new();
        for (id, used, _) in due {
            let d = c.rot_rad - used;
            if d.abs() > GEOREF_MIN_TURN_RAD && self.map.rotate(id, d).is_some() {
                self.persist(id);
                turned.push(id);
            }
        }
        if !turned.is_empty() {
            let _ = self.notes.send(Report::Note(serde_json::json!({
                "georeference": {"rot_deg": c.rot_rad.to_degrees(), "keyframes_turned": turned},
            })));
        }
    }

    fn open_map(&mut self, dir: &std::path::Path, home_deg: [f64; 2], reuse: bool, wall_s: f64) {
        let same_store = self
            .store
            .as_ref()
            .is_some_and(|st| st.path().parent() == Some(dir));
        if !reuse {
            // Whatever the disk says: keyframes of another flight or home must not be used.
            self.map = KeyframeMap::new(self.cfg.map.clone());
            self.georef = Georef::default();
        }
        let result = match (same_store, self.store.as_mut()) {
            // The daemon's geometric map decided (same home within its tolerance).
            (true, Some(_)) if reuse => return,
            (true, Some(st)) => st
                .new_flight(home_deg[0], home_deg[1], wall_s)
                .inspect(|_| {
                    self.map = KeyframeMap::new(self.cfg.map.clone());
                    self.georef = Georef::default();
                }),
            _ => VisionMapStore::open(dir, home_deg[0], home_deg[1], reuse, wall_s).map(
                |(st, kfs, r)| {
                    self.map = KeyframeMap::new(self.cfg.map.clone());
                    self.georef = Georef::default();
                    for k in kfs {
                        self.map.insert(k);
                    }
                    self.store = Some(st);
                    r
                },
            ),
        };
        self.stats.keyframes = self.map.len();
        let note = match result {
            Ok(r) => serde_json::json!({
                "vision_map": self.store.as_ref().map(|s| s.path().display().to_string()),
                "loaded": r.loaded, "in_memory": self.map.len(), "culled": self.map.culled,
                "skipped_bytes": r.skipped_bytes, "resyncs": r.resyncs,
                "archived": r.archived.map(|p| p.display().to_string()),
            }),
            Err(e) => {
                // The map still works in memory; only a restart would lose it.
                self.store = None;
                serde_json::json!({"vision_map": null, "error": e.to_string()})
            }
        };
        let _ = self.notes.send(Report::Note(note));
    }

    fn frame(
        &mut self,
        mut f: super::source::Frame,
        clock: FrameClock,
        out: &mpsc::Sender<Output>,
    ) -> Result<(), VisionError> {
        if clock == FrameClock::Host {
            let Some(t) = self.poses.autopilot_us(f.t_us) else {
                self.stats.no_pose += 1;
                return Ok(());
            };
            f.t_us = t;
        }
        let Some(p) = self.poses.at(f.t_us) else {
            self.stats.no_pose += 1;
            return Ok(());
        };
        let pose = FramePose {
            t_us: f.t_us,
            attitude: p.attitude,
            height_m: p.height_m,
            alt_m: p.alt_m,
        };
        let step = self.vo.process(&f.image, &pose)?;
        self.stats.frames += 1;
        if !step.lost {
            self.stats.tracked += 1;
            self.last_vel_m_s = step.vel_m_s;
        }
        if step.implausible {
            self.stats.vo_implausible += 1;
        }
        self.vo_history.push_back((p.daemon_s, step.position_m));
        while self
            .vo_history
            .front()
            .is_some_and(|h| p.daemon_s - h.0 > 10.0)
        {
            self.vo_history.pop_front();
        }
        let Some(o) = self.outage.as_mut() else {
            match p.gps_m {
                Some(g) if !step.lost => self.heading.add(step.position_m, [g.x, g.y]),
                _ => self.heading.break_track(),
            }
            if let Some(g) = p.gps_m {
                let rot = self.heading.correction().map_or(0.0, |c| c.rot_rad);
                let geo = georeferenced(&pose, rot);
                let id = self
                    .map
                    .offer(&mut self.map_orb, &f.image, &geo, [g.x, g.y])?;
                self.stats.keyframes = self.map.len();
                if let Some(id) = id {
                    self.georef.push(id, rot, self.heading.travel_m());
                    self.persist(id);
                }
                for id in self.map.take_refined() {
                    self.persist(id); // its points triangulated against the new keyframe
                }
                self.settle_georef(false);
            }
            return Ok(());
        };
        let gap_s = o
            .last_t_us
            .map_or(0.0, |t| f.t_us.saturating_sub(t) as f64 * 1e-6);
        o.last_t_us = Some(f.t_us);
        if gap_s > super::vo::MAX_GAP_S {
            // The odometry restarted without motion across the gap: coast on the last
            // tracked velocity, and count the distance as flown without a fix (the gate and
            // the sigma widen with it).
            let v = o.correction.apply(self.last_vel_m_s);
            o.anchor_m = [o.anchor_m[0] + v[0] * gap_s, o.anchor_m[1] + v[1] * gap_s];
            o.since_fix_m += v[0].hypot(v[1]) * gap_s;
            self.stats.gaps += 1;
        }
        let moved = (step.position_m[0] - o.last_pos[0]).hypot(step.position_m[1] - o.last_pos[1]);
        o.last_pos = step.position_m;
        o.since_fix_m += moved;
        let d = o.correction.apply([
            step.position_m[0] - o.anchor_vo_m[0],
            step.position_m[1] - o.anchor_vo_m[1],
        ]);
        let position = [o.anchor_m[0] + d[0], o.anchor_m[1] + d[1]];
        let vel_m_s = o.correction.apply(step.vel_m_s);
        let mut est = Estimate {
            time_s: p.daemon_s,
            position: EnuM::new(position[0], position[1]),
            vel_m_s: EnuM::new(vel_m_s[0], vel_m_s[1]),
            sigma_m: o.sigma0_m + self.cfg.vo.sigma_per_m * o.since_fix_m,
            since_fix_m: o.since_fix_m,
            autopilot_t_s: Some(f.t_us as f64 * 1e-6),
            matched_keyframe: None,
        };
        if self.stats.frames % QUERY_EVERY == 0 {
            self.stats.queries += 1;
            let prior = Prior {
                estimate_m: position,
                since_fix_m: o.since_fix_m,
            };
            let geo = georeferenced(&pose, o.correction.rot_rad);
            match self.reloc.query(&self.map, &f.image, &geo, &prior)? {
                Outcome::Fix(fix) => {
                    let (position_m, sigma_m) = fuse_fix(position, est.sigma_m, &fix);
                    o.anchor_m = position_m;
                    o.anchor_vo_m = step.position_m;
                    o.since_fix_m = 0.0;
                    o.sigma0_m = sigma_m;
                    est.position = EnuM::new(position_m[0], position_m[1]);
                    est.sigma_m = sigma_m;
                    est.since_fix_m = 0.0;
                    est.matched_keyframe = Some(fix.keyframe_id);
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
                Outcome::Rejected(super::reloc::Rejection::Ambiguous {
                    inliers,
                    rival_inliers,
                    rival_offset_m,
                }) => {
                    self.stats.ambiguous += 1;
                    tracing::info!(
                        inliers,
                        rival_inliers,
                        rival_offset_m,
                        "vision: match refused, a rival consensus elsewhere"
                    );
                }
                Outcome::Rejected(super::reloc::Rejection::NoCandidate) => {
                    self.stats.no_candidate += 1;
                }
                Outcome::Rejected(super::reloc::Rejection::NotVerified { inliers, .. }) => {
                    self.stats.not_verified += 1;
                    let bucket = match inliers {
                        0..=4 => 0,
                        5..=9 => 1,
                        10..=19 => 2,
                        _ => 3,
                    };
                    self.stats.not_verified_inliers[bucket] += 1;
                }
            }
        }
        let _ = out.send(Output::Estimate(est));
        Ok(())
    }
}

/// Opens (and, for live sources, re-opens) the camera on the vision thread.
pub type Opener = Box<dyn FnMut() -> Result<Box<dyn FrameSource>, VisionError> + Send>;

/// The camera's state as the vision thread last reported it.
#[derive(Debug, Clone, PartialEq)]
pub enum CameraState {
    /// Not open yet, or being re-opened after `error`.
    Opening {
        /// Why the last attempt or the open source failed (empty before the first attempt).
        error: String,
    },
    /// Open and read.
    Streaming {
        /// `describe()` of the source.
        source: String,
    },
    /// The source ended for good (a replay played out) or the thread stopped.
    Ended {
        /// Why.
        why: String,
    },
}

enum Report {
    Stats(VisionStats),
    Camera(CameraState),
    /// Something for the flight record (the map store opened, failed, ...).
    Note(serde_json::Value),
    /// Frames are being refused for this reason (`None`: they are accepted again).
    FrameError(Option<String>),
    /// The camera just opened can be interrupted with this (at shutdown).
    Interrupter(super::source::Interrupter),
}

/// How long the thread waits between attempts to open a live camera.
const REOPEN_EVERY: std::time::Duration = std::time::Duration::from_secs(1);

/// No processed frame for this long (daemon seconds) and the source counts as unavailable.
pub const FRAMES_STALE_S: f64 = 2.0;

/// The vision position source (see the module docs).
pub struct VisionSource {
    cmd: mpsc::Sender<Cmd>,
    out: mpsc::Receiver<Output>,
    reports: mpsc::Receiver<Report>,
    /// The latest counters from the thread.
    pub last_stats: VisionStats,
    /// The camera's state.
    pub camera: CameraState,
    /// Daemon time when `last_stats.frames` last grew.
    frames_seen_s: Option<f64>,
    /// Notes from the thread not yet taken by [`PositionSource::notes`].
    notes: Vec<serde_json::Value>,
    /// Why the latest frames were refused, if they were.
    frame_error: Option<String>,
    thread: Option<JoinHandle<Result<(), VisionError>>>,
    /// Ends the camera's wait for a frame (at shutdown).
    interrupter: Option<super::source::Interrupter>,
}

impl std::fmt::Debug for VisionSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VisionSource")
            .field("stats", &self.last_stats)
            .field("camera", &self.camera)
            .finish()
    }
}

impl VisionSource {
    /// Starts the vision thread reading `source` once. The thread ends when the source ends
    /// or fails, or when the `VisionSource` is dropped.
    pub fn start(
        cfg: VisionConfig,
        source: Box<dyn FrameSource>,
    ) -> Result<(Self, PoseFeed), VisionError> {
        let mut once = Some(source);
        let opener: Opener = Box::new(move || {
            once.take().ok_or_else(|| VisionError::Frame {
                reason: "the source was already used".into(),
            })
        });
        Self::start_with(cfg, opener, false)
    }

    /// Starts the vision thread with a source `open`ed on it. With `reopen` (live cameras),
    /// a source that fails, ends or cannot be opened is opened again every second, and the
    /// thread only ends when the `VisionSource` is dropped; without it the thread ends with
    /// the source.
    pub fn start_with(
        cfg: VisionConfig,
        mut open: Opener,
        reopen: bool,
    ) -> Result<(Self, PoseFeed), VisionError> {
        cfg.validate()?;
        let cam = CameraModel::new(&cfg.camera)?;
        let (rep_tx, rep_rx) = mpsc::channel::<Report>();
        let mut worker = Worker {
            store: None,
            heading: HeadingCalibration::default(),
            georef: Georef::default(),
            last_vel_m_s: [0.0; 2],
            notes: rep_tx.clone(),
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
        let (pose_tx, pose_rx) = mpsc::sync_channel::<PoseSample>(POSE_QUEUE);
        let poses_dropped = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
        let dropped = poses_dropped.clone();
        let (out_tx, out_rx) = mpsc::channel::<Output>();
        let thread = std::thread::Builder::new()
            .name("vision".into())
            .spawn(move || -> Result<(), VisionError> {
                // One core for vision: OpenCV's own worker pool would compete with the
                // daemon's control loop on a small companion computer.
                if let Err(e) = opencv::core::set_num_threads(1) {
                    tracing::warn!(error = %e, "vision: cannot limit OpenCV to one thread");
                }
                let nice = worker.cfg.thread_nice;
                let priority = match apply_thread_nice(nice) {
                    Ok(()) => serde_json::json!({"thread_nice": nice, "applied": true}),
                    Err(e) => serde_json::json!({"thread_nice": nice, "applied": false, "why": e}),
                };
                let _ = rep_tx.send(Report::Note(priority));
                let mut source: Option<Box<dyn FrameSource>> = None;
                let mut last_error: Option<String> = None;
                let mut next_open = std::time::Instant::now();
                let camera = |st: CameraState| {
                    let _ = rep_tx.send(Report::Camera(st));
                };
                camera(CameraState::Opening {
                    error: String::new(),
                });
                loop {
                    worker.poses.extend(pose_rx.try_iter());
                    loop {
                        match cmd_rx.try_recv() {
                            Ok(c) => worker.command(c),
                            Err(mpsc::TryRecvError::Empty) => break,
                            Err(mpsc::TryRecvError::Disconnected) => return Ok(()),
                        }
                    }
                    if source.is_none() {
                        // At most one attempt per REOPEN_EVERY, whatever ended the last one;
                        // commands (poses at 50 Hz) are served meanwhile.
                        let wait = next_open.saturating_duration_since(std::time::Instant::now());
                        if !wait.is_zero() {
                            match cmd_rx.recv_timeout(wait) {
                                Ok(c) => worker.command(c),
                                Err(mpsc::RecvTimeoutError::Timeout) => {}
                                Err(mpsc::RecvTimeoutError::Disconnected) => return Ok(()),
                            }
                            continue;
                        }
                        next_open = std::time::Instant::now() + REOPEN_EVERY;
                    }
                    let src = match source.as_mut() {
                        Some(s) => s,
                        None => match open() {
                            Ok(s) => {
                                tracing::info!(source = %s.describe(), "vision: camera open");
                                if let Some(i) = s.interrupter() {
                                    let _ = rep_tx.send(Report::Interrupter(i));
                                }
                                camera(CameraState::Streaming {
                                    source: s.describe(),
                                });
                                source.insert(s)
                            }
                            Err(e) if reopen => {
                                camera(CameraState::Opening {
                                    error: e.to_string(),
                                });
                                continue;
                            }
                            Err(e) => {
                                camera(CameraState::Ended { why: e.to_string() });
                                return Err(e);
                            }
                        },
                    };
                    let clock = src.clock();
                    let f = match src.next_frame() {
                        Ok(Some(f)) => f,
                        r @ (Ok(None) | Err(_)) if reopen => {
                            let why = match r {
                                Err(e) => e.to_string(),
                                Ok(_) => format!("{} ended", src.describe()),
                            };
                            tracing::warn!(error = %why, "vision: camera lost, re-opening");
                            camera(CameraState::Opening { error: why });
                            source = None;
                            continue;
                        }
                        Ok(None) => {
                            camera(CameraState::Ended {
                                why: format!("{} ended", src.describe()),
                            });
                            return Ok(());
                        }
                        Err(e) => {
                            camera(CameraState::Ended { why: e.to_string() });
                            return Err(e);
                        }
                    };
                    worker.stats.backlog_dropped = src.skipped();
                    worker.stats.poses_dropped = dropped.load(std::sync::atomic::Ordering::Relaxed);
                    // Poses for this frame may still be in the channel.
                    worker.poses.extend(pose_rx.try_iter());
                    while let Ok(c) = cmd_rx.try_recv() {
                        worker.command(c);
                    }
                    match worker.frame(f, clock, &out_tx) {
                        Ok(()) if last_error.is_some() => {
                            last_error = None;
                            let _ = rep_tx.send(Report::FrameError(None));
                        }
                        Ok(()) => {}
                        Err(e) => {
                            worker.stats.frame_errors += 1;
                            let text = e.to_string();
                            // Said once per kind of error, not for every frame.
                            if last_error.as_deref() != Some(text.as_str()) {
                                tracing::warn!(error = %text, "vision: frame refused");
                                last_error = Some(text.clone());
                                let _ = rep_tx.send(Report::FrameError(Some(text)));
                            }
                        }
                    }
                    let _ = rep_tx.send(Report::Stats(worker.stats));
                }
            })
            .map_err(|e| VisionError::Io {
                what: "spawn vision thread".into(),
                source: e,
            })?;
        Ok((
            Self {
                cmd: cmd_tx,
                out: out_rx,
                reports: rep_rx,
                last_stats: VisionStats::default(),
                camera: CameraState::Opening {
                    error: String::new(),
                },
                frames_seen_s: None,
                notes: Vec::new(),
                frame_error: None,
                interrupter: None,
                thread: Some(thread),
            },
            PoseFeed {
                tx: pose_tx,
                dropped: poses_dropped,
            },
        ))
    }

    /// Whether the thread is still running.
    pub fn running(&self) -> bool {
        self.thread.as_ref().is_some_and(|t| !t.is_finished())
    }

    /// Asks the thread to end (its command channel closes; it sees that between frames, or
    /// while waiting to reopen the camera) and waits for it at most `limit`. Returns whether
    /// it ended in time; if not, it is left to end on its own (the process is exiting).
    pub fn stop(&mut self, limit: std::time::Duration) -> bool {
        let (closed, _) = mpsc::channel::<Cmd>();
        drop(std::mem::replace(&mut self.cmd, closed));
        // A thread waiting for a frame that does not come (the camera died) is woken.
        self.drain_reports(0.0);
        if let Some(i) = &self.interrupter {
            i.interrupt();
        }
        let deadline = std::time::Instant::now() + limit;
        while self.thread.as_ref().is_some_and(|t| !t.is_finished()) {
            if std::time::Instant::now() >= deadline {
                return false;
            }
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        if let Some(t) = self.thread.take() {
            match t.join() {
                Ok(Err(e)) => tracing::warn!(error = %e, "vision thread ended with an error"),
                Err(_) => tracing::error!("vision thread panicked"),
                Ok(Ok(())) => {}
            }
        }
        true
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

    fn drain_reports(&mut self, now_s: f64) {
        while let Ok(r) = self.reports.try_recv() {
            match r {
                Report::Stats(s) => {
                    if s.tracked > self.last_stats.tracked {
                        self.frames_seen_s = Some(now_s);
                    }
                    self.last_stats = s;
                }
                Report::Camera(c) => self.camera = c,
                Report::Note(n) => self.notes.push(n),
                Report::Interrupter(i) => self.interrupter = Some(i),
                Report::FrameError(e) => {
                    if let Some(text) = &e {
                        self.notes.push(serde_json::json!({"frames_refused": text}));
                    }
                    self.frame_error = e;
                }
            }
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

    fn poll(&mut self, now_s: f64) -> Vec<Output> {
        self.drain_reports(now_s);
        self.out.try_iter().collect()
    }

    fn unavailable(&mut self, now_s: f64) -> Option<String> {
        self.drain_reports(now_s);
        if !self.running() {
            let why = match &self.camera {
                CameraState::Ended { why } => why.clone(),
                _ => "stopped".into(),
            };
            return Some(format!("vision thread stopped: {why}"));
        }
        let fresh = self
            .frames_seen_s
            .is_some_and(|t| now_s - t <= FRAMES_STALE_S);
        if !fresh {
            if let Some(e) = &self.frame_error {
                return Some(format!("camera frames refused: {e}"));
            }
            return Some(match &self.camera {
                CameraState::Opening { error } if !error.is_empty() => {
                    format!("camera not available: {error}")
                }
                CameraState::Opening { .. } => "camera not open yet".into(),
                CameraState::Streaming { source } if self.last_stats.no_pose > 0 => format!(
                    "no camera frame with a pose for {FRAMES_STALE_S} s from {source} \
                     (frames arrive without telemetry at their time: on the ground, or \
                     clocks apart)"
                ),
                CameraState::Streaming { source } => {
                    format!("no tracked camera frame for {FRAMES_STALE_S} s from {source}")
                }
                CameraState::Ended { why } => format!("camera ended: {why}"),
            });
        }
        (self.last_stats.keyframes == 0).then(|| "no vision keyframes yet".to_string())
    }

    fn open_map(&mut self, dir: &std::path::Path, home: LatLonDeg, reuse: bool, wall_s: f64) {
        let _ = self.cmd.send(Cmd::OpenMap {
            dir: dir.to_path_buf(),
            home_deg: [home.lat_deg, home.lon_deg],
            reuse,
            wall_s,
        });
    }

    fn notes(&mut self) -> Vec<serde_json::Value> {
        std::mem::take(&mut self.notes)
    }

    fn stats(&self) -> Option<serde_json::Value> {
        let s = self.last_stats;
        Some(serde_json::json!({
            "frames": s.frames, "tracked": s.tracked, "gaps": s.gaps,
            "frame_errors": s.frame_errors, "no_pose": s.no_pose, "vo_implausible": s.vo_implausible, "keyframes": s.keyframes,
            "queries": s.queries, "fixes": s.fixes, "gate_rejections": s.gate_rejections, "ambiguous": s.ambiguous,
            "no_candidate": s.no_candidate, "not_verified": s.not_verified,
            "not_verified_inliers": s.not_verified_inliers, "backlog_dropped": s.backlog_dropped,
            "poses_dropped": s.poses_dropped,
        }))
    }

    fn shutdown(&mut self, limit: std::time::Duration) -> bool {
        self.stop(limit)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keyframes_waiting_for_their_georeference_are_bounded_oldest_out() {
        let mut g = Georef::default();
        let n = GEOREF_MAX_PENDING as u32 + 10;
        for id in 0..n {
            g.push(id, 0.0, f64::from(id));
        }
        assert_eq!(g.pending.len(), GEOREF_MAX_PENDING);
        assert_eq!(g.pending.first().map(|p| p.0), Some(10));
        assert_eq!(g.pending.last().map(|p| p.0), Some(n - 1));
    }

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
            alt_m: 50.0,
            gps_m: gps.map(|x| EnuM::new(x, 0.0)),
        }
    }

    #[test]
    fn a_fix_is_averaged_with_a_fresh_odometry_and_taken_after_a_long_one() {
        let fix = |x: f64| super::super::reloc::RelocFix {
            position_m: [x, 0.0],
            cov_m2: [[0.25, 0.0], [0.0, 0.25]],
            sigma_m: 0.5,
            keyframe_id: 1,
            inliers: 40,
            inlier_ratio: 0.6,
            theta_deg: 1.0,
            correction_m: x,
        };
        // Right after another fix: half way (the fix weighs at least half), sigma / sqrt 2.
        let (p, s) = fuse_fix([0.0, 0.0], 0.3, &fix(2.0));
        assert!((p[0] - 1.0).abs() < 1e-9 && p[1].abs() < 1e-9, "{p:?}");
        assert!((s - 0.5 / 2f64.sqrt()).abs() < 1e-9, "{s}");
        // A hundred fixes in a row cannot make the odometry outweigh them: the estimate
        // follows a fix that moved by 2 m within a few of them.
        let (mut p, mut s) = ([0.0, 0.0], 0.5);
        for _ in 0..100 {
            (p, s) = fuse_fix(p, s, &fix(0.0));
        }
        for _ in 0..5 {
            (p, s) = fuse_fix(p, s, &fix(2.0));
        }
        assert!((p[0] - 2.0).abs() < 0.1, "{p:?}");
        // After a long shortcut (sigma 5 m) the fix is taken almost as it is.
        let (p, s) = fuse_fix([0.0, 0.0], 5.0, &fix(10.0));
        assert!(p[0] > 9.9 && s < 0.5, "{p:?} {s}");
        // A prediction that is not finite: the fix.
        assert_eq!(fuse_fix([f64::NAN, 0.0], 1.0, &fix(3.0)), ([3.0, 0.0], 0.5));
    }

    #[test]
    fn the_heading_calibration_turns_the_autopilots_yaw_onto_the_true_one() {
        // The autopilot's yaw reads 9.3 deg less (clockwise) than the truth: the odometry
        // turns image motion into the world with it, so its track is turned by that much.
        let (true_yaw, raw_yaw) = (7.4f64.to_radians(), (7.4f64 - 9.3).to_radians());
        let bias = Correction {
            rot_rad: raw_yaw - true_yaw, // clockwise bias = counter-clockwise -(-9.3)
            scale: 1.0,
        };
        let vo_of = |d: [f64; 2]| {
            Correction {
                rot_rad: -bias.rot_rad,
                scale: 1.0,
            }
            .apply(d)
        };
        let mut cal = HeadingCalibration::default();
        for i in 0..=200 {
            let g = [0.2 * f64::from(i), 0.5 * f64::from(i)];
            cal.add(vo_of(g), g);
        }
        let c = cal.correction().expect("correction");
        let raw = FramePose {
            t_us: 0,
            attitude: AttitudeRad {
                roll: 0.0,
                pitch: -0.4,
                yaw: raw_yaw,
            },
            height_m: 30.0,
            alt_m: 30.0,
        };
        let geo = georeferenced(&raw, c.rot_rad);
        assert!(
            (geo.attitude.yaw - true_yaw).abs() < 0.1f64.to_radians(),
            "{} vs {}",
            geo.attitude.yaw.to_degrees(),
            true_yaw.to_degrees()
        );
        assert_eq!(
            (geo.attitude.pitch, geo.height_m, geo.t_us),
            (-0.4, 30.0, 0)
        );
    }

    #[test]
    fn host_frame_times_map_onto_the_autopilot_clock_by_the_least_delayed_sample() {
        let mut b = PoseBuffer::default();
        assert_eq!(b.autopilot_us(1_000_000), None);
        // Autopilot 1.000 s arrived at daemon 5.030 s (30 ms late), 1.050 s at 5.055 s (5 ms
        // late): the offset is that of the second, -4.005 s.
        let mut p = s(1000, 0.0, None);
        p.daemon_s = 5.030;
        b.push(p);
        let mut q = s(1050, 0.0, None);
        q.daemon_s = 5.055;
        b.push(q);
        assert_eq!(b.autopilot_us(5_100_000), Some(1_095_000));
        // A host time before the autopilot booted has no autopilot time.
        assert_eq!(b.autopilot_us(1_000), None);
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

    #[test]
    fn a_stream_that_repeats_one_timestamp_cannot_grow_the_pose_buffer() {
        let mut b = PoseBuffer::default();
        b.extend((0..10 * POSE_BUFFER_MAX).map(|_| s(1000, 0.0, None)));
        assert_eq!(b.len(), POSE_BUFFER_MAX);
    }

    #[test]
    fn poses_for_a_stuck_vision_thread_are_dropped_and_counted_not_queued() {
        // Nobody reads the queue (the thread is stuck in a frame): the feed must neither
        // block nor grow past its bound.
        let (tx, rx) = mpsc::sync_channel(POSE_QUEUE);
        let feed = PoseFeed {
            tx,
            dropped: Default::default(),
        };
        for i in 0..3 * POSE_QUEUE as u64 {
            feed.send(s(i, 0.0, None));
        }
        assert_eq!(rx.try_iter().count(), POSE_QUEUE);
        assert_eq!(
            feed.dropped.load(std::sync::atomic::Ordering::Relaxed),
            2 * POSE_QUEUE as u64
        );
    }
}
