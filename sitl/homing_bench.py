"""Fleet benchmark of the homing (issue 15): seeded missions, the planner's prediction for the
map the daemon recorded, and what the vehicle lost against it.

Used by ``scripts/bench-homing`` (the command line) and its test. Pieces:

* :func:`mission` draws one seeded mission of a family users fly (lawnmower survey, waypoint
  polygon, out-and-back, orbit/inspection, long straight transit): waypoints, height 25-60 m,
  wind 0-6 m/s, and the GPS cut at a random point of the mission (at least
  :data:`MIN_CUT_HOME_M` from home).
* :class:`Predictor` flies the recorded keyframe map (``STATE_DIR/map.jsonl``) from the
  takeover point the way ``homeward study`` flies its graphs (the line model): legs asked
  from ``homeward plan``, follow legs flown exactly, shortcuts flown with a constant heading
  error until they first cross a mapped segment, where the planner is asked again.
* :func:`analyse` measures a flown homing against the truth: per leg the distance flown and
  where it went, the turns at leg starts, the follow legs' cross-track error, how far
  shortcuts flew past the mapped path before the fix that ended them, the wait over home.

Frames: home ENU metres (x east, y north), as the daemon's map and the fakes' truth.
"""

from __future__ import annotations

import json
import math
import random
import subprocess
from pathlib import Path
from typing import Any, Iterable, Optional

Pt = tuple[float, float]

FAMILIES = ("lawnmower", "polygon", "out-and-back", "orbit", "transit")
CRUISE_M_S = 8.0
"""Mission speed of the fakes (cruise_speed_m_s) and the daemon's homing speed in the bench."""
MIN_CUT_HOME_M = 50.0
"""A cut nearer home than this is redrawn: a 10 m homing is braking, not planning."""
CLIMB_M_S = 3.0
"""Take-off climb of the bench's fakes (their vehicle's climb limit), to keep runs short."""
DESCENT_M_S = 2.5
"""Descent above 10 m of the bench's fakes (PX4 and ArduPilot default 1.0-1.5 m/s): a 60 m
landing at the defaults takes a minute of the two a run lasts."""


# ----------------------------------------------------------------------------- missions

def _rot(p: Pt, th: float) -> Pt:
    """`p` turned by `th` (radians, counter-clockwise)."""
    c, s = math.cos(th), math.sin(th)
    return (c * p[0] - s * p[1], s * p[0] + c * p[1])


def _add(a: Pt, b: Pt) -> Pt:
    return (a[0] + b[0], a[1] + b[1])


def _polar(r: float, th: float) -> Pt:
    return (r * math.cos(th), r * math.sin(th))


def _waypoints(family: str, rng: random.Random) -> list[Pt]:
    th = rng.uniform(0, 2 * math.pi)
    if family == "lawnmower":
        corner = _polar(rng.uniform(30, 60), rng.uniform(0, 2 * math.pi))
        length, spacing, rows = rng.uniform(70, 100), rng.uniform(20, 30), 3
        pts = []
        for i in range(rows):
            a, b = (0.0, i * spacing), (length, i * spacing)
            pts += [a, b] if i % 2 == 0 else [b, a]
        return [_add(corner, _rot(p, th)) for p in pts]
    if family == "polygon":
        centre = _polar(rng.uniform(50, 90), th)
        n = rng.randint(4, 6)
        angles = sorted(rng.uniform(0, 2 * math.pi) for _ in range(n))
        pts = [_add(centre, _polar(rng.uniform(40, 70), a)) for a in angles]
        return pts + [pts[0]]
    if family == "out-and-back":
        out, off = rng.uniform(150, 220), rng.uniform(0, 15) * rng.choice((-1, 1))
        back = out * rng.uniform(0.3, 0.6)
        return [_rot(p, th) for p in [(out, 0.0), (out, off), (back, off)]]
    if family == "orbit":
        centre = _polar(rng.uniform(70, 110), th)
        r, n, turns = rng.uniform(25, 45), 12, 1.25
        a0 = th + math.pi  # enter on the side facing home
        sign = rng.choice((-1, 1))
        return [_add(centre, _polar(r, a0 + sign * 2 * math.pi * k / n)) for k in range(int(n * turns) + 1)]
    if family == "transit":
        length, dog = rng.uniform(280, 400), rng.uniform(-30, 30)
        return [_rot(p, th) for p in [(0.5 * length, dog), (length, 0.0)]]
    raise ValueError(f"unknown family {family!r}; known: {', '.join(FAMILIES)}")


