"""`scripts/bench-homing` keeps working: one short run on the fake PX4 (about 80 s, real time)
and the schema of its summary, CSV and per-run records; the pure pieces (missions, the
line-model prediction) without a flight."""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "sitl"))

import homing_bench as hb  # noqa: E402
import homing_run  # noqa: E402

BIN = homing_run.default_binary()
needs_bin = pytest.mark.skipif(not BIN.exists(), reason=f"{BIN} not built (scripts/test.sh builds it)")

SUMMARY_KEYS = {"runs", "success_rate", "ratio_p50", "ratio_p95", "ratio_max", "predicted_ratio_p50",
                "home_err_m_p50", "home_err_m_p95", "takeover_s_p95", "wall_s", "by_flavour", "by_family", "failures"}


def test_missions_are_seeded_and_within_the_ranges() -> None:
    for seed in range(20):
        m = hb.mission(seed)
        assert m == hb.mission(seed)
        assert m["family"] == hb.FAMILIES[seed % len(hb.FAMILIES)]
        assert 25 <= m["height_m"] <= 60 and 0 <= m["wind_m_s"] <= 6
        assert math.hypot(*m["cut_planned"]) >= hb.MIN_CUT_HOME_M
        s = hb.fake_scenario(m)
        assert s["events"][0]["event"] == "gps_fail" and len(s["mission"]) == len(m["waypoints"])


@needs_bin
def test_prediction_of_an_l_is_a_shortcut_home() -> None:
    # The L of the executor's tests: north 100 m, west 100 m, GPS lost at its end.
    pts = [(0.0, 0.0)] + [(0.0, float(n)) for n in range(5, 101, 5)] + [(-float(e), 100.0) for e in range(5, 101, 5)]
    p = hb.Predictor(BIN)
    try:
        r = p.predict(pts, (-100.0, 100.0), flights=5)
    finally:
        p.close()
    assert r["predicted_error"] is None, r
    # Shorter than retracing the 200 m, not shorter than the straight 141 m line.
    assert math.hypot(100, 100) <= r["predicted_m"] < 195.0, r
    assert r["predicted_study_ratio"] is not None and r["predicted_study_missed"] == 0


@needs_bin
@pytest.mark.xdist_group("bench-homing")
def test_one_run_on_the_fake_px4_has_the_schema(tmp_path: Path) -> None:
    out = tmp_path / "bench"
    # Seed 37's polygon is one of the shortest missions (35 m high, cut 67 m out): ~80 s.
    # --out relative to another working directory: the runs' files are recorded by absolute
    # path (the real ArduCopter, started in its run directory, panicked on a relative one).
    p = subprocess.run(
        [sys.executable, str(REPO / "scripts" / "bench-homing"), "--runs", "1", "--flavour", "px4", "--json",
         "--seed", "37", "--family", "polygon", "--out", "bench"],
        capture_output=True, text=True, timeout=240, cwd=tmp_path,
        env={**os.environ, "HOMEWARD_BIN": str(BIN.resolve())},
    )
    assert p.returncode == 0, p.stderr[-3000:]
    summary = json.loads(p.stdout.strip().splitlines()[-1])
    assert SUMMARY_KEYS <= set(summary), sorted(SUMMARY_KEYS - set(summary))
    assert summary["runs"] == 1 and set(summary["by_flavour"]) == {"px4"}
    assert set(summary["by_family"]) == {"polygon"}
    assert summary == json.loads((out / "summary.json").read_text())
    with open(out / "runs.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 1 and rows[0]["autopilot"] == "px4" and rows[0]["family"] == "polygon"
    run = json.loads((out / "runs.jsonl").read_text().splitlines()[0])
    assert Path(run["workdir"]) == (out / "runs" / "px4-000").resolve()
    assert (Path(run["workdir"]) / "truth.jsonl").exists()
    # Every run says why it failed, or that it did not.
    assert run["success"] == (run["failure"] is None), run["failure"]
    if run["success"]:
        assert run["home_err_m"] <= 3.0 and run["ratio"] >= 1.0
        assert run["predicted_ratio"] is not None and 1.0 <= run["predicted_ratio"] <= run["ratio"] + 1.0
        assert run["takeover_s"] is not None and run["legs"] >= 1 and run["detail"]["legs"]
    assert summary["success_rate"] == (1.0 if run["success"] else 0.0)
