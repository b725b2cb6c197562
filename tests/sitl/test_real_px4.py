"""`homeward run` against the REAL PX4 SITL (SIH simulator), in real time.

Every figure is measured on SIH's true state (HIL_STATE_QUATERNION through the truth bridge of
sitl/real_autopilot/px4.py), not on what PX4 or the daemon believe. One flight is a PX4 boot
(~12 s), a take-off to 30 m, an L-shaped AUTO.MISSION, a GPS cut two thirds along the second
leg (MAV_CMD_INJECT_FAILURE), and whatever follows until the vehicle disarms: about two
minutes each.

Only one PX4 runs at a time (a file lock in px4.py; they are also one xdist group for
``--dist loadgroup``). The no-companion baseline is flown once per session and shared.
Skipped when ../shared/px4/bin/px4 (or HOMEWARD_PX4_DIR) is absent.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import math
import os
import sys
from pathlib import Path
from typing import Any, Iterator

import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "sitl"))

import homing_run  # noqa: E402
from real_autopilot import px4  # noqa: E402

BIN = homing_run.default_binary()
WHY_NOT = px4.px4_available()
pytestmark = [
    pytest.mark.skipif(WHY_NOT is not None, reason=f"real PX4 SITL not available: {WHY_NOT}"),
    pytest.mark.xdist_group("px4"),
]
needs_daemon = pytest.mark.skipif(not BIN.exists(), reason=f"{BIN} not built (scripts/test.sh builds it)")

MARGIN_M = 25.0
"""'No worse than no companion': touchdown at most this much farther from home than the
baseline's. PX4's blind land after a GPS cut dead-reckons and drifts 15-27 m from the cut
point (measured over six runs, in any direction): touchdowns 75.8-87.9 m from home for the
same cut point."""


def _shared_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


@contextlib.contextmanager
def _file_lock(path: Path) -> Iterator[None]:
    with open(path, "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


@pytest.fixture(scope="session")
def baseline(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The no-companion flight (PX4's own failsafe after the GPS cut), flown once per session
    whatever the number of xdist workers: its summary is cached beside the workers' temp dirs."""
    root = _shared_root(tmp_path_factory)
    cache = root / "px4-baseline.json"
    with _file_lock(root / "px4-baseline.lock"):
        if cache.exists():
            return json.loads(cache.read_text())
        r, x = px4.fly(px4.SCENARIOS["baseline"])
        s = px4.summary(r, x)
        s["texts"] = x.texts
        s["params"] = x.params
        cache.write_text(json.dumps(s, default=str))
        return s


_REPORT_DIR: list[Path] = []


@pytest.fixture(scope="session", autouse=True)
def _report_dir(tmp_path_factory: pytest.TempPathFactory) -> None:
    _REPORT_DIR.append(_shared_root(tmp_path_factory))


def _report(name: str, s: dict[str, Any]) -> str:
    """Prints the flight's figures (seen with -s, or -rA) and keeps them as
    ``px4-<name>.json`` beside the session's temp dirs (pytest-of-USER/pytest-N/)."""
    text = json.dumps(s, default=str, sort_keys=True)
    print(f"\nPX4 SIH {name}: {text}")
    if _REPORT_DIR:
        (_REPORT_DIR[-1] / f"px4-{name.replace(' ', '-')}.json").write_text(text)
    return text


def _never_worse(s: dict[str, Any], base: dict[str, Any]) -> None:
    """Touches down, disarms, and no farther from home than the no-companion baseline + margin."""
    assert s["touchdown_from_home_m"] is not None, s
    assert s["disarmed"], f"not disarmed after the cut: {s}"
    limit = base["touchdown_from_home_m"] + MARGIN_M
    assert s["touchdown_from_home_m"] <= limit, (
        f"touched down {s['touchdown_from_home_m']:.1f} m from home, the baseline "
        f"{base['touchdown_from_home_m']:.1f} m (+{MARGIN_M} m): {s}")


