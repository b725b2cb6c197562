"""`homeward run` against the REAL ArduCopter SITL (``../shared/ardupilot/arducopter``).

Harness: ``sitl/real_autopilot/ardupilot.py`` (SITL in its own temp dir and instance, a
pymavlink ground station that flies the mission and cuts the GPS, the truth bridge that
feeds the camera renderer from the simulator's SIM_STATE). Every check is on the
simulator's truth. One scenario per test, each about 2-2.5 min of real time: a mission
100 m north then west at 30 m and 8 m/s, GPS cut 4 s after the corner (about 103 m from
home, 30 m along the west leg).

Run: ``python3 -m pytest -q -n 3 tests/sitl/test_real_ardupilot.py -rA`` (``-rA`` shows the
measured figures each test prints, also under xdist). Skipped when the SITL binary is absent;
the daemon's tests also when ``target/debug/homeward`` (``$HOMEWARD_BIN``) is.
"""

from __future__ import annotations

import faulthandler
import json
import math
import sys
from pathlib import Path
from typing import Iterator

import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "sitl"))

from real_autopilot import ardupilot  # noqa: E402
from real_autopilot.ardupilot import Flight, Result, fly  # noqa: E402

pytestmark = [
    pytest.mark.skipif(not ardupilot.available(),
                       reason=f"real ArduCopter SITL not found at {ardupilot.arducopter_path()} "
                              "(set HOMEWARD_ARDUPILOT_DIR; see ../shared/ardupilot/README.md)"),
]
needs_daemon = pytest.mark.skipif(not ardupilot.default_binary().exists(),
                                  reason=f"{ardupilot.default_binary()} not built (scripts/test.sh builds it)")

BASELINE_TOUCHDOWN_M = 145.0
"""Where ArduPilot alone lands this mission after the cut (test_baseline_*, measured
2026-12-16: 145.5 m; it flies the mission on dead reckoning for the 8.0 s until the EKF
failsafe's LAND, at (-90, 100), then drifts 21 m on in LAND without a position). The
daemon's flights must never touch down farther from home than this + BASELINE_MARGIN_M."""
BASELINE_MARGIN_M = 15.0
"""Margin of the daemon's bound; test_baseline_* checks the yardstick to 20 m."""
HOMING_SPEED_M_S = 6.0
TEST_TIMEOUT_S = 240.0


@pytest.fixture(autouse=True)
def _hang_guard() -> Iterator[None]:
    """A flight that hangs dumps its tracebacks and aborts the worker after TEST_TIMEOUT_S
    (fly() has its own limits; its processes die with the worker, PR_SET_PDEATHSIG)."""
    faulthandler.dump_traceback_later(TEST_TIMEOUT_S, exit=True)
    yield
    faulthandler.cancel_dump_traceback_later()


def _f(v: object, fmt: str = ".1f") -> str:
    return "n/a" if v is None else format(v, fmt)


def report(name: str, r: Result) -> dict:
    s = r.summary()
    s.pop("counts", None)
    print(f"\n[{name}] " + json.dumps(s, default=str))
    return s


def landed_and_disarmed(r: Result) -> tuple[dict, float]:
    td = r.touchdown()
    assert td is not None, f"no touchdown after the cut (last truth {r.truth[-1] if r.truth else None}); {r.error}"
    disarmed = r.disarmed_t_s()
    assert disarmed is not None and disarmed >= td["t_s"], (
        f"touched down at t = {td['t_s']:.1f} s but not disarmed (modes after the cut {r.modes_after(r.cut_t_s)})")
    return td, disarmed


def test_baseline_no_companion_ekf_failsafe_lands_where_it_is() -> None:
    """No companion, stock parameters: the GPS cut ends in ArduPilot's EKF failsafe LAND; it
    lands near where it was and disarms. Its distance from home is the yardstick of the
    daemon's flights."""
    r = fly(Flight(companion=False))
    s = report("baseline", r)
    assert r.error is None, r.error
    assert r.cut_t_s is not None
    texts = r.texts(r.cut_t_s)
    assert "EKF Failsafe" in " ".join(texts), texts
    assert "LAND" in r.modes_after(r.cut_t_s), r.modes_after(r.cut_t_s)
    land_t = r.first_mode_after("LAND", r.cut_t_s)
    assert 4.0 <= land_t - r.cut_t_s <= 12.0, land_t - r.cut_t_s
    td, _ = landed_and_disarmed(r)
    # The yardstick the other tests use must stay what this flight measures.
    assert abs(s["touchdown_distance_m"] - BASELINE_TOUCHDOWN_M) <= 20.0, s["touchdown_distance_m"]
    # SIM_STATE's borrowed time stamps line up with ATTITUDE's to within a few ms.
    assert r.pairing and abs(r.pairing["best_lag_ms"]) <= 10, r.pairing


