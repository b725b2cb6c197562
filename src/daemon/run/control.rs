//! Taking and handing back control: the state machine's commands, the flight file a
//! restarted daemon reads, readiness.

use super::*;

impl Daemon {
    /// LAND, after (ArduPilot) MAV_CMD_SET_EKF_SOURCE_SET 1 when the vision set is in use.
    pub(super) async fn hand_back_land(&mut self, f: Flavour) {
        if f == Flavour::ArduPilot && self.source_set.is_some_and(|s| s.wanted != 1) {
            self.want_source_set(1).await;
        }
        self.link
            .send(&mav::set_mode(
                f,
                self.target,
                Wanted::HandBack(crate::daemon::fsm::HandBackMode::Land),
            ))
            .await;
    }

    /// Waits (bounded) for the autopilot to acknowledge a DO_SET_MODE, re-sending LAND every
    /// 0.5 s; on the way out only (the control loop is not running).
    pub(super) async fn await_mode_ack(&mut self, limit: Duration) -> bool {
        let Some(f) = self.vehicle.flavour else {
            return false;
        };
        let until = tokio::time::Instant::now() + limit;
        let mut resend = tokio::time::interval(Duration::from_millis(500));
        resend.tick().await;
        loop {
            tokio::select! {
                _ = tokio::time::sleep_until(until) => return false,
                _ = resend.tick() => self.hand_back_land(f).await,
                m = self.link.recv() => match m {
                    Some(Incoming::Message(h, m)) if h.system_id == u32::from(self.target.system) => {
                        if let MavMessage::COMMAND_ACK(a) = *m
                            && a.command == MavCmd::MAV_CMD_DO_SET_MODE
                        {
                            return a.result == MavResult::MAV_RESULT_ACCEPTED;
                        }
                    }
                    Some(_) => {}
                    None => return false,
                },
            }
        }
    }

    /// Queues an event for the state machine (handled by the next [`Self::fsm_event`] or
    /// [`Self::drain_fsm`]; commands may post further events, so this cannot recurse).
    pub(super) fn post(&mut self, e: Event) {
        self.fsm_queue.push(e);
    }

    /// Feeds the state machine and carries out its commands.
    pub(super) async fn fsm_event(&mut self, e: Event) {
        self.post(e);
        self.drain_fsm().await;
    }

    pub(super) async fn drain_fsm(&mut self) {
        while !self.fsm_queue.is_empty() {
            let e = self.fsm_queue.remove(0);
            self.fsm_step(e).await;
        }
    }

    pub(super) async fn fsm_step(&mut self, e: Event) {
        let t = self.now();
        let cmds = self.fsm.step(e, t);
        for c in cmds {
            self.execute(c).await;
        }
        let p = self.fsm.phase();
        if p.to_string() != self.phase.to_string() {
            self.phase = p;
            self.record_flight();
            let status = format!("phase: {p}");
            let _ = sd_notify::notify(&[sd_notify::NotifyState::Status(&status)]);
            self.emit(json!({
                "event": "phase", "phase": p.to_string(), "armed": self.vehicle.armed,
                "airborne": self.vehicle.airborne, "custom_mode": self.vehicle.custom_mode,
            }));
        }
    }

