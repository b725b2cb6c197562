"""`homeward run` against the fake autopilot, both flavours, in real time on free ports.

Every check is on the fake's ground truth where it can be (the truth log), not on what the
daemon believes. Scenarios are kept short (30-60 s each). The harness is
`sitl/homing_run.py`, shared with the demo and `scripts/bench-daemon`.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "sitl"))

import homing_run  # noqa: E402
from homing_run import Flight, arrived, fly, free_tcp_port, landed, short_scenario  # noqa: E402

BIN = homing_run.default_binary()
pytestmark = pytest.mark.skipif(not BIN.exists(), reason=f"{BIN} not built (scripts/test.sh builds it)")

CUT_S = 24.0


def modes_after(r: homing_run.Result, t_s: float) -> list[str]:
    out: list[str] = []
    for rec in r.truth:
        if rec["t_s"] >= t_s and (not out or out[-1] != rec["mode"]):
            out.append(rec["mode"])
    return out


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_takeover_and_homing_to_within_3_m(flavour: str) -> None:
    # A ground station on the autopilot's other link: its HEARTBEAT is routed to the daemon's
    # link and the daemon's to it, as the real autopilots route them.
    scn = short_scenario(CUT_S)
    if flavour == "ardupilot":
        # ArduPilot sends lat = lon = 0 until its first fix (checked below). The fake's default
        # first fix at 0.8 s left that window to the race of the two processes' start-up (once
        # in a loaded run the daemon heard none of them): 3 s here, the cut as much later so
        # that the flight is the same.
        scn["ardupilot"] = {"first_fix_s": 3.0}
        scn["events"][0]["t_s"] += 2.2
    r = fly(Flight(flavour, scn, duration_s=77.0, stop_when=arrived, linger_s=4.0, gcs=True))
    assert r.first(event="started"), r.events
    assert r.first(event="homing_started"), [e["event"] for e in r.events]
    takeover = r.takeover_s()
    assert takeover is not None and takeover <= 1.0, f"control {takeover} s after the debounce"
    # The fake's GPS reports at 5 Hz and its clock starts with its process: the daemon
    # cannot have taken control before the GPS was bad for the debounce time.
    assert takeover >= -0.05, takeover
    assert r.first(event="arrived"), [e["event"] for e in r.events]
    err = r.home_error_m()
    assert err is not None and err <= 3.0, f"{err} m from home"
    flown = r.flown_m()
    assert flown is not None
    # The L is 60 + 60 m: retracing would fly about 120 m; the straight line is about 85 m.
    assert flown[0] < 1.35 * flown[1], flown
    # TIMESYNC both ways: the fake answers the daemon's requests (a round trip on localhost).
    sync = [e["timesync"] for e in r.events if e["event"] == "loop_timing"]
    assert sync and sync[-1]["answered"] > 0 and sync[-1]["rtt_ms"] < 200, sync[-1:]
    # The ground station heard the daemon (component 191) through the autopilot, and the
    # daemon, hearing the ground station's HEARTBEAT (system 255), was not put off by it.
    assert r.gcs_heard.get("HEARTBEAT 1/191", 0) >= 10 and r.gcs_heard.get("HEARTBEAT 1/1", 0) >= 10, r.gcs_heard
    assert "routing HEARTBEAT from 255/190 to the companion link" in r.routed, r.routed
    home = r.first(event="map")
    assert home and home["home"][:2] == pytest.approx([47.397742, 8.545594], abs=1e-6), home
    if flavour == "ardupilot":
        ack = r.first(event="ack", command="SET_EKF_SOURCE_SET")
        assert ack and ack["result"] == "MAV_RESULT_ACCEPTED"
        # As the real ArduCopter: the lane-switch texts after the switch (logged, nothing
        # else), no "using external nav data" (a source change while aiding prints none).
        assert r.first(event="autopilot_text", text="EKF3 lane switch 1", severity="MAV_SEVERITY_CRITICAL")
        assert not r.first(event="autopilot_text", text="EKF3 IMU0 is using external nav data")
        # Before its first fix ArduPilot sends lat = lon = 0: refused, never a position.
        zero = [e for e in r.all(event="rejected") if e["reason"].startswith("GLOBAL_POSITION_INT")]
        assert zero and "unset" in zero[0]["reason"], r.all(event="rejected")
        # The start-up parameter check read what the fake has, and found it right.
        assert r.first(event="param", name="VISO_TYPE", ok=True)
        assert r.first(event="param", name="EK3_SRC2_POSXY", ok=True)
        # The vision feed kept the EKF failsafe away (the fake says "EKF variance" and
        # "EKF Failsafe: changed to LAND Mode" when it acts, as the real ArduCopter does).
        ekf_fs = [e["text"] for e in r.all(event="autopilot_text")
                  if e["text"].startswith("EKF Failsafe") or e["text"] == "EKF variance"]
        assert not ekf_fs, ekf_fs


def test_pilot_override_yields_at_once_and_for_the_rest_of_the_flight() -> None:
    override_s = CUT_S + 4.0
    scn = short_scenario(CUT_S, [{"t_s": override_s, "event": "pilot_mode_change", "mode": "ALTCTL"}])
    r = fly(Flight("px4", scn, duration_s=override_s + 8.0))
    assert r.first(event="homing_started")
    yielded = r.first(event="phase", phase="yielded")
    assert yielded, [e.get("phase") for e in r.all(event="phase")]
    # After the pilot's switch the vehicle never goes back to OFFBOARD.
    assert "OFFBOARD" not in modes_after(r, override_s + 0.01), modes_after(r, CUT_S)
    assert r.all(event="command", command="RequestControl").__len__() == 1


def test_offboard_loss_is_not_fought() -> None:
    """The link drops for 2 s during homing: PX4 leaves OFFBOARD (no setpoints for
    COM_OF_LOSS_T) and holds. When the link is back the daemon sees another mode, and
    yields: it cannot tell an autopilot failsafe from a pilot, so it does not take over
    again."""
    drop_s = CUT_S + 3.0
    scn = short_scenario(CUT_S, [{"t_s": drop_s, "event": "link_drop", "duration_s": 2.0}])
    r = fly(Flight("px4", scn, duration_s=drop_s + 10.0))
    assert r.first(event="homing_started")
    assert r.first(event="link_lost") or r.first(event="phase", phase="yielded")
    assert r.first(event="phase", phase="yielded"), [e.get("phase") for e in r.all(event="phase")]
    assert "OFFBOARD" not in modes_after(r, drop_s + 2.5), modes_after(r, CUT_S)


def test_link_loss_reconnect_then_takeover() -> None:
    """A 5 s link loss during the mission (longer than link_timeout_s): the daemon reports it,
    reopens the link, gets the streams again and still takes over at the GPS cut."""
    scn = short_scenario(CUT_S, [{"t_s": 14.0, "event": "link_drop", "duration_s": 5.0}])
    r = fly(Flight("ardupilot", scn, duration_s=70.0, stop_when=arrived, linger_s=2.0))
    lost = r.first(event="link_lost")
    assert lost, [e["event"] for e in r.events]
    assert r.first(event="reconnected")
    ups = r.all(event="link_up")
    assert len(ups) >= 2 and ups[-1]["wall_s"] > lost["wall_s"]
    takeover = r.takeover_s()
    assert takeover is not None and takeover <= 1.0
    assert r.first(event="arrived")


@pytest.mark.parametrize("mode,flavour", [("finish", "ardupilot"), ("rtl", "px4")])
def test_gps_recovery_mid_homing(mode: str, flavour: str) -> None:
    back_s = CUT_S + 3.0
    scn = short_scenario(CUT_S, [{"t_s": back_s, "event": "gps_restore"}])
    cfg = {"homing": {"on_gps_recovery": mode}, "gps_loss": {"recovery_s": 2.0}}
    if mode == "finish":
        r = fly(Flight(flavour, scn, config=cfg, duration_s=70.0, stop_when=arrived, linger_s=4.0))
        assert r.first(event="leg", case="gps"), [e.get("case") for e in r.all(event="leg")]
        assert r.first(event="ekf_source_set", set=1), "back to the GPS source set"
        assert r.first(event="arrived")
        err = r.home_error_m()
        assert err is not None and err <= 3.0, err
    else:
        r = fly(Flight(flavour, scn, config=cfg, duration_s=back_s + 10.0))
        assert r.first(event="command", command="HandBack(Rtl)")
        assert "AUTO.RTL" in modes_after(r, back_s), modes_after(r, CUT_S)


def test_daemon_restart_mid_flight_keeps_the_map() -> None:
    """SIGKILL during the mission's second leg, restart: the map comes back from disk and the
    homing after the cut uses it (a map starting away from home would be refused)."""
    r = fly(Flight("px4", short_scenario(CUT_S), duration_s=75.0, stop_when=arrived, linger_s=3.0,
                   restart_daemon_at_s=CUT_S - 6.0))
    killed = next(i for i, e in enumerate(r.events) if e["event"] == "test_daemon_killed")
    after = r.events[killed:]
    loaded = next((e for e in after if e["event"] == "map" and e.get("loaded")), None)
    assert loaded and loaded["loaded"] >= 5, [e for e in after if e["event"] == "map"]
    started = next(e for e in after if e["event"] == "homing_started")
    assert started["keyframes"] > loaded["loaded"]
    assert any(e["event"] == "arrived" for e in after)
    err = r.home_error_m()
    assert err is not None and err <= 3.0, err


def test_restart_after_a_pilot_override_does_not_take_control_again() -> None:
    override_s = CUT_S + 3.0
    scn = short_scenario(CUT_S, [{"t_s": override_s, "event": "pilot_mode_change", "mode": "ALTCTL"}])
    r = fly(Flight("px4", scn, duration_s=override_s + 9.0, restart_daemon_at_s=override_s + 2.5))
    killed = next(i for i, e in enumerate(r.events) if e["event"] == "test_daemon_killed")
    before, after = r.events[:killed], r.events[killed:]
    assert any(e["event"] == "phase" and e.get("phase") == "yielded" for e in before)
    assert any(e["event"] == "phase" and e.get("resumed") for e in after), [e["event"] for e in after]
    assert not any(e["event"] == "command" and e.get("command") == "RequestControl" for e in after)
    assert "OFFBOARD" not in modes_after(r, override_s + 0.01)


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_a_daemon_killed_while_in_control_hands_back_when_it_restarts(flavour: str) -> None:
    """`kill -9` 6 s into homing. The restarted daemon never takes control again that
    flight: if the autopilot is still in the daemon's control mode with nobody flying it, it
    hands back at once (LAND, ArduPilot back on source set 1 before: set 2 with no vision
    data runs off); if the autopilot's own failsafe has taken over meanwhile (PX4 leaves
    OFFBOARD 0.5 s after the setpoints stop), it sends nothing and keeps out."""
    # PX4's way down is two failsafes: offboard loss (Hold, 0.5 s after the kill), then the
    # position loss once dead reckoning outlives EKF2_NOAID_TOUT (5 s): Land about 6 s after the
    # kill. 13 s after it leaves room for a loaded machine (CI of 2026-12-22: at 7 s the flight
    # ended in Hold).
    r = fly(Flight(flavour, short_scenario(CUT_S), duration_s=CUT_S + 20.0, restart_daemon_at_s=CUT_S + 7.0))
    killed = next(i for i, e in enumerate(r.events) if e["event"] == "test_daemon_killed")
    before, after = r.events[:killed], r.events[killed:]
    assert any(e["event"] == "homing_started" for e in before)
    restarted = [e for e in after if e["event"] == "restarted_in_control"]
    assert restarted, [e["event"] for e in after]
    if flavour == "ardupilot":
        # GUIDED has no setpoint timeout that lands: the restarted daemon must act.
        assert restarted[0]["action"] == "LAND", restarted
    if restarted[0]["action"] == "none":
        assert not any(e["event"] == "command" for e in after), [e for e in after if e["event"] == "command"]
        # Nor estimates (they kept PX4's failsafe Hold hovering: CI load, 2026-12-22).
        assert any(e["event"] == "feed_stopped" for e in after), [e["event"] for e in after]
    assert not any(e["event"] == "command" and e.get("command") == "RequestControl" for e in after)
    assert any(e["event"] == "phase" and e.get("resumed") and e.get("phase") == "handed back" for e in after), \
        [e for e in after if e["event"] == "phase"]
    kill_t = max(t["t_s"] for t in r.truth if t["t_s"] <= CUT_S + 7.5)
    assert any(m in ("AUTO.LAND", "LAND") for m in modes_after(r, kill_t)), modes_after(r, kill_t)
    if flavour == "ardupilot":
        sets = [e["set"] for e in after if e["event"] == "ekf_source_set"]
        assert sets[:1] == [1], sets
        land = [t for t in r.truth if t["mode"] == "LAND"]
        assert land and land[0]["ekf_source_set"] == 1, land[:1]


def test_tcp_link_retries_until_the_autopilot_listens(tmp_path: Path) -> None:
    scn = short_scenario(16.0, takeoff_alt_m=8)
    scn["mission"] = [{"e_m": 0, "n_m": 30}]
    # The fake (it listens) starts 2.3 s after the daemon: the first connections are refused.
    r = fly(Flight("ardupilot", scn, duration_s=40.0, transport="tcp", fake_delay_s=2.0,
                   stop_when=lambda ev: any(e["event"] == "homing_started" for e in ev), linger_s=2.0),
            workdir=tmp_path)
    err = (tmp_path / "daemon.err").read_text()
    assert "retrying in 1 s" in err, err[-2000:]
    assert r.first(event="link_up"), [e["event"] for e in r.events]
    assert r.first(event="streams_requested")
    assert r.first(event="homing_started")
    takeover = r.takeover_s()
    assert takeover is not None and takeover <= 1.0, takeover


def test_no_takeover_on_the_ground_or_with_the_shipped_estimator() -> None:
    # Never armed: the GPS loss is detected but control is never requested.
    scn = {"description": "on the ground", "events": [{"t_s": 3.0, "event": "gps_fail", "kind": "fix_drop"}]}
    r = fly(Flight("px4", scn, duration_s=6.0))
    assert r.first(event="gps", health="lost")
    assert not r.first(event="command", command="RequestControl")
    # The shipped estimator ("vision") with no camera there (nothing listens on the port):
    # the daemon maps and watches but never takes control, and says why.
    no_camera = f"sitl:127.0.0.1:{free_tcp_port()}"
    r = fly(Flight("px4", short_scenario(12.0), duration_s=16.0,
                   config={"estimator": {"source": "vision", "simulation": False},
                           "vision": {"frames": no_camera}}))
    whys = [e["why_not"] for e in r.all(event="position_source", ready=False)]
    assert any("camera not available" in w and "connect" in w for w in whys), whys
    assert not r.first(event="position_source", ready=True)
    assert r.first(event="gps", health="lost")
    assert not r.first(event="command", command="RequestControl")
    assert "OFFBOARD" not in modes_after(r, 0.0)


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_homing_on_vision_alone(flavour: str) -> None:
    """The real pipeline end to end: the SITL renderer draws the ground under the fake's true
    pose and streams it; the daemon maps it with keyframes while GPS is good, then flies home
    on visual odometry and relocalization fixes (no simulation-only source). Measured on the
    fake's truth at the hand-back to LAND."""
    scn = short_scenario(30.0, takeoff_alt_m=30)
    r = fly(Flight(flavour, scn, duration_s=90.0, vision=True, stop_when=arrived, linger_s=3.0))
    assert r.first(event="position_source", ready=True), r.all(event="position_source")
    assert r.first(event="homing_started")
    done = r.first(event="arrived")
    assert done, r.first(event="homing_failed")
    src = done["source"]
    assert src["keyframes"] >= 2 and src["fixes"] >= 3, src
    # Each fix against the truth at its frame's time: accurate, and its covariance honest: a
    # 2-D Gaussian puts 98.9 % within 3 sigma (at least 80 % of a dozen fixes must be), and
    # its median error is 1.18 sigma (a sigma claiming 5x the error would be useless too).
    # The sigma has a floor: the map's georeferencing error, `reloc.map_sigma_m` = 0.5 m, set
    # for a real receiver (the fix event's sigma is that fused with the odometry's, ~0.36 m).
    # Since the climb over home is mapped at every scale (2026-12-25) the fixes here are
    # 0.17-0.3 m off the truth: median e / sigma 0.31 in CI (ArduPilot); it was >= 0.35
    # (3.4x) when the fixes were 0.3-0.5 m off. A sigma 5x the error fails (0.24).
    errors = r.fix_errors()
    assert len(errors) >= 3, r.all(event="fix")[:3]
    assert sorted(e for e, _ in errors)[len(errors) // 2] <= 1.0, errors
    assert sum(e <= 3.0 * s for e, s in errors) >= 0.8 * len(errors), errors
    assert sorted(e / s for e, s in errors)[len(errors) // 2] >= 0.24, errors
    land = r.landed_record()
    assert land is not None
    error_m = math.hypot(land["x_e_m"], land["y_n_m"])
    assert error_m <= 3.0, (error_m, land)
    # No wandering: from the L's far leg the way home along the map is about 1.4 x the
    # straight line (ArduPilot is farther along it at the cut than PX4), plus the turns.
    flown = r.flown_m()
    assert flown and flown[0] <= 1.8 * flown[1], flown
    # Stopped by SIGTERM at the end: the vision thread ended within its limit.
    stopped = r.first(event="stopped")
    assert stopped and stopped["source_stopped"] is True, stopped


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_the_vision_feed_aids_the_landing_down_to_a_metre(flavour: str) -> None:
    """After the arrival the autopilot lands on the vision feed, its only position aid: the
    feed must last into the last metres (below 2 m of height the poses stopped with GPS
    rules; on PX4 SIH EKF2 then dead-reckoned the last 2 m and the vehicle slid 10 m,
    touching down 13 m from home, 2026-12-22) and stop on the ground."""
    scn = short_scenario(30.0, takeoff_alt_m=30)
    r = fly(Flight(flavour, scn, duration_s=130.0, vision=True, stop_when=landed, linger_s=1.0))
    assert r.first(event="arrived"), r.first(event="homing_failed")
    land = r.landed_record()
    assert land is not None
    descent = [t for t in r.truth if t["t_s"] >= land["t_s"] and t["armed"]]
    aided = [t["z_u_m"] for t in descent if t["vision_in_use"]]
    assert aided, "never on vision during the landing"
    assert min(aided) <= 1.5, f"vision aid ended {min(aided):.2f} m up"
    err = r.home_error_m()
    assert err is not None and err <= 3.0, err
    # The daemon descends over home itself (homing.descend_to_m, 3 m) before the LAND: the
    # autopilot's LAND holds where it believes it is at its start, and on PX4 SIH a LAND
    # handed over at 30 m moved with the camera's corrections on the way down (touchdowns
    # 1.7-4.1 m from home, 2026-12-22..25). Handed over at 30 m this fails.
    assert land["z_u_m"] <= 3.0 + 1.5, (land["z_u_m"], r.first(event="arrived"))
    over = r.first(event="over_home")
    assert over and over["descend_to_m"] == 3.0, over


def test_a_broken_drift_bound_ends_in_a_landing_not_a_fly_away() -> None:
    """The simulated odometry turns 40 degrees (alpha is 10): the shortcut can miss the map.
    The daemon must notice (no crossing within the map's reach, or home never found) and
    land rather than fly on."""
    cfg = {"estimator.sitl": {"heading_error_deg": 40.0}}
    r = fly(Flight("px4", short_scenario(CUT_S), config=cfg, duration_s=80.0, stop_when=arrived, linger_s=2.0))
    assert r.first(event="homing_started")
    failed = r.first(event="homing_failed")
    if failed is None:
        # It may still have found the map and come home; then it must really be home.
        err = r.home_error_m()
        assert err is not None and err <= 3.0, (err, [e["event"] for e in r.events])
    else:
        assert r.first(event="command", command="HandBack(Land)")
        land = r.landed_record()
        assert land is not None
        assert math.hypot(land["x_e_m"], land["y_n_m"]) < 250.0


def test_a_wrong_ardupilot_parameter_is_reported() -> None:
    """VISO_TYPE 0: ArduPilot would ignore the estimates. The daemon reports the value, says
    it will not take over (naming the parameter), and does not take over when the GPS is
    lost, although it flew and mapped the way home (before, the vehicle never armed, so the
    daemon was never ready anyway and the check could not fail). The flight lasts past the
    5 s after which unanswered parameters are reported."""
    scn = short_scenario(CUT_S)
    scn["ardupilot"] = {"viso_type": 0}
    r = fly(Flight("ardupilot", scn, duration_s=CUT_S + 6.0))
    bad = r.first(event="param", name="VISO_TYPE")
    assert bad and bad["ok"] is False and bad["value"] == 0.0, [e for e in r.events if e["event"] == "param"]
    refused = [e for e in r.all(event="no_takeover") if "VISO_TYPE" in e.get("reason", "")]
    assert refused, r.all(event="no_takeover")
    asked = r.first(event="param")
    assert asked and r.events[-1]["t_s"] - asked["t_s"] > 5.5, "the flight ended before unanswered parameters are reported"
    unread = [e["text"] for e in r.all(event="warning") if "not readable" in e.get("text", "")]
    assert not unread, unread
    # It mapped (so the parameter, not a missing map, is what keeps it from taking over) ...
    assert r.first(event="keyframe"), [e["event"] for e in r.events][:40]
    assert r.first(event="gps", health="lost"), r.all(event="gps")
    # ... and never took control.
    assert not r.first(event="ready", ready=True)
    assert not r.first(event="command", command="RequestControl")
    assert "GUIDED" not in modes_after(r, CUT_S), modes_after(r, CUT_S)
    assert not r.all(event="ekf_source_set", set=2), r.all(event="ekf_source_set")


def test_the_systemd_unit_verifies(tmp_path: Path) -> None:
    import shutil
    import subprocess

    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze not installed")
    unit = (REPO / "config" / "homeward.service").read_text().replace("/usr/local/bin/homeward", str(BIN))
    text = unit
    for key in ("Type=notify", "WatchdogSec=", "Restart=on-failure", "StateDirectory=homeward", "NoNewPrivileges=yes"):
        assert key in text, key
    path = tmp_path / "homeward.service"
    path.write_text(unit)
    out = subprocess.run([tool, "verify", str(path)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "homeward.service" not in out.stderr, out.stderr


def test_the_shipped_unit_can_open_the_shipped_camera_and_serial_links() -> None:
    """The shipped configuration reads frames from a V4L2 device: the shipped unit must let
    the service open it (DevicePolicy=closed allows only what DeviceAllow lists, and
    /dev/videoN belongs to the video group), and serial autopilot links too."""
    import tomllib

    unit = (REPO / "config" / "homeward.service").read_text()
    lines = [ln.strip() for ln in unit.splitlines() if not ln.strip().startswith("#")]
    allow = {ln.split("=", 1)[1].split()[0] for ln in lines if ln.startswith("DeviceAllow=")}
    groups = {g for ln in lines if ln.startswith("SupplementaryGroups=") for g in ln.split("=", 1)[1].split()}
    assert "DevicePolicy=closed" in lines
    cfg = tomllib.loads((REPO / "config" / "homeward.toml").read_text())
    frames = cfg["vision"]["frames"]
    if frames.startswith("device:"):
        assert "char-video4linux" in allow, (frames, allow)
        assert "video" in groups, groups
    for tty in ("char-ttyS", "char-ttyAMA", "char-ttyACM", "char-ttyUSB"):
        assert tty in allow, allow
    assert "dialout" in groups, groups


def test_the_vision_map_survives_a_daemon_restart() -> None:
    """SIGKILL mid-mission: the restarted daemon reloads the descriptor keyframes it had
    stored (each was fsynced as it was taken) and homes on them."""
    scn = short_scenario(30.0, takeoff_alt_m=30)
    r = fly(Flight("px4", scn, duration_s=90.0, vision=True, restart_daemon_at_s=22.0,
                   stop_when=arrived, linger_s=2.0))
    killed = next(i for i, e in enumerate(r.events) if e["event"] == "test_daemon_killed")
    before = [e["note"] for e in r.events[:killed] if e["event"] == "position_source_note"]
    after = [e["note"] for e in r.events[killed:] if e["event"] == "position_source_note"]
    opened = [n for n in before if "vision_map" in n]
    assert opened and opened[0]["loaded"] == 0, before
    # The vision thread asked for its priority (vision.thread_nice, -5 by default): granted
    # (root with CAP_SYS_NICE), or refused with the reason.
    prio = [n for n in before if "thread_nice" in n]
    assert prio and prio[0]["thread_nice"] == -5, before
    assert prio[0]["applied"] is True or prio[0]["why"], prio
    reloaded = next((n for n in after if n.get("loaded")), None)
    assert reloaded and reloaded["loaded"] >= 1 and not reloaded.get("archived"), after
    done = r.first(event="arrived")
    assert done and done["source"]["fixes"] >= 1, (done, r.first(event="homing_failed"))


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_a_camera_failure_while_homing_lands_instead_of_flying_blind(flavour: str) -> None:
    """The camera dies during the homing: no estimate for 2 s ends the homing with LAND (the
    daemon must not fly on its last estimate), and it says why. Nothing stale is fed after
    the camera died, and ArduPilot is back on source set 1 before the LAND: on source set 2
    with no vision data the real ArduCopter ran off at 10-13 m/s instead of landing."""
    scn = short_scenario(30.0, takeoff_alt_m=30)
    kill_s = 33.0
    # ArduPilot flies on to the touchdown and the disarm (the fake's LAND on source set 2
    # without vision runs off as the real one did, and never disarms).
    r = fly(Flight(flavour, scn, duration_s=60.0 if flavour == "px4" else 95.0, vision=True,
                   kill_camera_at_s=kill_s, stop_when=arrived if flavour == "px4" else landed, linger_s=4.0))
    assert r.first(event="homing_started")
    failed = r.first(event="homing_failed")
    assert failed and "position source silent" in failed["reason"], failed
    assert not r.first(event="arrived")
    assert any(m in ("AUTO.LAND", "LAND") for m in modes_after(r, 30.0)), modes_after(r, 30.0)
    if flavour == "ardupilot":
        # It lands near where the camera died, and disarms: on source set 2 without vision
        # the fake's LAND runs off at about 11 m/s as the real ArduCopter did, touches down
        # hundreds of metres away and never disarms (checked: with the daemon's switch back
        # to set 1 disabled, this fails: still armed, LANDING, 329 m from there at the end).
        dead = r.truth_at(kill_s)
        land = [t for t in r.truth if t["mode"] == "LAND"]
        last = r.truth[-1]
        far_m = None if dead is None else math.hypot(last["x_e_m"] - dead[0], last["y_n_m"] - dead[1])
        down = next((t for t in land if t["landed_state"] == "ON_GROUND"), None)
        assert dead and down, ("no touchdown", far_m, last)
        drift_m = math.hypot(down["x_e_m"] - dead[0], down["y_n_m"] - dead[1])
        assert drift_m < 30.0, drift_m
        assert not last["armed"], last
        sets = [e for e in r.events if e["event"] == "ekf_source_set"]
        assert [e["set"] for e in sets][-2:] == [2, 1], sets
        # Set 1 was asked for before the homing gave up (the feed went stale first).
        assert sets[-1]["t_s"] <= failed["t_s"], (sets, failed)
        assert land and land[0]["ekf_source_set"] == 1, land[:1]
    # Nothing stale is fed: the daemon says it stopped the feed, and the autopilot's estimator
    # is off vision soon after the camera died (the fake drops vision 0.5 s after the last
    # estimate, as PX4 and ArduPilot do; a repeated last estimate would keep it on).
    assert r.first(event="feed_stopped"), [e["event"] for e in r.events][-30:]
    on_vision = [t["t_s"] for t in r.truth if t["t_s"] >= kill_s + 2.5 and t["vision_in_use"]]
    assert not on_vision, on_vision[:5]


def test_a_camera_that_does_not_match_its_configuration_is_refused_by_name() -> None:
    """The renderer sends 640 x 480 frames, the configuration says 800 x 600: every frame is
    refused, the daemon says why (naming the keys), and never takes control."""
    cam = {"width_px": 800, "height_px": 600, "fx_px": 400.0, "fy_px": 400.0, "cx_px": 399.5, "cy_px": 299.5}
    r = fly(Flight("px4", short_scenario(18.0), duration_s=22.0, vision=True, config={"vision.camera": cam}))
    whys = [e["why_not"] for e in r.all(event="position_source", ready=False)]
    assert any("camera frames refused" in w and "width_px" in w for w in whys), whys
    assert not r.first(event="position_source", ready=True)
    notes = [e["note"] for e in r.all(event="position_source_note")]
    assert any("frames_refused" in n for n in notes), notes
    assert r.first(event="gps", health="lost")
    assert not r.first(event="command", command="RequestControl")


@pytest.mark.parametrize("signed,transport", [(False, "udp"), (False, "relay"), (True, "relay")],
                         ids=["direct-unsigned", "relay-unsigned", "relay-signed"])
def test_a_forged_heartbeat_ends_the_homing_only_on_an_unsigned_relayed_link(
        signed: bool, transport: str, tmp_path: Path) -> None:
    """A third party sends HEARTBEATs with the autopilot's ids showing a pilot's mode during
    the homing. On a direct udpin link the daemon is pinned to the autopilot's address: the
    forgeries from elsewhere are dropped (and warned about) and the homing arrives. Through a
    relay (mavlink-router, MAVProxy) every sender comes from the relay's address: unsigned,
    the daemon cannot tell the forgeries from the autopilot and yields, the threat MAVLink 2
    signing is for; signed both ways (the fake signs as ArduPilot and PX4 do with a key set),
    the forgeries are dropped and the homing arrives."""
    key = tmp_path / "mavlink.key"
    key.write_text("correct horse battery staple\n")
    key.chmod(0o600)
    config = {"link": {"signing_key_file": str(key)}} if signed else {}
    fake_args = ["--signing-key", str(key)] if signed else []
    r = fly(Flight("px4", short_scenario(CUT_S), duration_s=75.0, stop_when=arrived, linger_s=2.0,
                   config=config, fake_args=fake_args, forge_heartbeat_at_s=CUT_S + 3.0, transport=transport))
    assert r.first(event="started")["signing"] is signed
    assert r.first(event="homing_started"), [e["event"] for e in r.events]
    assert r.first(event="test_forgery_started")
    foreign = [e for e in r.all(event="warning") if "another address" in e["text"]]
    if signed or transport == "udp":
        assert not r.first(event="phase", phase="yielded"), [e.get("phase") for e in r.all(event="phase")]
        assert r.first(event="arrived"), [e["event"] for e in r.events]
        err = r.home_error_m()
        assert err is not None and err <= 3.0, err
        # Direct: dropped as foreign before parsing; relayed and signed: dropped unverified.
        assert bool(foreign) == (transport == "udp"), foreign
    else:
        assert r.first(event="phase", phase="yielded"), [e.get("phase") for e in r.all(event="phase")]
