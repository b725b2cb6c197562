#!/usr/bin/env python3
"""Where a fleet run's landing error comes from: for each run of a `scripts/bench-homing`
output directory, the truth's distance from home when the LAND passed 20, 10 and 5 m above
the ground and at touchdown, the estimate's error (the fake's `est_*` against its truth) at
10 m and at touchdown, and the relocalization fixes the daemon made below 10 m.

    python3 scripts/landing_profile.py target/bench-homing/OUT

Reads OUT/runs/*/truth.jsonl and OUT/runs/*/state/events.jsonl (the fakes' files; the real
autopilots' runs record other truth fields). Heights are above the ground under the vehicle
(`z_u_m - ground_u_m`).
"""

from __future__ import annotations

import glob
import json
import math
import os
import sys
from typing import Iterator

LAND_MODES = ("AUTO.LAND", "LAND")


def rows(path: str) -> Iterator[dict]:
    with open(path) as f:
        for line in f:
            try:
                yield json.loads(line)
            except ValueError:
                continue  # a line cut by the run's end


def profile(run_dir: str) -> str:
    truth = list(rows(os.path.join(run_dir, "truth.jsonl")))
    land = [r for r in truth if r["mode"] in LAND_MODES]
    name = os.path.basename(run_dir)
    if not land:
        return f"{name:14s} no LAND"
    seg = [r for r in truth if r["t_s"] >= land[0]["t_s"]]

    def at(height_m: float) -> dict:
        return next((r for r in seg if r["z_u_m"] - r.get("ground_u_m", 0.0) <= height_m), seg[-1])

    def from_home(r: dict) -> float:
        return math.hypot(r["x_e_m"], r["y_n_m"])

    def est_err(r: dict) -> float:
        return math.hypot(r["x_e_m"] - r["est_x_e_m"], r["y_n_m"] - r["est_y_n_m"])

    touchdown = next((r for r in seg if r["landed_state"] == "ON_GROUND"), seg[-1])
    t10 = at(10.0)["t_s"]
    events = rows(os.path.join(run_dir, "state", "events.jsonl"))
    low_fixes = sum(1 for e in events if e.get("event") == "fix" and (e.get("autopilot_t_s") or 0.0) >= t10)
    return (f"{name:14s} {from_home(at(20.0)):7.2f} {from_home(at(10.0)):7.2f} {from_home(at(5.0)):7.2f} "
            f"{from_home(touchdown):9.2f}   {est_err(at(10.0)):9.2f} {est_err(touchdown):9.2f}   {low_fixes:5d}")


def main() -> int:
    if len(sys.argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    print("run            from home at 20 m  10 m   5 m  touchdown   est err 10 m  touchdown   fixes < 10 m")
    for d in sorted(glob.glob(os.path.join(sys.argv[1], "runs", "*"))):
        print(profile(d))
    return 0


if __name__ == "__main__":
    sys.exit(main())
