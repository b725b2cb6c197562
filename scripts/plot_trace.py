#!/usr/bin/env python3
"""Draws a study graph and its flights from `homeward study --trace-graph I` JSON.

Usage: homeward study ... --trace-graph 189 | python3 scripts/plot_trace.py OUT.png [TITLE]
Needs matplotlib (not part of the test set-up: `pip install matplotlib`).
"""
import json
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main() -> None:
    out = sys.argv[1]
    title = sys.argv[2] if len(sys.argv) > 2 else ""
    data = json.loads(sys.stdin.readline())
    kf = data["keyframes"]
    fig, ax = plt.subplots(figsize=(6, 6), dpi=110)
    ax.plot([p[0] for p in kf], [p[1] for p in kf], "-", color="black", lw=1.6, label="mapped path")
    for i, p in enumerate(kf):
        ax.annotate(str(i), p, fontsize=7, color="gray", xytext=(3, 3), textcoords="offset points")
    goal, start = kf[0], kf[-1]
    ax.plot([start[0], goal[0]], [start[1], goal[1]], ":", color="gray", lw=1, label="direct")
    for k, f in enumerate(data["flights"]):
        pts = f["points"]
        ax.plot([p[0] for p in pts], [p[1] for p in pts], "-", lw=0.8, alpha=0.6,
                color=plt.cm.viridis(k / max(1, len(data["flights"]) - 1)),
                label="flights" if k == 0 else None)
    ax.plot(*goal, "*", color="green", ms=14, label="goal (take-off)")
    ax.plot(*start, "o", color="red", ms=7, label="GPS loss")
    dists = [f["dist_m"] for f in data["flights"] if f["dist_m"] is not None]
    ratio = sum(dists) / len(dists) / data["direct_m"] if dists else float("nan")
    ax.set_title(f"{title}\ngraph {data['graph']} (seed {data['seed']}), {data['strategy']}, "
                 f"ratio over {len(dists)} flights {ratio:.2f}", fontsize=9)
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(out)


if __name__ == "__main__":
    main()
