//! What happened in a flight, from its record: the terminal summary and `--json`.
//!
//! Times are the daemon's (`t_s`: seconds since it started); telemetry-log times are moved
//! onto it by the offset between the events' `wall_s` and `t_s`. Keys of the JSON object:
//! `docs/inspect.md`.

use super::read::Record;
use crate::geo::{LatLonDeg, LocalFrame};
use serde::Serialize;
use serde_json::Value;

/// One leg of the homing.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct LegSummary {
    /// `shortcut`, `follow`, `join`, `direct (home in sight)`, ...
    pub kind: String,
    /// The planner's case.
    pub case: String,
    /// Start, daemon seconds.
    pub start_s: f64,
    /// Duration, seconds (to the next leg, the arrival or the end of the homing).
    pub duration_s: f64,
    /// Where it was planned from (home frame), metres.
    pub from_m: [f64; 2],
    /// Shortcut direction (unit, east/north), if a shortcut.
    pub direction: Option<[f64; 2]>,
    /// Length flown by the estimate, metres.
    pub length_m: f64,
    /// Drift area of a shortcut: the cone of half-angle alpha over the length flown,
    /// L^2 tan(alpha), square metres (`null` for other legs).
    pub drift_area_m2: Option<f64>,
    /// The first fix at or after its end: position (home frame) and one-sigma error, metres.
    pub end_fix: Option<FixAt>,
}

/// A fix.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct FixAt {
    /// Daemon seconds.
    pub t_s: f64,
    /// Home frame, metres.
    pub position_m: [f64; 2],
    /// One-sigma horizontal error estimate, metres.
    pub sigma_m: f64,
    /// What it moved the estimate by, metres.
    pub correction_m: Option<f64>,
}

/// A GPS verdict change.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct GpsChange {
    /// Daemon seconds.
    pub t_s: f64,
    /// `healthy`, `suspect`, `lost`.
    pub health: String,
    /// The detector's verdict as the daemon logged it (`Lost { since_s: .., reason: .. }`).
    pub detail: String,
    /// The reason in words (`fix type 1`, `eph 12.0 m`, ...), from `detail`.
    pub reason: String,
}

/// The detector's reason in words, from the verdict the daemon logged (its `Debug` form:
/// `Suspect { since_s: 40.3, reason: FixType(1) }`); an unknown form is given as it is.
pub fn gps_reason(detail: &str) -> String {
    let Some((_, rest)) = detail.split_once("reason: ") else {
        return match detail.split_once(" { since_s: ") {
            Some(("Recovering", t)) => {
                format!("good again since {} s", t.trim_end_matches([' ', '}']))
            }
            _ => detail.to_lowercase(),
        };
    };
    let rest = rest.strip_suffix(" }").unwrap_or(rest);
    let arg = |name: &str| {
        rest.strip_prefix(name)
            .and_then(|r| r.strip_prefix('('))
            .and_then(|r| r.strip_suffix(')'))
    };
    let num = |name: &str| arg(name).and_then(|a| a.parse::<f64>().ok());
    if let Some(t) = arg("FixType") {
        format!("fix type {t}")
    } else if let Some(x) = num("Timeout") {
        format!("no GPS_RAW_INT for {x:.1} s")
    } else if let Some(x) = num("Eph") {
        format!("eph {x:.1} m")
    } else if let Some(n) = arg("Satellites") {
        format!("{n} satellites")
    } else if let Some(j) = rest.strip_prefix("Jump { ") {
        let field = |k: &str| {
            j.split(", ").find_map(|kv| {
                kv.strip_prefix(k)?
                    .trim_end_matches([' ', '}'])
                    .parse::<f64>()
                    .ok()
            })
        };
        match (field("dist_m: "), field("allowed_m: ")) {
            (Some(d), Some(a)) => format!("position jumped {d:.0} m (at most {a:.0} m possible)"),
            _ => rest.to_string(),
        }
    } else {
        rest.to_string()
    }
}

