//! What the daemon knows about the vehicle, folded from the autopilot's messages. Pure: a
//! message and the receive time in, state out; the link task owns one.
//!
//! Frames: positions are kept as the autopilot reports them (WGS84 from GLOBAL_POSITION_INT,
//! the autopilot's local NED from LOCAL_POSITION_NED); the local ENU frame anchored at home
//! ([`LocalFrame`]) is made once HOME_POSITION is known.

use crate::geo::{Enu3M, LatLonDeg, LocalFrame};
use mavlink::dialects::ardupilotmega::{
    MavAutopilot, MavLandedState, MavMessage, MavModeFlag, MavSensorOrientation,
};

use super::fsm::Mode;

/// A home that moves farther than this while airborne is refused, metres (the map's
/// same-home limit).
pub const HOME_JUMP_M: f64 = super::map::SAME_HOME_M;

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

    /// Short name for reports.
    pub fn name(self) -> &'static str {
        match self {
            Self::Px4 => "px4",
            Self::ArduPilot => "ardupilot",
        }
    }
}

/// A position in the autopilot's local NED frame (its EKF origin), metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NedM {
    /// North, metres.
    pub north_m: f64,
    /// East, metres.
    pub east_m: f64,
    /// Down, metres.
    pub down_m: f64,
}

/// The latest GLOBAL_POSITION_INT.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GlobalFix {
    /// Receive time, daemon seconds.
    pub time_s: f64,
    /// The autopilot's time of the position, milliseconds since boot.
    pub time_boot_ms: u32,
    /// Position (altitude AMSL).
    pub position: LatLonDeg,
    /// Height above home, metres.
    pub rel_alt_m: f64,
    /// Velocity north, east, down, m/s.
    pub vel_ned_m_s: [f64; 3],
}

/// The latest ATTITUDE.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Attitude {
    /// Receive time, daemon seconds.
    pub time_s: f64,
    /// Roll, pitch, yaw (0 = north, clockwise), radians.
    pub roll_rad: f64,
    /// Pitch, radians.
    pub pitch_rad: f64,
    /// Yaw, radians.
    pub yaw_rad: f64,
    /// Rate of the yaw (Euler, clockwise), radians per second, from the body rates
    /// (`(q sin(roll) + r cos(roll)) / cos(pitch)`); NaN when the rates are not finite.
    pub yaw_rate_rad_s: f64,
}

/// The heading the vision pipeline works with: the autopilot's yaw while GPS is good; during
/// an outage that yaw plus a walk correction, learnt from the autopilot's yaw rate. Without
/// GPS an EKF pulls its yaw towards its compass (PX4 SIH: 14 deg in 20 s) while its rates
/// stay right; but a rate sampled at the ATTITUDE rate (4-15 Hz on a companion link) does
/// not integrate a fast turn exactly. So the yaw follows the autopilot's own yaw changes,
/// and over every interval where the vehicle turns slower than [`GYRO_SLOW_RATE_RAD_S`]
/// the difference between the integrated rate (trapezoid on `time_boot_ms`) and the
/// autopilot's yaw change is added to the correction: the walk is taken out where the
/// rates are exact, and a fast turn is the autopilot's. Docs: docs/vision.md, "Heading
/// during an outage".
#[derive(Debug, Clone, Copy, Default)]
pub struct GyroYaw {
    /// Last sample: `time_boot_ms`, the autopilot's yaw (radians), yaw rate (rad/s).
    last: Option<(u32, f64, f64)>,
    /// Correction added to the autopilot's yaw during this outage, radians.
    walk_rad: f64,
}

/// Intervals longer than this (a gap in ATTITUDE) teach the correction nothing, seconds.
const GYRO_MAX_GAP_S: f64 = 0.5;

/// Below this turn rate the integrated rate is trusted over the autopilot's yaw change,
/// radians per second (20 deg/s).
const GYRO_SLOW_RATE_RAD_S: f64 = 0.35;

