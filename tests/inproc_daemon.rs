//! The daemon in-process, on a paused tokio clock, against a simulated PX4 over an in-memory
//! link: the timing rules of the autopilot contract (takeover latency, the setpoint stream,
//! braking on a quiet position source, yielding to a pilot, an offboard-loss failsafe)
//! checked in simulated time, so that a loaded machine cannot make them pass or fail.
//!
//! The simulated autopilot is modelled on the facts in `AUTOPILOT-FACTS.md` and on the
//! pymavlink fake (`sitl/`). PX4: custom modes main << 16 | sub << 24; OFFBOARD accepted only
//! while setpoints arrive; `COM_OF_LOSS_T` 1 s without a setpoint in OFFBOARD runs the loss
//! action (LAND here: no GPS). ArduCopter: modes by number, GUIDED taken at once, a velocity
//! target timing out after GUID_TIMEOUT, EKF source sets. Both: the GPS cut is GPS_RAW_INT
//! fix type 0, HEARTBEAT at 1 Hz. Its kinematics are a first-order velocity response
//! (0.4 s), enough for timing, not for flight quality (the SITL tests fly the real PX4 and
//! ArduPilot for that).

use homeward::daemon::config;
use homeward::daemon::estimator::{SitlOdometry, SitlOdometryConfig, TruthSample};
use homeward::daemon::link::{Link, MemoryPeer};
use homeward::daemon::run::run_with;
use homeward::planner::EnuM;
use homeward::position::{Output, PositionSource};
use mavlink::MavHeader;
use mavlink::dialects::ardupilotmega::{
    COMMAND_ACK_DATA, EXTENDED_SYS_STATE_DATA, GLOBAL_POSITION_INT_DATA, GPS_RAW_INT_DATA,
    GpsFixType, HEARTBEAT_DATA, HOME_POSITION_DATA, LOCAL_POSITION_NED_DATA, MavAutopilot, MavCmd,
    MavLandedState, MavMessage, MavModeFlag, MavParamType, MavResult, MavState, MavType,
    MavVtolState, PARAM_VALUE_DATA, TIMESYNC_DATA,
};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::time::Instant;

const HOME_LAT_DEG: f64 = 47.397_742;
const HOME_LON_DEG: f64 = 8.545_594;
const HOME_ALT_M: f64 = 488.0;
const EARTH_R_M: f64 = 6_378_137.0;

const fn px4_mode(main: u32, sub: u32) -> u32 {
    (main << 16) | (sub << 24)
}
const TAKEOFF: u32 = px4_mode(4, 2);
const LOITER: u32 = px4_mode(4, 3);
const MISSION: u32 = px4_mode(4, 4);
const LAND: u32 = px4_mode(4, 6);
const OFFBOARD: u32 = px4_mode(6, 0);
const POSCTL: u32 = px4_mode(3, 0);

/// PX4's COM_OF_LOSS_T default, seconds.
const OFFBOARD_LOSS_S: f64 = 1.0;

/// ArduCopter's GUID_TIMEOUT default, seconds.
const GUID_TIMEOUT_S: f64 = 3.0;

/// Which autopilot the simulation stands for.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
enum Ap {
    #[default]
    Px4,
    /// ArduCopter: modes by number (AUTO 3, GUIDED 4, LOITER 5, LAND 9), GUIDED taken without
    /// a setpoint stream, no offboard-loss failsafe (a velocity target times out after
    /// GUID_TIMEOUT 3 s), EKF source sets (MAV_CMD_SET_EKF_SOURCE_SET).
    ArduPilot,
}

/// A flight phase of the simulation, whatever the autopilot calls it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    Takeoff,
    Loiter,
    Mission,
    Land,
    Control,
    Pilot,
}

impl Ap {
    fn custom_mode(self, p: Phase) -> u32 {
        match (self, p) {
            (Self::Px4, Phase::Takeoff) => TAKEOFF,
            (Self::Px4, Phase::Loiter) => LOITER,
            (Self::Px4, Phase::Mission) => MISSION,
            (Self::Px4, Phase::Land) => LAND,
            (Self::Px4, Phase::Control) => OFFBOARD,
            (Self::Px4, Phase::Pilot) => POSCTL,
            // ArduCopter's AUTO flies the take-off item and the mission.
            (Self::ArduPilot, Phase::Takeoff | Phase::Mission) => 3,
            (Self::ArduPilot, Phase::Loiter | Phase::Pilot) => 5,
            (Self::ArduPilot, Phase::Land) => 9,
            (Self::ArduPilot, Phase::Control) => 4,
        }
    }

    /// DO_SET_MODE's param2/param3 as the daemon sends them (mav.rs).
    fn decode(self, p2: f32, p3: f32) -> Option<Phase> {
        match (self, p2 as u32, p3 as u32) {
            (Self::Px4, 6, _) => Some(Phase::Control),
            (Self::Px4, 4, 6) | (Self::ArduPilot, 9, _) => Some(Phase::Land),
            (Self::Px4, 4, 3) | (Self::ArduPilot, 5, _) => Some(Phase::Loiter),
            (Self::ArduPilot, 4, _) => Some(Phase::Control),
            _ => None,
        }
    }
}

/// What the test scripts, in simulated seconds from the start.
#[derive(Debug, Clone, Default)]
struct Script {
    /// The autopilot.
    ap: Ap,
    /// Mission waypoints (east, north), flown at 5 m/s after a take-off to 30 m.
    mission: Vec<[f64; 2]>,
    /// GPS_RAW_INT fix type 0 from here on.
    gps_cut_s: Option<f64>,
    /// Take off at all (false: armed on the ground).
    take_off: bool,
    /// The position source goes quiet from here on (the camera died).
    source_quiet_s: Option<f64>,
    /// ... and speaks again from here (the camera back).
    source_back_s: Option<f64>,
    /// A pilot's mode change to POSCTL here (an RC switch).
    pilot_posctl_s: Option<f64>,
    /// Both directions of the link dead over [from, to) (a radio drop).
    link_down: Option<(f64, f64)>,
    /// Stop the daemon here (SIGTERM).
    stop_s: f64,
    /// The autopilot lands by itself here (its own LAND, as at a mission's end).
    land_s: Option<f64>,
    /// Stays armed on the ground after a touchdown (no auto-disarm).
    stay_armed: bool,
    /// Kill the daemon at the first time (its future dropped mid-flight, as `kill -9`: no
    /// hand-back) and start a new one on the same state directory at the second.
    kill_restart_s: Option<(f64, f64)>,
    /// The position source makes no fix during the outage until this long after the vehicle
    /// first came within [`OVER_HOME_M`] of home (`INFINITY`: none at all); `None`: fixes as
    /// the odometry makes them (near the mapped path, every second).
    fix_delay_over_home_s: Option<f64>,
    /// `homing.descend_to_m` (`None`: the daemon's default, 3 m).
    descend_to_m: Option<f64>,
}

