//! The flight record: one folder per flight under `STATE_DIR/flights/`, written off the
//! control loop (each file has its own [`AppendWriter`]: a bounded queue and a thread; the
//! loop never waits for a disk). The layout is documented and versioned in
//! `docs/flight-record.md`; [`RECORD_VERSION`] is the version written.
//!
//! Files of a folder `flights/flight-<unix s>/`:
//! * `record.json`: manifest (version, start time, the settings a re-plan needs), written
//!   atomically at the start; `summary.json` (the counts below) atomically at the end.
//! * `events.jsonl`: every event line of the daemon (the same as `STATE_DIR/events.jsonl`).
//! * `keyframes.jsonl`: every keyframe of the map, as in `map.jsonl`.
//! * `estimates.jsonl`: every estimate the position source produced during an outage, with
//!   the autopilot's own position at that moment.
//! * `fixes.jsonl`: every relocalization fix, its sigma, the correction it made and the
//!   nearest keyframe.
//! * `plans.jsonl`: every planner request (in `homeward plan`'s request format) and the leg
//!   the daemon flew from its answer.
//! * `setpoints.jsonl`: every setpoint sent.
//! * `telemetry.tlog`: every MAVLink frame received from and sent to the link, each after a
//!   64-bit big-endian timestamp in microseconds since the Unix epoch (the layout MAVProxy
//!   writes and QGroundControl, MAVProxy and MAVExplorer read).
//!
//! Queue full (a disk slower than the flight): the line is dropped and counted in
//! `summary.json` and in the `record` event; a failing write is retried by the writer.
//! A crash can only cut each file's last record short; `homeward inspect` skips such a tail.

use super::estimator::Estimate;
use super::executor::Setpoint;
use super::map::Keyframe;
use super::writer::{AppendWriter, Push, Sink};
use crate::planner::{EnuM, MappedPath};
use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::{MAVLinkV2MessageRaw, MavHeader, Message};
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::fs::OpenOptions;
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// The layout version written in `record.json` (`homeward_record`).
pub const RECORD_VERSION: u32 = 1;

/// Where the flight folders are, under the state directory.
pub const FLIGHTS_DIR: &str = "flights";

/// Lines (or frames) a file's writer may hold queued.
const QUEUE: usize = 8192;

/// The line files of a record, in the order of [`Files`].
pub const LINE_FILES: [&str; 6] = [
    "events.jsonl",
    "keyframes.jsonl",
    "estimates.jsonl",
    "fixes.jsonl",
    "plans.jsonl",
    "setpoints.jsonl",
];

/// The telemetry log's file name.
pub const TLOG_FILE: &str = "telemetry.tlog";

fn wall_us() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() as u64)
}

/// Counts of the telemetry log: frames queued per message name and direction, and lost.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct TlogCounts {
    /// Frames received, by message name.
    pub received: BTreeMap<&'static str, u64>,
    /// Frames sent, by message name.
    pub sent: BTreeMap<&'static str, u64>,
    /// Frames not written (the queue was full or the log closed).
    pub dropped: u64,
}

#[derive(Default)]
struct TapInner {
    writer: Option<AppendWriter>,
    counts: TlogCounts,
    /// The sequence number written for sent frames (the connection numbers its frames the
    /// same way: from 0, one per send).
    sent_seq: u8,
}

/// The telemetry log's tap, shared by the link's reader task and its sender (both on the
/// daemon's runtime; the lock is held for one `try_send`). Inert until a recorder attaches a
/// file. Cloning shares it.
#[derive(Clone, Default)]
pub struct TlogTap(Arc<Mutex<TapInner>>);

impl std::fmt::Debug for TlogTap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("TlogTap")
    }
}