/// A flight, summarized (the `--json` object).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Summary {
    /// The record folder.
    pub dir: String,
    /// Layout version (0: a state directory from before flight records).
    pub record_version: u32,
    /// `px4`, `ardupilot`, or `null` when no autopilot was heard.
    pub flavour: Option<String>,
    /// The autopilot's MAV_TYPE and system id.
    pub vehicle: Option<String>,
    /// Record span, seconds.
    pub duration_s: f64,
    /// First armed, daemon seconds.
    pub armed_s: Option<f64>,
    /// Take-off (first in air), daemon seconds.
    pub takeoff_s: Option<f64>,
    /// Landing (on ground after the take-off), daemon seconds.
    pub landed_s: Option<f64>,
    /// GPS verdict changes.
    pub gps: Vec<GpsChange>,
    /// GPS lost (outage start), daemon seconds.
    pub outage_s: Option<f64>,
    /// From the confirmed GPS loss to control, seconds (the takeover latency).
    pub takeover_s: Option<f64>,
    /// The legs.
    pub legs: Vec<LegSummary>,
    /// Fixes received.
    pub fixes: usize,
    /// Every fix.
    pub fix_list: Vec<FixAt>,
    /// Arrival over home, daemon seconds.
    pub arrived_s: Option<f64>,
    /// Distance flown while homing, by the estimate, metres.
    pub flown_m: Option<f64>,
    /// Straight line from the homing start to home, metres.
    pub direct_m: Option<f64>,
    /// flown / direct.
    pub flown_over_direct: Option<f64>,
    /// Distance from home at touchdown by the last estimate (not the truth), metres.
    pub home_error_m: Option<f64>,
    /// `arrived`, `homing_failed`, `yielded`, `no_takeover`, `no_outage`, `in_progress`.
    pub outcome: String,
    /// Why, for outcomes other than `arrived`.
    pub outcome_detail: Option<String>,
    /// Pilot or ground-station interventions (a mode change not ours), daemon seconds.
    pub interventions: Vec<f64>,
    /// Warnings and errors the daemon said, with their time.
    pub warnings: Vec<String>,
    /// Keyframes in the map.
    pub keyframes: usize,
    /// Telemetry-log frames by message name (both directions).
    pub tlog_messages: std::collections::BTreeMap<String, u64>,
    /// Telemetry-log frames in all.
    pub tlog_frames: u64,
    /// What the daemon said it queued into the telemetry log (`summary.json`), in all.
    pub tlog_frames_daemon: Option<u64>,
    /// Worst control-loop iteration, milliseconds (the last `loop_timing`).
    pub loop_worst_ms: Option<f64>,
    /// What could not be read.
    pub notes: Vec<String>,
}

fn f(v: &Value, k: &str) -> Option<f64> {
    v.get(k)?.as_f64().filter(|x| x.is_finite())
}

fn s(v: &Value, k: &str) -> Option<String> {
    v.get(k)?.as_str().map(str::to_string)
}

fn event<'a>(r: &'a Record, name: &'a str) -> impl Iterator<Item = &'a Value> + 'a {
    r.events
        .iter()
        .filter(move |e| e.get("event").and_then(Value::as_str) == Some(name))
}

fn t_of(v: &Value) -> Option<f64> {
    f(v, "t_s")
}

/// Seconds to add to a wall time to get daemon time.
pub fn wall_offset_s(r: &Record) -> Option<f64> {
    r.events
        .iter()
        .find_map(|e| Some(f(e, "t_s")? - f(e, "wall_s")?))
}

/// Home (WGS84) of the record: the map event's, else the autopilot's HOME_POSITION.
pub fn home(r: &Record) -> Option<LatLonDeg> {
    let from_event = event(r, "map").filter_map(|e| {
        let h = e.get("home")?.as_array()?;
        Some(LatLonDeg {
            lat_deg: h.first()?.as_f64()?,
            lon_deg: h.get(1)?.as_f64()?,
            alt_m: h.get(2).and_then(Value::as_f64).unwrap_or(0.0),
        })
    });
    from_event
        .last()
        .or_else(|| {
            r.tlog.home.map(|h| LatLonDeg {
                lat_deg: h[0],
                lon_deg: h[1],
                alt_m: h[2],
            })
        })
        .filter(LatLonDeg::is_valid)
}