/// Within this distance of home (metres, the truth) the vehicle is over home for the tests.
const OVER_HOME_M: f64 = 2.0;

/// What the simulated PX4 saw, for the assertions.
#[derive(Debug, Default)]
struct Log {
    /// (t_s, phase) at each mode change, with why.
    modes: Vec<(f64, Phase, &'static str)>,
    /// DO_SET_MODE requests: (t_s, phase asked for, result).
    set_mode: Vec<(f64, Option<Phase>, MavResult)>,
    /// MAV_CMD_SET_EKF_SOURCE_SET: (t_s, set).
    source_sets: Vec<(f64, u8)>,
    /// Setpoints: (t_s, phase at the time, velocity north/east/down or None for a position one).
    setpoints: Vec<(f64, Phase, Option<[f32; 3]>)>,
    /// True state every 0.1 s: (t_s, east, north, up, ground speed).
    track: Vec<(f64, f64, f64, f64, f64)>,
    /// Touchdown (t_s, east, north).
    touchdown: Option<(f64, f64, f64)>,
    /// HEARTBEATs sent: (t_s, phase).
    heartbeats: Vec<(f64, Phase)>,
    /// VISION_POSITION_ESTIMATE received: t_s.
    vision: Vec<f64>,
}

impl Log {
    fn first_mode(&self, mode: Phase, after_s: f64) -> Option<f64> {
        self.modes
            .iter()
            .find(|(t, m, _)| *m == mode && *t >= after_s)
            .map(|m| m.0)
    }

    fn speed_at(&self, t_s: f64) -> f64 {
        self.track
            .iter()
            .find(|r| r.0 >= t_s)
            .map_or(f64::NAN, |r| r.4)
    }

    fn offboard_requests_after(&self, t_s: f64) -> usize {
        self.set_mode
            .iter()
            .filter(|r| r.0 > t_s && r.1 == Some(Phase::Control))
            .count()
    }

    /// When the vehicle first came within [`OVER_HOME_M`] of home after `t_s` (the truth).
    fn over_home_after(&self, t_s: f64) -> Option<f64> {
        self.track
            .iter()
            .find(|r| r.0 >= t_s && r.1.hypot(r.2) <= OVER_HOME_M)
            .map(|r| r.0)
    }

    fn land_request_after(&self, t_s: f64) -> Option<f64> {
        self.set_mode
            .iter()
            .find(|r| r.0 >= t_s && r.1 == Some(Phase::Land))
            .map(|r| r.0)
    }
}

/// The vehicle's truth the scripted position source reads (it stands for the camera).
#[derive(Debug, Default)]
struct Shared {
    position: EnuM,
    quiet: bool,
}

/// The simulation-only odometry source on the simulated vehicle's truth, silenced on cue.
struct ScriptedSource {
    inner: SitlOdometry,
    shared: Arc<Mutex<Shared>>,
    /// See [`Script::fix_delay_over_home_s`].
    fix_delay_over_home_s: Option<f64>,
    /// While fixes are withheld: the distance moved since the outage's start, metres ...
    since_fix_m: f64,
    /// ... the truth at the last poll ...
    last: Option<EnuM>,
    /// ... and when the vehicle first came over home in this outage (daemon s).
    over_home_s: Option<f64>,
    in_outage: bool,
}

impl ScriptedSource {
    /// Fixes withheld as scripted: they become estimates with the distance since the outage's
    /// start, until the scripted delay over home has passed (then the next output is a fix).
    fn withhold(&mut self, now_s: f64, position: EnuM, out: Vec<Output>) -> Vec<Output> {
        let Some(delay_s) = self.fix_delay_over_home_s else {
            return out;
        };
        if let Some(last) = self.last.replace(position) {
            self.since_fix_m += last.dist(position);
        }
        if self.in_outage && position.norm() <= OVER_HOME_M && self.over_home_s.is_none() {
            self.over_home_s = Some(now_s);
        }
        if self.over_home_s.is_some_and(|s| now_s - s >= delay_s) {
            self.fix_delay_over_home_s = None;
            return out
                .into_iter()
                .map(|(Output::Estimate(mut e) | Output::Fix(mut e))| {
                    e.since_fix_m = 0.0;
                    Output::Fix(e)
                })
                .collect();
        }
        out.into_iter()
            .map(|(Output::Estimate(mut e) | Output::Fix(mut e))| {
                e.since_fix_m = self.since_fix_m;
                Output::Estimate(e)
            })
            .collect()
    }
}

impl PositionSource for ScriptedSource {
    fn name(&self) -> &'static str {
        "scripted (test)"
    }
    fn set_map(&mut self, points: &[EnuM]) {
        self.inner.set_map(points);
    }
    fn begin_outage(&mut self, at: EnuM, at_time_s: f64, now_s: f64) {
        self.since_fix_m = 0.0;
        self.last = None;
        self.in_outage = true;
        self.inner.begin_outage(at, at_time_s, now_s);
    }
    fn end_outage(&mut self) {
        self.in_outage = false;
        self.inner.end_outage();
    }
    fn poll(&mut self, now_s: f64) -> Vec<Output> {
        let (position, quiet) = match self.shared.lock() {
            Ok(s) => (s.position, s.quiet),
            Err(_) => return Vec::new(),
        };
        if quiet {
            return Vec::new();
        }
        self.inner.on_truth(TruthSample {
            time_s: now_s,
            position,
        });
        let out = self.inner.poll(now_s);
        self.withhold(now_s, position, out)
    }
}