/// One tlog record: the timestamp, then the frame.
pub fn tlog_record(t_us: u64, header: MavHeader, msg: &MavMessage) -> Vec<u8> {
    let mut raw = MAVLinkV2MessageRaw::new();
    raw.serialize_message(header, msg);
    let frame = raw.raw_bytes();
    let mut out = Vec::with_capacity(8 + frame.len());
    out.extend_from_slice(&t_us.to_be_bytes());
    out.extend_from_slice(frame);
    out
}

impl TlogTap {
    fn log(&self, mut header: MavHeader, msg: &MavMessage, sent: bool) {
        let Ok(mut inner) = self.0.lock() else {
            return;
        };
        if sent {
            header.sequence = inner.sent_seq;
            inner.sent_seq = inner.sent_seq.wrapping_add(1);
        }
        let Some(w) = &inner.writer else {
            return;
        };
        let queued = matches!(w.push(tlog_record(wall_us(), header, msg)), Push::Queued);
        let c = &mut inner.counts;
        if queued {
            let name = msg.message_name();
            *if sent { &mut c.sent } else { &mut c.received }
                .entry(name)
                .or_insert(0) += 1;
        } else {
            c.dropped += 1;
        }
    }

    /// A frame received (any system).
    pub fn received(&self, header: MavHeader, msg: &MavMessage) {
        self.log(header, msg, false);
    }

    /// A frame sent by the daemon.
    pub fn sent(&self, header: MavHeader, msg: &MavMessage) {
        self.log(header, msg, true);
    }

    /// Starts logging into `writer` (the previous one, if any, is handed back with its
    /// counts, which are reset).
    fn attach(&self, writer: Option<AppendWriter>) -> (Option<AppendWriter>, TlogCounts) {
        match self.0.lock() {
            Ok(mut inner) => {
                let old = std::mem::replace(&mut inner.writer, writer);
                (old, std::mem::take(&mut inner.counts))
            }
            Err(_) => (None, TlogCounts::default()),
        }
    }
}

/// Settings written into `record.json` so a record can be re-planned offline.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordSettings {
    /// Drift bound, degrees.
    pub alpha_deg: f64,
    /// Planner strategy name.
    pub strategy: String,
    /// Keyframe spacing, metres.
    pub keyframe_spacing_m: f64,
    /// Setpoint rate, Hz.
    pub setpoint_hz: f64,
    /// Homing speed, m/s.
    pub speed_m_s: f64,
    /// The position source's name.
    pub estimator: String,
}

struct Open {
    dir: PathBuf,
    /// One writer per file of [`LINE_FILES`].
    lines: Vec<Option<AppendWriter>>,
    /// Lines dropped per file (queue full).
    dropped: [u64; LINE_FILES.len()],
    /// Lines queued per file.
    queued: [u64; LINE_FILES.len()],
    started_wall_s: f64,
}

/// The flight recorder (owned by the control loop; every call only queues).
pub struct Recorder {
    state_dir: PathBuf,
    keep: usize,
    settings: RecordSettings,
    tap: TlogTap,
    open: Option<Open>,
    /// The live folder has seen the vehicle armed (its flight has begun).
    seen_armed: bool,
    /// The vehicle's armed state at the last [`Self::vehicle_armed`].
    last_armed: Option<bool>,
    /// The last error (creating a folder, a file), to be said once by the daemon.
    pub error: Option<String>,
}

impl std::fmt::Debug for Recorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recorder")
            .field("dir", &self.dir())
            .finish()
    }
}

fn write_atomic(path: &Path, v: &Value) -> io::Result<()> {
    let tmp = path.with_extension("json.tmp");
    let mut f = std::fs::File::create(&tmp)?;
    f.write_all(format!("{v:#}\n").as_bytes())?;
    f.sync_data()?;
    drop(f);
    std::fs::rename(&tmp, path)
}

