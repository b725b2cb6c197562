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
    SET_POSITION_TARGET_LOCAL_NED_DATA, STATUSTEXT_DATA, VISION_POSITION_ESTIMATE_DATA,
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

/// Our position estimate for the autopilot's estimator, in its local NED frame.
pub fn vision_estimate(usec: u64, position: NedM, attitude_rad: [f64; 3]) -> MavMessage {
    MavMessage::VISION_POSITION_ESTIMATE(VISION_POSITION_ESTIMATE_DATA {
        usec,
        x: position.north_m as f32,
        y: position.east_m as f32,
        z: position.down_m as f32,
        roll: attitude_rad[0] as f32,
        pitch: attitude_rad[1] as f32,
        yaw: attitude_rad[2] as f32,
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

/// STATUSTEXT (cut to the 50 characters the message holds).
pub fn statustext(severity: MavSeverity, text: &str) -> MavMessage {
    MavMessage::STATUSTEXT(STATUSTEXT_DATA {
        severity,
        text: text.chars().take(50).collect::<String>().as_str().into(),
    })
}

/// The ArduPilot parameters the vision hand-over needs, with the values expected (facts
/// file: the measured ArduCopter SITL set-up). Checked at start-up with PARAM_REQUEST_READ.
pub const ARDUPILOT_PARAMS: [(&str, f32); 5] = [
    ("VISO_TYPE", 1.0),
    ("EK3_SRC2_POSXY", 6.0),
    ("EK3_SRC2_VELXY", 6.0),
    ("EK3_SRC2_POSZ", 1.0),
    ("EK3_SRC2_YAW", 1.0),
];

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
}
