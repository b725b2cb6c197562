//! What the autopilot sends: messages folded into the vehicle state, home and the map,
//! poses for the vision thread, the clocks stamped on what goes back.

use super::*;

impl Daemon {
    pub(super) async fn on_message(&mut self, m: MavMessage) {
        let t = self.now();
        self.last_heard_s = Some(t);
        if !self.link_up {
            self.link_up = true;
            let (s, c) = (self.target.system, self.target.component);
            self.emit(json!({"event": "link_up", "system": s, "component": c}));
        }
        let ch = self.vehicle.on_message(&m, t);
        if let (MavMessage::LOCAL_POSITION_NED(_), Some(l)) = (&m, self.vehicle.local) {
            self.local_track.push(l.time_s, l.position);
        }
        if let Some(why) = self.vehicle.rejected.pop() {
            // At a falling rate per message (ArduPilot sends lat/lon 0 at 50 Hz for its
            // first seconds): the 1st, 2nd, 4th, 8th, ... of each kind.
            let kind = why.split(':').next().unwrap_or_default().to_string();
            let n = {
                let n = self.reported.rejected_kinds.entry(kind).or_insert(0);
                *n += 1;
                *n
            };
            if n.is_power_of_two() {
                self.emit(json!({"event": "rejected", "reason": why, "count": n}));
            }
        }
        if ch.flavour
            && let Some(f) = self.vehicle.flavour
        {
            self.emit(json!({"event": "autopilot", "flavour": format!("{f:?}")}));
        }
        if ch.home {
            self.on_home().await;
        }
        match &m {
            MavMessage::HEARTBEAT(_) => {
                let armed = self.vehicle.armed;
                if let Some(deleted) = self.recorder.vehicle_armed(armed, wall_s()) {
                    self.emit_record(deleted);
                }
                if self.was_armed == Some(false) && armed {
                    self.on_new_flight();
                }
                if self.was_armed.is_none() {
                    self.resume_flight().await;
                }
                self.was_armed = Some(armed);
                if let Some(mode) = self.vehicle.mode() {
                    let e = Event::Vehicle {
                        armed,
                        airborne: self.vehicle.airborne,
                        mode,
                    };
                    self.fsm_event(e).await;
                }
            }
            MavMessage::EXTENDED_SYS_STATE(_) if ch.vehicle => {
                if let Some(mode) = self.vehicle.mode() {
                    let e = Event::Vehicle {
                        armed: self.vehicle.armed,
                        airborne: self.vehicle.airborne,
                        mode,
                    };
                    self.fsm_event(e).await;
                }
            }
            MavMessage::GPS_RAW_INT(g) => {
                self.last_gps_s = Some(t);
                let h = self.detector.on_sample(&GpsSample::from_gps_raw(g, t));
                self.on_health(h).await;
            }
            MavMessage::GLOBAL_POSITION_INT(_) if ch.global => self.on_global(t).await,
            MavMessage::ATTITUDE(a) => self.feed_pose(a.time_boot_ms, t),
            MavMessage::COMMAND_ACK(a) => {
                let accepted = a.result == MavResult::MAV_RESULT_ACCEPTED;
                match a.command {
                    MavCmd::MAV_CMD_DO_SET_MODE => {
                        self.emit(json!({"event": "ack", "command": "DO_SET_MODE", "result": format!("{:?}", a.result)}));
                        if self.control_requested {
                            self.fsm_event(Event::ModeAck { accepted }).await;
                        }
                    }
                    MavCmd::MAV_CMD_SET_EKF_SOURCE_SET => {
                        self.emit(json!({"event": "ack", "command": "SET_EKF_SOURCE_SET", "result": format!("{:?}", a.result)}));
                        if let Some(ss) = &mut self.source_set {
                            ss.acked = true;
                        }
                    }
                    _ => {}
                }
            }
            MavMessage::PARAM_VALUE(p) => {
                let name = p
                    .param_id
                    .to_str()
                    .unwrap_or("")
                    .trim_end_matches('\0')
                    .to_string();
                let Some(f) = self.vehicle.flavour else {
                    return;
                };
                if let Some(rule) = mav::param_rules(f).iter().find(|r| r.name == name)
                    && !self.params.answered.contains(&name)
                {
                    let value = mav::param_number(f, p);
                    let ok = (rule.ok)(value);
                    self.emit(json!({"event": "param", "name": name, "value": value, "expected": rule.want, "ok": ok, "required": rule.required}));
                    if !ok && rule.required {
                        let why = format!(
                            "{name} = {value}: the autopilot ignores the daemon's estimates (want {}); no takeover",
                            rule.want
                        );
                        self.emit(json!({"event": "no_takeover", "reason": why}));
                        self.params.blocking = Some(why);
                        let text = format!("Homeward: {name}={value}, no vision takeover");
                        self.say(MavSeverity::MAV_SEVERITY_CRITICAL, &text).await;
                        self.update_ready().await;
                    } else if !ok {
                        let text = format!("Homeward: {name} is {value} (want {})", rule.want);
                        self.say(MavSeverity::MAV_SEVERITY_WARNING, &text).await;
                    }
                    self.params.answered.push(name);
                }
            }
            MavMessage::TIMESYNC(ts) => {
                let now_ns = self.clock_ns();
                if ts.tc1 == 0 {
                    // A request: our time, on the clock our `usec` stamps are on.
                    self.link
                        .send(&mav::timesync(now_ns, ts.ts1, self.target))
                        .await;
                } else {
                    self.timesync.on_answer(ts.tc1, ts.ts1, now_ns);
                }
            }
            MavMessage::STATUSTEXT(s) => {
                let text = s
                    .text
                    .to_str()
                    .unwrap_or("")
                    .trim_end_matches('\0')
                    .to_string();
                self.emit(json!({"event": "autopilot_text", "severity": format!("{:?}", s.severity), "text": text}));
            }
            _ => {}
        }
    }