def _never_worse_than_no_companion(r: Result, s: dict) -> None:
    td, _ = landed_and_disarmed(r)
    d = math.hypot(td["x_e_m"], td["y_n_m"])
    assert d <= BASELINE_TOUCHDOWN_M + BASELINE_MARGIN_M, (
        f"touched down {d:.1f} m from home: farther than ArduPilot alone ({BASELINE_TOUCHDOWN_M} m + "
        f"{BASELINE_MARGIN_M} m); modes after the cut {s['modes_after_cut']}")
    vmax = s["max_speed_homing_m_s"]
    assert vmax is not None, "no homing window (GUIDED after the cut)"
    assert vmax <= 1.5 * HOMING_SPEED_M_S, f"flew {vmax:.1f} m/s while homing (asked {HOMING_SPEED_M_S} m/s)"
    after = r.max_speed_m_s(r.cut_t_s, td["t_s"])
    assert after is not None and after <= 1.5 * HOMING_SPEED_M_S, f"flew {after:.1f} m/s after the cut"


@needs_daemon
def test_daemon_takes_over_and_brings_it_home() -> None:
    """Mission, GPS cut: the daemon takes GUIDED and source set 2 and flies home on vision.
    Always: it takes over within 1 s of the debounce and is never worse than no companion
    (touches down and disarms, no farther from home than ArduPilot alone lands, never
    faster than 1.5 x homing.speed_m_s). The ideal, home within 3 m, is checked last."""
    r = fly(Flight(companion=True, homing_speed_m_s=HOMING_SPEED_M_S))
    s = report("homing", r)
    assert r.error is None, r.error
    assert r.first(event="param", name="VISO_TYPE", ok=True), [e for e in r.events if e["event"] == "param"]
    ack = r.first(event="ack", command="SET_EKF_SOURCE_SET")
    assert ack and ack["result"] == "MAV_RESULT_ACCEPTED", ack
    assert r.first(event="homing_started"), [e["event"] for e in r.events][-30:]
    takeover = r.takeover_s()
    assert takeover is not None and -0.05 <= takeover <= 1.0, takeover
    _never_worse_than_no_companion(r, s)
    # The goal: home within 3 m, disarmed there (measured 2026-12-16: 0.30 / 0.83 m, 155 m
    # flown for 103 m straight, about 31 s of homing).
    feed = s["feed"] or {}
    assert s["arrived"] and s["touchdown_distance_m"] <= 3.0, (
        f"touched down {_f(s['touchdown_distance_m'])} m from home "
        f"(ArduPilot alone {BASELINE_TOUCHDOWN_M:.0f} m), disarmed at {s['disarmed_t_s']}, modes after the cut "
        f"{s['modes_after_cut']}, homing {_f(s['homing_s'])} s, takeover {_f(takeover, '.2f')} s, "
        f"arrived={s['arrived']}, {s['fixes']} fixes, max speed homing {_f(s['max_speed_homing_m_s'])} m/s "
        f"(asked {HOMING_SPEED_M_S}), EKF texts {[t for t in r.texts(r.cut_t_s) if 'EKF' in t][:4]}, "
        f"feed errors vs truth: position {feed.get('vpe_error_m')}, EKF velocity {feed.get('ekf_vel_error_m_s')}")
    # Flown no farther than twice the straight line from the takeover.
    assert s["flown_homing_m"] <= 2.0 * s["cut_distance_m"] + 20.0, s["flown_homing_m"]


@needs_daemon
def test_camera_killed_mid_homing_lands_near_and_disarms() -> None:
    """The camera renderer is killed 2 s into the homing: the daemon must give up and the
    vehicle land near where it was (ArduPilot on source set 2 with no vision ran off at
    10-13 m/s before the daemon switched back to source set 1 before LAND) and disarm."""
    r = fly(Flight(companion=True, homing_speed_m_s=HOMING_SPEED_M_S, kill_camera_after_homing_s=2.0))
    s = report("camera-fault", r)
    assert r.error is None, r.error
    assert r.first(event="homing_started")
    assert r.camera_killed_t_s is not None, "the camera was not killed (no homing long enough)"
    # The daemon gave up (its own "position source silent", or it yielded to an autopilot
    # failsafe), and never claims to have arrived.
    gave_up = r.first(event="homing_failed") or r.first(event="phase", phase="yielded")
    assert gave_up, [e["event"] for e in r.events][-30:]
    assert not r.first(event="arrived")
    at_fault = r.truth_at(r.camera_killed_t_s)
    td, _ = landed_and_disarmed(r)
    moved = r.distance_m(at_fault, td)
    print(f"[camera-fault] touchdown {moved:.1f} m from the position at the fault; "
          f"homing_failed={s['homing_failed']!r}; source sets {[e['set'] for e in r.all(event='ekf_source_set')]}")
    assert moved <= 30.0, f"landed {moved:.1f} m from where the camera died (modes {s['modes_after_cut']})"
    after = r.max_speed_m_s(r.camera_killed_t_s, td["t_s"])
    assert after is not None and after <= 1.5 * HOMING_SPEED_M_S, f"flew {after:.1f} m/s after the fault"
