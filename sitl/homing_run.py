#!/usr/bin/env python3
"""Runs `homeward run` against the fake autopilot and reports what happened, from the
fake's ground truth (not from what the daemon believes).

Used by the main job (the SITL demo: ``python3 sitl/homing_run.py demo``), by
``scripts/bench-daemon`` and by the SITL tests (``tests/sitl/test_daemon.py``), so all three
measure the same way.

Time bases: the fake's ``t_s`` (truth records, scenario events) starts with its process; the
daemon's events carry ``wall_s``. Takeover latency is measured on the fake's clock alone:
the first truth record in the control mode (PX4 OFFBOARD, ArduPilot GUIDED) after the
scheduled GPS failure, minus the failure time and the daemon's debounce.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional

REPO = Path(__file__).resolve().parents[1]
FAKE = REPO / "sitl" / "fake_autopilot.py"
RENDERER = REPO / "sitl" / "camera_renderer.py"
CONTROL_MODES = {"px4": "OFFBOARD", "ardupilot": "GUIDED"}
LAND_MODES = {"AUTO.LAND", "LAND"}


def default_binary() -> Path:
    env = os.environ.get("HOMEWARD_BIN")
    if env:
        return Path(env)
    for p in (REPO / "target" / "release" / "homeward", REPO / "target" / "debug" / "homeward"):
        if p.exists():
            return p
    return REPO / "target" / "debug" / "homeward"


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(float(v)) if isinstance(v, float) else str(v)
    return json.dumps(str(v))


def write_config(path: Path, sections: dict[str, dict[str, Any]]) -> None:
    lines = []
    for name, keys in sections.items():
        lines.append(f"[{name}]")
        lines += [f"{k} = {toml_value(v)}" for k, v in keys.items()]
        lines.append("")
    path.write_text("\n".join(lines))


def demo_scenario(cut_s: float = 40.0) -> dict:
    """The main job's flight: out along a street, a turn, GPS jammed away from home."""
    return {
        "description": "homeward demo: mission with turns, GPS fix lost far from home",
        "takeoff_alt_m": 30,
        "cruise_speed_m_s": 8,
        "wind": {"e_m_s": 2.0, "n_m_s": -1.0, "gust_std_m_s": 0.3, "gust_tau_s": 3},
        "auto": {"arm_at_s": 1, "takeoff": True, "mission": True},
        "mission": [
            {"e_m": 0, "n_m": 120},
            {"e_m": -120, "n_m": 120},
            {"e_m": -120, "n_m": 40},
        ],
        "events": [{"t_s": cut_s, "event": "gps_fail", "kind": "fix_drop"}],
    }


def short_scenario(cut_s: float = 24.0, extra_events: Optional[list] = None, takeoff_alt_m: float = 10) -> dict:
    """A short L for the tests: 60 m north, 60 m west, GPS cut near the corner's end."""
    return {
        "description": "short L, GPS fix drop",
        "takeoff_alt_m": takeoff_alt_m,
        "cruise_speed_m_s": 8,
        "auto": {"arm_at_s": 1, "takeoff": True, "mission": True},
        "mission": [{"e_m": 0, "n_m": 60}, {"e_m": -60, "n_m": 60}],
        "events": [{"t_s": cut_s, "event": "gps_fail", "kind": "fix_drop"}] + list(extra_events or []),
    }


def gst_raw_pipeline(port: int, width_px: int = 640, height_px: int = 480) -> str:
    """The ``vision.frames`` address of the renderer's raw camera stream on ``port``: a
    GStreamer pipeline as a real camera's would be (v4l2src in its place), newest frame only."""
    return (f"gst:tcpclientsrc host=127.0.0.1 port={port} ! rawvideoparse width={width_px} "
            f"height={height_px} format=gray8 ! appsink drop=true max-buffers=1 sync=false")