    pub(super) async fn on_home(&mut self) {
        let Some(frame) = &self.vehicle.home else {
            return;
        };
        let home = frame.origin();
        let result = match &mut self.map {
            Some(m) => m.new_flight(home, wall_s()),
            None => KeyframeMap::open(
                &self.cfg.mapping.state_dir,
                home,
                self.cfg.mapping.keyframe_spacing_m,
                wall_s(),
            )
            .map(|(mut m, r)| {
                m.set_max_keyframes(self.cfg.mapping.max_keyframes);
                self.map = Some(m);
                r
            }),
        };
        match result {
            Ok(r) => {
                if let Some(s) = &mut self.source {
                    let reuse = r.archived.is_none();
                    s.open_map(&self.cfg.mapping.state_dir, home, reuse, wall_s());
                }
                let n = self.map.as_ref().map_or(0, |m| m.keyframes().len());
                // A map loaded from disk (a daemon restarted mid-flight) goes into the flight
                // record first, so its folder holds the whole map the homing uses.
                let t = self.now();
                if r.loaded > 0
                    && let Some(m) = &self.map
                {
                    for (i, k) in m.keyframes().iter().enumerate() {
                        self.recorder.keyframe(t, i + 1, k);
                    }
                }
                self.emit(json!({
                    "event": "map", "home": [home.lat_deg, home.lon_deg, home.alt_m],
                    "loaded": r.loaded, "skipped_lines": r.skipped_lines,
                    "archived": r.archived.map(|p| p.display().to_string()),
                    "archived_why": r.archived_why, "keyframes": n,
                    "culled": self.map.as_ref().map_or(0, KeyframeMap::culled),
                }));
                self.prune_archives();
            }
            Err(e) => {
                let text = format!("map in {:?}: {e}", self.cfg.mapping.state_dir);
                self.emit(json!({"event": "error", "text": text}));
            }
        }
        self.update_ready().await;
    }

