//! `homeward run`, first version: the MAVLink link and the monitor. One task owns the link;
//! it merges every input (messages, timers, signals) into one `select!`, feeds the
//! [`Detector`] and the [`Fsm`], and reports what happens as JSON lines on stdout.
//!
//! **Monitor only.** This version never commands the vehicle: the state machine's commands
//! (requesting OFFBOARD / GUIDED, setpoints, hand-back) are reported as `"executed": false`,
//! and only its operator messages go out (STATUSTEXT). Leg execution and the estimator
//! interface come next; until they exist, taking control would leave the vehicle without a
//! way home.

use super::config::Config;
use super::detector::{Detector, GpsHealth, GpsSample};
use super::fsm::{Command, Event, Fsm, FsmConfig, Mode};
use crate::geo::LatLonDeg;
use anyhow::{Context, Result};
use mavlink::dialects::common::{
    COMMAND_LONG_DATA, GpsFixType, HEARTBEAT_DATA, MavAutopilot, MavCmd, MavLandedState,
    MavMessage, MavModeFlag, MavSeverity, MavState, MavType, STATUSTEXT_DATA,
};
use mavlink::{AsyncMavConnection, MavHeader, MavlinkVersion};
use serde_json::{Value, json};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// The autopilot family, from HEARTBEAT.autopilot.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flavour {
    /// PX4: custom main mode in bits 16-23, OFFBOARD = 6.
    Px4,
    /// ArduPilot Copter: custom mode number, GUIDED = 4.
    ArduPilot,
}

impl Flavour {
    /// From HEARTBEAT.autopilot (`None` for anything else, e.g. a ground station).
    pub fn from_heartbeat(a: MavAutopilot) -> Option<Self> {
        match a {
            MavAutopilot::MAV_AUTOPILOT_PX4 => Some(Self::Px4),
            MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA => Some(Self::ArduPilot),
            _ => None,
        }
    }

    /// The state machine's view of a custom mode.
    pub fn mode(self, custom_mode: u32) -> Mode {
        let control = match self {
            Self::Px4 => (custom_mode >> 16) & 0xff == 6,
            Self::ArduPilot => custom_mode == 4,
        };
        if control {
            Mode::Control
        } else {
            Mode::Other(custom_mode)
        }
    }
}

/// Messages the daemon asks for, with their rates: (message id, Hz).
const STREAMS: [(u32, f32, &str); 5] = [
    (24, 5.0, "GPS_RAW_INT"),
    (33, 10.0, "GLOBAL_POSITION_INT"),
    (30, 10.0, "ATTITUDE"),
    (245, 2.0, "EXTENDED_SYS_STATE"),
    (242, 0.5, "HOME_POSITION"),
];

fn wall_s() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

fn emit(t_s: f64, mut v: Value) {
    v["t_s"] = json!(t_s);
    v["wall_s"] = json!(wall_s());
    println!("{v}");
}

fn health_name(h: &GpsHealth) -> &'static str {
    match h {
        GpsHealth::Healthy => "healthy",
        GpsHealth::Suspect { .. } => "suspect",
        GpsHealth::Lost { .. } => "lost",
        GpsHealth::Recovering { .. } => "recovering",
    }
}

/// Tells the ground station about a GPS verdict (STATUSTEXT, only on changes: no flooding).
async fn announce<C: AsyncMavConnection<MavMessage>>(conn: &C, header: &MavHeader, h: &GpsHealth) {
    let (severity, text) = match h {
        GpsHealth::Lost { reason, .. } => (
            MavSeverity::MAV_SEVERITY_WARNING,
            format!("Homeward monitor: GPS lost ({reason})"),
        ),
        GpsHealth::Healthy => (
            MavSeverity::MAV_SEVERITY_INFO,
            "Homeward monitor: GPS healthy".to_string(),
        ),
        _ => return,
    };
    let data = STATUSTEXT_DATA {
        severity,
        text: text.chars().take(50).collect::<String>().as_str().into(),
    };
    if let Err(e) = conn.send(header, &MavMessage::STATUSTEXT(data)).await {
        tracing::warn!(error = %e, "STATUSTEXT not sent");
    }
}

