//! Reading a flight record folder (`docs/flight-record.md`), as far as it is readable:
//! every line or frame that cannot be read is skipped and counted in [`Record::notes`];
//! nothing here panics on any input (the fuzz test in `tests/inspect.rs` cuts and flips the
//! recorded files).

use crate::daemon::record::{FLIGHTS_DIR, RECORD_VERSION, TLOG_FILE, flight_dirs};
use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::{MavlinkVersion, Message};
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Files larger than this are read only up to it (a record is about 55 MiB per hour of
/// flight at the demo's rates, `docs/flight-record.md`).
pub const MAX_FILE_BYTES: u64 = 2 << 30;

/// A position and time from a line file.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimedXy {
    /// Daemon time, seconds since its start.
    pub t_s: f64,
    /// East, north in the home frame, metres.
    pub xy_m: [f64; 2],
}

/// One estimate line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EstimateRow {
    /// When and where.
    pub at: TimedXy,
    /// One-sigma horizontal uncertainty, metres.
    pub sigma_m: f64,
    /// The autopilot's own position then (home frame), if it had one.
    pub autopilot_m: Option<[f64; 2]>,
}

/// One fix line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FixRow {
    /// When and where.
    pub at: TimedXy,
    /// One-sigma horizontal uncertainty, metres.
    pub sigma_m: f64,
    /// What the fix moved the estimate by (east, north), metres.
    pub correction_m: Option<[f64; 2]>,
    /// The nearest keyframe's index.
    pub keyframe: Option<u64>,
}

/// One keyframe line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KeyframeRow {
    /// East, north, up in the home frame, metres.
    pub enu_m: [f64; 3],
    /// WGS84 latitude, longitude (degrees) and altitude (metres).
    pub lat_lon_alt: [f64; 3],
}

/// A GLOBAL_POSITION_INT from the telemetry log.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GlobalRow {
    /// Wall time, seconds since the epoch (the tlog's stamp).
    pub wall_s: f64,
    /// Latitude, longitude (degrees), altitude AMSL (metres).
    pub lat_lon_alt: [f64; 3],
    /// Height above home, metres.
    pub rel_alt_m: f64,
    /// Ground speed, m/s.
    pub speed_m_s: f64,
}

/// What the telemetry log holds.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Tlog {
    /// Frames read, by message name (both directions).
    pub counts: BTreeMap<String, u64>,
    /// Frames of the daemon (its source component), by message name.
    pub sent: BTreeMap<String, u64>,
    /// The autopilot's positions.
    pub global: Vec<GlobalRow>,
    /// HEARTBEATs of the autopilot: wall time, armed, custom mode, MAV_TYPE name.
    pub heartbeats: Vec<(f64, bool, u32, String)>,
    /// EXTENDED_SYS_STATE landed states: wall time, state name.
    pub landed: Vec<(f64, String)>,
    /// HOME_POSITION (latitude, longitude degrees, altitude metres), the last.
    pub home: Option<[f64; 3]>,
    /// Bytes skipped (corrupt or cut frames).
    pub skipped_bytes: u64,
    /// Frames whose id this dialect does not know (skipped by their length).
    pub unknown_frames: u64,
}

/// A flight record, read.
#[derive(Debug, Clone, Default)]
pub struct Record {
    /// The folder (or, for a state directory from before flight records, that directory).
    pub dir: PathBuf,
    /// The layout version (`record.json`'s `homeward_record`); 0 for a state directory from
    /// before flight records (events and map only).
    pub version: u32,
    /// `record.json`.
    pub manifest: Value,
    /// `summary.json`, written when the daemon closed the folder (absent after a crash).
    pub closing: Value,
    /// Every event line.
    pub events: Vec<Value>,
    /// The keyframe map.
    pub keyframes: Vec<KeyframeRow>,
    /// Estimates during outages.
    pub estimates: Vec<EstimateRow>,
    /// Fixes.
    pub fixes: Vec<FixRow>,
    /// Planner requests and answers (`{t_s, request, answer}`).
    pub plans: Vec<Value>,
    /// Setpoints sent: time, kind, position (home frame) if known.
    pub setpoints: Vec<(f64, String, Option<[f64; 2]>)>,
    /// The telemetry log.
    pub tlog: Tlog,
    /// What could not be read, one line each.
    pub notes: Vec<String>,
}

fn xy(v: &Value) -> Option<[f64; 2]> {
    let a = v.as_array()?;
    let x = a.first()?.as_f64()?;
    let y = a.get(1)?.as_f64()?;
    (x.is_finite() && y.is_finite()).then_some([x, y])
}

