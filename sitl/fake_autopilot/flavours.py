"""PX4 and ArduPilot flavours: what differs between the two autopilots.

Each flavour is a ``Rules`` object the core consults: mode table and ``custom_mode`` encoding,
default streams, mode-entry and arming checks (with the COMMAND_ACK result and STATUSTEXT a real
one gives), failsafes run every physics step, setpoint acceptance, external-nav rules.

Facts each rule rests on are in ``/work/shared/AUTOPILOT-FACTS.md`` and the README; where a
wording or value is not sourced there the README says so.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Optional

from .estimator import AidSource
from .gps import FIX_3D, FIX_RTK_FIXED
from .scenario import ArduPilotParams, Px4Params, Scenario

if TYPE_CHECKING:  # pragma: no cover
    from .core import FakeAutopilot

# MAVLink constants used here (values from the MAVLink common dialect).
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MAV_RESULT_FAILED = 4
SEV_CRITICAL = 2
SEV_WARNING = 4
SEV_NOTICE = 5
SEV_INFO = 6

MSG_HEARTBEAT = 0
MSG_SYS_STATUS = 1
MSG_GPS_RAW_INT = 24
MSG_ATTITUDE = 30
MSG_LOCAL_POSITION_NED = 32
MSG_GLOBAL_POSITION_INT = 33
MSG_VFR_HUD = 74
MSG_DISTANCE_SENSOR = 132
MSG_AUTOPILOT_VERSION = 148
MSG_HOME_POSITION = 242
MSG_EXTENDED_SYS_STATE = 245

# SET_POSITION_TARGET_* type_mask bits (POSITION_TARGET_TYPEMASK).
MASK_POS = 0x007
MASK_VEL = 0x038
MASK_ACC = 0x1C0
MASK_FORCE = 0x200
MASK_YAW_IGNORE = 0x400
MASK_YAW_RATE_IGNORE = 0x800


class Behaviour(enum.Enum):
    """What a flight mode makes the vehicle do (shared by both flavours)."""

    ALT_HOLD = "alt_hold"
    """Level, hold height; drifts with the wind (pilot sticks centred)."""
    POS_HOLD = "pos_hold"
    """Hold position and height."""
    BRAKE = "brake"
    """Stop as fast as possible, then hold."""
    MISSION = "mission"
    """Fly the mission waypoints, then switch to the loiter mode."""
    GUIDED = "guided"
    """ArduPilot GUIDED: follow SET_POSITION_TARGET_*; velocity targets time out."""
    OFFBOARD = "offboard"
    """PX4 OFFBOARD: follow the setpoint stream."""
    TAKEOFF = "takeoff"
    """Climb to the takeoff height, then switch to the loiter mode."""
    LAND = "land"
    """Descend and land; holds position if it has one, else drifts."""
    RTL = "rtl"
    """Climb to the return height, fly home, land."""


@dataclass(frozen=True)
class FlightMode:
    """One autopilot mode."""

    name: str
    """Name used in scenarios and the truth log (ArduPilot: ``GUIDED``; PX4: ``AUTO.LOITER``)."""
    custom_mode: int
    """HEARTBEAT.custom_mode value."""
    behaviour: Behaviour
    needs_position: bool
    """Cannot be entered (and triggers failsafes) without a horizontal position estimate."""
    armable: bool
    """Arming is allowed in this mode."""
    auto: bool = False
    """Sets MAV_MODE_FLAG_AUTO_ENABLED | GUIDED_ENABLED in base_mode."""
    guided: bool = False
    """Sets MAV_MODE_FLAG_GUIDED_ENABLED in base_mode."""
    modelled: bool = True
    """False: a real mode this fake does not fly; entering it fails."""
    label: str = ""
    """Human name used in STATUSTEXT (PX4 "Hold", "Offboard")."""


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """PX4 custom_mode: main mode in bits 16-23, sub mode in bits 24-31 (px4_custom_mode.h)."""
    return ((main_mode & 0xFF) << 16) | ((sub_mode & 0xFF) << 24)


def px4_decode_custom_mode(custom_mode: int) -> tuple[int, int]:
    """Inverse of ``px4_custom_mode``: (main, sub)."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


