"""Vehicle poses: parsing, interpolation, trajectories, test legs and the UDP truth input.

A pose is the fake autopilot's *true* state in the local ENU frame:
``t_s`` (s since autopilot boot, same time base as MAVLink ``time_boot_ms``),
``x_e_m``, ``y_n_m``, ``z_u_m`` (m, z above the flat ground z = 0) and
``roll_rad``, ``pitch_rad``, ``yaw_rad`` (MAVLink ATTITUDE conventions: yaw 0 =
north, positive clockwise). See geometry.py for the rotation conventions.
"""

from __future__ import annotations

import bisect
import json
import logging
import math
import socket
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass
from typing import Iterable

import numpy as np

log = logging.getLogger("camera.pose")

POSE_KEYS = ("t_s", "x_e_m", "y_n_m", "z_u_m", "roll_rad", "pitch_rad", "yaw_rad")
GRAVITY_M_S2 = 9.80665


class PoseError(ValueError):
    """A pose record is unusable (missing key, non-numeric or non-finite value)."""


def wrap_pi(a: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    r = math.remainder(a, 2.0 * math.pi)
    return math.pi if r <= -math.pi else r


@dataclass(frozen=True)
class Pose:
    """True vehicle pose (see module docstring for units and frames)."""

    t_s: float
    x_e_m: float
    y_n_m: float
    z_u_m: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float

    @classmethod
    def from_mapping(cls, d: dict) -> "Pose":
        """Build from a dict with at least POSE_KEYS (extra keys are ignored).

        Raises PoseError naming the missing/bad keys.
        """
        if not isinstance(d, dict):
            raise PoseError(f"pose record is not a JSON object but {type(d).__name__}")
        missing = [k for k in POSE_KEYS if k not in d]
        if missing:
            raise PoseError(f"missing key(s) {', '.join(missing)}")
        vals = {}
        for k in POSE_KEYS:
            v = d[k]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise PoseError(f"key {k} is not a finite number: {v!r}")
            vals[k] = float(v)
        return cls(**vals)

    def to_dict(self) -> dict:
        return asdict(self)


def interpolate(p0: Pose, p1: Pose, t_s: float) -> Pose:
    """Linear interpolation (extrapolation outside [p0.t_s, p1.t_s]); yaw along the shorter arc."""
    dt = p1.t_s - p0.t_s
    a = 0.0 if dt <= 0 else (t_s - p0.t_s) / dt

    def lerp(u: float, v: float) -> float:
        return u + a * (v - u)

    return Pose(t_s, lerp(p0.x_e_m, p1.x_e_m), lerp(p0.y_n_m, p1.y_n_m), lerp(p0.z_u_m, p1.z_u_m),
                lerp(p0.roll_rad, p1.roll_rad), lerp(p0.pitch_rad, p1.pitch_rad),
                wrap_pi(p0.yaw_rad + a * wrap_pi(p1.yaw_rad - p0.yaw_rad)))


class Trajectory:
    """Time-sorted list of poses with interpolation (clamped at the ends)."""

    def __init__(self, poses: Iterable[Pose]) -> None:
        ps = sorted(poses, key=lambda p: p.t_s)
        dedup: list[Pose] = []
        for p in ps:
            if dedup and p.t_s <= dedup[-1].t_s:
                continue
            dedup.append(p)
        if not dedup:
            raise PoseError("trajectory has no valid pose")
        self.poses = dedup
        self._t = [p.t_s for p in dedup]

    @property
    def t_start_s(self) -> float:
        return self._t[0]

    @property
    def t_end_s(self) -> float:
        return self._t[-1]

    def __len__(self) -> int:
        return len(self.poses)

    def pose_at(self, t_s: float) -> Pose:
        """Pose at ``t_s`` (interpolated; clamped to the first/last pose outside the time span)."""
        if t_s <= self._t[0]:
            p = self.poses[0]
            return Pose(t_s, *astuple_no_t(p))
        if t_s >= self._t[-1]:
            p = self.poses[-1]
            return Pose(t_s, *astuple_no_t(p))
        k = bisect.bisect_right(self._t, t_s)
        return interpolate(self.poses[k - 1], self.poses[k], t_s)

    @classmethod
    def from_jsonl(cls, path: str) -> "Trajectory":
        """Read JSON lines (one pose object per line; blank and '#' lines ignored; bad lines logged and skipped)."""
        poses: list[Pose] = []
        with open(path, encoding="utf-8") as f:
            for n, line in enumerate(f, 1):
                line = line.strip()
                if not line or line.startswith("#"):
                    continue
                try:
                    poses.append(Pose.from_mapping(json.loads(line)))
                except (json.JSONDecodeError, PoseError) as e:
                    log.warning("%s:%d: skipped pose line: %s", path, n, e)
        return cls(poses)

    def to_jsonl(self, path: str) -> None:
        """Write one JSON pose object per line."""
        with open(path, "w", encoding="utf-8") as f:
            for p in self.poses:
                f.write(json.dumps({k: round(v, 9) for k, v in p.to_dict().items()}) + "\n")


def astuple_no_t(p: Pose) -> tuple[float, ...]:
    return (p.x_e_m, p.y_n_m, p.z_u_m, p.roll_rad, p.pitch_rad, p.yaw_rad)


# --------------------------------------------------------------------------- test legs
def generate_leg(kind: str = "straight", length_m: float = 500.0, height_m: float = 50.0, speed_m_s: float = 8.0,
                 start_x_m: float = 0.0, start_y_m: float = 0.0, heading_deg: float = 0.0, turn_deg: float = 90.0,
                 t0_s: float = 10.0, rate_hz: float = 50.0, wobble: bool = True, seed: int = 0) -> Trajectory:
    """Ground-truth trajectory of a straight or constant-radius curved leg.

    Multirotor-like: constant ground speed ``speed_m_s`` at height ``height_m``,
    yaw along the track (``heading_deg`` at the start, aviation convention),
    cruise pitch nose-down ``~1 deg per m/s`` (max 20 deg), bank
    ``atan(v^2 / (g R))`` in turns (``turn_deg`` > 0 turns right/clockwise),
    plus (if ``wobble``) small seeded attitude (+-1.5 deg) and height (+-0.3 m)
    oscillations. Samples at ``rate_hz`` from ``t0_s``.
    """
    if kind not in ("straight", "curve"):
        raise ValueError("kind must be 'straight' or 'curve'")
    if length_m <= 0 or speed_m_s <= 0 or height_m <= 0 or rate_hz <= 0:
        raise ValueError("length_m, speed_m_s, height_m and rate_hz must be > 0")
    r = np.random.default_rng([seed & 0xFFFFFFFF, 0x1E6])
    ph = r.uniform(0, 2 * math.pi, 4)
    duration = length_m / speed_m_s
    n = int(math.floor(duration * rate_hz)) + 1
    t = np.arange(n) / rate_hz
    if t[-1] < duration - 1e-9:
        t = np.append(t, duration)
    s = speed_m_s * t
    psi0 = math.radians(heading_deg)
    turn = math.radians(turn_deg) if kind == "curve" else 0.0
    psi = psi0 + turn * s / length_m
    # integrate the track exactly for a constant-curvature path
    if abs(turn) < 1e-12:
        x = start_x_m + s * math.sin(psi0)
        y = start_y_m + s * math.cos(psi0)
        bank = np.zeros_like(t)
    else:
        radius = length_m / turn  # signed
        x = start_x_m + radius * (np.cos(psi0) - np.cos(psi))
        y = start_y_m + radius * (np.sin(psi) - np.sin(psi0))
        bank = np.full_like(t, math.atan(speed_m_s ** 2 / (GRAVITY_M_S2 * radius)))
    pitch = np.full_like(t, -math.radians(min(20.0, 1.0 * speed_m_s)))
    z = np.full_like(t, height_m)
    if wobble:
        bank = bank + math.radians(1.5) * np.sin(2 * math.pi * t / 3.1 + ph[0])
        pitch = pitch + math.radians(1.2) * np.sin(2 * math.pi * t / 4.3 + ph[1])
        psi = psi + math.radians(1.0) * np.sin(2 * math.pi * t / 5.7 + ph[2])
        z = z + 0.3 * np.sin(2 * math.pi * t / 7.9 + ph[3])
    return Trajectory(Pose(float(t0_s + ti), float(xi), float(yi), float(zi), float(ro), float(pi), wrap_pi(float(ya)))
                      for ti, xi, yi, zi, ro, pi, ya in zip(t, x, y, z, bank, pitch, psi))


# --------------------------------------------------------------------------- live input
class PoseBuffer:
    """Thread-safe buffer of the latest poses (autopilot time base), with interpolation."""

    def __init__(self, maxlen: int = 512) -> None:
        self._poses: deque[Pose] = deque(maxlen=maxlen)
        self._cv = threading.Condition()
        self.generation = 0  # incremented on every reset (autopilot restart / time jump back)
        # (host arrival, host arrival - pose time), host monotonic seconds: the least-delayed
        # arrivals of the last seconds map the autopilot's time onto the host's.
        self._offsets: deque[tuple[float, float]] = deque(maxlen=maxlen)

    def push(self, p: Pose) -> str:
        """Add a pose. Returns "ok", "old" (not newer than the last one, dropped) or "reset"."""
        with self._cv:
            status = "ok"
            if self._poses:
                last = self._poses[-1].t_s
                if p.t_s < last - 1.0:
                    self._poses.clear()
                    self.generation += 1
                    status = "reset"
                elif p.t_s <= last:
                    return "old"
            if status == "reset":
                self._offsets.clear()
            now = time.monotonic()
            self._offsets.append((now, now - p.t_s))
            self._poses.append(p)
            self._cv.notify_all()
            return status

    def host_time_of(self, t_s: float, window_s: float = 2.0) -> float | None:
        """The host's monotonic time (s) of the autopilot time ``t_s``, by the least-delayed
        pose of the last ``window_s`` (None before the first pose)."""
        with self._cv:
            if not self._offsets:
                return None
            newest = self._offsets[-1][0]
            return t_s + min(o for a, o in self._offsets if a >= newest - window_s)

    def newest_t(self) -> float | None:
        with self._cv:
            return self._poses[-1].t_s if self._poses else None

    def oldest_t(self) -> float | None:
        with self._cv:
            return self._poses[0].t_s if self._poses else None

    def wait_newer_than(self, t_s: float | None, timeout_s: float) -> bool:
        """Block until the newest pose time exceeds ``t_s`` (or any pose if None); False on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while True:
                if self._poses and (t_s is None or self._poses[-1].t_s >= t_s):
                    return True
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(left)

    def pose_at(self, t_s: float, max_extrapolation_s: float = 0.25) -> Pose | None:
        """Interpolated pose at ``t_s`` from the buffered poses; linear extrapolation from the two
        newest (oldest) poses up to ``max_extrapolation_s``, clamped beyond. None if empty."""
        with self._cv:
            ps = list(self._poses)
        if not ps:
            return None
        if len(ps) == 1:
            return Pose(t_s, *astuple_no_t(ps[0]))
        if t_s >= ps[-1].t_s:
            return interpolate(ps[-2], ps[-1], min(t_s, ps[-1].t_s + max_extrapolation_s))
        if t_s <= ps[0].t_s:
            return interpolate(ps[0], ps[1], max(t_s, ps[0].t_s - max_extrapolation_s))
        ts = [p.t_s for p in ps]
        k = bisect.bisect_right(ts, t_s)
        return interpolate(ps[k - 1], ps[k], t_s)


class UdpPoseReceiver:
    """Receive JSON pose datagrams on 127.0.0.1:port into a :class:`PoseBuffer` (background thread).

    One JSON object per datagram with at least POSE_KEYS; extra keys are
    ignored; a datagram with a missing/bad key or invalid JSON is logged
    (rate-limited) and skipped.
    """

    def __init__(self, buffer: PoseBuffer, port: int, host: str = "127.0.0.1") -> None:
        self.buffer = buffer
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind((host, port))
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        self.stats = {"datagrams": 0, "accepted": 0, "bad_json": 0, "bad_pose": 0, "old": 0, "resets": 0}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="pose-udp", daemon=True)
        self._warned = 0

    def start(self) -> "UdpPoseReceiver":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.sock.close()

    def _warn(self, msg: str, *args: object) -> None:
        self._warned += 1
        if self._warned <= 20 or self._warned % 100 == 0:
            log.warning(msg + (" (warning %d)" % self._warned if self._warned > 20 else ""), *args)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, _ = self.sock.recvfrom(65536)
            except socket.timeout:
                continue
            except OSError:
                if self._stop.is_set():
                    return
                continue
            self.stats["datagrams"] += 1
            try:
                obj = json.loads(data.decode("utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError) as e:
                self.stats["bad_json"] += 1
                self._warn("pose datagram is not valid JSON (%s); skipped", e)
                continue
            try:
                p = Pose.from_mapping(obj)
            except PoseError as e:
                self.stats["bad_pose"] += 1
                self._warn("pose datagram skipped: %s", e)
                continue
            st = self.buffer.push(p)
            if st == "old":
                self.stats["old"] += 1
            elif st == "reset":
                self.stats["resets"] += 1
                log.warning("autopilot time went back to t_s=%.3f (restart?): pose buffer reset", p.t_s)
                self.stats["accepted"] += 1
            else:
                self.stats["accepted"] += 1