struct Px4Sim {
    script: Script,
    start: Instant,
    east_m: f64,
    north_m: f64,
    up_m: f64,
    vel: [f64; 3],
    armed: bool,
    landed: bool,
    mode: Phase,
    wp: usize,
    /// Last setpoint: (t_s, velocity ENU-up or a position north/east).
    setpoint: Option<(f64, Target)>,
    landed_at_s: Option<f64>,
    /// ArduPilot's EKF source set.
    source_set: u8,
    log: Log,
    seq: u8,
}

#[derive(Debug, Clone, Copy)]
enum Target {
    Velocity([f64; 3]),
    /// North, east, down (the local frame's origin at home).
    Position([f64; 3]),
}

impl Px4Sim {
    fn new(script: Script) -> Self {
        Self {
            script,
            start: Instant::now(),
            east_m: 0.0,
            north_m: 0.0,
            up_m: 0.0,
            vel: [0.0; 3],
            armed: true,
            landed: true,
            mode: Phase::Loiter,
            wp: 0,
            setpoint: None,
            landed_at_s: None,
            source_set: 1,
            log: Log::default(),
            seq: 0,
        }
    }

    fn t(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }

    fn set_mode(&mut self, mode: Phase, why: &'static str) {
        if mode != self.mode {
            self.mode = mode;
            let t = self.t();
            self.log.modes.push((t, mode, why));
        }
    }

    fn link_up(&self, t: f64) -> bool {
        self.script
            .link_down
            .is_none_or(|(a, b)| !(a..b).contains(&t))
    }

    fn gps_ok(&self, t: f64) -> bool {
        self.script.gps_cut_s.is_none_or(|c| t < c)
    }