/// The autopilot's GPS track in the home frame: (daemon s, east, north, height, speed).
pub fn gps_track(r: &Record) -> Vec<[f64; 5]> {
    let (Some(h), off) = (home(r), wall_offset_s(r).unwrap_or(0.0)) else {
        return Vec::new();
    };
    let frame = LocalFrame::new(h);
    r.tlog
        .global
        .iter()
        .filter_map(|g| {
            let p = LatLonDeg {
                lat_deg: g.lat_lon_alt[0],
                lon_deg: g.lat_lon_alt[1],
                alt_m: g.lat_lon_alt[2],
            };
            p.is_valid().then(|| {
                let e = frame.to_enu(&p);
                [
                    g.wall_s + off,
                    e.east_m,
                    e.north_m,
                    g.rel_alt_m,
                    g.speed_m_s,
                ]
            })
        })
        .filter(|v| v.iter().all(|x| x.is_finite()))
        .collect()
}

fn path_len(pts: impl Iterator<Item = [f64; 2]>) -> f64 {
    let mut last: Option<[f64; 2]> = None;
    let mut sum = 0.0;
    for p in pts {
        if let Some(l) = last {
            sum += (p[0] - l[0]).hypot(p[1] - l[1]);
        }
        last = Some(p);
    }
    sum
}

