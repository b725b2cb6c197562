#!/usr/bin/env python3
"""The real PX4 SITL (with its SIH simulator) in Homeward's test loop.

Pieces (all Python, pymavlink):

* ``Px4Sih``: one PX4 SITL process (``shared/px4/run-px4-sih.sh WORKDIR N``), logging off
  (``SDLOG_MODE -1``), in its own process group, always killed by ``stop()``.
* ``Px4Gcs``: the ground station on PX4's GCS link (UDP 18570 + N; PX4 answers the address of
  the first packet it receives, so no fixed port 14550 is needed). It sets and reads back
  parameters, uploads a mission (MISSION_ITEM_INT), arms, takes off, flies AUTO.MISSION,
  cuts the GPS (MAV_CMD_INJECT_FAILURE) and logs modes, STATUSTEXT, arming, landed state.
* The truth bridge (same IO thread): SIH's HIL_STATE_QUATERNION (the simulator's true state,
  25 Hz on UDP 19410 + N) is put on the time base of ATTITUDE.time_boot_ms, converted to the
  camera renderer's pose datagrams (ENU metres from the vehicle's initial true position) and
  logged to ``truth.jsonl``. See sitl/README-camera.md, "Real autopilots: PX4 SIH truth bridge".
* ``fly()``: PX4 + bridge + camera renderer + ``homeward run`` (vision configuration, as a new
  user writes it from docs/daemon.md) for one scenario; returns a ``homing_run.Result`` (same
  measurements as the fake's runs) with the PX4 extras.

Only one PX4 of these runs at a time on a machine (a file lock): two PX4 SIH instances plus
renderers and daemons are too much for a 2-core machine running in lockstep at 1x.

Command line: ``python3 sitl/real_autopilot/px4.py baseline|vision|vision-ev0|camera-kill``
prints the summary as JSON (``--keep DIR`` keeps every file of the run).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import fcntl
import json
import math
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Optional

os.environ.setdefault("MAVLINK20", "1")
REPO = Path(__file__).resolve().parents[2]
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
"""Linux: a received datagram carries the kernel's receive time (struct timespec)."""
SITL = REPO / "sitl"
if str(SITL) not in sys.path:
    sys.path.insert(0, str(SITL))

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

import homing_run  # noqa: E402
from fake_autopilot.geo import LatLonAlt, LocalTangentPlane  # noqa: E402

PX4_DIR = Path(os.environ.get("HOMEWARD_PX4_DIR", str(REPO.parent / "shared" / "px4")))
PX4_BIN = PX4_DIR / "bin" / "px4"
RUN_SCRIPT = PX4_DIR / "run-px4-sih.sh"
LOCK_PATH = Path(tempfile.gettempdir()) / "homeward-px4-sitl.lock"
GCS_SYSID, GCS_COMPID = 245, 190

# --------------------------------------------------------------------------- parameters

VISION_PARAMS: dict[str, float] = {
    # Horizontal position from external vision (bit 0 of the bitmask; bit 1 vertical
    # position, bit 2 3-D velocity, bit 3 yaw). PX4's default is 0: vision is ignored.
    # The daemon sends VISION_POSITION_ESTIMATE with the autopilot's own height and attitude,
    # so only the horizontal position is worth fusing; height stays on the baro
    # (EKF2_HGT_REF 1) and yaw on the magnetometer.
    "EKF2_EV_CTRL": 1,
    # 0 (PX4's default, set explicitly): the observation noise is the covariance the message
    # carries (the daemon reports its estimate's sigma: ~0.5 m after a relocalization, growing
    # with the odometry's drift), bounded below by EKF2_EVP_NOISE (0.1 m). 1 would replace it
    # with EKF2_EVP_NOISE whatever the estimate's quality.
    "EKF2_EV_NOISE_MD": 0,
}
"""Parameters for a vision-fed takeover, set over MAVLink (PARAM_SET) before arming."""

BOOT_PARAMS: dict[str, float] = {
    # No ULog (15-20 MB per flight otherwise). Read once at boot by rcS.
    "SDLOG_MODE": -1,
}
"""Set at boot through rcS's ``PX4_PARAM_<NAME>`` environment override."""

VISION_BOOT_PARAMS: dict[str, float] = {
    # Vision latency, ms. Marked reboot_required in PX4 (it sizes EKF2's observation buffers),
    # so it cannot be set over MAVLink in flight: on a vehicle set it and reboot; here it is
    # set at boot. Set when the daemon answered no TIMESYNC, so that PX4 stamped each estimate
    # with its arrival time (Timesync::sync_stamp without a converged sync) and this delay was
    # the whole age of the estimate at arrival: camera frame to arrival, measured median 63 ms,
    # p90 87 ms (``vision_feed_stats``; README-fake-autopilot.md, "Where real PX4 (SIH)
    # differs"). The daemon answers TIMESYNC now; 0 ms was tried and was no better (three
    # flights, docs/benchmarks.md, "PX4 SIH: the landing's last metres"): kept at 60.
    "EKF2_EV_DELAY": 60.0,
}

INT_PARAMS = {"EKF2_EV_CTRL", "EKF2_EV_NOISE_MD", "SYS_FAILURE_EN", "SDLOG_MODE", "SIM_GPS_USED",
              "COM_OBL_RC_ACT", "NAV_DLL_ACT", "COM_RC_IN_MODE", "EKF2_HGT_REF", "EKF2_GPS_CTRL",
              "MAV_SYS_ID", "COM_RCL_EXCEPT"}

# --------------------------------------------------------------------------- PX4 modes

_AUTO_SUB = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND", 7: "RTGS",
             8: "FOLLOW_TARGET", 9: "PRECLAND", 10: "VTOL_TAKEOFF"}
_MAIN = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED", 8: "RATTITUDE",
         9: "SIMPLE", 10: "TERMINATION"}
MODE_NUMBERS = {"AUTO.TAKEOFF": (4, 2), "AUTO.LOITER": (4, 3), "AUTO.MISSION": (4, 4), "AUTO.RTL": (4, 5),
                "AUTO.LAND": (4, 6), "POSCTL": (3, 0), "ALTCTL": (2, 0), "OFFBOARD": (6, 0)}
LANDED = {0: "UNDEFINED", 1: "ON_GROUND", 2: "IN_AIR", 3: "TAKEOFF", 4: "LANDING"}


def px4_mode_name(custom_mode: int) -> str:
    """PX4 custom mode (main << 16 | sub << 24, px4_custom_mode.h) as the fake names it."""
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    if main == 4:
        return "AUTO." + _AUTO_SUB.get(sub, str(sub))
    return _MAIN.get(main, f"MAIN{main}")