/// Flight folders of `state_dir`, oldest first (by the unix seconds in their name, then the
/// name).
pub fn flight_dirs(state_dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<(u64, String, PathBuf)> = std::fs::read_dir(state_dir.join(FLIGHTS_DIR))
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().to_string();
            let rest = name.strip_prefix("flight-")?;
            let secs: u64 = rest.split('-').next()?.parse().ok()?;
            e.path().is_dir().then(|| (secs, name, e.path()))
        })
        .collect();
    v.sort();
    v.into_iter().map(|(_, _, p)| p).collect()
}

/// Deletes all but the newest `keep` flight folders besides `current`. Returns those deleted.
pub fn prune_flights(state_dir: &Path, keep: usize, current: &Path) -> io::Result<Vec<PathBuf>> {
    let old: Vec<PathBuf> = flight_dirs(state_dir)
        .into_iter()
        .filter(|p| p != current)
        .collect();
    let n = old.len().saturating_sub(keep);
    let mut deleted = Vec::new();
    for p in old.into_iter().take(n) {
        std::fs::remove_dir_all(&p)?;
        deleted.push(p);
    }
    Ok(deleted)
}

impl Recorder {
    /// A recorder for `state_dir`, keeping `keep` finished flights besides the live one.
    /// Nothing is written until [`Self::start_flight`].
    /// `tap`: the link's ([`super::link::Link::tap`]).
    pub fn new(state_dir: &Path, keep: usize, settings: RecordSettings, tap: TlogTap) -> Self {
        Self {
            state_dir: state_dir.to_path_buf(),
            keep,
            settings,
            tap,
            open: None,
            seen_armed: false,
            last_armed: None,
            error: None,
        }
    }

    /// The tap the link logs its frames into.
    pub fn tap(&self) -> TlogTap {
        self.tap.clone()
    }

    /// The vehicle's armed state, from each of its HEARTBEATs: an arming after a disarm
    /// starts a new folder, unless the live one has not seen the vehicle armed yet (the
    /// folder opened when the daemon started holds the first flight). Returns the folders
    /// deleted when a new one started.
    pub fn vehicle_armed(&mut self, armed: bool, wall_s: f64) -> Option<Vec<PathBuf>> {
        let rearmed = armed && self.last_armed == Some(false);
        self.last_armed = Some(armed);
        let started = (rearmed && self.seen_armed && self.open.is_some()).then(|| {
            self.seen_armed = false;
            self.start_flight(wall_s)
        });
        self.seen_armed |= armed;
        started
    }

    /// The live flight's folder.
    pub fn dir(&self) -> Option<&Path> {
        self.open.as_ref().map(|o| o.dir.as_path())
    }

    /// Closes the live folder (if any) and starts a new one; older folders beyond the
    /// retention limit are deleted. Returns the folders deleted. On failure nothing is
    /// recorded until the next start (the error is in [`Self::error`]).
    pub fn start_flight(&mut self, wall_s: f64) -> Vec<PathBuf> {
        self.close(Duration::from_secs(1));
        match self.try_start(wall_s) {
            Ok(deleted) => deleted,
            Err(e) => {
                self.error = Some(format!("flight record in {:?}: {e}", self.state_dir));
                Vec::new()
            }
        }
    }