impl GyroYaw {
    /// The yaw for attitude `a` at `time_boot_ms`; `integrate`: an outage, flying (else the
    /// autopilot's own yaw, and the correction starts again from 0).
    pub fn next(&mut self, a: &Attitude, time_boot_ms: u32, integrate: bool) -> f64 {
        use crate::planner::geom::wrap_pi;
        if !integrate {
            self.walk_rad = 0.0;
        } else if let Some((ms, yaw, rate)) = self.last {
            let dt_s = f64::from(time_boot_ms.wrapping_sub(ms)) / 1000.0;
            let r = a.yaw_rate_rad_s;
            if time_boot_ms >= ms
                && dt_s <= GYRO_MAX_GAP_S
                && r.is_finite()
                && rate.abs().max(r.abs()) < GYRO_SLOW_RATE_RAD_S
            {
                let gyro = 0.5 * (rate + r) * dt_s;
                self.walk_rad = wrap_pi(self.walk_rad + gyro - wrap_pi(a.yaw_rad - yaw));
            }
        }
        let rate = if a.yaw_rate_rad_s.is_finite() {
            a.yaw_rate_rad_s
        } else {
            f64::INFINITY // not a slow interval
        };
        self.last = Some((time_boot_ms, a.yaw_rad, rate));
        wrap_pi(a.yaw_rad + self.walk_rad)
    }
}

/// The latest LOCAL_POSITION_NED.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalFix {
    /// Receive time, daemon seconds.
    pub time_s: f64,
    /// Position in the autopilot's local frame.
    pub position: NedM,
}

/// The autopilot's recent local positions (LOCAL_POSITION_NED, receive time), to carry an
/// estimate forward by what the autopilot's own inertial navigation says the vehicle moved
/// since the estimate's frame ([`LocalTrack::moved_since`]). Bounded: [`LocalTrack::KEEP_S`]
/// and [`LocalTrack::MAX`] samples.
#[derive(Debug, Clone, Default)]
pub struct LocalTrack {
    samples: std::collections::VecDeque<(f64, NedM)>,
}

impl LocalTrack {
    /// Samples older than this (seconds, behind the newest) are forgotten.
    pub const KEEP_S: f64 = 3.0;
    /// Samples kept at most.
    pub const MAX: usize = 512;

    /// A LOCAL_POSITION_NED received at `time_s` (daemon seconds); out-of-order or
    /// non-finite samples are ignored.
    pub fn push(&mut self, time_s: f64, p: NedM) {
        let finite = [time_s, p.north_m, p.east_m, p.down_m]
            .iter()
            .all(|v| v.is_finite());
        if !finite || self.samples.back().is_some_and(|(t, _)| *t > time_s) {
            return;
        }
        self.samples.push_back((time_s, p));
        while self.samples.len() > Self::MAX
            || self
                .samples
                .front()
                .is_some_and(|(t, _)| *t < time_s - Self::KEEP_S)
        {
            self.samples.pop_front();
        }
    }

    /// The position at `time_s`, linear between the samples around it; `None` outside them.
    pub fn at(&self, time_s: f64) -> Option<NedM> {
        let i = self.samples.partition_point(|(t, _)| *t < time_s);
        let (tb, b) = *self.samples.get(i)?;
        if tb == time_s || i == 0 {
            return (tb == time_s).then_some(b);
        }
        let (ta, a) = self.samples[i - 1];
        let w = (time_s - ta) / (tb - ta);
        Some(NedM {
            north_m: a.north_m + w * (b.north_m - a.north_m),
            east_m: a.east_m + w * (b.east_m - a.east_m),
            down_m: a.down_m + w * (b.down_m - a.down_m),
        })
    }

    /// Horizontal displacement (east, north), metres, from `time_s` to the newest sample;
    /// `None` when `time_s` is not covered.
    pub fn moved_since(&self, time_s: f64) -> Option<crate::planner::EnuM> {
        let then = self.at(time_s)?;
        let (_, now) = *self.samples.back()?;
        Some(crate::planner::EnuM::new(
            now.east_m - then.east_m,
            now.north_m - then.north_m,
        ))
    }
}

/// The latest downward rangefinder reading (DISTANCE_SENSOR, orientation
/// MAV_SENSOR_ROTATION_PITCH_270), as sent: whether it is usable is judged where it is used
/// ([`super::ground`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeReading {
    /// Receive time, daemon seconds.
    pub time_s: f64,
    /// Current distance along the sensor axis, metres.
    pub distance_m: f64,
    /// The sensor's minimum distance, metres (readings below it are invalid).
    pub min_m: f64,
    /// The sensor's maximum distance, metres (readings at or above it are invalid).
    pub max_m: f64,
    /// MAVLink signal quality: 0 unknown, 1 invalid, 100 perfect.
    pub signal_quality: u8,
}

