"""``FakeAutopilot``: the one owner of the fake's state.

MAVLink messages in (``handle``), time in (``advance(now_s)``), MAVLink messages out (the list
``advance`` returns), truth out (``truth_record``). No sockets, no clock, no sleeping: the
shell in ``cli`` does IO and real time, tests drive time directly.

Each physics step (``1 / physics_hz``): scenario events, the scenario's auto sequence, GPS
sampling, the estimator, the flavour's failsafes, the flight mode's demand, wind and the truth
dynamics, landing/disarm bookkeeping; then due stream messages are built.
"""

from __future__ import annotations

import collections
import copy
import logging
import math
import random
import struct
from dataclasses import dataclass
from typing import Any, Callable, Optional

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from .estimator import AidSource, Estimator
from .flavours import (
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_FAILED,
    MAV_RESULT_UNSUPPORTED,
    MSG_ATTITUDE,
    MSG_AUTOPILOT_VERSION,
    MSG_DISTANCE_SENSOR,
    MSG_EXTENDED_SYS_STATE,
    MSG_GLOBAL_POSITION_INT,
    MSG_GPS_RAW_INT,
    MSG_HEARTBEAT,
    MSG_HOME_POSITION,
    MSG_LOCAL_POSITION_NED,
    MSG_SYS_STATUS,
    MSG_VFR_HUD,
    SEV_INFO,
    SEV_WARNING,
    Behaviour,
    FlightMode,
    Rules,
    SetpointRule,
    make_rules,
)
from .geo import LatLonAlt, LocalTangentPlane, wrap_pi
from .terrain_link import Rangefinder, Terrain
from .gps import GpsModel, GpsSample
from .scenario import Event, Scenario
from .vehicle import Demand, HorizontalKind, Multicopter, WindModel, climb_towards, velocity_towards

log = logging.getLogger("fake_autopilot")

LANDED_UNDEFINED = 0
LANDED_ON_GROUND = 1
LANDED_IN_AIR = 2
LANDED_TAKEOFF = 3
LANDED_LANDING = 4
LANDED_NAMES = {0: "UNDEFINED", 1: "ON_GROUND", 2: "IN_AIR", 3: "TAKEOFF", 4: "LANDING"}

FORCE_DISARM_MAGIC = 21196
"""COMPONENT_ARM_DISARM param2 that forces disarming in flight (both autopilots)."""

CMD_SET_EKF_SOURCE_SET = 42007

LINK_COMPANION = 0
"""The link the companion (the daemon) is on: ``--mavlink``."""
LINK_GCS = 1
"""A second link, a ground station's (``--gcs-mavlink``); messages are routed between the two."""


@dataclass
class Routed:
    """A message received on one link and forwarded as it came (its bytes: the sender's ids,
    sequence and signature kept) to another, as both autopilots route MAVLink."""

    msg: Any
    buf: bytes

    def get_type(self) -> str:
        return self.msg.get_type()

    def get_srcSystem(self) -> int:  # noqa: N802 (pymavlink's name)
        return self.msg.get_srcSystem()

    def get_srcComponent(self) -> int:  # noqa: N802
        return self.msg.get_srcComponent()


@dataclass
class Setpoint:
    """The latest accepted SET_POSITION_TARGET_*, converted to the local east/north/up frame."""

    kind: str
    """``pos``, ``vel``, ``posvel`` or ``acc``."""
    t_s: float
    """When it arrived."""
    e_m: float = 0.0
    n_m: float = 0.0
    u_m: float = 0.0
    ve_m_s: float = 0.0
    vn_m_s: float = 0.0
    vu_m_s: float = 0.0
    ae_m_s2: float = 0.0
    an_m_s2: float = 0.0
    au_m_s2: float = 0.0
    yaw_rad: Optional[float] = None
    yaw_rate_rad_s: Optional[float] = None


def _cdeg(yaw_rad: float) -> int:
    return int(round(math.degrees(yaw_rad) % 360.0 * 100)) % 36000


def _u16(x: float) -> int:
    return 65535 if not math.isfinite(x) else max(0, min(65534, int(round(x))))