    fn send(&mut self, peer: &MemoryPeer, msg: MavMessage) {
        if !self.link_up(self.t()) {
            return;
        }
        self.seq = self.seq.wrapping_add(1);
        let h = MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: self.seq,
        };
        let _ = peer.to_daemon.send((h, msg));
    }

    fn on_daemon(&mut self, peer: &MemoryPeer, msg: MavMessage) {
        let t = self.t();
        if !self.link_up(t) {
            return;
        }
        match msg {
            MavMessage::VISION_POSITION_ESTIMATE(_) => self.log.vision.push(t),
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(sp) => {
                let velocity_only = sp.type_mask.bits() & 0b111 == 0b111;
                let target = if velocity_only {
                    Target::Velocity([f64::from(sp.vy), f64::from(sp.vx), -f64::from(sp.vz)])
                } else {
                    Target::Position([f64::from(sp.x), f64::from(sp.y), f64::from(sp.z)])
                };
                self.setpoint = Some((t, target));
                let v = velocity_only.then_some([sp.vx, sp.vy, sp.vz]);
                self.log.setpoints.push((t, self.mode, v));
            }
            MavMessage::COMMAND_LONG(c) => {
                let result = match c.command {
                    MavCmd::MAV_CMD_DO_SET_MODE => {
                        let wanted = self.script.ap.decode(c.param2, c.param3);
                        // PX4 refuses OFFBOARD without a setpoint stream; ArduCopter takes
                        // GUIDED at once (it holds until a target comes).
                        let streaming = self
                            .setpoint
                            .is_some_and(|(ts, _)| t - ts < OFFBOARD_LOSS_S);
                        let r = match wanted {
                            None => MavResult::MAV_RESULT_UNSUPPORTED,
                            Some(Phase::Control) if self.script.ap == Ap::Px4 && !streaming => {
                                MavResult::MAV_RESULT_TEMPORARILY_REJECTED
                            }
                            Some(m) => {
                                self.set_mode(m, "DO_SET_MODE");
                                MavResult::MAV_RESULT_ACCEPTED
                            }
                        };
                        self.log.set_mode.push((t, wanted, r));
                        r
                    }
                    MavCmd::MAV_CMD_SET_EKF_SOURCE_SET if self.script.ap == Ap::ArduPilot => {
                        self.source_set = c.param1 as u8;
                        self.log.source_sets.push((t, self.source_set));
                        MavResult::MAV_RESULT_ACCEPTED
                    }
                    _ => MavResult::MAV_RESULT_ACCEPTED,
                };
                self.send(
                    peer,
                    MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                        command: c.command,
                        result,
                        ..Default::default()
                    }),
                );
            }
            MavMessage::PARAM_REQUEST_READ(p) => {
                // The vision set-up each autopilot's docs ask for. PX4 sends integers in the
                // bytewise encoding, ArduPilot casts everything to float.
                let name: String = p
                    .param_id
                    .as_slice()
                    .iter()
                    .take_while(|b| **b != 0)
                    .map(|b| char::from(*b))
                    .collect();
                let value = match (self.script.ap, name.as_str()) {
                    (Ap::Px4, "EKF2_EV_CTRL") => {
                        Some((f32::from_bits(1), MavParamType::MAV_PARAM_TYPE_INT32))
                    }
                    (Ap::ArduPilot, "VISO_TYPE" | "EK3_SRC2_POSZ" | "EK3_SRC2_YAW") => {
                        Some((1.0, MavParamType::MAV_PARAM_TYPE_INT8))
                    }
                    (Ap::ArduPilot, "EK3_SRC2_POSXY") => {
                        Some((6.0, MavParamType::MAV_PARAM_TYPE_INT8))
                    }
                    (Ap::ArduPilot, "EK3_SRC2_VELXY") => {
                        Some((0.0, MavParamType::MAV_PARAM_TYPE_INT8))
                    }
                    (Ap::ArduPilot, "VISO_DELAY_MS") => {
                        Some((100.0, MavParamType::MAV_PARAM_TYPE_INT16))
                    }
                    _ => None,
                };
                if let Some((param_value, param_type)) = value {
                    let mut id = [0u8; 16];
                    for (d, b) in id.iter_mut().zip(name.bytes()) {
                        *d = b;
                    }
                    self.send(
                        peer,
                        MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
                            param_value,
                            param_count: 1,
                            param_index: 0,
                            param_id: id.into(),
                            param_type,
                        }),
                    );
                }
            }
            MavMessage::TIMESYNC(ts) if ts.tc1 == 0 => {
                let now_ns = (t * 1e9) as i64;
                self.send(
                    peer,
                    MavMessage::TIMESYNC(TIMESYNC_DATA {
                        tc1: now_ns,
                        ts1: ts.ts1,
                        ..Default::default()
                    }),
                );
            }
            _ => {}
        }
    }

    /// One 20 ms physics step.
    fn step(&mut self, dt: f64) {
        let t = self.t();
        if self.script.pilot_posctl_s.is_some_and(|p| t >= p) && self.mode != Phase::Pilot {
            self.script.pilot_posctl_s = None;
            self.set_mode(Phase::Pilot, "pilot");
        }
        if self.script.land_s.is_some_and(|l| t >= l) {
            self.script.land_s = None;
            self.set_mode(Phase::Land, "scripted land");
        }
        if self.script.ap == Ap::Px4
            && self.mode == Phase::Control
            && self.setpoint.is_none_or(|(ts, _)| t - ts > OFFBOARD_LOSS_S)
        {
            self.set_mode(Phase::Land, "offboard loss (COM_OF_LOSS_T)");
        }
        if self.landed && self.mode == Phase::Loiter && self.script.take_off {
            self.script.take_off = false;
            self.landed = false;
            self.set_mode(Phase::Takeoff, "take-off");
        }
        let want: [f64; 3] = match self.mode {
            Phase::Takeoff => [0.0, 0.0, 2.0],
            Phase::Mission => match self.script.mission.get(self.wp) {
                Some(w) => {
                    let (de, dn) = (w[0] - self.east_m, w[1] - self.north_m);
                    let d = de.hypot(dn);
                    if d < 1.0 {
                        self.wp += 1;
                        [0.0, 0.0, 0.0]
                    } else {
                        let s = 5.0_f64.min(d) / d;
                        [de * s, dn * s, 0.0]
                    }
                }
                None => {
                    self.set_mode(Phase::Loiter, "mission done");
                    [0.0; 3]
                }
            },
            Phase::Control => match self.setpoint {
                // ArduCopter: a velocity target older than GUID_TIMEOUT (3 s) stops.
                Some((ts, Target::Velocity(_)))
                    if self.script.ap == Ap::ArduPilot && t - ts > GUID_TIMEOUT_S =>
                {
                    [0.0; 3]
                }
                Some((_, Target::Velocity(v))) => v,
                Some((_, Target::Position([n, e, down]))) => {
                    let (de, dn) = (e - self.east_m, n - self.north_m);
                    let d = de.hypot(dn).max(1e-9);
                    let s = (0.8 * d).min(5.0) / d;
                    // Vertical as PX4's MPC_Z_VEL_MAX_DN / _UP (1.5 / 3 m/s).
                    let up = (0.8 * (-down - self.up_m)).clamp(-1.5, 3.0);
                    [de * s, dn * s, up]
                }
                None => [0.0; 3],
            },
            Phase::Land => [0.0, 0.0, -1.0],
            _ => [0.0; 3],
        };
        if self.landed {
            self.vel = [0.0; 3];
            return;
        }
        let k = (dt / 0.4).min(1.0);
        for (v, w) in self.vel.iter_mut().zip(want) {
            *v += (w - *v) * k;
        }
        self.east_m += self.vel[0] * dt;
        self.north_m += self.vel[1] * dt;
        self.up_m += self.vel[2] * dt;
        if self.mode == Phase::Takeoff && self.up_m >= 30.0 {
            self.set_mode(Phase::Mission, "take-off done");
        }
        if self.up_m <= 0.0 && !self.landed {
            self.up_m = 0.0;
            self.landed = true;
            self.landed_at_s = Some(t);
            self.log.touchdown = Some((t, self.east_m, self.north_m));
        }
        if self.landed && !self.script.stay_armed && self.landed_at_s.is_some_and(|l| t - l > 2.0) {
            self.armed = false;
        }
    }

    fn telemetry(&mut self, peer: &MemoryPeer, tick: u64) {
        let t = self.t();
        let ms = (t * 1000.0) as u32;
        let lat = HOME_LAT_DEG + (self.north_m / EARTH_R_M).to_degrees();
        let lon = HOME_LON_DEG
            + (self.east_m / (EARTH_R_M * HOME_LAT_DEG.to_radians().cos())).to_degrees();
        if tick % 50 == 0 {
            let mut base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
            if self.armed {
                base |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
            }
            let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: self.script.ap.custom_mode(self.mode),
                mavtype: MavType::MAV_TYPE_QUADROTOR,
                autopilot: match self.script.ap {
                    Ap::Px4 => MavAutopilot::MAV_AUTOPILOT_PX4,
                    Ap::ArduPilot => MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
                },
                base_mode: base,
                system_status: MavState::MAV_STATE_ACTIVE,
                mavlink_version: 3,
            });
            self.send(peer, hb);
            self.log.heartbeats.push((t, self.mode));
            let home = MavMessage::HOME_POSITION(HOME_POSITION_DATA {
                latitude: (HOME_LAT_DEG * 1e7) as i32,
                longitude: (HOME_LON_DEG * 1e7) as i32,
                altitude: (HOME_ALT_M * 1e3) as i32,
                ..Default::default()
            });
            self.send(peer, home);
        }
        if tick % 10 == 0 {
            let ok = self.gps_ok(t);
            let gps = MavMessage::GPS_RAW_INT(GPS_RAW_INT_DATA {
                time_usec: (t * 1e6) as u64,
                lat: (lat * 1e7) as i32,
                lon: (lon * 1e7) as i32,
                alt: ((HOME_ALT_M + self.up_m) * 1e3) as i32,
                eph: if ok { 80 } else { u16::MAX },
                epv: if ok { 120 } else { u16::MAX },
                fix_type: if ok {
                    GpsFixType::GPS_FIX_TYPE_3D_FIX
                } else {
                    GpsFixType::GPS_FIX_TYPE_NO_FIX
                },
                satellites_visible: if ok { 12 } else { 0 },
                ..Default::default()
            });
            self.send(peer, gps);
        }
        if tick % 25 == 0 {
            let landed_state = if self.landed {
                MavLandedState::MAV_LANDED_STATE_ON_GROUND
            } else {
                MavLandedState::MAV_LANDED_STATE_IN_AIR
            };
            let s = MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
                vtol_state: MavVtolState::MAV_VTOL_STATE_MC,
                landed_state,
            });
            self.send(peer, s);
        }
        if tick % 5 == 0 {
            let g = MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
                time_boot_ms: ms,
                lat: (lat * 1e7) as i32,
                lon: (lon * 1e7) as i32,
                alt: ((HOME_ALT_M + self.up_m) * 1e3) as i32,
                relative_alt: (self.up_m * 1e3) as i32,
                vx: (self.vel[1] * 100.0) as i16,
                vy: (self.vel[0] * 100.0) as i16,
                vz: (-self.vel[2] * 100.0) as i16,
                hdg: 0,
            });
            self.send(peer, g);
            let l = MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                time_boot_ms: ms,
                x: self.north_m as f32,
                y: self.east_m as f32,
                z: -self.up_m as f32,
                vx: self.vel[1] as f32,
                vy: self.vel[0] as f32,
                vz: -self.vel[2] as f32,
            });
            self.send(peer, l);
            let speed = self.vel[0].hypot(self.vel[1]);
            self.log
                .track
                .push((t, self.east_m, self.north_m, self.up_m, speed));
        }
        if tick % 2 == 0 {
            let a = MavMessage::ATTITUDE(mavlink::dialects::ardupilotmega::ATTITUDE_DATA {
                time_boot_ms: ms,
                ..Default::default()
            });
            self.send(peer, a);
        }
    }
}