    fn try_start(&mut self, wall_s: f64) -> io::Result<Vec<PathBuf>> {
        let base = self.state_dir.join(FLIGHTS_DIR);
        std::fs::create_dir_all(&base)?;
        let secs = wall_s.max(0.0) as u64;
        let mut dir = base.join(format!("flight-{secs}"));
        let mut n = 1;
        while dir.exists() {
            dir = base.join(format!("flight-{secs}-{n}"));
            n += 1;
        }
        std::fs::create_dir(&dir)?;
        let s = &self.settings;
        write_atomic(
            &dir.join("record.json"),
            &json!({
                "homeward_record": RECORD_VERSION,
                "homeward_version": env!("CARGO_PKG_VERSION"),
                "started_wall_s": wall_s,
                "alpha_deg": s.alpha_deg,
                "strategy": s.strategy,
                "keyframe_spacing_m": s.keyframe_spacing_m,
                "setpoint_hz": s.setpoint_hz,
                "speed_m_s": s.speed_m_s,
                "estimator": s.estimator,
                "files": LINE_FILES.iter().chain([TLOG_FILE].iter()).collect::<Vec<_>>(),
            }),
        )?;
        let open_file = |name: &str| -> io::Result<AppendWriter> {
            let file = OpenOptions::new()
                .create(true)
                .append(true)
                .open(dir.join(name))?;
            AppendWriter::spawn(
                name,
                Sink::File {
                    file,
                    durable: false,
                },
                QUEUE,
            )
        };
        let mut lines = Vec::new();
        for name in LINE_FILES {
            lines.push(Some(open_file(name)?));
        }
        let tlog = open_file(TLOG_FILE)?;
        self.tap.attach(Some(tlog));
        let deleted = prune_flights(&self.state_dir, self.keep, &dir)?;
        self.open = Some(Open {
            dir,
            lines,
            dropped: [0; LINE_FILES.len()],
            queued: [0; LINE_FILES.len()],
            started_wall_s: wall_s,
        });
        Ok(deleted)
    }

    fn push(&mut self, file: usize, v: &Value) {
        if self.open.is_none() {
            return;
        }
        let mut line = v.to_string().into_bytes();
        line.push(b'\n');
        self.push_raw(file, line);
    }

    fn push_raw(&mut self, file: usize, line: Vec<u8>) {
        let Some(o) = &mut self.open else {
            return;
        };
        let Some(Some(w)) = o.lines.get(file) else {
            return;
        };
        if matches!(w.push(line), Push::Queued) {
            o.queued[file] += 1;
        } else {
            o.dropped[file] += 1;
        }
    }

    /// An event line (with its newline), as written to `events.jsonl`.
    pub fn event_line(&mut self, line: &[u8]) {
        self.push_raw(0, line.to_vec());
    }

    /// A keyframe of the map.
    pub fn keyframe(&mut self, t_s: f64, n: usize, k: &Keyframe) {
        if let Ok(mut v) = serde_json::to_value(k) {
            v["t_s"] = json!(t_s);
            v["n"] = json!(n);
            self.push(1, &v);
        }
    }

    /// An estimate of the position source, and the autopilot's own position (home frame)
    /// when it had one.
    pub fn estimate(&mut self, t_s: f64, e: &Estimate, autopilot: Option<EnuM>) {
        self.push(
            2,
            &json!({
                "t_s": t_s, "time_s": e.time_s, "position": [e.position.x, e.position.y],
                "vel_m_s": [e.vel_m_s.x, e.vel_m_s.y], "sigma_m": e.sigma_m,
                "since_fix_m": e.since_fix_m, "autopilot_t_s": e.autopilot_t_s,
                "autopilot": autopilot.map(|p| [p.x, p.y]),
            }),
        );
    }

    /// A relocalization fix: `before` is the estimate it replaced; `keyframes` the map (the
    /// nearest keyframe is recorded).
    pub fn fix(
        &mut self,
        t_s: f64,
        e: &Estimate,
        before: Option<&Estimate>,
        keyframes: &[Keyframe],
    ) {
        let p = e.position;
        let nearest = keyframes
            .iter()
            .enumerate()
            .map(|(i, k)| (i, (k.enu.east_m - p.x).hypot(k.enu.north_m - p.y)))
            .min_by(|a, b| a.1.total_cmp(&b.1));
        let correction = before.map(|b| [p.x - b.position.x, p.y - b.position.y]);
        self.push(
            3,
            &json!({
                "t_s": t_s, "time_s": e.time_s, "position": [p.x, p.y], "sigma_m": e.sigma_m,
                "autopilot_t_s": e.autopilot_t_s, "correction_m": correction,
                "keyframe": nearest.map(|n| n.0), "keyframe_dist_m": nearest.map(|n| n.1),
                "matched_keyframe": e.matched_keyframe,
            }),
        );
    }
}