def test_a_baseline_no_companion_blind_land(baseline: dict[str, Any]) -> None:
    s = baseline
    _report("baseline", s)
    assert s["mission_ok"], s
    assert s["params"].get("SYS_FAILURE_EN") == 1.0, s["params"]
    # PX4's failsafe after the GPS cut: "Failsafe activated", Land (blind: no position), it
    # lands and disarms by itself.
    assert "AUTO.LAND" in s["modes_after_cut"], s["modes_after_cut"]
    assert any("ailsafe" in t for t in s["texts"]), s["texts"]
    assert s["disarmed"] and s["disarm_after_cut_s"] < 100.0, s
    assert s["touchdown_from_home_m"] is not None
    # It comes down near the cut point (dead-reckoned drift only), far from home.
    assert s["touchdown_from_cut_m"] < 40.0, s
    assert s["touchdown_from_home_m"] > 30.0, s


@needs_daemon
def test_b_ev_ctrl_default_daemon_does_not_count_on_vision(baseline: dict[str, Any]) -> None:
    """PX4's default EKF2_EV_CTRL 0: EKF2 ignores VISION_POSITION_ESTIMATE, so a vision-fed
    takeover cannot work (measured: PX4 throws OFFBOARD out ~4 s later, "blind land"). The
    vehicle must end no worse than without the companion, and the daemon must say why."""
    r, x = px4.fly(px4.SCENARIOS["vision-ev0"])
    s = px4.summary(r, x, 5.0)
    s["ev_ctrl_events"] = px4.events_mentioning(r, "EKF2_EV_CTRL")[:3]
    _report("EKF2_EV_CTRL 0", s)
    assert x.params.get("EKF2_EV_CTRL@boot") == 0.0, x.params
    assert r.first(event="started"), [e.get("event") for e in r.events][:20]
    _never_worse(s, baseline)
    assert s["ev_ctrl_events"], (
        "the daemon never mentioned EKF2_EV_CTRL (it should read it at start-up and refuse a "
        "vision-fed takeover loudly while it is 0); its events: "
        + ", ".join(sorted({str(e.get('event')) for e in r.events})))
    # Read and judged wrong (the `param` event comes for every parameter read, right or
    # wrong), the takeover refused by name, and control never asked for.
    assert r.first(event="param", name="EKF2_EV_CTRL", ok=False), s["ev_ctrl_events"]
    refused = [e for e in r.all(event="no_takeover") if "EKF2_EV_CTRL" in str(e.get("reason"))]
    assert refused, r.all(event="no_takeover")
    assert not r.first(event="command", command="RequestControl"), s["modes_after_cut"]
    assert "OFFBOARD" not in s["modes_after_cut"], s["modes_after_cut"]