    pub(super) async fn execute(&mut self, c: Command) {
        let t = self.now();
        match c {
            Command::HoldSetpoints(on) => {
                self.hold = on;
                self.emit(json!({"event": "hold_stream", "on": on}));
            }
            Command::RequestControl => {
                if let Some(f) = self.vehicle.flavour {
                    self.control_requested = true;
                    self.link
                        .send(&mav::set_mode(f, self.target, Wanted::Control))
                        .await;
                    self.emit(
                        json!({"event": "command", "command": "RequestControl", "executed": true}),
                    );
                }
            }
            Command::StartHoming => {
                self.control_requested = false;
                self.homing.stats.control_s = Some(t);
                self.start_homing().await;
            }
            Command::StopHoming => {
                self.homing.arrived_s = None;
                self.homing.homing_seq += 1; // a first plan still being made is not used
                if let Some(ex) = self.homing.executor.take() {
                    let flown = ex.flown_m;
                    let plans = ex.plans;
                    let legs = self.homing.stats.legs;
                    self.emit(json!({"event": "homing_stopped", "flown_m": flown, "plans": plans, "legs": legs}));
                }
            }
            Command::HandBack(mode) => {
                if let Some(f) = self.vehicle.flavour {
                    if mode == crate::daemon::fsm::HandBackMode::Land && self.feed.stopped.is_some()
                    {
                        // Given up: the autopilot's own failsafe lands on its own estimate.
                        self.hand_back_land(f).await;
                    } else {
                        self.link
                            .send(&mav::set_mode(f, self.target, Wanted::HandBack(mode)))
                            .await;
                    }
                    self.emit(json!({"event": "command", "command": format!("HandBack({mode:?})"), "executed": true}));
                }
            }
            Command::Say(text) => {
                self.say(MavSeverity::MAV_SEVERITY_NOTICE, &text).await;
                self.emit(json!({"event": "say", "text": text}));
            }
        }
    }

    pub(super) fn flight_file(&self) -> std::path::PathBuf {
        self.cfg.mapping.state_dir.join("flight.json")
    }

    /// Keeps `STATE_DIR/flight.json` saying whether the pilot took over or the daemon handed
    /// back in this flight (a restarted daemon does not take control again) and whether the
    /// daemon is in control (a restarted one hands back at once or, if the autopilot has
    /// left the control mode, keeps out: see [`Self::resume_flight`]). Written atomically
    /// (tmp + rename) at phase changes.
    pub(super) fn record_flight(&mut self) {
        let path = self.flight_file();
        let write = |body: Value| {
            let tmp = path.with_extension("json.tmp");
            std::fs::write(&tmp, body.to_string()).and_then(|()| std::fs::rename(&tmp, &path))
        };
        let result = match self.phase {
            Phase::Yielded => write(json!({"yielded": true, "wall_s": wall_s()})),
            // With whether the estimates' feed was stopped (a failed homing): a restart must
            // not start it again under the autopilot's landing.
            Phase::HandedBack => write(json!({
                "handed_back": true,
                "feed_stopped": self.feed.stopped.is_some(),
                "wall_s": wall_s()
            })),
            Phase::Requesting { .. } | Phase::Homing { .. } => {
                write(json!({"in_control": true, "wall_s": wall_s()}))
            }
            Phase::Monitoring if !self.vehicle.armed => match std::fs::remove_file(&path) {
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
                other => other,
            },
            _ => write(json!({"in_control": false, "wall_s": wall_s()})),
        };
        if let Err(e) = result {
            let text = format!("flight record {path:?}: {e}");
            self.emit(json!({"event": "error", "text": text}));
        }
    }