@dataclass
class Flight:
    flavour: str
    scenario: dict
    duration_s: float
    config: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Overrides of the daemon's SITL configuration, by section."""
    stop_when: Optional[Callable[[list[dict]], bool]] = None
    """Checked on every daemon event; the flight ends `linger_s` after it returns true."""
    linger_s: float = 3.0
    restart_daemon_at_s: Optional[float] = None
    """Kill the daemon with SIGKILL at this fake time and start it again (same state dir)."""
    before_restart: Optional[Callable[[Path], None]] = None
    """Called with the state directory between the kill and the restart."""
    start_daemon: bool = True
    fake_args: list[str] = field(default_factory=list)
    fake_delay_s: float = 0.0
    """Start the fake this much later than the daemon (0.3 s always)."""
    transport: str = "udp"
    """udp: the fake sends to the daemon's udpin; tcp: the fake listens (tcpin), the daemon
    connects (tcpout), retrying until the fake is up; relay: the fake sends to a UDP relay
    (as mavlink-router or MAVProxy forward a vehicle's link) which forwards everything it
    receives to the daemon's udpin from one address, so a third party sending to the relay
    reaches the daemon from the autopilot's address."""
    binary: Path = field(default_factory=default_binary)
    vision: bool = False
    """Fly on the real vision pipeline: the SITL camera renderer draws the ground under the
    fake's true pose and streams it to the daemon (`estimator.source = "vision"`), instead of
    the simulation-only odometry made from the truth."""
    camera_rate_hz: float = 15.0
    camera_device: bool = False
    """With ``vision``: the frames reach the daemon as a real camera's do, the renderer's raw
    pixel stream (no header, no timestamp) through a GStreamer pipeline (``gst:tcpclientsrc !
    rawvideoparse ! appsink``), stamped by the daemon when read, less its configured
    ``[vision.camera] latency_ms``."""
    camera_device_latency_ms: float = 0.0
    """With ``camera_device``: the renderer holds each frame this long before it sends it (a
    camera's delivery latency)."""
    kill_camera_at_s: Optional[float] = None
    """Kill the camera renderer at this time (a camera failure in flight)."""
    camera_seed: int = 1
    relief_m: float = 0.0
    """Terrain relief of the world (sitl/terrain.py, seeded with ``terrain_seed``): the renderer
    draws it and the fake's rangefinder measures it; 0 is the flat world."""
    terrain_seed: int = 1
    sun_later_min: float = 0.0
    """With ``vision``: a lighting change, the sun moved this many minutes (sitl/camera/sun.py)
    from ``sun_change_at_s`` on (the scenario's time; None: for the whole flight)."""
    sun_change_at_s: Optional[float] = None
    parallax: bool = False
    """With ``vision``: buildings and tree crowns drawn at their height (the renderer's
    ``--parallax``, sitl/camera/raised.py)."""
    vegetation_noise: float = 0.0
    """With ``vision``: wind on the vegetation (the renderer's ``--vegetation-noise``)."""
    rangefinder: bool = False
    """Fit the fake with a downward rangefinder (DISTANCE_SENSOR to that terrain)."""
    gcs: bool = False
    """Give the fake a second, ground-station link (``--gcs-mavlink``) with a ground station
    on it sending HEARTBEAT at 1 Hz (system 255, component 190): the fake routes it to the
    daemon's link and the daemon's messages to the ground station, as the real autopilots do.
    What the ground station heard is in ``Result.gcs_heard``."""
    forge_heartbeat_at_s: Optional[float] = None
    """From this time on, for 1 s, a third party sends unsigned HEARTBEATs with the
    autopilot's ids showing a pilot's mode (PX4 POSCTL, ArduPilot LOITER) at 10 Hz to the
    daemon's port: a forged mode change."""


RECENT_RESULTS: list["EventQueries"] = []
"""The last flight results made in this process (bounded): tests/sitl/conftest.py prints their
``story()`` under a failing test, so that a CI log says why a flight went wrong."""

_STORY_EVENTS = ("gps", "phase", "leg", "fix", "braking", "homing_failed", "arrived", "say", "yielded",
                 "ready", "feed_stopped", "stopped", "test_daemon_killed", "test_camera_killed")


