//! Flying the planner's legs: the executor, its plans off the loop, the setpoint stream,
//! braking on a quiet position source, settling over home.

use super::*;

impl Daemon {
    pub(super) fn executor_config(&self) -> Option<ExecutorConfig> {
        let h = &self.cfg.homing;
        Some(ExecutorConfig {
            speed_m_s: h.speed_m_s,
            altitude_m: h.altitude_m,
            strategy: h.strategy.parse::<Strategy>().ok()?,
            drift: DriftBound::from_deg(h.alpha_deg).ok()?,
            waypoint_accept_m: (0.5 * h.speed_m_s).max(2.0),
            arrive_m: 1.0,
            leave_m: (3.0 * self.cfg.estimator.sitl.reloc_radius_m).max(5.0),
            alt_gain_1_s: 0.5,
            line_gain_1_s: 0.5,
            max_vz_m_s: 1.5,
        })
    }

    pub(super) async fn start_homing(&mut self) {
        let points = self.map.as_ref().and_then(KeyframeMap::planner_points);
        let at = self.estimate.map(|e| e.position);
        let (Some(points), Some(at), Some(cfg)) = (points, at, self.executor_config()) else {
            self.emit(
                json!({"event": "homing_failed", "reason": "no map or no estimate at takeover"}),
            );
            self.post(Event::HomingFailed);
            return;
        };
        let lost = self.homing.stats.lost_s;
        let takeover_s = lost.map(|l| self.now() - l);
        self.emit(json!({
            "event": "homing_started", "from": [at.x, at.y], "keyframes": points.len(),
            "control_after_loss_s": takeover_s, "strategy": self.cfg.homing.strategy,
        }));
        // The map and the first plan are built off the loop (a huge map takes long); the
        // hold stream goes on meanwhile.
        self.homing.homing_seq += 1;
        let seq = self.homing.homing_seq;
        let tx = self.homing.plans_tx.clone();
        tokio::task::spawn_blocking(move || {
            let t = std::time::Instant::now(); // CPU time taken, whatever the daemon's clock
            let executor = Executor::start(cfg, points, at).map(|(mut ex, p)| {
                ex.offload_plans();
                (ex, p)
            });
            let took_s = t.elapsed().as_secs_f64();
            let _ = tx.blocking_send(Box::new(Planned::Start {
                seq,
                executor,
                took_s,
            }));
        });
    }

    /// Hands the executor's planner question, if it asked one, to a blocking thread.
    pub(super) fn dispatch_plan(&mut self) {
        let Some(job): Option<PlanJob> = self
            .homing
            .executor
            .as_mut()
            .and_then(Executor::take_plan_job)
        else {
            return;
        };
        let tx = self.homing.plans_tx.clone();
        tokio::task::spawn_blocking(move || {
            let _ = tx.blocking_send(Box::new(Planned::Step(job.run())));
        });
    }

    pub(super) async fn on_planned(&mut self, p: Planned) {
        match p {
            Planned::Start {
                seq,
                executor,
                took_s,
            } => {
                if seq != self.homing.homing_seq || !matches!(self.phase, Phase::Homing { .. }) {
                    // Stopped or started again meanwhile.
                    self.emit(
                        json!({"event": "plan", "first": true, "took_s": took_s, "used": false}),
                    );
                    return;
                }
                match executor {
                    Ok((ex, progress)) => {
                        self.emit(
                            json!({"event": "plan", "first": true, "took_s": took_s, "used": true}),
                        );
                        self.homing.executor = Some(ex);
                        self.on_progress(progress).await;
                    }
                    Err(e) => {
                        self.emit(
                            json!({"event": "homing_failed", "reason": format!("planner: {e}")}),
                        );
                        self.post(Event::HomingFailed);
                    }
                }
            }
            Planned::Step(answer) => {
                let took_s = answer.took_s;
                let Some(ex) = self.homing.executor.as_mut() else {
                    return;
                };
                let progress = ex.planned(answer);
                self.emit(json!({"event": "plan", "first": false, "took_s": took_s, "used": !progress.is_empty()}));
                self.on_progress(progress).await;
                self.dispatch_plan();
            }
        }
    }