/// The planner request of a leg planned from `from` on the executor's map (the GPS-loss
/// point included), in `homeward plan`'s format. As the executor does with a fix, `from` is
/// snapped onto the nearest mapped segment: that segment is the request's `edge` and the
/// snapped point its `position`.
pub fn plan_request(map: &MappedPath, from: EnuM, alpha_deg: f64, strategy: &str) -> Value {
    let pts = map.points();
    let (edge, position, _) = super::estimator::nearest_on_map(map, from);
    json!({
        "keyframes": pts.iter().map(|p| [p.x, p.y]).collect::<Vec<_>>(),
        "position": [position.x, position.y], "edge": edge, "alpha_deg": alpha_deg,
        "strategy": strategy,
    })
}

impl Recorder {
    /// A planner request (as `homeward plan` takes it) and the leg flown from its answer.
    pub fn plan(&mut self, t_s: f64, request: Value, answer: Value) {
        self.push(
            4,
            &json!({"t_s": t_s, "request": request, "answer": answer}),
        );
    }

    /// A setpoint sent: `kind` `velocity`, `position` or `hold`.
    pub fn setpoint(
        &mut self,
        t_s: f64,
        kind: &str,
        position: Option<EnuM>,
        sp: &Setpoint,
        hold_ned: Option<[f64; 3]>,
    ) {
        self.push(
            5,
            &json!({
                "t_s": t_s, "kind": kind, "position": position.map(|p| [p.x, p.y]),
                "vel_m_s": [sp.vel_m_s.x, sp.vel_m_s.y], "up_m_s": sp.up_m_s,
                "hold_ned": hold_ned,
            }),
        );
    }

    /// What has been recorded in the live folder so far (for the `record` event).
    pub fn summary(&self) -> Value {
        let Some(o) = &self.open else {
            return Value::Null;
        };
        let counts = match self.tap.0.lock() {
            Ok(i) => i.counts.clone(),
            Err(_) => TlogCounts::default(),
        };
        let files: BTreeMap<&str, Value> = LINE_FILES
            .iter()
            .enumerate()
            .map(|(i, n)| (*n, json!({"lines": o.queued[i], "dropped": o.dropped[i]})))
            .collect();
        json!({
            "dir": o.dir.display().to_string(),
            "homeward_record": RECORD_VERSION,
            "started_wall_s": o.started_wall_s,
            "files": files,
            "tlog": {
                "received": counts.received, "sent": counts.sent, "dropped": counts.dropped,
                "frames": counts.received.values().chain(counts.sent.values()).sum::<u64>(),
            },
        })
    }

