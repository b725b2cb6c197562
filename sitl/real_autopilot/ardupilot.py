#!/usr/bin/env python3
"""The real ArduCopter SITL in the test loop: SITL + ground station / truth bridge + camera
renderer + ``homeward run``, measured on the simulator's truth.

Pieces (each usable alone):

* :class:`Sitl` starts ``arducopter`` (``REPO/../shared/ardupilot`` or
  ``$HOMEWARD_ARDUPILOT_DIR``) in its own temp dir with its own instance ``-I N`` (ports
  5760+10N SERIAL0, 5762+10N SERIAL1, 5763+10N SERIAL2, UDP 5501+10N RC in), N chosen by a
  lock file plus a free-port probe so parallel pytest-xdist workers never collide, and an
  extra defaults file (:func:`extra_params`).
* :class:`Bridge` is the ground station (pymavlink, system 255): it asks for the messages it
  needs (ArduCopter streams nothing unasked), arms, takes off, uploads and flies a mission,
  cuts the GPS, and logs modes, STATUSTEXT and the armed state. It is also the **truth
  bridge**: SIM_STATE (the simulator's own state) becomes a stream of truth poses on the
  autopilot's ``time_boot_ms`` base, sent as JSON datagrams to the camera renderer and
  written to ``truth.jsonl``.
* :func:`fly` runs a :class:`Flight` (mirroring ``sitl/homing_run.py``'s Flight/Result/fly)
  and returns a :class:`Result` with the daemon's events, the truth and the bridge's log.

``python3 sitl/real_autopilot/ardupilot.py baseline|homing|camera-fault [--keep DIR]``
flies one scenario and prints its summary.
"""

from __future__ import annotations

import argparse
import ctypes
import fcntl
import json
import math
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional

os.environ.setdefault("MAVLINK20", "1")

REPO = Path(__file__).resolve().parents[2]
SITL_DIR = REPO / "sitl"
if str(SITL_DIR) not in sys.path:
    sys.path.insert(0, str(SITL_DIR))

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from fake_autopilot.geo import LatLonAlt, LocalTangentPlane, wrap_pi  # noqa: E402
from homing_run import RENDERER, EventQueries, _Daemon, _median, default_binary, free_tcp_port, free_udp_port, write_config  # noqa: E402

MODE_NAMES = {0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL",
              7: "CIRCLE", 9: "LAND", 11: "DRIFT", 13: "SPORT", 14: "FLIP", 15: "AUTOTUNE", 16: "POSHOLD",
              17: "BRAKE", 18: "THROW", 19: "AVOID_ADSB", 20: "GUIDED_NOGPS", 21: "SMART_RTL",
              22: "FLOWHOLD", 23: "FOLLOW", 24: "ZIGZAG", 25: "SYSTEMID", 26: "AUTOROTATE", 27: "AUTO_RTL",
              28: "TURTLE"}
MODE_NUMBERS = {v: k for k, v in MODE_NAMES.items()}
LANDED_NAMES = {0: "UNDEFINED", 1: "ON_GROUND", 2: "IN_AIR", 3: "TAKEOFF", 4: "LANDING"}
GCS_SYSID, GCS_COMPID = 255, 190
TOUCHDOWN_Z_M = 0.5
"""Truth height (above the take-off point) below which the vehicle counts as touched down."""

# Messages the bridge asks for on its link, id -> Hz. SIM_STATE is the truth; ATTITUDE gives
# the time base for it (SIM_STATE carries no timestamp); the rest is for the log.
STREAMS_HZ = {
    mavlink.MAVLINK_MSG_ID_SIM_STATE: 50.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 50.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 10.0,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 5.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT: 2.0,
    mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: 2.0,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
}
AUX_TYPES = {"LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "EKF_STATUS_REPORT", "VISION_POSITION_ESTIMATE",
             "ODOMETRY", "VISION_SPEED_ESTIMATE", "SET_POSITION_TARGET_LOCAL_NED", "POSITION_TARGET_LOCAL_NED"}


# ----------------------------------------------------------------------------------- SITL

def ardupilot_dir() -> Path:
    env = os.environ.get("HOMEWARD_ARDUPILOT_DIR")
    return Path(env) if env else REPO.parent / "shared" / "ardupilot"


def arducopter_path() -> Path:
    return ardupilot_dir() / "arducopter"


def available() -> bool:
    p = arducopter_path()
    return p.is_file() and os.access(p, os.X_OK)


def extra_params(vision: bool, overrides: Optional[dict[str, float]] = None) -> dict[str, float]:
    """The extra defaults file. Every entry and why:

    * ``VISO_TYPE 1`` (MAVLink visual odometry), ``EK3_SRC2_POSXY 6`` and ``EK3_SRC2_VELXY 6``
      (ExtNav), ``EK3_SRC2_POSZ 1`` (baro), ``EK3_SRC2_YAW 1`` (compass): source set 2 is the
      companion's vision, what the daemon checks at start-up (docs/daemon.md). Only with
      ``vision``: with VISO_TYPE 1 ArduCopter refuses to arm without vision data, so a
      flight without a companion uses the stock parameters.
    * ``WPNAV_SPEED 800``: the mission at 8 m/s (stock 10 m/s), as the fake's missions.
    * ``SERIAL1_BAUD 921`` / ``SERIAL2_BAUD 921``: the bridge asks for 50 Hz SIM_STATE and
      ATTITUDE; ArduPilot sizes its streams by the port's baud rate (stock 57600 on SERIAL1).
    * ``DISARM_DELAY 0`` is *not* set: the stock 10 s auto-disarm on the ground is kept, and
      the bridge takes off right after arming.
    * Not needed, measured: no shorter arming wait exists that is worth a parameter. The
      vehicle is ready to arm about 25 s after boot (EKF alignment, then the GPS checks of
      EK3_GPS_CHECK for 10 s of good fixes); SIM_GPS1_LCKTIME is already 0.
    """
    p: dict[str, float] = {"WPNAV_SPEED": 800, "SERIAL1_BAUD": 921, "SERIAL2_BAUD": 921}
    if vision:
        p.update({"VISO_TYPE": 1, "EK3_SRC2_POSXY": 6, "EK3_SRC2_VELXY": 6, "EK3_SRC2_POSZ": 1,
                  "EK3_SRC2_YAW": 1})
    p.update(overrides or {})
    return p


