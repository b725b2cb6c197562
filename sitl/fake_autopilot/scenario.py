"""Scenario files: what the fake flies and what goes wrong when.

Parsing is strict: an unknown key anywhere is an error (a typo silently falling back to a default
would hide a broken test), every value is type-checked, and all problems are reported together,
each named by its path (``events[2].kind``). The format is documented in
``sitl/README-fake-autopilot.md``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from .estimator import EstimatorParams
from .geo import LatLonAlt
from .gps import FAIL_KINDS, GpsParams
from .vehicle import VehicleParams, WindParams


class ScenarioError(ValueError):
    """A scenario failed validation; ``errors`` lists every problem, each naming its field."""

    def __init__(self, errors: list[str]) -> None:
        super().__init__("invalid scenario:\n  " + "\n  ".join(errors))
        self.errors = errors


@dataclass
class Px4Params:
    """PX4 parameters the fake honours (names follow PX4's where one exists)."""

    com_of_loss_t_s: float = 1.0
    """COM_OF_LOSS_T: offboard setpoint silence that triggers the offboard-loss failsafe."""
    com_obl_rc_act: str = "hold"
    """Offboard-loss action: hold, position, altitude, manual, return, land (see README: the
    real default of COM_OBL_RC_ACT is Position; Hold is this fake's default for a companion)."""
    offboard_min_rate_hz: float = 2.0
    """Setpoint rate needed before OFFBOARD can be entered."""
    offboard_min_stream_s: float = 1.0
    """How long that stream must already have run."""
    ekf2_noaid_tout_s: float = 5.0
    """EKF2_NOAID_TOUT: dead-reckoning time after which the position is invalid."""
    com_pos_fs_eph_m: float = 5.0
    """COM_POS_FS_EPH: horizontal accuracy worse than this invalidates the position."""
    ev_ctrl: bool = True
    """EKF2_EV_CTRL horizontal position fusion enabled (external vision used as an aid)."""
    extnav_timeout_s: float = 0.5
    """External vision older than this does not aid."""
    stream_profile: str = "onboard"
    """Default stream set: ``onboard`` (MAV_MODE onboard link) or ``normal``."""
    mis_takeoff_alt_m: float = 2.5
    """MIS_TAKEOFF_ALT: takeoff height when NAV_TAKEOFF gives none (NaN param7)."""
    rtl_return_alt_m: float = 60.0
    """RTL_RETURN_ALT: return height above home."""
    tko_speed_m_s: float = 1.5
    """MPC_TKO_SPEED: takeoff climb rate."""
    land_speed_m_s: float = 0.7
    """MPC_LAND_SPEED: final descent rate."""
    land_speed_high_m_s: float = 1.0
    """Descent rate above ``land_alt_m`` (MPC_Z_VEL_MAX_DN)."""
    land_alt_m: float = 10.0
    """Height under which the final descent rate applies."""
    com_disarm_land_s: float = 2.0
    """COM_DISARM_LAND: disarm this long after landing."""
    com_disarm_prflt_s: float = 10.0
    """COM_DISARM_PRFLT: disarm when armed on the ground without taking off."""


@dataclass
class ArduPilotParams:
    """ArduCopter parameters the fake honours (names follow ArduPilot's where one exists)."""

    guid_timeout_s: float = 3.0
    """GUID_TIMEOUT: velocity/acceleration targets older than this stop the vehicle."""
    ekf_failsafe_delay_s: float = 8.0
    """Time from the loss of horizontal aiding to "EKF variance" + EKF failsafe (measured on
    ArduCopter 4.7-dev SITL: about 8 s)."""
    fs_ekf_action: int = 1
    """FS_EKF_ACTION: 1 Land, 2 AltHold, 3 Land even in Stabilize."""
    viso_type: int = 1
    """VISO_TYPE: 0 ignores VISION_POSITION_ESTIMATE/ODOMETRY, 1 (MAVLink) uses them."""
    visodom_prearm_check: bool = False
    """Refuse arming ("PreArm: VisOdom: not healthy") until external nav streams, as a real
    ArduCopter with VISO_TYPE set does. Off by default so plain flights can auto-arm."""
    extnav_min_rate_hz: float = 4.0
    """External nav below this rate is not healthy."""
    source_sets: dict[str, str] = field(default_factory=lambda: {"1": "gps", "2": "extnav", "3": "gps"})
    """EK3_SRCn_POSXY per source set: ``gps``, ``extnav`` or ``none``."""
    rtl_alt_m: float = 15.0
    """RTL_ALT: return height above home."""
    takeoff_speed_m_s: float = 2.5
    """Takeoff climb rate (PILOT_SPEED_UP / WPNAV_SPEED_UP)."""
    land_speed_m_s: float = 0.5
    """LAND_SPEED: final descent rate."""
    land_speed_high_m_s: float = 1.5
    """Descent rate above ``land_alt_low_m`` (WPNAV_SPEED_DN)."""
    land_alt_low_m: float = 10.0
    """LAND_ALT_LOW: height under which LAND_SPEED applies."""
    disarm_delay_s: float = 10.0
    """DISARM_DELAY: disarm when armed and landed this long (LAND disarms at touch-down)."""
    first_fix_s: float = 0.8
    """The GPS receiver's first fix comes this long after boot; until then GPS_RAW_INT has no
    fix and GLOBAL_POSITION_INT carries lat = lon = 0 (measured on ArduCopter 4.7-dev SITL:
    first fix at 10.0 s; the default is shorter to keep test flights short, 0 = at boot)."""
    extnav_runoff_m_s: float = 11.5
    """On a source set whose horizontal position is ExtNav, once the vision data that was in
    use stops, the EKF's velocity error grows to this speed and the position controller, holding
    the diverging estimate, runs the vehicle off at it; the land detector never fires, so a
    touchdown does not disarm (measured on ArduCopter 4.7-dev SITL: 10-13 m/s while descending
    in LAND, no disarm within 4-5 minutes). 0 turns it off (the pre-2026-12-17 fake)."""
    extnav_runoff_accel_m_s2: float = 1.0
    """Growth rate of that velocity error (not measured: chosen so that the top speed is
    reached about 10 s after the vision stopped)."""
    lane_switch_texts: bool = True
    """After MAV_CMD_SET_EKF_SOURCE_SET to an ExtNav set: "EKF3 lane switch 1" (CRITICAL) and
    "EKF primary changed:1" (WARNING) 60 ms later, back to lane 0 0.2 s after that, and the
    pair again every ``lane_switch_period_s`` on that set (measured on ArduCopter 4.7-dev SITL)."""
    lane_switch_period_s: float = 14.0
    """Period of the repeated lane-switch pair (measured: 14 s)."""
    stopped_aiding_s: float = 15.0
    """Unaided this long: "EKF3 IMU0 stopped aiding", "EKF3 IMU1 stopped aiding" (measured: 7 s
    after the EKF failsafe, 15 s after a GPS cut). Only after it does a new source print "EKF3
    IMU0 is using ..." (EKF3 prints it when aiding starts, not on a source change)."""


@dataclass
class WaypointSpec:
    """A mission waypoint: local ``e_m``/``n_m`` from home, or ``lat_deg``/``lon_deg``.
    ``alt_m`` is above home; None means the scenario's ``takeoff_alt_m``."""

    e_m: Optional[float] = None
    n_m: Optional[float] = None
    lat_deg: Optional[float] = None
    lon_deg: Optional[float] = None
    alt_m: Optional[float] = None


@dataclass
class AutoSpec:
    """Scenario-driven flight: arm at ``arm_at_s``, take off, fly the mission."""

    arm_at_s: Optional[float] = None
    """When to arm (seconds after start); None: wait for commands on the ground."""
    takeoff: bool = True
    """Take off to ``takeoff_alt_m`` after arming."""
    mission: bool = True
    """Fly the mission in AUTO after the takeoff, then loiter at the last waypoint."""


@dataclass
class Event:
    """A timed scenario event."""

    t_s: float
    """When (seconds after start)."""
    event: str
    """Event name: see ``EVENT_KEYS``."""
    params: dict[str, Any] = field(default_factory=dict)
    """Event-specific parameters."""


_JAM_KEYS = {"h_acc_growth_m_s", "sat_loss_per_s", "fix_2d_h_acc_m", "fix_lost_h_acc_m"}
_SPOOF_KEYS = {"offset_e_m", "offset_n_m", "offset_u_m", "rate_e_m_s", "rate_n_m_s", "rate_u_m_s", "max_offset_m"}

EVENT_KEYS: dict[str, tuple[set[str], set[str]]] = {
    # event: (required keys, optional keys)
    "gps_fail": ({"kind"}, _JAM_KEYS | _SPOOF_KEYS),
    "gps_restore": (set(), set()),
    "pilot_mode_change": ({"mode"}, set()),
    "pilot_arm": (set(), set()),
    "pilot_disarm": (set(), set()),
    "link_drop": ({"duration_s"}, set()),
    "wind_change": (set(), {"e_m_s", "n_m_s", "gust_std_m_s", "gust_tau_s"}),
}
"""Events and their parameters (all numbers except ``kind`` and ``mode``, which are strings)."""


@dataclass
class Scenario:
    """A whole scenario. ``Scenario()`` is the built-in default with no mission."""

    description: str = ""
    home: LatLonAlt = field(default_factory=lambda: LatLonAlt(47.397742, 8.545594, 488.0))
    takeoff_alt_m: float = 30.0
    cruise_speed_m_s: float = 8.0
    """Mission and GUIDED/RTL horizontal speed (WPNAV_SPEED / MPC_XY_CRUISE)."""
    wp_radius_m: float = 2.0
    """A waypoint is reached within this horizontal distance (WPNAV_RADIUS / NAV_ACC_RAD)."""
    physics_hz: float = 100.0
    wind: WindParams = field(default_factory=WindParams)
    auto: AutoSpec = field(default_factory=AutoSpec)
    mission: list[WaypointSpec] = field(default_factory=list)
    events: list[Event] = field(default_factory=list)
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    gps: GpsParams = field(default_factory=GpsParams)
    estimator: EstimatorParams = field(default_factory=EstimatorParams)
    px4: Px4Params = field(default_factory=Px4Params)
    ardupilot: ArduPilotParams = field(default_factory=ArduPilotParams)


def default_scenario() -> Scenario:
    """Built-in scenario: auto-arm at 2 s, take off to 30 m, fly an 80 m square, loiter."""
    return Scenario(
        description="built-in: takeoff to 30 m, 80 m square mission, loiter at the last waypoint",
        auto=AutoSpec(arm_at_s=2.0, takeoff=True, mission=True),
        mission=[
            WaypointSpec(e_m=0.0, n_m=80.0),
            WaypointSpec(e_m=80.0, n_m=80.0),
            WaypointSpec(e_m=80.0, n_m=0.0),
            WaypointSpec(e_m=0.0, n_m=0.0),
        ],
    )


# --- parsing ------------------------------------------------------------------------------

def _type_ok(value: Any, tp: Any) -> bool:
    origin = typing.get_origin(tp)
    if tp is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if tp is bool:
        return isinstance(value, bool)
    if tp is str:
        return isinstance(value, str)
    if origin is typing.Union:
        return any(_type_ok(value, a) for a in typing.get_args(tp))
    if tp is type(None):
        return value is None
    if origin is dict:
        kt, vt = typing.get_args(tp)
        return isinstance(value, dict) and all(_type_ok(k, kt) and _type_ok(v, vt) for k, v in value.items())
    return False


def _type_name(tp: Any) -> str:
    if typing.get_origin(tp) is typing.Union:
        return " or ".join(_type_name(a) for a in typing.get_args(tp))
    return {float: "number", int: "integer", bool: "boolean", str: "string", type(None): "null"}.get(
        tp, getattr(tp, "__name__", str(tp))
    )


def _flat(cls: type, data: Any, path: str, errors: list[str], base: Any = None) -> Any:
    """Build a dataclass of plain fields from a JSON object, strictly."""
    obj = base if base is not None else cls()
    if not isinstance(data, dict):
        errors.append(f"{path}: expected an object, got {type(data).__name__}")
        return obj
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for key, value in data.items():
        if key not in names:
            errors.append(f"{path}.{key}: unknown key (allowed: {', '.join(sorted(names))})")
            continue
        tp = hints[key]
        if not _type_ok(value, tp):
            errors.append(f"{path}.{key}: expected {_type_name(tp)}, got {value!r}")
            continue
        setattr(obj, key, float(value) if tp is float else value)
    return obj


def _positive(errors: list[str], path: str, value: float, allow_zero: bool = False) -> None:
    if value < 0 or (value == 0 and not allow_zero):
        errors.append(f"{path}: must be {'>= 0' if allow_zero else '> 0'}, got {value!r}")


def parse_scenario(data: Any, source: str = "scenario") -> Scenario:
    """Validate a decoded JSON document into a ``Scenario``; raises ``ScenarioError``."""
    errors: list[str] = []
    sc = Scenario()
    if not isinstance(data, dict):
        raise ScenarioError([f"{source}: expected a JSON object at the top level"])
    top = {f.name for f in dataclasses.fields(Scenario)}
    for key in data:
        if key not in top:
            errors.append(f"{key}: unknown key (allowed: {', '.join(sorted(top))})")

    if "description" in data:
        if isinstance(data["description"], str):
            sc.description = data["description"]
        else:
            errors.append("description: expected string")
    for key in ("takeoff_alt_m", "cruise_speed_m_s", "wp_radius_m", "physics_hz"):
        if key in data:
            v = data[key]
            if _type_ok(v, float):
                setattr(sc, key, float(v))
                _positive(errors, key, float(v))
            else:
                errors.append(f"{key}: expected number, got {v!r}")
    if sc.physics_hz < 50:
        errors.append(f"physics_hz: must be >= 50, got {sc.physics_hz!r}")

    if "home" in data:
        h = data["home"]
        if not isinstance(h, dict):
            errors.append("home: expected an object with lat_deg, lon_deg, alt_m")
        else:
            allowed = {"lat_deg", "lon_deg", "alt_m"}
            for k in h:
                if k not in allowed:
                    errors.append(f"home.{k}: unknown key (allowed: alt_m, lat_deg, lon_deg)")
            vals = {}
            for k in sorted(allowed):
                if k not in h:
                    errors.append(f"home.{k}: missing")
                elif not _type_ok(h[k], float):
                    errors.append(f"home.{k}: expected number, got {h[k]!r}")
                else:
                    vals[k] = float(h[k])
            if len(vals) == 3:
                if not -90 <= vals["lat_deg"] <= 90:
                    errors.append(f"home.lat_deg: must be within [-90, 90], got {vals['lat_deg']}")
                if not -180 <= vals["lon_deg"] <= 180:
                    errors.append(f"home.lon_deg: must be within [-180, 180], got {vals['lon_deg']}")
                sc.home = LatLonAlt(vals["lat_deg"], vals["lon_deg"], vals["alt_m"])

    for key, cls in (
        ("wind", WindParams),
        ("auto", AutoSpec),
        ("vehicle", VehicleParams),
        ("gps", GpsParams),
        ("estimator", EstimatorParams),
        ("px4", Px4Params),
        ("ardupilot", ArduPilotParams),
    ):
        if key in data:
            setattr(sc, key, _flat(cls, data[key], key, errors))
    merged_sets = {"1": "gps", "2": "extnav", "3": "gps"}
    merged_sets.update(sc.ardupilot.source_sets)
    sc.ardupilot.source_sets = merged_sets
    if sc.px4.com_obl_rc_act not in ("hold", "position", "altitude", "manual", "return", "land"):
        errors.append(f"px4.com_obl_rc_act: must be one of hold, position, altitude, manual, return, land; got {sc.px4.com_obl_rc_act!r}")
    if sc.px4.stream_profile not in ("onboard", "normal"):
        errors.append(f"px4.stream_profile: must be onboard or normal, got {sc.px4.stream_profile!r}")
    if sc.ardupilot.fs_ekf_action not in (1, 2, 3):
        errors.append(f"ardupilot.fs_ekf_action: must be 1, 2 or 3, got {sc.ardupilot.fs_ekf_action!r}")
    for k, v in sc.ardupilot.source_sets.items():
        if k not in ("1", "2", "3"):
            errors.append(f"ardupilot.source_sets.{k}: source sets are 1, 2, 3")
        if v not in ("gps", "extnav", "none"):
            errors.append(f"ardupilot.source_sets.{k}: must be gps, extnav or none, got {v!r}")
    if sc.gps.fix_type_ok is not None and sc.gps.fix_type_ok < 3:
        errors.append(f"gps.fix_type_ok: a healthy fix must be 3 or more, got {sc.gps.fix_type_ok}")
    _positive(errors, "gps.rate_hz", sc.gps.rate_hz)
    for name in ("first_fix_s", "extnav_runoff_m_s", "extnav_runoff_accel_m_s2"):
        _positive(errors, f"ardupilot.{name}", getattr(sc.ardupilot, name), allow_zero=True)
    for name in ("lane_switch_period_s", "stopped_aiding_s"):
        _positive(errors, f"ardupilot.{name}", getattr(sc.ardupilot, name))
    if sc.auto.arm_at_s is not None:
        _positive(errors, "auto.arm_at_s", sc.auto.arm_at_s, allow_zero=True)

    if "mission" in data:
        m = data["mission"]
        if not isinstance(m, list):
            errors.append("mission: expected a list of waypoints")
        else:
            sc.mission = []
            for i, w in enumerate(m):
                wp = _flat(WaypointSpec, w, f"mission[{i}]", errors)
                local = wp.e_m is not None or wp.n_m is not None
                glob = wp.lat_deg is not None or wp.lon_deg is not None
                if local and glob:
                    errors.append(f"mission[{i}]: give e_m/n_m or lat_deg/lon_deg, not both")
                elif local and (wp.e_m is None or wp.n_m is None):
                    errors.append(f"mission[{i}]: needs both e_m and n_m")
                elif glob and (wp.lat_deg is None or wp.lon_deg is None):
                    errors.append(f"mission[{i}]: needs both lat_deg and lon_deg")
                elif not local and not glob:
                    errors.append(f"mission[{i}]: needs e_m/n_m or lat_deg/lon_deg")
                sc.mission.append(wp)
    if sc.auto.arm_at_s is not None and sc.auto.mission and not sc.mission:
        if "auto" in data and isinstance(data["auto"], dict) and data["auto"].get("mission") is True:
            errors.append("auto.mission: true but the scenario has no mission waypoints")
        sc.auto.mission = False

    if "events" in data:
        ev = data["events"]
        if not isinstance(ev, list):
            errors.append("events: expected a list")
        else:
            sc.events = [e for e in (_parse_event(i, e, errors) for i, e in enumerate(ev)) if e is not None]
            sc.events.sort(key=lambda e: e.t_s)
    if errors:
        raise ScenarioError(errors)
    return sc


def _parse_event(i: int, e: Any, errors: list[str]) -> Optional[Event]:
    path = f"events[{i}]"
    if not isinstance(e, dict):
        errors.append(f"{path}: expected an object")
        return None
    t = e.get("t_s")
    name = e.get("event")
    ok = True
    if not _type_ok(t, float) or t < 0:
        errors.append(f"{path}.t_s: expected a number >= 0, got {t!r}")
        ok = False
    if name not in EVENT_KEYS:
        errors.append(f"{path}.event: unknown event {name!r} (known: {', '.join(sorted(EVENT_KEYS))})")
        return None
    required, optional = EVENT_KEYS[name]
    params = {k: v for k, v in e.items() if k not in ("t_s", "event")}
    for k in sorted(required - params.keys()):
        errors.append(f"{path}.{k}: missing (required by {name})")
        ok = False
    for k, v in params.items():
        if k not in required | optional:
            errors.append(f"{path}.{k}: unknown key for {name} (allowed: {', '.join(sorted(required | optional)) or 'none'})")
            ok = False
        elif k in ("kind", "mode"):
            if not isinstance(v, str):
                errors.append(f"{path}.{k}: expected string, got {v!r}")
                ok = False
        elif not _type_ok(v, float):
            errors.append(f"{path}.{k}: expected number, got {v!r}")
            ok = False
    if name == "gps_fail" and isinstance(params.get("kind"), str):
        kind = params["kind"]
        if kind not in FAIL_KINDS:
            errors.append(f"{path}.kind: must be one of {', '.join(FAIL_KINDS)}, got {kind!r}")
            ok = False
        else:
            allowed = _JAM_KEYS if kind == "jam" else _SPOOF_KEYS if kind == "spoof" else set()
            for k in params:
                if k != "kind" and k not in allowed:
                    errors.append(f"{path}.{k}: not a parameter of gps_fail kind {kind!r}")
                    ok = False
    if name == "link_drop" and _type_ok(params.get("duration_s"), float) and params["duration_s"] <= 0:
        errors.append(f"{path}.duration_s: must be > 0")
        ok = False
    if not ok:
        return None
    return Event(t_s=float(t), event=name, params={k: (float(v) if not isinstance(v, str) else v) for k, v in params.items()})


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file; raises ``ScenarioError`` (or ``OSError``)."""
    text = Path(path).read_text(encoding="utf-8")
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ScenarioError([f"{path}: not valid JSON: {exc}"]) from exc
    return parse_scenario(data, source=str(path))
