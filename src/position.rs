//! The position source during a GPS outage: the interface the daemon polls and the vision
//! pipeline implements. A leaf module (it depends on the planner's geometry only), so that
//! `vision` and `daemon` do not import each other.
//!
//! Frame: everything is in the local ENU frame anchored at home ([`EnuM`], metres).
//!
//! A source is polled by the daemon's control loop (20 Hz by default) and must not block:
//! sources with their own IO (a camera, a socket) read it without waiting, or run a thread and
//! hand results over. It produces two kinds of output:
//! * [`Output::Estimate`]: dead-reckoned position (visual odometry), drifting with distance;
//! * [`Output::Fix`]: a relocalization against the map (the camera recognised mapped ground).

use crate::planner::EnuM;

/// A position estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    /// Daemon time of the estimate, seconds.
    pub time_s: f64,
    /// Horizontal position, home frame.
    pub position: EnuM,
    /// Horizontal velocity (east, north), m/s.
    pub vel_m_s: EnuM,
    /// One-sigma horizontal uncertainty, metres (grows with distance since the last fix).
    pub sigma_m: f64,
    /// Distance flown since the last fix (or the outage start), metres.
    pub since_fix_m: f64,
    /// The autopilot time the estimate is for (the camera frame's, on `time_boot_ms`),
    /// seconds; `None` when the source does not know it.
    pub autopilot_t_s: Option<f64>,
    /// For a fix: the id of the keyframe of the source's own map it matched (the vision
    /// map's), if the source has one.
    pub matched_keyframe: Option<u32>,
}

impl Estimate {
    /// Every number in it finite (and the uncertainty not negative): the daemon takes no
    /// other estimate, so one NaN cannot poison the executor's state.
    pub fn is_finite(&self) -> bool {
        self.time_s.is_finite()
            && self.position.is_finite()
            && self.vel_m_s.is_finite()
            && self.sigma_m.is_finite()
            && self.sigma_m >= 0.0
            && self.since_fix_m.is_finite()
            && self.autopilot_t_s.is_none_or(f64::is_finite)
    }
}

/// What a source produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Output {
    /// Odometry.
    Estimate(Estimate),
    /// A relocalization: the estimate is reset to this.
    Fix(Estimate),
}

/// A position source for the outage.
pub trait PositionSource: Send {
    /// For reports.
    fn name(&self) -> &'static str;
    /// The mapped path (home first) changed; relocalization matches against it.
    fn set_map(&mut self, points: &[EnuM]);
    /// The outage starts: the last GPS-corrected position and when it was good (daemon s).
    fn begin_outage(&mut self, at: EnuM, at_time_s: f64, now_s: f64);
    /// The outage is over (GPS back, or the flight ended).
    fn end_outage(&mut self);
    /// What the source produced since the last poll, oldest first.
    fn poll(&mut self, now_s: f64) -> Vec<Output>;
    /// Why the source could not carry an outage now (no camera, no map of its own yet);
    /// `None` when it is ready. The daemon does not take control while it says why not.
    fn unavailable(&mut self, now_s: f64) -> Option<String> {
        let _ = now_s;
        None
    }
    /// The geometric map of `home` was opened in `dir` (`reuse`: loaded from disk, same
    /// flight) or started afresh (a new flight, another home: `reuse` false). A source with
    /// a map of its own keeps it there under the same rules.
    fn open_map(
        &mut self,
        dir: &std::path::Path,
        home: crate::geo::LatLonDeg,
        reuse: bool,
        wall_s: f64,
    ) {
        let _ = (dir, home, reuse, wall_s);
    }
    /// Notes for the flight record since the last call (JSON objects).
    fn notes(&mut self) -> Vec<serde_json::Value> {
        Vec::new()
    }
    /// Counters for the flight record (frames, keyframes, queries, ...), if it has any.
    fn stats(&self) -> Option<serde_json::Value> {
        None
    }
    /// The daemon stops: end any thread of the source and wait for it at most `limit` (a
    /// vision thread mid-append to its map file finishes the record). Returns whether it
    /// ended in time (a source without a thread: at once).
    fn shutdown(&mut self, limit: std::time::Duration) -> bool {
        let _ = limit;
        true
    }
}