def _port_free(port: int, kind: int) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            if kind == socket.SOCK_STREAM:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind(("0.0.0.0", port))
            return True
        except OSError:
            return False


def _instance_ports(n: int) -> tuple[list[int], list[int]]:
    base = 10 * n
    return [5760 + base, 5762 + base, 5763 + base], [5501 + base]


def pick_instance(lock_dir: Path = Path(tempfile.gettempdir())) -> tuple[int, Any]:
    """An instance N whose ports are free, held by a lock file (``homeward-arducopter-I<N>.lock``,
    flock'd, kept open by the caller) so two workers never pick the same N."""
    rng = random.Random(os.getpid() ^ int(time.time() * 1e6))
    candidates = list(range(20, 200))
    rng.shuffle(candidates)
    for n in candidates:
        f = open(lock_dir / f"homeward-arducopter-I{n}.lock", "a+")
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.close()
            continue
        tcp, udp = _instance_ports(n)
        if all(_port_free(p, socket.SOCK_STREAM) for p in tcp) and all(_port_free(p, socket.SOCK_DGRAM) for p in udp):
            return n, f
        fcntl.flock(f, fcntl.LOCK_UN)
        f.close()
    raise RuntimeError("no free SITL instance (ports 5760+10N) in 20..199")


def _die_with_parent() -> None:
    """preexec_fn: own process group, and SIGKILL when the test process dies (a killed pytest
    worker must not leave an autopilot running)."""
    os.setsid()
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def _stop_group(proc: Optional[subprocess.Popen], timeout_s: float = 5.0) -> Optional[int]:
    """SIGTERM to the process group, SIGKILL after ``timeout_s``."""
    if proc is None:
        return None
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait(5)
    else:
        try:  # the leader is gone; anything left in its group goes too
            os.killpg(proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
    return proc.returncode


class Sitl:
    """One ``arducopter`` process in ``workdir`` (eeprom.bin, logs/ land there)."""

    def __init__(self, workdir: Path, params: dict[str, float], speedup: float = 1.0) -> None:
        if not available():
            raise FileNotFoundError(f"{arducopter_path()} not found (set HOMEWARD_ARDUPILOT_DIR)")
        self.workdir = workdir
        self.instance, self._lock = pick_instance()
        self.serial0, self.serial1, self.serial2 = (5760 + 10 * self.instance, 5762 + 10 * self.instance,
                                                    5763 + 10 * self.instance)
        self.extra_parm = workdir / "EXTRA.parm"
        self.extra_parm.write_text("".join(f"{k} {v:g}\n" for k, v in params.items()))
        self.log_path = workdir / "arducopter.log"
        self.args = [str(arducopter_path()), "-w", "--model", "+", "--speedup", f"{speedup:g}",
                     "--defaults", f"{ardupilot_dir() / 'copter.parm'},{self.extra_parm}", "-I", str(self.instance)]
        self._logf = open(self.log_path, "w")
        self.proc = subprocess.Popen(self.args, cwd=workdir, stdout=self._logf, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, preexec_fn=_die_with_parent)
        (workdir / "arducopter.cmd").write_text(" ".join(self.args) + "\n")

    def stop(self) -> Optional[int]:
        rc = _stop_group(self.proc)
        if not self._logf.closed:
            self._logf.close()
        if self._lock is not None:
            fcntl.flock(self._lock, fcntl.LOCK_UN)
            self._lock.close()
            self._lock = None
        return rc


def _dies_with_us(binary: Path, workdir: Path) -> Path:
    """A wrapper that execs ``binary`` with PR_SET_PDEATHSIG (util-linux ``setpriv``), so a
    daemon started by homing_run._Daemon dies with a killed test worker too (same pid, so its
    CPU and memory sampling still work). Without setpriv: the binary itself."""
    setpriv = shutil.which("setpriv")
    if setpriv is None:
        return binary
    w = workdir / "homeward-pdeathsig.sh"
    w.write_text(f'#!/bin/sh\nexec {setpriv} --pdeathsig KILL -- "{binary.resolve()}" "$@"\n')
    w.chmod(0o755)
    return w


def connect_tcp(port: int, timeout_s: float, alive: Callable[[], bool] = lambda: True) -> Any:
    """A pymavlink TCP client connection, retried until ``timeout_s`` (SITL opens SERIAL1/2
    only after a client connected on SERIAL0)."""
    deadline = time.monotonic() + timeout_s
    last: Optional[Exception] = None
    while time.monotonic() < deadline and alive():
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                pass
        except OSError as e:  # not listening yet: do not let pymavlink print and retry itself
            last = e
            time.sleep(0.2)
            continue
        try:
            return mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=GCS_SYSID,
                                              source_component=GCS_COMPID, dialect="ardupilotmega",
                                              autoreconnect=False)
        except OSError as e:
            last = e
            time.sleep(0.2)
    raise TimeoutError(f"no MAVLink TCP server on 127.0.0.1:{port} within {timeout_s} s ({last})")


# --------------------------------------------------------------------------------- bridge

