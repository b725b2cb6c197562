#!/usr/bin/env python3
"""Renders the ground-truth image sequences of `scripts/bench-vision` (and the small ones of
`tests/vision.rs`) with the SITL camera renderer, and writes `manifest.json` describing them.

Scenario kinds (each a directory with timestamps.csv, PNGs, camera.json and truth.jsonl):
  vo        a straight or curved leg: odometry drift against the truth
  map       a leg flown with GPS: becomes the keyframe map
  cross     a leg crossing a map leg at an angle: relocalization recall and error (with
            `light_min`: rendered with the sun moved that many minutes after the mapping)
  falsefix  a leg over ground the map does not cover, with the odometry prior moved onto a
            mapped leg and the gate opened: every fix is a false fix

With `--hard` the same scenarios are rendered in the hard world (issue 14): terrain relief
of +-30 m (every leg 30 m higher above the home datum, so that it clears the hills: 0-60 m
more above the ground than in the flat world), buildings and tree crowns at their height
(`--parallax`), wind on the vegetation (`--vegetation-noise 0.15`), and every crossing and
false-fix leg flown with the sun 60 minutes after the mapping (`--sun-later-min 60`).

Deterministic for a seed. Usage: vision_scenarios.py OUT_DIR [--quick] [--hard] [--rate-hz 15]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RENDERER = ROOT / "sitl" / "camera_renderer.py"
HARD_RELIEF_M = 30.0
HARD_VEGETATION_NOISE = 0.15
HARD_LIGHT_MIN = 60.0


def render(out: Path, rate_hz: float, seed: int, **leg) -> list:
    """Renders one generated leg into `out` (skipped if already complete). Returns the truth rows.

    Renders into a private temporary directory and renames it into place, so test processes
    running at the same time (nextest) never see, or write into, a half-rendered sequence."""
    key = json.dumps({"rate_hz": rate_hz, "seed": seed, "leg": leg}, sort_keys=True)

    def complete(d: Path) -> bool:
        return (d / ".done").exists() and (d / ".done").read_text() == key

    if not complete(out):
        tmp = out.with_name(f"{out.name}.tmp{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        args = [sys.executable, str(RENDERER), "--seed", str(seed), "--rate-hz", str(rate_hz),
                "--out", str(tmp), "--truth-out", str(tmp / "truth.jsonl"), "--png-compression", "1",
                "--log-level", "WARNING"]
        for k, v in leg.items():
            if v is None or v is False:
                continue
            flag = "--" + k.replace("_", "-")
            args += [flag] if v is True else [f"{flag}={v}"]
        subprocess.run(args, check=True, stdout=subprocess.DEVNULL)
        (tmp / ".done").write_text(key)
        if not complete(out):
            shutil.rmtree(out, ignore_errors=True)
            try:
                os.rename(tmp, out)
            except OSError:
                pass  # another process put a complete copy there first
        shutil.rmtree(tmp, ignore_errors=True)
    truth = out / "truth.jsonl"
    return [json.loads(line) for line in truth.read_text().splitlines() if line.strip()]


def point_along(rows: list[dict], s_m: float) -> tuple[float, float, float]:
    """Position and track heading (deg, clockwise from north) at path distance s_m."""
    acc = 0.0
    for a, b in zip(rows, rows[1:]):
        d = math.hypot(b["x_e_m"] - a["x_e_m"], b["y_n_m"] - a["y_n_m"])
        if acc + d >= s_m and d > 0:
            k = (s_m - acc) / d
            x = a["x_e_m"] + k * (b["x_e_m"] - a["x_e_m"])
            y = a["y_n_m"] + k * (b["y_n_m"] - a["y_n_m"])
            hdg = math.degrees(math.atan2(b["x_e_m"] - a["x_e_m"], b["y_n_m"] - a["y_n_m"]))
            return x, y, hdg
        acc += d
    raise ValueError("s_m beyond the leg")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--quick", action="store_true", help="tiny set for tests")
    ap.add_argument("--rate-hz", type=float, default=15.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--hard", action="store_true", help="the hard world (see the module's docstring)")
    ap.add_argument("--hard-parts", default="relief,parallax,wind,light",
                    help="with --hard: which of relief, parallax, wind, light (to measure them apart)")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    sc = []

    def add(kind: str, name: str, **extra) -> Path:
        d = out / name
        sc.append({"kind": kind, "name": name, "dir": str(d), **extra})
        return d

    if a.quick:
        vo = [dict(leg="straight", length_m=80, height_m=40, speed_m_s=8, heading_deg=90, start_over="residential")]
        map_legs = [dict(leg="straight", length_m=160, height_m=50, speed_m_s=10, heading_deg=90, start_over="residential")]
        crossings = [(0, 80.0, 90.0, 50.0, 10.0, 120.0)]
        false_legs = []
    else:
        vo = [
            dict(leg="straight", length_m=500, height_m=50, speed_m_s=8, heading_deg=90, start_over="residential"),
            dict(leg="curve", length_m=500, height_m=40, speed_m_s=10, heading_deg=0, turn_deg=90, start_over="industrial"),
            dict(leg="straight", length_m=500, height_m=80, speed_m_s=12, heading_deg=45, start_over="farmland"),
            dict(leg="curve", length_m=500, height_m=30, speed_m_s=6, heading_deg=200, turn_deg=-120, start_over="park"),
            dict(leg="straight", length_m=500, height_m=60, speed_m_s=10, heading_deg=150, start_over="grass"),
            dict(leg="curve", length_m=500, height_m=70, speed_m_s=7, heading_deg=300, turn_deg=60, start_over="meadow"),
        ]
        map_legs = [
            dict(leg="straight", length_m=600, height_m=50, speed_m_s=10, heading_deg=90, start_over="residential"),
            dict(leg="straight", length_m=300, height_m=50, speed_m_s=10, heading_deg=0, start_over="grass",
                 start_x_m=-1500, start_y_m=0),
        ]
        # (map leg, distance along it, crossing angle deg, height, speed, crossing leg length)
        crossings = [
            (0, 120.0, 90.0, 50.0, 10.0, 240.0),
            (0, 240.0, 60.0, 45.0, 8.0, 240.0),
            (0, 360.0, 30.0, 55.0, 10.0, 240.0),
            (0, 480.0, -60.0, 50.0, 12.0, 240.0),
            (1, 150.0, 90.0, 50.0, 8.0, 200.0),  # over the repetitive grass
        ]
        # (prior moved onto this map leg, a leg over unmapped ground)
        false_legs = [
            (1, dict(leg="straight", length_m=200, height_m=50, speed_m_s=8, heading_deg=0, start_over="grass",
                     start_x_m=1500, start_y_m=1500)),
            (0, dict(leg="straight", length_m=200, height_m=50, speed_m_s=10, heading_deg=90, start_over="farmland",
                     start_x_m=0, start_y_m=-1200)),
        ]

    if a.hard:
        parts = {p for p in a.hard_parts.split(",") if p}
        if not parts <= {"relief", "parallax", "wind", "light"}:
            ap.error(f"--hard-parts {a.hard_parts}: parts are relief, parallax, wind, light")
        world = {**(dict(relief_m=HARD_RELIEF_M) if "relief" in parts else {}),
                 **(dict(parallax=True) if "parallax" in parts else {}),
                 **(dict(vegetation_noise=HARD_VEGETATION_NOISE) if "wind" in parts else {})}
        sun = dict(sun_later_min=HARD_LIGHT_MIN) if "light" in parts else {}
        up = HARD_RELIEF_M  # every leg higher, whatever the parts (the same views with or without relief)
        vo = [{**leg, **world, "height_m": leg["height_m"] + up} for leg in vo]
        map_legs = [{**leg, **world, "height_m": leg["height_m"] + up} for leg in map_legs]
        crossings = [(mi, s, ang, h + up, v, length) for mi, s, ang, h, v, length in crossings]
        false_legs = [(mi, {**leg, **world, **sun, "height_m": leg["height_m"] + up}) for mi, leg in false_legs]
        later = dict(world, **sun)
    else:
        later = {}
    for i, leg in enumerate(vo):
        d = add("vo", f"vo{i}", leg=leg)
        render(d, a.rate_hz, a.seed, **leg)
    maps = []
    for i, leg in enumerate(map_legs):
        d = add("map", f"map{i}", leg=leg)
        maps.append(render(d, a.rate_hz, a.seed, **leg))
    def crossing_leg(i: int, crossing: tuple, **extra) -> dict:
        mi, s, ang, h, v, length = crossing
        x, y, hdg = point_along(maps[mi], s)
        heading = (hdg + ang) % 360.0
        hr = math.radians(heading)
        sx, sy = x - 0.5 * length * math.sin(hr), y - 0.5 * length * math.cos(hr)
        return dict(leg="straight", length_m=length, height_m=h, speed_m_s=v, heading_deg=round(heading, 3),
                    start_x_m=round(sx, 3), start_y_m=round(sy, 3), start_t_s=1000.0 + 100.0 * i, **extra)

    for i, c in enumerate(crossings):
        leg = crossing_leg(i, c, **later)
        d = add("cross", f"cross{i}", leg=leg, map=f"map{c[0]}", angle_deg=c[2], grass=(c[0] == 1))
        render(d, a.rate_hz, a.seed, **leg)
    # The same crossings of the built-up map with the sun moved as it does in 60 and 90
    # minutes (sitl/camera/sun.py): shadows turned 26 / 39 degrees, a homing long after the
    # mapping. Reported apart from the crossings above (`light` in the bench's JSON).
    for minutes in ([] if a.quick or a.hard else [60, 90]):
        for i, c in enumerate(c for c in crossings if c[0] == 0):
            leg = crossing_leg(i, c, sun_later_min=minutes)
            d = add("cross", f"light{minutes}_{i}", leg=leg, map=f"map{c[0]}", angle_deg=c[2], grass=False,
                    light_min=minutes)
            render(d, a.rate_hz, a.seed, **leg)
    for i, (mi, leg) in enumerate(false_legs):
        rows = render(out / f"false{i}", a.rate_hz, a.seed, **leg)
        # The prior starts on the map leg's middle, heading the same way as the query leg.
        mx, my, _ = point_along(maps[mi], 0.5 * sum(
            math.hypot(b["x_e_m"] - p["x_e_m"], b["y_n_m"] - p["y_n_m"]) for p, b in zip(maps[mi], maps[mi][1:])))
        add("falsefix", f"false{i}", leg=leg, map=f"map{mi}",
            prior_offset_m=[mx - rows[len(rows) // 2]["x_e_m"], my - rows[len(rows) // 2]["y_n_m"]])
    tmp = out / f"manifest.json.tmp{os.getpid()}"
    tmp.write_text(json.dumps({"rate_hz": a.rate_hz, "seed": a.seed, "hard": a.hard, "scenarios": sc}, indent=1))
    os.replace(tmp, out / "manifest.json")
    print(json.dumps({"event": "scenarios", "dir": str(out), "count": len(sc)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