def _along(pts: list[Pt], t_s: float, speed: float, turn_s: float) -> tuple[Pt, int]:
    """Where a mission from home through `pts` is `t_s` after its start (constant speed, a
    `turn_s` stop at each waypoint), and the index of the waypoint it flies towards."""
    at = (0.0, 0.0)
    for i, p in enumerate(pts):
        leg_s = math.dist(at, p) / speed
        if t_s <= leg_s:
            w = t_s / leg_s if leg_s > 0 else 1.0
            return (at[0] + w * (p[0] - at[0]), at[1] + w * (p[1] - at[1])), i
        t_s -= leg_s + turn_s
        at = p
        if t_s < 0:
            return at, i
    return at, len(pts)


def mission(seed: int, family: Optional[str] = None) -> dict:
    """One seeded mission: ``family, seed, waypoints, height_m, wind_m_s, wind_from_deg,
    mission_s, cut_mission_s`` (seconds after the mission starts), ``cut_planned`` (where the
    cut falls by the constant-speed model) and ``cut_wp`` (the waypoint flown towards then,
    0 = the first)."""
    rng = random.Random(seed)
    family = family or FAMILIES[seed % len(FAMILIES)]
    pts = _waypoints(family, rng)
    height = round(rng.uniform(25, 60), 1)
    wind = round(rng.uniform(0, 6), 2)
    wind_dir = rng.uniform(0, 360)
    turn_s = 2.0
    total_s = sum(math.dist(a, b) for a, b in zip([(0.0, 0.0)] + pts, pts)) / CRUISE_M_S + turn_s * len(pts)
    for _ in range(50):
        cut_s = rng.uniform(0.3, 1.0) * total_s
        cut_at, wp = _along(pts, cut_s, CRUISE_M_S, turn_s)
        if math.hypot(*cut_at) >= MIN_CUT_HOME_M:
            break
    return {"family": family, "seed": seed, "waypoints": [[round(x, 2), round(y, 2)] for x, y in pts],
            "height_m": height, "wind_m_s": wind, "wind_to_deg": round(wind_dir, 1), "mission_s": total_s,
            "cut_mission_s": cut_s, "cut_planned": [cut_at[0], cut_at[1]], "cut_wp": wp}


def fake_scenario(m: dict) -> dict:
    """The fake autopilot's scenario for mission `m`: arm at 1 s, take off, fly the mission at
    8 m/s in the wind, GPS fix dropped at the cut."""
    takeoff_s = 1.0 + m["height_m"] / CLIMB_M_S + 3.0
    wind_to = math.radians(m["wind_to_deg"])
    e, n = m["wind_m_s"] * math.sin(wind_to), m["wind_m_s"] * math.cos(wind_to)
    return {
        "description": f"bench-homing {m['family']} seed {m['seed']}",
        "takeoff_alt_m": m["height_m"],
        "cruise_speed_m_s": CRUISE_M_S,
        "wind": {"e_m_s": round(e, 3), "n_m_s": round(n, 3), "gust_std_m_s": round(0.15 * m["wind_m_s"], 3),
                 "gust_tau_s": 3},
        "auto": {"arm_at_s": 1, "takeoff": True, "mission": True},
        "mission": [{"e_m": x, "n_m": y} for x, y in m["waypoints"]],
        "events": [{"t_s": round(takeoff_s + m["cut_mission_s"], 2), "event": "gps_fail", "kind": "fix_drop"}],
        "vehicle": {"max_descent_m_s": DESCENT_M_S},
        "px4": {"tko_speed_m_s": CLIMB_M_S, "land_speed_high_m_s": DESCENT_M_S},
        "ardupilot": {"takeoff_speed_m_s": CLIMB_M_S, "land_speed_high_m_s": DESCENT_M_S},
    }


