//! The flight state machine: when Homeward takes control, keeps it, and gives it back. A pure
//! step function: an event and the time in, commands out. The link task turns commands into
//! MAVLink; tests drive it directly.
//!
//! Safety rules, in order:
//! 1. Never take control unless armed, airborne, `homing.enabled`, and ready (a map that is a
//!    way home and a position source for the outage: taking control without them would make
//!    things worse).
//! 2. Yield at once to a mode change by the pilot or the ground station while homing, and do
//!    not take control again in that flight (until disarmed).
//! 3. The control mode (PX4 OFFBOARD, ArduPilot GUIDED) is requested only with the setpoint
//!    stream already running (PX4 refuses OFFBOARD without one, and leaves it when it stops),
//!    so hold setpoints stream whenever a takeover is possible.
//! 4. A refused mode request is retried a few times, then Homeward gives up and says so.
//! 5. Control counts as taken on the autopilot's COMMAND_ACK (ACCEPTED) or a HEARTBEAT in
//!    the control mode, whichever comes first. For a short grace after that, HEARTBEATs
//!    showing the mode we left are ignored; any other mode yields at once (they may still be in flight, as MAVSDK's offboard
//!    plugin observes).
//! 6. If the leg executor cannot go on (the drift bound was broken, the planner failed), the
//!    vehicle is handed back with Land: without GPS and without a trusted estimate, landing
//!    where it is beats flying on.

use super::config::{AtHome, OnGpsRecovery};
use std::fmt;

/// The autopilot's mode, as far as the state machine cares.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// The mode Homeward flies in (PX4 OFFBOARD, ArduPilot GUIDED).
    Control,
    /// Any other mode (custom mode number as reported).
    Other(u32),
}

/// Modes Homeward asks the autopilot for when it hands back.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HandBackMode {
    /// Land where it is (home).
    Land,
    /// The autopilot's position hold (PX4 AUTO.LOITER, ArduPilot LOITER).
    Hold,
    /// The autopilot's return to launch.
    Rtl,
}

/// What happened.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Event {
    /// A HEARTBEAT (with EXTENDED_SYS_STATE folded in): armed, airborne, mode.
    Vehicle {
        /// Armed (base_mode safety flag).
        armed: bool,
        /// In the air (landed_state IN_AIR, or the flavour's equivalent).
        airborne: bool,
        /// Current mode.
        mode: Mode,
    },
    /// The GPS-loss detector's verdict changed: `true` lost, `false` healthy again.
    GpsLost(bool),
    /// COMMAND_ACK for our mode request.
    ModeAck {
        /// MAV_RESULT_ACCEPTED.
        accepted: bool,
    },
    /// The leg executor reached home.
    ArrivedHome,
    /// The leg executor cannot go on.
    HomingFailed,
    /// Whether homing is possible at all (a usable map and a position source).
    Ready(bool),
    /// Time passes (steady rate).
    Tick,
}

/// What to do.
#[derive(Debug, Clone, PartialEq)]
pub enum Command {
    /// Start or stop streaming hold setpoints (zero velocity at the current position).
    HoldSetpoints(bool),
    /// Ask for the control mode (MAV_CMD_DO_SET_MODE).
    RequestControl,
    /// Start flying the planner's legs (the leg executor takes over the setpoint stream).
    StartHoming,
    /// Stop flying legs at once.
    StopHoming,
    /// Ask the autopilot for a mode of its own.
    HandBack(HandBackMode),
    /// Tell the operator (STATUSTEXT).
    Say(String),
}

/// The phases.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Phase {
    /// Normal flight (or on the ground): watching.
    Monitoring,
    /// GPS lost: asking for the control mode.
    Requesting {
        /// When the last request went out, seconds.
        sent_s: f64,
        /// Requests sent.
        attempts: u32,
    },
    /// In control, flying home.
    Homing {
        /// When the control mode was confirmed, seconds.
        since_s: f64,
    },
    /// Control given back (home reached, GPS back with `rtl`, or given up); waits for the
    /// vehicle to land or disarm.
    HandedBack,
    /// The pilot or the ground station took over: no takeover again in this flight.
    Yielded,
}