def quat_to_euler(q: tuple[float, float, float, float]) -> tuple[float, float, float]:
    """Hamilton quaternion (w, x, y, z), body FRD to NED, to MAVLink ATTITUDE roll, pitch, yaw
    (intrinsic Z-Y-X), radians."""
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def px4_available() -> Optional[str]:
    """None if PX4 SITL can run here, else why not."""
    if not PX4_BIN.exists():
        return f"PX4 SITL not found ({PX4_BIN}; set HOMEWARD_PX4_DIR)"
    if not RUN_SCRIPT.exists():
        return f"{RUN_SCRIPT} missing"
    return None


# --------------------------------------------------------------------------- lock, instance

@contextlib.contextmanager
def px4_lock(timeout_s: float = 1800.0) -> Iterator[None]:
    """Only one PX4 SITL run of ours at a time on this machine (across pytest-xdist workers and
    other users of the repository)."""
    fd = os.open(str(LOCK_PATH), os.O_RDWR | os.O_CREAT, 0o666)
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"another PX4 SITL run held {LOCK_PATH} for {timeout_s} s") from None
                time.sleep(0.5)
        yield
    finally:
        with contextlib.suppress(OSError):
            fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def _udp_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
            return True
        except OSError:
            return False


def pick_instance() -> int:
    """A PX4 instance 1..9 whose ports are all free (0 is left to people running PX4 by hand)."""
    for n in range(1, 10):
        ports = [14540 + n, 14580 + n, 18570 + n, 19410 + n, 19450 + n, 14280 + n, 13030 + n]
        if all(_udp_free(p) for p in ports) and not Path(f"/tmp/px4_lock-{n}").exists():
            return n
    raise RuntimeError("no free PX4 instance 1..9 (ports 14540+N, 18570+N, 19410+N in use)")


# --------------------------------------------------------------------------- PX4 process

class Px4Sih:
    """One PX4 SITL (SIH) process. ``stop()`` kills its process group whatever happened."""

    def __init__(self, workdir: Path, instance: int, boot_params: Optional[dict[str, float]] = None) -> None:
        self.workdir = workdir
        self.instance = instance
        self.rootfs = workdir / f"px4-{instance}"
        self.log_path = workdir / "px4.log"
        # The px4-<module> command links of bin/ are plain files in this copy of the build
        # (the symlinks were flattened), so the start-up script finds no runnable
        # px4-param: give it real links, later in PATH (dash skips non-executable files).
        links = workdir / "px4-links"
        links.mkdir(parents=True, exist_ok=True)
        for f in (PX4_DIR / "bin").glob("px4-*"):
            if f.name != "px4-alias.sh" and not (links / f.name).exists():
                (links / f.name).symlink_to(PX4_BIN)
        env = dict(os.environ)
        env["PATH"] = f"{links}:{env.get('PATH', '/usr/bin:/bin')}"
        for k, v in {**BOOT_PARAMS, **(boot_params or {})}.items():
            env[f"PX4_PARAM_{k}"] = str(int(v)) if float(v).is_integer() else str(v)
        self._logf = open(self.log_path, "w")
        self.proc = subprocess.Popen([str(RUN_SCRIPT), str(self.rootfs), str(instance)], stdout=self._logf,
                                     stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                                     start_new_session=True)
        self.started = time.monotonic()

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self) -> None:
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5)
        else:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.proc.pid, signal.SIGKILL)
        if not self._logf.closed:
            self._logf.close()
        # Logging is off; should a log appear anyway, do not leave 20 MB per run behind.
        shutil.rmtree(self.rootfs / "log", ignore_errors=True)
        for stale in (f"/tmp/px4-sock-{self.instance}", f"/tmp/px4_lock-{self.instance}"):
            with contextlib.suppress(OSError):
                os.unlink(stale)

    def output(self) -> str:
        if not self._logf.closed:
            self._logf.flush()
        return self.log_path.read_text(errors="replace")


# --------------------------------------------------------------------------- GCS + bridge

HIGH_RATE = {"ATTITUDE", "ATTITUDE_QUATERNION", "ATTITUDE_TARGET", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT",
             "POSITION_TARGET_LOCAL_NED", "SERVO_OUTPUT_RAW", "VFR_HUD", "ALTITUDE", "SCALED_PRESSURE",
             "OPEN_DRONE_ID_LOCATION", "OPEN_DRONE_ID_SYSTEM", "BATTERY_STATUS", "SYS_STATUS", "GPS_RAW_INT",
             "HEARTBEAT", "EXTENDED_SYS_STATE", "VISION_POSITION_ESTIMATE", "ESTIMATOR_STATUS", "RC_CHANNELS",
             "UNKNOWN_410", "UNKNOWN_8", "MISSION_CURRENT", "HOME_POSITION", "HIL_ACTUATOR_CONTROLS",
             "TIMESYNC", "PING", "LINK_NODE_STATUS", "UTM_GLOBAL_POSITION", "ESC_STATUS", "ESC_INFO"}
"""Kept only as the latest of their kind (the rest is queued for ``wait_for``)."""


@dataclass
class TruthPose:
    t_boot_s: float
    x_e_m: float
    y_n_m: float
    z_u_m: float
    speed_h_m_s: float