B = Behaviour
PX4_MODES: tuple[FlightMode, ...] = (
    FlightMode("MANUAL", px4_custom_mode(1), B.ALT_HOLD, False, True, label="Manual"),
    FlightMode("ALTCTL", px4_custom_mode(2), B.ALT_HOLD, False, True, label="Altitude"),
    FlightMode("POSCTL", px4_custom_mode(3), B.POS_HOLD, True, True, label="Position"),
    FlightMode("AUTO.TAKEOFF", px4_custom_mode(4, 2), B.TAKEOFF, True, True, auto=True, label="Takeoff"),
    FlightMode("AUTO.LOITER", px4_custom_mode(4, 3), B.POS_HOLD, True, True, auto=True, label="Hold"),
    FlightMode("AUTO.MISSION", px4_custom_mode(4, 4), B.MISSION, True, True, auto=True, label="Mission"),
    FlightMode("AUTO.RTL", px4_custom_mode(4, 5), B.RTL, True, False, auto=True, label="Return"),
    FlightMode("AUTO.LAND", px4_custom_mode(4, 6), B.LAND, False, False, auto=True, label="Land"),
    FlightMode("ACRO", px4_custom_mode(5), B.ALT_HOLD, False, True, label="Acro"),
    FlightMode("OFFBOARD", px4_custom_mode(6), B.OFFBOARD, True, True, guided=True, label="Offboard"),
    FlightMode("STABILIZED", px4_custom_mode(7), B.ALT_HOLD, False, True, label="Stabilized"),
)
PX4_ALIASES = {
    "HOLD": "AUTO.LOITER", "LOITER": "AUTO.LOITER", "MISSION": "AUTO.MISSION", "RTL": "AUTO.RTL",
    "RETURN": "AUTO.RTL", "LAND": "AUTO.LAND", "TAKEOFF": "AUTO.TAKEOFF", "POSITION": "POSCTL",
    "ALTITUDE": "ALTCTL",
}

ARDUPILOT_MODES: tuple[FlightMode, ...] = (
    FlightMode("STABILIZE", 0, B.ALT_HOLD, False, True),
    FlightMode("ACRO", 1, B.ALT_HOLD, False, True),
    FlightMode("ALT_HOLD", 2, B.ALT_HOLD, False, True),
    FlightMode("AUTO", 3, B.MISSION, True, False, auto=True),
    FlightMode("GUIDED", 4, B.GUIDED, True, True, guided=True),
    FlightMode("LOITER", 5, B.POS_HOLD, True, True),
    FlightMode("RTL", 6, B.RTL, True, False, auto=True),
    FlightMode("CIRCLE", 7, B.POS_HOLD, True, False, modelled=False),
    FlightMode("LAND", 9, B.LAND, False, False),
    FlightMode("DRIFT", 11, B.ALT_HOLD, True, True, modelled=False),
    FlightMode("SPORT", 13, B.ALT_HOLD, False, True, modelled=False),
    FlightMode("FLIP", 14, B.ALT_HOLD, False, False, modelled=False),
    FlightMode("AUTOTUNE", 15, B.ALT_HOLD, False, False, modelled=False),
    FlightMode("POSHOLD", 16, B.POS_HOLD, True, True),
    FlightMode("BRAKE", 17, B.BRAKE, True, False),
    FlightMode("THROW", 18, B.ALT_HOLD, True, True, modelled=False),
    FlightMode("AVOID_ADSB", 19, B.GUIDED, True, False, modelled=False),
    FlightMode("GUIDED_NOGPS", 20, B.ALT_HOLD, False, True, guided=True),
    FlightMode("SMART_RTL", 21, B.RTL, True, False, auto=True),
    FlightMode("FLOWHOLD", 22, B.ALT_HOLD, False, True, modelled=False),
    FlightMode("FOLLOW", 23, B.GUIDED, True, False, modelled=False),
    FlightMode("ZIGZAG", 24, B.POS_HOLD, True, True, modelled=False),
    FlightMode("SYSTEMID", 25, B.ALT_HOLD, False, False, modelled=False),
    FlightMode("AUTOROTATE", 26, B.ALT_HOLD, False, False, modelled=False),
    FlightMode("AUTO_RTL", 27, B.RTL, True, False, modelled=False),
    FlightMode("TURTLE", 28, B.ALT_HOLD, False, False, modelled=False),
)

PX4_STREAMS_ONBOARD = {
    # PX4 mavlink_main.cpp, MAVLINK_MODE_ONBOARD (the companion-computer link).
    MSG_HEARTBEAT: 1.0, MSG_SYS_STATUS: 1.0, MSG_GPS_RAW_INT: 5.0, MSG_ATTITUDE: 100.0,
    MSG_LOCAL_POSITION_NED: 30.0, MSG_GLOBAL_POSITION_INT: 50.0, MSG_EXTENDED_SYS_STATE: 5.0,
    MSG_HOME_POSITION: 0.5, MSG_VFR_HUD: 10.0,
    MSG_DISTANCE_SENSOR: 10.0,  # only while a rangefinder is fitted (--rangefinder)
}
PX4_STREAMS_NORMAL = {
    # PX4 mavlink_main.cpp, MAVLINK_MODE_NORMAL (a telemetry-radio / GCS link).
    MSG_HEARTBEAT: 1.0, MSG_SYS_STATUS: 1.0, MSG_GPS_RAW_INT: 1.0, MSG_ATTITUDE: 15.0,
    MSG_LOCAL_POSITION_NED: 1.0, MSG_GLOBAL_POSITION_INT: 5.0, MSG_EXTENDED_SYS_STATE: 1.0,
    MSG_HOME_POSITION: 0.5, MSG_VFR_HUD: 4.0,
    MSG_DISTANCE_SENSOR: 0.5,  # only while a rangefinder is fitted (--rangefinder)
}
ARDUPILOT_STREAMS = {MSG_HEARTBEAT: 1.0}
"""Copter's stream rates default to 0: only HEARTBEAT until SET_MESSAGE_INTERVAL asks."""