/// The summary of a record.
pub fn summarize(r: &Record) -> Summary {
    let alpha_deg = r
        .manifest
        .get("alpha_deg")
        .and_then(Value::as_f64)
        .unwrap_or(10.0);
    let t_end = r.events.iter().filter_map(t_of).fold(0.0_f64, f64::max);
    let t_start = r.events.iter().filter_map(t_of).fold(t_end, f64::min);
    let off = wall_offset_s(r);
    let flavour = event(r, "autopilot")
        .filter_map(|e| s(e, "flavour"))
        .last()
        .map(|f| f.to_lowercase());
    let system = event(r, "link_up").find_map(|e| e.get("system").and_then(Value::as_u64));
    let mavtype = r.tlog.heartbeats.first().map(|h| h.3.clone());
    let vehicle = match (mavtype, system) {
        (Some(t), Some(s)) => Some(format!("{t} (system {s})")),
        (Some(t), None) => Some(t),
        (None, Some(s)) => Some(format!("system {s}")),
        (None, None) => None,
    };
    let to_t = |wall: f64| off.map(|o| wall + o);
    // Armed / take-off / landing: the telemetry log, else the phase events.
    let mut armed_s = r
        .tlog
        .heartbeats
        .iter()
        .find(|h| h.1)
        .and_then(|h| to_t(h.0));
    let mut takeoff_s = r
        .tlog
        .landed
        .iter()
        .find(|l| l.1.contains("IN_AIR") || l.1.contains("TAKEOFF"))
        .and_then(|l| to_t(l.0));
    let landed_s = takeoff_s.and_then(|t0| {
        r.tlog
            .landed
            .iter()
            .filter_map(|l| Some((to_t(l.0)?, &l.1)))
            .find(|(t, s)| *t > t0 && s.contains("ON_GROUND"))
            .map(|(t, _)| t)
    });
    if armed_s.is_none() {
        armed_s = event(r, "phase")
            .find(|e| e.get("armed").and_then(Value::as_bool) == Some(true))
            .and_then(t_of);
    }
    if takeoff_s.is_none() {
        takeoff_s = event(r, "phase")
            .find(|e| e.get("airborne").and_then(Value::as_bool) == Some(true))
            .and_then(t_of);
    }
    let gps = event(r, "gps")
        .filter_map(|e| {
            Some(GpsChange {
                t_s: t_of(e)?,
                health: s(e, "health")?,
                reason: gps_reason(&s(e, "detail").unwrap_or_default()),
                detail: s(e, "detail").unwrap_or_default(),
            })
        })
        .collect();
    let outage_s = event(r, "outage").find_map(t_of);
    let started = event(r, "homing_started").next();
    let takeover_s = started.and_then(|e| f(e, "control_after_loss_s"));
    let direct_m = started
        .and_then(|e| e.get("from")?.as_array().cloned())
        .and_then(|a| Some(a.first()?.as_f64()?.hypot(a.get(1)?.as_f64()?)));
    let arrived = event(r, "arrived").next();
    let stopped = event(r, "homing_stopped").next();
    let homing_end = stopped
        .and_then(t_of)
        .or_else(|| arrived.and_then(t_of))
        .unwrap_or(t_end);
    let fix_list: Vec<FixAt> = r
        .fixes
        .iter()
        .map(|x| FixAt {
            t_s: x.at.t_s,
            position_m: x.at.xy_m,
            sigma_m: x.sigma_m,
            correction_m: x.correction_m.map(|c| c[0].hypot(c[1])),
        })
        .collect();
    let fixes_from_events: Vec<FixAt> = event(r, "fix")
        .filter_map(|e| {
            let p = e.get("position")?.as_array()?;
            Some(FixAt {
                t_s: t_of(e)?,
                position_m: [p.first()?.as_f64()?, p.get(1)?.as_f64()?],
                sigma_m: f(e, "sigma_m").unwrap_or(0.0),
                correction_m: None,
            })
        })
        .collect();
    let fix_list = if fix_list.is_empty() {
        fixes_from_events
    } else {
        fix_list
    };
    let leg_events: Vec<&Value> = event(r, "leg").collect();
    let over_home = event(r, "over_home").find_map(t_of);
    let legs: Vec<LegSummary> = leg_events
        .iter()
        .enumerate()
        .filter_map(|(i, e)| {
            let start_s = t_of(e)?;
            let end_s = leg_events
                .get(i + 1)
                .and_then(|n| t_of(n))
                .or(over_home.filter(|t| *t >= start_s))
                .unwrap_or(homing_end)
                .max(start_s);
            let from = e.get("from")?.as_array()?;
            let from_m = [from.first()?.as_f64()?, from.get(1)?.as_f64()?];
            let direction = e
                .get("direction")
                .and_then(|d| Some([d.get(0)?.as_f64()?, d.get(1)?.as_f64()?]));
            let kind = s(e, "kind").unwrap_or_default();
            let in_leg = r
                .estimates
                .iter()
                .filter(|x| x.at.t_s >= start_s && x.at.t_s <= end_s)
                .map(|x| x.at.xy_m);
            let length_m = path_len(std::iter::once(from_m).chain(in_leg));
            let drift_area_m2 =
                (kind == "shortcut").then(|| length_m * length_m * alpha_deg.to_radians().tan());
            let end_fix = fix_list
                .iter()
                .find(|x| x.t_s >= end_s - 0.5 && x.t_s <= end_s + 2.0)
                .copied();
            Some(LegSummary {
                kind,
                case: s(e, "case").unwrap_or_default(),
                start_s,
                duration_s: end_s - start_s,
                from_m,
                direction,
                length_m,
                drift_area_m2,
                end_fix,
            })
        })
        .collect();
    let flown_m = arrived
        .and_then(|e| f(e, "flown_m"))
        .or_else(|| stopped.and_then(|e| f(e, "flown_m")))
        .or_else(|| (!legs.is_empty()).then(|| legs.iter().map(|l| l.length_m).sum()));
    let last_est = r.estimates.last().map(|e| e.at.xy_m).or_else(|| {
        arrived
            .and_then(|e| e.get("estimate")?.as_array().cloned())
            .and_then(|a| Some([a.first()?.as_f64()?, a.get(1)?.as_f64()?]))
    });
    let home_error_m = last_est
        .filter(|_| started.is_some())
        .map(|p| p[0].hypot(p[1]));
    let interventions: Vec<f64> = event(r, "phase")
        .filter(|e| s(e, "phase").as_deref() == Some("yielded"))
        .filter_map(t_of)
        .collect();
    let warnings: Vec<String> = r
        .events
        .iter()
        .filter_map(|e| {
            let name = e.get("event")?.as_str()?;
            let text = match name {
                "warning" | "error" => s(e, "text")?,
                "no_takeover" | "homing_failed" | "feed_stopped" => {
                    format!("{name}: {}", s(e, "reason").unwrap_or_default())
                }
                "rejected" => format!("rejected: {}", s(e, "reason").unwrap_or_default()),
                _ => return None,
            };
            Some(format!("{:.1} s: {text}", t_of(e).unwrap_or(0.0)))
        })
        .collect();
    let failed = event(r, "homing_failed").next();
    let no_takeover = event(r, "no_takeover").next();
    let (outcome, outcome_detail) = if arrived.is_some() {
        ("arrived", None)
    } else if let Some(e) = failed {
        ("homing_failed", s(e, "reason"))
    } else if !interventions.is_empty() {
        (
            "yielded",
            Some("a mode change not ours (pilot, GCS or failsafe)".into()),
        )
    } else if started.is_some() {
        (
            "in_progress",
            Some("homing started, no arrival recorded".into()),
        )
    } else if let Some(e) = no_takeover.filter(|_| outage_s.is_some()) {
        ("no_takeover", s(e, "reason"))
    } else if outage_s.is_some() {
        ("no_takeover", Some("GPS lost, control not taken".into()))
    } else {
        ("no_outage", None)
    };
    let tlog_frames = r.tlog.counts.values().sum();
    let tlog_frames_daemon = r
        .closing
        .get("tlog")
        .and_then(|t| t.get("frames"))
        .and_then(Value::as_u64);
    let loop_worst_ms = event(r, "loop_timing")
        .chain(event(r, "stopped"))
        .filter_map(|e| e.get("timing")?.get("iteration")?.get("worst_ms")?.as_f64())
        .last();
    Summary {
        dir: r.dir.display().to_string(),
        record_version: r.version,
        flavour,
        vehicle,
        duration_s: (t_end - t_start).max(0.0),
        armed_s,
        takeoff_s,
        landed_s,
        gps,
        outage_s,
        takeover_s,
        legs,
        fixes: fix_list.len(),
        fix_list,
        arrived_s: arrived.and_then(t_of),
        flown_m,
        direct_m,
        flown_over_direct: flown_m
            .zip(direct_m)
            .and_then(|(a, b)| (b > 0.0).then(|| a / b)),
        home_error_m,
        outcome: outcome.into(),
        outcome_detail,
        interventions,
        warnings,
        keyframes: r.keyframes.len(),
        tlog_messages: r.tlog.counts.clone(),
        tlog_frames,
        tlog_frames_daemon,
        loop_worst_ms,
        notes: r.notes.clone(),
    }
}