class Px4Gcs:
    """Ground-station link + truth bridge, read by one IO thread; commands from the caller's
    thread (sends are serialized by a lock)."""

    def __init__(self, instance: int, workdir: Path, pose_udp_port: Optional[int] = None) -> None:
        self.instance = instance
        self.sysid = 1 + instance
        self.workdir = workdir
        self.gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{18570 + instance}", source_system=GCS_SYSID,
                                              source_component=GCS_COMPID, dialect="common")
        self.sih = mavutil.mavlink_connection(f"udpin:127.0.0.1:{19410 + instance}", dialect="common")
        self.pose_addr = ("127.0.0.1", pose_udp_port) if pose_udp_port else None
        self._pose_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._send_lock = threading.Lock()
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self.queue: list[tuple[float, Any]] = []
        self._cursor = 0
        self.latest: dict[str, Any] = {}
        self.log_path = workdir / "gcs.jsonl"
        self.truth_path = workdir / "truth.jsonl"
        self.att_path = workdir / "attitude.jsonl"
        self._log = open(self.log_path, "w")
        self._truth = open(self.truth_path, "w")
        self._att = open(self.att_path, "w")
        self._vision = open(workdir / "vision_feed.jsonl", "w")
        self.t0 = time.monotonic()
        # vehicle state (from the autopilot, component 1)
        self.mode: Optional[str] = None
        self.armed: Optional[bool] = None
        self.landed: Optional[str] = None
        self.gps_fix: Optional[int] = None
        self.rel_alt_m: Optional[float] = None
        self.amsl_m: Optional[float] = None
        self.boot_s: Optional[float] = None
        """Latest ATTITUDE.time_boot_ms, seconds."""
        self.home: Optional[LatLonAlt] = None
        self.texts: list[tuple[float, int, str]] = []
        # truth bridge
        self.origin: Optional[LocalTangentPlane] = None
        self.truth_pose: Optional[TruthPose] = None
        self.truth_records: list[dict] = []
        self._att_env: collections.deque[tuple[float, float]] = collections.deque()
        self._offsets: collections.deque[float] = collections.deque(maxlen=200)
        self.offset_s: Optional[float] = None
        """Latest (PX4 time_boot - monotonic wall clock) used for a pose, seconds."""
        self.offset_pairs = 0
        self.hil_time_nonzero = 0
        self.poses_sent = 0
        self._stop = threading.Event()
        self.errors: list[str] = []
        self._last_hb = 0.0
        self.thread = threading.Thread(target=self._run, name="px4-gcs", daemon=True)
        self.thread.start()

    # ---- IO thread
    @staticmethod
    def _stamped(conn: Any, limit: int) -> Iterator[tuple[float, Any]]:
        """Up to `limit` datagrams waiting on `conn`'s socket, parsed, each message with the
        time the kernel received its datagram (SO_TIMESTAMPNS) on the monotonic clock. Not the
        time this thread got round to it: under load that came 100-140 ms late in windows of a
        flight (`truth_time_error`), and the truth poses, which HIL_STATE_QUATERNION does not
        stamp, were put that much late on PX4's time base: the camera rendered a pose at the
        wrong time and the daemon paired it with the wrong attitude."""
        for _ in range(limit):
            try:
                data, anc, _flags, _addr = conn.port.recvmsg(65535, 256)
            except (BlockingIOError, InterruptedError):
                return
            arrival = time.monotonic()
            for level, kind, cdata in anc:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(cdata) >= 16:
                    sec, nsec = struct.unpack("qq", cdata[:16])
                    arrival -= max(0.0, time.time() - (sec + nsec * 1e-9))
            for m in conn.mav.parse_buffer(data) or []:
                yield arrival, m

    def _run(self) -> None:
        import select
        socks = [self.gcs.port, self.sih.port]
        for sock in socks:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        while not self._stop.is_set():
            now = time.monotonic()
            if now - self._last_hb >= 1.0:
                self._last_hb = now
                self.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                                            0, 0, 0, 3))
            try:
                select.select(socks, [], [], 0.05)
            except (OSError, ValueError):
                return
            try:
                for arrival, m in self._stamped(self.gcs, 2000):
                    self._on_gcs(m, arrival)
                for arrival, m in self._stamped(self.sih, 500):
                    self._on_sih(m, arrival)
            except OSError:
                if self._stop.is_set():
                    return
                time.sleep(0.05)
            except Exception as exc:  # a bug in a handler must not end the link silently
                self.errors.append(repr(exc))
                if len(self.errors) <= 5:
                    self._event("io_error", error=repr(exc))

    def _event(self, kind: str, **kw: Any) -> None:
        rec = {"wall_s": round(time.monotonic() - self.t0, 3), "unix_s": round(time.time(), 4), "boot_s": self.boot_s,
               "event": kind, **kw}
        self._log.write(json.dumps(rec) + "\n")
        self._log.flush()

    def _on_gcs(self, m: Any, now: float) -> None:
        t = m.get_type()
        if t == "BAD_DATA":
            return
        src, comp = m.get_srcSystem(), m.get_srcComponent()
        if t == "HEARTBEAT":
            if src == self.sysid and comp == 1:
                mode, armed = px4_mode_name(m.custom_mode), bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                if mode != self.mode or armed != self.armed:
                    self._event("mode", mode=mode, armed=armed, system_status=m.system_status)
                self.mode, self.armed = mode, armed
            elif comp != 1:
                key = f"HEARTBEAT/{src}/{comp}"
                if key not in self.latest:
                    self._event("peer", system=src, component=comp, type=m.type)
                self.latest[key] = m
            return
        if src != self.sysid:
            return
        if t == "ATTITUDE":
            self.boot_s = m.time_boot_ms / 1000.0
            # Lower envelope of (arrival - time_boot) over the last second: the least delayed
            # ATTITUDE tells where PX4's clock is (it runs ~0.5 % slower than the wall clock in
            # lockstep, hence the short window).
            self._att_env.append((now, now - m.time_boot_ms / 1e3))
            while self._att_env and now - self._att_env[0][0] > 1.0:
                self._att_env.popleft()
            self._att.write(json.dumps({"t_boot_s": self.boot_s, "wall_s": round(now - self.t0, 4),
                                        "roll": m.roll, "pitch": m.pitch, "yaw": m.yaw}) + "\n")
        elif t == "GLOBAL_POSITION_INT":
            self.rel_alt_m, self.amsl_m = m.relative_alt / 1000.0, m.alt / 1000.0
        elif t == "GPS_RAW_INT":
            if m.fix_type != self.gps_fix:
                self._event("gps", fix_type=m.fix_type, satellites=m.satellites_visible, eph=m.eph)
            self.gps_fix = m.fix_type
        elif t == "EXTENDED_SYS_STATE":
            landed = LANDED.get(m.landed_state, str(m.landed_state))
            if landed != self.landed:
                self._event("landed_state", state=landed)
            self.landed = landed
        elif t == "HOME_POSITION":
            home = LatLonAlt(m.latitude / 1e7, m.longitude / 1e7, m.altitude / 1e3)
            if self.home is None or abs(home.lat_deg - self.home.lat_deg) > 1e-7 or \
                    abs(home.lon_deg - self.home.lon_deg) > 1e-7:
                self._event("home", lat=home.lat_deg, lon=home.lon_deg, alt_m=home.alt_m)
            self.home = home
        elif t == "STATUSTEXT":
            self.texts.append((now, m.severity, m.text))
            self._event("statustext", severity=m.severity, text=m.text, component=comp)
        elif t == "COMMAND_ACK":
            self._event("ack", command=m.command, result=m.result)
        elif t == "VISION_POSITION_ESTIMATE":
            # Forwarded from the companion's link (PX4 forwards messages without a target):
            # what the daemon feeds PX4's estimator, with its arrival time.
            boot_now = (now - min(d for _, d in self._att_env)) if self._att_env else None
            self._vision.write(json.dumps({"rx_unix_s": time.time(), "rx_boot_s": boot_now, "usec": m.usec,
                                           "n_m": m.x, "e_m": m.y, "var_m2": list(m.covariance)[0],
                                           "reset_counter": getattr(m, "reset_counter", None)}) + "\n")
        elif t == "ESTIMATOR_STATUS" and "ESTIMATOR_STATUS" in self.latest:
            prev = self.latest["ESTIMATOR_STATUS"]
            if prev.flags != m.flags:
                self._event("estimator_flags", flags=m.flags, pos_horiz_accuracy=m.pos_horiz_accuracy)
        with self._cond:
            self.latest[t] = m
            if t not in HIGH_RATE:
                self.queue.append((now, m))
                self._cond.notify_all()

    def _add_offset(self, est: float) -> None:
        self._offsets.append(est)
        self.offset_pairs += 1
        self.offset_s = est

    def _on_sih(self, m: Any, now: float) -> None:
        if m.get_type() != "HIL_STATE_QUATERNION":
            return
        if m.time_usec != 0:
            self.hil_time_nonzero += 1
        if len(self._att_env) < 5:
            return
        # HIL_STATE_QUATERNION.time_usec is 0 with this build (measured), so the pose is put on
        # PX4's time_boot base by its arrival time: PX4's clock now, from the ATTITUDE envelope.
        t_boot = now - min(d for _, d in self._att_env)
        self._add_offset(t_boot - now)
        lat, lon, alt = m.lat / 1e7, m.lon / 1e7, m.alt / 1e3
        if self.origin is None:
            self.origin = LocalTangentPlane(LatLonAlt(lat, lon, alt))
            self._event("truth_origin", lat=lat, lon=lon, alt_m=alt, sim_time_s=m.time_usec / 1e6)
        enu = self.origin.to_enu(lat, lon, alt)
        roll, pitch, yaw = quat_to_euler(tuple(m.attitude_quaternion))
        ve, vn, vu = m.vy / 100.0, m.vx / 100.0, -m.vz / 100.0
        pose = {"t_s": round(t_boot, 6), "x_e_m": enu.e_m, "y_n_m": enu.n_m, "z_u_m": enu.u_m,
                "roll_rad": roll, "pitch_rad": pitch, "yaw_rad": yaw}
        if self.pose_addr is not None:
            with contextlib.suppress(OSError):
                self._pose_sock.sendto(json.dumps(pose).encode(), self.pose_addr)
                self.poses_sent += 1
        lpos = self.latest.get("LOCAL_POSITION_NED")
        rec = {**pose, "sim_time_s": m.time_usec / 1e6, "wall_s": round(now - self.t0, 4),
               "ve_m_s": ve, "vn_m_s": vn, "vu_m_s": vu, "mode": self.mode or "UNKNOWN", "armed": self.armed,
               "landed_state": self.landed or "UNDEFINED", "gps_fix": self.gps_fix,
               "ekf_n_m": lpos.x if lpos is not None else None, "ekf_e_m": lpos.y if lpos is not None else None}
        self.truth_pose = TruthPose(t_boot, enu.e_m, enu.n_m, enu.u_m, math.hypot(ve, vn))
        self.truth_records.append(rec)
        self._truth.write(json.dumps(rec) + "\n")

    # ---- caller's side
    def send(self, msg: Any) -> None:
        with self._send_lock:
            self.gcs.mav.send(msg)

    def log_note(self, kind: str, **kw: Any) -> None:
        self._event(kind, **kw)

    def wait_for(self, pred: Callable[[Any], bool], timeout_s: float) -> Optional[Any]:
        """First message not consumed yet (low-rate kinds only) satisfying ``pred``."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                while self._cursor < len(self.queue):
                    m = self.queue[self._cursor][1]
                    self._cursor += 1
                    if pred(m):
                        return m
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(min(left, 0.1))

    def wait_until(self, cond: Callable[[], bool], timeout_s: float, poll_s: float = 0.05) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if cond():
                return True
            time.sleep(poll_s)
        return cond()

    def drain(self) -> None:
        with self._cond:
            self._cursor = len(self.queue)

    def command(self, command: int, *params: float, timeout_s: float = 3.0, retries: int = 2) -> Optional[int]:
        """COMMAND_LONG; returns the COMMAND_ACK result (None: no ACK)."""
        p = list(params) + [0.0] * (7 - len(params))
        for attempt in range(retries + 1):
            self.drain()
            self.send(mavlink.MAVLink_command_long_message(self.sysid, 1, command, attempt, *p))
            ack = self.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == command, timeout_s)
            if ack is not None:
                return ack.result
        return None

    def set_mode(self, name: str) -> Optional[int]:
        main, sub = MODE_NUMBERS[name]
        return self.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)

    def get_param(self, name: str, timeout_s: float = 1.5, retries: int = 3) -> Optional[float]:
        for _ in range(retries):
            self.drain()
            self.send(mavlink.MAVLink_param_request_read_message(self.sysid, 1, name.encode(), -1))
            m = self.wait_for(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, timeout_s)
            if m is not None:
                return _param_value(m)
        return None

    def set_param(self, name: str, value: float, retries: int = 3) -> Optional[float]:
        """PARAM_SET; returns the value PX4 echoes (None: no echo)."""
        is_int = name in INT_PARAMS
        ptype = mavlink.MAV_PARAM_TYPE_INT32 if is_int else mavlink.MAV_PARAM_TYPE_REAL32
        wire = struct.unpack("<f", struct.pack("<i", int(value)))[0] if is_int else float(value)
        for _ in range(retries):
            self.drain()
            self.send(mavlink.MAVLink_param_set_message(self.sysid, 1, name.encode(), wire, ptype))
            m = self.wait_for(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, 1.5)
            if m is not None:
                got = _param_value(m)
                self._event("param_set", name=name, value=value, echoed=got)
                return got
        self._event("param_set", name=name, value=value, echoed=None)
        return None

    def upload_mission(self, waypoints_enu: list[tuple[float, float]], alt_rel_m: float, timeout_s: float = 10.0) -> bool:
        """Mission of NAV_WAYPOINTs (east, north metres from home, at alt_rel_m above home)."""
        assert self.home is not None, "home position not known"
        ltp = LocalTangentPlane(self.home)
        items = []
        for seq, (e, n) in enumerate(waypoints_enu):
            p = ltp.to_lla(e, n, 0.0)
            items.append(mavlink.MAVLink_mission_item_int_message(
                self.sysid, 1, seq, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_CMD_NAV_WAYPOINT,
                0, 1, 0.0, 2.0, 0.0, float("nan"), int(round(p.lat_deg * 1e7)), int(round(p.lon_deg * 1e7)),
                float(alt_rel_m), 0))
        self.drain()
        self.send(mavlink.MAVLink_mission_count_message(self.sysid, 1, len(items), 0))
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            m = self.wait_for(lambda m: m.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"), 1.0)
            if m is None:
                continue
            if m.get_type() == "MISSION_ACK":
                self._event("mission_ack", result=m.type, items=len(items))
                return m.type == mavlink.MAV_MISSION_ACCEPTED
            if 0 <= m.seq < len(items):
                self.send(items[m.seq])
        self._event("mission_ack", result=None, items=len(items))
        return False

    def request_interval(self, msg_id: int, hz: float) -> None:
        self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz, timeout_s=1.0, retries=1)

    def close(self) -> None:
        self._stop.set()
        self.thread.join(timeout=2)
        for c in (self.gcs, self.sih):
            with contextlib.suppress(Exception):
                c.close()
        self._pose_sock.close()
        for f in (self._log, self._truth, self._att, self._vision):
            with contextlib.suppress(Exception):
                f.close()


def _param_value(m: Any) -> float:
    if m.param_type == mavlink.MAV_PARAM_TYPE_INT32:
        return float(struct.unpack("<i", struct.pack("<f", m.param_value))[0])
    return float(m.param_value)


# --------------------------------------------------------------------------- flights

MISSION = [(0.0, 60.0), (-60.0, 60.0), (-60.0, 120.0)]
"""East, north metres from home: 60 m north, 60 m west, then on north (never reached: the GPS
is cut on the west leg)."""


def default_cut_when(p: TruthPose) -> bool:
    """Cut the GPS two thirds along the west leg (about 72 m from home)."""
    return p.y_n_m > 45.0 and p.x_e_m < -40.0


@dataclass
class Px4Flight:
    name: str
    daemon: bool = True
    vision_params: bool = True
    """Set VISION_PARAMS (EKF2_EV_CTRL 1 ...) before arming; False leaves PX4's defaults."""
    extra_params: dict[str, float] = field(default_factory=dict)
    altitude_m: float = 30.0
    homing_speed_m_s: float = 5.0
    mission: list[tuple[float, float]] = field(default_factory=lambda: list(MISSION))
    cut_when: Callable[[TruthPose], bool] = default_cut_when
    cut_method: str = "inject"
    """inject: SYS_FAILURE_EN 1 + MAV_CMD_INJECT_FAILURE(GPS, OFF); param: SIM_GPS_USED 0."""
    after_cut_s: float = 120.0
    """Give up this long after the cut if the vehicle has not disarmed."""
    linger_s: float = 2.0
    kill_camera_after_homing_s: Optional[float] = None
    """Kill the camera renderer this long after the daemon's homing_started event."""
    camera_rate_hz: float = 15.0
    camera_seed: int = 1
    config: dict[str, dict[str, Any]] = field(default_factory=dict)
    binary: Path = field(default_factory=homing_run.default_binary)