/// Everything the daemon tracks about the vehicle.
#[derive(Debug, Clone, Default)]
pub struct VehicleState {
    /// Learnt from the first autopilot HEARTBEAT.
    pub flavour: Option<Flavour>,
    /// HEARTBEAT base_mode safety flag.
    pub armed: bool,
    /// HEARTBEAT custom_mode.
    pub custom_mode: u32,
    /// Landed state from EXTENDED_SYS_STATE (IN_AIR; TAKEOFF and LANDING count as airborne).
    pub airborne: bool,
    /// Home from HOME_POSITION, and the local frame anchored there.
    pub home: Option<LocalFrame>,
    /// The latest GLOBAL_POSITION_INT.
    pub global: Option<GlobalFix>,
    /// The latest LOCAL_POSITION_NED.
    pub local: Option<LocalFix>,
    /// The latest ATTITUDE.
    pub attitude: Option<Attitude>,
    /// The latest downward DISTANCE_SENSOR.
    pub range: Option<RangeReading>,
    /// Messages refused as malformed, by name (e.g. a latitude out of range).
    pub rejected: Vec<String>,
}

/// What a message changed, for the caller's reactions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Changes {
    /// Armed, airborne or mode changed (or the first HEARTBEAT arrived).
    pub vehicle: bool,
    /// The flavour was just learnt.
    pub flavour: bool,
    /// Home was set or moved by more than a metre.
    pub home: bool,
    /// A new global position.
    pub global: bool,
}

impl VehicleState {
    /// The state machine's view of the mode (`None` before the first HEARTBEAT).
    pub fn mode(&self) -> Option<Mode> {
        self.flavour.map(|f| f.mode(self.custom_mode))
    }

    /// The latest global position in the home frame.
    pub fn enu(&self) -> Option<Enu3M> {
        Some(self.home.as_ref()?.to_enu(&self.global?.position))
    }

