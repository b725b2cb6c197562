"""Integration tests: ``sitl/fake_autopilot.py`` as a subprocess on a free UDP port, driven with
pymavlink the way a companion computer would. Real time; every wait is bounded."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable, Optional

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from fake_autopilot.flavours import px4_custom_mode

from conftest import SITL, Client, vel_setpoint

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
SET_INTERVAL = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
DO_SET_MODE = mavlink.MAV_CMD_DO_SET_MODE
PX4_LOITER = px4_custom_mode(4, 3)
PX4_OFFBOARD = px4_custom_mode(6)


def is_type(kind: str) -> Callable[[Any], bool]:
    return lambda m: m.get_type() == kind


def heartbeat_mode(custom_mode: int) -> Callable[[Any], bool]:
    return lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == custom_mode


def text_is(text: str) -> Callable[[Any], bool]:
    return lambda m: m.get_type() == "STATUSTEXT" and m.text == text


def stream_while(client: Client, seconds: float, period_s: float, make: Callable[[], list[Any]],
                 until: Optional[Callable[[Any], bool]] = None) -> Optional[Any]:
    """Send ``make()`` every ``period_s`` for ``seconds`` while receiving; returns the first message
    matching ``until`` (stopping early), else None."""
    deadline = time.monotonic() + seconds
    next_send = time.monotonic()
    while time.monotonic() < deadline:
        if time.monotonic() >= next_send:
            for m in make():
                client.send(m)
            next_send += period_s
        for m in client.pump(min(0.02, max(0.0, deadline - time.monotonic()))):
            if until is not None and until(m):
                return m
    return None


class TruthListener:
    """Receives the fake's ``--truth-udp`` datagrams."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.latest: Optional[dict] = None
        self.count = 0

    def drain(self) -> Optional[dict]:
        while True:
            try:
                data = self.sock.recv(65536)
            except BlockingIOError:
                return self.latest
            self.latest = json.loads(data)
            self.count += 1

    def close(self) -> None:
        self.sock.close()


def test_px4_heartbeat_default_streams_truth_and_clean_sigterm(fake, tmp_path: Path) -> None:
    truth = TruthListener()
    log_path = tmp_path / "truth.jsonl"
    try:
        proc, client = fake("px4", None, ["--truth-log", str(log_path), "--truth-udp", f"127.0.0.1:{truth.port}"])
        hb = client.wait_for(is_type("HEARTBEAT"), 3.0, "HEARTBEAT")
        assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4 and hb.type == mavlink.MAV_TYPE_QUADROTOR
        assert hb.custom_mode == PX4_LOITER and hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
        truth.drain()
        n0 = truth.count
        got = client.pump(1.0)
        truth.drain()
        kinds = {m.get_type() for m in got}
        assert {"ATTITUDE", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "GPS_RAW_INT", "SYS_STATUS",
                "EXTENDED_SYS_STATE"} <= kinds
        assert sum(1 for m in got if m.get_type() == "ATTITUDE") > 50
        assert truth.count - n0 >= 30  # >= 30 Hz truth datagrams
        assert truth.latest is not None and truth.latest["mode"] in ("AUTO.LOITER", "AUTO.TAKEOFF")
        ack = client.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 242)
        assert ack == ACCEPTED
        client.wait_for(is_type("HOME_POSITION"), 2.0, "HOME_POSITION")
        # The built-in scenario arms at 2 s and takes off.
        client.wait_for(lambda m: m.get_type() == "HEARTBEAT" and m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED,
                        5.0, "armed HEARTBEAT")
        assert proc.stop() == 0
        lines = [json.loads(x) for x in log_path.read_text(encoding="utf-8").splitlines()]
        assert len(lines) >= 10 * lines[-1]["t_s"] * 0.9  # >= 10 Hz
        for key in ("t_s", "x_e_m", "y_n_m", "z_u_m", "lat_deg", "lon_deg", "alt_m", "vel_e_m_s", "roll_rad",
                    "pitch_rad", "yaw_rad", "mode", "armed", "gps", "vision_in_use"):
            assert key in lines[-1]
        assert "fake autopilot stopped (rc=0)" in proc.output()
    finally:
        truth.close()