@dataclass
class Px4Extras:
    instance: int
    params: dict[str, Optional[float]]
    gcs_log: list[dict]
    texts: list[str]
    offset_s: Optional[float]
    truth_time_error: Optional[dict]
    """How far the truth poses' time base is off PX4's (``truth_time_error``)."""
    offset_pairs: int
    cut_boot_s: Optional[float]
    cut_pos: Optional[tuple[float, float]]
    disarmed_boot_s: Optional[float]
    mission_ok: bool
    yaw_error_deg: Optional[dict] = None
    vision_feed: Optional[dict] = None
    """The daemon's VISION_POSITION_ESTIMATE stream as PX4 got it (``vision_feed_stats``)."""
    """PX4's estimated yaw (ATTITUDE) minus SIH's true yaw, degrees (``yaw_error_deg``)."""
    camera_killed_boot_s: Optional[float] = None
    camera_killed_pos: Optional[tuple[float, float]] = None
    notes: list[str] = field(default_factory=list)


def touchdown(truth: list[dict], after_s: float) -> Optional[dict]:
    """First truth record on the ground (landed_state ON_GROUND, or disarmed) after ``after_s``,
    else the last record."""
    later = [r for r in truth if r["t_s"] >= after_s]
    if not later:
        return None
    return next((r for r in later if r["landed_state"] == "ON_GROUND" or r["armed"] is False), later[-1])


