"""`homeward run` (monitor mode) against the fake autopilot, both flavours, on free ports.

Measures GPS-loss detection latency from the scenario's cut, checks that the daemon asks
ArduPilot for its streams (ArduPilot sends nothing unasked), and that it would request
control only while armed and airborne. The daemon never commands the vehicle yet.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
BIN = Path(os.environ.get("HOMEWARD_BIN", REPO / "target" / "debug" / "homeward"))
CUT_S = 6.0

pytestmark = pytest.mark.skipif(not BIN.exists(), reason=f"{BIN} not built (scripts/test.sh builds it)")


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_pair(tmp_path: Path, flavour: str, arm: bool, duration_s: float = 10.0) -> tuple[list[dict], float]:
    """Starts the daemon, then the fake with a GPS fix drop at CUT_S; returns the daemon's
    events and the fake's spawn time (wall clock)."""
    port = free_udp_port()
    scenario = {
        "description": "short hover, GPS fix drop",
        "takeoff_alt_m": 10,
        "events": [{"t_s": CUT_S, "event": "gps_fail", "kind": "fix_drop"}],
    }
    if arm:
        scenario["auto"] = {"arm_at_s": 0.5, "takeoff": True, "mission": False}
    scn = tmp_path / "scenario.json"
    scn.write_text(json.dumps(scenario))
    daemon = subprocess.Popen(
        [str(BIN), "run", "--config", str(REPO / "config" / "homeward.toml"), "--connection", f"udpin:127.0.0.1:{port}"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    fake = None
    try:
        time.sleep(0.3)
        spawn_wall = time.time()
        fake = subprocess.Popen(
            [sys.executable, str(REPO / "sitl" / "fake_autopilot.py"), "--flavour", flavour,
             "--mavlink", f"udpout:127.0.0.1:{port}", "--scenario", str(scn), "--duration-s", str(duration_s)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        fake.wait(timeout=duration_s + 10)
    finally:
        if fake and fake.poll() is None:
            fake.kill()
        daemon.terminate()
        try:
            out, _ = daemon.communicate(timeout=5)
        except subprocess.TimeoutExpired:
            daemon.kill()
            out, _ = daemon.communicate()
    events = [json.loads(line) for line in out.splitlines() if line.strip()]
    assert events and events[-1]["event"] == "stopped", "daemon did not stop cleanly on SIGTERM"
    return events, spawn_wall


def first(events: list[dict], **match) -> dict | None:
    return next((e for e in events if all(e.get(k) == v for k, v in match.items())), None)


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_gps_loss_is_detected_within_a_second_of_the_debounce(tmp_path: Path, flavour: str) -> None:
    events, spawn_wall = run_pair(tmp_path, flavour, arm=True)
    assert first(events, event="autopilot", flavour={"px4": "Px4", "ardupilot": "ArduPilot"}[flavour])
    if flavour == "ardupilot":
        assert first(events, event="streams_requested"), "ArduPilot streams nothing unless asked"
    lost = first(events, event="gps", health="lost")
    assert lost, [e["event"] for e in events]
    # The fake's clock starts when its process does (Python start-up takes 0.1-0.5 s), so the
    # cut is at spawn + CUT_S + start-up. Debounce is 0.5 s; the target is detection within
    # 1 s after it.
    latency_s = lost["wall_s"] - (spawn_wall + CUT_S)
    assert 0.5 <= latency_s <= 0.5 + 1.0 + 0.6, f"detection {latency_s:.2f} s after the cut"
    request = first(events, event="command", command="RequestControl")
    assert request and request["executed"] is False
    assert request["t_s"] >= lost["t_s"]


def test_no_takeover_request_on_the_ground(tmp_path: Path) -> None:
    events, _ = run_pair(tmp_path, "px4", arm=False, duration_s=8.0)
    assert first(events, event="gps", health="lost"), "the loss is still detected"
    assert not first(events, event="command", command="RequestControl")
