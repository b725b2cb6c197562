//! The MAVLink messages the daemon sends, per autopilot flavour. Pure builders, so the
//! encodings (mode numbers, type masks, frames) are tested without a link.
//!
//! Dialect: ardupilotmega (a superset of common; needed for MAV_CMD_SET_EKF_SOURCE_SET).

use super::executor::Setpoint;
use super::fsm::HandBackMode;
use super::vehicle::{Flavour, NedM};
use mavlink::dialects::ardupilotmega::{
    COMMAND_LONG_DATA, HEARTBEAT_DATA, MavAutopilot, MavCmd, MavFrame, MavMessage, MavModeFlag,
    MavSeverity, MavState, MavType, PARAM_REQUEST_READ_DATA, PositionTargetTypemask,
    SET_POSITION_TARGET_LOCAL_NED_DATA, STATUSTEXT_DATA, TIMESYNC_DATA,
    VISION_POSITION_ESTIMATE_DATA, VISION_SPEED_ESTIMATE_DATA,
};

/// Who we talk to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Target {
    /// Autopilot system id.
    pub system: u8,
    /// Autopilot component id.
    pub component: u8,
}

/// Velocity-only setpoint: position, acceleration, yaw and yaw rate ignored (3527), the type
/// mask both PX4 and ArduPilot Copter accept for velocity control (ArduPilot wiki, "Copter
/// commands in Guided mode"; PX4 offboard docs).
pub const VELOCITY_TYPE_MASK: u16 = 3527;

fn command(target: Target, cmd: MavCmd, params: [f32; 7]) -> MavMessage {
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        target_system: target.system,
        target_component: target.component,
        command: cmd,
        confirmation: 0,
        param1: params[0],
        param2: params[1],
        param3: params[2],
        param4: params[3],
        param5: params[4],
        param6: params[5],
        param7: params[6],
    })
}

/// A mode the daemon asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wanted {
    /// PX4 OFFBOARD / ArduPilot GUIDED.
    Control,
    /// One of the hand-back modes.
    HandBack(HandBackMode),
}

/// MAV_CMD_DO_SET_MODE with the custom-mode flag: PX4 main/sub mode in param2/param3
/// (px4_custom_mode.h: OFFBOARD 6, AUTO 4 with LOITER 3, RTL 5, LAND 6); ArduPilot Copter mode
/// number in param2 (GUIDED 4, LOITER 5, RTL 6, LAND 9).
pub fn set_mode(flavour: Flavour, target: Target, wanted: Wanted) -> MavMessage {
    let (main, sub) = match (flavour, wanted) {
        (Flavour::Px4, Wanted::Control) => (6.0, 0.0),
        (Flavour::Px4, Wanted::HandBack(HandBackMode::Hold)) => (4.0, 3.0),
        (Flavour::Px4, Wanted::HandBack(HandBackMode::Rtl)) => (4.0, 5.0),
        (Flavour::Px4, Wanted::HandBack(HandBackMode::Land)) => (4.0, 6.0),
        (Flavour::ArduPilot, Wanted::Control) => (4.0, 0.0),
        (Flavour::ArduPilot, Wanted::HandBack(HandBackMode::Hold)) => (5.0, 0.0),
        (Flavour::ArduPilot, Wanted::HandBack(HandBackMode::Rtl)) => (6.0, 0.0),
        (Flavour::ArduPilot, Wanted::HandBack(HandBackMode::Land)) => (9.0, 0.0),
    };
    let custom = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits() as f32;
    command(
        target,
        MavCmd::MAV_CMD_DO_SET_MODE,
        [custom, main, sub, 0.0, 0.0, 0.0, 0.0],
    )
}

/// A velocity setpoint in LOCAL_NED (north, east, down), the frame both flavours fly
/// velocities in.
pub fn velocity_setpoint(target: Target, time_boot_ms: u32, sp: Setpoint) -> MavMessage {
    MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
        time_boot_ms,
        target_system: target.system,
        target_component: target.component,
        coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
        type_mask: PositionTargetTypemask::from_bits_truncate(VELOCITY_TYPE_MASK),
        vx: sp.vel_m_s.y as f32,
        vy: sp.vel_m_s.x as f32,
        vz: -sp.up_m_s as f32,
        ..Default::default()
    })
}