@dataclass
class SetpointRule:
    """How a SET_POSITION_TARGET type_mask is read."""

    kind: str
    """``pos``, ``vel``, ``posvel`` or ``acc``."""
    use_yaw: bool
    use_yaw_rate: bool


def classify_mask(type_mask: int) -> Optional[SetpointRule]:
    """Classify a type_mask into pos / vel / posvel / acc (all three axes of each group).

    Returns None for anything else (partial axes, force, pos+acc...). Matches the masks the
    ArduPilot wiki lists (position 3576, velocity 3527, acceleration 3135, pos+vel 3520), with the
    yaw / yaw-rate bits free.
    """
    if type_mask & MASK_FORCE:
        return None
    groups = []
    for bits in (MASK_POS, MASK_VEL, MASK_ACC):
        v = type_mask & bits
        if v == 0:
            groups.append(True)  # used
        elif v == bits:
            groups.append(False)  # ignored
        else:
            return None
    kind = {(True, False, False): "pos", (False, True, False): "vel", (True, True, False): "posvel",
            (False, False, True): "acc"}.get(tuple(groups))
    if kind is None:
        return None
    return SetpointRule(kind, not (type_mask & MASK_YAW_IGNORE), not (type_mask & MASK_YAW_RATE_IGNORE))


class Rules:
    """Flavour rules; subclasses fill in PX4 or ArduPilot."""

    name = "generic"
    autopilot_type = 0
    modes: tuple[FlightMode, ...] = ()
    aliases: dict[str, str] = {}
    initial_mode_name = ""
    loiter_mode_name = ""
    land_mode_name = ""
    rtl_mode_name = ""
    mission_mode_name = ""
    mode_rejected_result = MAV_RESULT_FAILED
    arm_rejected_result = MAV_RESULT_FAILED
    default_fix_type = FIX_3D
    local_frames: frozenset[int] = frozenset({1})

    def __init__(self) -> None:
        self._by_name = {m.name: m for m in self.modes}
        self._by_custom = {m.custom_mode: m for m in self.modes}

    # --- mode table ----------------------------------------------------------------------
    def mode(self, name: str) -> FlightMode:
        """Mode by (case-insensitive) name or alias; raises KeyError."""
        key = name.strip().upper()
        key = self.aliases.get(key, key)
        return self._by_name[key]

    def mode_names(self) -> list[str]:
        """All mode names (for error messages)."""
        return [m.name for m in self.modes]

    def mode_by_custom(self, custom_mode: int) -> Optional[FlightMode]:
        """Mode for a HEARTBEAT custom_mode value, if any."""
        return self._by_custom.get(custom_mode)

    @property
    def initial_mode(self) -> FlightMode:
        return self.mode(self.initial_mode_name)

    @property
    def loiter_mode(self) -> FlightMode:
        return self.mode(self.loiter_mode_name)

    @property
    def land_mode(self) -> FlightMode:
        return self.mode(self.land_mode_name)

    @property
    def rtl_mode(self) -> FlightMode:
        return self.mode(self.rtl_mode_name)

    @property
    def mission_mode(self) -> FlightMode:
        return self.mode(self.mission_mode_name)

    def decode_set_mode(self, base_mode: int, p2: float, p3: float) -> tuple[Optional[FlightMode], int, Optional[str]]:
        """Mode asked for by DO_SET_MODE (param1 base_mode, param2, param3).

        Returns (mode, result if no mode, STATUSTEXT if no mode)."""
        raise NotImplementedError

    def custom_to_set_mode_params(self, custom_mode: int) -> tuple[float, float]:
        """SET_MODE.custom_mode to DO_SET_MODE (param2, param3)."""
        raise NotImplementedError

    # --- per-flavour hooks ---------------------------------------------------------------------
    def default_streams(self, core: "FakeAutopilot") -> dict[int, float]:
        """Messages streamed without being asked, id -> rate (Hz)."""
        raise NotImplementedError

    def can_set_interval(self, msg_id: int) -> bool:
        """Whether SET_MESSAGE_INTERVAL may change this message."""
        return True

    def position_ok(self, core: "FakeAutopilot") -> bool:
        """Horizontal position estimate good enough for position modes."""
        raise NotImplementedError

    def horizontal_control_possible(self, core: "FakeAutopilot") -> bool:
        """Whether the estimate can still close a horizontal position/velocity loop."""
        return not core.ekf.frozen_en_m and self.position_ok(core)

    def allowed_aid_sources(self, core: "FakeAutopilot") -> list[AidSource]:
        """Aiding sources the EKF may use now, best first."""
        raise NotImplementedError

    def extnav_healthy(self, core: "FakeAutopilot") -> bool:
        """Whether the external-nav stream meets this flavour's requirements."""
        raise NotImplementedError

    def check_mode_entry(self, core: "FakeAutopilot", mode: FlightMode) -> tuple[int, Optional[str]]:
        """(MAV_RESULT, STATUSTEXT or None) for a request to enter ``mode``."""
        raise NotImplementedError

    def check_arm(self, core: "FakeAutopilot") -> tuple[int, Optional[str]]:
        """(MAV_RESULT, STATUSTEXT or None) for an arming request."""
        raise NotImplementedError

    def accept_setpoint(self, core: "FakeAutopilot", frame: int, type_mask: int, global_frame: bool) -> Optional[SetpointRule]:
        """Whether a SET_POSITION_TARGET_* is used, and how."""
        raise NotImplementedError

    def takeoff(self, core: "FakeAutopilot", param7: float) -> tuple[int, Optional[str]]:
        """MAV_CMD_NAV_TAKEOFF."""
        raise NotImplementedError

    def ekf_source_set(self, core: "FakeAutopilot", source_set: int) -> int:
        """MAV_CMD_SET_EKF_SOURCE_SET; returns MAV_RESULT."""
        return MAV_RESULT_UNSUPPORTED

    def global_position_visible(self, core: "FakeAutopilot") -> bool:
        """Whether GLOBAL_POSITION_INT is published now."""
        return True

    zero_global_before_origin = False
    """Before the EKF origin (first fix), GLOBAL_POSITION_INT is sent with lat = lon = 0
    (ArduPilot) instead of not at all (PX4)."""

    first_fix_s = 0.0
    """The GPS receiver's first fix comes this long after boot."""

    def land_detector_ok(self, core: "FakeAutopilot") -> bool:
        """Whether the land detector can say "landed" (LAND disarms, ON_GROUND is reported)."""
        return True

    def parameters(self) -> dict[str, float]:
        """Parameters answered to PARAM_REQUEST_READ (by name); none by default."""
        return {}

    int_parameters: frozenset = frozenset()
    """Names sent as MAV_PARAM_TYPE_INT32 in the bytewise encoding (PX4); the rest REAL32."""

    def failsafe_active(self) -> bool:
        """Any failsafe active (HEARTBEAT system_status CRITICAL)."""
        return False

    def tick(self, core: "FakeAutopilot") -> None:
        """Failsafes and flavour bookkeeping, once per physics step."""

    def land_speed_m_s(self, height_m: float) -> float:
        """Descent rate in LAND at ``height_m`` above home."""
        raise NotImplementedError

    takeoff_speed_m_s = 2.5
    rtl_alt_m = 15.0
    land_disarm_s = 0.0
    idle_disarm_s = 10.0
    guided_speed_from_cruise = True
    """Position targets fly at the cruise speed (ArduPilot WPNAV_SPEED) or the max speed."""
    velocity_timeout_s: Optional[float] = None
    """Velocity/acceleration targets older than this are replaced by zero velocity."""