class EventQueries:
    """Queries over ``self.events`` (daemon events), shared by the flight results of the fakes
    and of the real autopilots."""

    events: list[dict]

    def __post_init__(self) -> None:
        RECENT_RESULTS.append(self)
        del RECENT_RESULTS[:-4]

    def story(self, max_lines: int = 80) -> str:
        """The flight in a few lines: the daemon's decisions (GPS verdicts, phases, legs, fixes,
        braking, failures, arrival) with their times, then what the result adds (``_story_tail``)."""
        lines = []
        fixes = 0
        for e in self.events:
            kind = e.get("event")
            if kind not in _STORY_EVENTS:
                continue
            if kind == "fix":
                fixes += 1
                if fixes > 3:
                    continue
            t = e.get("t_s")
            keep = {k: v for k, v in e.items() if k not in ("event", "t_s", "wall_s", "timing", "timesync")}
            text = json.dumps(keep, default=str)
            lines.append(f"  {t:8.2f} {kind}: {text[:220]}" if isinstance(t, (int, float)) else f"  {kind}: {text[:220]}")
        if fixes > 3:
            lines.append(f"  ({fixes} fixes in all)")
        stats = [e for e in self.events if e.get("event") == "position_source_stats"]
        if stats:
            # The vision's counters at the end: why relocalization queries gave no fix.
            lines.append(f"  {stats[-1].get('t_s', 0.0):8.2f} last position_source_stats: "
                         f"{json.dumps(stats[-1].get('stats'), default=str)[:300]}")
        if len(lines) > max_lines:
            lines = lines[: max_lines // 2] + [f"  ... {len(lines) - max_lines} lines ..."] + lines[-max_lines // 2:]
        return "\n".join(["daemon events:", *lines, *self._story_tail()])

    def _story_tail(self) -> list[str]:
        return []

    def first(self, **match: Any) -> Optional[dict]:
        return next((e for e in self.events if all(e.get(k) == v for k, v in match.items())), None)

    def all(self, **match: Any) -> list[dict]:
        return [e for e in self.events if all(e.get(k) == v for k, v in match.items())]


@dataclass
class Result(EventQueries):
    flavour: str
    events: list[dict]
    """Daemon events of every daemon process, in order."""
    truth: list[dict]
    cut_s: Optional[float]
    debounce_s: float
    daemon_cpu_s: float
    daemon_wall_s: float
    daemon_max_rss_kib: int
    daemon_max_private_kib: int
    daemon_exit_codes: list[int]
    workdir: Path
    gcs_heard: dict[str, int] = field(default_factory=dict)
    """With ``Flight.gcs``: what the ground station received, "TYPE system/component" -> count."""
    routed: list[str] = field(default_factory=list)
    """The fake's log lines about what it routed between its links (first of each kind)."""

    def control_truth_s(self) -> Optional[float]:
        mode = CONTROL_MODES[self.flavour]
        after = self.cut_s if self.cut_s is not None else 0.0
        return next((r["t_s"] for r in self.truth if r["t_s"] >= after and r["mode"] == mode), None)

    def takeover_s(self) -> Optional[float]:
        """Control mode in the truth, after the GPS cut plus the debounce."""
        c = self.control_truth_s()
        if c is None or self.cut_s is None:
            return None
        return c - (self.cut_s + self.debounce_s)

    def landed_record(self) -> Optional[dict]:
        """The truth where the vehicle was handed to a landing mode (after the cut)."""
        after = self.cut_s or 0.0
        return next((r for r in self.truth if r["t_s"] >= after and r["mode"] in LAND_MODES), None)

    def home_error_m(self) -> Optional[float]:
        """Horizontal distance from home at the end of the landing (or the last record)."""
        start = self.landed_record()
        if start is None:
            return None
        later = [r for r in self.truth if r["t_s"] >= start["t_s"]]
        on_ground = next((r for r in later if r["landed_state"] == "ON_GROUND"), None)
        r = on_ground or later[-1]
        return math.hypot(r["x_e_m"], r["y_n_m"])

    def flown_m(self) -> Optional[tuple[float, float]]:
        """(true distance flown from takeover to the landing hand-back, straight distance
        from the takeover position to home)."""
        c = self.control_truth_s()
        land = self.landed_record()
        if c is None or land is None:
            return None
        seg = [r for r in self.truth if c <= r["t_s"] <= land["t_s"]]
        if len(seg) < 2:
            return None
        d = sum(math.hypot(b["x_e_m"] - a["x_e_m"], b["y_n_m"] - a["y_n_m"]) for a, b in zip(seg, seg[1:]))
        return d, math.hypot(seg[0]["x_e_m"], seg[0]["y_n_m"])

    def truth_at(self, t_s: float) -> Optional[tuple[float, float]]:
        """True (east, north) at fake time `t_s`, linear between truth records."""
        for a, b in zip(self.truth, self.truth[1:]):
            if a["t_s"] <= t_s <= b["t_s"]:
                w = (t_s - a["t_s"]) / max(b["t_s"] - a["t_s"], 1e-9)
                return (a["x_e_m"] + w * (b["x_e_m"] - a["x_e_m"]), a["y_n_m"] + w * (b["y_n_m"] - a["y_n_m"]))
        return None

    def fix_errors(self) -> list[tuple[float, float]]:
        """(error against the truth at the fix's frame time, the fix's sigma), metres, for every
        relocalization fix that says its autopilot time (the fake's clock is the autopilot's)."""
        out = []
        for e in self.all(event="fix"):
            t = e.get("autopilot_t_s")
            p = self.truth_at(t) if t is not None else None
            if p is not None:
                out.append((math.hypot(e["position"][0] - p[0], e["position"][1] - p[1]), e["sigma_m"]))
        return out

    def _story_tail(self) -> list[str]:
        out = [f"summary: {json.dumps(self.summary(), default=str)}",
               f"daemon exit codes {self.daemon_exit_codes}, cpu {self.daemon_cpu_s:.1f} s in {self.daemon_wall_s:.1f} s"]
        if self.truth:
            last = self.truth[-1]
            out.append("last truth: " + json.dumps({k: last.get(k) for k in (
                "t_s", "mode", "armed", "landed_state", "x_e_m", "y_n_m", "z_u_m")}, default=str))
        return out

    def summary(self) -> dict:
        flown = self.flown_m()
        land = self.landed_record()
        c = self.control_truth_s()
        cpu = 100.0 * self.daemon_cpu_s / self.daemon_wall_s if self.daemon_wall_s > 0 else None
        return {
            "flavour": self.flavour,
            "takeover_s": self.takeover_s(),
            "flown_m": flown[0] if flown else None,
            "direct_m": flown[1] if flown else None,
            "flown_over_direct": (flown[0] / flown[1]) if flown and flown[1] > 0 else None,
            "homing_s": (land["t_s"] - c) if land and c is not None else None,
            "home_error_m": self.home_error_m(),
            "legs": len(self.all(event="leg")),
            "fixes": next((e.get("fixes") for e in self.events if e["event"] == "arrived"), None),
            "fix_error_m_median": _median([e for e, _ in self.fix_errors()]),
            "fix_error_m_max": max((e for e, _ in self.fix_errors()), default=None),
            "cpu_pct": cpu,
            "rss_mib": self.daemon_max_rss_kib / 1024.0,
            "private_mib": self.daemon_max_private_kib / 1024.0,
        }


def _median(xs: list[float]) -> Optional[float]:
    xs = sorted(xs)
    if not xs:
        return None
    n = len(xs)
    return xs[n // 2] if n % 2 else 0.5 * (xs[n // 2 - 1] + xs[n // 2])


class _Daemon:
    """One daemon process, its stdout read by a thread, its CPU and memory sampled."""

    def __init__(self, binary: Path, config: Path, sink: list[dict], lock: threading.Lock, on_event: Callable[[], None]) -> None:
        self.proc = subprocess.Popen(
            [str(binary), "run", "--config", str(config)],
            stdout=subprocess.PIPE,
            stderr=open(config.parent / "daemon.err", "a"),
            text=True,
            env={**os.environ, "RUST_BACKTRACE": "0"},
        )
        self.started = time.monotonic()
        self.cpu_s = 0.0
        self.max_rss_kib = 0
        self.max_private_kib = 0
        self._tick = os.sysconf("SC_CLK_TCK")

        def read() -> None:
            assert self.proc.stdout is not None
            for line in self.proc.stdout:
                line = line.strip()
                if not line:
                    continue
                try:
                    ev = json.loads(line)
                except json.JSONDecodeError:
                    ev = {"event": "unparsable_output", "line": line}
                with lock:
                    sink.append(ev)
                on_event()

        self.reader = threading.Thread(target=read, daemon=True)
        self.reader.start()

    def sample(self) -> None:
        try:
            stat = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
            self.cpu_s = (int(stat[11]) + int(stat[12])) / self._tick
            for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    self.max_rss_kib = max(self.max_rss_kib, int(line.split()[1]))
            # RSS counts the clean, shared code pages of every library OpenCV pulls in;
            # the daemon's own memory is its private dirty pages.
            for line in Path(f"/proc/{self.proc.pid}/smaps_rollup").read_text().splitlines():
                if line.startswith("Private_Dirty:"):
                    self.max_private_kib = max(self.max_private_kib, int(line.split()[1]))
        except (OSError, IndexError, ValueError):
            pass

    def stop(self, kill: bool = False) -> int:
        if self.proc.poll() is None:
            if kill:
                self.proc.kill()
            else:
                self.proc.terminate()
        try:
            rc = self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            rc = self.proc.wait()
        self.reader.join(timeout=2)
        return rc


class _UdpRelay:
    """A UDP relay between the vehicle side and the daemon, as mavlink-router forwards a
    vehicle's link: whatever any sender sends to `port` goes to the daemon from the relay's
    one socket; the daemon's replies go to the first sender (the autopilot)."""

    def __init__(self, daemon_port: int) -> None:
        self.vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.vehicle.bind(("127.0.0.1", 0))
        self.port = self.vehicle.getsockname()[1]
        self.daemon_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.daemon_side.bind(("127.0.0.1", 0))
        self.daemon = ("127.0.0.1", daemon_port)
        self.autopilot: Optional[tuple] = None
        for f in (self._up, self._down):
            threading.Thread(target=f, daemon=True).start()

    def _up(self) -> None:
        while True:
            try:
                data, addr = self.vehicle.recvfrom(65536)
            except OSError:
                return
            if self.autopilot is None:
                self.autopilot = addr
            try:
                self.daemon_side.sendto(data, self.daemon)
            except OSError:
                pass  # the daemon is not listening (yet, or restarting)

    def _down(self) -> None:
        while True:
            try:
                data, _ = self.daemon_side.recvfrom(65536)
            except OSError:
                return
            if self.autopilot is not None:
                self.vehicle.sendto(data, self.autopilot)

    def close(self) -> None:
        self.vehicle.close()
        self.daemon_side.close()


class _GroundStation:
    """A ground station on the fake's second link: HEARTBEAT at 1 Hz as system 255 component
    190 (MAV_TYPE_GCS), and a count of what it hears by type and sender."""

    def __init__(self) -> None:
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190,
                                               dialect="ardupilotmega")
        self.port = self.conn.port.getsockname()[1]
        self.heard: dict[str, int] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        next_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb:  # udpin sends to every address heard from (none yet: nothing)
                self.conn.mav.heartbeat_send(6, 8, 0, 0, 4)  # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, active
                next_hb = now + 1.0
            try:
                m = self.conn.recv_match(blocking=True, timeout=0.1)
            except OSError:
                return
            if m is not None and m.get_type() != "BAD_DATA":
                key = f"{m.get_type()} {m.get_srcSystem()}/{m.get_srcComponent()}"
                self.heard[key] = self.heard.get(key, 0) + 1

    def close(self) -> dict[str, int]:
        self._stop.set()
        self._thread.join(timeout=2)
        self.conn.close()
        return dict(self.heard)


def _forge_heartbeats(flavour: str, port: int) -> None:
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1,
                                      dialect="ardupilotmega")
    px4 = flavour == "px4"
    autopilot = 12 if px4 else 3  # MAV_AUTOPILOT_PX4 / ARDUPILOTMEGA
    custom = (3 << 16) if px4 else 5  # PX4 POSCTL / ArduCopter LOITER
    for _ in range(10):
        conn.mav.heartbeat_send(2, autopilot, 128 | 1 | 16, custom, 4)  # quadrotor, armed + custom
        time.sleep(0.1)
    conn.close()