fn num(v: &Value, key: &str) -> Option<f64> {
    v.get(key)?.as_f64().filter(|x| x.is_finite())
}

fn read_capped(path: &Path) -> std::io::Result<Vec<u8>> {
    use std::io::Read;
    let f = std::fs::File::open(path)?;
    let mut buf = Vec::new();
    f.take(MAX_FILE_BYTES).read_to_end(&mut buf)?;
    Ok(buf)
}

/// The JSON lines of `name` in `dir` (skipped lines noted); empty if the file is absent.
fn lines(dir: &Path, name: &str, notes: &mut Vec<String>, required: bool) -> Vec<Value> {
    let path = dir.join(name);
    let bytes = match read_capped(&path) {
        Ok(b) => b,
        Err(e) => {
            if required || e.kind() != std::io::ErrorKind::NotFound {
                notes.push(format!("{name}: not read ({e})"));
            }
            return Vec::new();
        }
    };
    let mut out = Vec::new();
    let mut bad = 0usize;
    let mut cut_tail = false;
    let n = bytes.split(|b| *b == b'\n').count();
    for (i, line) in bytes.split(|b| *b == b'\n').enumerate() {
        if line.iter().all(u8::is_ascii_whitespace) {
            continue;
        }
        // map.jsonl lines carry a tab and a checksum after the JSON.
        let json = match line.iter().rposition(|b| *b == b'\t') {
            Some(tab) => {
                let crc = std::str::from_utf8(&line[tab + 1..])
                    .ok()
                    .and_then(|s| u32::from_str_radix(s.trim(), 16).ok());
                if crc != Some(crc32fast::hash(&line[..tab])) {
                    bad += 1;
                    continue;
                }
                &line[..tab]
            }
            None => line,
        };
        match serde_json::from_slice::<Value>(json) {
            Ok(v) if v.is_object() => out.push(v),
            _ if i + 1 == n => cut_tail = true,
            _ => bad += 1,
        }
    }
    if bad > 0 {
        notes.push(format!("{name}: {bad} unreadable lines skipped"));
    }
    if cut_tail {
        notes.push(format!(
            "{name}: the last line is cut short (a crash or a full disk mid-write): skipped"
        ));
    }
    out
}

/// A plausible tlog stamp: 2001 to 2100, in microseconds since the epoch.
fn plausible_us(t: u64) -> bool {
    (1_000_000_000_000_000..4_102_444_800_000_000).contains(&t)
}

/// Reads a telemetry log as far as it is readable: a record whose frame fails its checksum
/// (or is cut) is skipped byte by byte until the next plausible record.
pub fn read_tlog(bytes: &[u8], own_component: u8) -> Tlog {
    let mut t = Tlog::default();
    let mut at = 0usize;
    while at + 8 < bytes.len() {
        match frame_at(bytes, at) {
            Some((len, parsed, sys_comp)) => {
                let stamp = bytes.get(at..at + 8).and_then(|s| s.try_into().ok());
                let wall_s = stamp.map_or(0.0, |s| u64::from_be_bytes(s) as f64 * 1e-6);
                match parsed {
                    Some(m) => t.add(wall_s, &m, sys_comp.1 == own_component),
                    None => t.unknown_frames += 1,
                }
                at += 8 + len;
            }
            None => {
                t.skipped_bytes += 1;
                at += 1;
            }
        }
    }
    t.skipped_bytes += (bytes.len() - at.min(bytes.len())) as u64;
    t
}

/// The frame of the record at `at`: its length, the message (`None`: an id this dialect
/// does not know) and (system, component); `None` if no valid record starts there.
fn frame_at(b: &[u8], at: usize) -> Option<(usize, Option<MavMessage>, (u8, u8))> {
    let stamp = u64::from_be_bytes(b.get(at..at + 8)?.try_into().ok()?);
    if !plausible_us(stamp) {
        return None;
    }
    let f = b.get(at + 8..)?;
    let (version, hdr, len, sys, comp, id, sig) = match *f.first()? {
        0xFD => {
            let len = usize::from(*f.get(1)?);
            let incompat = *f.get(2)?;
            let id = u32::from_le_bytes([*f.get(7)?, *f.get(8)?, *f.get(9)?, 0]);
            let sig = if incompat & 1 != 0 { 13 } else { 0 };
            (MavlinkVersion::V2, 10, len, *f.get(5)?, *f.get(6)?, id, sig)
        }
        0xFE => {
            let len = usize::from(*f.get(1)?);
            (
                MavlinkVersion::V1,
                6,
                len,
                *f.get(3)?,
                *f.get(4)?,
                u32::from(*f.get(5)?),
                0,
            )
        }
        _ => return None,
    };
    let total = hdr + len + 2 + sig;
    let frame = f.get(..total)?;
    let payload = frame.get(hdr..hdr + len)?;
    let crc_got = u16::from_le_bytes([*frame.get(hdr + len)?, *frame.get(hdr + len + 1)?]);
    let extra = MavMessage::extra_crc(id);
    let known = MavMessage::default_message_from_id(id).is_some();
    if !known {
        // Cannot check an unknown id's checksum: accept it only if the next record (or the
        // end) follows.
        let next = at + 8 + total;
        return (next == b.len() || frame_at_header_ok(b, next)).then_some((
            total,
            None,
            (sys, comp),
        ));
    }
    let crc = mavlink::calculate_crc(frame.get(1..hdr + len)?, extra);
    if crc != crc_got {
        return None;
    }
    let msg = MavMessage::parse(version, id, payload).ok();
    Some((total, msg, (sys, comp)))
}