    pub(super) async fn on_progress(&mut self, progress: Vec<Progress>) {
        for p in progress {
            match p {
                Progress::Leg {
                    kind,
                    case,
                    direction,
                    from,
                } => {
                    self.homing.stats.legs += 1;
                    let dist_home = from.norm();
                    let heading_deg =
                        direction.map(|d| d.x.atan2(d.y).to_degrees().rem_euclid(360.0));
                    // What the executor flies now: follow waypoints, or a shortcut's line.
                    let (waypoints, max_m) = match self.homing.executor.as_ref().map(Executor::leg)
                    {
                        Some(ActiveLeg::Follow { waypoints, .. }) => (
                            waypoints.iter().map(|w| [w.x, w.y]).collect::<Vec<_>>(),
                            None,
                        ),
                        Some(ActiveLeg::Shortcut { max_m, .. }) => (Vec::new(), Some(*max_m)),
                        _ => (Vec::new(), None),
                    };
                    let leg = json!({
                        "event": "leg", "kind": kind, "case": case, "from": [from.x, from.y],
                        "heading_deg": heading_deg, "home_m": dist_home,
                        "waypoints": waypoints, "max_m": max_m,
                        "direction": direction.map(|d| [d.x, d.y]),
                    });
                    if let Some(ex) = &self.homing.executor {
                        let h = &self.cfg.homing;
                        let req = record::plan_request(ex.map(), from, h.alpha_deg, &h.strategy);
                        self.recorder
                            .plan(self.started.elapsed().as_secs_f64(), req, leg.clone());
                    }
                    self.emit(leg);
                    let text = match heading_deg {
                        Some(h) => format!("Homeward: {kind} {h:.0} deg, home {dist_home:.0} m"),
                        None => format!("Homeward: {kind}, home {dist_home:.0} m"),
                    };
                    self.say(MavSeverity::MAV_SEVERITY_INFO, &text).await;
                }
                Progress::Arrived => {
                    // Over home by the estimate; the hand-over waits until the vehicle has
                    // stopped there (see `settle_at_home`).
                    self.homing.arrived_s = Some(self.now());
                    self.homing.arrived_up_m = self.height_up_m();
                    self.emit(json!({
                        "event": "over_home",
                        "estimate": self.estimate.map(|e| [e.position.x, e.position.y]),
                        "up_m": self.homing.arrived_up_m, "descend_to_m": self.descend_to_m(),
                    }));
                }
                Progress::Fault(why) => {
                    self.homing.arrived_s = None;
                    self.emit(json!({"event": "homing_failed", "reason": why}));
                    if self.outage.is_some() {
                        self.feed.stopped = Some(why.clone());
                        self.emit(json!({"event": "feed_stopped", "reason": why}));
                    }
                    self.say(
                        MavSeverity::MAV_SEVERITY_CRITICAL,
                        "Homeward: homing failed, LAND",
                    )
                    .await;
                    self.post(Event::HomingFailed);
                }
            }
        }
    }

    /// The position to fly by: the outage estimate, or the autopilot's (GPS) position.
    /// Where the vehicle is now, for the executor: during the outage the position source's
    /// latest estimate carried forward from its frame's time by what the autopilot's own
    /// inertial navigation moved since (LOCAL_POSITION_NED; [`ESTIMATE_BRAKE_S`] at most, the
    /// estimate as it is when the track does not cover it); else the autopilot's position.
    /// Under load the estimates reach the loop 0.3-0.7 s after their frame (measured with two
    /// CPU hogs beside the daemon): at 8 m/s the estimate alone is 2-6 m behind the vehicle.
    pub(super) fn position(&self) -> Option<EnuM> {
        match (self.outage, self.estimate) {
            (Some(_), Some(e)) => {
                let carried = (self.now() - e.time_s <= ESTIMATE_BRAKE_S)
                    .then(|| self.local_track.moved_since(e.time_s))
                    .flatten()
                    .filter(|d| d.norm() <= MAX_CARRY_M);
                Some(carried.map_or(e.position, |d| e.position + d))
            }
            _ => self.vehicle.enu().map(|p| p.horizontal()),
        }
    }