def test_ardupilot_streams_nothing_until_asked_and_follows_mode_changes(fake) -> None:
    scenario = {"events": [{"t_s": 4.0, "event": "pilot_mode_change", "mode": "LOITER"}]}
    _, client = fake("ardupilot", scenario)
    got = client.pump(1.5)
    assert {m.get_type() for m in got} - {"STATUSTEXT"} == {"HEARTBEAT"}
    hb = [m for m in got if m.get_type() == "HEARTBEAT"][-1]
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.custom_mode == 0  # STABILIZE

    assert client.command(SET_INTERVAL, 33, 100_000) == ACCEPTED
    got = client.pump(1.0)
    assert 7 <= sum(1 for m in got if m.get_type() == "GLOBAL_POSITION_INT") <= 12
    assert client.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 242) == ACCEPTED
    client.wait_for(is_type("HOME_POSITION"), 2.0, "HOME_POSITION")
    assert client.command(SET_INTERVAL, 33, -1) == ACCEPTED

    assert client.command(DO_SET_MODE, 1, 4) == ACCEPTED  # GUIDED
    client.wait_for(heartbeat_mode(4), 2.5, "HEARTBEAT in GUIDED")
    client.wait_for(heartbeat_mode(5), 5.0, "HEARTBEAT in LOITER after the pilot's switch")
    assert client.command(DO_SET_MODE, 1, 99) == mavlink.MAV_RESULT_FAILED
    assert client.command(mavlink.MAV_CMD_DO_FENCE_ENABLE, 1) == mavlink.MAV_RESULT_UNSUPPORTED


def test_px4_offboard_refused_without_stream_accepted_with_one_left_when_it_stops(fake) -> None:
    scenario = {"takeoff_alt_m": 3.0, "auto": {"arm_at_s": 0.5, "takeoff": True, "mission": False}}
    _, client = fake("px4", scenario)
    client.wait_for(lambda m: m.get_type() == "EXTENDED_SYS_STATE" and m.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR,
                    15.0, "airborne")
    client.wait_for(heartbeat_mode(PX4_LOITER), 5.0, "Hold after takeoff")

    assert client.command(DO_SET_MODE, 1, 6, 0) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    client.wait_for(text_is("Switching to Offboard is currently not available"), 2.0, "refusal text")

    setpoint = lambda: [vel_setpoint(ve=0.5)]  # noqa: E731
    stream_while(client, 1.5, 0.1, setpoint)
    for m in setpoint():
        client.send(m)
    assert client.command(DO_SET_MODE, 1, 6, 0) == ACCEPTED
    hb = stream_while(client, 2.5, 0.1, setpoint, until=heartbeat_mode(PX4_OFFBOARD))
    assert hb is not None, "HEARTBEAT never showed OFFBOARD"

    t_stop = time.monotonic()
    client.wait_for(heartbeat_mode(PX4_LOITER), 4.0, "Hold after the stream stopped")
    assert 0.8 < time.monotonic() - t_stop < 3.5
    assert any(m.get_type() == "STATUSTEXT" and m.text == "Failsafe enabled: no offboard" for _, m in client.log)


def test_ardupilot_gps_cut_ekf_failsafe_then_land(fake) -> None:
    scenario = {
        "takeoff_alt_m": 5.0,
        "auto": {"arm_at_s": 0.5, "takeoff": True, "mission": False},
        "ardupilot": {"ekf_failsafe_delay_s": 3.0},
        "events": [{"t_s": 3.5, "event": "gps_fail", "kind": "fix_drop"}],
    }
    _, client = fake("ardupilot", scenario)
    assert client.command(SET_INTERVAL, 24, 100_000) == ACCEPTED
    client.wait_for(lambda m: m.get_type() == "GPS_RAW_INT" and m.fix_type == 6, 2.0, "RTK-fixed GPS (as SITL)")
    client.wait_for(lambda m: m.get_type() == "GPS_RAW_INT" and m.fix_type == 1, 8.0, "fix_type 1 after the cut")
    t_cut = time.monotonic()
    client.wait_for(text_is("EKF variance"), 6.0, "EKF variance")
    dt = time.monotonic() - t_cut
    assert 2.3 < dt < 4.0, dt
    client.wait_for(text_is("EKF Failsafe: changed to LAND Mode"), 1.0, "EKF failsafe text")
    client.wait_for(heartbeat_mode(9), 2.5, "HEARTBEAT in LAND")