fn opt(v: Option<f64>, unit: &str) -> String {
    v.map_or("-".into(), |x| format!("{x:.2}{unit}"))
}

impl Summary {
    /// The terminal summary (several lines).
    pub fn text(&self) -> String {
        let mut o = String::new();
        let mut line = |k: &str, v: String| o.push_str(&format!("{k:<28}{v}\n"));
        line(
            "record",
            format!("{} (version {})", self.dir, self.record_version),
        );
        line(
            "autopilot",
            format!(
                "{}, {}",
                self.flavour.as_deref().unwrap_or("not heard"),
                self.vehicle.as_deref().unwrap_or("vehicle unknown")
            ),
        );
        line("recorded", format!("{:.1} s", self.duration_s));
        line(
            "armed / take-off / landed",
            format!(
                "{} / {} / {}",
                opt(self.armed_s, " s"),
                opt(self.takeoff_s, " s"),
                opt(self.landed_s, " s")
            ),
        );
        for g in &self.gps {
            line(
                "GPS verdict",
                format!("{:.1} s {}: {}", g.t_s, g.health, g.reason),
            );
        }
        line("takeover after debounce", opt(self.takeover_s, " s"));
        for (i, l) in self.legs.iter().enumerate() {
            let fix = l.end_fix.map_or("no fix at its end".to_string(), |x| {
                format!(
                    "fix at ({:.1}, {:.1}) m, sigma {:.2} m",
                    x.position_m[0], x.position_m[1], x.sigma_m
                )
            });
            let area = l
                .drift_area_m2
                .map_or(String::new(), |a| format!(", drift area {a:.0} m2"));
            line(
                &format!("leg {}", i + 1),
                format!(
                    "{} ({}) at {:.1} s: {:.1} m in {:.1} s{area}; {fix}",
                    l.kind, l.case, l.start_s, l.length_m, l.duration_s
                ),
            );
        }
        line("fixes", self.fixes.to_string());
        line("arrived", opt(self.arrived_s, " s"));
        line(
            "flown / straight line",
            format!(
                "{} / {} (ratio {})",
                opt(self.flown_m, " m"),
                opt(self.direct_m, " m"),
                opt(self.flown_over_direct, "")
            ),
        );
        line("touchdown from home (est.)", opt(self.home_error_m, " m"));
        line(
            "outcome",
            match &self.outcome_detail {
                Some(d) => format!("{} ({d})", self.outcome),
                None => self.outcome.clone(),
            },
        );
        line(
            "interventions",
            if self.interventions.is_empty() {
                "none".into()
            } else {
                self.interventions
                    .iter()
                    .map(|t| format!("{t:.1} s"))
                    .collect::<Vec<_>>()
                    .join(", ")
            },
        );
        line(
            "telemetry log",
            format!(
                "{} frames{}",
                self.tlog_frames,
                self.tlog_frames_daemon
                    .map_or(String::new(), |d| format!(" (the daemon queued {d})"))
            ),
        );
        for w in &self.warnings {
            line("warning", w.clone());
        }
        for n in &self.notes {
            line("note", n.clone());
        }
        o
    }