fn frame_at_header_ok(b: &[u8], at: usize) -> bool {
    b.get(at..at + 8)
        .and_then(|s| s.try_into().ok())
        .is_some_and(|s| plausible_us(u64::from_be_bytes(s)))
        && matches!(b.get(at + 8), Some(0xFD | 0xFE))
}

impl Tlog {
    fn add(&mut self, wall_s: f64, m: &MavMessage, ours: bool) {
        let name = m.message_name().to_string();
        if ours {
            *self.sent.entry(name.clone()).or_insert(0) += 1;
        }
        *self.counts.entry(name).or_insert(0) += 1;
        if ours {
            return;
        }
        match m {
            MavMessage::GLOBAL_POSITION_INT(g) => {
                let lat = f64::from(g.lat) * 1e-7;
                let lon = f64::from(g.lon) * 1e-7;
                if lat.abs() <= 90.0 && lon.abs() <= 180.0 && (g.lat != 0 || g.lon != 0) {
                    self.global.push(GlobalRow {
                        wall_s,
                        lat_lon_alt: [lat, lon, f64::from(g.alt) * 1e-3],
                        rel_alt_m: f64::from(g.relative_alt) * 1e-3,
                        speed_m_s: f64::from(g.vx).hypot(f64::from(g.vy)) * 0.01,
                    });
                }
            }
            MavMessage::HEARTBEAT(h) => {
                use mavlink::dialects::ardupilotmega::{MavAutopilot, MavModeFlag};
                if matches!(
                    h.autopilot,
                    MavAutopilot::MAV_AUTOPILOT_PX4 | MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA
                ) {
                    let armed = h
                        .base_mode
                        .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                    self.heartbeats.push((
                        wall_s,
                        armed,
                        h.custom_mode,
                        format!("{:?}", h.mavtype),
                    ));
                }
            }
            MavMessage::EXTENDED_SYS_STATE(e) => {
                let s = format!("{:?}", e.landed_state);
                if self.landed.last().is_none_or(|l| l.1 != s) {
                    self.landed.push((wall_s, s));
                }
            }
            MavMessage::HOME_POSITION(h) => {
                let lat = f64::from(h.latitude) * 1e-7;
                let lon = f64::from(h.longitude) * 1e-7;
                if lat.abs() <= 90.0 && lon.abs() <= 180.0 {
                    self.home = Some([lat, lon, f64::from(h.altitude) * 1e-3]);
                }
            }
            _ => {}
        }
    }
}

/// What `PATH` names: a flight folder, a state directory (its latest flight, or the
/// state directory itself when it is from before flight records), or an error that says
/// what was expected.
pub fn resolve(path: &Path) -> Result<PathBuf, String> {
    if !path.exists() {
        return Err(format!("{}: no such file or directory", path.display()));
    }
    if path.join("record.json").exists() || path.join(TLOG_FILE).exists() {
        return Ok(path.to_path_buf());
    }
    if let Some(latest) = flight_dirs(path).pop() {
        return Ok(latest);
    }
    if path.join("events.jsonl").exists() {
        return Ok(path.to_path_buf()); // a state directory from before flight records
    }
    Err(format!(
        "{}: neither a flight record folder (record.json) nor a state directory ({FLIGHTS_DIR}/ or events.jsonl)",
        path.display()
    ))
}