def fly(flight: Flight, workdir: Optional[Path] = None) -> Result:
    """Flies `flight` in real time and returns the daemon's events and the truth."""
    own = workdir is None
    workdir = Path(workdir or tempfile.mkdtemp(prefix="homeward-sitl-"))
    workdir.mkdir(parents=True, exist_ok=True)
    mav_port, truth_port = free_udp_port(), free_udp_port()
    daemon_link = f"tcpout:127.0.0.1:{mav_port}" if flight.transport == "tcp" else f"udpin:127.0.0.1:{mav_port}"
    fake_link = f"tcpin:127.0.0.1:{mav_port}" if flight.transport == "tcp" else f"udpout:127.0.0.1:{mav_port}"
    relay = None
    forge_port = mav_port
    if flight.transport == "relay":
        relay = _UdpRelay(mav_port)
        fake_link = f"udpout:127.0.0.1:{relay.port}"
        forge_port = relay.port
    cfg = {
        "link": {"connection": daemon_link},
        "homing": {"altitude_m": float(flight.scenario.get("takeoff_alt_m", 30)), "speed_m_s": 8.0},
        "mapping": {"state_dir": str(workdir / "state")},
        "estimator": {"source": "sitl-odometry", "simulation": True},
        "estimator.sitl": {"truth_udp": f"127.0.0.1:{truth_port}"},
    }
    camera_port = free_tcp_port() if flight.vision else None
    if flight.vision:
        cfg["estimator"] = {"source": "vision", "simulation": False}
        del cfg["estimator.sitl"]
        cfg["vision"] = {"frames": f"sitl:127.0.0.1:{camera_port}"}
        if flight.camera_device:
            cfg["vision"] = {"frames": gst_raw_pipeline(camera_port)}
            # The renderer's camera (sitl/camera defaults), as a calibration would give it.
            cfg["vision.camera"] = {"width_px": 640, "height_px": 480, "fx_px": 320.0, "fy_px": 320.0,
                                    "cx_px": 319.5, "cy_px": 239.5, "latency_ms": 0.0}
        # Attitude at 50 Hz: a frame's attitude is interpolated between ATTITUDE samples,
        # and at 30 m height 0.01 rad of attitude error is 0.3 m on the ground.
        cfg["link"]["telemetry_hz"] = 50.0
    for sec, keys in flight.config.items():
        cfg.setdefault(sec, {}).update(keys)
    config_path = workdir / "homeward.toml"
    write_config(config_path, cfg)
    scenario_path = workdir / "scenario.json"
    scenario_path.write_text(json.dumps(flight.scenario))
    truth_path = workdir / "truth.jsonl"
    cut = next((e["t_s"] for e in flight.scenario.get("events", []) if e["event"] == "gps_fail"), None)
    debounce = float(cfg.get("gps_loss", {}).get("debounce_s", 0.5))

    events: list[dict] = []
    lock = threading.Lock()
    stop_at: list[float] = []

    def check() -> None:
        if flight.stop_when and not stop_at:
            with lock:
                snapshot = list(events)
            if flight.stop_when(snapshot):
                stop_at.append(time.monotonic() + flight.linger_s)

    renderer = None
    if flight.vision:
        # The renderer listens for the fake's truth (UDP) and serves frames (TCP); the daemon
        # connects to it and retries until it is up.
        renderer = subprocess.Popen(
            [sys.executable, str(RENDERER), "--pose-udp-port", str(truth_port),
             *(["--tcp-port", "0", "--raw-tcp-port", str(camera_port),
                "--raw-latency-ms", str(flight.camera_device_latency_ms)]
               if flight.camera_device else ["--tcp-port", str(camera_port)]),
             "--rate-hz", str(flight.camera_rate_hz), "--seed", str(flight.camera_seed),
             "--truth-out", str(workdir / "camera_truth.jsonl"), "--log-level", "WARNING",
             *(["--relief-m", str(flight.relief_m), "--terrain-seed", str(flight.terrain_seed)]
               if flight.relief_m else []),
             *((["--sun-later-min", str(flight.sun_later_min)]
                + ([] if flight.sun_change_at_s is None else ["--sun-change-at-s", str(flight.sun_change_at_s)]))
               if flight.sun_later_min else []),
             *(["--parallax"] if flight.parallax else []),
             *(["--vegetation-noise", str(flight.vegetation_noise)] if flight.vegetation_noise else [])],
            stdout=subprocess.DEVNULL,
            stderr=open(workdir / "camera.log", "w"),
        )
    gcs = _GroundStation() if flight.gcs else None
    daemons: list[_Daemon] = []
    if flight.start_daemon:
        daemons.append(_Daemon(flight.binary, config_path, events, lock, check))
        time.sleep(0.3 + flight.fake_delay_s)
    spawn = time.monotonic()
    fake = subprocess.Popen(
        [sys.executable, str(FAKE), "--flavour", flight.flavour, "--mavlink", fake_link,
         "--scenario", str(scenario_path), "--truth-log", str(truth_path), "--truth-log-hz", "10",
         "--truth-udp", f"127.0.0.1:{truth_port}", "--truth-udp-hz", "50" if flight.vision else "20",
         "--duration-s", str(flight.duration_s), *flight.fake_args,
         *(["--gcs-mavlink", f"udpout:127.0.0.1:{gcs.port}"] if gcs is not None else []),
         *(["--relief-m", str(flight.relief_m), "--terrain-seed", str(flight.terrain_seed)] if flight.relief_m else []),
         *(["--rangefinder"] if flight.rangefinder else [])],
        stdout=subprocess.DEVNULL,
        stderr=open(workdir / "fake.log", "w"),
    )
    restarted = flight.restart_daemon_at_s is None
    forged = flight.forge_heartbeat_at_s is None
    codes: list[int] = []
    try:
        while fake.poll() is None:
            time.sleep(0.1)
            for d in daemons[-1:]:
                d.sample()
            if not restarted and time.monotonic() - spawn >= flight.restart_daemon_at_s:
                restarted = True
                codes.append(daemons[-1].stop(kill=True))
                with lock:
                    events.append({"event": "test_daemon_killed"})
                if flight.before_restart is not None:
                    flight.before_restart(workdir / "state")
                daemons.append(_Daemon(flight.binary, config_path, events, lock, check))
            if (renderer is not None and flight.kill_camera_at_s is not None and renderer.poll() is None
                    and time.monotonic() - spawn >= flight.kill_camera_at_s):
                renderer.kill()
                with lock:
                    events.append({"event": "test_camera_killed"})
            if not forged and time.monotonic() - spawn >= flight.forge_heartbeat_at_s:
                forged = True
                threading.Thread(target=_forge_heartbeats, args=(flight.flavour, forge_port), daemon=True).start()
                with lock:
                    events.append({"event": "test_forgery_started"})
            if stop_at and time.monotonic() >= stop_at[0]:
                break
    finally:
        if fake.poll() is None:
            fake.terminate()
            try:
                fake.wait(timeout=5)
            except subprocess.TimeoutExpired:
                fake.kill()
        for d in daemons[-1:]:
            d.sample()
        codes += [d.stop() for d in daemons[len(codes):]]
        if relay is not None:
            relay.close()
        gcs_heard = gcs.close() if gcs is not None else {}
        if renderer is not None:
            renderer.terminate()
            try:
                renderer.wait(timeout=5)
            except subprocess.TimeoutExpired:
                renderer.kill()
    truth = read_jsonl(truth_path)
    try:
        fake_log = (workdir / "fake.log").read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError:
        fake_log = []
    result = Result(
        flavour=flight.flavour,
        events=events,
        truth=truth,
        cut_s=cut,
        debounce_s=debounce,
        daemon_cpu_s=sum(d.cpu_s for d in daemons),
        daemon_wall_s=sum(time.monotonic() - d.started for d in daemons[:1]),
        daemon_max_rss_kib=max((d.max_rss_kib for d in daemons), default=0),
        daemon_max_private_kib=max((d.max_private_kib for d in daemons), default=0),
        daemon_exit_codes=codes,
        workdir=workdir,
        gcs_heard=gcs_heard,
        routed=[ln.split("fake_autopilot: ", 1)[-1] for ln in fake_log if "fake_autopilot: routing " in ln],
    )
    if own and os.environ.get("HOMEWARD_KEEP_SITL") is None:
        shutil.rmtree(workdir, ignore_errors=True)
    return result