def max_speed(truth: list[dict], t0: float, t1: float) -> float:
    return max((math.hypot(r["ve_m_s"], r["vn_m_s"]) for r in truth if t0 <= r["t_s"] <= t1), default=0.0)


def max_sustained_speed(truth: list[dict], t0: float, t1: float, window_s: float = 1.0) -> float:
    """The highest true ground speed held over `window_s` (the mean of SIH's true velocity
    over every window of truth rows that long): what the vehicle was flown at, without the
    sub-second peaks of PX4's velocity loop tracking its own vision-aided velocity estimate."""
    rows = [(r["t_s"], math.hypot(r["ve_m_s"], r["vn_m_s"])) for r in truth if t0 <= r["t_s"] <= t1]
    best = 0.0
    j = 0
    total = 0.0
    for i, (ta, _) in enumerate(rows):
        while j < len(rows) and rows[j][0] - ta < window_s:
            total += rows[j][1]
            j += 1
        if j == len(rows):
            break
        best = max(best, total / (j - i))
        total -= rows[i][1]
    return best


def fly(flight: Px4Flight, workdir: Optional[Path] = None) -> tuple[homing_run.Result, Px4Extras]:
    """One PX4 SIH flight (real time, about 2 minutes). Raises if PX4 does not come up."""
    why = px4_available()
    if why:
        raise RuntimeError(why)
    own = workdir is None
    workdir = Path(workdir or tempfile.mkdtemp(prefix="homeward-px4-"))
    workdir.mkdir(parents=True, exist_ok=True)
    with px4_lock():
        return _fly_locked(flight, workdir, own)