    /// A zero-velocity setpoint (a hold before a takeover, a brake on a quiet source), timed
    /// and recorded as `kind`.
    pub(super) async fn send_zero_velocity(&mut self, t: f64, time_boot_ms: u32, kind: &str) {
        let stop = Setpoint {
            vel_m_s: EnuM::new(0.0, 0.0),
            up_m_s: 0.0,
        };
        self.link
            .send(&mav::velocity_setpoint(self.target, time_boot_ms, stop))
            .await;
        self.timing.setpoint_sent(t);
        self.recorder.setpoint(t, kind, None, &stop, None);
    }

    /// The height above home the daemon descends to over home before LAND, if it does
    /// (`homing.at_home = land` and `homing.descend_to_m` > 0).
    pub(super) fn descend_to_m(&self) -> Option<f64> {
        let h = &self.cfg.homing;
        (h.at_home == AtHome::Land && h.descend_to_m > 0.0).then_some(h.descend_to_m)
    }

    pub(super) fn height_up_m(&self) -> Option<f64> {
        match self.vehicle.local {
            Some(l) => Some(-l.position.down_m),
            None => self.vehicle.global.map(|g| g.rel_alt_m),
        }
    }

    /// Hold setpoints go out only where they cannot disturb the flight: PX4 stores them
    /// outside OFFBOARD (its entry needs the stream), but ArduPilot acts on them at once in
    /// GUIDED (a zero velocity would cancel a takeover or a companion's own GUIDED flight),
    /// so there they wait for our mode request.
    pub(super) fn hold_allowed(&self) -> bool {
        match self.vehicle.flavour {
            Some(Flavour::Px4) => true,
            Some(Flavour::ArduPilot) => !matches!(self.phase, Phase::Monitoring),
            None => false,
        }
    }

    /// Over home: the autopilot gets the vehicle (LAND, or the hand-back mode) only once it
    /// has stopped there, by its own velocity (aided by the daemon's estimate): measured on
    /// ArduCopter SITL, a LAND switched at 5 m/s over home (a copter brakes seconds after its
    /// setpoint does) touched down 16 m away. An estimate the odometry alone carried more
    /// than [`CONFIRM_FLOWN_M`] waits up to [`CONFIRM_MAX_S`] for a camera fix over home (the
    /// vehicle holds there; a fix that moves the estimate moves the vehicle back over home).
    /// At most [`SETTLE_MAX_S`] of waiting in all.
    pub(super) async fn settle_at_home(&mut self) {
        let Some(since) = self.homing.arrived_s else {
            return;
        };
        let t = self.now();
        let speed = self
            .vehicle
            .global
            .map(|g| g.vel_ned_m_s[0].hypot(g.vel_ned_m_s[1]));
        let near = self
            .estimate
            .map(|e| e.position)
            .or_else(|| self.position())
            .is_some_and(|p| p.norm() <= SETTLE_RADIUS_M);
        // Descending to the hand-over height (only on the position setpoint over home: the
        // velocity fallback holds the homing height): done within DESCENT_DONE_M of it (or
        // with no height to tell), waited for at DESCENT_MIN_M_S from the height at arrival.
        let descending = self.homing.hold_at.and(self.descend_to_m());
        let (low, descent_s) = match descending {
            Some(h) => (
                self.height_up_m().is_none_or(|up| up <= h + DESCENT_DONE_M),
                self.homing
                    .arrived_up_m
                    .map_or(0.0, |up| (up - h).max(0.0) / DESCENT_MIN_M_S),
            ),
            None => (true, 0.0),
        };
        let still = near && low && speed.is_some_and(|v| v <= SETTLE_SPEED_M_S);
        // The odometry's distance since the last fix (or the last GPS position at the cut).
        let since_fix_m = self.estimate.map(|e| e.since_fix_m);
        let confirmed = since_fix_m.is_some_and(|m| m <= CONFIRM_FLOWN_M);
        let waited_s = t - since;
        if !((still && (confirmed || waited_s >= CONFIRM_MAX_S))
            || waited_s >= SETTLE_MAX_S + descent_s)
        {
            return;
        }
        self.homing.arrived_s = None;
        let flown = self.homing.executor.as_ref().map_or(0.0, |e| e.flown_m);
        let est = self.estimate.map(|e| [e.position.x, e.position.y]);
        let stats = self.homing.stats;
        let source = self.source.as_ref().and_then(|s| s.stats());
        self.emit(json!({
            "event": "arrived", "flown_m": flown, "estimate": est,
            "legs": stats.legs, "fixes": stats.fixes, "source": source,
            "control_after_loss_s": stats.control_s.zip(stats.lost_s).map(|(c, l)| c - l),
            "settled": still, "settle_s": waited_s, "speed_m_s": speed,
            "confirmed": confirmed, "since_fix_m": since_fix_m, "up_m": self.height_up_m(),
        }));
        self.post(Event::ArrivedHome);
    }