# ------------------------------------------------------------------------ the recorded map

def read_map(state_dir: Path, package: Optional[bool] = None) -> list[Pt]:
    """The daemon's keyframes as the planner gets them: home first, then each keyframe's
    horizontal ENU position (duplicates within 1 mm dropped, as
    ``KeyframeMap::planner_points`` does).

    Read with the ``homeward`` Python package (``homeward.Flight(state_dir).keyframes``: the
    latest flight record's map, which holds a map loaded after a restart too) when it is
    installed and the state directory has a flight record; otherwise (the package is not
    installed: ``scripts/test.sh`` builds it after the SITL tests; ``package=False``; a run
    without a record) from ``map.jsonl`` by hand (a header line, then one JSON keyframe per
    line with a tab and a checksum after it). Both give the same points, to 1e-9 m
    (``tests/python/test_tlog.py``)."""
    if package is not False and (Path(state_dir) / "flights").is_dir():
        try:
            import homeward  # type: ignore[import-not-found]
        except ImportError:
            if package:
                raise
        else:
            return _planner_points((e, n) for e, n, *_ in homeward.Flight(state_dir).keyframes.tolist())
    path = Path(state_dir) / "map.jsonl"
    if not path.exists():
        return [(0.0, 0.0)]
    keyframes = []
    for line in path.read_text().splitlines():
        try:
            k = json.loads(line.split("\t", 1)[0])
        except json.JSONDecodeError:
            continue
        if "enu" in k:
            keyframes.append((k["enu"]["east_m"], k["enu"]["north_m"]))
    return _planner_points(keyframes)


def _planner_points(keyframes: Iterable[Pt]) -> list[Pt]:
    pts: list[Pt] = [(0.0, 0.0)]
    for p in keyframes:
        if math.dist(pts[-1], p) > 1e-3:
            pts.append((float(p[0]), float(p[1])))
    return pts


# --------------------------------------------------------------------- the line-model flight

def _cross(a: Pt, b: Pt) -> float:
    return a[0] * b[1] - a[1] * b[0]


def _sub(a: Pt, b: Pt) -> Pt:
    return (a[0] - b[0], a[1] - b[1])


def seg_dist(p: Pt, a: Pt, b: Pt) -> tuple[float, Pt, float]:
    """Distance from `p` to segment `a`-`b`, the closest point and its parameter."""
    ab = _sub(b, a)
    L2 = ab[0] ** 2 + ab[1] ** 2
    t = 0.0 if L2 < 1e-12 else max(0.0, min(1.0, ((p[0] - a[0]) * ab[0] + (p[1] - a[1]) * ab[1]) / L2))
    q = (a[0] + t * ab[0], a[1] + t * ab[1])
    return math.dist(p, q), q, t


def first_crossing(pts: list[Pt], p: Pt, u: Pt, eps: float = 1e-6) -> Optional[tuple[float, int, Pt]]:
    """Where the ray `p + t u` (t > 0) first crosses a mapped segment, ignoring segments
    through `p` (the one it starts on): (t, segment, point), as the study's line model."""
    best = None
    for j in range(len(pts) - 1):
        a, b = pts[j], pts[j + 1]
        if seg_dist(p, a, b)[0] <= eps:
            continue
        r = _sub(b, a)
        den = _cross(u, r)
        if abs(den) < 1e-12:
            continue
        ap = _sub(a, p)
        t, s = _cross(ap, r) / den, _cross(ap, u) / den
        if t > eps and -1e-9 <= s <= 1 + 1e-9 and (best is None or t < best[0]):
            best = (t, j, (p[0] + t * u[0], p[1] + t * u[1]))
    return best