impl fmt::Display for Phase {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Phase::Monitoring => "monitoring",
            Phase::Requesting { .. } => "requesting control",
            Phase::Homing { .. } => "homing",
            Phase::HandedBack => "handed back",
            Phase::Yielded => "yielded",
        })
    }
}

/// Tunables of the state machine.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FsmConfig {
    /// `homing.enabled`.
    pub enabled: bool,
    /// `homing.at_home`.
    pub at_home: AtHome,
    /// `homing.on_gps_recovery`.
    pub on_gps_recovery: OnGpsRecovery,
    /// Resend the mode request after this long without confirmation, seconds.
    pub retry_s: f64,
    /// Give up after this many requests.
    pub max_attempts: u32,
    /// Ignore HEARTBEATs showing another mode for this long after the switch, seconds.
    pub mode_grace_s: f64,
}

impl Default for FsmConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            at_home: AtHome::Land,
            on_gps_recovery: OnGpsRecovery::Finish,
            retry_s: 0.5,
            max_attempts: 5,
            mode_grace_s: 1.5,
        }
    }
}

/// The state machine (see the module docs).
#[derive(Debug, Clone)]
pub struct Fsm {
    cfg: FsmConfig,
    phase: Phase,
    armed: bool,
    airborne: bool,
    mode: Option<Mode>,
    gps_lost: bool,
    /// The hold stream is running.
    holding: bool,
    /// A usable map and position source exist.
    ready: bool,
    /// The mode when control was requested (stale HEARTBEATs may still show it).
    mode_before: Option<Mode>,
}

impl Fsm {
    /// A state machine watching a vehicle it knows nothing about yet.
    pub fn new(cfg: FsmConfig) -> Self {
        Self {
            cfg,
            phase: Phase::Monitoring,
            armed: false,
            airborne: false,
            mode: None,
            gps_lost: false,
            holding: false,
            ready: false,
            mode_before: None,
        }
    }

    /// The current phase.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// After a restart mid-flight: the flight record says the pilot took over earlier in
    /// this flight, so no takeover until the vehicle disarms.
    pub fn resume_yielded(&mut self) {
        if self.phase == Phase::Monitoring {
            self.phase = Phase::Yielded;
        }
    }

    /// After a restart mid-flight: the flight record says the daemon was in control when it
    /// stopped, and the autopilot is still in the control mode (nobody flies it): the daemon
    /// hands back (LAND) and does not take control again until the vehicle disarms.
    pub fn resume_handed_back(&mut self) {
        if self.phase == Phase::Monitoring {
            self.phase = Phase::HandedBack;
        }
    }

    fn may_take_over(&self) -> bool {
        self.cfg.enabled && self.ready && self.armed && self.airborne
    }

    fn set_phase(&mut self, p: Phase, out: &mut Vec<Command>, why: &str) {
        if std::mem::discriminant(&self.phase) != std::mem::discriminant(&p) {
            out.push(Command::Say(format!("Homeward: {p} ({why})")));
        }
        self.phase = p;
    }

    fn hold(&mut self, on: bool, out: &mut Vec<Command>) {
        if self.holding != on {
            self.holding = on;
            out.push(Command::HoldSetpoints(on));
        }
    }