    /// Keeps `mapping.keep_archives` archived maps of each kind (at a new flight: on the
    /// ground, so the few deletes do not matter to the control loop).
    pub(super) fn prune_archives(&mut self) {
        match crate::daemon::map::prune_archives(
            &self.cfg.mapping.state_dir,
            self.cfg.mapping.keep_archives,
        ) {
            Ok(d) if d.is_empty() => {}
            Ok(d) => {
                let files: Vec<String> = d.iter().map(|p| p.display().to_string()).collect();
                self.emit(json!({"event": "archives_pruned", "deleted": files}));
            }
            Err(e) => {
                let text = format!("pruning archived maps: {e}");
                self.emit(json!({"event": "error", "text": text}));
            }
        }
    }

    /// Says where the flight record goes (and what the retention limit deleted), or why it
    /// cannot be written.
    pub(super) fn emit_record(&mut self, deleted: Vec<std::path::PathBuf>) {
        if let Some(e) = self.recorder.error.take() {
            self.emit(json!({"event": "error", "text": e}));
        }
        if let Some(dir) = self.recorder.dir() {
            let dir = dir.display().to_string();
            let deleted: Vec<String> = deleted.iter().map(|p| p.display().to_string()).collect();
            let v = record::RECORD_VERSION;
            self.emit(
                json!({"event": "record", "dir": dir, "homeward_record": v, "deleted": deleted}),
            );
        }
    }

    pub(super) fn on_new_flight(&mut self) {
        let _ = std::fs::remove_file(self.flight_file());
        if let (Some(s), Some(home)) = (&mut self.source, &self.vehicle.home) {
            s.open_map(&self.cfg.mapping.state_dir, home.origin(), false, wall_s());
        }
        let Some(home) = self.vehicle.home.as_ref().map(|f| f.origin()) else {
            return;
        };
        if let Some(m) = &mut self.map {
            match m.new_flight(home, wall_s()) {
                Ok(r) => {
                    let archived = r.archived.map(|p| p.display().to_string());
                    self.emit(json!({"event": "map", "new_flight": true, "archived": archived, "archived_why": r.archived_why, "keyframes": 0}));
                    self.prune_archives();
                }
                Err(e) => {
                    let text = format!("new flight map: {e}");
                    self.emit(json!({"event": "error", "text": text}));
                }
            }
        }
    }

    /// One pose for the vision thread, at an ATTITUDE's `time_boot_ms`: that attitude, the
    /// height above the ground ([`Self::height_above_ground_m`]), and (while the GPS is
    /// confirmed and the vehicle flies) the position, moved by the reported velocity from the
    /// GLOBAL_POSITION_INT's time to this one (at most 200 ms apart).
    pub(super) fn feed_pose(&mut self, time_boot_ms: u32, t: f64) {
        let Some(a) = self.vehicle.attitude.filter(|_| self.pose_feed.is_some()) else {
            return;
        };
        if a.time_s != t {
            return; // this ATTITUDE was refused (not finite): no pose from a stale one
        }
        let flying = self.vehicle.armed && self.vehicle.airborne;
        let Some(height_m) = self.height_above_ground_m(t, flying) else {
            return;
        };
        let Some(feed) = &self.pose_feed else {
            return;
        };
        let gps_m = match (self.vehicle.global, &self.vehicle.home) {
            (Some(g), Some(home)) if flying && self.gps_confirmed(t) => {
                let dt_s = (f64::from(time_boot_ms) - f64::from(g.time_boot_ms)) / 1000.0;
                let p = home.to_enu(&g.position).horizontal();
                (dt_s.abs() <= 0.2).then(|| {
                    EnuM::new(p.x + g.vel_ned_m_s[1] * dt_s, p.y + g.vel_ned_m_s[0] * dt_s)
                })
            }
            _ => None,
        };
        let gyro = flying && !self.gps_confirmed(t) && self.cfg.vision.vo.gyro_heading;
        let yaw = self.gyro_yaw.next(&a, time_boot_ms, gyro);
        feed.send(PoseSample {
            t_us: u64::from(time_boot_ms) * 1000,
            daemon_s: t,
            attitude: AttitudeRad {
                roll: a.roll_rad,
                pitch: a.pitch_rad,
                yaw,
            },
            height_m,
            alt_m: self.height_up_m().unwrap_or(f64::NAN),
            gps_m,
        });
    }