/// Reads the record at `path` (see [`resolve`]).
pub fn read(path: &Path) -> Result<Record, String> {
    let dir = resolve(path)?;
    let mut notes = Vec::new();
    let mut r = Record {
        dir: dir.clone(),
        ..Record::default()
    };
    let manifest = read_capped(&dir.join("record.json"))
        .ok()
        .and_then(|b| serde_json::from_slice::<Value>(&b).ok());
    let legacy = manifest.is_none() && !dir.join(TLOG_FILE).exists();
    match &manifest {
        Some(m) => {
            let v = m
                .get("homeward_record")
                .and_then(Value::as_u64)
                .unwrap_or(0);
            r.version = u32::try_from(v).unwrap_or(u32::MAX);
            if r.version > RECORD_VERSION {
                notes.push(format!(
                    "record version {} is newer than this homeward reads ({RECORD_VERSION}): read as far as it is understood",
                    r.version
                ));
            }
        }
        None if legacy => {
            notes.push(
                "a state directory from before flight records (record version 0): only events.jsonl and map.jsonl are read; no telemetry log, estimates, fixes, plans or setpoints"
                    .into(),
            );
        }
        None => {
            r.version = RECORD_VERSION;
            notes.push("record.json: missing or unreadable (read as the current version)".into());
        }
    }
    r.manifest = manifest.unwrap_or(Value::Null);
    r.closing = read_capped(&dir.join("summary.json"))
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok())
        .unwrap_or(Value::Null);
    if !legacy && r.closing.is_null() {
        notes.push("summary.json: absent (the daemon did not close this record: still flying, or it crashed)".into());
    }
    r.events = lines(&dir, "events.jsonl", &mut notes, true);
    let kf_lines = if legacy {
        lines(&dir, "map.jsonl", &mut notes, false)
    } else {
        lines(&dir, "keyframes.jsonl", &mut notes, false)
    };
    // A folder's map starts again at `n` = 1 when the daemon began a new one in it (a map
    // loaded at start-up, then replaced by a new flight's at the arming): the last is the map.
    let first = if legacy {
        0
    } else {
        kf_lines
            .iter()
            .rposition(|v| v.get("n").and_then(Value::as_u64) == Some(1))
            .unwrap_or(0)
    };
    r.keyframes = kf_lines[first..]
        .iter()
        .filter_map(|v| {
            let e = v.get("enu")?;
            let p = v.get("position")?;
            Some(KeyframeRow {
                enu_m: [
                    num(e, "east_m")?,
                    num(e, "north_m")?,
                    num(e, "up_m").unwrap_or(0.0),
                ],
                lat_lon_alt: [
                    num(p, "lat_deg")?,
                    num(p, "lon_deg")?,
                    num(p, "alt_m").unwrap_or(0.0),
                ],
            })
        })
        .collect();
    if legacy {
        r.tlog = Tlog::default();
    } else {
        r.estimates = lines(&dir, "estimates.jsonl", &mut notes, false)
            .iter()
            .filter_map(|v| {
                Some(EstimateRow {
                    at: TimedXy {
                        t_s: num(v, "t_s")?,
                        xy_m: xy(v.get("position")?)?,
                    },
                    sigma_m: num(v, "sigma_m").unwrap_or(0.0),
                    autopilot_m: v.get("autopilot").and_then(xy),
                })
            })
            .collect();
        r.fixes = lines(&dir, "fixes.jsonl", &mut notes, false)
            .iter()
            .filter_map(|v| {
                Some(FixRow {
                    at: TimedXy {
                        t_s: num(v, "t_s")?,
                        xy_m: xy(v.get("position")?)?,
                    },
                    sigma_m: num(v, "sigma_m").unwrap_or(0.0),
                    correction_m: v.get("correction_m").and_then(xy),
                    keyframe: v.get("keyframe").and_then(Value::as_u64),
                })
            })
            .collect();
        r.plans = lines(&dir, "plans.jsonl", &mut notes, false);
        r.setpoints = lines(&dir, "setpoints.jsonl", &mut notes, false)
            .iter()
            .filter_map(|v| {
                Some((
                    num(v, "t_s")?,
                    v.get("kind")?.as_str()?.to_string(),
                    v.get("position").and_then(xy),
                ))
            })
            .collect();
        match read_capped(&dir.join(TLOG_FILE)) {
            Ok(b) => {
                r.tlog = read_tlog(
                    &b,
                    crate::daemon::config::Config::default()
                        .link
                        .source_component,
                );
                if r.tlog.skipped_bytes > 0 {
                    notes.push(format!(
                        "{TLOG_FILE}: {} bytes skipped (corrupt or cut frames)",
                        r.tlog.skipped_bytes
                    ));
                }
            }
            Err(e) => notes.push(format!("{TLOG_FILE}: not read ({e})")),
        }
    }
    r.notes = notes;
    Ok(r)
}