/// Runs the monitor until SIGTERM or Ctrl-C.
pub async fn run(cfg: Config) -> Result<()> {
    let mut conn = mavlink::connect_async::<MavMessage>(&cfg.link.connection)
        .await
        .with_context(|| format!("link.connection {:?}", cfg.link.connection))?;
    conn.set_protocol_version(MavlinkVersion::V2);
    let header = MavHeader {
        system_id: u32::from(cfg.link.source_system),
        component_id: cfg.link.source_component,
        sequence: 0,
    };
    let started = Instant::now();
    let now = || started.elapsed().as_secs_f64();
    let mut detector = Detector::new(cfg.gps_loss);
    let mut fsm = Fsm::new(FsmConfig {
        enabled: cfg.homing.enabled,
        at_home: cfg.homing.at_home,
        on_gps_recovery: cfg.homing.on_gps_recovery,
        ..FsmConfig::default()
    });
    let mut flavour: Option<Flavour> = None;
    let mut streams_requested_s: Option<f64> = None;
    let mut last_gps_s: Option<f64> = None;
    let mut last_autopilot_s: Option<f64> = None;
    let mut link_up = false;
    let (mut armed, mut airborne, mut custom_mode) = (false, false, 0u32);
    let mut health = detector.health();
    let mut phase = fsm.phase();
    let mut heartbeat = tokio::time::interval(Duration::from_secs_f64(1.0 / cfg.link.heartbeat_hz));
    let mut tick = tokio::time::interval(Duration::from_millis(100));
    let mut sigterm = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
        .context("SIGTERM handler")?;
    emit(
        now(),
        json!({"event": "started", "connection": cfg.link.connection, "mode": "monitor"}),
    );

    loop {
        let mut fsm_events: Vec<Event> = Vec::new();
        tokio::select! {
            _ = tokio::signal::ctrl_c() => break,
            _ = sigterm.recv() => break,
            _ = heartbeat.tick() => {
                let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                    custom_mode: 0,
                    mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
                    autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
                    base_mode: MavModeFlag::empty(),
                    system_status: MavState::MAV_STATE_ACTIVE,
                    mavlink_version: 3,
                });
                if let Err(e) = conn.send(&header, &hb).await {
                    tracing::debug!(error = %e, "heartbeat not sent (no peer yet?)");
                }
            }
            _ = tick.tick() => {
                let t = now();
                let h = detector.on_tick(t);
                if h.is_lost() != health.is_lost() {
                    fsm_events.push(Event::GpsLost(h.is_lost()));
                }
                if health_name(&h) != health_name(&health) {
                    emit(t, json!({"event": "gps", "health": health_name(&h), "detail": format!("{h:?}")}));
                    announce(&conn, &header, &h).await;
                }
                health = h;
                if link_up && last_autopilot_s.is_some_and(|s| t - s > 5.0) {
                    link_up = false;
                    emit(t, json!({"event": "link_lost"}));
                }
                // (Re)request the streams until GPS_RAW_INT flows.
                if flavour.is_some()
                    && last_gps_s.is_none_or(|s| t - s > 3.0)
                    && streams_requested_s.is_none_or(|s| t - s > 3.0)
                {
                    streams_requested_s = Some(t);
                    for (id, hz, _) in STREAMS {
                        let cmd = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                            target_system: cfg.link.target_system,
                            target_component: cfg.link.target_component,
                            command: MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                            confirmation: 0,
                            param1: id as f32,
                            param2: 1e6 / hz,
                            param3: 0.0,
                            param4: 0.0,
                            param5: 0.0,
                            param6: 0.0,
                            param7: 0.0,
                        });
                        if let Err(e) = conn.send(&header, &cmd).await {
                            tracing::warn!(error = %e, message = id, "SET_MESSAGE_INTERVAL not sent");
                        }
                    }
                    emit(t, json!({"event": "streams_requested", "messages": STREAMS.iter().map(|s| s.2).collect::<Vec<_>>()}));
                }
                fsm_events.push(Event::Tick);
            }
            msg = conn.recv() => {
                let t = now();
                match msg {
                    Err(e) => {
                        // Corrupt frames and transient errors: keep listening.
                        tracing::debug!(error = %e, "link read error");
                    }
                    Ok((h, m)) if h.system_id == u32::from(cfg.link.target_system) && h.component_id == cfg.link.target_component => {
                        last_autopilot_s = Some(t);
                        if !link_up {
                            link_up = true;
                            emit(t, json!({"event": "link_up", "system": h.system_id, "component": h.component_id}));
                        }
                        match m {
                            MavMessage::HEARTBEAT(hb) => {
                                if flavour.is_none() {
                                    flavour = Flavour::from_heartbeat(hb.autopilot);
                                    if let Some(f) = flavour {
                                        emit(t, json!({"event": "autopilot", "flavour": format!("{f:?}")}));
                                    }
                                }
                                armed = hb.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                                custom_mode = hb.custom_mode;
                                if let Some(f) = flavour {
                                    fsm_events.push(Event::Vehicle { armed, airborne, mode: f.mode(custom_mode) });
                                }
                            }
                            MavMessage::EXTENDED_SYS_STATE(s) => {
                                airborne = s.landed_state == MavLandedState::MAV_LANDED_STATE_IN_AIR;
                            }
                            MavMessage::GPS_RAW_INT(g) => {
                                last_gps_s = Some(t);
                                let sample = GpsSample {
                                    time_s: t,
                                    fix_type: g.fix_type as u8,
                                    eph_m: (g.eph != u16::MAX).then(|| f64::from(g.eph) / 100.0),
                                    satellites: (g.satellites_visible != u8::MAX).then_some(g.satellites_visible),
                                    position: (g.fix_type as u8 >= GpsFixType::GPS_FIX_TYPE_2D_FIX as u8)
                                        .then(|| LatLonDeg::from_e7(g.lat, g.lon, g.alt)),
                                };
                                let hl = detector.on_sample(&sample);
                                if hl.is_lost() != health.is_lost() {
                                    fsm_events.push(Event::GpsLost(hl.is_lost()));
                                }
                                if health_name(&hl) != health_name(&health) {
                                    emit(t, json!({"event": "gps", "health": health_name(&hl), "detail": format!("{hl:?}")}));
                                    announce(&conn, &header, &hl).await;
                                }
                                health = hl;
                            }
                            _ => {}
                        }
                    }
                    Ok(_) => {} // another system or component: not ours to follow
                }
            }
        }
        for e in fsm_events {
            let t = now();
            for c in fsm.step(e, t) {
                // Monitor only: what the state machine would do is reported, not done (its
                // operator messages too: they describe a takeover that does not happen).
                let text = match &c {
                    Command::Say(text) => text.clone(),
                    other => format!("{other:?}"),
                };
                emit(
                    t,
                    json!({"event": "command", "command": text, "executed": false}),
                );
            }
            if fsm.phase().to_string() != phase.to_string() {
                phase = fsm.phase();
                emit(
                    t,
                    json!({"event": "phase", "phase": phase.to_string(), "armed": armed, "airborne": airborne, "custom_mode": custom_mode}),
                );
            }
        }
    }
    emit(now(), json!({"event": "stopped"}));
    Ok(())
}