    /// The camera's height above the ground (docs/vision.md, "Height above the ground"):
    /// the downward rangefinder, else the ground height learnt while mapping, else the
    /// altitude above home. `None` below [`MIN_VISION_HEIGHT_M`] ([`MIN_VISION_HEIGHT_OUTAGE_M`]
    /// during an outage).
    pub(super) fn height_above_ground_m(&mut self, t: f64, flying: bool) -> Option<f64> {
        let up_m = self.height_up_m()?;
        let a = self.vehicle.attitude?;
        let gps = self.gps_confirmed(t);
        let at = if gps {
            self.vehicle.enu().map(|e| e.horizontal())
        } else {
            self.estimate.map(|e| e.position)
        };
        let range = crate::daemon::ground::rangefinder_height_m(
            self.vehicle.range.as_ref(),
            a.roll_rad,
            a.pitch_rad,
            t,
        );
        let h = self.ground.select(up_m, at, range, gps && flying);
        if self.height_source.due(h.source, t) {
            let why = range.err().map(|r| format!("rangefinder: {r:?}"));
            self.emit(json!({"event": "height_source", "source": h.source.name(),
                "height_m": h.height_m, "up_m": up_m, "cells": self.ground.len(), "why": why}));
        }
        let min_m = if gps {
            MIN_VISION_HEIGHT_M
        } else {
            MIN_VISION_HEIGHT_OUTAGE_M
        };
        Some(h.height_m).filter(|h| h.is_finite() && *h >= min_m)
    }

    pub(super) async fn on_global(&mut self, t: f64) {
        let Some(enu) = self.vehicle.enu() else {
            return;
        };
        if !self.gps_confirmed(t) {
            return;
        }
        self.last_good = Some((enu.horizontal(), t));
        if let Some(l) = self.vehicle.local
            && (t - l.time_s).abs() < 0.2
        {
            let (dn, de) = (
                l.position.north_m - enu.north_m,
                l.position.east_m - enu.east_m,
            );
            self.ned_offset = Some(match self.ned_offset {
                None => (dn, de),
                Some((n0, e0)) => (n0 + 0.05 * (dn - n0), e0 + 0.05 * (de - e0)),
            });
        }
        if !(self.vehicle.armed && self.vehicle.airborne) {
            return;
        }
        let (Some(map), Some(g)) = (&mut self.map, self.vehicle.global) else {
            return;
        };
        let att = self
            .vehicle
            .attitude
            .map_or([0.0; 3], |a| [a.roll_rad, a.pitch_rad, a.yaw_rad]);
        match map.offer(g.position, att, wall_s()) {
            Ok(Some(k)) => {
                let (n, in_memory, culled) = (map.numbered(), map.keyframes().len(), map.culled());
                self.recorder.keyframe(t, n, &k);
                if n == 1 || n % 20 == 0 {
                    self.emit(json!({"event": "keyframe", "n": n, "enu": [k.enu.east_m, k.enu.north_m, k.enu.up_m],
                        "in_memory": in_memory, "culled": culled}));
                }
                if n <= 2 {
                    self.update_ready().await;
                }
            }
            Ok(None) => {}
            Err(e) => {
                let text = format!("keyframe not stored: {e}");
                self.emit(json!({"event": "error", "text": text}));
            }
        }
    }

    /// The daemon's clock (since start) in nanoseconds: the time base of every `usec` and
    /// `time_boot_ms` it sends, and of its TIMESYNC.
    pub(super) fn clock_ns(&self) -> i64 {
        i64::try_from(self.started.elapsed().as_nanos()).unwrap_or(i64::MAX)
    }

    pub(super) fn time_boot_ms(&self) -> u32 {
        (self.started.elapsed().as_millis() % u128::from(u32::MAX)) as u32
    }
}