class Bridge:
    """Ground station and truth bridge on one SITL link (see the module docstring)."""

    def __init__(self, conn: Any, workdir: Path, pose_udp_port: Optional[int] = None, pose_hz: float = 50.0) -> None:
        self.conn = conn
        self.workdir = workdir
        self.pose_addr = ("127.0.0.1", pose_udp_port) if pose_udp_port else None
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._send_lock = threading.Lock()
        self.cond = threading.Condition()
        self.started_wall = time.monotonic()
        # State (under cond).
        self.boot_ms: Optional[int] = None
        """Newest time_boot_ms on this link (ATTITUDE, GLOBAL_POSITION_INT, SYSTEM_TIME...)."""
        self.boot_ms_src = ""
        self.mode: Optional[str] = None
        self.armed: Optional[bool] = None
        self.landed_state = "UNDEFINED"
        self.gps_fix: Optional[int] = None
        self.mission_seq: Optional[int] = None
        self.reached: list[int] = []
        self.home: Optional[LatLonAlt] = None
        self.origin: Optional[LatLonAlt] = None
        self.ltp: Optional[LocalTangentPlane] = None
        self.pose: Optional[dict] = None
        self.truth: list[dict] = []
        self.log: list[dict] = []
        """Bridge events (STATUSTEXT, modes, armed, ACKs, params, mission, GPS cut...)."""
        self.inbox: list[Any] = []
        """Replies (COMMAND_ACK, PARAM_VALUE, MISSION_*) not consumed yet."""
        self.counts: dict[str, int] = {}
        self.aux: list[dict] = []
        """What telemetry.jsonl holds (AUX_TYPES), in memory."""
        self.att: list[tuple[int, float, float, float]] = []
        """(time_boot_ms, roll, pitch, yaw) of every ATTITUDE: for the time-pairing check."""
        self.sim_att: list[tuple[float, float, float, float]] = []
        """(paired t_s, roll, pitch, yaw) of every SIM_STATE."""
        self._truth_f = open(workdir / "truth.jsonl", "w")
        self._log_f = open(workdir / "bridge.jsonl", "w")
        self._att_f = open(workdir / "attitude.jsonl", "w")
        self._aux_f = open(workdir / "telemetry.jsonl", "w")
        """The autopilot's own estimates and what it routes to us from the companion, for
        diagnosis: LOCAL_POSITION_NED, GLOBAL_POSITION_INT, EKF_STATUS_REPORT, and the
        companion's VISION_POSITION_ESTIMATE / ODOMETRY (ArduPilot forwards broadcast
        messages from one link to the others)."""
        self._stop = threading.Event()
        self._last_request = 0.0
        self._last_sim_wall = 0.0
        self._last_hb = 0.0
        self.reader = threading.Thread(target=self._run, name="bridge", daemon=True)
        self.reader.start()

    # -- logging
    def t_s(self) -> Optional[float]:
        return None if self.boot_ms is None else self.boot_ms / 1000.0

    def note(self, kind: str, **kw: Any) -> dict:
        ev = {"t_s": self.t_s(), "wall_s": round(time.monotonic() - self.started_wall, 3), "kind": kind, **kw}
        self.log.append(ev)
        self._log_f.write(json.dumps(ev) + "\n")
        self._log_f.flush()
        return ev

    # -- sending
    def send(self, msg: Any) -> None:
        with self._send_lock:
            self.conn.mav.send(msg)

    def request_streams(self) -> None:
        for mid, hz in STREAMS_HZ.items():
            self.send(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                           mid, 1e6 / hz, 0, 0, 0, 0, 0))
        self._last_request = time.monotonic()

    # -- reader thread
    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                if now - self._last_hb >= 1.0:
                    self._last_hb = now
                    self.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                                                0, 0, 0, 3))
                if self.mode is not None and now - self._last_sim_wall > 3.0 and now - self._last_request > 3.0:
                    self.request_streams()  # nothing yet, or a reset: ask (again)
                m = self.conn.recv_match(blocking=True, timeout=0.1)
                if m is None:
                    continue
                self._handle(m)
        except Exception as e:  # noqa: BLE001 -- logged; the flight logic sees the silence
            with self.cond:
                self.note("bridge_error", error=repr(e))
                self.cond.notify_all()

    def _handle(self, m: Any) -> None:
        t = m.get_type()
        if t == "BAD_DATA":
            return
        src = (m.get_srcSystem(), m.get_srcComponent())
        with self.cond:
            self.counts[t] = self.counts.get(t, 0) + 1
            if t in AUX_TYPES:
                d = m.to_dict()
                d.pop("mavpackettype", None)
                rec = {"t_s": self.t_s(), "type": t, "src": list(src), **d}
                self.aux.append(rec)
                self._aux_f.write(json.dumps(rec, default=str) + "\n")
            if t == "HEARTBEAT":
                if src != (1, 1):
                    # ArduPilot routes the companion's HEARTBEAT to us too.
                    if self.counts.get("HEARTBEAT_OTHER_" + str(src), 0) == 0:
                        self.note("heartbeat_other", src=list(src), type=m.type, autopilot=m.autopilot)
                    self.counts["HEARTBEAT_OTHER_" + str(src)] = self.counts.get("HEARTBEAT_OTHER_" + str(src), 0) + 1
                    return
                mode = MODE_NAMES.get(m.custom_mode, f"MODE_{m.custom_mode}")
                armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                if mode != self.mode:
                    self.note("mode", mode=mode, previous=self.mode)
                    self.mode = mode
                if armed != self.armed:
                    self.note("armed", armed=armed)
                    self.armed = armed
            elif src[0] != 1:
                return
            elif t in ("ATTITUDE", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "SYSTEM_TIME"):
                if self.boot_ms is None or m.time_boot_ms >= self.boot_ms or m.time_boot_ms + 1000 < self.boot_ms:
                    self.boot_ms = m.time_boot_ms
                    self.boot_ms_src = t
                if t == "ATTITUDE":
                    self.att.append((m.time_boot_ms, m.roll, m.pitch, m.yaw))
                    self._att_f.write(json.dumps([m.time_boot_ms, m.roll, m.pitch, m.yaw]) + "\n")
            elif t == "SIM_STATE":
                self._sim_state(m)
            elif t == "STATUSTEXT":
                self.note("statustext", severity=m.severity, text=m.text)
            elif t == "GPS_RAW_INT":
                if m.fix_type != self.gps_fix:
                    self.note("gps_fix", fix_type=m.fix_type, satellites=m.satellites_visible, eph=m.eph)
                    self.gps_fix = m.fix_type
            elif t == "EXTENDED_SYS_STATE":
                ls = LANDED_NAMES.get(m.landed_state, str(m.landed_state))
                if ls != self.landed_state:
                    self.note("landed_state", landed_state=ls)
                    self.landed_state = ls
            elif t == "HOME_POSITION":
                home = LatLonAlt(m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3)
                if self.home is None or home != self.home:
                    self.note("home", lat_deg=home.lat_deg, lon_deg=home.lon_deg, alt_m=home.alt_m)
                    self.home = home
            elif t == "MISSION_CURRENT":
                if m.seq != self.mission_seq:
                    self.note("mission_current", seq=m.seq)
                    self.mission_seq = m.seq
            elif t == "MISSION_ITEM_REACHED":
                self.note("mission_item_reached", seq=m.seq)
                self.reached.append(m.seq)
            elif t == "EKF_STATUS_REPORT":
                if m.flags != getattr(self, "_ekf_flags", None):
                    self.note("ekf_flags", flags=m.flags)
                    self._ekf_flags = m.flags
            if t in ("COMMAND_ACK", "PARAM_VALUE", "MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK"):
                if t == "COMMAND_ACK" and m.command != mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
                    self.note("ack", command=m.command, result=m.result)
                if t == "PARAM_VALUE" and not m.param_id.startswith("STAT_"):
                    self.note("param", name=m.param_id, value=m.param_value)
                self.inbox.append(m)
            self.cond.notify_all()

    def _sim_state(self, m: Any) -> None:
        now = time.monotonic()
        self._last_sim_wall = now
        lat, lon = m.lat_int * 1e-7, m.lon_int * 1e-7
        if self.origin is None:
            if lat == 0 and lon == 0:
                return
            # The world origin = the vehicle's initial true position (on the ground at boot): home.
            self.origin = LatLonAlt(lat, lon, float(m.alt))
            self.ltp = LocalTangentPlane(self.origin)
            self.note("truth_origin", lat_deg=lat, lon_deg=lon, alt_m=float(m.alt))
        if self.boot_ms is None:
            return
        assert self.ltp is not None
        enu = self.ltp.to_enu(lat, lon, float(m.alt))
        t_s = self.boot_ms / 1000.0
        pose = {"t_s": t_s, "x_e_m": enu.e_m, "y_n_m": enu.n_m, "z_u_m": float(m.alt) - self.origin.alt_m,
                "roll_rad": m.roll, "pitch_rad": m.pitch, "yaw_rad": wrap_pi(m.yaw)}
        if self.pose is not None and t_s <= self.pose["t_s"]:
            # Two SIM_STATEs before a newer timestamp: the pairing cannot order them.
            self.counts["sim_state_same_stamp"] = self.counts.get("sim_state_same_stamp", 0) + 1
            return
        self.pose = pose
        self.sim_att.append((t_s, m.roll, m.pitch, m.yaw))
        if self.pose_addr is not None:
            try:
                self.udp.sendto(json.dumps(pose).encode(), self.pose_addr)
            except OSError:
                pass  # renderer not there (killed on purpose in a fault test)
        rec = {**pose, "ve_m_s": m.ve, "vn_m_s": m.vn, "vd_m_s": m.vd, "mode": self.mode, "armed": self.armed,
               "landed_state": self.landed_state, "gps_fix": self.gps_fix, "wall_s": round(now - self.started_wall, 3)}
        self.truth.append(rec)
        self._truth_f.write(json.dumps(rec) + "\n")

    def close(self) -> None:
        self._stop.set()
        self.reader.join(timeout=3)
        try:
            self.conn.close()
        except OSError:
            pass
        self.udp.close()
        self._truth_f.close()
        self._log_f.close()
        self._att_f.close()
        self._aux_f.close()

    # -- waiting
    def wait(self, pred: Callable[[], bool], timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while not pred():
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"timed out after {timeout_s:.0f} s waiting for {what}")
                self.cond.wait(min(left, 0.2))

    def take(self, pred: Callable[[Any], bool], timeout_s: float, what: str) -> Any:
        """The first reply in the inbox matching ``pred`` (consumed)."""
        found: list[Any] = []

        def look() -> bool:
            for i, m in enumerate(self.inbox):
                if pred(m):
                    found.append(self.inbox.pop(i))
                    return True
            return False

        self.wait(look, timeout_s, what)
        return found[0]

    # -- commands
    def command(self, command: int, *params: float, timeout_s: float = 3.0) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        with self.cond:
            self.inbox = [m for m in self.inbox if not (m.get_type() == "COMMAND_ACK" and m.command == command)]
        self.send(mavlink.MAVLink_command_long_message(1, 1, command, 0, *p))
        ack = self.take(lambda m: m.get_type() == "COMMAND_ACK" and m.command == command, timeout_s,
                        f"COMMAND_ACK {command}")
        return ack.result

    def set_mode(self, name: str, timeout_s: float = 5.0) -> None:
        r = self.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_NUMBERS[name])
        if r != mavlink.MAV_RESULT_ACCEPTED:
            raise RuntimeError(f"mode {name} refused ({r})")
        self.wait(lambda: self.mode == name, timeout_s, f"mode {name}")

    def param_get(self, name: str, timeout_s: float = 3.0) -> Optional[float]:
        self.send(mavlink.MAVLink_param_request_read_message(1, 1, name.encode(), -1))
        try:
            return self.take(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, timeout_s,
                             f"PARAM_VALUE {name}").param_value
        except TimeoutError:
            return None

    def param_set(self, name: str, value: float, timeout_s: float = 3.0) -> float:
        self.send(mavlink.MAVLink_param_set_message(1, 1, name.encode(), float(value), mavlink.MAV_PARAM_TYPE_REAL32))
        return self.take(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, timeout_s,
                         f"PARAM_VALUE {name} after PARAM_SET").param_value

    def arm(self, timeout_s: float = 90.0) -> None:
        """Arms in the current mode, retrying every 2 s while the pre-arm checks refuse."""
        deadline = time.monotonic() + timeout_s
        while True:
            r = self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            if r == mavlink.MAV_RESULT_ACCEPTED:
                self.wait(lambda: self.armed is True, 5.0, "armed")
                return
            if time.monotonic() > deadline:
                texts = [e["text"] for e in self.log if e["kind"] == "statustext"][-5:]
                raise TimeoutError(f"arming refused for {timeout_s:.0f} s; last texts: {texts}")
            time.sleep(2.0)

    def upload_mission(self, items: list[tuple[float, float, float]]) -> None:
        """Waypoints (east m, north m, height above home m) as NAV_WAYPOINTs; item 0 is home
        (ArduPilot overwrites it). MISSION_COUNT / MISSION_REQUEST(_INT) / MISSION_ITEM_INT /
        MISSION_ACK."""
        assert self.home is not None and self.ltp is not None
        home_ltp = LocalTangentPlane(self.home)
        rows = [(self.home.lat_deg, self.home.lon_deg, 0.0, mavlink.MAV_FRAME_GLOBAL)]
        for e, n, u in items:
            p = home_ltp.to_lla(e, n, 0.0)
            rows.append((p.lat_deg, p.lon_deg, u, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT))
        with self.cond:
            self.inbox = [m for m in self.inbox if not m.get_type().startswith("MISSION_")]
        self.send(mavlink.MAVLink_mission_count_message(1, 1, len(rows), mavlink.MAV_MISSION_TYPE_MISSION))
        sent: set[int] = set()
        while True:
            m = self.take(lambda m: m.get_type() in ("MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK"), 5.0,
                          "mission upload request")
            if m.get_type() == "MISSION_ACK":
                if m.type != mavlink.MAV_MISSION_ACCEPTED or len(sent) < len(rows):
                    raise RuntimeError(f"mission refused: MISSION_ACK type {m.type}, {len(sent)}/{len(rows)} items sent")
                self.note("mission_uploaded", items=len(rows))
                return
            lat, lon, alt, frame = rows[m.seq]
            self.send(mavlink.MAVLink_mission_item_int_message(
                1, 1, m.seq, frame, mavlink.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0,
                int(round(lat * 1e7)), int(round(lon * 1e7)), alt, mavlink.MAV_MISSION_TYPE_MISSION))
            sent.add(m.seq)

    def cut_gps(self) -> dict:
        """SIM_GPS1_ENABLE 0 (this binary's name; older SITLs had SIM_GPS_DISABLE 1)."""
        if self.param_get("SIM_GPS1_ENABLE") is not None:
            v = self.param_set("SIM_GPS1_ENABLE", 0)
            return self.note("gps_cut", param="SIM_GPS1_ENABLE", value=v)
        if self.param_get("SIM_GPS_DISABLE") is not None:
            v = self.param_set("SIM_GPS_DISABLE", 1)
            return self.note("gps_cut", param="SIM_GPS_DISABLE", value=v)
        raise RuntimeError("neither SIM_GPS1_ENABLE nor SIM_GPS_DISABLE is known to this SITL")

    def pairing_check(self) -> Optional[dict]:
        with self.cond:
            att = list(self.att)
            sim = list(self.sim_att)
        armed = next((e["t_s"] for e in self.log if e["kind"] == "armed" and e["armed"]), None)
        cut = next((e["t_s"] for e in self.log if e["kind"] == "gps_cut"), None)
        if armed is None:
            return None
        out = pairing_check(att, sim, armed, cut if cut is not None else math.inf)
        if out is not None:
            out["same_stamp_dropped"] = self.counts.get("sim_state_same_stamp", 0)
        return out