    /// The `--json` object.
    pub fn json(&self) -> Value {
        serde_json::to_value(self).unwrap_or(Value::Null)
    }
}

/// A table comparing flights (Markdown).
pub fn compare(flights: &[Summary]) -> String {
    let mut o = String::from(
        "| flight | flavour | outcome | takeover s | legs | fixes | flown m | direct m | flown/direct | home error m |\n|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for s in flights {
        let name = std::path::Path::new(&s.dir)
            .file_name()
            .map_or(s.dir.clone(), |n| n.to_string_lossy().to_string());
        o.push_str(&format!(
            "| {name} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            s.flavour.as_deref().unwrap_or("-"),
            s.outcome,
            opt(s.takeover_s, ""),
            s.legs.len(),
            s.fixes,
            opt(s.flown_m, ""),
            opt(s.direct_m, ""),
            opt(s.flown_over_direct, ""),
            opt(s.home_error_m, "")
        ));
    }
    o
}

#[cfg(test)]
mod tests {
    use super::gps_reason;

    #[test]
    fn the_gps_reason_is_said_in_words() {
        for (detail, want) in [
            (
                "Suspect { since_s: 40.305550852, reason: FixType(1) }",
                "fix type 1",
            ),
            (
                "Lost { since_s: 41.2, reason: Timeout(3.04) }",
                "no GPS_RAW_INT for 3.0 s",
            ),
            ("Lost { since_s: 41.2, reason: Eph(12.31) }", "eph 12.3 m"),
            (
                "Suspect { since_s: 1.0, reason: Satellites(3) }",
                "3 satellites",
            ),
            (
                "Lost { since_s: 9.5, reason: Jump { dist_m: 52.4, allowed_m: 10.0 } }",
                "position jumped 52 m (at most 10 m possible)",
            ),
            ("Recovering { since_s: 60.5 }", "good again since 60.5 s"),
            ("Healthy", "healthy"),
            ("Lost { since_s: 1.0, reason: Spoofed }", "Spoofed"),
            ("", ""),
        ] {
            assert_eq!(gps_reason(detail), want, "{detail}");
        }
    }
}
