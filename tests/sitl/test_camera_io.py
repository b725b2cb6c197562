"""SITL camera renderer: stream protocol, TCP server, live UDP pose input, offline outputs, test legs.

Every subprocess gets ``--duration-s`` as a safety net and is always stopped by the fixture;
every wait is bounded.
"""

from __future__ import annotations

import csv
import json
import math
import queue
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import cv2  # noqa: E402

from sitl.camera import Pose, generate_leg  # noqa: E402
from sitl.camera.client import FrameClient  # noqa: E402
from sitl.camera.protocol import HEADER_LEN, PIXEL_BGR8, PIXEL_GRAY8, FrameHeader, ProtocolError, unpack_header  # noqa: E402
from sitl.camera.server import FrameServer  # noqa: E402

RENDERER = REPO / "sitl" / "camera_renderer.py"
SAFETY_S = 60.0


# --------------------------------------------------------------------------- helpers
class RendererProcess:
    """``sitl/camera_renderer.py`` as a subprocess with its stdout JSON events on a queue."""

    def __init__(self, args: list[str], log_path: Path) -> None:
        self.log_path = log_path
        self._log = open(log_path, "w", encoding="utf-8")
        self.proc = subprocess.Popen([sys.executable, str(RENDERER), *args], stdout=subprocess.PIPE,
                                     stderr=self._log, stdin=subprocess.DEVNULL, text=True)
        self.events: "queue.Queue[dict]" = queue.Queue()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            try:
                self.events.put(json.loads(line))
            except json.JSONDecodeError:
                pass

    def event(self, name: str, timeout_s: float) -> dict:
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"no {name!r} event within {timeout_s} s; log:\n{self.log()}")
            try:
                ev = self.events.get(timeout=min(left, 0.2))
            except queue.Empty:
                if self.proc.poll() is not None and self.events.empty():
                    raise AssertionError(f"renderer exited ({self.proc.returncode}) before {name!r}; "
                                         f"log:\n{self.log()}") from None
                continue
            if ev.get("event") == name:
                return ev

    def stop(self, timeout_s: float = 10.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._reader.join(timeout=5)
        if not self._log.closed:
            self._log.close()
        return self.proc.returncode

    def wait(self, timeout_s: float) -> int:
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.stop()
            raise AssertionError(f"renderer did not finish within {timeout_s} s; log:\n{self.log()}") from None

    def log(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(encoding="utf-8", errors="replace")


@pytest.fixture
def renderer(tmp_path: Path) -> Iterator[Callable[..., RendererProcess]]:
    started: list[RendererProcess] = []

    def start(*args: str) -> RendererProcess:
        p = RendererProcess(list(args), tmp_path / f"renderer-{len(started)}.log")
        started.append(p)
        return p

    yield start
    for p in started:
        p.stop()


def _rst_close(sock: socket.socket) -> None:
    """Close abruptly (TCP RST), like a crashed client."""
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    sock.close()


# --------------------------------------------------------------------------- protocol + server
def test_header_round_trip_and_validation() -> None:
    h = FrameHeader(123_456_789_012, 42, 640, 480, PIXEL_GRAY8, 320.0, 320.0, 319.5, 239.5, -0.1, 0.02, 5000)
    b = h.pack()
    assert len(b) == HEADER_LEN == 64
    assert b[:4] == b"HWCF" and struct.unpack_from("<HH", b, 4) == (1, 64)
    assert struct.unpack_from("<QI", b, 8) == (123_456_789_012, 42)
    assert struct.unpack_from("<I", b, 28)[0] == 640 * 480
    u = unpack_header(b)
    assert (u.timestamp_us, u.seq, u.width, u.height, u.payload_len, u.stride) == (123_456_789_012, 42, 640, 480, 307200, 640)
    assert (u.fx, u.cx, u.cy, u.exposure_us) == (320.0, 319.5, 239.5, 5000)
    assert u.k1 == pytest.approx(-0.1) and u.k2 == pytest.approx(0.02)
    c = unpack_header(FrameHeader(1, 2, 640, 480, PIXEL_BGR8, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0).pack())
    assert (c.channels, c.stride, c.payload_len) == (3, 1920, 921_600)
    with pytest.raises(ProtocolError):
        unpack_header(b"XXXX" + b[4:])
    with pytest.raises(ProtocolError):
        unpack_header(b[:4] + struct.pack("<H", 2) + b[6:])


def _synthetic_frame(seq: int) -> bytes:
    img = np.full((48, 64), seq % 256, np.uint8)
    return FrameHeader(1_000_000 + seq * 50_000, seq, 64, 48, PIXEL_GRAY8, 32.0, 32.0, 31.5, 23.5, 0.0, 0.0, 5000).pack() \
        + img.tobytes()


def test_server_survives_disconnecting_and_replaced_clients() -> None:
    srv = FrameServer(0).start()
    stop = threading.Event()

    def publish() -> None:
        seq = 0
        while not stop.is_set():
            srv.publish(_synthetic_frame(seq))
            seq += 1
            time.sleep(0.005)

    th = threading.Thread(target=publish, daemon=True)
    th.start()
    try:
        def read(n: int, c: FrameClient) -> list[int]:
            seqs = []
            for _ in range(n):
                hdr, img = c.recv_frame()
                assert img.shape == (48, 64) and int(img[0, 0]) == hdr.seq % 256
                assert hdr.timestamp_us == 1_000_000 + hdr.seq * 50_000
                seqs.append(hdr.seq)
            assert seqs == sorted(seqs) and len(set(seqs)) == n
            return seqs

        a = FrameClient(srv.port, timeout_s=5).connect(retry_for_s=5)
        last = read(5, a)[-1]
        _rst_close(a.sock)  # crash-like disconnect
        a.sock = None
        b = FrameClient(srv.port, timeout_s=5).connect(retry_for_s=5)
        assert read(5, b)[0] > last
        # a new client replaces the current one; the old one sees the stream end
        c = FrameClient(srv.port, timeout_s=5).connect(retry_for_s=5)
        read(3, c)
        with pytest.raises((ConnectionError, OSError)):
            for _ in range(1000):  # drain what was buffered before the replacement
                b.recv_frame()
        b.close()
        c.close()
        time.sleep(0.1)
        assert th.is_alive()
        assert srv.stats["clients"] == 3
    finally:
        stop.set()
        th.join(timeout=2)
        srv.close()


# --------------------------------------------------------------------------- live: UDP poses in, TCP frames out
def _pose_sender(port: int, stop: threading.Event, t0_s: float, x0_m: float, sent: list[dict]) -> None:
    """Send truth-like datagrams at 50 Hz (wall clock = autopilot time), with a few bad ones."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    k = 0
    t_wall0 = time.monotonic()
    try:
        while not stop.is_set() and time.monotonic() - t_wall0 < 30.0:
            t = t0_s + 0.02 * k
            rec = {"t_s": round(t, 4), "flavour": "px4", "x_e_m": x0_m + 8.0 * (t - t0_s), "y_n_m": 20.0,
                   "z_u_m": 50.0, "roll_rad": 0.02, "pitch_rad": -0.05, "yaw_rad": 1.2, "mode": "OFFBOARD",
                   "armed": True}
            sock.sendto(json.dumps(rec).encode(), ("127.0.0.1", port))
            sent.append(rec)
            if k == 10:
                bad = dict(rec)
                del bad["z_u_m"]
                sock.sendto(json.dumps(bad).encode(), ("127.0.0.1", port))
                sock.sendto(b"{not json", ("127.0.0.1", port))
                sock.sendto(json.dumps({**rec, "yaw_rad": "north"}).encode(), ("127.0.0.1", port))
            k += 1
            time.sleep(max(0.0, t_wall0 + 0.02 * k - time.monotonic()))
    finally:
        sock.close()


def test_live_udp_poses_to_tcp_stream(renderer: Callable[..., RendererProcess], tmp_path: Path) -> None:
    truth_path = tmp_path / "truth.jsonl"
    rp = renderer("--pose-udp-port", "0", "--tcp-port", "0", "--rate-hz", "20", "--seed", "1",
                  "--truth-out", str(truth_path), "--duration-s", str(SAFETY_S))
    ev = rp.event("listening", 30.0)
    stop = threading.Event()
    sent: list[dict] = []
    t0, x0 = 100.0, 10.0
    th = threading.Thread(target=_pose_sender, args=(ev["udp_port"], stop, t0, x0, sent), daemon=True)
    th.start()
    frames: list[tuple[FrameHeader, np.ndarray]] = []
    try:
        a = FrameClient(ev["tcp_port"], timeout_s=15).connect(retry_for_s=10)
        for _ in range(12):
            frames.append(a.recv_frame())
        _rst_close(a.sock)  # the daemon crashes ...
        a.sock = None
        time.sleep(0.3)
        assert rp.proc.poll() is None, rp.log()  # ... the renderer does not
        with FrameClient(ev["tcp_port"], timeout_s=15).connect(retry_for_s=10) as b:  # and the daemon comes back
            for _ in range(5):
                frames.append(b.recv_frame())
    finally:
        stop.set()
        th.join(timeout=5)
    assert rp.stop() == 0, rp.log()
    ts = [h.timestamp_us for h, _ in frames]
    seqs = [h.seq for h, _ in frames]
    assert all(b > a for a, b in zip(ts, ts[1:])), ts
    assert all(b > a for a, b in zip(seqs, seqs[1:])), seqs
    assert all(t % 50_000 == 0 for t in ts), ts  # frames on the 20 Hz grid of the autopilot time base
    assert t0 * 1e6 <= ts[0] and ts[-1] <= sent[-1]["t_s"] * 1e6 + 1
    for h, img in frames:
        assert (h.width, h.height, h.pixel_format, h.channels) == (640, 480, PIXEL_GRAY8, 1)
        assert (h.fx, h.fy, h.cx, h.cy, h.k1, h.k2) == (pytest.approx(320.0), pytest.approx(320.0), 319.5, 239.5, 0.0, 0.0)
        assert img.shape == (480, 640) and img.std() > 5
    # truth: keyed by seq, pose interpolated to the frame time
    truth = {r["seq"]: r for r in map(json.loads, truth_path.read_text().splitlines())}
    for h, _ in frames:
        r = truth[h.seq]
        assert r["t_us"] == h.timestamp_us
        assert r["x_e_m"] == pytest.approx(x0 + 8.0 * (h.timestamp_us * 1e-6 - t0), abs=2e-3)
        assert (r["y_n_m"], r["z_u_m"], r["yaw_rad"]) == (20.0, 50.0, 1.2)
    assert list(truth) == sorted(truth) and list(truth) == list(range(len(truth)))
    log = rp.log()
    assert "missing key(s) z_u_m" in log and "not valid JSON" in log and "yaw_rad is not a finite number" in log


# --------------------------------------------------------------------------- offline
def _write_trajectory(path: Path) -> list[Pose]:
    poses = [Pose(5.0 + 0.4 * k, -30.0 + 4.0 * k, 12.0, 45.0 + k, 0.05, -0.02 * k, 0.3 + 0.1 * k) for k in range(3)]
    lines = ["# a comment", ""]
    lines += [json.dumps({**p.to_dict(), "extra": "ignored"}) for p in poses[:2]]
    lines += ['{"t_s": 5.5, "x_e_m": 1.0}', "not json"]
    lines += [json.dumps(poses[2].to_dict())]
    path.write_text("\n".join(lines) + "\n")
    return poses


def test_offline_trajectory_to_directory(renderer: Callable[..., RendererProcess], tmp_path: Path) -> None:
    traj = tmp_path / "traj.jsonl"
    poses = _write_trajectory(traj)
    outs = []
    for run in range(2):  # twice: identical output (determinism end to end)
        out, truth = tmp_path / f"out{run}", tmp_path / f"truth{run}.jsonl"
        rp = renderer("--trajectory", str(traj), "--out", str(out), "--truth-out", str(truth), "--rate-hz", "10",
                      "--seed", "2")
        assert rp.wait(60.0) == 0, rp.log()
        done = rp.event("done", 5.0)
        assert done["frames"] == 9  # t = 5.0, 5.1, ..., 5.8
        outs.append((out, truth, rp.log()))
    out, truth, log = outs[0]
    assert "missing key(s)" in log and "skipped pose line" in log
    rows = list(csv.DictReader((out / "timestamps.csv").open()))
    assert [int(r["seq"]) for r in rows] == list(range(9))
    assert [int(r["t_us"]) for r in rows] == [5_000_000 + 100_000 * k for k in range(9)]
    cam = json.loads((out / "camera.json").read_text())
    assert cam["intrinsics"]["fx_px"] == pytest.approx(320.0) and cam["format"] == "GRAY8"
    tr = [json.loads(x) for x in truth.read_text().splitlines()]
    assert [r["seq"] for r in tr] == list(range(9))
    for r in tr:  # linear interpolation between the two poses around t
        t = r["t_us"] * 1e-6
        k = min(int((t - 5.0) / 0.4), 1)
        a = (t - poses[k].t_s) / 0.4
        assert r["x_e_m"] == pytest.approx(poses[k].x_e_m + a * 4.0, abs=1e-6)
        assert r["z_u_m"] == pytest.approx(poses[k].z_u_m + a * 1.0, abs=1e-6)
        assert r["center_region"] in {"meadow", "road", "paved", "building", "field", "tree", "grass", "water", "soil"}
    for r in rows:
        a = cv2.imread(str(out / r["file"]), cv2.IMREAD_UNCHANGED)
        b = cv2.imread(str(outs[1][0] / r["file"]), cv2.IMREAD_UNCHANGED)
        assert a.shape == (480, 640) and a.dtype == np.uint8 and a.std() > 3
        assert np.array_equal(a, b)
    assert outs[0][1].read_text() == outs[1][1].read_text()


def test_leg_generator() -> None:
    s = generate_leg("straight", 500.0, 50.0, 8.0, 10.0, -20.0, heading_deg=90.0, t0_s=10.0, wobble=False)
    assert s.t_start_s == 10.0 and s.t_end_s == pytest.approx(10.0 + 500.0 / 8.0)
    end = s.pose_at(s.t_end_s)
    assert (end.x_e_m, end.y_n_m, end.z_u_m) == (pytest.approx(510.0), pytest.approx(-20.0), 50.0)
    assert end.yaw_rad == pytest.approx(math.pi / 2) and end.pitch_rad == pytest.approx(-math.radians(8))
    c = generate_leg("curve", 300.0, 40.0, 10.0, 0.0, 0.0, heading_deg=0.0, turn_deg=90.0, wobble=False)
    r_m = 300.0 / (math.pi / 2)
    for t in np.linspace(c.t_start_s, c.t_end_s, 7):
        p = c.pose_at(t)
        assert math.hypot(p.x_e_m - r_m, p.y_n_m) == pytest.approx(r_m, rel=1e-3)  # right turn around (R, 0)
        assert p.roll_rad == pytest.approx(math.atan(100.0 / (9.80665 * r_m)))  # banked right
    assert c.pose_at(c.t_end_s).yaw_rad == pytest.approx(math.pi / 2, abs=1e-6)
    w = generate_leg("straight", 100.0, 50.0, 5.0, seed=3)
    p = [w.pose_at(t) for t in np.arange(w.t_start_s, w.t_end_s, 0.1)]
    assert max(abs(q.roll_rad) for q in p) > math.radians(0.5)  # wobble on
    assert all(abs(q.z_u_m - 50.0) <= 0.31 for q in p)


def test_cli_leg_over_grass_to_directory(renderer: Callable[..., RendererProcess], tmp_path: Path) -> None:
    out, truth, traj = tmp_path / "leg", tmp_path / "leg_truth.jsonl", tmp_path / "leg.jsonl"
    rp = renderer("--leg", "curve", "--length-m", "40", "--turn-deg", "60", "--height-m", "50", "--speed-m-s", "10",
                  "--start-over", "grass", "--rate-hz", "10", "--out", str(out), "--truth-out", str(truth),
                  "--write-trajectory", str(traj), "--color")
    assert rp.wait(60.0) == 0, rp.log()
    rows = list(csv.DictReader((out / "timestamps.csv").open()))
    assert len(rows) == 41  # 4 s at 10 Hz, both ends included
    img = cv2.imread(str(out / rows[0]["file"]), cv2.IMREAD_UNCHANGED)
    assert img.shape == (480, 640, 3)
    tr = [json.loads(x) for x in truth.read_text().splitlines()]
    assert sum(r["center_region"] == "grass" for r in tr) == len(tr)
    assert len(traj.read_text().splitlines()) == 201  # 50 Hz samples of the leg