/// Position-only setpoint: velocity, acceleration, yaw and yaw rate ignored (3576, both
/// flavours' position mask). Used to hold over home: the autopilot's own position controller
/// is tuned for its airframe, where a velocity loop around a lagging copter oscillates
/// (measured on ArduCopter SITL: +-8 m growing to 17 m around home at gain 0.6 /s).
pub const POSITION_TYPE_MASK: u16 = 3576;

/// A position setpoint in LOCAL_NED (the autopilot's local frame).
pub fn position_setpoint(target: Target, time_boot_ms: u32, ned: NedM) -> MavMessage {
    MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
        time_boot_ms,
        target_system: target.system,
        target_component: target.component,
        coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
        type_mask: PositionTargetTypemask::from_bits_truncate(POSITION_TYPE_MASK),
        x: ned.north_m as f32,
        y: ned.east_m as f32,
        z: ned.down_m as f32,
        ..Default::default()
    })
}

/// What the daemon tells the autopilot's estimator about one estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VisionFeed {
    /// The instant the estimate is for, microseconds on the daemon's clock.
    pub usec: u64,
    /// Position in the autopilot's local NED frame.
    pub position: NedM,
    /// Attitude (roll, pitch, yaw), radians: the autopilot's own.
    pub attitude_rad: [f64; 3],
    /// Velocity (north, east, down), m/s.
    pub vel_ned_m_s: [f64; 3],
    /// One-sigma horizontal position uncertainty, metres.
    pub sigma_m: f64,
    /// One-sigma velocity uncertainty, m/s.
    pub vel_sigma_m_s: f64,
    /// Incremented at every relocalization (the estimate jumps).
    pub reset_counter: u8,
}

/// Upper-right triangle of a 6x6 covariance with `diag` on its diagonal (row-major, 21
/// entries: the layout of VISION_POSITION_ESTIMATE and ODOMETRY).
fn cov6_diag(diag: [f64; 6]) -> [f32; 21] {
    let mut c = [0.0f32; 21];
    let mut i = 0;
    for (row, d) in diag.iter().enumerate() {
        c[i] = *d as f32;
        i += 6 - row;
    }
    c
}

/// VISION_POSITION_ESTIMATE: position (local NED) with its covariance and reset counter.
pub fn vision_estimate(f: &VisionFeed) -> MavMessage {
    let var_m2 = f.sigma_m * f.sigma_m;
    // Attitude is the autopilot's own, echoed: a small variance.
    let att_var = 0.05f64.powi(2);
    MavMessage::VISION_POSITION_ESTIMATE(VISION_POSITION_ESTIMATE_DATA {
        usec: f.usec,
        x: f.position.north_m as f32,
        y: f.position.east_m as f32,
        z: f.position.down_m as f32,
        roll: f.attitude_rad[0] as f32,
        pitch: f.attitude_rad[1] as f32,
        yaw: f.attitude_rad[2] as f32,
        covariance: cov6_diag([var_m2, var_m2, var_m2, att_var, att_var, att_var]),
        reset_counter: f.reset_counter,
    })
}

/// VISION_SPEED_ESTIMATE: velocity (local NED) with its covariance. ArduPilot takes its
/// ExtNav velocity (EK3_SRCn_VELXY = 6) from it; without it the velocity comes from position
/// differences (measured: 9 m/s flown for 5 m/s asked).
pub fn vision_speed(f: &VisionFeed) -> MavMessage {
    let var = (f.vel_sigma_m_s * f.vel_sigma_m_s) as f32;
    MavMessage::VISION_SPEED_ESTIMATE(VISION_SPEED_ESTIMATE_DATA {
        usec: f.usec,
        x: f.vel_ned_m_s[0] as f32,
        y: f.vel_ned_m_s[1] as f32,
        z: f.vel_ned_m_s[2] as f32,
        covariance: [var, 0.0, 0.0, 0.0, var, 0.0, 0.0, 0.0, var],
        reset_counter: f.reset_counter,
    })
}

