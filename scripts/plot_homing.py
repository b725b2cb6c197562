#!/usr/bin/env python3
"""Draws bench-homing runs: the mission flown (grey), the keyframe map the daemon recorded
(black), the planner's predicted line-model homing (blue, dashed), the true homing track
(red), the daemon's estimate (orange dots), the relocalization fixes (green) and where each
leg started.

    python3 scripts/plot_homing.py OUT_DIR [--worst N] [--runs AUTOPILOT-RUN ...] [--from DIR] [--dpi D]

Reads DIR/runs.jsonl of `scripts/bench-homing --out DIR` (default target/bench-homing) and
each run's files; writes OUT_DIR/homing-AUTOPILOT-RUN.png (matplotlib), or .svg when
matplotlib is not installed. --worst N draws the N runs with the highest flown / predicted.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "sitl"))
import homing_bench as hb  # noqa: E402
from homing_run import read_jsonl as _jsonl  # noqa: E402


def layers(row: dict) -> tuple[dict[str, list], list[tuple[str, tuple[float, float]]]]:
    """Polylines and labelled points of one run."""
    wd = Path(row["workdir"])
    truth = _jsonl(wd / "truth.jsonl")
    events = _jsonl(wd / "state" / "events.jsonl")
    d = row.get("detail") or {}
    c, land = d.get("control_s"), d.get("land_s")
    end = land if land is not None else math.inf
    pts = hb.read_map(wd / "state")
    lines = {
        "mission": [(r["x_e_m"], r["y_n_m"]) for r in truth if c is None or r["t_s"] <= c],
        "map": pts,
        "predicted": [tuple(p) for p in (d.get("predicted_trace") or [])],
        "homing": [(r["x_e_m"], r["y_n_m"]) for r in truth if c is not None and c <= r["t_s"] <= end + 30],
        "estimate": [tuple(e["position"]) for e in events if e.get("event") == "setpoint"],
        "fixes": [tuple(e["position"]) for e in events if e.get("event") == "fix"],
    }
    marks = [(f"{e['kind']} ({e.get('case')})", tuple(e["from"])) for e in events if e.get("event") == "leg"]
    return lines, marks


def title(row: dict) -> str:
    f = lambda v, p=".2f": "n/a" if v is None else format(v, p)  # noqa: E731
    return (f"{row['autopilot']} run {row['run']} ({row['family']}, seed {row['seed']}, {row['height_m']} m, "
            f"wind {row['wind_m_s']} m/s)\nflown/direct {f(row.get('ratio'), '.3f')}, predicted "
            f"{f(row.get('predicted_ratio'), '.3f')}, home {f(row.get('home_err_m'))} m"
            f"{'' if row['success'] else chr(10) + 'FAILED: ' + _wrap(str(row.get('failure')))}")


def _wrap(text: str, width: int = 90) -> str:
    """`text` broken into lines of at most about `width` characters (a failure reason in a
    title is longer than the figure is wide)."""
    lines, cur = [], ""
    for w in text.split():
        if cur and len(cur) + 1 + len(w) > width:
            lines.append(cur)
            cur = w
        else:
            cur = f"{cur} {w}" if cur else w
    return "\n".join(lines + [cur])


def draw_png(row: dict, out: Path, dpi: int = 110) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lines, marks = layers(row)
    fig, ax = plt.subplots(figsize=(7, 7), dpi=dpi)
    style = {"mission": ("-", "0.75", 1.0, "mission (truth)"), "map": ("-", "black", 1.4, "keyframe map"),
             "predicted": ("--", "tab:blue", 1.6, "planner's prediction"),
             "homing": ("-", "tab:red", 1.6, "homing (truth)")}
    for k, (ls, col, lw, lab) in style.items():
        p = lines[k]
        if len(p) > 1:
            ax.plot([x for x, _ in p], [y for _, y in p], ls, color=col, lw=lw, label=lab)
    for k, col, ms, lab in (("estimate", "tab:orange", 2, "daemon's estimate"), ("fixes", "tab:green", 3, "fixes")):
        p = lines[k]
        if p:
            ax.plot([x for x, _ in p], [y for _, y in p], ".", color=col, ms=ms, label=lab)
    for i, (lab, p) in enumerate(marks):
        ax.plot(*p, "^", color="purple", ms=6)
        ax.annotate(f"{i + 1} {lab}", p, fontsize=7, color="purple", xytext=(4, 4), textcoords="offset points")
    ax.plot(0, 0, "*", color="green", ms=14, label="home")
    ax.set_title(title(row), fontsize=8)
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    path = out / f"homing-{row['autopilot']}-{row['run']:03d}.png"
    fig.savefig(path)
    plt.close(fig)
    return path


def draw_svg(row: dict, out: Path, dpi: int = 110) -> Path:
    lines, marks = layers(row)
    allp = [p for v in lines.values() for p in v] + [(0.0, 0.0)]
    x0, x1 = min(p[0] for p in allp) - 10, max(p[0] for p in allp) + 10
    y0, y1 = min(p[1] for p in allp) - 10, max(p[1] for p in allp) + 10
    s = 600.0 / max(x1 - x0, y1 - y0)

    def xy(p: tuple[float, float]) -> str:
        return f"{(p[0] - x0) * s:.1f},{(y1 - p[1]) * s:.1f}"

    colours = {"mission": "#bbb", "map": "#000", "predicted": "#1f77b4", "homing": "#d62728"}
    body = [f'<polyline fill="none" stroke="{col}" stroke-width="1.5" points="{" ".join(xy(p) for p in lines[k])}"/>'
            for k, col in colours.items() if len(lines[k]) > 1]
    body += [f'<circle cx="{xy(p).split(",")[0]}" cy="{xy(p).split(",")[1]}" r="1.5" fill="#2ca02c"/>'
             for p in lines["fixes"]]
    body += [f'<text x="{xy(p).split(",")[0]}" y="{xy(p).split(",")[1]}" font-size="9" fill="purple">{i + 1} {lab}</text>'
             for i, (lab, p) in enumerate(marks)]
    t = title(row).replace("&", "and").replace("<", "").split("\n")
    body += [f'<text x="5" y="{12 + 12 * i}" font-size="10">{line}</text>' for i, line in enumerate(t)]
    path = out / f"homing-{row['autopilot']}-{row['run']:03d}.svg"
    path.write_text(f'<svg xmlns="http://www.w3.org/2000/svg" width="620" height="{(y1 - y0) * s + 20:.0f}">'
                    + "".join(body) + "</svg>\n")
    return path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", type=Path)
    ap.add_argument("--from", dest="src", type=Path, default=REPO / "target" / "bench-homing")
    ap.add_argument("--worst", type=int, default=0)
    ap.add_argument("--runs", nargs="*", default=[], help="AUTOPILOT-RUN, e.g. px4-3")
    ap.add_argument("--dpi", type=int, default=110, help="PNG resolution (7 x 7 inches; 70 for docs/img)")
    args = ap.parse_args()
    rows = [json.loads(line) for line in (args.src / "runs.jsonl").read_text().splitlines() if line.strip()]
    chosen = [r for r in rows if f"{r['autopilot']}-{r['run']}" in args.runs]
    ranked = sorted(rows, key=lambda r: -(r.get("flown_over_predicted") or (99 if not r["success"] else 0)))
    chosen += [r for r in ranked[: args.worst] if r not in chosen]
    args.out.mkdir(parents=True, exist_ok=True)
    try:
        import matplotlib  # noqa: F401
        draw = draw_png
    except ImportError:
        draw = draw_svg
    for r in chosen:
        print(draw(r, args.out, args.dpi))
    return 0


if __name__ == "__main__":
    sys.exit(main())