def read_jsonl(path: Path) -> list[dict]:
    """The JSON lines of `path` (none if it is missing); a line that does not parse is skipped
    (the last one may be cut when its writer is stopped)."""
    out = []
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                pass
    return out


def arrived(events: list[dict]) -> bool:
    return any(e["event"] in ("arrived", "homing_failed") for e in events)


def landed(events: list[dict]) -> bool:
    return any(e["event"] == "phase" and e.get("phase") == "monitoring" and not e.get("armed", True) for e in events)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=["demo"], help="demo: the README's main job")
    ap.add_argument("--flavour", choices=["px4", "ardupilot"], default="px4")
    ap.add_argument("--json", action="store_true", help="print the summary as one JSON line")
    ap.add_argument("--keep", type=Path, default=REPO / "target" / "demo-run",
                    help="keep the run's files (config, truth, state with its flight record) here "
                         "(default target/demo-run, emptied first)")
    ap.add_argument("--no-record", action="store_true",
                    help="mapping.record_flights = false (no flight record folder)")
    ap.add_argument("--estimator", choices=["vision", "sitl-odometry"], default="vision",
                    help="vision: the real pipeline on the SITL camera renderer (default); "
                         "sitl-odometry: the simulation-only odometry made from the truth")
    ap.add_argument("--sun-later-min", type=float, default=0.0, metavar="M",
                    help="with vision: at the GPS cut the renderer's sun moves as it does in M minutes "
                         "(a homing long after the mapping; sitl/README-camera.md, \"Lighting\")")
    args = ap.parse_args()
    if not default_binary().exists():
        print(f"homeward binary not found ({default_binary()}); build it first", file=sys.stderr)
        return 2
    scenario = demo_scenario()
    print(f"SITL demo ({args.flavour}): mission of {len(scenario['mission'])} waypoints, GPS fix lost at "
          f"t = {scenario['events'][0]['t_s']:.0f} s; the daemon maps, takes over and brings the vehicle home "
          "(real time, about 2 minutes)...", file=sys.stderr, flush=True)
    shutil.rmtree(args.keep, ignore_errors=True)
    config = {"mapping": {"record_flights": False}} if args.no_record else {}
    r = fly(Flight(args.flavour, scenario, duration_s=200.0, stop_when=landed, linger_s=1.0,
                   vision=args.estimator == "vision", config=config, sun_later_min=args.sun_later_min,
                   sun_change_at_s=scenario["events"][0]["t_s"] if args.sun_later_min else None), args.keep)
    s = r.summary()
    records = sorted((args.keep / "state" / "flights").glob("flight-*"))
    s["record"] = str(records[-1]) if records else None
    if args.json:
        print(json.dumps(s))
    else:
        def f(v: Any, fmt: str = ".2f") -> str:
            return "n/a" if v is None else format(v, fmt)
        print(f"autopilot flavour           {s['flavour']}, position source {args.estimator}")
        print(f"takeover after debounce     {f(s['takeover_s'])} s (target <= 1.0)")
        print(f"flown home (truth)          {f(s['flown_m'], '.1f')} m over {s['legs']} legs, {f(s['homing_s'], '.1f')} s")
        print(f"straight line home          {f(s['direct_m'], '.1f')} m  (flown / direct = {f(s['flown_over_direct'], '.3f')})")
        print(f"error at home (touchdown)   {f(s['home_error_m'])} m (target <= 3)")
        print(f"daemon CPU / memory         {f(s['cpu_pct'], '.1f')} % of a core / {f(s['private_mib'], '.1f')} MiB private "
              f"({f(s['rss_mib'], '.1f')} MiB RSS with shared library pages)")
        if records:
            state = args.keep / "state"
            try:
                state, binary = state.relative_to(Path.cwd()), default_binary().relative_to(Path.cwd())
            except ValueError:
                binary = default_binary()
            print(f"flight record               {s['record']}")
            print(f"inspect it                  {binary} inspect {state}   "
                  f"(--json, --html report.html, --geojson FILE, --kml FILE; the .tlog opens in QGroundControl)")
    ok = s["home_error_m"] is not None and s["home_error_m"] <= 3.0
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