    /// Closes the live folder: waits up to `limit` for each file's queue, writes
    /// `summary.json`. Returns the summary (`null` if nothing was open).
    pub fn close(&mut self, limit: Duration) -> Value {
        let summary = self.summary();
        let Some(mut o) = self.open.take() else {
            return summary;
        };
        let (tlog, _) = self.tap.attach(None);
        for w in o.lines.iter_mut().flatten() {
            w.close(limit);
        }
        if let Some(mut w) = tlog {
            w.close(limit);
        }
        if let Err(e) = write_atomic(&o.dir.join("summary.json"), &summary) {
            self.error = Some(format!("{:?}: summary.json: {e}", o.dir));
        }
        summary
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::ardupilotmega::{
        HEARTBEAT_DATA, MavAutopilot, MavModeFlag, MavState, MavType,
    };

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("homeward-record-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn settings() -> RecordSettings {
        RecordSettings {
            alpha_deg: 10.0,
            strategy: "homeward".into(),
            keyframe_spacing_m: 5.0,
            setpoint_hz: 20.0,
            speed_m_s: 8.0,
            estimator: "vision".into(),
        }
    }

    fn heartbeat() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        })
    }

    #[test]
    fn a_flight_folder_has_every_file_and_the_tlog_layout() {
        let dir = tmp("layout");
        let mut r = Recorder::new(&dir, 2, settings(), TlogTap::default());
        r.start_flight(1000.0);
        let tap = r.tap();
        let h = MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: 7,
        };
        for _ in 0..3 {
            tap.received(h, &heartbeat());
        }
        tap.sent(h, &heartbeat());
        r.event_line(b"{\"event\":\"started\"}\n");
        let s = r.close(Duration::from_secs(5));
        assert_eq!(s["tlog"]["received"]["HEARTBEAT"], 3);
        assert_eq!(s["tlog"]["sent"]["HEARTBEAT"], 1);
        let f = dir.join("flights/flight-1000");
        for name in LINE_FILES
            .iter()
            .chain([TLOG_FILE, "record.json", "summary.json"].iter())
        {
            assert!(f.join(name).exists(), "{name}");
        }
        let tlog = std::fs::read(f.join(TLOG_FILE)).unwrap();
        // 4 records: 8-byte big-endian timestamp, then a MAVLink 2 frame (0xFD).
        let mut at = 0;
        let mut n = 0;
        while at < tlog.len() {
            let t_us = u64::from_be_bytes(tlog[at..at + 8].try_into().unwrap());
            assert!(t_us > 1_600_000_000_000_000, "{t_us}");
            assert_eq!(tlog[at + 8], 0xFD);
            let len = tlog[at + 9] as usize;
            at += 8 + 10 + len + 2;
            n += 1;
        }
        assert_eq!((n, at), (4, tlog.len()));
        let manifest: Value =
            serde_json::from_str(&std::fs::read_to_string(f.join("record.json")).unwrap()).unwrap();
        assert_eq!(manifest["homeward_record"], RECORD_VERSION);
    }

    #[test]
    fn flights_beyond_the_limit_are_deleted_oldest_first_never_the_live_one() {
        let dir = tmp("prune");
        let mut r = Recorder::new(&dir, 2, settings(), TlogTap::default());
        for s in [10.0, 20.0, 30.0, 40.0] {
            r.start_flight(s);
        }
        let names: Vec<String> = flight_dirs(&dir)
            .iter()
            .map(|p| p.file_name().unwrap().to_string_lossy().to_string())
            .collect();
        assert_eq!(names, ["flight-20", "flight-30", "flight-40"]);
        assert_eq!(r.dir(), Some(dir.join("flights/flight-40").as_path()));
        r.start_flight(40.0); // same second: a suffix
        assert!(dir.join("flights/flight-40-1").exists());
        r.close(Duration::from_secs(1));
    }

    #[test]
    fn a_new_folder_at_each_arming_after_the_first_flight() {
        let dir = tmp("arming");
        let mut r = Recorder::new(&dir, 5, settings(), TlogTap::default());
        r.start_flight(100.0);
        // Disarmed at start, armed: the first flight stays in the start-up folder.
        assert!(r.vehicle_armed(false, 101.0).is_none());
        assert!(r.vehicle_armed(true, 102.0).is_none());
        assert!(r.vehicle_armed(false, 150.0).is_none());
        assert!(r.vehicle_armed(true, 200.0).is_some());
        assert!(r.dir().unwrap().ends_with("flight-200"));
        // A daemon started mid-flight (armed at its first HEARTBEAT): the next arming is a
        // new flight.
        let mut r2 = Recorder::new(&tmp("arming2"), 5, settings(), TlogTap::default());
        r2.start_flight(300.0);
        assert!(r2.vehicle_armed(true, 301.0).is_none());
        assert!(r2.vehicle_armed(false, 302.0).is_none());
        assert!(r2.vehicle_armed(true, 400.0).is_some());
        r.close(Duration::from_secs(1));
        r2.close(Duration::from_secs(1));
    }
}