fn state_dir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("homeward-inproc-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// Flies `script` with the daemon in-process; returns what the simulated PX4 saw.
async fn fly(name: &str, script: Script) -> Log {
    let dir = state_dir(name);
    let mut text = format!(
        "[mapping]\nstate_dir = {:?}\n[homing]\nenabled = true\n",
        dir.display().to_string()
    );
    if let Some(h) = script.descend_to_m {
        text.push_str(&format!("descend_to_m = {h:?}\n"));
    }
    let cfg = match config::parse(&text) {
        Ok(c) => c,
        Err(e) => panic!("test config: {e:?}"),
    };
    let header = MavHeader {
        system_id: 1,
        component_id: 191,
        sequence: 0,
    };
    let (link, mut peer) = Link::in_memory(header, (1, 1));
    let shared = Arc::new(Mutex::new(Shared::default()));
    let fix_delay_over_home_s = script.fix_delay_over_home_s;
    let source = |shared: &Arc<Mutex<Shared>>| -> Box<dyn PositionSource> {
        Box::new(ScriptedSource {
            inner: SitlOdometry::new(SitlOdometryConfig {
                heading_error_rad: 2.0_f64.to_radians(),
                scale_error: 0.01,
                reloc_radius_m: 5.0,
                fix_noise_m: 0.3,
                fix_interval_s: 1.0,
                seed: 7,
            }),
            shared: shared.clone(),
            fix_delay_over_home_s,
            since_fix_m: 0.0,
            last: None,
            over_home_s: None,
            in_outage: false,
        })
    };
    let first_source = source(&shared);
    let second_source = source(&shared);
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let (peer_tx, mut peer_rx) = tokio::sync::mpsc::unbounded_channel::<MemoryPeer>();
    let stop_s = script.stop_s;
    let quiet_s = script.source_quiet_s;
    let back_s = script.source_back_s;
    let kill_restart_s = script.kill_restart_s;
    let vehicle = async move {
        let mut sim = Px4Sim::new(script);
        let mut tick = tokio::time::interval(Duration::from_millis(20));
        let mut n: u64 = 0;
        let mut stop = Some(stop_tx);
        let mut gone = false;
        loop {
            tokio::select! {
                _ = tick.tick() => {
                    sim.step(0.02);
                    sim.telemetry(&peer, n);
                    n += 1;
                    let t = sim.t();
                    if let Ok(mut s) = shared.lock() {
                        s.position = EnuM::new(sim.east_m, sim.north_m);
                        s.quiet = quiet_s.is_some_and(|q| t >= q)
                            && !back_s.is_some_and(|b| t >= b);
                    }
                    if t >= stop_s {
                        if let Some(s) = stop.take() {
                            let _ = s.send(());
                        }
                    }
                    if t >= stop_s + 5.0 {
                        return sim.log;
                    }
                }
                m = peer.from_daemon.recv(), if !gone => match m {
                    Some((_, msg)) => sim.on_daemon(&peer, msg),
                    // The daemon is gone; the flight goes on (a restarted one connects anew).
                    None => gone = true,
                },
                Some(p) = peer_rx.recv() => {
                    peer = p;
                    gone = false;
                }
            }
        }
    };
    let stop = async move {
        let _ = stop_rx.await;
    };
    let daemon = async move {
        let Some((kill_s, restart_s)) = kill_restart_s else {
            drop(peer_tx);
            return run_with(cfg, link, Some(first_source), stop).await;
        };
        let start = Instant::now();
        let first = run_with(
            cfg.clone(),
            link,
            Some(first_source),
            std::future::pending(),
        );
        tokio::select! {
            r = first => return r,
            () = tokio::time::sleep_until(start + Duration::from_secs_f64(kill_s)) => {}
        }
        tokio::time::sleep_until(start + Duration::from_secs_f64(restart_s)).await;
        let (link, peer) = Link::in_memory(header, (1, 1));
        let _ = peer_tx.send(peer);
        drop(peer_tx);
        run_with(cfg, link, Some(second_source), stop).await
    };
    let (result, log) = tokio::join!(daemon, vehicle);
    if let Err(e) = result {
        panic!("daemon: {e:#}");
    }
    let _ = std::fs::remove_dir_all(&dir);
    eprintln!(
        "[{name}] modes {:?}; set_mode {:?}; {} setpoints; touchdown {:?}",
        log.modes,
        log.set_mode,
        log.setpoints.len(),
        log.touchdown
    );
    log
}

/// Out 150 m north and 60 m east, GPS cut near the far end.
fn mission_script(ap: Ap) -> Script {
    Script {
        ap,
        mission: vec![[0.0, 150.0], [60.0, 150.0]],
        take_off: true,
        gps_cut_s: Some(40.0),
        stop_s: 160.0,
        ..Script::default()
    }
}

/// The setpoints while in control, and their gaps sorted.
/// No VISION_POSITION_ESTIMATE after `t_s`.
fn assert_nothing_fed_after(log: &Log, t_s: f64) {
    let fed: Vec<_> = log.vision.iter().filter(|&&t| t > t_s).collect();
    assert!(
        fed.is_empty(),
        "{} estimates fed after {t_s} s, from {:?}",
        fed.len(),
        fed.first()
    );
}

fn control_gaps(log: &Log, from_s: f64) -> (usize, Vec<f64>) {
    let t: Vec<f64> = log
        .setpoints
        .iter()
        .filter(|s| s.0 >= from_s && s.1 == Phase::Control)
        .map(|s| s.0)
        .collect();
    let mut gaps: Vec<f64> = t.windows(2).map(|w| w[1] - w[0]).collect();
    gaps.sort_by(f64::total_cmp);
    (t.len(), gaps)
}

async fn takes_control_within_the_debounce_streams_setpoints_and_lands_home(ap: Ap) {
    let script = mission_script(ap);
    let cut = script.gps_cut_s.unwrap_or(f64::NAN);
    let log = fly(&format!("home-{ap:?}"), script).await;
    // Debounce 0.5 s, GPS_RAW_INT every 0.2 s, (PX4) the hold stream before the request.
    let taken = log.first_mode(Phase::Control, cut);
    assert!(
        taken.is_some_and(|t| t - cut <= 1.0),
        "in control at {taken:?}, GPS cut at {cut}: {:?}",
        log.set_mode
    );
    let taken = taken.unwrap_or_default();
    let (n, gaps) = control_gaps(&log, taken);
    assert!(n > 100, "{n} setpoints in control");
    let p99 = gaps[(gaps.len() * 99) / 100 - 1];
    let worst = gaps.last().copied().unwrap_or_default();
    // The stream at 20 Hz (50 ms).
    assert!(
        p99 <= 0.075 && worst <= 0.5,
        "setpoint gap p99 {p99:.3} s, worst {worst:.3} s"
    );
    assert!(
        !log.modes.iter().any(|m| m.2.starts_with("offboard loss")),
        "{:?}",
        log.modes
    );
    if ap == Ap::ArduPilot {
        // The vision source set for the homing and the LAND over home (the feed goes on:
        // it lands on vision), set 1 again once on the ground.
        let td = log.touchdown.map_or(f64::NAN, |t| t.0);
        let sets: Vec<u8> = log.source_sets.iter().map(|s| s.1).collect();
        assert_eq!(sets, [2, 1], "{:?}", log.source_sets);
        assert!(log.source_sets[0].0 - taken <= 0.2, "{:?}", log.source_sets);
        assert!(
            log.source_sets[1].0 >= td,
            "set 1 before the touchdown at {td}: {:?}",
            log.source_sets
        );
    }
    let (t_td, e, n) = log.touchdown.unwrap_or((f64::NAN, f64::NAN, f64::NAN));
    assert!(
        e.hypot(n) <= 3.0,
        "touched down at ({e:.1}, {n:.1}) at {t_td:.1} s; modes {:?}",
        log.modes
    );
    // Fixes near the mapped path all the way home: the LAND waits for no other, only for
    // the descent over home to homing.descend_to_m (3 m) from the homing height (30 m, at
    // the model's 1.5 m/s: 18 s and the slow-down).
    let over = log.over_home_after(cut);
    let land = over.and_then(|t| log.land_request_after(t));
    assert!(
        over.zip(land).is_some_and(|(o, l)| l - o <= 3.0 + 24.0),
        "over home at {over:?}, LAND asked at {land:?}; {:?}",
        log.set_mode
    );
    let up_at_land = land
        .and_then(|l| log.track.iter().find(|p| p.0 >= l))
        .map(|p| p.3);
    assert!(
        up_at_land.is_some_and(|h| h <= 3.0 + 0.8),
        "LAND asked {up_at_land:?} m above home"
    );
}

async fn a_quiet_position_source_flies_on_a_second_brakes_and_lands_after_two(ap: Ap) {
    let mut script = mission_script(ap);
    let quiet = 50.0;
    script.source_quiet_s = Some(quiet);
    let log = fly(&format!("quiet-{ap:?}"), script).await;
    assert!(
        log.first_mode(Phase::Control, 40.0)
            .is_some_and(|t| t < quiet),
        "{:?}",
        log.modes
    );
    // Cruise before the silence and on through its first second (the last estimate carried
    // forward by the autopilot's local position), brake setpoints (zero velocity) from 1 s.
    assert!(
        log.speed_at(quiet - 0.1) > 3.0,
        "{:.1} m/s before",
        log.speed_at(quiet - 0.1)
    );
    assert!(
        log.speed_at(quiet + 0.7) > 3.0,
        "{:.1} m/s 0.7 s into the silence",
        log.speed_at(quiet + 0.7)
    );
    let late: Vec<_> = log
        .setpoints
        .iter()
        .filter(|s| s.0 > quiet + 1.1 && s.1 == Phase::Control)
        .collect();
    assert!(!late.is_empty(), "no setpoints after the silence");
    assert!(
        late.iter()
            .all(|s| s.2.is_some_and(|v| v[0].hypot(v[1]) < 1e-3)),
        "not braking: {:?}",
        &late[..late.len().min(5)]
    );
    assert!(
        log.speed_at(quiet + 1.8) < 1.0,
        "{:.1} m/s 1.8 s after",
        log.speed_at(quiet + 1.8)
    );
    // LAND asked for within 2 s (+ a control period) of the last estimate.
    let land = log.land_request_after(quiet);
    assert!(
        land.is_some_and(|t| t - quiet <= 2.2),
        "LAND at {land:?} for a source quiet at {quiet}"
    );
    if ap == Ap::ArduPilot {
        // Back on source set 1 once the feed is 1 s stale, before the LAND.
        let back = log.source_sets.iter().find(|s| s.0 > quiet && s.1 == 1);
        assert!(
            back.is_some_and(|s| s.0 - quiet <= 1.2 && land.is_some_and(|l| s.0 <= l)),
            "source sets {:?}, LAND at {land:?}",
            log.source_sets
        );
    }
}

/// The camera dies mid-homing (the daemon hands back: LAND, the feed stopped, ArduPilot on
/// source set 1), the daemon is killed during that landing and restarted, and the camera is
/// back. The restarted daemon must keep the hand-back as it was: no estimates, ArduPilot
/// not back on source set 2 (its LAND would then fly on an odometry that started again from
/// nowhere).
async fn a_hand_back_with_the_feed_stopped_stays_so_across_a_restart(ap: Ap) {
    let mut script = mission_script(ap);
    let (quiet, kill_s, back, restart_s) = (50.0, 53.0, 54.0, 55.0);
    script.source_quiet_s = Some(quiet);
    script.source_back_s = Some(back);
    script.kill_restart_s = Some((kill_s, restart_s));
    script.stop_s = 100.0;
    let log = fly(&format!("handback-restart-{ap:?}"), script).await;
    let land = log.land_request_after(quiet);
    assert!(
        land.is_some_and(|t| t < kill_s),
        "LAND at {land:?}, before the kill at {kill_s}"
    );
    // (ArduPilot's pre-outage echo of its own position may run until the restarted daemon
    // has seen the GPS lost: a second.)
    assert_nothing_fed_after(&log, restart_s + 2.0);
    assert!(
        !log.source_sets.iter().any(|s| s.0 > restart_s && s.1 == 2),
        "source set 2 after the restart: {:?}",
        log.source_sets
    );
    assert_eq!(
        log.offboard_requests_after(restart_s),
        0,
        "{:?}",
        log.set_mode
    );
}

async fn a_pilot_mode_change_ends_the_setpoints_at_once_and_for_good(ap: Ap) {
    let mut script = mission_script(ap);
    let pilot = 48.0;
    script.pilot_posctl_s = Some(pilot);
    let log = fly(&format!("pilot-{ap:?}"), script).await;
    assert!(
        log.first_mode(Phase::Control, 40.0)
            .is_some_and(|t| t < pilot),
        "{:?}",
        log.modes
    );
    // HEARTBEAT at 1 Hz: the daemon learns of the switch from the first one that shows it.
    let seen = log
        .heartbeats
        .iter()
        .find(|h| h.0 >= pilot && h.1 == Phase::Pilot)
        .map_or(f64::NAN, |h| h.0);
    assert!(seen - pilot <= 1.0, "pilot's mode in a HEARTBEAT at {seen}");
    let after: Vec<_> = log.setpoints.iter().filter(|s| s.0 > seen + 0.1).collect();
    assert!(
        after.is_empty(),
        "{} setpoints after the pilot's switch, first {:?}",
        after.len(),
        after.first()
    );
    assert!(
        !log.set_mode.iter().any(|r| r.0 > seen + 0.1),
        "mode commands after the pilot took over: {:?}",
        log.set_mode
    );
}

async fn a_daemon_stopped_while_homing_hands_back_with_land_before_it_exits(ap: Ap) {
    let mut script = mission_script(ap);
    script.stop_s = 50.0;
    let log = fly(&format!("stop-{ap:?}"), script).await;
    assert!(
        log.first_mode(Phase::Control, 40.0)
            .is_some_and(|t| t < 50.0),
        "{:?}",
        log.modes
    );
    let land = log
        .set_mode
        .iter()
        .find(|r| r.0 >= 50.0 && r.1 == Some(Phase::Land));
    assert!(
        land.is_some_and(|r| r.0 - 50.0 <= 0.1 && r.2 == MavResult::MAV_RESULT_ACCEPTED),
        "LAND at stop: {:?}",
        log.set_mode
    );
    if ap == Ap::ArduPilot {
        assert!(
            log.source_sets
                .last()
                .is_some_and(|s| s.1 == 1 && s.0 >= 50.0),
            "{:?}",
            log.source_sets
        );
    }
    assert!(
        !log.modes.iter().any(|m| m.2.starts_with("offboard loss")),
        "{:?}",
        log.modes
    );
    assert!(
        !log.setpoints.iter().any(|s| s.0 > 50.1),
        "setpoints after the stop"
    );
}

/// `kill -9` 2.5 s into the homing, restarted 2 s later (systemd's restart), GPS still lost,
/// the vehicle still near the map. PX4 has left OFFBOARD by then (offboard loss: its own
/// LAND); ArduCopter still holds in GUIDED. The restarted daemon must never take control
/// back: on PX4 it sends no mode command at all, on ArduPilot it hands back (source set 1,
/// LAND), since nobody flies the vehicle otherwise. Both land and disarm.
async fn a_daemon_killed_in_control_never_takes_control_back_after_its_restart(ap: Ap) {
    let mut script = mission_script(ap);
    let (kill_s, restart_s) = (43.0, 45.0);
    script.kill_restart_s = Some((kill_s, restart_s));
    script.stop_s = 100.0;
    let log = fly(&format!("restart-{ap:?}"), script).await;
    assert!(
        log.first_mode(Phase::Control, 40.0)
            .is_some_and(|t| t < kill_s),
        "not in control before the kill: {:?}",
        log.modes
    );
    assert_eq!(
        log.offboard_requests_after(restart_s),
        0,
        "control requested after the restart: {:?}",
        log.set_mode
    );
    assert!(
        !log.setpoints
            .iter()
            .any(|s| s.0 > restart_s && s.1 == Phase::Control),
        "setpoints in the control mode after the restart"
    );
    match ap {
        Ap::Px4 => {
            let loss = log.modes.iter().find(|m| m.2.starts_with("offboard loss"));
            assert!(
                loss.is_some_and(|m| (kill_s..restart_s).contains(&m.0)),
                "PX4's offboard loss: {:?}",
                log.modes
            );
            assert!(
                !log.set_mode.iter().any(|r| r.0 > restart_s),
                "mode commands into PX4's failsafe: {:?}",
                log.set_mode
            );
            // Nor estimates: fed, they keep PX4's position valid, and its Hold (the offboard
            // loss's) goes on instead of its no-aid failsafe's landing (fake SITL under load,
            // 2026-12-22: Hold for the 13 s to the end of the flight).
            assert_nothing_fed_after(&log, restart_s);
        }
        Ap::ArduPilot => {
            let land = log.land_request_after(restart_s);
            assert!(
                land.is_some_and(|t| t - restart_s <= 2.0),
                "LAND after the restart: {:?}",
                log.set_mode
            );
            let set1 = log.source_sets.iter().find(|s| s.0 >= restart_s);
            assert!(
                set1.is_some_and(|s| s.1 == 1 && land.is_some_and(|l| s.0 <= l)),
                "source set 1 before LAND: {:?}",
                log.source_sets
            );
        }
    }
    let touchdown = log.touchdown.map(|t| t.0);
    assert!(
        touchdown.is_some_and(|t| t > kill_s),
        "no touchdown after the kill: {touchdown:?}, modes {:?}",
        log.modes
    );
}

async fn a_gps_loss_on_the_ground_never_takes_control(ap: Ap) {
    let script = Script {
        ap,
        mission: vec![],
        take_off: false,
        gps_cut_s: Some(10.0),
        stop_s: 30.0,
        ..Script::default()
    };
    let log = fly(&format!("ground-{ap:?}"), script).await;
    assert!(log.set_mode.is_empty(), "{:?}", log.set_mode);
    assert!(log.source_sets.is_empty(), "{:?}", log.source_sets);
    assert!(
        log.first_mode(Phase::Control, 0.0).is_none(),
        "{:?}",
        log.modes
    );
}

/// Flown out 150 m and landed there by the autopilot, still armed on the ground when the
/// GPS goes: the daemon is ready (it mapped the way home) and armed, but not airborne, so it
/// must not take control (the "never armed" flight above is never ready at all, so it
/// cannot show that the daemon passes "on the ground" to its state machine).
async fn a_gps_loss_after_a_landing_while_still_armed_never_takes_control(ap: Ap) {
    let script = Script {
        ap,
        mission: vec![[0.0, 150.0]],
        take_off: true,
        land_s: Some(48.0),
        stay_armed: true,
        gps_cut_s: Some(85.0),
        stop_s: 100.0,
        ..Script::default()
    };
    let log = fly(&format!("landed-{ap:?}"), script).await;
    let touchdown = log.touchdown.map(|t| t.0);
    assert!(
        touchdown.is_some_and(|t| t < 83.0),
        "touchdown {touchdown:?}: not on the ground before the cut"
    );
    assert!(
        log.track.iter().any(|p| p.2 > 140.0 && p.3 > 20.0),
        "the mission was not flown"
    );
    assert!(log.set_mode.is_empty(), "{:?}", log.set_mode);
    assert!(
        !log.source_sets.iter().any(|s| s.1 == 2),
        "{:?}",
        log.source_sets
    );
    assert!(
        !log.setpoints.iter().any(|s| s.0 > 85.0 && s.2.is_some()),
        "velocity setpoints after the cut on the ground"
    );
}

/// Over home with the odometry alone since the cut (no fix: 200 m of dead reckoning), the
/// daemon holds there for a fix before the LAND; with none, it lands after the wait.
async fn over_home_an_unconfirmed_estimate_waits_for_a_fix_before_the_land(ap: Ap) {
    for (delay_s, wait_s) in [(4.0, (3.5, 6.5)), (f64::INFINITY, (7.0, 11.0))] {
        let mut script = mission_script(ap);
        let cut = script.gps_cut_s.unwrap_or(f64::NAN);
        script.fix_delay_over_home_s = Some(delay_s);
        // The wait for a fix alone (over home at the homing height, no descent to hide it).
        script.descend_to_m = Some(0.0);
        let log = fly(&format!("confirm-{ap:?}-{delay_s}"), script).await;
        let over = log.over_home_after(cut);
        let land = over.and_then(|t| log.land_request_after(t));
        let waited_s = over.zip(land).map(|(o, l)| l - o);
        assert!(
            waited_s.is_some_and(|w| (wait_s.0..=wait_s.1).contains(&w)),
            "fix {delay_s} s over home: over home at {over:?}, LAND asked at {land:?} \
             (expected {wait_s:?} s later); {:?}",
            log.set_mode
        );
        let (_, e, n) = log.touchdown.unwrap_or((f64::NAN, f64::NAN, f64::NAN));
        assert!(e.hypot(n) <= 3.0, "touched down at ({e:.1}, {n:.1})");
    }
}

/// One `#[tokio::test]` on a paused clock per flavour for each scenario.
macro_rules! both_flavours {
    ($($name:ident),* $(,)?) => {
        mod px4 {
            $(
                #[tokio::test(flavor = "current_thread", start_paused = true)]
                async fn $name() {
                    super::$name(super::Ap::Px4).await;
                }
            )*
        }
        mod ardupilot {
            $(
                #[tokio::test(flavor = "current_thread", start_paused = true)]
                async fn $name() {
                    super::$name(super::Ap::ArduPilot).await;
                }
            )*
        }
    };
}

both_flavours!(
    takes_control_within_the_debounce_streams_setpoints_and_lands_home,
    a_quiet_position_source_flies_on_a_second_brakes_and_lands_after_two,
    a_pilot_mode_change_ends_the_setpoints_at_once_and_for_good,
    a_daemon_stopped_while_homing_hands_back_with_land_before_it_exits,
    a_gps_loss_on_the_ground_never_takes_control,
    a_daemon_killed_in_control_never_takes_control_back_after_its_restart,
    a_hand_back_with_the_feed_stopped_stays_so_across_a_restart,
    a_gps_loss_after_a_landing_while_still_armed_never_takes_control,
    over_home_an_unconfirmed_estimate_waits_for_a_fix_before_the_land,
);

#[tokio::test(flavor = "current_thread", start_paused = true)]
async fn after_a_px4_radio_drop_that_tripped_offboard_loss_the_daemon_never_takes_control_again() {
    let mut script = mission_script(Ap::Px4);
    let drop = (50.0, 53.0);
    script.link_down = Some(drop);
    let log = fly("drop", script).await;
    assert!(
        log.first_mode(Phase::Control, 40.0)
            .is_some_and(|t| t < drop.0),
        "{:?}",
        log.modes
    );
    let loss = log
        .modes
        .iter()
        .find(|m| m.2.starts_with("offboard loss"))
        .map(|m| m.0);
    assert!(
        loss.is_some_and(|t| (drop.0..drop.1).contains(&t)),
        "offboard loss at {loss:?} (drop {drop:?}): {:?}",
        log.modes
    );
    assert_eq!(log.offboard_requests_after(drop.0), 0, "{:?}", log.set_mode);
    assert!(
        !log.setpoints
            .iter()
            .any(|s| s.0 > drop.1 + 0.1 && s.1 == Phase::Land),
        "setpoints streamed into the failsafe's LAND"
    );
}