def pairing_check(att: list[tuple[int, float, float, float]], sim: list[tuple[float, float, float, float]],
                  t0: float = -math.inf, t1: float = math.inf) -> Optional[dict]:
    """How well SIM_STATE's borrowed time stamps line up: the lag that best aligns the
    SIM_STATE roll/pitch (truth, stamped with the newest time_boot_ms on the link) with
    ATTITUDE's (the EKF's, stamped by the autopilot) over [t0, t1] (a window where the EKF is
    healthy: armed, GPS good), after removing the constant EKF-vs-truth offset of each axis.
    Positive: the truth pose is older than its t_s. Also the share of SIM_STATEs whose stamp
    equals an ATTITUDE's (sent in the same loop)."""
    import bisect
    sim = [s for s in sim if t0 <= s[0] <= t1]
    if len(att) < 100 or len(sim) < 100:
        return None
    ta = [a[0] / 1000.0 for a in att]
    stamps = set(a[0] for a in att)

    def interp(t: float, k: int) -> Optional[float]:
        i = bisect.bisect_left(ta, t)
        if i <= 0 or i >= len(ta):
            return None
        w = (t - ta[i - 1]) / max(ta[i] - ta[i - 1], 1e-9)
        return att[i - 1][k] + w * (att[i][k] - att[i - 1][k])

    bias = []
    for k in (1, 2):
        d = [s[k] - v for s in sim if (v := interp(s[0], k)) is not None]
        bias.append(sum(d) / len(d) if d else 0.0)

    def rms(lag_ms: float) -> float:
        se, n = 0.0, 0
        for s in sim:
            for j, k in enumerate((1, 2)):
                v = interp(s[0] - lag_ms / 1000.0, k)
                if v is not None:
                    se += (s[k] - bias[j] - v) ** 2
                    n += 1
        return math.sqrt(se / n) if n else float("inf")

    lags = list(range(-40, 41, 2))
    values = [rms(lag) for lag in lags]
    i = min(range(len(lags)), key=lambda j: values[j])
    best = float(lags[i])
    if 0 < i < len(lags) - 1:  # parabola through the three lowest points
        a, b, c = values[i - 1], values[i], values[i + 1]
        den = a - 2 * b + c
        if den > 0:
            best += 2.0 * 0.5 * (a - c) / den
    return {"best_lag_ms": round(best, 1), "rms_rad_at_best": values[i], "rms_rad_at_0": values[lags.index(0)],
            "rms_rad_at_20ms": values[lags.index(20)], "samples": len(sim),
            "same_loop_share": sum(1 for s in sim if round(s[0] * 1000) in stamps) / len(sim)}