def test_ardupilot_external_nav_keeps_guided_after_gps_cut(fake) -> None:
    truth = TruthListener()
    try:
        scenario = {
            "takeoff_alt_m": 5.0,
            "auto": {"arm_at_s": 0.5, "takeoff": True, "mission": False},
            "ardupilot": {"ekf_failsafe_delay_s": 3.0},
            "events": [{"t_s": 3.5, "event": "gps_fail", "kind": "fix_drop"}],
        }
        _, client = fake("ardupilot", scenario, ["--truth-udp", f"127.0.0.1:{truth.port}"])
        assert client.command(SET_INTERVAL, 24, 100_000) == ACCEPTED

        def vision() -> list[Any]:
            t = truth.drain()
            if t is None:
                return []
            return [mavlink.MAVLink_vision_position_estimate_message(
                int(t["t_s"] * 1e6), t["y_n_m"], t["x_e_m"], -t["z_u_m"], t["roll_rad"], t["pitch_rad"], t["yaw_rad"])]

        fixed: list[bool] = []

        def lost_after_a_fix(m: Any) -> bool:  # before its first fix (0.8 s) the fake has none either
            if m.get_type() == "GPS_RAW_INT":
                if m.fix_type >= 3:
                    fixed.append(True)
                return bool(fixed) and m.fix_type == 1
            return False

        cut = stream_while(client, 9.0, 0.1, vision, until=lost_after_a_fix)
        assert cut is not None, "no GPS cut seen"
        assert client.command(42007, 2) == ACCEPTED  # MAV_CMD_SET_EKF_SOURCE_SET 2, right after the cut
        start = truth.drain()
        assert start is not None and start["mode"] == "GUIDED"

        def companion() -> list[Any]:
            return vision() + [vel_setpoint(ve=1.5)]

        stream_while(client, 4.5, 0.1, companion)  # past the 3 s failsafe delay
        end = truth.drain()
        texts = [m.text for _, m in client.log if m.get_type() == "STATUSTEXT"]
        # As on the real SITL: no "using external nav data" on a source change while aiding,
        # the lane-switch pair instead.
        assert "EKF3 IMU0 is using external nav data" not in texts
        assert "EKF3 lane switch 1" in texts and "EKF primary changed:1" in texts
        assert "EKF variance" not in texts
        assert end["mode"] == "GUIDED" and end["vision_in_use"] and end["gps"] == "fix_drop"
        assert end["x_e_m"] - start["x_e_m"] > 3.5  # velocity targets followed east
        assert abs(end["z_u_m"] - start["z_u_m"]) < 1.0  # height held
        hb = client.wait_for(is_type("HEARTBEAT"), 1.5, "HEARTBEAT")
        assert hb.custom_mode == 4
    finally:
        truth.close()


def test_gps_fail_kinds_visible_in_gps_raw_int(fake) -> None:
    scenario = {"events": [
        {"t_s": 0.8, "event": "gps_fail", "kind": "fix_drop"},
        {"t_s": 1.6, "event": "gps_restore"},
        {"t_s": 2.0, "event": "gps_fail", "kind": "jam", "h_acc_growth_m_s": 30.0, "sat_loss_per_s": 4.0},
        {"t_s": 3.6, "event": "gps_restore"},
        {"t_s": 4.0, "event": "gps_fail", "kind": "spoof", "offset_n_m": 100.0},
        {"t_s": 4.8, "event": "gps_fail", "kind": "stop"},
        {"t_s": 5.6, "event": "gps_restore"},
    ]}
    _, client = fake("px4", scenario)  # PX4 streams GPS_RAW_INT at 5 Hz unasked
    deadline = time.monotonic() + 10.0
    gps: list[Any] = []
    while time.monotonic() < deadline and not (gps and gps[-1].time_usec > 6.3e6):
        gps += [m for m in client.pump(0.1) if m.get_type() == "GPS_RAW_INT"]

    def during(a: float, b: float) -> list[Any]:
        """GPS_RAW_INT sampled well inside (a, b) (fake time, from time_usec)."""
        return [m for m in gps if (a + 0.05) * 1e6 < m.time_usec < (b - 0.05) * 1e6]

    assert during(0.0, 0.8) and all(m.fix_type == 3 for m in during(0.0, 0.8))
    assert during(0.8, 1.6) and all(m.fix_type == 1 for m in during(0.8, 1.6))
    jam = during(2.0, 3.6)
    assert jam[0].fix_type >= 2 and jam[-1].fix_type == 1
    ephs = [m.eph for m in jam if m.fix_type >= 2]
    assert len(ephs) >= 2 and ephs == sorted(ephs) and ephs[-1] > ephs[0]
    assert jam[0].satellites_visible > jam[-1].satellites_visible
    before, spoof = during(3.6, 4.0), during(4.0, 4.8)
    assert spoof and all(m.fix_type == 3 for m in spoof)
    assert (spoof[-1].lat - before[-1].lat) / 1e7 * 111_000 == pytest.approx(100.0, abs=5.0)
    assert during(4.8, 5.6) == []  # receiver silent
    assert during(5.6, 6.3)