class FakeAutopilot:
    """The fake autopilot. Construct, then alternate ``handle``/``advance``."""

    def __init__(
        self,
        flavour: str,
        scenario: Scenario,
        seed: int = 0,
        sysid: int = 1,
        compid: int = 1,
        announce_modes: bool = False,
        terrain: Optional[Terrain] = None,
        rangefinder: Optional[Rangefinder] = None,
    ) -> None:
        self.sc = scenario
        self.terrain = terrain or Terrain(1, 0.0)
        """Ground height of the world (sitl/terrain.py, the camera renderer's too); flat by default.
        The barometric height (``u_m``) stays relative to the home ground."""
        self.rangefinder = rangefinder
        """Downward rangefinder (DISTANCE_SENSOR), None: not fitted."""
        self.flavour = flavour
        self.rules: Rules = make_rules(flavour, scenario)
        for ev in scenario.events:
            if ev.event == "pilot_mode_change":
                try:
                    self.rules.mode(ev.params["mode"])
                except KeyError:
                    raise ValueError(
                        f"events: pilot_mode_change mode {ev.params['mode']!r} is not a {flavour} mode "
                        f"(known: {', '.join(self.rules.mode_names())})"
                    ) from None
        self.sysid = sysid
        self.compid = compid
        self.announce_modes = announce_modes
        self.home: LatLonAlt = scenario.home
        self.ltp = LocalTangentPlane(self.home)
        root = random.Random(seed)
        self.wind = WindModel(copy.copy(scenario.wind), random.Random(root.getrandbits(64)))
        self.vehicle = Multicopter(params=scenario.vehicle)
        fix_ok = scenario.gps.fix_type_ok or self.rules.default_fix_type
        self.gps = GpsModel(scenario.gps, random.Random(root.getrandbits(64)), fix_type_ok=fix_ok,
                            first_fix_s=self.rules.first_fix_s)
        self.ekf = Estimator(scenario.estimator, random.Random(root.getrandbits(64)))
        self._noise = random.Random(root.getrandbits(64))
        self.dt_s = 1.0 / scenario.physics_hz
        self.t_s = 0.0
        """Simulation time: seconds since start."""
        self.mission = [self._resolve_wp(w) for w in scenario.mission]
        """Mission waypoints (east, north, up) in metres from home."""

        self.mode: FlightMode = self.rules.initial_mode
        self.armed = False
        self.home_set = False
        """EKF origin / home known (first usable GPS fix, or SET_GPS_GLOBAL_ORIGIN)."""
        self.takeoff_alt_m = scenario.takeoff_alt_m
        """Target height of AUTO.TAKEOFF (PX4) and the scenario's takeoff."""
        self.user_takeoff_u_m: Optional[float] = None
        """ArduPilot NAV_TAKEOFF in progress: target height; None when not taking off."""
        self.takeoff_complete = False
        """Set when a takeoff (either flavour) reached its height."""
        self.hold_e_m = self.hold_n_m = self.hold_u_m = 0.0
        self.mission_index = 0
        self.mission_done = False
        self.mission_phase = "wp"
        self.rtl_phase = "climb"
        self.rtl_u_m = 0.0
        self.landed_for_s = 0.0
        self.battery_pct = 100.0

        self.setpoint: Optional[Setpoint] = None
        self.sp_last_t_s: Optional[float] = None
        """Arrival of the last valid setpoint (PX4 offboard signal)."""
        self.sp_stream_start_t_s: Optional[float] = None
        """Start of the current uninterrupted setpoint stream."""
        min_rate = scenario.px4.offboard_min_rate_hz
        self.sp_max_gap_s = 1.0 / min_rate + 0.1
        """Largest gap between setpoints that still counts as one stream."""
        self.extnav_times: collections.deque[float] = collections.deque(maxlen=400)
        """Arrival times of external-nav messages (rate checks)."""
        self.extnav_last_t_s: Optional[float] = None
        self.extnav_seen = False

        self.stream_intervals: dict[int, Optional[float]] = {
            mid: 1.0 / hz for mid, hz in self.rules.default_streams(self).items() if hz > 0
        }
        """Streamed message id -> interval in seconds (None: off)."""
        self._next_due: dict[int, float] = {}
        self._outbox: list[Any] = []
        self.gcs_link = False
        """A second (ground-station) link exists: ``advance`` also fills ``take_gcs``."""
        self._gcs_outbox: list[Any] = []
        self._routes: dict[tuple[int, int], int] = {}
        """(system, component) -> the link it was last heard on (ArduPilot MAVLink_routing)."""
        self.routed_count: dict[tuple[str, int, int, int], int] = {}
        """(type, src system, src component, to link) -> how many were forwarded."""
        self._events: list[Event] = list(scenario.events)
        self._event_idx = 0
        self.link_down_until_s = -1.0
        self.gps_sample: Optional[GpsSample] = None
        """Latest receiver report (None while the receiver is silent)."""
        self._next_gps_t_s = 0.0
        self._auto_state = "wait" if scenario.auto.arm_at_s is not None else "done"
        self._auto_retry_t_s = 0.0
        self.wind_e_m_s = self.wind_n_m_s = 0.0
        self._builders: dict[int, Callable[[], Any]] = {
            MSG_HEARTBEAT: self._msg_heartbeat,
            MSG_SYS_STATUS: self._msg_sys_status,
            MSG_GPS_RAW_INT: self._msg_gps_raw_int,
            MSG_ATTITUDE: self._msg_attitude,
            MSG_LOCAL_POSITION_NED: self._msg_local_position_ned,
            MSG_GLOBAL_POSITION_INT: self._msg_global_position_int,
            MSG_VFR_HUD: self._msg_vfr_hud,
            MSG_HOME_POSITION: self._msg_home_position,
            MSG_EXTENDED_SYS_STATE: self._msg_extended_sys_state,
            MSG_DISTANCE_SENSOR: self._msg_distance_sensor,
        }
        # Prime the estimator so that t = 0 already has a position (if GPS is healthy).
        self._sample_gps()
        self.ekf.step(0.0, 0.0, self.vehicle.state, self.rules.allowed_aid_sources(self), False)
        self._update_home()

    # ================================================================ public interface
    def advance(self, now_s: float) -> list[Any]:
        """Run physics steps up to ``now_s``; return the MAVLink messages to send on the
        companion link (none while the link is dropped). With ``gcs_link``, HEARTBEAT and
        STATUSTEXT go to the ground-station link too (``take_gcs``); the streams stay on the
        companion link (per-link stream rates are not modelled)."""
        while self.t_s + self.dt_s <= now_s + 1e-9:
            self._step()
            self._emit_streams()
        out, self._outbox = self._outbox, []
        if self.gcs_link:
            self._gcs_outbox.extend(
                m for m in out if not isinstance(m, Routed) and m.get_type() in ("HEARTBEAT", "STATUSTEXT"))
        return [] if self.link_down else out

    def take_gcs(self) -> list[Any]:
        """Messages for the ground-station link since the last call (none while dropped)."""
        out, self._gcs_outbox = self._gcs_outbox, []
        return [] if self.link_down else out

    def _route(self, msg: Any, src: tuple[int, int], link: int) -> None:
        """Forward ``msg`` from ``link`` to the other link as ArduPilot's MAVLink_routing does
        (and PX4's forwarding, measured): no target or target system 0, to every other link;
        a target elsewhere, to the link that target was heard on. Learns the sender's link."""
        self._routes[src] = link
        if not self.gcs_link:
            return
        other = LINK_GCS if link == LINK_COMPANION else LINK_COMPANION
        ts = getattr(msg, "target_system", None)
        tc = getattr(msg, "target_component", None)
        if ts is None or ts == 0:
            forward = True
        elif ts != self.sysid:
            forward = any(s == ts and lk == other for (s, _), lk in self._routes.items())
        else:
            forward = tc is not None and tc not in (0, self.compid) and self._routes.get((ts, tc)) == other
        if not forward:
            return
        try:
            buf = bytes(msg.get_msgbuf())
        except Exception:  # a message built in a test without a header
            return
        (self._gcs_outbox if other == LINK_GCS else self._outbox).append(Routed(msg, buf))
        key = (msg.get_type(), src[0], src[1], other)
        if key not in self.routed_count:
            log.info("routing %s from %d/%d to the %s link", key[0], src[0], src[1],
                     "ground-station" if other == LINK_GCS else "companion")
        self.routed_count[key] = self.routed_count.get(key, 0) + 1

    @property
    def link_down(self) -> bool:
        """True during a scenario ``link_drop``: nothing is sent or received."""
        return self.t_s < self.link_down_until_s

    def handle(self, msg: Any, link: int = LINK_COMPANION) -> None:
        """Process one received MAVLink message (at the current simulation time) from the
        companion link or (``LINK_GCS``) the ground-station link: route it, then act on it if
        it is for us. What it makes us answer goes back on the link it came from."""
        if self.link_down:
            return
        try:
            src = (msg.get_srcSystem(), msg.get_srcComponent())
        except Exception:  # a message built in a test without a header
            src = (255, 190)
        if src == (self.sysid, self.compid):
            return  # our own echo
        self._route(msg, src, link)
        if link == LINK_GCS:
            mark = len(self._outbox)
            self._handle(msg, src)
            answers = self._outbox[mark:]
            del self._outbox[mark:]
            # STATUSTEXTs a command causes go to every link (``advance`` copies them to this
            # one), as the autopilot's own texts; the rest answers the ground station only.
            self._gcs_outbox.extend(m for m in answers if m.get_type() != "STATUSTEXT")
            self._outbox.extend(m for m in answers if m.get_type() == "STATUSTEXT")
            return
        self._handle(msg, src)

    def _handle(self, msg: Any, src: tuple[int, int]) -> None:
        kind = msg.get_type()
        if kind == "COMMAND_LONG":
            if self._for_me(msg.target_system, msg.target_component):
                p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
                self._command(msg.command, p, src)
        elif kind == "COMMAND_INT":
            if self._for_me(msg.target_system, msg.target_component):
                p = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z]
                self._command(msg.command, p, src)
        elif kind == "SET_MODE":
            if msg.target_system in (0, self.sysid):
                p2, p3 = self.rules.custom_to_set_mode_params(msg.custom_mode)
                res = self._do_set_mode(float(msg.base_mode), p2, p3)
                self._ack(11, res, src)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            if self._for_me(msg.target_system, msg.target_component):
                self._setpoint_local(msg)
        elif kind == "SET_POSITION_TARGET_GLOBAL_INT":
            if self._for_me(msg.target_system, msg.target_component):
                self._setpoint_global(msg)
        elif kind == "VISION_POSITION_ESTIMATE":
            self._extnav(msg.x, msg.y)
        elif kind == "ODOMETRY":
            if msg.frame_id in (1, 16, 18, 20) and msg.quality >= 0:
                self._extnav(msg.x, msg.y)
        elif kind == "PARAM_REQUEST_READ":
            if self._for_me(msg.target_system, msg.target_component):
                self._param_read(msg)
        elif kind == "TIMESYNC":
            # Both autopilots answer a request (tc1 = 0) with their own time in tc1 (ns since
            # boot) and the request's ts1 mirrored, addressed to the requester (MAVLink
            # timesync v2; ArduPilot GCS_MAVLINK::handle_timesync, PX4 MavlinkTimesync).
            # (This pymavlink's TIMESYNC has no target fields: the answer is broadcast.)
            if msg.tc1 == 0 and getattr(msg, "target_system", 0) in (0, self.sysid):
                self._outbox.append(mavlink.MAVLink_timesync_message(int(self.t_s * 1e9), msg.ts1))
        elif kind == "SET_GPS_GLOBAL_ORIGIN":
            if msg.target_system in (0, self.sysid) and not self.home_set:
                self.home_set = True
                log.info("EKF origin set by SET_GPS_GLOBAL_ORIGIN (frames keep the scenario home)")

    def _param_read(self, msg: Any) -> None:
        """PARAM_REQUEST_READ by name (param_index -1) or index: one PARAM_VALUE (REAL32);
        an unknown name gets no answer, as on ArduPilot."""
        params = self.rules.parameters()
        names = list(params)
        pid = msg.param_id
        name = (pid.decode("ascii", "replace") if isinstance(pid, bytes) else str(pid)).rstrip("\x00")
        if msg.param_index >= 0:
            if msg.param_index >= len(names):
                return
            name = names[msg.param_index]
        if name not in params:
            return
        value, ptype = params[name], mavlink.MAV_PARAM_TYPE_REAL32
        if name in self.rules.int_parameters:
            # PX4's bytewise encoding: the int32's bytes carried in the float field.
            value = struct.unpack("<f", struct.pack("<i", int(value)))[0]
            ptype = mavlink.MAV_PARAM_TYPE_INT32
        self._outbox.append(mavlink.MAVLink_param_value_message(
            name.encode("ascii"), value, ptype, len(names), names.index(name)))

    def truth_record(self) -> dict[str, Any]:
        """Ground truth now (what really happens, whatever the autopilot reports)."""
        s = self.vehicle.state
        lla = self.ltp.to_lla(s.e_m, s.n_m, s.u_m)
        return {
            "t_s": round(self.t_s, 4),
            "flavour": self.flavour,
            "x_e_m": round(s.e_m, 4),
            "y_n_m": round(s.n_m, 4),
            "z_u_m": round(s.u_m, 4),
            "lat_deg": round(lla.lat_deg, 9),
            "lon_deg": round(lla.lon_deg, 9),
            "alt_m": round(lla.alt_m, 4),
            "vel_e_m_s": round(s.ve_m_s, 4),
            "vel_n_m_s": round(s.vn_m_s, 4),
            "vel_u_m_s": round(s.vu_m_s, 4),
            "roll_rad": round(s.roll_rad, 5),
            "pitch_rad": round(s.pitch_rad, 5),
            "yaw_rad": round(s.yaw_rad, 5),
            "mode": self.mode.name,
            "armed": self.armed,
            "landed_state": LANDED_NAMES[self.landed_state],
            "gps": self.gps.state_name,
            "gps_fix_type": None if self.gps_sample is None else self.gps_sample.fix_type,
            "vision_in_use": self.ekf.aid is AidSource.EXTNAV,
            "ekf_aid": self.ekf.aid.value,
            "pos_ok": self.rules.position_ok(self),
            "est_x_e_m": round(self.ekf.est_e_m, 4),
            "est_y_n_m": round(self.ekf.est_n_m, 4),
            "est_z_u_m": round(self.ekf.est_u_m, 4),
            "wind_e_m_s": round(self.wind_e_m_s, 3),
            "wind_n_m_s": round(self.wind_n_m_s, 3),
            "link_up": not self.link_down,
            "ekf_source_set": getattr(self.rules, "source_set", None),
            "ground_u_m": round(self.terrain.height_m(s.e_m, s.n_m), 4),
        }

    # ================================================================ actions (also used by rules)
    def statustext(self, severity: int, text: str) -> None:
        """Queue a STATUSTEXT (50 characters at most, as MAVLink allows)."""
        log.info("STATUSTEXT[%d] %s", severity, text)
        self._outbox.append(mavlink.MAVLink_statustext_message(severity, text[:50].encode("ascii", "replace")))

    def switch_mode(self, mode: FlightMode, reason: str) -> None:
        """Enter ``mode`` unconditionally (checks are the caller's business)."""
        if mode.name == self.mode.name:
            return
        log.info("mode %s -> %s (%s) at t=%.2f", self.mode.name, mode.name, reason, self.t_s)
        self.mode = mode
        self._init_mode_state()
        if self.announce_modes:
            self.statustext(SEV_INFO, f"Mode {mode.name}")

    def request_mode(self, mode: FlightMode, source: str) -> int:
        """Mode change as a command or the pilot asks for it: flavour checks, then switch.
        Returns the MAV_RESULT."""
        res, text = self.rules.check_mode_entry(self, mode)
        if res == MAV_RESULT_ACCEPTED:
            self.switch_mode(mode, reason=source)
        else:
            log.info("mode %s refused (%s): %s", mode.name, source, text)
            if text:
                self.statustext(SEV_WARNING, text)
        return res

    def arm(self, source: str) -> int:
        """Arm if the flavour allows; returns the MAV_RESULT."""
        if self.armed:
            return MAV_RESULT_ACCEPTED
        res, text = self.rules.check_arm(self)
        if res != MAV_RESULT_ACCEPTED:
            log.info("arming refused (%s): %s", source, text)
            if text:
                self.statustext(SEV_WARNING, text)
            return res
        self.armed = True
        self.landed_for_s = 0.0
        self.takeoff_complete = False
        log.info("armed (%s) at t=%.2f in %s", source, self.t_s, self.mode.name)
        self._init_mode_state()
        return MAV_RESULT_ACCEPTED

    def disarm(self, force: bool, source: str) -> int:
        """Disarm; refused in flight unless forced."""
        if not self.armed:
            return MAV_RESULT_ACCEPTED
        if not self.vehicle.state.on_ground and not force:
            text = "Disarming denied: not landed"
            self.statustext(SEV_WARNING, text)
            return self.rules.arm_rejected_result
        self.armed = False
        self.user_takeoff_u_m = None
        log.info("disarmed (%s) at t=%.2f", source, self.t_s)
        return MAV_RESULT_ACCEPTED

    def start_user_takeoff(self, alt_m: float) -> None:
        """ArduPilot-style takeoff in the current mode to ``alt_m`` above home."""
        self.user_takeoff_u_m = alt_m
        self.takeoff_complete = False
        e, n = self.ekf.est_e_m, self.ekf.est_n_m
        self.hold_e_m, self.hold_n_m, self.hold_u_m = e, n, alt_m
        self.setpoint = None

    def gps_fail(self, kind: str, **params: float) -> None:
        """Inject a GPS failure now (the receiver reports it at once: fix_type drops within
        one GPS_RAW_INT interval)."""
        self.gps.fail(kind, self.t_s, **params)
        self._sample_gps()

    def gps_restore(self) -> None:
        """End any GPS failure now."""
        self.gps.restore()
        self._sample_gps()

    @property
    def landed_state(self) -> int:
        """MAV_LANDED_STATE as EXTENDED_SYS_STATE reports it."""
        s = self.vehicle.state
        b = self.mode.behaviour
        if s.on_ground and (not self.armed or self.rules.land_detector_ok(self)):
            return LANDED_ON_GROUND
        if s.on_ground:
            # ArduCopter reports ON_GROUND only once its land detector fired (land_complete;
            # GCS_MAVLINK_Copter::landed_state), else LANDING in a landing mode, else IN_AIR.
            landing = b is Behaviour.LAND or (b is Behaviour.RTL and self.rtl_phase == "land")
            return LANDED_LANDING if landing else LANDED_IN_AIR
        if self.armed and (
            b is Behaviour.TAKEOFF
            or self.user_takeoff_u_m is not None
            or (b is Behaviour.MISSION and self.mission_phase == "takeoff")
        ):
            return LANDED_TAKEOFF
        if b is Behaviour.LAND or (b is Behaviour.RTL and self.rtl_phase == "land"):
            return LANDED_LANDING
        return LANDED_IN_AIR

    # ================================================================ physics step
    def _step(self) -> None:
        dt = self.dt_s
        self.t_s = round(self.t_s + dt, 9)
        t = self.t_s
        self._run_events(t)
        self._auto_sequence(t)
        if t + 1e-9 >= self._next_gps_t_s:
            self._sample_gps()
        s = self.vehicle.state
        self.ekf.step(dt, t, s, self.rules.allowed_aid_sources(self), self.rules.extnav_healthy(self))
        self._update_home()
        self.rules.tick(self)
        demand = self._demand()
        self.wind_e_m_s, self.wind_n_m_s = self.wind.step(dt)
        if self.ekf.frozen_en_m is not None:
            verr_e = verr_n = 0.0
        else:
            verr_e, verr_n = self.ekf.err_ve_m_s, self.ekf.err_vn_m_s
        self.vehicle.step(dt, demand, self.wind_e_m_s, self.wind_n_m_s, verr_e, verr_n)
        self._ground_bookkeeping(dt)
        if self.armed:
            self.battery_pct = max(0.0, self.battery_pct - 0.04 * dt)

    def _sample_gps(self) -> None:
        s = self.vehicle.state
        self.gps_sample = self.gps.sample(self.t_s, s.e_m, s.n_m, s.u_m, s.ve_m_s, s.vn_m_s, s.vu_m_s)
        if self.gps_sample is not None:
            self.ekf.on_gps(self.gps_sample, s)
        self._next_gps_t_s = self.t_s + 1.0 / self.sc.gps.rate_hz

    def _update_home(self) -> None:
        if not self.home_set and self.ekf.aid is AidSource.GPS:
            self.home_set = True
            log.info("home / EKF origin set at t=%.2f", self.t_s)

    def _run_events(self, t: float) -> None:
        while self._event_idx < len(self._events) and self._events[self._event_idx].t_s <= t + 1e-9:
            ev = self._events[self._event_idx]
            self._event_idx += 1
            self._apply_event(ev)

    def _apply_event(self, ev: Event) -> None:
        p = ev.params
        log.info("event %s %s at t=%.2f", ev.event, p, self.t_s)
        if ev.event == "gps_fail":
            self.gps_fail(p["kind"], **{k: v for k, v in p.items() if k != "kind"})
        elif ev.event == "gps_restore":
            self.gps_restore()
        elif ev.event == "pilot_mode_change":
            self.request_mode(self.rules.mode(p["mode"]), source="pilot")
        elif ev.event == "pilot_arm":
            self.arm(source="pilot")
        elif ev.event == "pilot_disarm":
            self.disarm(force=False, source="pilot")
        elif ev.event == "link_drop":
            self.link_down_until_s = self.t_s + p["duration_s"]
        elif ev.event == "wind_change":
            w = self.wind.params
            w.e_m_s = p.get("e_m_s", w.e_m_s)
            w.n_m_s = p.get("n_m_s", w.n_m_s)
            w.gust_std_m_s = p.get("gust_std_m_s", w.gust_std_m_s)
            w.gust_tau_s = p.get("gust_tau_s", w.gust_tau_s)

    def _auto_sequence(self, t: float) -> None:
        """Scenario ``auto``: arm, take off, fly the mission (as a pilot / GCS would)."""
        a = self.sc.auto
        st = self._auto_state
        if st == "done":
            return
        if st == "wait":
            if a.arm_at_s is None or t < a.arm_at_s or t < self._auto_retry_t_s:
                return
            if self.flavour == "ardupilot" and self.mode.name != "GUIDED" and a.takeoff:
                if self.request_mode(self.rules.mode("GUIDED"), source="scenario") != MAV_RESULT_ACCEPTED:
                    self._auto_retry_t_s = t + 1.0  # no position yet (before the first fix)
                    return
            if self.arm(source="scenario") != MAV_RESULT_ACCEPTED:
                self._auto_retry_t_s = t + 1.0
                return
            if a.takeoff:
                if self.flavour == "px4":
                    self.takeoff_alt_m = self.sc.takeoff_alt_m
                    self.request_mode(self.rules.mode("AUTO.TAKEOFF"), source="scenario")
                else:
                    self.start_user_takeoff(self.sc.takeoff_alt_m)
                self._auto_state = "takeoff"
            else:
                self._auto_state = "climbed"
            return
        if st == "takeoff":
            expected = ("AUTO.TAKEOFF", "AUTO.LOITER") if self.flavour == "px4" else ("GUIDED",)
            if not self.armed or self.mode.name not in expected:
                self._auto_state = "done"  # someone else took over
                return
            if self.takeoff_complete and not self.vehicle.state.on_ground:
                self._auto_state = "climbed"
            return
        if st == "climbed":
            if a.mission and self.mission:
                self.request_mode(self.rules.mission_mode, source="scenario")
            self._auto_state = "done"

    def _ground_bookkeeping(self, dt: float) -> None:
        s = self.vehicle.state
        if self.armed and s.on_ground and not self.rules.land_detector_ok(self):
            self.landed_for_s = 0.0  # touched down, but the land detector does not say so
        elif self.armed and s.on_ground:
            self.landed_for_s += dt
            b = self.mode.behaviour
            landing = b is Behaviour.LAND or (b is Behaviour.RTL and self.rtl_phase == "land")
            if landing and self.landed_for_s >= self.rules.land_disarm_s:
                self.disarm(force=True, source="landed")
            elif self.landed_for_s >= self.rules.idle_disarm_s and self.user_takeoff_u_m is None:
                self.disarm(force=True, source="auto-disarm on ground")
        else:
            self.landed_for_s = 0.0

    # ================================================================ flight modes
    def _init_mode_state(self) -> None:
        """Capture hold points etc. when a mode is entered (or on arming)."""
        s = self.vehicle.state
        est_e, est_n, est_u = self.ekf.est_e_m, self.ekf.est_n_m, self.ekf.est_u_m
        self.hold_e_m, self.hold_n_m = est_e, est_n
        self.hold_u_m = est_u if not s.on_ground else 0.0
        self.user_takeoff_u_m = None
        b = self.mode.behaviour
        if b is Behaviour.BRAKE:
            ve, vn = self.ekf.est_ve_m_s, self.ekf.est_vn_m_s
            v = math.hypot(ve, vn)
            if v > 0.1:
                d = v * v / (2.0 * self.vehicle.params.max_accel_h_m_s2)
                self.hold_e_m += ve / v * d
                self.hold_n_m += vn / v * d
        elif b is Behaviour.GUIDED:
            self.setpoint = None  # a fresh GUIDED holds where it is
        elif b is Behaviour.RTL:
            self.rtl_phase = "climb"
            self.rtl_u_m = max(self.rules.rtl_alt_m, est_u)
        elif b is Behaviour.MISSION:
            if self.mission_done:
                self.mission_index, self.mission_done = 0, False
            self.mission_phase = "takeoff" if s.on_ground else "wp"
        elif b is Behaviour.TAKEOFF:
            self.takeoff_complete = False

    def _hold_xy(self, e_m: float, n_m: float, speed_m_s: float, can_h: bool) -> tuple[HorizontalKind, float, float]:
        if not can_h:
            return HorizontalKind.LEVEL, 0.0, 0.0
        ve, vn = velocity_towards(
            self.ekf.est_e_m, self.ekf.est_n_m, e_m, n_m, speed_m_s, decel_m_s2=0.5 * self.vehicle.params.max_accel_h_m_s2
        )
        return HorizontalKind.VELOCITY, ve, vn

    def _climb(self, to_u_m: float, max_climb_m_s: Optional[float] = None) -> float:
        vp = self.vehicle.params
        return climb_towards(self.ekf.est_u_m, to_u_m, max_climb_m_s or vp.max_climb_m_s, vp.max_descent_m_s)

    def _demand(self) -> Demand:
        if not self.armed:
            return Demand(motors_on=False)
        rules, vp = self.rules, self.vehicle.params
        s = self.vehicle.state
        can_h = rules.horizontal_control_possible(self)
        cruise = min(self.sc.cruise_speed_m_s, vp.max_speed_h_m_s)
        est_u = self.ekf.est_u_m
        b = self.mode.behaviour
        d = Demand()

        if self.user_takeoff_u_m is not None:  # ArduPilot NAV_TAKEOFF in any mode
            d.kind, d.ve_m_s, d.vn_m_s = self._hold_xy(self.hold_e_m, self.hold_n_m, cruise, can_h)
            if b is Behaviour.ALT_HOLD:
                d.kind, d.ve_m_s, d.vn_m_s = HorizontalKind.LEVEL, 0.0, 0.0
            d.vu_m_s = self._climb(self.user_takeoff_u_m, rules.takeoff_speed_m_s)
            if est_u >= self.user_takeoff_u_m - 0.5 and not s.on_ground:
                self.hold_u_m = self.user_takeoff_u_m
                self.user_takeoff_u_m = None
                self.takeoff_complete = True
            return d

        if b is Behaviour.ALT_HOLD:
            d.kind = HorizontalKind.LEVEL
            d.vu_m_s = self._climb(self.hold_u_m)
        elif b in (Behaviour.POS_HOLD, Behaviour.BRAKE):
            d.kind, d.ve_m_s, d.vn_m_s = self._hold_xy(self.hold_e_m, self.hold_n_m, cruise, can_h)
            d.vu_m_s = self._climb(self.hold_u_m)
        elif b is Behaviour.TAKEOFF:
            d.kind, d.ve_m_s, d.vn_m_s = self._hold_xy(self.hold_e_m, self.hold_n_m, cruise, can_h)
            d.vu_m_s = self._climb(self.takeoff_alt_m, rules.takeoff_speed_m_s)
            if est_u >= self.takeoff_alt_m - 0.5 and not s.on_ground:
                self.takeoff_complete = True
                self.switch_mode(rules.loiter_mode, reason="takeoff complete")
                self.hold_u_m = self.takeoff_alt_m
        elif b is Behaviour.MISSION:
            self._mission_demand(d, can_h, cruise)
        elif b in (Behaviour.GUIDED, Behaviour.OFFBOARD):
            self._setpoint_demand(d, can_h, cruise)
        elif b is Behaviour.LAND:
            d.kind, d.ve_m_s, d.vn_m_s = self._hold_xy(self.hold_e_m, self.hold_n_m, cruise, can_h)
            d.vu_m_s = -rules.land_speed_m_s(est_u)
        elif b is Behaviour.RTL:
            self._rtl_demand(d, can_h, cruise)
        # Only takeoff, missions and PX4 OFFBOARD leave the ground by themselves; ArduCopter GUIDED
        # stays landed (whatever the targets say) until NAV_TAKEOFF, handled above.
        if s.on_ground and b not in (Behaviour.TAKEOFF, Behaviour.MISSION, Behaviour.OFFBOARD):
            d.vu_m_s = min(d.vu_m_s, 0.0)
        return d

    def _face_travel(self, d: Demand) -> None:
        if d.kind is HorizontalKind.VELOCITY and math.hypot(d.ve_m_s, d.vn_m_s) > 1.0:
            d.yaw_rad = math.atan2(d.ve_m_s, d.vn_m_s)

    def _mission_demand(self, d: Demand, can_h: bool, cruise: float) -> None:
        if not self.mission:
            d.kind, d.ve_m_s, d.vn_m_s = self._hold_xy(self.hold_e_m, self.hold_n_m, cruise, can_h)
            d.vu_m_s = self._climb(self.hold_u_m)
            return
        if self.mission_phase == "takeoff":
            alt = self.mission[self.mission_index][2]
            d.kind, d.ve_m_s, d.vn_m_s = self._hold_xy(self.hold_e_m, self.hold_n_m, cruise, can_h)
            d.vu_m_s = self._climb(alt, self.rules.takeoff_speed_m_s)
            if self.ekf.est_u_m >= alt - 1.0 and not self.vehicle.state.on_ground:
                self.mission_phase = "wp"
            return
        e, n, u = self.mission[self.mission_index]
        d.kind, d.ve_m_s, d.vn_m_s = self._hold_xy(e, n, cruise, can_h)
        d.vu_m_s = self._climb(u)
        self._face_travel(d)
        dist = math.hypot(e - self.ekf.est_e_m, n - self.ekf.est_n_m)
        if dist <= self.sc.wp_radius_m and abs(u - self.ekf.est_u_m) <= 1.0:
            log.info("waypoint %d reached at t=%.2f", self.mission_index, self.t_s)
            if self.mission_index + 1 < len(self.mission):
                self.mission_index += 1
            else:
                self.mission_done = True
                self.switch_mode(self.rules.loiter_mode, reason="mission complete")
                self.hold_e_m, self.hold_n_m, self.hold_u_m = e, n, u

    def _rtl_demand(self, d: Demand, can_h: bool, cruise: float) -> None:
        est_u = self.ekf.est_u_m
        if self.rtl_phase == "climb":
            d.kind, d.ve_m_s, d.vn_m_s = self._hold_xy(self.hold_e_m, self.hold_n_m, cruise, can_h)
            d.vu_m_s = self._climb(self.rtl_u_m)
            if est_u >= self.rtl_u_m - 0.5:
                self.rtl_phase = "return"
        elif self.rtl_phase == "return":
            d.kind, d.ve_m_s, d.vn_m_s = self._hold_xy(0.0, 0.0, cruise, can_h)
            d.vu_m_s = self._climb(self.rtl_u_m)
            self._face_travel(d)
            if math.hypot(self.ekf.est_e_m, self.ekf.est_n_m) <= self.sc.wp_radius_m or not can_h:
                self.rtl_phase = "land"
                self.hold_e_m, self.hold_n_m = (0.0, 0.0) if can_h else (self.ekf.est_e_m, self.ekf.est_n_m)
        else:
            d.kind, d.ve_m_s, d.vn_m_s = self._hold_xy(self.hold_e_m, self.hold_n_m, cruise, can_h)
            d.vu_m_s = -self.rules.land_speed_m_s(est_u)

    def _setpoint_demand(self, d: Demand, can_h: bool, cruise: float) -> None:
        sp = self.setpoint
        vp = self.vehicle.params
        if sp is None or not can_h:
            d.kind, d.ve_m_s, d.vn_m_s = self._hold_xy(self.hold_e_m, self.hold_n_m, cruise, can_h)
            d.vu_m_s = self._climb(self.hold_u_m)
            if sp is not None and sp.kind in ("vel", "acc"):
                d.vu_m_s = sp.vu_m_s  # vertical velocity still follows (baro is fine)
            return
        timeout = self.rules.velocity_timeout_s
        stale = timeout is not None and self.t_s - sp.t_s > timeout
        speed = cruise if self.rules.guided_speed_from_cruise else vp.max_speed_h_m_s
        if sp.kind == "pos" or (sp.kind == "posvel" and stale):
            d.kind, d.ve_m_s, d.vn_m_s = self._hold_xy(sp.e_m, sp.n_m, speed, can_h)
            d.vu_m_s = self._climb(sp.u_m)
            if sp.yaw_rad is None and sp.yaw_rate_rad_s is None:
                self._face_travel(d)
        elif sp.kind == "vel":
            if stale:  # GUID_TIMEOUT: the vehicle stops
                d.kind, d.ve_m_s, d.vn_m_s, d.vu_m_s = HorizontalKind.VELOCITY, 0.0, 0.0, 0.0
            else:
                d.kind, d.ve_m_s, d.vn_m_s, d.vu_m_s = HorizontalKind.VELOCITY, sp.ve_m_s, sp.vn_m_s, sp.vu_m_s
        elif sp.kind == "posvel":
            ce, cn = velocity_towards(self.ekf.est_e_m, self.ekf.est_n_m, sp.e_m, sp.n_m, vp.max_speed_h_m_s)
            d.kind, d.ve_m_s, d.vn_m_s = HorizontalKind.VELOCITY, sp.ve_m_s + ce, sp.vn_m_s + cn
            d.vu_m_s = sp.vu_m_s + self._climb(sp.u_m)
        elif sp.kind == "acc":
            if stale:
                d.kind, d.ve_m_s, d.vn_m_s, d.vu_m_s = HorizontalKind.VELOCITY, 0.0, 0.0, 0.0
            else:
                d.kind, d.ve_m_s, d.vn_m_s = HorizontalKind.ACCEL, sp.ae_m_s2, sp.an_m_s2
                d.vu_m_s = self.ekf.est_vu_m_s + 0.5 * sp.au_m_s2
        if sp.yaw_rad is not None:
            d.yaw_rad = sp.yaw_rad
        elif sp.yaw_rate_rad_s is not None:
            d.yaw_rate_rad_s = sp.yaw_rate_rad_s

    # ================================================================ inputs
    def _for_me(self, target_system: int, target_component: int) -> bool:
        return target_system in (0, self.sysid) and target_component in (0, self.compid)

    def _ack(self, command: int, result: int, src: tuple[int, int]) -> None:
        self._outbox.append(mavlink.MAVLink_command_ack_message(command, result, 0, 0, src[0], src[1]))

    def _do_set_mode(self, p1: float, p2: float, p3: float) -> int:
        mode, res, text = self.rules.decode_set_mode(p1, p2, p3)
        if mode is None:
            if text:
                self.statustext(SEV_WARNING, text)
            return res
        return self.request_mode(mode, source="command")

    def _command(self, cmd: int, p: list[float], src: tuple[int, int]) -> None:
        extra: list[Any] = []
        first_new = len(self._outbox)  # the ACK goes before any STATUSTEXT the command causes
        if cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            res = self._set_message_interval(int(p[0]), p[1])
        elif cmd in (mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_GET_HOME_POSITION,
                     mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            mid = {mavlink.MAV_CMD_GET_HOME_POSITION: MSG_HOME_POSITION,
                   mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: MSG_AUTOPILOT_VERSION}.get(cmd, int(p[0]))
            if mid == MSG_AUTOPILOT_VERSION:
                built, res = self._msg_autopilot_version(), MAV_RESULT_ACCEPTED
            elif mid in self._builders:
                built = self._builders[mid]()  # None when it has nothing to say (no home yet)
                res = MAV_RESULT_ACCEPTED if built is not None else MAV_RESULT_FAILED
            else:
                built, res = None, MAV_RESULT_UNSUPPORTED
            if built is not None:
                extra.append(built)
        elif cmd == mavlink.MAV_CMD_DO_SET_MODE:
            res = self._do_set_mode(p[0], p[1], p[2])
        elif cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] >= 0.5:
                res = self.arm(source="command")
            else:
                res = self.disarm(force=abs(p[1] - FORCE_DISARM_MAGIC) < 0.5, source="command")
        elif cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            res, text = self.rules.takeoff(self, p[6])
            if text:
                self.statustext(SEV_WARNING, text)
        elif cmd == mavlink.MAV_CMD_NAV_LAND:
            res = self.request_mode(self.rules.land_mode, source="command")
        elif cmd == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            res = self.request_mode(self.rules.rtl_mode, source="command")
        elif cmd == CMD_SET_EKF_SOURCE_SET:
            res = self.rules.ekf_source_set(self, int(round(p[0])))
        else:
            res = MAV_RESULT_UNSUPPORTED
        log.debug("command %d %s -> result %d", cmd, p, res)
        self._outbox.insert(first_new, mavlink.MAVLink_command_ack_message(cmd, res, 0, 0, src[0], src[1]))
        self._outbox.extend(extra)

    def _set_message_interval(self, msg_id: int, interval_us: float) -> int:
        if msg_id not in self._builders or not self.rules.can_set_interval(msg_id):
            return MAV_RESULT_FAILED
        if interval_us < -0.5:
            self.stream_intervals[msg_id] = None
        elif abs(interval_us) < 0.5:
            hz = self.rules.default_streams(self).get(msg_id, 0.0)
            self.stream_intervals[msg_id] = 1.0 / hz if hz > 0 else None
        else:
            self.stream_intervals[msg_id] = max(interval_us, 1000.0) / 1e6
        self._next_due[msg_id] = self.t_s
        log.info("stream %d interval -> %s s", msg_id, self.stream_intervals[msg_id])
        return MAV_RESULT_ACCEPTED

    def _store_setpoint(self, sp: Setpoint) -> None:
        t = self.t_s
        if self.sp_last_t_s is None or t - self.sp_last_t_s > self.sp_max_gap_s:
            self.sp_stream_start_t_s = t
        self.sp_last_t_s = t
        self.setpoint = sp
        if self.mode.behaviour is Behaviour.GUIDED and not self.vehicle.state.on_ground:
            self.user_takeoff_u_m = None  # a target sent during a GUIDED takeoff replaces it

    def _fill_setpoint(self, rule: SetpointRule, e: float, n: float, u: float, ve: float, vn: float, vu: float,
                       ae: float, an: float, au: float, yaw: float, yaw_rate: float) -> Setpoint:
        return Setpoint(
            kind=rule.kind, t_s=self.t_s, e_m=e, n_m=n, u_m=u, ve_m_s=ve, vn_m_s=vn, vu_m_s=vu,
            ae_m_s2=ae, an_m_s2=an, au_m_s2=au,
            yaw_rad=yaw if rule.use_yaw and math.isfinite(yaw) else None,
            yaw_rate_rad_s=yaw_rate if (rule.use_yaw_rate and not rule.use_yaw and math.isfinite(yaw_rate)) else None,
        )

    def _setpoint_local(self, m: Any) -> None:
        rule = self.rules.accept_setpoint(self, m.coordinate_frame, m.type_mask, global_frame=False)
        if rule is None:
            log.debug("setpoint ignored: frame %d mask %d in %s", m.coordinate_frame, m.type_mask, self.mode.name)
            return
        vals = [m.x, m.y, m.z, m.vx, m.vy, m.vz, m.afx, m.afy, m.afz]
        vals = [v if math.isfinite(v) else 0.0 for v in vals]
        x, y, z, vx, vy, vz, ax, ay, az = vals
        frame = m.coordinate_frame
        if frame in (8, 9):  # BODY_NED / BODY_OFFSET_NED: forward/right rotated by the heading
            c, s = math.cos(self.vehicle.state.yaw_rad), math.sin(self.vehicle.state.yaw_rad)
            x, y = x * c - y * s, x * s + y * c
            vx, vy = vx * c - vy * s, vx * s + vy * c
            ax, ay = ax * c - ay * s, ax * s + ay * c
        if frame in (7, 8, 9):  # positions relative to the vehicle
            e, n, u = self.ekf.est_e_m + y, self.ekf.est_n_m + x, self.ekf.est_u_m - z
        else:
            e, n, u = y, x, -z
        self._store_setpoint(self._fill_setpoint(rule, e, n, u, vy, vx, -vz, ay, ax, -az, m.yaw, m.yaw_rate))

    def _setpoint_global(self, m: Any) -> None:
        frame = m.coordinate_frame
        if frame not in (0, 3, 5, 6, 10, 11):
            return
        rule = self.rules.accept_setpoint(self, frame, m.type_mask, global_frame=True)
        if rule is None:
            return
        if rule.kind in ("pos", "posvel"):
            enu = self.ltp.to_enu(m.lat_int / 1e7, m.lon_int / 1e7, self.home.alt_m)
            u = m.alt - self.home.alt_m if frame in (0, 5) else m.alt
            e, n = enu.e_m, enu.n_m
        else:
            e = n = u = 0.0
        vx, vy, vz = (v if math.isfinite(v) else 0.0 for v in (m.vx, m.vy, m.vz))
        ax, ay, az = (v if math.isfinite(v) else 0.0 for v in (m.afx, m.afy, m.afz))
        self._store_setpoint(self._fill_setpoint(rule, e, n, u, vy, vx, -vz, ay, ax, -az, m.yaw, m.yaw_rate))

    def _extnav(self, x_n_m: float, y_e_m: float) -> None:
        if not (math.isfinite(x_n_m) and math.isfinite(y_e_m)):
            return
        t = self.t_s
        self.extnav_times.append(t)
        self.extnav_last_t_s = t
        self.extnav_seen = True
        self.ekf.on_extnav(t, y_e_m, x_n_m, self.vehicle.state)

    # ================================================================ outputs
    def _emit_streams(self) -> None:
        t = self.t_s
        for mid, interval in self.stream_intervals.items():
            if interval is None:
                continue
            due = self._next_due.get(mid, t)
            if t + 1e-9 >= due:
                built = self._builders[mid]()
                if built is not None:
                    self._outbox.append(built)
                due += interval
                if due < t:
                    due = t + interval
                self._next_due[mid] = due

    def _boot_ms(self) -> int:
        return int(self.t_s * 1000)

    def _msg_heartbeat(self) -> Any:
        m = self.mode
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        base |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if m.guided or m.auto:
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if m.auto:
            base |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED
        if self.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if self.rules.failsafe_active():
            status = mavlink.MAV_STATE_CRITICAL
        elif self.armed:
            status = mavlink.MAV_STATE_ACTIVE
        else:
            status = mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, self.rules.autopilot_type, base, m.custom_mode, status, 3
        )

    def _msg_sys_status(self) -> Any:
        sensors = (
            mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
            | mavlink.MAV_SYS_STATUS_AHRS | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
        )
        if self.extnav_seen:
            sensors |= mavlink.MAV_SYS_STATUS_SENSOR_VISION_POSITION
        health = sensors
        g = self.gps_sample
        if g is None or g.fix_type < 3 or self.gps.failure is not None:
            health &= ~mavlink.MAV_SYS_STATUS_SENSOR_GPS
        if not self.rules.position_ok(self):
            health &= ~mavlink.MAV_SYS_STATUS_AHRS
        if not self.rules.extnav_healthy(self):
            health &= ~mavlink.MAV_SYS_STATUS_SENSOR_VISION_POSITION
        volt_mv = int(14800 + 2000 * self.battery_pct / 100.0)
        current_ca = 1500 if self.armed and not self.vehicle.state.on_ground else (200 if self.armed else 50)
        return mavlink.MAVLink_sys_status_message(
            sensors, sensors, health, 250, volt_mv, current_ca, int(self.battery_pct), 0, 0, 0, 0, 0, 0
        )

    def _msg_gps_raw_int(self) -> Any:
        g = self.gps_sample
        if g is None:
            return None  # receiver silent: GPS_RAW_INT stops
        lla = self.ltp.to_lla(g.e_m, g.n_m, g.u_m)
        speed = math.hypot(g.ve_m_s, g.vn_m_s)
        cog = _cdeg(math.atan2(g.ve_m_s, g.vn_m_s)) if speed > 0.3 else 65535
        has_pos = g.fix_type >= 2
        return mavlink.MAVLink_gps_raw_int_message(
            int(g.t_s * 1e6), g.fix_type,
            int(round(lla.lat_deg * 1e7)) if has_pos or g.e_m or g.n_m else 0,
            int(round(lla.lon_deg * 1e7)) if has_pos or g.e_m or g.n_m else 0,
            int(round(lla.alt_m * 1000)),
            _u16(g.hdop * 100), _u16(g.vdop * 100), _u16(speed * 100), cog, g.satellites,
            int(round(lla.alt_m * 1000)),
            min(int(g.h_acc_m * 1000), 2**32 - 1) if math.isfinite(g.h_acc_m) else 2**32 - 1,
            min(int(g.v_acc_m * 1000), 2**32 - 1) if math.isfinite(g.v_acc_m) else 2**32 - 1,
            min(int(g.vel_acc_m_s * 1000), 2**32 - 1) if math.isfinite(g.vel_acc_m_s) else 2**32 - 1,
            0, 0,
        )

    def _msg_global_position_int(self) -> Any:
        if not self.home_set and self.rules.zero_global_before_origin:
            # Measured on ArduCopter SITL: lat = lon = 0 until the first fix (alt, velocities 0:
            # assumed, the unset location).
            return mavlink.MAVLink_global_position_int_message(
                self._boot_ms(), 0, 0, 0, 0, 0, 0, 0, _cdeg(self.vehicle.state.yaw_rad))
        if not self.home_set or not self.rules.global_position_visible(self):
            return None
        ekf = self.ekf
        lla = self.ltp.to_lla(ekf.est_e_m, ekf.est_n_m, ekf.est_u_m)
        return mavlink.MAVLink_global_position_int_message(
            self._boot_ms(), int(round(lla.lat_deg * 1e7)), int(round(lla.lon_deg * 1e7)),
            int(round((self.home.alt_m + ekf.est_u_m) * 1000)), int(round(ekf.est_u_m * 1000)),
            int(round(ekf.est_vn_m_s * 100)), int(round(ekf.est_ve_m_s * 100)), int(round(-ekf.est_vu_m_s * 100)),
            _cdeg(self.vehicle.state.yaw_rad),
        )

    def _msg_local_position_ned(self) -> Any:
        if not self.home_set:
            return None
        ekf = self.ekf
        return mavlink.MAVLink_local_position_ned_message(
            self._boot_ms(), ekf.est_n_m, ekf.est_e_m, -ekf.est_u_m, ekf.est_vn_m_s, ekf.est_ve_m_s, -ekf.est_vu_m_s
        )

    def _msg_attitude(self) -> Any:
        s = self.vehicle.state
        n = self._noise
        # ATTITUDE's rollspeed/pitchspeed/yawspeed are body rates (the gyros: ArduPilot sends
        # ahrs.get_gyro(), PX4 vehicle_angular_velocity), not Euler angle rates.
        phi, theta = s.roll_rad, s.pitch_rad
        p_b = s.roll_rate_rad_s - s.yaw_rate_rad_s * math.sin(theta)
        q_b = s.pitch_rate_rad_s * math.cos(phi) + s.yaw_rate_rad_s * math.sin(phi) * math.cos(theta)
        r_b = -s.pitch_rate_rad_s * math.sin(phi) + s.yaw_rate_rad_s * math.cos(phi) * math.cos(theta)
        return mavlink.MAVLink_attitude_message(
            self._boot_ms(), phi + n.gauss(0, 0.002), theta + n.gauss(0, 0.002), wrap_pi(s.yaw_rad), p_b, q_b, r_b,
        )

    def _msg_distance_sensor(self) -> Any:
        """DISTANCE_SENSOR of the downward rangefinder: the range along the body's down axis to
        the terrain, in cm (MAVLink: readings outside [min, max] are invalid; out of range
        high is sent as max + 1 cm, below min as what it reads)."""
        rf = self.rangefinder
        if rf is None:
            return None
        s = self.vehicle.state
        r = rf.range_m(self.terrain, (s.e_m, s.n_m, s.u_m), s.roll_rad, s.pitch_rad, s.yaw_rad, self._noise)
        cm = rf.max_cm + 1 if r is None else max(0, min(65535, int(round(r * 100.0))))
        return mavlink.MAVLink_distance_sensor_message(
            self._boot_ms(), rf.min_cm, rf.max_cm, cm, mavlink.MAV_DISTANCE_SENSOR_LASER, 0,
            mavlink.MAV_SENSOR_ROTATION_PITCH_270, rf.covariance_cm2,
        )

    def _msg_vfr_hud(self) -> Any:
        s = self.vehicle.state
        air = math.hypot(s.ve_m_s - self.wind_e_m_s, s.vn_m_s - self.wind_n_m_s)
        throttle = 0 if not self.armed else int(min(100, max(0, 50 + 10 * s.au_m_s2)))
        return mavlink.MAVLink_vfr_hud_message(
            air, math.hypot(s.ve_m_s, s.vn_m_s), int(math.degrees(s.yaw_rad) % 360), throttle,
            self.home.alt_m + self.ekf.est_u_m, self.ekf.est_vu_m_s,
        )

    def _msg_home_position(self) -> Any:
        if not self.home_set:
            return None
        h = self.home
        return mavlink.MAVLink_home_position_message(
            int(round(h.lat_deg * 1e7)), int(round(h.lon_deg * 1e7)), int(round(h.alt_m * 1000)),
            0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(self.t_s * 1e6),
        )

    def _msg_extended_sys_state(self) -> Any:
        return mavlink.MAVLink_extended_sys_state_message(0, self.landed_state)

    def _msg_autopilot_version(self) -> Any:
        caps = (
            mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
        )
        version = (1 << 24) | (15 << 16) if self.flavour == "px4" else (4 << 24) | (7 << 16)
        return mavlink.MAVLink_autopilot_version_message(
            caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x46414B45, [0] * 18
        )

    # ================================================================ helpers
    def _resolve_wp(self, w: Any) -> tuple[float, float, float]:
        u = w.alt_m if w.alt_m is not None else self.sc.takeoff_alt_m
        if w.lat_deg is not None:
            enu = self.ltp.to_enu(w.lat_deg, w.lon_deg, self.home.alt_m)
            return enu.e_m, enu.n_m, u
        return float(w.e_m), float(w.n_m), u