class Px4Rules(Rules):
    """PX4 multicopter."""

    name = "px4"
    autopilot_type = MAV_AUTOPILOT_PX4
    modes = PX4_MODES
    aliases = PX4_ALIASES
    initial_mode_name = "AUTO.LOITER"
    loiter_mode_name = "AUTO.LOITER"
    land_mode_name = "AUTO.LAND"
    rtl_mode_name = "AUTO.RTL"
    mission_mode_name = "AUTO.MISSION"
    mode_rejected_result = MAV_RESULT_TEMPORARILY_REJECTED
    arm_rejected_result = MAV_RESULT_TEMPORARILY_REJECTED
    default_fix_type = FIX_3D
    local_frames = frozenset({1, 8})  # MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_NED
    guided_speed_from_cruise = False

    def __init__(self, params: Px4Params) -> None:
        super().__init__()
        self.p = params
        self.takeoff_speed_m_s = params.tko_speed_m_s
        self.rtl_alt_m = params.rtl_return_alt_m
        self.land_disarm_s = params.com_disarm_land_s
        self.idle_disarm_s = params.com_disarm_prflt_s
        self.pos_failsafe = False
        """Position-loss failsafe active."""
        self.offboard_failsafe = False
        """Offboard-loss failsafe active (until OFFBOARD is entered again)."""

    def parameters(self) -> dict[str, float]:
        """EKF2_EV_CTRL as PX4 reports it: an INT32 (bit 0 horizontal position, bit 1
        vertical, bit 2 velocity, bit 3 yaw); see ``int_parameters``."""
        return {"EKF2_EV_CTRL": float(1 if self.p.ev_ctrl else 0)}

    int_parameters = frozenset({"EKF2_EV_CTRL"})
    """Sent as MAV_PARAM_TYPE_INT32 with PX4's bytewise encoding (the int's bytes in the
    float field), as real PX4 does."""

    def decode_set_mode(self, base_mode, p2, p3):
        if not int(base_mode) & 1:
            return None, MAV_RESULT_UNSUPPORTED, None
        main, sub = int(p2), int(p3)
        if main != 4:
            sub = 0
        m = self._by_custom.get(px4_custom_mode(main, sub))
        if m is None:
            return None, MAV_RESULT_UNSUPPORTED, None
        return m, MAV_RESULT_ACCEPTED, None

    def custom_to_set_mode_params(self, custom_mode):
        main, sub = px4_decode_custom_mode(custom_mode)
        return float(main), float(sub)

    def default_streams(self, core):
        return dict(PX4_STREAMS_ONBOARD if self.p.stream_profile == "onboard" else PX4_STREAMS_NORMAL)

    def can_set_interval(self, msg_id):
        return msg_id != MSG_HEARTBEAT  # PX4 refuses to change the heartbeat interval

    def position_ok(self, core):
        ekf = core.ekf
        if ekf.aid is not AidSource.NONE:
            return ekf.eph_m <= self.p.com_pos_fs_eph_m
        return ekf.seconds_unaided(core.t_s) < self.p.ekf2_noaid_tout_s and ekf.eph_m <= self.p.com_pos_fs_eph_m

    def allowed_aid_sources(self, core):
        return [AidSource.GPS, AidSource.EXTNAV] if self.p.ev_ctrl else [AidSource.GPS]

    def extnav_healthy(self, core):
        last = core.extnav_last_t_s
        return self.p.ev_ctrl and last is not None and core.t_s - last <= self.p.extnav_timeout_s

    def offboard_signal_ok(self, core) -> bool:
        """A setpoint stream of >= offboard_min_rate_hz has run for > offboard_min_stream_s."""
        t = core.t_s
        last, start = core.sp_last_t_s, core.sp_stream_start_t_s
        if last is None or start is None:
            return False
        return t - last <= core.sp_max_gap_s and t - start > self.p.offboard_min_stream_s

    def _reject(self, mode: FlightMode) -> tuple[int, str]:
        return self.mode_rejected_result, f"Switching to {mode.label} is currently not available"

    def check_mode_entry(self, core, mode):
        if not mode.modelled:
            return self._reject(mode)
        if mode.needs_position and not self.position_ok(core):
            return self._reject(mode)
        if mode.behaviour is Behaviour.OFFBOARD and not self.offboard_signal_ok(core):
            return self._reject(mode)
        if mode.behaviour is Behaviour.RTL and not core.home_set:
            return self._reject(mode)
        if mode.behaviour is Behaviour.MISSION and not core.mission:
            return self._reject(mode)
        return MAV_RESULT_ACCEPTED, None

    def check_arm(self, core):
        if not core.vehicle.state.on_ground:
            return self.arm_rejected_result, "Arming denied: not landed"
        if not core.mode.armable:
            return self.arm_rejected_result, f"Arming denied: {core.mode.label} mode not armable"
        if core.mode.needs_position and not self.position_ok(core):
            return self.arm_rejected_result, "Arming denied: no valid position estimate"
        if core.mode.behaviour is Behaviour.OFFBOARD and not self.offboard_signal_ok(core):
            return self.arm_rejected_result, "Arming denied: no offboard signal"
        return MAV_RESULT_ACCEPTED, None

    def accept_setpoint(self, core, frame, type_mask, global_frame):
        if not global_frame and frame not in self.local_frames:
            return None
        return classify_mask(type_mask)

    def takeoff(self, core, param7):
        m = self.mode("AUTO.TAKEOFF")
        res, text = self.check_mode_entry(core, m)
        if res != MAV_RESULT_ACCEPTED:
            return res, text
        if math.isfinite(param7):
            target = param7 - core.home.alt_m  # PX4 NAV_TAKEOFF param7 is AMSL
        else:
            target = self.p.mis_takeoff_alt_m
        core.takeoff_alt_m = max(1.0, target)
        core.switch_mode(m, reason="takeoff command")
        return MAV_RESULT_ACCEPTED, None

    def global_position_visible(self, core):
        # vehicle_global_position stops once dead-reckoning outlived EKF2_NOAID_TOUT.
        return core.ekf.seconds_unaided(core.t_s) < self.p.ekf2_noaid_tout_s

    def failsafe_active(self):
        return self.pos_failsafe or self.offboard_failsafe

    def land_speed_m_s(self, height_m):
        return self.p.land_speed_m_s if height_m < self.p.land_alt_m else self.p.land_speed_high_m_s

    def _offboard_loss_mode(self, core) -> FlightMode:
        act = self.p.com_obl_rc_act
        pos_ok = self.position_ok(core)
        wanted = {"hold": "AUTO.LOITER", "position": "POSCTL", "altitude": "ALTCTL", "manual": "MANUAL",
                  "return": "AUTO.RTL", "land": "AUTO.LAND"}[act]
        m = self.mode(wanted)
        if m.needs_position and not pos_ok:
            m = self.mode("AUTO.LAND")  # Land, which without a position is Descend
        return m

    def tick(self, core):
        t = core.t_s
        if core.mode.behaviour is Behaviour.OFFBOARD:
            self.offboard_failsafe = False
            last = core.sp_last_t_s
            if core.armed and (last is None or t - last > self.p.com_of_loss_t_s):
                self.offboard_failsafe = True
                core.statustext(SEV_CRITICAL, "Failsafe enabled: no offboard")
                core.switch_mode(self._offboard_loss_mode(core), reason="offboard loss")
        pos_ok = self.position_ok(core)
        if not pos_ok and core.armed and not core.vehicle.state.on_ground and core.mode.needs_position:
            if not self.pos_failsafe:
                core.statustext(SEV_CRITICAL, "Failsafe enabled: no local position")
            self.pos_failsafe = True
            if core.mode.behaviour is Behaviour.POS_HOLD and core.mode.name == "POSCTL":
                core.switch_mode(self.mode("ALTCTL"), reason="position loss")
            else:
                # Auto modes and Offboard: Return needs a global position, Land a local one;
                # without either PX4 descends (reported as AUTO.LAND).
                core.switch_mode(self.mode("AUTO.LAND"), reason="position loss")
        elif pos_ok and self.pos_failsafe:
            self.pos_failsafe = False