def test_bad_scenario_exits_2_naming_the_field(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"events": [{"t_s": 1, "event": "gps_fail", "kind": "sunspots"}]}), encoding="utf-8")
    res = subprocess.run(
        [sys.executable, str(SITL / "fake_autopilot.py"), "--flavour", "px4", "--scenario", str(bad),
         "--mavlink", "udpout:127.0.0.1:9"],
        capture_output=True, text=True, timeout=20,
    )
    assert res.returncode == 2
    assert "events[0].kind" in res.stderr


def test_duration_and_sigint(fake) -> None:
    proc, client = fake("ardupilot", None, ["--duration-s", "1.5"])
    assert proc.proc.wait(10) == 0
    proc2, _ = fake("px4", None)
    proc2.proc.send_signal(signal.SIGINT)
    assert proc2.proc.wait(10) == 0


def test_udpin_waits_for_the_companion(tmp_path: Path) -> None:
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    logf = open(tmp_path / "udpin.log", "w", encoding="utf-8")
    proc = subprocess.Popen(
        [sys.executable, str(SITL / "fake_autopilot.py"), "--flavour", "ardupilot", "--mavlink",
         f"udpin:127.0.0.1:{port}", "--duration-s", "15"],
        stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190,
                                      dialect="ardupilotmega")
    try:
        deadline = time.monotonic() + 8.0
        hb = None
        while hb is None and time.monotonic() < deadline:
            conn.mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.3)
        assert hb is not None and hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    finally:
        conn.close()
        proc.send_signal(signal.SIGTERM)
        try:
            assert proc.wait(5) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(5)
            logf.close()


def test_a_ground_station_link_is_routed_both_ways(fake) -> None:
    """``--gcs-mavlink``: the companion's HEARTBEAT reaches the ground station with its own ids
    (as the real ArduCopter and PX4 forward it), the ground station's reaches the companion,
    and each gets the autopilot's HEARTBEAT; a command from the ground station is answered on
    its link only."""
    from pymavlink import mavutil

    gcs = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190,
                                     dialect="ardupilotmega")
    try:
        port = gcs.port.getsockname()[1]
        _, client = fake("ardupilot", None, ["--gcs-mavlink", f"udpout:127.0.0.1:{port}"])
        # The companion's ids on its link (the fixture's client is 255/190 as well).
        client.conn.mav.srcSystem, client.conn.mav.srcComponent = 1, 191
        heard: list[Any] = []
        deadline = time.monotonic() + 4.0
        next_hb = 0.0
        while time.monotonic() < deadline:
            if time.monotonic() >= next_hb:
                client.heartbeat()
                # (udpin: to every address heard from; before the fake's first message, nowhere)
                gcs.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4)
                next_hb = time.monotonic() + 0.5
            m = gcs.recv_match(blocking=True, timeout=0.05)
            if m is not None:
                heard.append(m)
            client.pump(0.01)
        ids = {(m.get_type(), m.get_srcSystem(), m.get_srcComponent()) for m in heard}
        assert ("HEARTBEAT", 1, 191) in ids and ("HEARTBEAT", 1, 1) in ids, ids
        got = {(m.get_type(), m.get_srcSystem(), m.get_srcComponent()) for _, m in client.log}
        assert ("HEARTBEAT", 255, 190) in got and ("HEARTBEAT", 1, 1) in got, got
        n = len(client.log)
        gcs.mav.command_long_send(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
        ack = None
        end = time.monotonic() + 3.0
        while ack is None and time.monotonic() < end:
            m = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.1)
            if m is not None and m.command == mavlink.MAV_CMD_REQUEST_MESSAGE:
                ack = m
        assert ack is not None and ack.result == ACCEPTED
        client.pump(0.3)
        assert not [m for _, m in client.log[n:] if m.get_type() == "COMMAND_ACK"]
    finally:
        gcs.close()