/// ArduPilot: MAV_CMD_SET_EKF_SOURCE_SET (1-3); set 2 is external navigation in the expected
/// parameter set (EK3_SRC2_POSXY = 6).
pub fn ekf_source_set(target: Target, set: u8) -> MavMessage {
    command(
        target,
        MavCmd::MAV_CMD_SET_EKF_SOURCE_SET,
        [f32::from(set), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    )
}

/// MAV_CMD_SET_MESSAGE_INTERVAL for message `id` at `hz`.
pub fn message_interval(target: Target, id: u32, hz: f32) -> MavMessage {
    command(
        target,
        MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
        [id as f32, 1e6 / hz, 0.0, 0.0, 0.0, 0.0, 0.0],
    )
}

/// PARAM_REQUEST_READ by name.
pub fn param_request(target: Target, name: &str) -> MavMessage {
    MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
        target_system: target.system,
        target_component: target.component,
        param_index: -1,
        param_id: name.into(),
    })
}

/// Our HEARTBEAT: an onboard controller, not an autopilot.
pub fn heartbeat(active: bool) -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: if active {
            MavState::MAV_STATE_ACTIVE
        } else {
            MavState::MAV_STATE_STANDBY
        },
        mavlink_version: 3,
    })
}

/// TIMESYNC (v2): a request (`tc1` 0) or the answer to one, addressed to `to`.
pub fn timesync(tc1: i64, ts1: i64, to: Target) -> MavMessage {
    MavMessage::TIMESYNC(TIMESYNC_DATA {
        tc1,
        ts1,
        target_system: to.system,
        target_component: to.component,
    })
}

/// STATUSTEXT (cut to the 50 characters the message holds).
pub fn statustext(severity: MavSeverity, text: &str) -> MavMessage {
    MavMessage::STATUSTEXT(STATUSTEXT_DATA {
        severity,
        text: text.chars().take(50).collect::<String>().as_str().into(),
        ..Default::default()
    })
}

/// A parameter the vision hand-over rests on, checked at start-up with PARAM_REQUEST_READ.
#[derive(Debug, Clone, Copy)]
pub struct ParamRule {
    /// The autopilot's name for it.
    pub name: &'static str,
    /// What it must be, for reports.
    pub want: &'static str,
    /// Whether a value is right.
    pub ok: fn(f64) -> bool,
    /// A wrong value means the autopilot would ignore the daemon's estimates: no takeover.
    /// Otherwise it is a warning.
    pub required: bool,
}

/// ArduPilot (ardupilot.org "mavlink-nongps-position-estimation"; the measured ArduCopter
/// SITL set-up): VISO_TYPE 1 (MAVLink; takes effect after a reboot), source set 2 with
/// ExtNav horizontal position (velocity from it, or ExtNav velocity when the daemon feeds
/// it), barometric height and compass yaw (the daemon echoes the autopilot's own height and
/// attitude), and the pipeline's latency in VISO_DELAY_MS.
pub const ARDUPILOT_PARAMS: [ParamRule; 6] = [
    ParamRule {
        name: "VISO_TYPE",
        want: "1 (MAVLink)",
        ok: |v| v == 1.0,
        required: true,
    },
    ParamRule {
        name: "EK3_SRC2_POSXY",
        want: "6 (ExtNav)",
        ok: |v| v == 6.0,
        required: true,
    },
    ParamRule {
        name: "EK3_SRC2_VELXY",
        want: "0 (None), or 6 (ExtNav) with estimator.feed_velocity",
        ok: |v| v == 0.0 || v == 6.0,
        required: false,
    },
    ParamRule {
        name: "EK3_SRC2_POSZ",
        want: "1 (Baro)",
        ok: |v| v == 1.0,
        required: false,
    },
    ParamRule {
        name: "EK3_SRC2_YAW",
        want: "1 (Compass)",
        ok: |v| v == 1.0,
        required: false,
    },
    // Estimates reach the autopilot 80-134 ms (median) after their camera frame, measured on
    // ArduCopter SITL; the default 10 ms makes the EKF fuse them as fresher than they are.
    ParamRule {
        name: "VISO_DELAY_MS",
        want: "50-250 (the camera-to-estimate latency, about 100 ms)",
        ok: |v| (50.0..=250.0).contains(&v),
        required: false,
    },
];