    /// One step: `event` at `now_s` (seconds, monotonic).
    pub fn step(&mut self, event: Event, now_s: f64) -> Vec<Command> {
        let mut out = Vec::new();
        match event {
            Event::Vehicle {
                armed,
                airborne,
                mode,
            } => {
                let was_armed = self.armed;
                self.armed = armed;
                self.airborne = airborne;
                self.mode = Some(mode);
                if was_armed && !armed {
                    // Disarmed: the flight is over; a new one may be taken over again.
                    if matches!(self.phase, Phase::Homing { .. } | Phase::Requesting { .. }) {
                        out.push(Command::StopHoming);
                    }
                    self.set_phase(Phase::Monitoring, &mut out, "disarmed");
                }
                // A HEARTBEAT still showing the mode we left may be stale just after the
                // switch; any other mode is somebody else's decision, at once.
                if let Phase::Homing { since_s } = self.phase
                    && mode != Mode::Control
                    && (now_s - since_s > self.cfg.mode_grace_s || Some(mode) != self.mode_before)
                {
                    out.push(Command::StopHoming);
                    self.set_phase(
                        Phase::Yielded,
                        &mut out,
                        "mode changed by pilot or ground station",
                    );
                }
                if let Phase::Requesting { .. } = self.phase
                    && mode == Mode::Control
                {
                    out.push(Command::StartHoming);
                    self.set_phase(
                        Phase::Homing { since_s: now_s },
                        &mut out,
                        "control confirmed",
                    );
                }
            }
            Event::GpsLost(lost) => {
                self.gps_lost = lost;
                if !lost
                    && let Phase::Homing { .. } = self.phase
                    && self.cfg.on_gps_recovery == OnGpsRecovery::Rtl
                {
                    out.push(Command::StopHoming);
                    out.push(Command::HandBack(HandBackMode::Rtl));
                    self.set_phase(Phase::HandedBack, &mut out, "GPS back: autopilot RTL");
                }
            }
            Event::ModeAck { accepted } => {
                if let Phase::Requesting { .. } = self.phase {
                    if accepted {
                        out.push(Command::StartHoming);
                        self.set_phase(
                            Phase::Homing { since_s: now_s },
                            &mut out,
                            "control confirmed",
                        );
                    } else {
                        // Retried on the next tick after retry_s.
                        out.push(Command::Say("Homeward: control mode refused".into()));
                    }
                }
            }
            Event::HomingFailed => {
                if let Phase::Homing { .. } = self.phase {
                    out.push(Command::StopHoming);
                    out.push(Command::HandBack(HandBackMode::Land));
                    self.set_phase(Phase::HandedBack, &mut out, "homing failed: landing");
                }
            }
            Event::Ready(ready) => self.ready = ready,
            Event::ArrivedHome => {
                if let Phase::Homing { .. } = self.phase {
                    out.push(Command::StopHoming);
                    match self.cfg.at_home {
                        AtHome::Land => out.push(Command::HandBack(HandBackMode::Land)),
                        AtHome::HandBack => out.push(Command::HandBack(HandBackMode::Hold)),
                        AtHome::Loiter => {} // keep holding over home in the control mode
                    }
                    self.set_phase(Phase::HandedBack, &mut out, "home reached");
                }
            }
            Event::Tick => {}
        }
        // Phase-independent rules, every step.
        match self.phase {
            Phase::Monitoring => {
                // Keep the hold stream running whenever a takeover could be needed, so the
                // control mode can be entered at once.
                let ready = self.may_take_over();
                self.hold(ready, &mut out);
                if ready && self.gps_lost {
                    self.mode_before = self.mode;
                    out.push(Command::RequestControl);
                    self.set_phase(
                        Phase::Requesting {
                            sent_s: now_s,
                            attempts: 1,
                        },
                        &mut out,
                        "GPS lost",
                    );
                }
            }
            Phase::Requesting { sent_s, attempts } => {
                if !self.may_take_over() {
                    self.set_phase(Phase::Monitoring, &mut out, "not armed and airborne");
                } else if now_s - sent_s >= self.cfg.retry_s {
                    if attempts >= self.cfg.max_attempts {
                        self.hold(false, &mut out);
                        self.set_phase(Phase::Yielded, &mut out, "autopilot refused control");
                    } else {
                        out.push(Command::RequestControl);
                        self.phase = Phase::Requesting {
                            sent_s: now_s,
                            attempts: attempts + 1,
                        };
                    }
                }
            }
            Phase::Homing { .. } => {}
            Phase::HandedBack | Phase::Yielded => {
                if self.cfg.at_home != AtHome::Loiter || self.phase == Phase::Yielded {
                    self.hold(false, &mut out);
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const OTHER: Mode = Mode::Other(3);

    fn ready_fsm(cfg: FsmConfig) -> Fsm {
        let mut f = Fsm::new(cfg);
        f.step(Event::Ready(true), 0.0);
        f
    }

    #[test]
    fn a_new_mode_inside_the_grace_yields_at_once_the_old_one_does_not() {
        let mut f = ready_fsm(FsmConfig::default());
        flying(&mut f, 0.0); // in OTHER (3)
        f.step(Event::GpsLost(true), 1.0);
        f.step(Event::ModeAck { accepted: true }, 1.05);
        flying(&mut f, 1.2); // stale: still the mode we left
        assert!(matches!(f.phase(), Phase::Homing { .. }));
        let c = f.step(
            Event::Vehicle {
                armed: true,
                airborne: true,
                mode: Mode::Other(2),
            },
            1.3,
        );
        assert!(has(&c, &Command::StopHoming), "{c:?}");
        assert_eq!(f.phase(), Phase::Yielded);
    }

    #[test]
    fn a_yield_recorded_before_a_restart_holds_until_disarmed() {
        let mut f = ready_fsm(FsmConfig::default());
        f.resume_yielded();
        flying(&mut f, 0.0);
        let c = f.step(Event::GpsLost(true), 1.0);
        assert!(!has(&c, &Command::RequestControl), "{c:?}");
        f.step(
            Event::Vehicle {
                armed: false,
                airborne: false,
                mode: OTHER,
            },
            2.0,
        );
        assert_eq!(f.phase(), Phase::Monitoring);
    }

    #[test]
    fn no_takeover_without_a_way_home() {
        let mut f = Fsm::new(FsmConfig::default());
        let c = flying(&mut f, 0.0);
        assert!(!has(&c, &Command::HoldSetpoints(true)));
        let c = f.step(Event::GpsLost(true), 1.0);
        assert!(!has(&c, &Command::RequestControl), "{c:?}");
        // The map becomes usable: the takeover goes ahead.
        let c = f.step(Event::Ready(true), 2.0);
        assert!(has(&c, &Command::RequestControl), "{c:?}");
    }

    #[test]
    fn an_accepted_ack_confirms_control_and_a_failure_lands() {
        let mut f = ready_fsm(FsmConfig::default());
        flying(&mut f, 0.0);
        f.step(Event::GpsLost(true), 1.0);
        let c = f.step(Event::ModeAck { accepted: true }, 1.05);
        assert!(has(&c, &Command::StartHoming), "{c:?}");
        assert!(matches!(f.phase(), Phase::Homing { .. }));
        // A stale HEARTBEAT with the old mode inside the grace is ignored.
        flying(&mut f, 1.5);
        assert!(matches!(f.phase(), Phase::Homing { .. }));
        let c = f.step(Event::HomingFailed, 3.0);
        assert!(has(&c, &Command::HandBack(HandBackMode::Land)), "{c:?}");
        assert_eq!(f.phase(), Phase::HandedBack);
    }

    fn flying(f: &mut Fsm, t: f64) -> Vec<Command> {
        f.step(
            Event::Vehicle {
                armed: true,
                airborne: true,
                mode: OTHER,
            },
            t,
        )
    }

    fn has(cmds: &[Command], c: &Command) -> bool {
        cmds.contains(c)
    }

    #[test]
    fn no_takeover_on_the_ground_or_disarmed_or_disabled() {
        let mut f = ready_fsm(FsmConfig::default());
        f.step(
            Event::Vehicle {
                armed: true,
                airborne: false,
                mode: OTHER,
            },
            0.0,
        );
        let c = f.step(Event::GpsLost(true), 0.1);
        assert!(!has(&c, &Command::RequestControl));
        assert_eq!(f.phase(), Phase::Monitoring);
        let mut f = ready_fsm(FsmConfig::default());
        f.step(
            Event::Vehicle {
                armed: false,
                airborne: true,
                mode: OTHER,
            },
            0.0,
        );
        assert!(!has(
            &f.step(Event::GpsLost(true), 0.1),
            &Command::RequestControl
        ));
        let mut f = ready_fsm(FsmConfig {
            enabled: false,
            ..FsmConfig::default()
        });
        flying(&mut f, 0.0);
        assert!(!has(
            &f.step(Event::GpsLost(true), 0.1),
            &Command::RequestControl
        ));
    }

    #[test]
    fn takeover_streams_first_requests_control_and_homes_on_confirmation() {
        let mut f = ready_fsm(FsmConfig::default());
        let c = flying(&mut f, 0.0);
        assert!(has(&c, &Command::HoldSetpoints(true)), "{c:?}");
        let c = f.step(Event::GpsLost(true), 10.0);
        assert!(has(&c, &Command::RequestControl));
        let c = f.step(
            Event::Vehicle {
                armed: true,
                airborne: true,
                mode: Mode::Control,
            },
            10.3,
        );
        assert!(has(&c, &Command::StartHoming));
        assert!(matches!(f.phase(), Phase::Homing { .. }));
    }

    #[test]
    fn a_refused_request_is_retried_then_given_up() {
        let mut f = ready_fsm(FsmConfig::default());
        flying(&mut f, 0.0);
        f.step(Event::GpsLost(true), 1.0);
        let mut requests = 1;
        let mut t = 1.0;
        while matches!(f.phase(), Phase::Requesting { .. }) {
            f.step(Event::ModeAck { accepted: false }, t + 0.05);
            t += 0.5;
            requests += f
                .step(Event::Tick, t)
                .iter()
                .filter(|c| **c == Command::RequestControl)
                .count();
            assert!(t < 10.0);
        }
        assert_eq!(requests, 5);
        assert_eq!(f.phase(), Phase::Yielded);
    }

    #[test]
    fn a_pilot_mode_change_yields_and_is_never_overridden_in_that_flight() {
        let mut f = ready_fsm(FsmConfig::default());
        flying(&mut f, 0.0);
        f.step(Event::GpsLost(true), 1.0);
        f.step(
            Event::Vehicle {
                armed: true,
                airborne: true,
                mode: Mode::Control,
            },
            1.2,
        );
        // Within the grace, an old-mode heartbeat is ignored.
        assert!(!has(&flying(&mut f, 1.5), &Command::StopHoming));
        let c = flying(&mut f, 5.0);
        assert!(
            has(&c, &Command::StopHoming) && has(&c, &Command::HoldSetpoints(false)),
            "{c:?}"
        );
        assert_eq!(f.phase(), Phase::Yielded);
        // GPS flickers, still lost: no new takeover in this flight.
        f.step(Event::GpsLost(false), 6.0);
        let c = f.step(Event::GpsLost(true), 7.0);
        assert!(!has(&c, &Command::RequestControl));
        // Landed and disarmed: a new flight may be taken over again.
        f.step(
            Event::Vehicle {
                armed: false,
                airborne: false,
                mode: OTHER,
            },
            60.0,
        );
        assert_eq!(f.phase(), Phase::Monitoring);
        assert!(has(&flying(&mut f, 70.0), &Command::RequestControl));
    }

    #[test]
    fn at_home_and_on_gps_recovery() {
        let mut f = ready_fsm(FsmConfig::default());
        flying(&mut f, 0.0);
        f.step(Event::GpsLost(true), 1.0);
        f.step(
            Event::Vehicle {
                armed: true,
                airborne: true,
                mode: Mode::Control,
            },
            1.2,
        );
        let c = f.step(Event::ArrivedHome, 50.0);
        assert!(has(&c, &Command::HandBack(HandBackMode::Land)), "{c:?}");
        let mut f = ready_fsm(FsmConfig {
            on_gps_recovery: OnGpsRecovery::Rtl,
            ..FsmConfig::default()
        });
        flying(&mut f, 0.0);
        f.step(Event::GpsLost(true), 1.0);
        f.step(
            Event::Vehicle {
                armed: true,
                airborne: true,
                mode: Mode::Control,
            },
            1.2,
        );
        let c = f.step(Event::GpsLost(false), 20.0);
        assert!(
            has(&c, &Command::HandBack(HandBackMode::Rtl)) && has(&c, &Command::StopHoming),
            "{c:?}"
        );
        assert_eq!(f.phase(), Phase::HandedBack);
    }
}
