//! A GPS outage: its start and end, the position source's estimate fed to the autopilot,
//! ArduPilot's EKF source set.

use super::*;

impl Daemon {
    /// VISION_POSITION_ESTIMATE (+ VISION_SPEED_ESTIMATE on ArduPilot): during an outage
    /// each new estimate once, in the autopilot's local frame; on ArduPilot before it too,
    /// each new LOCAL_POSITION_NED echoed (its VisOdom pre-arm check and the source switch
    /// want the stream running; source set 1 ignores it). Nothing is ever sent twice: when
    /// the source stops producing, the feed stops, and the autopilot's own no-aid failsafe
    /// can act (a frozen position re-sent as new would keep its position "valid").
    pub(super) async fn feed_vision(&mut self) {
        let Some(flavour) = self.vehicle.flavour else {
            return;
        };
        if self.source.is_none() || !self.cfg.homing.enabled {
            return;
        }
        let Some(local) = self.vehicle.local else {
            return;
        };
        let now_us = self.started.elapsed().as_micros() as u64;
        let vel_down_m_s = self.vehicle.global.map_or(0.0, |g| g.vel_ned_m_s[2]);
        let attitude_rad = self
            .vehicle
            .attitude
            .map_or([0.0; 3], |a| [a.roll_rad, a.pitch_rad, a.yaw_rad]);
        // Stamped with the instant the estimate is for (its camera frame's, on the daemon's
        // clock), not the send time: the autopilot's jitter correction learns the link's
        // offset from the least-delayed messages, and the pipeline's latency then shows as
        // the lag it is (VISO_DELAY_MS on ArduPilot).
        let feed = match (self.outage, self.estimate) {
            (Some(_), Some(e)) => {
                if self.feed.stopped.is_some() || e.time_s <= self.feed.last_estimate_s {
                    return;
                }
                self.feed.last_estimate_s = e.time_s;
                let (dn, de) = self.ned_offset.unwrap_or((0.0, 0.0));
                let at_us = (e.time_s.max(0.0) * 1e6) as u64;
                VisionFeed {
                    usec: at_us.min(now_us),
                    position: NedM {
                        north_m: e.position.y + dn,
                        east_m: e.position.x + de,
                        down_m: local.position.down_m,
                    },
                    attitude_rad,
                    vel_ned_m_s: [e.vel_m_s.y, e.vel_m_s.x, vel_down_m_s],
                    sigma_m: e.sigma_m.max(0.1),
                    vel_sigma_m_s: VISION_VEL_SIGMA_M_S,
                    reset_counter: self.feed.resets,
                }
            }
            (None, _) if flavour == Flavour::ArduPilot => {
                if local.time_s <= self.feed.last_local_s {
                    return;
                }
                self.feed.last_local_s = local.time_s;
                let v = self.vehicle.global.map_or([0.0; 3], |g| g.vel_ned_m_s);
                VisionFeed {
                    usec: (local.time_s.max(0.0) * 1e6) as u64,
                    position: local.position,
                    attitude_rad,
                    vel_ned_m_s: v,
                    sigma_m: 0.5,
                    vel_sigma_m_s: VISION_VEL_SIGMA_M_S,
                    reset_counter: self.feed.resets,
                }
            }
            _ => return,
        };
        self.link.send(&mav::vision_estimate(&feed)).await;
        if flavour == Flavour::ArduPilot && self.cfg.estimator.feed_velocity {
            self.link.send(&mav::vision_speed(&feed)).await;
        }
    }

    pub(super) async fn on_health(&mut self, h: GpsHealth) {
        let was_lost = self.health.is_lost();
        let changed = health_name(&h) != health_name(&self.health);
        self.health = h;
        if changed {
            self.emit(
                json!({"event": "gps", "health": health_name(&h), "detail": format!("{h:?}")}),
            );
            let (sev, text) = match h {
                GpsHealth::Lost { reason, .. } => (
                    MavSeverity::MAV_SEVERITY_WARNING,
                    format!("Homeward: GPS lost ({reason})"),
                ),
                GpsHealth::Healthy => (
                    MavSeverity::MAV_SEVERITY_INFO,
                    "Homeward: GPS healthy".to_string(),
                ),
                _ => (MavSeverity::MAV_SEVERITY_DEBUG, String::new()),
            };
            if !text.is_empty() {
                self.say(sev, &text).await;
            }
        }
        if h.is_lost() != was_lost {
            if h.is_lost() {
                self.begin_outage().await;
            } else {
                self.end_outage().await;
            }
            self.fsm_event(Event::GpsLost(h.is_lost())).await;
        }
    }