# ------------------------------------------------------------------------------- flights

@dataclass
class Flight:
    """One real-ArduCopter flight. Positions are metres east/north of home."""

    mission: list[tuple[float, float]] = field(default_factory=lambda: [(0.0, 100.0), (-150.0, 100.0)])
    altitude_m: float = 30.0
    cut_after_wp: int = 1
    """Cut the GPS `cut_delay_s` after this mission waypoint (1 = the first after home) is
    reached; None: no cut."""
    cut_delay_s: float = 4.0
    companion: bool = True
    """Run `homeward run` (on vision: camera renderer + VISO parameters). False: the stock
    parameters and nothing but the ground station (the no-companion baseline)."""
    duration_s: float = 170.0
    """Hard limit on the whole flight, from the SITL start (wall clock)."""
    after_cut_s: float = 120.0
    """Longest flight after the GPS cut; it ends earlier `linger_s` after a disarm."""
    linger_s: float = 2.0
    config: dict[str, dict[str, Any]] = field(default_factory=dict)
    homing_speed_m_s: float = 6.0
    params: dict[str, float] = field(default_factory=dict)
    """Extra ArduPilot parameters (on top of :func:`extra_params`)."""
    binary: Path = field(default_factory=default_binary)
    camera_rate_hz: float = 15.0
    camera_seed: int = 1
    kill_camera_after_homing_s: Optional[float] = None
    """Kill the camera renderer this long after the daemon's homing_started (a camera fault)."""


def _t(e: dict) -> float:
    """A bridge log entry's autopilot time (-1 before the first time_boot_ms)."""
    return -1.0 if e.get("t_s") is None else e["t_s"]