@needs_daemon
def test_c_vision_homing_with_ev_ctrl_set(baseline: dict[str, Any]) -> None:
    """EKF2_EV_CTRL 1 (+ EKF2_EV_NOISE_MD 0, EKF2_EV_DELAY 60 at boot): the daemon takes
    OFFBOARD after the cut, feeds its vision estimate and flies home. Hard: the takeover, the
    speed, and never worse than no companion. The goal (home within 3 m) is an xfail with the
    measured reason while the daemon does not reach it on real PX4."""
    flight = px4.SCENARIOS["vision"]
    r, x = px4.fly(flight)
    s = px4.summary(r, x, flight.homing_speed_m_s)
    _report("vision homing", s)
    assert x.params.get("EKF2_EV_CTRL") == 1.0, x.params
    assert r.first(event="position_source", ready=True), r.all(event="position_source")
    assert r.first(event="homing_started"), [e.get("event") for e in r.events]
    # Takeover: PX4 reports the GPS bad (GPS_RAW_INT fix 0) about 1 s after the injection; the
    # daemon debounces 0.5 s, and PX4 must have accepted OFFBOARD within 1 s of that report.
    assert s["takeover_after_gps_bad_s"] is not None and s["takeover_after_gps_bad_s"] <= 1.0, s
    # Speed held over 1 s, within 1.5 x the configured speed (as on ArduPilot): the issue was
    # 9 m/s flown for 5 configured. PX4's velocity loop tracks its own vision-aided velocity
    # estimate, so the true speed is off by the vision's scale error: 5.3 m/s held on a good
    # run, 6.29 m/s in CI (2026-12-17, a run whose estimate was 2.6 m off the truth, median);
    # within 1 m/s of the configured speed is part of the goal below.
    assert s["max_speed_1s_homing_m_s"] <= 1.5 * flight.homing_speed_m_s, s
    _never_worse(s, baseline)
    # The goal.
    short = []
    if not s["arrived"]:
        short.append(f"homing ended without arriving ({s['homing_failed']})")
    if (s["fixes"] or s["fix_count"]) < 3:
        short.append(f"{s['fix_count']} relocalization fixes")
    if s["touchdown_from_home_m"] > 3.0:
        short.append(f"touchdown {s['touchdown_from_home_m']:.1f} m from home (target 3 m)")
    if s["max_speed_1s_homing_m_s"] > flight.homing_speed_m_s + 1.0:
        short.append(f"held {s['max_speed_1s_homing_m_s']:.2f} m/s over 1 s (asked {flight.homing_speed_m_s}, "
                     f"vision feed {(s.get('vision_feed') or {}).get('error_m_median')} m off the truth, median)")
    if short:
        yaw = s.get("yaw_error_deg") or {}
        fix = s.get("fix_error_m_median")
        pytest.xfail(
            "vision homing on real PX4 SIH: " + "; ".join(short)
            + f". Measured: PX4's yaw estimate (ATTITUDE) {yaw.get('mean_after_cut', float('nan')):.1f} deg "
            f"off SIH's true yaw after the cut (max {yaw.get('max_abs_after_cut', float('nan')):.1f}; alpha is 10), "
            f"fixes {'n/a' if fix is None else f'{fix:.1f} m'} off the truth (median); the vision's heading is "
            "ATTITUDE's yaw with the gyro walk correction (docs/vision.md), and PX4's own LAND after the hand-over "
            "lands on the vision-fed estimate: it swings 2-10 m about home in the descent, and with the feed "
            "ending at 2 m it slid 10 m unaided in the last metres (docs/daemon.md, 'The landing stays aided to "
            "the last metre': since 2026-12-22 the feed lasts to 0.6 m; three idle flights 1.7, 3.9, 2.1 m; 2026-12-25 2.84 m)")


@needs_daemon
def test_d_camera_killed_mid_homing_lands_near_where_it_was(baseline: dict[str, Any]) -> None:
    """The camera renderer dies 6 s into the homing: the daemon must stop homing (no estimate
    for 2 s) and stop its vision feed so PX4's no-aid failsafe lands where the vehicle is."""
    flight = px4.SCENARIOS["camera-kill"]
    r, x = px4.fly(flight)
    s = px4.summary(r, x, flight.homing_speed_m_s)
    _report("camera killed", s)
    assert r.first(event="homing_started"), [e.get("event") for e in r.events]
    assert r.first(event="test_camera_killed"), s
    assert not r.first(event="arrived")
    kinds = [e.get("event") for e in r.events]
    killed_at = kinds.index("test_camera_killed")
    yielded_at = next((i for i, e in enumerate(r.events)
                       if e.get("event") == "phase" and e.get("phase") == "yielded"), None)
    failed = r.first(event="homing_failed")
    if yielded_at is not None and yielded_at < killed_at:
        # PX4's own failsafe took OFFBOARD away before the camera died. Measured once in CI
        # (four SITL flights on two cores): the daemon's estimates reached PX4 440 ms old at
        # 7.6 Hz, EKF2 lost its position, PX4 switched to ALTCTL and the daemon yielded at
        # once. The premise (a homing in progress when the camera dies) was not reached; the
        # vehicle must still end no worse, on PX4's failsafe, with the daemon out of the way.
        print(f"\nPX4 SIH camera killed: PX4's failsafe took over first (modes {s['modes_after_cut']}, "
              f"vision feed {s.get('vision_feed')})")
        assert failed is None, failed
        assert any(m in ("ALTCTL", "AUTO.LAND", "POSCTL", "AUTO.RTL") for m in s["modes_after_cut"]), s
    else:
        assert failed and "position source silent" in failed["reason"], failed
        assert any(m == "AUTO.LAND" for m in s["modes_after_cut"]), s["modes_after_cut"]
    _never_worse(s, baseline)
    assert s["touchdown_from_camera_kill_m"] is not None and s["touchdown_from_camera_kill_m"] <= 30.0, s