class ArduPilotRules(Rules):
    """ArduCopter."""

    name = "ardupilot"
    autopilot_type = MAV_AUTOPILOT_ARDUPILOTMEGA
    modes = ARDUPILOT_MODES
    aliases = {"ALTHOLD": "ALT_HOLD", "SMARTRTL": "SMART_RTL"}
    initial_mode_name = "STABILIZE"
    loiter_mode_name = "LOITER"
    land_mode_name = "LAND"
    rtl_mode_name = "RTL"
    mission_mode_name = "AUTO"
    mode_rejected_result = MAV_RESULT_FAILED
    arm_rejected_result = MAV_RESULT_FAILED
    default_fix_type = FIX_RTK_FIXED  # what ArduCopter SITL reported in the measured run
    local_frames = frozenset({1, 7, 8, 9})  # LOCAL_NED, LOCAL_OFFSET_NED, BODY_NED, BODY_OFFSET_NED
    guided_speed_from_cruise = True

    # EK3_SRCn_POSXY / VELXY values (ArduPilot AP_NavEKF_Source: 0 None, 3 GPS, 6 ExtNav).
    _SOURCE_CODES = {"none": 0.0, "gps": 3.0, "extnav": 6.0}

    def parameters(self) -> dict[str, float]:
        """The parameters the fake's behaviour rests on, under ArduPilot's names: VISO_TYPE,
        the EK3 source sets (POSZ 1 = baro, YAW 1 = compass: what the measured set-up used),
        FS_EKF_ACTION, GUID_TIMEOUT."""
        out = {"VISO_TYPE": float(self.p.viso_type), "FS_EKF_ACTION": float(self.p.fs_ekf_action),
               "GUID_TIMEOUT": float(self.p.guid_timeout_s),
               # The fake fuses vision without delay; reported as a user would set it.
               "VISO_DELAY_MS": 100.0}
        for n, src in sorted(self.p.source_sets.items()):
            code = self._SOURCE_CODES.get(src, 0.0)
            out[f"EK3_SRC{n}_POSXY"] = code
            out[f"EK3_SRC{n}_VELXY"] = code
            out[f"EK3_SRC{n}_POSZ"] = 1.0
            out[f"EK3_SRC{n}_YAW"] = 1.0
        return out

    def __init__(self, params: ArduPilotParams) -> None:
        super().__init__()
        self.p = params
        self.takeoff_speed_m_s = params.takeoff_speed_m_s
        self.rtl_alt_m = params.rtl_alt_m
        self.land_disarm_s = 1.0  # LAND disarms once the land detector fires (about 1 s)
        self.idle_disarm_s = params.disarm_delay_s
        self.velocity_timeout_s = params.guid_timeout_s
        self.source_set = 1
        """Active EKF source set (MAV_CMD_SET_EKF_SOURCE_SET)."""
        self.ekf_failsafe = False
        """EKF failsafe active."""
        self.first_fix_s = params.first_fix_s
        self._aiding = False
        """EKF3 announced that aiding started (and has not printed "stopped aiding" since)."""
        self._extnav_used_on_set = False
        """External nav aided the EKF since the current source set was selected."""
        self._texts: list[tuple[float, int, str]] = []
        """Scheduled STATUSTEXTs (time, severity, text): the lane-switch pairs."""
        self._next_lane_pair_s: Optional[float] = None

    def decode_set_mode(self, base_mode, p2, p3):
        if not int(base_mode) & 1:
            return None, MAV_RESULT_UNSUPPORTED, None
        m = self._by_custom.get(int(p2))
        if m is None:
            return None, MAV_RESULT_FAILED, f"No such mode {int(p2)}"
        return m, MAV_RESULT_ACCEPTED, None

    def custom_to_set_mode_params(self, custom_mode):
        return float(custom_mode), 0.0

    def default_streams(self, core):
        return dict(ARDUPILOT_STREAMS)

    def _source(self) -> str:
        return self.p.source_sets.get(str(self.source_set), "none")

    def allowed_aid_sources(self, core):
        src = self._source()
        if src == "gps":
            return [AidSource.GPS]
        if src == "extnav":
            return [AidSource.EXTNAV]
        return []

    def extnav_healthy(self, core):
        if self.p.viso_type == 0 or not core.home_set:
            return False  # VISO_TYPE 0 ignores vision; without an EKF origin it cannot be used
        times = core.extnav_times
        t = core.t_s
        if not times or t - times[-1] > 2.0 / self.p.extnav_min_rate_hz:
            return False
        window_s = 2.0
        need = int(math.floor(window_s * self.p.extnav_min_rate_hz * 0.9))
        return sum(1 for x in times if t - x <= window_s) >= need

    def position_ok(self, core):
        if self.ekf_failsafe or core.ekf.frozen_en_m is not None:
            return False
        if core.ekf.aid is not AidSource.NONE:
            return True
        return core.ekf.seconds_unaided(core.t_s) < self.p.ekf_failsafe_delay_s

    def check_mode_entry(self, core, mode):
        if not mode.modelled:
            return self.mode_rejected_result, f"Flight mode change failed {mode.name}"
        if mode.needs_position and not self.position_ok(core):
            return self.mode_rejected_result, f"Mode change failed: {mode.name} requires position"
        if mode.behaviour is Behaviour.RTL and not core.home_set:
            return self.mode_rejected_result, f"Flight mode change failed {mode.name}"
        if mode.behaviour is Behaviour.MISSION and not core.mission:
            return self.mode_rejected_result, f"Flight mode change failed {mode.name}"
        return MAV_RESULT_ACCEPTED, None

    def check_arm(self, core):
        if not core.vehicle.state.on_ground:
            return self.arm_rejected_result, "Arm: not landed"
        if not core.mode.armable:
            return self.arm_rejected_result, "Arm: Mode not armable"
        if core.mode.needs_position and not self.position_ok(core):
            return self.arm_rejected_result, "PreArm: Need Position Estimate"
        if self.p.viso_type and self.p.visodom_prearm_check and not self.extnav_healthy(core):
            return self.arm_rejected_result, "PreArm: VisOdom: not healthy"
        return MAV_RESULT_ACCEPTED, None

    def accept_setpoint(self, core, frame, type_mask, global_frame):
        if core.mode.behaviour is not Behaviour.GUIDED:
            return None  # ArduCopter only acts on targets in GUIDED
        if not global_frame and frame not in self.local_frames:
            return None
        return classify_mask(type_mask)

    def takeoff(self, core, param7):
        if core.mode.name not in ("GUIDED", "LOITER", "ALT_HOLD", "POSHOLD", "GUIDED_NOGPS"):
            return MAV_RESULT_FAILED, None
        if not core.armed or not core.vehicle.state.on_ground:
            return MAV_RESULT_FAILED, None
        alt = param7 if math.isfinite(param7) else 0.0
        if alt <= 0.0:
            return MAV_RESULT_FAILED, None
        core.start_user_takeoff(alt)
        return MAV_RESULT_ACCEPTED, None

    zero_global_before_origin = True  # measured: lat = lon = 0 until the first fix

    def ekf_source_set(self, core, source_set):
        if source_set not in (1, 2, 3):
            return MAV_RESULT_DENIED
        if source_set != self.source_set:
            self.source_set = source_set
            self._extnav_used_on_set = False
            self._next_lane_pair_s = None
            if self._source() == "extnav" and self.p.lane_switch_texts:
                self._lane_switch_pair(core.t_s)
        return MAV_RESULT_ACCEPTED

    def _lane_switch_pair(self, t_s: float) -> None:
        """Measured on ArduCopter 4.7-dev SITL after SET_EKF_SOURCE_SET 2: lane 1 60 ms after
        the switch, back to lane 0 0.2 s later; the pair again 14 s later."""
        for dt, lane in ((0.06, 1), (0.26, 0)):
            self._texts.append((t_s + dt, SEV_CRITICAL, f"EKF3 lane switch {lane}"))
            self._texts.append((t_s + dt, SEV_WARNING, f"EKF primary changed:{lane}"))
        self._next_lane_pair_s = t_s + self.p.lane_switch_period_s

    def runoff_active(self, core: "FakeAutopilot") -> bool:
        """On an ExtNav source set, the vision data it used has stopped: the EKF's velocity
        diverges and the vehicle runs off (measured: 10-13 m/s in LAND, no disarm)."""
        return (self.p.extnav_runoff_m_s > 0 and self._source() == "extnav" and self._extnav_used_on_set
                and core.ekf.aid is AidSource.NONE)

    def horizontal_control_possible(self, core):
        # Running off: the position controller still flies the (diverging) estimate.
        return self.runoff_active(core) or super().horizontal_control_possible(core)

    def land_detector_ok(self, core):
        # The real one touched down running off and did not disarm within 4-5 minutes.
        return not self.runoff_active(core)

    def failsafe_active(self):
        return self.ekf_failsafe

    def land_speed_m_s(self, height_m):
        return self.p.land_speed_m_s if height_m < self.p.land_alt_low_m else self.p.land_speed_high_m_s

    def tick(self, core):
        aid = core.ekf.aid
        t = core.t_s
        # EKF3 announces its aiding mode when aiding *starts* (AP_NavEKF3_Control.cpp), not on
        # a source change while it aids: "using external nav data" was never printed after
        # SET_EKF_SOURCE_SET 2 on the real SITL, and "stopped aiding" came 15 s after a GPS cut.
        if aid is AidSource.EXTNAV:
            self._extnav_used_on_set = True
        if aid is not AidSource.NONE and not self._aiding:
            self._aiding = True
            core.statustext(SEV_INFO, "EKF3 IMU0 is using external nav data" if aid is AidSource.EXTNAV
                            else "EKF3 IMU0 is using GPS")
        elif (aid is AidSource.NONE and self._aiding
              and core.ekf.seconds_unaided(t) >= self.p.stopped_aiding_s):
            self._aiding = False
            core.statustext(SEV_INFO, "EKF3 IMU0 stopped aiding")
            core.statustext(SEV_INFO, "EKF3 IMU1 stopped aiding")
        if self._next_lane_pair_s is not None and t + 1e-9 >= self._next_lane_pair_s:
            self._lane_switch_pair(self._next_lane_pair_s)
        while self._texts and self._texts[0][0] <= t + 1e-9:
            _, sev, text = self._texts.pop(0)
            core.statustext(sev, text)
        runoff = self.runoff_active(core)
        core.ekf.runoff = (self.p.extnav_runoff_accel_m_s2, self.p.extnav_runoff_m_s) if runoff else None
        if not core.armed:
            self.ekf_failsafe = False  # ekf_check only runs when armed
            return
        bad = aid is AidSource.NONE and core.ekf.seconds_unaided(core.t_s) >= self.p.ekf_failsafe_delay_s
        if bad and not self.ekf_failsafe:
            self.ekf_failsafe = True
            if not runoff:  # running off, the estimate goes on diverging (measured)
                core.ekf.freeze(core.vehicle.state)  # EKF falls back to constant-position mode
            core.statustext(SEV_CRITICAL, "EKF variance")
            act = self.p.fs_ekf_action
            if act == 3 or (core.mode.needs_position and act == 1):
                if core.mode.name != "LAND":
                    core.switch_mode(self.land_mode, reason="EKF failsafe")
                    core.statustext(SEV_CRITICAL, "EKF Failsafe: changed to LAND Mode")
            elif core.mode.needs_position and act == 2:
                core.switch_mode(self.mode("ALT_HOLD"), reason="EKF failsafe")
                core.statustext(SEV_CRITICAL, "EKF Failsafe: changed to ALT_HOLD Mode")
        elif not bad and self.ekf_failsafe and aid is not AidSource.NONE:
            self.ekf_failsafe = False
            core.statustext(SEV_CRITICAL, "EKF Failsafe Cleared")


def make_rules(flavour: str, scenario: Scenario) -> Rules:
    """Rules for ``px4`` or ``ardupilot``; raises ValueError for anything else."""
    if flavour == "px4":
        return Px4Rules(scenario.px4)
    if flavour == "ardupilot":
        return ArduPilotRules(scenario.ardupilot)
    raise ValueError(f"flavour must be px4 or ardupilot, got {flavour!r}")