@dataclass
class Result(EventQueries):
    flight: Flight
    events: list[dict]
    """The daemon's events."""
    truth: list[dict]
    """Truth records (SIM_STATE on the autopilot's time base), see Bridge._sim_state."""
    log: list[dict]
    """The bridge's log."""
    cut_t_s: Optional[float]
    camera_killed_t_s: Optional[float]
    debounce_s: float
    pairing: Optional[dict]
    counts: dict[str, int]
    telemetry: list[dict]
    """AUX_TYPES records: the autopilot's estimates, the companion's feed as routed to us."""
    error: Optional[str]
    """Why the flight script stopped early (a timeout, a refusal), if it did."""
    daemon_exit_codes: list[int]
    workdir: Path

    def texts(self, after_t_s: float = -1.0) -> list[str]:
        return [e["text"] for e in self.log if e["kind"] == "statustext" and _t(e) >= after_t_s]

    def modes_after(self, t_s: float) -> list[str]:
        out: list[str] = []
        for e in self.log:
            if e["kind"] == "mode" and _t(e) >= t_s and (not out or out[-1] != e["mode"]):
                out.append(e["mode"])
        return out

    def mode_at(self, t_s: float) -> Optional[str]:
        m = None
        for e in self.log:
            if e["kind"] == "mode" and _t(e) <= t_s:
                m = e["mode"]
        return m

    def first_mode_after(self, mode: str, t_s: float) -> Optional[float]:
        return next((e["t_s"] for e in self.log if e["kind"] == "mode" and e["mode"] == mode and _t(e) >= t_s), None)

    def takeover_s(self) -> Optional[float]:
        """GUIDED (HEARTBEAT seen by the bridge) after the cut, minus the cut and the debounce."""
        if self.cut_t_s is None:
            return None
        g = self.first_mode_after("GUIDED", self.cut_t_s)
        return None if g is None else g - (self.cut_t_s + self.debounce_s)

    def truth_at(self, t_s: float) -> Optional[dict]:
        return next((r for r in self.truth if r["t_s"] >= t_s), None)

    def touchdown(self) -> Optional[dict]:
        """The first truth record after the cut (or the fault) at ground height."""
        after = self.cut_t_s or 0.0
        return next((r for r in self.truth if r["t_s"] > after and r["z_u_m"] < TOUCHDOWN_Z_M), None)

    def touchdown_distance_m(self) -> Optional[float]:
        r = self.touchdown()
        return None if r is None else math.hypot(r["x_e_m"], r["y_n_m"])

    def disarmed_t_s(self) -> Optional[float]:
        after = self.cut_t_s or 0.0
        return next((e["t_s"] for e in self.log if e["kind"] == "armed" and not e["armed"] and _t(e) > after), None)

    def max_speed_m_s(self, t0: float, t1: Optional[float] = None) -> Optional[float]:
        vs = [math.hypot(r["ve_m_s"], r["vn_m_s"]) for r in self.truth
              if r["t_s"] >= t0 and (t1 is None or r["t_s"] <= t1)]
        return max(vs) if vs else None

    def distance_m(self, a: dict, b: dict) -> float:
        return math.hypot(a["x_e_m"] - b["x_e_m"], a["y_n_m"] - b["y_n_m"])

    def flown_m(self, t0: float, t1: float) -> float:
        seg = [r for r in self.truth if t0 <= r["t_s"] <= t1]
        return sum(self.distance_m(a, b) for a, b in zip(seg, seg[1:]))

    def fix_errors(self) -> list[tuple[float, float]]:
        """(error of each relocalization fix against the truth at its autopilot time, its sigma)."""
        out = []
        for e in self.all(event="fix"):
            t = e.get("autopilot_t_s")
            if t is None:
                continue
            r = self.truth_at(t)
            if r is not None and abs(r["t_s"] - t) < 0.1:
                out.append((math.hypot(e["position"][0] - r["x_e_m"], e["position"][1] - r["y_n_m"]), e["sigma_m"]))
        return out

    def homing_window(self) -> tuple[Optional[float], Optional[float]]:
        """(GUIDED after the cut, end of the homing: LAND/another mode, or touchdown)."""
        if self.cut_t_s is None:
            return None, None
        g = self.first_mode_after("GUIDED", self.cut_t_s)
        if g is None:
            return None, None
        end = next((e["t_s"] for e in self.log if e["kind"] == "mode" and _t(e) > g and e["mode"] != "GUIDED"), None)
        td = self.touchdown()
        if end is None and td is not None:
            end = td["t_s"]
        return g, end

    def feed_report(self, t0: Optional[float] = None, t1: Optional[float] = None) -> Optional[dict]:
        """The companion's feed and the autopilot's estimate against the truth over [t0, t1]
        (default: the homing window): VISION_POSITION_ESTIMATE / VISION_SPEED_ESTIMATE at the
        instant their ``usec`` names (autopilot time base), their age on arrival, and the EKF's
        LOCAL_POSITION_NED at its time_boot_ms. Metres, m/s, ms."""
        if t0 is None or t1 is None:
            g, end = self.homing_window()
            t0, t1 = (g if t0 is None else t0), (end if t1 is None else t1)
        if t0 is None or t1 is None:
            return None
        import bisect
        tt = [r["t_s"] for r in self.truth]

        def at(t: float) -> Optional[dict]:
            i = bisect.bisect_left(tt, t)
            return self.truth[i] if 0 <= i < len(tt) and abs(tt[i] - t) < 0.05 else None

        def stats(xs: list[float]) -> Optional[dict]:
            if not xs:
                return None
            xs = sorted(xs)
            return {"n": len(xs), "median": round(xs[len(xs) // 2], 2), "p90": round(xs[int(0.9 * (len(xs) - 1))], 2),
                    "max": round(xs[-1], 2)}

        pos_err, vel_err, ages, ekf_pos, ekf_vel, jumps = [], [], [], [], [], []
        vel_sigma, last_vpe = None, None
        for a in self.telemetry:
            t = a.get("t_s")
            if t is None or not (t0 <= t <= t1):
                continue
            if a["type"] == "VISION_POSITION_ESTIMATE":
                ages.append(t * 1000.0 - a["usec"] / 1000.0)
                r = at(a["usec"] / 1e6)
                if r is not None:
                    pos_err.append(math.hypot(a["x"] - r["y_n_m"], a["y"] - r["x_e_m"]))
                if last_vpe is not None:
                    jumps.append(math.hypot(a["x"] - last_vpe["x"], a["y"] - last_vpe["y"]))
                last_vpe = a
            elif a["type"] == "VISION_SPEED_ESTIMATE":
                r = at(a["usec"] / 1e6)
                if r is not None:
                    vel_err.append(math.hypot(a["x"] - r["vn_m_s"], a["y"] - r["ve_m_s"]))
                cov = a.get("covariance") or []
                if cov and not math.isnan(cov[0]):
                    vel_sigma = math.sqrt(cov[0])
            elif a["type"] == "LOCAL_POSITION_NED":
                r = at(a["time_boot_ms"] / 1000.0)
                if r is not None:
                    ekf_vel.append(math.hypot(a["vx"] - r["vn_m_s"], a["vy"] - r["ve_m_s"]))
        # EKF position vs truth needs the EKF origin in the truth frame: the offset at t0.
        lpn = [a for a in self.telemetry if a["type"] == "LOCAL_POSITION_NED" and a.get("t_s") is not None]
        before = [a for a in lpn if a["t_s"] < t0 - 2.0][-20:]
        offs = [(a["x"] - r["y_n_m"], a["y"] - r["x_e_m"]) for a in before if (r := at(a["time_boot_ms"] / 1000.0))]
        if offs:
            on, oe = sum(o[0] for o in offs) / len(offs), sum(o[1] for o in offs) / len(offs)
            for a in lpn:
                if t0 <= a["t_s"] <= t1 and (r := at(a["time_boot_ms"] / 1000.0)):
                    ekf_pos.append(math.hypot(a["x"] - on - r["y_n_m"], a["y"] - oe - r["x_e_m"]))
        return {"window_s": [t0, t1], "vpe_error_m": stats(pos_err), "vpe_age_ms": stats(ages),
                "vpe_step_m": stats(jumps), "vse_error_m_s": stats(vel_err),
                "vse_claimed_sigma_m_s": round(vel_sigma, 3) if vel_sigma is not None else None,
                "ekf_pos_error_m": stats(ekf_pos), "ekf_vel_error_m_s": stats(ekf_vel)}

    def summary(self) -> dict:
        td = self.touchdown()
        cut = self.truth_at(self.cut_t_s) if self.cut_t_s is not None else None
        g, end = self.homing_window()
        arrived = self.first(event="arrived")
        fixes = arrived.get("fixes") if arrived else None
        if fixes is None:
            fixes = len(self.all(event="fix"))
        fe = [e for e, _ in self.fix_errors()]
        return {
            "companion": self.flight.companion,
            "error": self.error,
            "cut_t_s": self.cut_t_s,
            "cut_distance_m": math.hypot(cut["x_e_m"], cut["y_n_m"]) if cut else None,
            "takeover_s": self.takeover_s(),
            "modes_after_cut": self.modes_after(self.cut_t_s) if self.cut_t_s is not None else [],
            "fixes": fixes,
            "fix_error_m_median": _median(fe),
            "homing_s": (end - g) if g is not None and end is not None else None,
            "flown_homing_m": self.flown_m(g, end) if g is not None and end is not None else None,
            "max_speed_homing_m_s": self.max_speed_m_s(g, end) if g is not None and end is not None else None,
            "homing_speed_m_s": self.flight.homing_speed_m_s if self.flight.companion else None,
            "max_speed_after_cut_m_s": self.max_speed_m_s(self.cut_t_s, td["t_s"] if td else None)
            if self.cut_t_s is not None else None,
            "touchdown_t_s": td["t_s"] if td else None,
            "touchdown_distance_m": self.touchdown_distance_m(),
            "disarmed_t_s": self.disarmed_t_s(),
            "arrived": arrived is not None,
            "homing_failed": (self.first(event="homing_failed") or {}).get("reason"),
            "pairing": self.pairing,
            "feed": self.feed_report() if self.flight.companion else None,
            "counts": self.counts,
        }


def _vision_config(workdir: Path, link: str, camera_port: int, altitude_m: float, speed_m_s: float) -> dict:
    """The daemon's configuration, as a new user would write it from docs/daemon.md (and as
    sitl/homing_run.py writes its vision flights)."""
    return {
        "link": {"connection": link, "target_system": 1, "target_component": 1, "telemetry_hz": 50.0},
        "homing": {"altitude_m": float(altitude_m), "speed_m_s": float(speed_m_s)},
        "mapping": {"state_dir": str(workdir / "state")},
        "estimator": {"source": "vision", "simulation": False},
        "vision": {"frames": f"sitl:127.0.0.1:{camera_port}"},
    }


def fly(flight: Flight, workdir: Optional[Path] = None, progress: Optional[Callable[[str], None]] = None) -> Result:
    """Flies ``flight`` in real time; every process it starts is stopped before it returns."""
    own = workdir is None
    workdir = Path(workdir or tempfile.mkdtemp(prefix="homeward-arducopter-"))
    workdir.mkdir(parents=True, exist_ok=True)
    say = progress or (lambda s: None)
    events: list[dict] = []
    lock = threading.Lock()
    sitl: Optional[Sitl] = None
    renderer: Optional[subprocess.Popen] = None
    daemon: Optional[_Daemon] = None
    bridge: Optional[Bridge] = None
    cut_t: Optional[float] = None
    cam_killed_t: Optional[float] = None
    error: Optional[str] = None
    codes: list[int] = []
    debounce = float(flight.config.get("gps_loss", {}).get("debounce_s", 0.5))
    t_start = time.monotonic()
    pairing = None
    counts: dict[str, int] = {}

    def left() -> float:
        return flight.duration_s - (time.monotonic() - t_start)

    try:
        sitl = Sitl(workdir, extra_params(flight.companion, flight.params))
        say(f"SITL instance {sitl.instance} (SERIAL0 {sitl.serial0}, SERIAL1 {sitl.serial1}) in {workdir}")
        pose_port = None
        if flight.companion:
            if not Path(flight.binary).exists():
                raise FileNotFoundError(f"homeward binary {flight.binary} not found")
            pose_port, camera_port = free_udp_port(), free_tcp_port()
            renderer = subprocess.Popen(
                [sys.executable, str(RENDERER), "--pose-udp-port", str(pose_port), "--tcp-port", str(camera_port),
                 "--rate-hz", str(flight.camera_rate_hz), "--seed", str(flight.camera_seed),
                 "--truth-out", str(workdir / "camera_truth.jsonl"), "--log-level", "WARNING",
                 "--duration-s", str(flight.duration_s + 30)],
                stdout=subprocess.DEVNULL, stderr=open(workdir / "camera.log", "w"), preexec_fn=_die_with_parent)
            cfg = _vision_config(workdir, f"tcpout:127.0.0.1:{sitl.serial0}", camera_port, flight.altitude_m,
                                 flight.homing_speed_m_s)
            for sec, keys in flight.config.items():
                cfg.setdefault(sec, {}).update(keys)
            config_path = workdir / "homeward.toml"
            write_config(config_path, cfg)
            daemon = _Daemon(_dies_with_us(Path(flight.binary), workdir), config_path, events, lock, lambda: None)
            conn = connect_tcp(sitl.serial1, 30.0, alive=lambda: sitl.proc.poll() is None)
        else:
            conn = connect_tcp(sitl.serial0, 30.0, alive=lambda: sitl.proc.poll() is None)
        bridge = Bridge(conn, workdir, pose_port)
        b = bridge
        b.wait(lambda: b.mode is not None, 20.0, "the autopilot's HEARTBEAT")
        b.request_streams()
        b.wait(lambda: b.home is not None and b.pose is not None and b.gps_fix is not None and b.gps_fix >= 3,
               60.0, "GPS fix, home and SIM_STATE")
        say(f"home {b.home}, truth origin {b.origin}; uploading the mission")
        b.upload_mission([(e, n, flight.altitude_m) for e, n in flight.mission])
        b.set_mode("GUIDED")
        b.arm(timeout_s=max(10.0, min(90.0, left() - 60)))
        say(f"armed at t = {b.t_s():.1f} s; taking off to {flight.altitude_m} m")
        r = b.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, flight.altitude_m)
        if r != mavlink.MAV_RESULT_ACCEPTED:
            raise RuntimeError(f"NAV_TAKEOFF refused ({r})")
        b.wait(lambda: b.pose is not None and b.pose["z_u_m"] > flight.altitude_m - 1.5, 40.0, "take-off height")
        b.set_mode("AUTO")
        say(f"AUTO at t = {b.t_s():.1f} s")
        if flight.cut_after_wp is not None:
            b.wait(lambda: flight.cut_after_wp in b.reached or (b.mission_seq or 0) > flight.cut_after_wp,
                   max(5.0, left() - 30), f"mission waypoint {flight.cut_after_wp}")
            t_wp = b.t_s() or 0.0
            b.wait(lambda: (b.t_s() or 0.0) >= t_wp + flight.cut_delay_s, flight.cut_delay_s + 5.0, "cut delay")
            b.cut_gps()
            cut_t = b.t_s()
            say(f"GPS cut at t = {cut_t:.1f} s, {math.hypot(b.pose['x_e_m'], b.pose['y_n_m']):.1f} m from home")
        end_by = time.monotonic() + min(flight.after_cut_s, max(0.0, left()))
        disarmed_at: Optional[float] = None
        homing_at: Optional[float] = None
        while time.monotonic() < end_by:
            time.sleep(0.1)
            if daemon is not None:
                daemon.sample()
                with lock:
                    if homing_at is None and any(e.get("event") == "homing_started" for e in events):
                        homing_at = time.monotonic()
                        say(f"homing started at t = {b.t_s():.1f} s")
            if (renderer is not None and flight.kill_camera_after_homing_s is not None and homing_at is not None
                    and cam_killed_t is None and time.monotonic() - homing_at >= flight.kill_camera_after_homing_s):
                renderer.kill()
                cam_killed_t = b.t_s()
                b.note("camera_killed")
                with lock:
                    events.append({"event": "test_camera_killed", "autopilot_t_s": cam_killed_t})
                say(f"camera renderer killed at t = {cam_killed_t:.1f} s")
            if disarmed_at is None and b.armed is False and cut_t is not None:
                disarmed_at = time.monotonic()
                say(f"disarmed at t = {b.t_s():.1f} s")
            if disarmed_at is not None and time.monotonic() - disarmed_at >= flight.linger_s:
                break
            if sitl.proc.poll() is not None:
                error = f"arducopter exited ({sitl.proc.returncode})"
                break
    except (TimeoutError, RuntimeError, FileNotFoundError, OSError) as e:
        error = f"{type(e).__name__}: {e}"
        say(f"flight stopped: {error}")
    finally:
        if bridge is not None:
            try:
                pairing = bridge.pairing_check()
            except Exception as e:  # noqa: BLE001
                pairing = {"error": repr(e)}
            counts = dict(bridge.counts)
        if daemon is not None:
            daemon.sample()
            codes.append(daemon.stop())
        if bridge is not None:
            bridge.close()
        _stop_group(renderer)
        if sitl is not None:
            sitl.stop()
    result = Result(flight=flight, events=events, truth=bridge.truth if bridge else [], log=bridge.log if bridge else [],
                    cut_t_s=cut_t, camera_killed_t_s=cam_killed_t, debounce_s=debounce, pairing=pairing, counts=counts,
                    telemetry=bridge.aux if bridge else [],
                    error=error, daemon_exit_codes=codes, workdir=workdir)
    (workdir / "summary.json").write_text(json.dumps(result.summary(), indent=1, default=str))
    if own and os.environ.get("HOMEWARD_KEEP_SITL") is None:
        shutil.rmtree(workdir, ignore_errors=True)
    return result


SCENARIOS: dict[str, Callable[[], Flight]] = {
    "baseline": lambda: Flight(companion=False),
    "homing": lambda: Flight(companion=True),
    "camera-fault": lambda: Flight(companion=True, kill_camera_after_homing_s=2.0),
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scenario", choices=sorted(SCENARIOS))
    ap.add_argument("--keep", type=Path, help="keep the run's files here (SITL log, truth, bridge log, daemon events)")
    args = ap.parse_args()
    if not available():
        print(f"{arducopter_path()} not found (HOMEWARD_ARDUPILOT_DIR)", file=sys.stderr)
        return 2
    r = fly(SCENARIOS[args.scenario](), args.keep, progress=lambda s: print(s, file=sys.stderr, flush=True))
    print(json.dumps(r.summary(), default=str))
    return 0 if r.error is None else 1


if __name__ == "__main__":
    sys.exit(main())
