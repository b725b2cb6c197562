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
}

/// The latest LOCAL_POSITION_NED.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalFix {
    /// Receive time, daemon seconds.
    pub time_s: f64,
    /// Position in the autopilot's local frame.
    pub position: NedM,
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
                self.attitude = Some(Attitude {
                    time_s: now_s,
                    roll_rad: f64::from(a.roll),
                    pitch_rad: f64::from(a.pitch),
                    yaw_rad: f64::from(a.yaw),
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