def _fly_locked(flight: Px4Flight, workdir: Path, own: bool) -> tuple[homing_run.Result, Px4Extras]:
    n = pick_instance()
    pose_port = homing_run.free_udp_port() if flight.daemon else None
    camera_port = homing_run.free_tcp_port() if flight.daemon else None
    boot = dict(VISION_BOOT_PARAMS) if flight.vision_params else {}
    events: list[dict] = []
    lock = threading.Lock()
    px4: Optional[Px4Sih] = None
    gcs: Optional[Px4Gcs] = None
    renderer: Optional[subprocess.Popen] = None
    daemon: Optional[homing_run._Daemon] = None
    params: dict[str, Optional[float]] = {}
    notes: list[str] = []
    cut_boot = cut_pos = disarmed_boot = kill_boot = kill_pos = None
    mission_ok = False
    codes: list[int] = []
    try:
        px4 = Px4Sih(workdir, n, boot)
        gcs = Px4Gcs(n, workdir, pose_port)
        if not gcs.wait_until(lambda: gcs.mode is not None and gcs.boot_s is not None, 40.0):
            raise RuntimeError("PX4 did not come up (no HEARTBEAT/ATTITUDE in 40 s); its output:\n" + px4.output()[-3000:])
        if flight.daemon:
            renderer = subprocess.Popen(
                [sys.executable, str(homing_run.RENDERER), "--pose-udp-port", str(pose_port), "--tcp-port",
                 str(camera_port), "--rate-hz", str(flight.camera_rate_hz), "--seed", str(flight.camera_seed),
                 "--truth-out", str(workdir / "camera_truth.jsonl"), "--log-level", "WARNING"],
                stdout=subprocess.DEVNULL, stderr=open(workdir / "camera.log", "w"), start_new_session=True)
            cfg: dict[str, dict[str, Any]] = {
                "link": {"connection": f"udpin:127.0.0.1:{14540 + n}", "source_system": 1 + n,
                         "target_system": 1 + n, "telemetry_hz": 50.0},
                "homing": {"altitude_m": flight.altitude_m, "speed_m_s": flight.homing_speed_m_s},
                "mapping": {"state_dir": str(workdir / "state")},
                "estimator": {"source": "vision", "simulation": False},
                "vision": {"frames": f"sitl:127.0.0.1:{camera_port}"},
            }
            for sec, keys in flight.config.items():
                cfg.setdefault(sec, {}).update(keys)
            config_path = workdir / "homeward.toml"
            homing_run.write_config(config_path, cfg)
            if not Path(flight.binary).exists():
                raise RuntimeError(f"homeward binary {flight.binary} not found")
            daemon = homing_run._Daemon(Path(flight.binary), config_path, events, lock, lambda: None)
        # Ready: GPS fix, home, estimator streams.
        gcs.request_interval(mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS, 2.0)
        gcs.request_interval(mavlink.MAVLINK_MSG_ID_HOME_POSITION, 1.0)
        if not gcs.wait_until(lambda: (gcs.gps_fix or 0) >= 3 and gcs.home is not None and gcs.amsl_m is not None, 60.0):
            gcs.command(mavlink.MAV_CMD_GET_HOME_POSITION, timeout_s=1.0)
            if not gcs.wait_until(lambda: gcs.home is not None, 20.0):
                raise RuntimeError(f"no GPS fix / home (fix {gcs.gps_fix}, home {gcs.home})")
        # Parameters, read back before and after.
        wanted = dict(VISION_PARAMS) if flight.vision_params else {}
        wanted.update(flight.extra_params)
        if flight.cut_method == "inject":
            wanted.setdefault("SYS_FAILURE_EN", 1)
        for name in sorted(set(wanted) | {"EKF2_EV_CTRL", "EKF2_EV_DELAY", "EKF2_EV_NOISE_MD", "EKF2_EVP_NOISE",
                                          "EKF2_NOAID_TOUT", "COM_OBL_RC_ACT", "COM_OF_LOSS_T", "MPC_XY_CRUISE"}):
            params[f"{name}@boot"] = gcs.get_param(name)
        for name, value in wanted.items():
            params[name] = gcs.set_param(name, value)
        mission_ok = gcs.upload_mission(flight.mission, flight.altitude_m)
        if not mission_ok:
            notes.append("mission upload failed")
        # Arm (retry until the pre-flight checks pass), take off, mission.
        t = time.monotonic()
        while not gcs.armed and time.monotonic() - t < 60.0:
            gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, timeout_s=2.0, retries=0)
            gcs.wait_until(lambda: bool(gcs.armed), 2.0)
        if not gcs.armed:
            raise RuntimeError("PX4 refused to arm: " + "; ".join(tx for _, _, tx in gcs.texts[-5:]))
        home_amsl = gcs.home.alt_m if gcs.home else (gcs.amsl_m or 0.0)
        gcs.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), float("nan"), float("nan"),
                    home_amsl + flight.altitude_m)
        if not gcs.wait_until(lambda: (gcs.rel_alt_m or 0.0) >= flight.altitude_m - 2.0, 60.0):
            notes.append(f"take-off reached only {gcs.rel_alt_m} m")
        gcs.set_mode("AUTO.MISSION")
        if not gcs.wait_until(lambda: gcs.mode == "AUTO.MISSION", 5.0):
            notes.append(f"AUTO.MISSION not entered (mode {gcs.mode})")
        # The GPS cut.
        if not gcs.wait_until(lambda: gcs.truth_pose is not None and flight.cut_when(gcs.truth_pose), 90.0):
            notes.append("cut condition not reached in 90 s: cutting where the vehicle is")
        cut_boot = gcs.boot_s
        if gcs.truth_pose is not None:
            cut_pos = (gcs.truth_pose.x_e_m, gcs.truth_pose.y_n_m)
        gcs.log_note("gps_cut", method=flight.cut_method, truth_e_m=cut_pos[0] if cut_pos else None,
                     truth_n_m=cut_pos[1] if cut_pos else None)
        if flight.cut_method == "inject":
            res = gcs.command(mavlink.MAV_CMD_INJECT_FAILURE, mavlink.FAILURE_UNIT_SENSOR_GPS,
                              mavlink.FAILURE_TYPE_OFF, 0)
            if res != mavlink.MAV_RESULT_ACCEPTED:
                notes.append(f"INJECT_FAILURE result {res}")
        else:
            gcs.set_param("SIM_GPS_USED", 0)
        # Until disarmed (or the time is up).
        deadline = time.monotonic() + flight.after_cut_s
        homing_seen_at = None
        while time.monotonic() < deadline:
            time.sleep(0.1)
            if daemon is not None:
                daemon.sample()
                if homing_seen_at is None and any(e.get("event") == "homing_started" for e in list(events)):
                    homing_seen_at = time.monotonic()
                if (flight.kill_camera_after_homing_s is not None and homing_seen_at is not None and renderer is not None
                        and renderer.poll() is None and time.monotonic() - homing_seen_at >= flight.kill_camera_after_homing_s):
                    with contextlib.suppress(ProcessLookupError):
                        os.killpg(renderer.pid, signal.SIGKILL)
                    kill_boot = gcs.boot_s
                    if gcs.truth_pose is not None:
                        kill_pos = (gcs.truth_pose.x_e_m, gcs.truth_pose.y_n_m)
                    gcs.log_note("camera_killed")
                    with lock:
                        events.append({"event": "test_camera_killed"})
            if gcs.armed is False:
                disarmed_boot = gcs.boot_s
                time.sleep(flight.linger_s)
                break
            if not px4.alive():
                notes.append("PX4 exited during the flight")
                break
        else:
            notes.append(f"not disarmed {flight.after_cut_s} s after the cut")
    finally:
        if daemon is not None:
            daemon.sample()
            codes.append(daemon.stop())
        if renderer is not None and renderer.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(renderer.pid, signal.SIGTERM)
            try:
                renderer.wait(5)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(renderer.pid, signal.SIGKILL)
                renderer.wait(5)
        if px4 is not None:
            px4.stop()
        if gcs is not None:
            gcs.close()
    truth = list(gcs.truth_records) if gcs else []
    gcs_log = []
    with contextlib.suppress(OSError):
        for line in (workdir / "gcs.jsonl").read_text().splitlines():
            with contextlib.suppress(json.JSONDecodeError):
                gcs_log.append(json.loads(line))
    spread = truth_time_error(workdir)
    yaw_err = yaw_error_deg(workdir, cut_boot)
    feed = vision_feed_stats(workdir, events, truth)
    result = homing_run.Result(
        flavour="px4", events=events, truth=truth, cut_s=cut_boot,
        debounce_s=float(flight.config.get("gps_loss", {}).get("debounce_s", 0.5)),
        daemon_cpu_s=daemon.cpu_s if daemon else 0.0,
        daemon_wall_s=(time.monotonic() - daemon.started) if daemon else 0.0,
        daemon_max_rss_kib=daemon.max_rss_kib if daemon else 0,
        daemon_max_private_kib=daemon.max_private_kib if daemon else 0,
        daemon_exit_codes=codes, workdir=workdir)
    extras = Px4Extras(instance=n, params=params, gcs_log=gcs_log, texts=[tx for _, _, tx in (gcs.texts if gcs else [])],
                       offset_s=gcs.offset_s if gcs else None, truth_time_error=spread,
                       offset_pairs=gcs.offset_pairs if gcs else 0, cut_boot_s=cut_boot, cut_pos=cut_pos,
                       disarmed_boot_s=disarmed_boot, mission_ok=mission_ok, camera_killed_boot_s=kill_boot,
                       camera_killed_pos=kill_pos, notes=notes, yaw_error_deg=yaw_err,
                       vision_feed=feed)
    (workdir / "extras.json").write_text(json.dumps(extras.__dict__, default=str, indent=1))
    if own and os.environ.get("HOMEWARD_KEEP_SITL") is None:
        shutil.rmtree(workdir, ignore_errors=True)
    return result, extras


