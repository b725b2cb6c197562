"""`homeward run` homing on vision over terrain relief (sitl/terrain.py), with and without the
fake's downward rangefinder (DISTANCE_SENSOR). The world: relief +-RELIEF_M, terrain seed 2,
whose ground rises about 8 m (at 20 m relief) from home to the short L's corner, so that a
flat world at the home height overstates the height above the ground by up to 36 %.

Checked on the fake's truth, as tests/sitl/test_daemon.py does.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "sitl"))

import homing_run  # noqa: E402
from homing_run import Flight, arrived, fly, short_scenario  # noqa: E402

BIN = homing_run.default_binary()
pytestmark = pytest.mark.skipif(not BIN.exists(), reason=f"{BIN} not built (scripts/test.sh builds it)")

RELIEF_M = 20.0
TERRAIN_SEED = 2
CUT_S = 30.0
EST_ERROR_MEDIAN_M = 2.5
"""Bound on the median error of the autopilot's estimate (fed by the vision) while homing.
Measured with the rangefinder at 20 m relief: 0.6 m on an idle machine, but 1.05-1.56 m with
three such flights at once (the daemon of 2026-12-16 under the same load: 1.62-1.77 m) and
2.34 m in CI with four SITL tests at a time (2026-12-17): real-time SITL under load (frames and
poses late; issue 15's lockstep clock is the cure). 1.5 m failed CI by load alone. Since the
climb over home is mapped at every scale (2026-12-25) the fixes are 0.15-0.5 m off: 0.5-0.8 m,
with the rangefinder or without, on both flavours (idle)."""


def relief_flight(flavour: str, rangefinder: bool) -> homing_run.Result:
    scn = short_scenario(CUT_S, takeoff_alt_m=30)
    return fly(Flight(flavour, scn, duration_s=90.0, vision=True, stop_when=arrived, linger_s=3.0,
                      relief_m=RELIEF_M, terrain_seed=TERRAIN_SEED, rangefinder=rangefinder))


def ground_under_the_l_m() -> float:
    """The highest ground along the short L (m above home): the relief really is there."""
    from terrain import Terrain

    t = Terrain(TERRAIN_SEED, RELIEF_M)
    pts = [(0.0, float(n)) for n in range(0, 61, 5)] + [(-float(e), 60.0) for e in range(0, 61, 5)]
    return max(abs(t.height_m(x, y)) for x, y in pts)


def homing_estimate_error_m(r: homing_run.Result) -> float:
    """Median distance between the fake's estimate (its EKF on the daemon's vision feed) and
    its truth, from the GPS cut to the touchdown (truth records, fake time)."""
    land = r.landed_record()
    assert land is not None
    errs = sorted(math.hypot(x["est_x_e_m"] - x["x_e_m"], x["est_y_n_m"] - x["y_n_m"])
                  for x in r.truth if CUT_S <= x["t_s"] <= land["t_s"])
    assert len(errs) > 20, len(errs)
    return errs[len(errs) // 2]


def homing_shortfalls(r: homing_run.Result) -> list[str]:
    """What keeps a relief homing from the flat world's bounds (empty: within them)."""
    short = []
    land = r.landed_record()
    if not r.first(event="arrived"):
        short.append(f"not arrived ({(r.first(event='homing_failed') or {}).get('reason')})")
    elif land is None or math.hypot(land["x_e_m"], land["y_n_m"]) > 3.0:
        short.append(f"touchdown {land and round(math.hypot(land['x_e_m'], land['y_n_m']), 2)} m from home")
    flown = r.flown_m()
    if not flown or flown[0] > 1.8 * flown[1]:
        short.append(f"flown {flown} (bound 1.8 x the straight line)")
    if land is not None:
        e = homing_estimate_error_m(r)
        if e > EST_ERROR_MEDIAN_M:
            short.append(f"estimate error median {e:.2f} m (bound {EST_ERROR_MEDIAN_M} m)")
    return short


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_homing_on_vision_over_relief_with_a_rangefinder(flavour: str) -> None:
    """The odometry's height is the rangefinder's (fresh, in range) all through the outage:
    the flight homes within the flat world's bounds on both flavours."""
    assert ground_under_the_l_m() > 6.0
    r = relief_flight(flavour, rangefinder=True)
    cut = r.first(event="gps", health="lost")
    assert cut, r.all(event="gps")
    # The height source: the rangefinder from take-off on (brief stale gaps fall back to the
    # learnt ground), and it differs from the altitude above home by the terrain.
    sources = r.all(event="height_source")
    assert any(e["source"] == "rangefinder" for e in sources), sources
    assert r.first(event="homing_started"), [e["event"] for e in r.events][-30:]
    # Measured 2026-12-25 (idle, keyframes over home at every scale of the climb): PX4
    # touchdown 0.2-1.4 m, estimate 0.5 m; ArduPilot 0.6-1.0 m, 0.65-0.82 m, flown 1.29-1.43 x.
    assert not homing_shortfalls(r), homing_shortfalls(r)


def test_homing_on_vision_over_relief_without_a_rangefinder() -> None:
    """No rangefinder: the height is the altitude above home all through (nothing learnt),
    and the flight still homes within the flat world's bounds: the fixes (0.5 m off, median)
    correct the odometry's scale error over the rising ground often enough."""
    r = relief_flight("px4", rangefinder=False)
    sources = r.all(event="height_source")
    assert sources and all(e["source"] == "home" for e in sources), sources
    assert r.first(event="homing_started"), [e["event"] for e in r.events][-30:]
    assert r.landed_record() is not None, "no touchdown"
    # Measured 2026-12-25 (idle): touchdown 0.57-0.6 m, estimate 0.51-0.53 m, 15-41 fixes
    # (until 2026-12-24: 2.6 m estimate error, 2 fixes, an xfail).
    assert not homing_shortfalls(r), homing_shortfalls(r)