    pub(super) async fn on_control_tick(&mut self) {
        let t = self.now();
        // GPS_RAW_INT missing counts against the GPS only while the rest of the link talks:
        // a silent link is a link problem (handled as such), not a GPS failure.
        if self.last_heard_s.is_some_and(|s| t - s < 0.5) {
            let h = self.detector.on_tick(t);
            self.on_health(h).await;
        }
        // Position source.
        let outputs = match (&mut self.source, self.outage) {
            (Some(s), Some(_)) => s.poll(t),
            (Some(s), None) => {
                s.poll(t); // keep its input drained
                Vec::new()
            }
            _ => Vec::new(),
        };
        for o in outputs {
            let (Output::Estimate(e) | Output::Fix(e)) = o;
            if !e.is_finite() {
                self.reported.rejected_estimates += 1;
                if self.reported.rejected_estimates.is_power_of_two() {
                    self.emit(json!({"event": "rejected", "reason": format!("position source: non-finite estimate {e:?}"), "count": self.reported.rejected_estimates}));
                }
                continue;
            }
            match o {
                Output::Estimate(e) => {
                    let ap = self.vehicle.enu().map(|p| p.horizontal());
                    self.recorder.estimate(t, &e, ap);
                    self.estimate = Some(e);
                }
                Output::Fix(e) => {
                    let kfs = self.map.as_ref().map_or(&[][..], |m| m.keyframes());
                    self.recorder.fix(t, &e, self.estimate.as_ref(), kfs);
                    // A jump is a reset for the autopilot's estimator (it re-initialises its
                    // position on it); the usual fix moves the estimate by well under a metre
                    // and is fused as any other measurement.
                    let jump_m = self.estimate.map_or(0.0, |p| p.position.dist(e.position));
                    if jump_m > RESET_JUMP_M {
                        self.feed.resets = self.feed.resets.wrapping_add(1);
                    }
                    self.estimate = Some(e);
                    self.homing.stats.fixes += 1;
                    let (p, asked) = match &mut self.homing.executor {
                        Some(ex) => {
                            let was = ex.plans;
                            (ex.on_fix(e.position), ex.plans > was)
                        }
                        None => (Vec::new(), false),
                    };
                    self.dispatch_plan();
                    self.emit(json!({"event": "fix", "position": [e.position.x, e.position.y], "sigma_m": e.sigma_m, "autopilot_t_s": e.autopilot_t_s, "replanned": asked || !p.is_empty()}));
                    self.on_progress(p).await;
                }
            }
        }
        if self.homing.executor.is_some()
            && self.outage.is_some()
            && self
                .estimate
                .is_some_and(|e| t - e.time_s > ESTIMATE_STALE_S)
        {
            let age = self.estimate.map_or(0.0, |e| t - e.time_s);
            let why = format!(
                "position source silent for {age:.1} s ({})",
                self.source_unavailable.as_deref().unwrap_or("no estimate")
            );
            self.homing.executor = None;
            self.on_progress(vec![Progress::Fault(why)]).await;
        }
        // Setpoints.
        let alt = self.height_up_m().unwrap_or(self.cfg.homing.altitude_m);
        let ms = self.time_boot_ms();
        let quiet_s = match (self.outage, self.estimate) {
            (Some(_), Some(e)) if self.homing.executor.is_some() => Some(t - e.time_s),
            _ => None,
        }
        .filter(|age| *age > ESTIMATE_BRAKE_S);
        if quiet_s.is_some() != self.homing.braking {
            self.homing.braking = quiet_s.is_some();
            self.emit(
                json!({"event": "braking", "on": self.homing.braking, "estimate_age_s": quiet_s}),
            );
        }
        if quiet_s.is_some() {
            // No estimate for a while: stop where the vehicle is (its own velocity estimate
            // still holds for seconds on the IMU) rather than fly on blind.
            self.send_zero_velocity(t, ms, "brake").await;
        } else if let (Some(pos), descend_to_m, Some(ex)) = (
            self.position(),
            self.descend_to_m(),
            &mut self.homing.executor,
        ) {
            let (sp, progress) = ex.step(pos, alt);
            let target = match ex.leg() {
                ActiveLeg::Follow {
                    waypoints, next, ..
                } => waypoints.get(*next).map(|w| [w.x, w.y]),
                _ => None,
            };
            // Over home: a position setpoint there, in the autopilot's local frame (home
            // frame + the measured EKF-origin offset), at the height flown now or, to land,
            // `homing.descend_to_m` above home (never higher than now).
            let hold_at = match (ex.leg(), self.vehicle.local, self.ned_offset) {
                (ActiveLeg::Home, Some(l), Some((dn, de))) => {
                    Some(*self.homing.hold_at.get_or_insert(NedM {
                        north_m: ex.map().goal().y + dn,
                        east_m: ex.map().goal().x + de,
                        down_m:
                            descend_to_m.map_or(l.position.down_m, |h| l.position.down_m.max(-h)),
                    }))
                }
                _ => {
                    self.homing.hold_at = None;
                    None
                }
            };
            let msg = match hold_at {
                Some(ned) => mav::position_setpoint(self.target, ms, ned),
                None => mav::velocity_setpoint(self.target, ms, sp),
            };
            self.link.send(&msg).await;
            self.timing.setpoint_sent(t);
            let kind = if hold_at.is_some() {
                "position"
            } else {
                "velocity"
            };
            let ned = hold_at.map(|n| [n.north_m, n.east_m, n.down_m]);
            self.recorder.setpoint(t, kind, Some(pos), &sp, ned);
            if t - self.homing.last_setpoint_log_s >= SETPOINT_LOG_S {
                // The flight record's trace of the homing: where the daemon believed the
                // vehicle was, what it asked for, and towards what.
                self.homing.last_setpoint_log_s = t;
                self.emit(json!({
                    "event": "setpoint", "position": [pos.x, pos.y],
                    "vel_m_s": [sp.vel_m_s.x, sp.vel_m_s.y], "up_m_s": sp.up_m_s,
                    "target": target, "hold_ned": hold_at.map(|n| [n.north_m, n.east_m, n.down_m]),
                }));
            }
            self.on_progress(progress).await;
            self.dispatch_plan();
            if t - self.homing.last_progress_s >= 10.0 {
                self.homing.last_progress_s = t;
                let text = format!("Homeward: homing, {:.0} m to home", pos.norm());
                self.say(MavSeverity::MAV_SEVERITY_INFO, &text).await;
            }
        } else if self.hold && self.hold_allowed() {
            let ms = self.time_boot_ms();
            self.send_zero_velocity(t, ms, "hold").await;
        } else {
            self.timing.setpoints_paused();
        }
        self.settle_at_home().await;
        self.feed_vision().await;
        self.update_source_set().await;
        self.fsm_event(Event::Tick).await;
        if t - self.last_watchdog_s >= 1.0 {
            self.last_watchdog_s = t;
            let _ = sd_notify::notify(&[sd_notify::NotifyState::Watchdog]);
        }
    }
}
