#!/usr/bin/env python3
"""A one-hour flight record made from a real one, and the time `homeward inspect` takes on it.

The recorded demo flight (tests/data/demo-record, 106 s of the SITL demo at the daemon's
default rates) is repeated back to back, every time stamp shifted, until the record spans
an hour: every file keeps its rate per second of flight. Prints the record's size per hour
(MiB, by file) and the wall time of `inspect` (summary) and `inspect --html` (best of 3).

    python3 benches/record_hour.py [--bin target/release/homeward] [--hours 1] [--keep DIR]
"""

import argparse
import json
import os
import shutil
import struct
import subprocess
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "tests" / "data" / "demo-record"
LINE_FILES = ["events.jsonl", "keyframes.jsonl", "estimates.jsonl", "fixes.jsonl", "plans.jsonl", "setpoints.jsonl"]


def span_s(demo: Path) -> float:
    ts = [json.loads(l)["t_s"] for l in open(demo / "events.jsonl") if l.strip()]
    return max(ts) - min(ts)


def shift_line(v: dict, dt: float) -> dict:
    for k in ("t_s", "time_s", "wall_s", "autopilot_t_s"):
        if isinstance(v.get(k), (int, float)):
            v[k] += dt
    return v


def tlog_records(b: bytes):
    at = 0
    while at + 10 <= len(b):
        n = b[at + 9]
        sig = 13 if b[at + 10] & 1 else 0
        end = at + 8 + 10 + n + 2 + sig
        yield b[at : at + 8], b[at + 8 : end]
        at = end


def build(out: Path, hours: float) -> float:
    span = span_s(DEMO)
    reps = max(1, round(hours * 3600 / span))
    out.mkdir(parents=True, exist_ok=True)
    for f in ("record.json", "summary.json"):
        shutil.copy(DEMO / f, out / f)
    for name in LINE_FILES:
        rows = [json.loads(l) for l in open(DEMO / name) if l.strip()]
        with open(out / name, "w") as w:
            for i in range(reps):
                for r in rows:
                    w.write(json.dumps(shift_line(dict(r), i * span)) + "\n")
    recs = list(tlog_records((DEMO / "telemetry.tlog").read_bytes()))
    with open(out / "telemetry.tlog", "wb") as w:
        for i in range(reps):
            dus = int(i * span * 1e6)
            for ts, frame in recs:
                w.write(struct.pack(">Q", struct.unpack(">Q", ts)[0] + dus))
                w.write(frame)
    return reps * span


def best_of(cmd, n=3) -> float:
    best = float("inf")
    for _ in range(n):
        t = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        best = min(best, time.perf_counter() - t)
    return best


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", default=os.environ.get("HOMEWARD_BIN", str(ROOT / "target" / "release" / "homeward")))
    ap.add_argument("--hours", type=float, default=1.0)
    ap.add_argument("--keep", type=Path)
    a = ap.parse_args()
    d = a.keep or Path(tempfile.mkdtemp(prefix="homeward-hour-"))
    flown_s = build(d, a.hours)
    per_h = 3600 / flown_s
    sizes = {p.name: p.stat().st_size for p in d.iterdir()}
    total = sum(sizes.values())
    print(f"record of {flown_s:.0f} s made from {DEMO.name} ({span_s(DEMO):.1f} s) in {d}")
    print(f"size per hour: {total * per_h / 2**20:.1f} MiB")
    for k, v in sorted(sizes.items(), key=lambda kv: -kv[1]):
        print(f"  {k:<18} {v * per_h / 2**20:7.2f} MiB/h")
    html = d.parent / (d.name + ".html")
    print(f"inspect (summary):  {best_of([a.bin, 'inspect', str(d)]):.2f} s (best of 3)")
    print(f"inspect --html:     {best_of([a.bin, 'inspect', str(d), '--html', str(html)]):.2f} s (best of 3), {html.stat().st_size / 2**20:.1f} MiB")
    if not a.keep:
        shutil.rmtree(d)
        html.unlink()


if __name__ == "__main__":
    main()