    /// Folds one message from the autopilot in. A malformed message (a NaN, a latitude out of
    /// range) is refused by name and changes nothing.
    pub fn on_message(&mut self, msg: &MavMessage, now_s: f64) -> Changes {
        let mut ch = Changes::default();
        match msg {
            MavMessage::HEARTBEAT(hb) => {
                if self.flavour.is_none() {
                    self.flavour = Flavour::from_heartbeat(hb.autopilot);
                    ch.flavour = self.flavour.is_some();
                    ch.vehicle = true;
                }
                let mut armed = hb
                    .base_mode
                    .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                // Plausibility: a flying vehicle does not disarm without landing. One forged
                // disarmed HEARTBEAT would otherwise end the homing and, at the next armed
                // one, start a new flight (archiving the map). Taken once the landed state
                // (EXTENDED_SYS_STATE) says it is down; a vehicle really disarmed in the air
                // falls whatever the daemon believes.
                if !armed && self.armed && self.airborne {
                    self.reject("HEARTBEAT: disarmed while airborne: ignored until the vehicle is seen landed");
                    armed = true;
                }
                ch.vehicle |= armed != self.armed || hb.custom_mode != self.custom_mode;
                self.armed = armed;
                self.custom_mode = hb.custom_mode;
            }
            MavMessage::EXTENDED_SYS_STATE(s) => {
                let airborne = matches!(
                    s.landed_state,
                    MavLandedState::MAV_LANDED_STATE_IN_AIR
                        | MavLandedState::MAV_LANDED_STATE_TAKEOFF
                        | MavLandedState::MAV_LANDED_STATE_LANDING
                );
                ch.vehicle |= airborne != self.airborne;
                self.airborne = airborne;
            }
            MavMessage::HOME_POSITION(h) => {
                let p = LatLonDeg::from_e7(h.latitude, h.longitude, h.altitude);
                if !p.is_valid() || (h.latitude == 0 && h.longitude == 0) {
                    self.reject("HOME_POSITION: latitude/longitude out of range or unset");
                    return ch;
                }
                let moved_m = self
                    .home
                    .as_ref()
                    .map(|f| f.horizontal_dist_m(&f.origin(), &p));
                // Plausibility: home does not move while the vehicle flies. A forged or a
                // ground station's re-set home would otherwise archive the map mid-flight
                // and point the homing elsewhere; the map's home stays the goal.
                if let Some(m) = moved_m
                    && m > HOME_JUMP_M
                    && self.armed
                    && self.airborne
                {
                    self.reject(&format!(
                        "HOME_POSITION: home moved {m:.1} m while airborne: refused, the take-off home is kept"
                    ));
                    return ch;
                }
                if moved_m.is_none_or(|m| m > 1.0) {
                    self.home = Some(LocalFrame::new(p));
                    ch.home = true;
                }
            }
            MavMessage::GLOBAL_POSITION_INT(g) => {
                let p = LatLonDeg::from_e7(g.lat, g.lon, g.alt);
                if !p.is_valid() || (g.lat == 0 && g.lon == 0) {
                    self.reject("GLOBAL_POSITION_INT: lat/lon out of range or unset");
                    return ch;
                }
                self.global = Some(GlobalFix {
                    time_s: now_s,
                    time_boot_ms: g.time_boot_ms,
                    position: p,
                    rel_alt_m: f64::from(g.relative_alt) * 1e-3,
                    vel_ned_m_s: [
                        f64::from(g.vx) * 0.01,
                        f64::from(g.vy) * 0.01,
                        f64::from(g.vz) * 0.01,
                    ],
                });
                ch.global = true;
            }
            MavMessage::LOCAL_POSITION_NED(l) => {
                let v = [l.x, l.y, l.z];
                if v.iter().any(|c| !c.is_finite()) {
                    self.reject("LOCAL_POSITION_NED: x/y/z not finite");
                    return ch;
                }
                self.local = Some(LocalFix {
                    time_s: now_s,
                    position: NedM {
                        north_m: f64::from(l.x),
                        east_m: f64::from(l.y),
                        down_m: f64::from(l.z),
                    },
                });
            }
            MavMessage::ATTITUDE(a) => {
                if ![a.roll, a.pitch, a.yaw].iter().all(|c| c.is_finite()) {
                    self.reject("ATTITUDE: roll/pitch/yaw not finite");
                    return ch;
                }
                let (roll, pitch) = (f64::from(a.roll), f64::from(a.pitch));
                let (q, r) = (f64::from(a.pitchspeed), f64::from(a.yawspeed));
                let yaw_rate_rad_s = (q * roll.sin() + r * roll.cos()) / pitch.cos();
                self.attitude = Some(Attitude {
                    time_s: now_s,
                    roll_rad: roll,
                    pitch_rad: pitch,
                    yaw_rad: f64::from(a.yaw),
                    yaw_rate_rad_s: if yaw_rate_rad_s.is_finite() {
                        yaw_rate_rad_s
                    } else {
                        f64::NAN
                    },
                });
            }
            // Only the downward sensor measures the height; others (obstacle sensors) are not
            // ours to use.
            MavMessage::DISTANCE_SENSOR(d)
                if d.orientation == MavSensorOrientation::MAV_SENSOR_ROTATION_PITCH_270 =>
            {
                self.range = Some(RangeReading {
                    time_s: now_s,
                    distance_m: f64::from(d.current_distance) * 0.01,
                    min_m: f64::from(d.min_distance) * 0.01,
                    max_m: f64::from(d.max_distance) * 0.01,
                    signal_quality: d.signal_quality,
                });
            }
            _ => {}
        }
        ch
    }