def edge_of(pts: list[Pt], p: Pt) -> int:
    """The first mapped segment `p` lies on (the nearest one)."""
    return min(range(len(pts) - 1), key=lambda j: seg_dist(p, pts[j], pts[j + 1])[0])


class Predictor:
    """``homeward plan`` as a persistent process; flies maps in the line model."""

    def __init__(self, binary: Path, alpha_deg: float = 10.0, strategy: str = "homeward") -> None:
        self.alpha_deg, self.strategy = alpha_deg, strategy
        self.proc = subprocess.Popen([str(binary), "plan"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.DEVNULL, text=True, bufsize=1)
        self.requests = 0

    def ask(self, req: dict) -> dict:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        req = {"alpha_deg": self.alpha_deg, "strategy": self.strategy, **req}
        self.proc.stdin.write(json.dumps(req) + "\n")
        self.proc.stdin.flush()
        self.requests += 1
        return json.loads(self.proc.stdout.readline())

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.close()  # type: ignore[union-attr]
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()

    def fly(self, points: list[Pt], start: Pt, errors_rad: Optional[list[float]] = None,
            max_legs: int = 100) -> dict:
        """One line-model homing over `points` (home first) from `start`, joined to the last
        keyframe as the daemon's first plan has it. Shortcut `i` is flown with heading error
        ``errors_rad[i]`` (0 when absent). Returns ``dist_m, legs, shortcuts, trace`` and
        ``error`` (None, or why the flight did not reach home)."""
        pts = list(points)
        if math.dist(pts[-1], start) > 1e-9:
            pts.append(start)
        pos, trace = start, [start]
        out: dict[str, Any] = {"dist_m": 0.0, "legs": 0, "shortcuts": 0, "trace": trace, "error": None, "cases": []}
        req: dict[str, Any] = {"keyframes": [list(p) for p in points], "position": list(start)}
        while out["legs"] < max_legs:
            ans = self.ask(req)
            if "error" in ans:
                out["error"] = f"planner: {ans['error']}"
                return out
            out["cases"].append(ans.get("case"))
            leg, direction = ans["leg"], None
            if leg == "arrived":
                return out
            out["legs"] += 1
            if leg == "follow":
                for w in ans["waypoints"]:
                    out["dist_m"] += math.dist(pos, w)
                    pos = (w[0], w[1])
                    trace.append(pos)
                if math.dist(pos, pts[0]) <= 1e-6:
                    return out
                direction = ans.get("then_direction")
                if direction is None:
                    req = {"keyframes": [list(p) for p in pts], "position": list(pos), "edge": edge_of(pts, pos)}
                    continue
            else:
                direction = ans["direction"]
                if "origin" in ans:
                    pos = tuple(ans["origin"])
            err = errors_rad[out["shortcuts"]] if errors_rad and out["shortcuts"] < len(errors_rad) else 0.0
            u = _rot((direction[0], direction[1]), -err)
            c = first_crossing(pts, pos, u)
            out["shortcuts"] += 1
            if c is None:
                out["error"] = "shortcut missed the map"
                return out
            t, j, q = c
            out["dist_m"] += t
            pos = q
            trace.append(pos)
            req = {"keyframes": [list(p) for p in pts], "position": list(pos), "edge": j}
        out["error"] = "no convergence"
        return out

    def predict(self, points: list[Pt], start: Pt, flights: int = 30, seed: int = 0) -> dict:
        """The planner's prediction: the line-model flight without heading error, and the
        study's yardstick (the mean over `flights` flights, each shortcut's constant heading
        error uniform in [-alpha, alpha]). Ratios are over the straight line `start`-home."""
        direct = math.hypot(*start)
        ideal = self.fly(points, start)
        rng = random.Random(seed)
        a = math.radians(self.alpha_deg)
        dists, missed = [], 0
        for _ in range(flights):
            f = self.fly(points, start, [rng.uniform(-a, a) for _ in range(100)])
            if f["error"] is None:
                dists.append(f["dist_m"])
            else:
                missed += 1
        mean = sum(dists) / len(dists) if dists else None
        return {
            "predicted_m": ideal["dist_m"] if ideal["error"] is None else None,
            "predicted_ratio": ideal["dist_m"] / direct if ideal["error"] is None and direct > 0 else None,
            "predicted_legs": ideal["legs"],
            "predicted_cases": ideal["cases"],
            "predicted_error": ideal["error"],
            "predicted_trace": ideal["trace"],
            "predicted_study_ratio": mean / direct if mean is not None and direct > 0 else None,
            "predicted_study_missed": missed,
        }


# ------------------------------------------------------------------------------ the analysis

def _quantile(xs: list[float], q: float) -> Optional[float]:
    """Linear-interpolation quantile (numpy's default); None for no data."""
    xs = sorted(x for x in xs if x is not None)
    if not xs:
        return None
    k = (len(xs) - 1) * q
    lo = math.floor(k)
    hi = min(lo + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (k - lo)


def quantiles(xs: list[Optional[float]]) -> dict:
    vals = [x for x in xs if x is not None]
    return {"p50": _quantile(vals, 0.5), "p95": _quantile(vals, 0.95), "max": max(vals) if vals else None}


def clock_offset_s(events: list[dict]) -> float:
    """Daemon event time minus autopilot (truth) time: the smallest difference over the fixes,
    which name both (the least-delayed fix is nearest to the frame it was taken from)."""
    d = [e["t_s"] - e["autopilot_t_s"] for e in events
         if e.get("event") == "fix" and e.get("autopilot_t_s") is not None and e.get("t_s") is not None]
    return min(d) if d else 0.0


def _path_m(rec: list[dict]) -> float:
    return sum(math.hypot(b["x_e_m"] - a["x_e_m"], b["y_n_m"] - a["y_n_m"]) for a, b in zip(rec, rec[1:]))


def _xy(r: dict) -> Pt:
    return (r["x_e_m"], r["y_n_m"])


def _vel(r: dict) -> Optional[Pt]:
    for ke, kn in (("vel_e_m_s", "vel_n_m_s"), ("ve_m_s", "vn_m_s")):
        if r.get(ke) is not None and r.get(kn) is not None:
            return (r[ke], r[kn])
    return None


def _angle_deg(a: Pt, b: Pt) -> Optional[float]:
    na, nb = math.hypot(*a), math.hypot(*b)
    if na < 1e-6 or nb < 1e-6:
        return None
    c = max(-1.0, min(1.0, (a[0] * b[0] + a[1] * b[1]) / (na * nb)))
    return math.degrees(math.acos(c))


def analyse(events: list[dict], truth: list[dict], points: list[Pt], control_s: Optional[float],
            land_s: Optional[float]) -> dict:
    """Where the metres of a flown homing went, from the daemon's events (its legs, fixes and
    setpoints) and the truth between the takeover (`control_s`) and the hand-back to a landing
    mode (`land_s`), both on the truth's clock. Keys: ``legs`` (one dict per leg: kind, case,
    start/end time, true distance flown, chord, turn), ``commanded_m`` (the route the daemon
    commanded, by its estimate), ``turn_loss_m`` (at leg starts, until the true velocity is
    within 20 degrees of the setpoint's: the distance flown less the progress along the
    setpoint), ``first_turn_loss_m`` and ``first_turn_m/s`` (the takeover's turn),
    ``shortcut_past_map_m`` (flown on shortcuts past the first true crossing of the mapped path
    before the fix that ended them), ``follow_xtrack_m_max`` (true cross-track error from the
    followed waypoints), ``settle_m`` and ``settle_s`` (over home until the hand-back),
    ``detour_*_m`` (per leg the distance flown less the progress made towards home, summed
    for the first leg, later shortcuts, join legs, follow legs and the wait over home: they add
    up to flown less straight), ``no_fix_s_max`` (longest time without a fix while homing), ``estimate_err_m_p50/max``
    (the daemon's estimate at its logged setpoints against the truth)."""
    if control_s is None or land_s is None:
        return {}
    off = clock_offset_s(events)
    seg = [r for r in truth if control_s <= r["t_s"] <= land_s]
    if len(seg) < 2:
        return {}

    def at(t: float) -> list[dict]:
        return [r for r in seg if r["t_s"] >= t]

    legs_ev = [e for e in events if e.get("event") == "leg"]
    over = next((e for e in events if e.get("event") == "over_home"), None)
    t_over = over["t_s"] - off if over else land_s
    bounds = [max(control_s, e["t_s"] - off) for e in legs_ev] + [t_over]
    setpoints = [(e["t_s"] - off, tuple(e["vel_m_s"]), tuple(e["position"])) for e in events
                 if e.get("event") == "setpoint" and e.get("t_s") is not None]
    legs = []
    turn_total = 0.0
    for i, e in enumerate(legs_ev):
        t0, t1 = bounds[i], bounds[i + 1]
        rec = [r for r in seg if t0 <= r["t_s"] <= t1]
        if len(rec) < 2:
            legs.append({"kind": e["kind"], "case": e.get("case"), "t0": t0, "t1": t1, "flown_m": 0.0})
            continue
        flown = _path_m(rec)
        chord = math.dist(_xy(rec[0]), _xy(rec[-1]))
        # The turn: from the leg's start until the true velocity points within 20 degrees of
        # the setpoint's (setpoints logged every 0.5 s; the one in force).
        # Its loss: the distance flown then less the progress made along the setpoint's direction.
        turn_m, turn_s, turn_end, sp = 0.0, 0.0, rec[0], None
        for a, b in zip(rec, rec[1:]):
            sp = next((s for s in reversed(setpoints) if s[0] <= a["t_s"]), None)
            v = _vel(a)
            ang = _angle_deg(v, sp[1]) if v is not None and sp is not None else None
            if ang is not None and ang <= 20.0 and math.hypot(*v) >= 0.7 * math.hypot(*sp[1]):
                break
            turn_m += math.dist(_xy(a), _xy(b))
            turn_s, turn_end = b["t_s"] - t0, b
        turn_loss = 0.0
        if turn_m > 0 and sp is not None and math.hypot(*sp[1]) > 1e-6:
            d = _sub(_xy(turn_end), _xy(rec[0]))
            n = math.hypot(*sp[1])
            turn_loss = turn_m - max(0.0, (d[0] * sp[1][0] + d[1] * sp[1][1]) / n)
        turn_total += turn_loss
        leg = {"kind": e["kind"], "case": e.get("case"), "t0": t0, "t1": t1, "flown_m": flown, "chord_m": chord,
               "turn_m": turn_m, "turn_s": turn_s, "turn_loss_m": turn_loss, "from_est": e.get("from"), "from_true": list(_xy(rec[0])),
               "end_true": list(_xy(rec[-1]))}
        if e["kind"] in ("follow", "join") and e.get("waypoints"):
            wps = [tuple(w) for w in e["waypoints"]]
            poly = [tuple(e["from"])] + wps
            xt = [min(seg_dist(_xy(r), a, b)[0] for a, b in zip(poly, poly[1:])) for r in rec]
            leg["xtrack_m_max"] = max(xt)
            leg["planned_m"] = sum(math.dist(a, b) for a, b in zip(poly, poly[1:]))
        if e["kind"] == "shortcut":
            # Where the true track first crossed a mapped segment it had not started on.
            start = _xy(rec[0])
            crossed = None
            for a, b in zip(rec, rec[1:]):
                if math.dist(_xy(a), start) < 5.0:
                    continue
                pa, pb = _xy(a), _xy(b)
                for j in range(len(points) - 1):
                    p, q = points[j], points[j + 1]
                    if seg_dist(start, p, q)[0] <= 2.0:
                        continue  # the segment it leaves
                    d1, d2 = _cross(_sub(q, p), _sub(pa, p)), _cross(_sub(q, p), _sub(pb, p))
                    d3, d4 = _cross(_sub(pb, pa), _sub(p, pa)), _cross(_sub(pb, pa), _sub(q, pa))
                    if d1 * d2 < 0 and d3 * d4 < 0:
                        crossed = b["t_s"]
                        break
                if crossed is not None:
                    break
            if crossed is not None:
                past = [r for r in rec if r["t_s"] >= crossed]
                leg["past_map_m"] = _path_m(past)
                leg["past_map_s"] = t1 - crossed
        # Its detour: the distance flown less the progress made towards home (true distances
        # to home at its start and end). The detours of all legs and of the wait over home add
        # up to the flown distance less the straight line.
        leg["detour_m"] = flown - (math.hypot(*_xy(rec[0])) - math.hypot(*_xy(rec[-1])))
        legs.append(leg)
    # The route the daemon commanded, by its estimate: follow legs' polylines, shortcuts from
    # where they started to where the next leg started.
    commanded = 0.0
    for i, e in enumerate(legs_ev):
        nxt = legs_ev[i + 1]["from"] if i + 1 < len(legs_ev) else (over or {}).get("estimate")
        if e["kind"] in ("follow", "join") and e.get("waypoints"):
            poly = [tuple(e["from"])] + [tuple(w) for w in e["waypoints"]]
            commanded += sum(math.dist(a, b) for a, b in zip(poly, poly[1:]))
        elif nxt is not None:
            commanded += math.dist(e["from"], nxt)
    settle = [r for r in seg if r["t_s"] >= t_over]
    fixes = sorted(e["t_s"] - off for e in events if e.get("event") == "fix" and e.get("t_s") is not None
                   and control_s <= e["t_s"] - off <= land_s)
    gaps = [b - a for a, b in zip([control_s] + fixes, fixes + [t_over])]
    est_err = []
    for t, _, p in setpoints:
        if control_s <= t <= t_over:
            r = next((r for r in seg if r["t_s"] >= t), None)
            if r is not None:
                est_err.append(math.dist(p, _xy(r)))
    settle_detour = (_path_m(settle) - (math.hypot(*_xy(settle[0])) - math.hypot(*_xy(settle[-1])))
                     if len(settle) > 1 else 0.0)

    def detour(pred: Any) -> float:
        return sum(l.get("detour_m", 0.0) for i, l in enumerate(legs) if pred(i, l))

    return {
        "legs": legs,
        "detour_first_m": detour(lambda i, l: i == 0),
        "detour_shortcut_m": detour(lambda i, l: i > 0 and l["kind"] == "shortcut"),
        "detour_join_m": detour(lambda i, l: i > 0 and l["kind"] == "join"),
        "detour_follow_m": detour(lambda i, l: i > 0 and l["kind"] not in ("shortcut", "join")),
        "detour_settle_m": settle_detour,
        "commanded_m": commanded,
        "turn_loss_m": turn_total,
        "first_turn_loss_m": legs[0].get("turn_loss_m") if legs else None,
        "first_turn_m": legs[0].get("turn_m") if legs else None,
        "first_turn_s": legs[0].get("turn_s") if legs else None,
        "first_leg_kind": legs[0]["kind"] if legs else None,
        "shortcut_past_map_m": sum(l.get("past_map_m", 0.0) for l in legs),
        "follow_xtrack_m_max": max((l["xtrack_m_max"] for l in legs if "xtrack_m_max" in l), default=None),
        "follow_extra_m": sum(l["flown_m"] - l["planned_m"] for l in legs if "planned_m" in l),
        "settle_m": _path_m(settle) if len(settle) > 1 else 0.0,
        "settle_s": land_s - t_over,
        "no_fix_s_max": max(gaps) if gaps else None,
        "first_fix_s": (fixes[0] - control_s) if fixes else None,
        "estimate_err_m_p50": _quantile(est_err, 0.5),
        "estimate_err_m_max": max(est_err) if est_err else None,
        "clock_offset_s": off,
    }