/// PX4 (docs "ros/external_position_estimation"): EKF2_EV_CTRL bit 0 fuses the horizontal
/// position from vision. PX4's default is 0: measured on PX4 SITL (SIH), the estimates were
/// then ignored and PX4's failsafe threw the companion out 4 s after it took OFFBOARD.
pub const PX4_PARAMS: [ParamRule; 1] = [ParamRule {
    name: "EKF2_EV_CTRL",
    want: "bit 0 set (horizontal position from vision)",
    ok: |v| v.fract() == 0.0 && v >= 0.0 && (v as u32) & 1 == 1,
    required: true,
}];

/// The parameters to check on this autopilot.
pub fn param_rules(flavour: Flavour) -> &'static [ParamRule] {
    match flavour {
        Flavour::Px4 => &PX4_PARAMS,
        Flavour::ArduPilot => &ARDUPILOT_PARAMS,
    }
}

/// A PARAM_VALUE's value as a number. PX4 sends integer parameters in the bytewise
/// encoding (the integer's bytes in the float field, MAVLink parameter protocol), ArduPilot
/// casts them to float.
pub fn param_number(
    flavour: Flavour,
    p: &mavlink::dialects::ardupilotmega::PARAM_VALUE_DATA,
) -> f64 {
    use mavlink::dialects::ardupilotmega::MavParamType as T;
    let bits = p.param_value.to_bits();
    match (flavour, p.param_type) {
        (Flavour::Px4, T::MAV_PARAM_TYPE_INT32) => f64::from(bits as i32),
        (Flavour::Px4, T::MAV_PARAM_TYPE_UINT32) => f64::from(bits),
        (Flavour::Px4, T::MAV_PARAM_TYPE_INT16) => f64::from(bits as u16 as i16),
        (Flavour::Px4, T::MAV_PARAM_TYPE_UINT16) => f64::from(bits as u16),
        (Flavour::Px4, T::MAV_PARAM_TYPE_INT8) => f64::from(bits as u8 as i8),
        (Flavour::Px4, T::MAV_PARAM_TYPE_UINT8) => f64::from(bits as u8),
        _ => f64::from(p.param_value),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::planner::EnuM;

    const T: Target = Target {
        system: 1,
        component: 1,
    };

    fn params(m: &MavMessage) -> (MavCmd, [f32; 3]) {
        match m {
            MavMessage::COMMAND_LONG(c) => (c.command, [c.param1, c.param2, c.param3]),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn mode_numbers_per_flavour() {
        let (cmd, p) = params(&set_mode(Flavour::Px4, T, Wanted::Control));
        assert_eq!(cmd, MavCmd::MAV_CMD_DO_SET_MODE);
        assert_eq!(p, [1.0, 6.0, 0.0]);
        let (_, p) = params(&set_mode(
            Flavour::Px4,
            T,
            Wanted::HandBack(HandBackMode::Land),
        ));
        assert_eq!(p, [1.0, 4.0, 6.0]);
        let (_, p) = params(&set_mode(Flavour::ArduPilot, T, Wanted::Control));
        assert_eq!(p, [1.0, 4.0, 0.0]);
        let (_, p) = params(&set_mode(
            Flavour::ArduPilot,
            T,
            Wanted::HandBack(HandBackMode::Land),
        ));
        assert_eq!(p, [1.0, 9.0, 0.0]);
        // The numbers agree with the state machine's view of the control mode.
        assert_eq!(
            Flavour::Px4.mode(6 << 16),
            crate::daemon::fsm::Mode::Control
        );
    }

    #[test]
    fn velocity_setpoint_is_ned_with_the_accepted_mask() {
        let m = velocity_setpoint(
            T,
            5,
            Setpoint {
                vel_m_s: EnuM::new(3.0, 4.0),
                up_m_s: 1.0,
            },
        );
        let MavMessage::SET_POSITION_TARGET_LOCAL_NED(s) = m else {
            panic!()
        };
        assert_eq!(s.type_mask.bits(), 3527);
        assert_eq!(s.coordinate_frame, MavFrame::MAV_FRAME_LOCAL_NED);
        assert_eq!((s.vx, s.vy, s.vz), (4.0, 3.0, -1.0));
    }

    #[test]
    fn source_set_and_statustext() {
        let (cmd, p) = params(&ekf_source_set(T, 2));
        assert_eq!(cmd as u32, 42007);
        assert_eq!(p[0], 2.0);
        let MavMessage::STATUSTEXT(s) = statustext(MavSeverity::MAV_SEVERITY_INFO, &"x".repeat(80))
        else {
            panic!()
        };
        assert_eq!(s.text.to_str().map(str::len).unwrap_or(0), 50);
    }

    #[test]
    fn covariance_diagonal_sits_where_the_upper_triangle_puts_it() {
        let c = cov6_diag([1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        for (i, d) in [
            (0, 1.0),
            (6, 2.0),
            (11, 3.0),
            (15, 4.0),
            (18, 5.0),
            (20, 6.0),
        ] {
            assert_eq!(c[i], d, "{c:?}");
        }
        assert_eq!(c.iter().filter(|v| **v != 0.0).count(), 6);
    }

    #[test]
    fn px4_integer_parameters_are_decoded_bytewise() {
        use mavlink::dialects::ardupilotmega::{MavParamType, PARAM_VALUE_DATA};
        let p = |v: f32, t: MavParamType| PARAM_VALUE_DATA {
            param_value: v,
            param_type: t,
            param_id: "EKF2_EV_CTRL".into(),
            ..Default::default()
        };
        // PX4 sends EKF2_EV_CTRL = 1 as the int's bytes (a denormal float).
        let px4_one = p(f32::from_bits(1), MavParamType::MAV_PARAM_TYPE_INT32);
        assert_eq!(param_number(Flavour::Px4, &px4_one), 1.0);
        let px4_fifteen = p(f32::from_bits(15), MavParamType::MAV_PARAM_TYPE_INT32);
        assert!((PX4_PARAMS[0].ok)(param_number(Flavour::Px4, &px4_fifteen)));
        let px4_zero = p(f32::from_bits(0), MavParamType::MAV_PARAM_TYPE_INT32);
        assert!(!(PX4_PARAMS[0].ok)(param_number(Flavour::Px4, &px4_zero)));
        // Bit 1 alone (vertical position) does not give a horizontal position.
        let px4_two = p(f32::from_bits(2), MavParamType::MAV_PARAM_TYPE_INT32);
        assert!(!(PX4_PARAMS[0].ok)(param_number(Flavour::Px4, &px4_two)));
        // ArduPilot casts: the float is the value.
        let ap = p(6.0, MavParamType::MAV_PARAM_TYPE_INT8);
        assert_eq!(param_number(Flavour::ArduPilot, &ap), 6.0);
        assert!(ARDUPILOT_PARAMS.iter().filter(|r| r.required).count() == 2);
    }

    #[test]
    fn vision_messages_carry_uncertainty_and_resets() {
        let f = VisionFeed {
            usec: 7,
            position: NedM {
                north_m: 1.0,
                east_m: 2.0,
                down_m: -30.0,
            },
            attitude_rad: [0.0; 3],
            vel_ned_m_s: [3.0, 4.0, 0.5],
            sigma_m: 2.0,
            vel_sigma_m_s: 0.5,
            reset_counter: 3,
        };
        let MavMessage::VISION_POSITION_ESTIMATE(p) = vision_estimate(&f) else {
            panic!()
        };
        assert_eq!((p.usec, p.x, p.y, p.z), (7, 1.0, 2.0, -30.0));
        assert_eq!((p.covariance[0], p.covariance[6]), (4.0, 4.0));
        assert_eq!(p.reset_counter, 3);
        let MavMessage::VISION_SPEED_ESTIMATE(v) = vision_speed(&f) else {
            panic!()
        };
        assert_eq!((v.x, v.y, v.z), (3.0, 4.0, 0.5));
        assert_eq!(
            (v.covariance[0], v.covariance[4], v.covariance[8]),
            (0.25, 0.25, 0.25)
        );
    }
}