    pub(super) async fn begin_outage(&mut self) {
        let t = self.now();
        self.homing.stats = HomingStats {
            lost_s: Some(t),
            ..HomingStats::default()
        };
        self.outage = Some(Outage { lost_s: t });
        let start = self
            .last_good
            .or_else(|| self.vehicle.enu().map(|p| (p.horizontal(), t)));
        let (Some(src), Some((at, at_s))) = (&mut self.source, start) else {
            self.emit(json!({"event": "outage", "estimator": null}));
            if self.source.is_some() {
                // Lost before the daemon knew where the vehicle was (started mid-outage):
                // there is nothing to fly home from.
                let why = "outage began with no known position: not on the map";
                self.off_map = Some(why.into());
                self.emit(json!({"event": "no_takeover", "reason": why}));
                self.say(
                    MavSeverity::MAV_SEVERITY_WARNING,
                    "Homeward: no position, no takeover",
                )
                .await;
                self.update_ready().await;
            }
            return;
        };
        if let Some(pts) = self.map.as_ref().and_then(KeyframeMap::planner_points) {
            src.set_map(&pts);
        }
        src.begin_outage(at, at_s, t);
        let vel_m_s = self.vehicle.global.map_or(EnuM::new(0.0, 0.0), |g| {
            EnuM::new(g.vel_ned_m_s[1], g.vel_ned_m_s[0])
        });
        // The last good position is from before the debounce (0.5 s at 8 m/s: 4 m behind):
        // carried to now on its velocity, so the first estimate the autopilot gets does not
        // step back (measured on ArduCopter SITL: a 4-5 m step, then an EKF failsafe).
        let ahead_s = (t - at_s).clamp(0.0, 2.0);
        self.feed.resets = self.feed.resets.wrapping_add(1);
        self.estimate = Some(Estimate {
            time_s: t,
            position: at + vel_m_s * ahead_s,
            vel_m_s,
            sigma_m: 0.5,
            autopilot_t_s: None,
            since_fix_m: 0.0,
            matched_keyframe: None,
        });
        let name = src.name();
        self.emit(
            json!({"event": "outage", "estimator": name, "from": [at.x, at.y], "good_at_s": at_s}),
        );
        // The planner joins the start to the last keyframe as a mapped segment: that holds
        // for the few metres flown since the GPS was last good, not for a start elsewhere
        // (a restart during homing, a map stopped long ago).
        let limit_m = (4.0 * self.cfg.mapping.keyframe_spacing_m).max(30.0);
        let last = self
            .map
            .as_ref()
            .and_then(|m| m.keyframes().last())
            .map(|k| k.enu.horizontal());
        if let Some(k) = last
            && k.dist(at) > limit_m
        {
            self.off_map = Some(format!(
                "outage starts {:.0} m from the last keyframe (limit {limit_m:.0} m): not on the map",
                k.dist(at)
            ));
            let why = self.off_map.clone();
            self.emit(json!({"event": "no_takeover", "reason": why}));
            self.say(
                MavSeverity::MAV_SEVERITY_WARNING,
                "Homeward: not on the map, no takeover",
            )
            .await;
        }
        self.update_ready().await;
        self.update_source_set().await;
    }

    pub(super) async fn end_outage(&mut self) {
        let lasted = self.outage.map(|o| self.now() - o.lost_s);
        self.outage = None;
        self.off_map = None;
        if let Some(s) = &mut self.source {
            s.end_outage();
        }
        self.estimate = None;
        self.feed.stopped = None;
        self.emit(json!({"event": "outage_over", "lasted_s": lasted}));
        self.update_source_set().await;
        if self.cfg.homing.on_gps_recovery == OnGpsRecovery::Finish
            && let Some(ex) = &mut self.homing.executor
        {
            let p = ex.gps_back();
            self.on_progress(p).await;
        }
    }

    /// ArduPilot's EKF source set follows one rule: set 2 (vision) while the daemon feeds
    /// fresh estimates in an outage to a vehicle in the air, set 1 otherwise (only once it
    /// ever left set 1). So a camera that dies, or a daemon that gives up, leaves ArduPilot
    /// on a set whose failsafe lands in place, not on one that waits for vision data that
    /// never comes; and a vehicle on the ground keeps the set its pilot armed it with (found
    /// by the in-process tests: a GPS loss on the ground switched it to set 2).
    pub(super) async fn update_source_set(&mut self) {
        if self.vehicle.flavour != Some(Flavour::ArduPilot) {
            return;
        }
        let t = self.now();
        let vision = self.outage.is_some()
            && self.vehicle.airborne
            && self.cfg.homing.enabled
            && self.feed.stopped.is_none()
            && self.params.blocking.is_none()
            && self.estimate.is_some_and(|e| t - e.time_s < FEED_FRESH_S);
        let wanted = if vision { 2 } else { 1 };
        match self.source_set {
            Some(s) if s.wanted == wanted => {}
            None if wanted == 1 => {}
            _ => self.want_source_set(wanted).await,
        }
    }

    pub(super) async fn want_source_set(&mut self, set: u8) {
        let t = self.now();
        self.source_set = Some(SourceSet {
            wanted: set,
            acked: false,
            sent_s: t,
            attempts: 1,
        });
        self.link.send(&mav::ekf_source_set(self.target, set)).await;
        self.emit(json!({"event": "ekf_source_set", "set": set}));
    }

    /// Whether the autopilot's position is GPS-corrected now: healthy *and* vouched for by a
    /// recent GPS_RAW_INT (the detector is acquiring before its first good sample, and a
    /// restarted daemon must not map, or start an outage from, positions the GPS never
    /// confirmed).
    pub(super) fn gps_confirmed(&self, t: f64) -> bool {
        self.health == GpsHealth::Healthy
            && self.outage.is_none()
            && self
                .last_gps_s
                .is_some_and(|s| t - s <= self.cfg.gps_loss.timeout_s)
    }
}