def truth_time_error(workdir: Path) -> Optional[dict]:
    """Measures the truth bridge's time alignment: the lag that best lines up the true roll and
    pitch (HIL_STATE_QUATERNION, on the bridge's time base) with PX4's estimated ones
    (ATTITUDE, time_boot_ms), over the whole flight and per 20 s window. Positive: the
    truth poses are stamped late (the pose at t_s really happened earlier)."""
    try:
        tr = [json.loads(x) for x in (workdir / "truth.jsonl").read_text().splitlines() if x.strip()]
        at = [json.loads(x) for x in (workdir / "attitude.jsonl").read_text().splitlines() if x.strip()]
    except (OSError, json.JSONDecodeError):
        return None
    if len(tr) < 100 or len(at) < 100:
        return None
    at_t = [a["t_boot_s"] for a in at]

    def att_at(t: float, key: str, i0: list[int]) -> Optional[float]:
        i = i0[0]
        while i + 1 < len(at_t) and at_t[i + 1] < t:
            i += 1
        while i > 0 and at_t[i] > t:
            i -= 1
        i0[0] = i
        if i + 1 >= len(at_t) or not (at_t[i] <= t <= at_t[i + 1]):
            return None
        w = (t - at_t[i]) / max(at_t[i + 1] - at_t[i], 1e-9)
        return at[i][key] + w * (at[i + 1][key] - at[i][key])

    def best_lag(recs: list[dict]) -> Optional[float]:
        best = None
        for lag_ms in range(-150, 151, 2):
            err, n, i0 = 0.0, 0, [0]
            for r in recs:
                t = r["t_s"] - lag_ms / 1000.0
                ro, pi = att_at(t, "roll", i0), att_at(t, "pitch", i0)
                if ro is None or pi is None:
                    continue
                err += (ro - r["roll_rad"]) ** 2 + (pi - r["pitch_rad"]) ** 2
                n += 1
            if n > 50 and (best is None or err / n < best[1]):
                best = (lag_ms, err / n)
        return best[0] if best else None

    moving = [r for r in tr if abs(r["roll_rad"]) + abs(r["pitch_rad"]) > 0.02]
    windows = []
    if moving:
        t0 = moving[0]["t_s"]
        while t0 < moving[-1]["t_s"]:
            w = [r for r in moving if t0 <= r["t_s"] < t0 + 20.0]
            if len(w) > 100:
                windows.append(best_lag(w))
            t0 += 20.0
    return {"lag_ms": best_lag(moving), "window_lags_ms": windows}


def yaw_error_deg(workdir: Path, after_s: Optional[float]) -> Optional[dict]:
    """PX4's yaw estimate (ATTITUDE) against SIH's true yaw: mean over the flight while airborne,
    and mean / extreme after ``after_s`` (the cut), degrees."""
    import bisect
    try:
        tr = [json.loads(x) for x in (workdir / "truth.jsonl").read_text().splitlines() if x.strip()]
        at = [json.loads(x) for x in (workdir / "attitude.jsonl").read_text().splitlines() if x.strip()]
    except (OSError, json.JSONDecodeError):
        return None
    ts = [a["t_boot_s"] for a in at]
    rows = []
    for r in tr:
        if r["z_u_m"] < 2.0:
            continue
        i = bisect.bisect_left(ts, r["t_s"])
        if 0 < i < len(at):
            d = (at[i]["yaw"] - r["yaw_rad"] + math.pi) % (2 * math.pi) - math.pi
            rows.append((r["t_s"], math.degrees(d)))
    if not rows:
        return None
    after = [d for t, d in rows if after_s is not None and t >= after_s]
    out = {"mean_airborne": sum(d for _, d in rows) / len(rows)}
    if after:
        out["mean_after_cut"] = sum(after) / len(after)
        out["max_abs_after_cut"] = max(abs(d) for d in after)
    return out