    fn reject(&mut self, why: &str) {
        if self.rejected.len() < 100 {
            self.rejected.push(why.to_string());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ned(north_m: f64, east_m: f64) -> NedM {
        NedM {
            north_m,
            east_m,
            down_m: -30.0,
        }
    }

    #[test]
    fn the_local_track_carries_an_estimate_by_what_the_autopilot_moved_since() {
        let mut tr = LocalTrack::default();
        assert!(tr.moved_since(1.0).is_none());
        // 8 m/s east, a sample every 0.1 s for 5 s.
        for i in 0..=50 {
            let t = f64::from(i) * 0.1;
            tr.push(t, ned(1.0, 8.0 * t));
        }
        // Kept: the last 3 s only.
        assert!(tr.at(1.5).is_none());
        let d = tr.moved_since(4.25).unwrap();
        assert!((d.x - 6.0).abs() < 1e-9 && d.y.abs() < 1e-9, "{d:?}");
        assert!(tr.moved_since(5.0).unwrap().norm() < 1e-12);
        // Past the newest sample, or a non-finite time: nothing.
        assert!(tr.moved_since(5.1).is_none());
        assert!(tr.moved_since(f64::NAN).is_none());
        // Out of order and non-finite samples are ignored.
        tr.push(4.0, ned(100.0, 100.0));
        tr.push(f64::NAN, ned(0.0, 0.0));
        tr.push(5.1, ned(f64::INFINITY, 0.0));
        assert!(tr.moved_since(4.25).unwrap().x < 6.1);
        // Bounded in count whatever the rate.
        for i in 0..2000 {
            tr.push(5.0 + f64::from(i) * 1e-4, ned(1.0, 40.0));
        }
        assert!(tr.samples.len() <= LocalTrack::MAX);
    }
    use mavlink::dialects::ardupilotmega::{
        EXTENDED_SYS_STATE_DATA, GLOBAL_POSITION_INT_DATA, HEARTBEAT_DATA, HOME_POSITION_DATA,
        MavState, MavType, MavVtolState,
    };

    fn distance(orientation: MavSensorOrientation, cm: u16) -> MavMessage {
        MavMessage::DISTANCE_SENSOR(mavlink::dialects::ardupilotmega::DISTANCE_SENSOR_DATA {
            time_boot_ms: 1000,
            min_distance: 20,
            max_distance: 4000,
            current_distance: cm,
            orientation,
            ..Default::default()
        })
    }

    #[test]
    fn only_the_downward_distance_sensor_is_kept_in_metres() {
        let mut v = VehicleState::default();
        v.on_message(
            &distance(MavSensorOrientation::MAV_SENSOR_ROTATION_NONE, 500),
            1.0,
        );
        assert_eq!(v.range, None);
        v.on_message(
            &distance(MavSensorOrientation::MAV_SENSOR_ROTATION_PITCH_270, 3125),
            2.0,
        );
        let r = v.range.expect("downward reading kept");
        assert_eq!(r.time_s, 2.0);
        assert!((r.distance_m - 31.25).abs() < 1e-9);
        assert!((r.min_m - 0.2).abs() < 1e-9 && (r.max_m - 40.0).abs() < 1e-9);
    }

    fn attitude(ms: u32, yaw_deg: f32, yawspeed_deg_s: f32) -> MavMessage {
        MavMessage::ATTITUDE(mavlink::dialects::ardupilotmega::ATTITUDE_DATA {
            time_boot_ms: ms,
            roll: 0.1,
            pitch: -0.35,
            yaw: yaw_deg.to_radians(),
            yawspeed: yawspeed_deg_s.to_radians(),
            ..Default::default()
        })
    }

    #[test]
    fn the_gyro_heading_holds_while_the_autopilots_yaw_walks_off() {
        let mut v = VehicleState::default();
        let mut g = GyroYaw::default();
        let mut yaw_at = |v: &mut VehicleState, ms: u32, yaw_deg: f32, rate: f32, gyro: bool| {
            v.on_message(&attitude(ms, yaw_deg, rate), f64::from(ms) / 1000.0);
            g.next(&v.attitude.expect("attitude"), ms, gyro)
                .to_degrees()
        };
        // GPS good: the autopilot's yaw.
        assert!((yaw_at(&mut v, 1000, 30.0, 0.0, false) - 30.0).abs() < 1e-4);
        // Outage, 20 s of ATTITUDE at 15 Hz: the autopilot's yaw walks 14 deg off (its EKF
        // pulled to the compass) while the body turns 90 deg at 10 deg/s (body rate r = yaw
        // rate x cos(pitch) / cos(roll), pitch -0.35, roll 0.1, q = 0), then slews 90 deg
        // back at 90 deg/s (a rate sampled at 15 Hz does not integrate that exactly).
        let body = |yaw_rate_deg_s: f64| (yaw_rate_deg_s * (-0.35f64).cos() / 0.1f64.cos()) as f32;
        let (mut truth, mut y) = (30.0f64, 0.0);
        for k in 1..=300u32 {
            let rate_deg_s = match k {
                30..=164 => 10.0,
                200..=214 => -90.0,
                _ => 0.0,
            };
            truth += rate_deg_s / 15.0;
            let walk = -14.0 * f64::from(k) / 300.0;
            y = yaw_at(
                &mut v,
                1000 + 1000 * k / 15,
                (truth + walk) as f32,
                body(rate_deg_s),
                true,
            );
        }
        // The walk during the fast slew (1 s, 0.7 deg) is the autopilot's.
        assert!((y - truth).abs() < 1.0, "{y} vs the true {truth}");
        assert!((truth - 30.0).abs() < 1e-6);
        // GPS back: the autopilot's yaw again.
        assert!((yaw_at(&mut v, 22_000, 3.0, 0.0, false) - 3.0).abs() < 1e-4);
        assert!((yaw_at(&mut v, 22_066, 4.0, f32::NAN, true) - 4.0).abs() < 1e-4);
        assert!(v.attitude.expect("attitude").yaw_rate_rad_s.is_nan());
    }

    fn heartbeat(autopilot: MavAutopilot, armed: bool, custom_mode: u32) -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot,
            base_mode: if armed {
                MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED
                    | MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            } else {
                MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            },
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        })
    }

    #[test]
    fn flavour_and_modes() {
        let mut v = VehicleState::default();
        let ch = v.on_message(
            &heartbeat(MavAutopilot::MAV_AUTOPILOT_PX4, true, 6 << 16),
            0.0,
        );
        assert!(ch.flavour && ch.vehicle);
        assert_eq!(v.flavour, Some(Flavour::Px4));
        assert_eq!(v.mode(), Some(Mode::Control));
        assert!(v.armed);
        // AUTO.MISSION (main 4, sub 4) is not ours.
        v.on_message(
            &heartbeat(MavAutopilot::MAV_AUTOPILOT_PX4, true, (4 << 16) | (4 << 24)),
            1.0,
        );
        assert_eq!(v.mode(), Some(Mode::Other((4 << 16) | (4 << 24))));
        assert_eq!(Flavour::ArduPilot.mode(4), Mode::Control);
        assert_eq!(Flavour::ArduPilot.mode(3), Mode::Other(3));
        // A ground station's heartbeat does not set the flavour.
        let mut g = VehicleState::default();
        g.on_message(
            &heartbeat(MavAutopilot::MAV_AUTOPILOT_INVALID, false, 0),
            0.0,
        );
        assert_eq!(g.flavour, None);
    }

    #[test]
    fn landed_state_takeoff_and_landing_count_as_airborne() {
        let mut v = VehicleState::default();
        for (s, airborne) in [
            (MavLandedState::MAV_LANDED_STATE_ON_GROUND, false),
            (MavLandedState::MAV_LANDED_STATE_TAKEOFF, true),
            (MavLandedState::MAV_LANDED_STATE_IN_AIR, true),
            (MavLandedState::MAV_LANDED_STATE_LANDING, true),
            (MavLandedState::MAV_LANDED_STATE_UNDEFINED, false),
        ] {
            v.on_message(
                &MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
                    vtol_state: MavVtolState::MAV_VTOL_STATE_UNDEFINED,
                    landed_state: s,
                }),
                0.0,
            );
            assert_eq!(v.airborne, airborne, "{s:?}");
        }
    }

    #[test]
    fn malformed_positions_are_refused_by_name() {
        let mut v = VehicleState::default();
        let ch = v.on_message(
            &MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
                lat: 950_000_000,
                lon: 85_000_000,
                ..Default::default()
            }),
            0.0,
        );
        assert!(!ch.global && v.global.is_none());
        assert!(
            v.rejected[0].contains("GLOBAL_POSITION_INT"),
            "{:?}",
            v.rejected
        );
        v.on_message(
            &MavMessage::HOME_POSITION(HOME_POSITION_DATA {
                latitude: 0,
                longitude: 0,
                ..Default::default()
            }),
            0.0,
        );
        assert!(v.home.is_none());
        assert!(v.rejected[1].contains("HOME_POSITION"));
    }

    /// ArduPilot sends GLOBAL_POSITION_INT with lat = lon = 0 before its first GPS fix
    /// (measured on ArduCopter 4.7-dev SITL, for its first 10 s): never a position, and the
    /// first real one after it is taken.
    #[test]
    fn lat_lon_0_before_the_first_fix_is_not_a_position() {
        let gpi = |lat: i32, lon: i32| {
            MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
                lat,
                lon,
                alt: 488_000,
                ..Default::default()
            })
        };
        let mut v = VehicleState::default();
        for i in 0..20 {
            let ch = v.on_message(&gpi(0, 0), 0.05 * f64::from(i));
            assert!(
                !ch.global && v.global.is_none(),
                "(0, 0) taken as a position"
            );
        }
        assert!(v.enu().is_none());
        assert!(
            v.rejected.iter().all(|r| r.contains("unset")),
            "{:?}",
            v.rejected
        );
        // A position on the equator or the prime meridian alone is a position.
        assert!(v.on_message(&gpi(0, 85_455_940), 1.0).global);
        assert!(v.on_message(&gpi(473_977_420, 0), 1.1).global);
        let ch = v.on_message(&gpi(473_977_420, 85_455_940), 1.2);
        assert!(ch.global);
        let g = v
            .global
            .as_ref()
            .map(|g| (g.position.lat_deg, g.position.lon_deg));
        assert_eq!(g, Some((47.397_742, 8.545_594)));
    }

    #[test]
    fn a_flying_vehicle_does_not_disarm_without_landing() {
        use mavlink::dialects::ardupilotmega::EXTENDED_SYS_STATE_DATA;
        let mut v = VehicleState::default();
        v.on_message(&heartbeat(MavAutopilot::MAV_AUTOPILOT_PX4, true, 0), 0.0);
        let state = |l: MavLandedState| {
            MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
                landed_state: l,
                ..Default::default()
            })
        };
        v.on_message(&state(MavLandedState::MAV_LANDED_STATE_IN_AIR), 0.1);
        v.on_message(&heartbeat(MavAutopilot::MAV_AUTOPILOT_PX4, false, 0), 0.2);
        assert!(v.armed, "a disarm in the air was believed");
        assert!(
            v.rejected
                .last()
                .is_some_and(|r| r.contains("disarmed while airborne"))
        );
        v.on_message(&state(MavLandedState::MAV_LANDED_STATE_ON_GROUND), 0.3);
        v.on_message(&heartbeat(MavAutopilot::MAV_AUTOPILOT_PX4, false, 0), 0.4);
        assert!(!v.armed, "landed, then disarmed: taken");
    }

    #[test]
    fn home_does_not_jump_while_airborne() {
        let home = |lat_e7: i32| {
            MavMessage::HOME_POSITION(HOME_POSITION_DATA {
                latitude: lat_e7,
                longitude: 85_455_940,
                altitude: 488_000,
                ..Default::default()
            })
        };
        let mut v = VehicleState::default();
        assert!(v.on_message(&home(473_977_420), 0.0).home);
        v.armed = true;
        v.airborne = true;
        // 100 m north (9e-4 deg): refused in flight, by name.
        let ch = v.on_message(&home(473_986_420), 1.0);
        assert!(!ch.home);
        assert!(
            v.rejected
                .last()
                .is_some_and(|r| r.contains("while airborne")),
            "{:?}",
            v.rejected
        );
        let kept = v.home.as_ref().map(|f| f.origin().lat_deg);
        assert!(
            kept.is_some_and(|l| (l - 47.397742).abs() < 1e-9),
            "{kept:?}"
        );
        // On the ground (PX4 re-sets home at arming) it is taken.
        v.airborne = false;
        assert!(v.on_message(&home(473_986_420), 2.0).home);
    }

    #[test]
    fn positions_in_the_home_frame() {
        let mut v = VehicleState::default();
        let ch = v.on_message(
            &MavMessage::HOME_POSITION(HOME_POSITION_DATA {
                latitude: 473_977_420,
                longitude: 85_455_940,
                altitude: 488_000,
                ..Default::default()
            }),
            0.0,
        );
        assert!(ch.home);
        // 0.001 degree of latitude north of home: about 111.2 m.
        v.on_message(
            &MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
                lat: 473_987_420,
                lon: 85_455_940,
                alt: 518_000,
                relative_alt: 30_000,
                ..Default::default()
            }),
            1.0,
        );
        let p = v.enu().expect("home and position known");
        assert!((p.north_m - 111.19).abs() < 0.1, "{p:?}");
        assert!(
            p.east_m.abs() < 0.01 && (p.up_m - 30.0).abs() < 0.01,
            "{p:?}"
        );
        assert_eq!(v.global.map(|g| g.rel_alt_m), Some(30.0));
    }
}