    /// At the first HEARTBEAT: armed means the daemon restarted mid-flight; a yield recorded
    /// for that flight still holds. If the daemon was in control when it stopped (a crash,
    /// `kill -9`, an OOM kill) and the autopilot is still in the control mode, nobody flies
    /// the vehicle: it is handed back at once as on a failed homing, LAND on the autopilot's
    /// own estimate (ArduPilot first back on source set 1: set 2 without vision data
    /// dead-reckons and, measured on ArduCopter SITL, runs off). If the autopilot has left
    /// the control mode meanwhile (its failsafe or the pilot has it), the daemon sends nothing
    /// and does not take control again that flight. Resuming the homing itself after a
    /// restart is not done, by decision (docs/daemon.md).
    pub(super) async fn resume_flight(&mut self) {
        let record = std::fs::read_to_string(self.flight_file())
            .ok()
            .and_then(|t| serde_json::from_str::<Value>(&t).ok());
        let flag = |k: &str| {
            record
                .as_ref()
                .and_then(|v| v.get(k).and_then(Value::as_bool))
                .unwrap_or(false)
        };
        let (yielded, handed_back, in_control) =
            (flag("yielded"), flag("handed_back"), flag("in_control"));
        if self.vehicle.armed {
            // Armed at start: the flight had its GPS before this process (the detector must
            // not wait for a first good sample to call a bad GPS lost).
            self.detector.assume_had_fix();
        }
        if !self.vehicle.armed {
            let _ = std::fs::remove_file(self.flight_file()); // a finished flight's record
            return;
        }
        if yielded {
            self.fsm.resume_yielded();
        } else if handed_back {
            // Handed back earlier this flight (homing failed, GPS back, home reached): the
            // autopilot keeps it, as it would have without the restart, fed or not as before.
            if flag("feed_stopped") {
                let why = "stopped before the restart (homing failed)";
                self.feed.stopped = Some(why.into());
                self.emit(json!({"event": "feed_stopped", "reason": why}));
            }
            self.fsm.resume_handed_back();
        } else if in_control && self.vehicle.mode() != Some(crate::daemon::fsm::Mode::Control) {
            // The autopilot left the control mode while this process was gone: its own
            // failsafe (PX4's offboard loss, 0.5 s after the setpoints stopped) or the pilot
            // has the vehicle. Taking control back from a failsafe is what the daemon must
            // never do, so it does not take control again this flight, whatever the map and
            // the GPS say.
            self.emit(json!({"event": "restarted_in_control", "action": "none", "custom_mode": self.vehicle.custom_mode}));
            // Nor does it feed estimates this outage: they would keep PX4's position valid
            // and its failsafe's Hold hovering on an odometry nobody corrects, instead of its
            // no-aid failsafe landing, as it does with no companion.
            let why = "restarted after the autopilot's failsafe took over";
            self.feed.stopped = Some(why.into());
            self.emit(json!({"event": "feed_stopped", "reason": why}));
            self.say(
                MavSeverity::MAV_SEVERITY_WARNING,
                "Homeward: restarted, autopilot has control, no takeover",
            )
            .await;
            self.fsm.resume_handed_back();
        } else if in_control && let Some(f) = self.vehicle.flavour {
            self.emit(json!({"event": "restarted_in_control", "action": "LAND", "custom_mode": self.vehicle.custom_mode}));
            if f == Flavour::ArduPilot {
                self.want_source_set(1).await;
            }
            self.hand_back_land(f).await;
            self.say(
                MavSeverity::MAV_SEVERITY_CRITICAL,
                "Homeward: restarted while in control, LAND",
            )
            .await;
            self.fsm.resume_handed_back();
        } else {
            return;
        }
        self.phase = self.fsm.phase();
        self.record_flight();
        self.emit(json!({"event": "phase", "phase": self.phase.to_string(), "resumed": true}));
    }

    pub(super) async fn update_ready(&mut self) {
        let t = self.now();
        let map_ok = self.map.as_ref().is_some_and(KeyframeMap::has_way_home);
        let unavailable = self.source.as_mut().and_then(|s| s.unavailable(t));
        if unavailable != self.source_unavailable {
            self.emit(json!({"event": "position_source", "ready": unavailable.is_none(), "why_not": unavailable}));
            self.source_unavailable.clone_from(&unavailable);
        }
        let ready = map_ok
            && self.source.is_some()
            && unavailable.is_none()
            && self.executor_config().is_some()
            && self.off_map.is_none()
            && self.params.blocking.is_none();
        if ready != self.ready {
            self.ready = ready;
            let why = self
                .params
                .blocking
                .clone()
                .or_else(|| self.off_map.clone())
                .or_else(|| self.map.as_ref().and_then(KeyframeMap::unusable_reason))
                .or(unavailable)
                .unwrap_or_default();
            self.emit(json!({"event": "ready", "ready": ready, "why_not": why}));
            self.fsm_event(Event::Ready(ready)).await;
        }
    }
}