def vision_feed_stats(workdir: Path, events: list[dict], truth: list[dict]) -> Optional[dict]:
    """Rate and age of the daemon's VISION_POSITION_ESTIMATEs, and their error against the truth.

    Age at arrival: the message's ``usec`` is the estimate's camera-frame instant on the daemon's
    clock (seconds since its start); the daemon's events carry that clock (``t_s``) and the Unix
    time (``wall_s``), so frame time in Unix time = (wall_s - t_s) + usec, compared with our Unix
    arrival time of the copy PX4 forwards to the GCS link (which adds PX4's forwarding delay,
    a few ms)."""
    try:
        vf = [json.loads(x) for x in (workdir / "vision_feed.jsonl").read_text().splitlines() if x.strip()]
    except (OSError, json.JSONDecodeError):
        return None
    if not vf:
        return {"count": 0}
    starts = sorted(e["wall_s"] - e["t_s"] for e in events if isinstance(e.get("wall_s"), (int, float))
                    and isinstance(e.get("t_s"), (int, float)))
    out: dict[str, Any] = {"count": len(vf)}
    span = (vf[-1]["rx_unix_s"] - vf[0]["rx_unix_s"])
    out["rate_hz"] = (len(vf) - 1) / span if span > 0 else None
    if starts:
        start = starts[len(starts) // 2]
        ages = sorted(1000.0 * (v["rx_unix_s"] - (start + v["usec"] / 1e6)) for v in vf)
        out["age_ms_median"] = ages[len(ages) // 2]
        out["age_ms_p90"] = ages[int(0.9 * (len(ages) - 1))]
    # Error of each estimate against the truth at its arrival (PX4's local NED: the EKF origin,
    # within a metre of the truth origin; x north, y east).
    r = homing_run.Result("px4", [], truth, None, 0.0, 0.0, 0.0, 0, 0, [], workdir)
    errs = []
    for v in vf:
        if v.get("rx_boot_s") is None:
            continue
        p = r.truth_at(v["rx_boot_s"])
        if p is not None:
            errs.append(math.hypot(v["e_m"] - p[0], v["n_m"] - p[1]))
    if errs:
        out["error_m_median"] = homing_run._median(errs)
        out["error_m_max"] = max(errs)
    return out


def summary(r: homing_run.Result, x: Px4Extras, speed_m_s: Optional[float] = None) -> dict:
    """The figures the tests assert on and the README quotes."""
    cut = x.cut_boot_s
    td = touchdown(r.truth, cut) if cut is not None else None
    control = r.control_truth_s()
    homing_end = r.landed_record()
    s: dict[str, Any] = {
        "cut_boot_s": cut,
        "cut_from_home_m": math.hypot(*x.cut_pos) if x.cut_pos else None,
        "touchdown_from_home_m": math.hypot(td["x_e_m"], td["y_n_m"]) if td else None,
        "touchdown_from_cut_m": math.hypot(td["x_e_m"] - x.cut_pos[0], td["y_n_m"] - x.cut_pos[1]) if td and x.cut_pos else None,
        "touchdown_boot_s": td["t_s"] if td else None,
        "disarmed": x.disarmed_boot_s is not None,
        "disarm_after_cut_s": (x.disarmed_boot_s - cut) if x.disarmed_boot_s is not None and cut is not None else None,
        "modes_after_cut": modes_after(r.truth, cut) if cut is not None else [],
        "takeover_s": r.takeover_s(),
        "control_after_cut_s": (control - cut) if control is not None and cut is not None else None,
        "offset_s": x.offset_s, "truth_time_error": x.truth_time_error, "offset_pairs": x.offset_pairs,
        "mission_ok": x.mission_ok, "notes": x.notes,
        "yaw_error_deg": x.yaw_error_deg,
        "vision_feed": x.vision_feed,
    }
    # Takeover latency, on the Unix clock both sides log: from the first GPS_RAW_INT without a
    # fix on the GCS link to PX4's COMMAND_ACK of the daemon's DO_SET_MODE (its `ack` event).
    # (The truth's mode comes from HEARTBEAT, 1 Hz on PX4: `takeover_s` is quantized to 1 s.)
    bad = next((e for e in x.gcs_log if e.get("event") == "gps" and e.get("fix_type", 3) < 3
                and cut is not None and (e.get("boot_s") or 0) >= cut), None)
    s["gps_bad_after_cut_s"] = (bad["boot_s"] - cut) if bad is not None and cut is not None else None
    ack = None
    if bad is not None:
        ack = next((e for e in r.events if e.get("event") == "ack" and e.get("command") == "DO_SET_MODE"
                    and e.get("result") == "MAV_RESULT_ACCEPTED" and e.get("wall_s", 0) >= bad["unix_s"] - 1.0), None)
    s["takeover_after_gps_bad_s"] = (ack["wall_s"] - bad["unix_s"]) if ack is not None else None
    if control is not None:
        end = homing_end["t_s"] if homing_end else (td["t_s"] if td else control + 60)
        s["max_speed_homing_m_s"] = max_speed(r.truth, control, end)
        s["max_speed_1s_homing_m_s"] = max_sustained_speed(r.truth, control, end)
        s["homing_speed_m_s"] = speed_m_s
        flown = r.flown_m()
        s["flown_m"], s["direct_m"] = (flown if flown else (None, None))
    arrived = r.first(event="arrived")
    s["arrived"] = arrived is not None
    s["fixes"] = (arrived or {}).get("source", {}).get("fixes") if arrived else None
    fe = r.fix_errors()
    s["fix_count"] = len(r.all(event="fix"))
    s["fix_error_m_median"] = homing_run._median([e for e, _ in fe])
    s["homing_failed"] = (r.first(event="homing_failed") or {}).get("reason")
    if x.camera_killed_pos and td:
        s["touchdown_from_camera_kill_m"] = math.hypot(td["x_e_m"] - x.camera_killed_pos[0],
                                                       td["y_n_m"] - x.camera_killed_pos[1])
    return s


def modes_after(truth: list[dict], t_s: float) -> list[str]:
    out: list[str] = []
    for rec in truth:
        if rec["t_s"] >= t_s and (not out or out[-1] != rec["mode"]):
            out.append(rec["mode"])
    return out


def events_mentioning(r: homing_run.Result, word: str) -> list[dict]:
    return [e for e in r.events if word in json.dumps(e)]


SCENARIOS: dict[str, Px4Flight] = {
    "baseline": Px4Flight("baseline", daemon=False, vision_params=False),
    "vision-ev0": Px4Flight("vision-ev0", daemon=True, vision_params=False),
    "vision": Px4Flight("vision", daemon=True, vision_params=True),
    "camera-kill": Px4Flight("camera-kill", daemon=True, vision_params=True, kill_camera_after_homing_s=6.0),
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scenario", choices=sorted(SCENARIOS))
    ap.add_argument("--keep", type=Path, help="keep the run's files here")
    args = ap.parse_args()
    why = px4_available()
    if why:
        print(why, file=sys.stderr)
        return 2
    flight = SCENARIOS[args.scenario]
    r, x = fly(flight, args.keep)
    print(json.dumps(summary(r, x, flight.homing_speed_m_s), default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
