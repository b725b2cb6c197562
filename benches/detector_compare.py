#!/usr/bin/env python3
"""Detector comparison for relocalization (issue 3): ORB vs AKAZE vs SIFT vs BRISK.

"orb" is the Rust pipeline's ORB (FAST threshold 12); "orb-fast7" the same with FAST 7, so
that ORB, too, reaches its 500-feature budget on plain ground.

Renders small SITL scenarios with the repo's camera renderer (seed 1, 15 Hz, 640 x 480,
full sensor model) into OUT_DIR (default target/detector-compare, reused when complete),
builds a georeferenced keyframe map per detector from the mapped legs, and relocalizes the
query frames of crossing legs and of unmapped legs against it. Mirrors the Rust pipeline
(src/vision/keyframes.rs, reloc.rs, ransac.rs) in Python:

* keyframes: every map-leg frame whose ground centre is more than 40 % of the footprint's
  short side from the previous keyframe's; features projected on the flat ground (z = 0)
  with the truth pose (R_ned_body = Rz(yaw) Ry(pitch) Rx(roll), R_body_cam from camera.json,
  pinhole, camera.json intrinsics, lens height = truth z_u_m);
* budget: 500 features for every detector: the detector runs with a low threshold, then
  the strongest are kept per cell of a 4 x 3 grid (equal shares, the rest of the budget to
  the strongest left over), as OrbExtractor::bucket does; descriptors are computed on the
  kept keypoints only (AKAZE: detectAndCompute on all, then keep, which is cheaper for it);
* query: every 3rd frame; prior = truth camera position + (3.0, -3.36) m (4.5 m off), gate
  10.5 m; candidates = keyframes whose ground centre is within gate + half a footprint of
  the prior, nearest first, at most 8. Unmapped legs: the prior is moved onto the middle
  of a mapped leg and the gate opened to 103 m: any accepted fix there is false;
* match: brute force (Hamming for binary descriptors, L2 for SIFT), 2-NN, Lowe ratio 0.8
  within each keyframe; 2-D rigid RANSAC (2-point hypotheses, 300 iterations, heading
  correction <= 5 deg, inliers within 1.5 m on the ground, 3 least-squares refits); a fix
  needs >= 20 inliers and an inlier ratio >= 0.25; the candidate with most inliers wins;
  no gate check on the result (the detector and the verification alone are measured);
* eligible query: its true ground centre within 30 % of a keyframe's footprint short side
  from that keyframe's ground centre (as benches/vision_truth.rs); "in footprint": within
  50 %. Recall = correct fixes (<= 5 m from the truth camera position) / eligible;
  a false fix = an accepted fix > 5 m from the truth, on any leg.

Timings are on one OpenCV thread (cv2.setNumThreads(1)), wall clock per call.

Usage:
  python3 benches/detector_compare.py [--out DIR] [--detectors orb,orb-fast7,akaze,sift,brisk]
                                      [--json] [--verbose]

AKAZE and BRISK are in OpenCV 4.6's features2d (the version the Rust code links: Debian 12's
libopencv 4.6.0) but not in the main module of pip's opencv-python-headless 5.x; run it with
Debian's Python and OpenCV (`apt-get install python3-opencv`, then `/usr/bin/python3
benches/detector_compare.py`). Detectors missing from the cv2 in use are skipped and
reported. Rendering uses the `python3` on PATH (override with --render-python).
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benches"))
import vision_scenarios  # noqa: E402  (render() and point_along() of the bench)

RATE_HZ = 15.0
SEED = 1
BUDGET = 500
GRID = (4, 3)
RATIO = 0.8
INLIER_M = 1.5
MIN_INLIERS = 20
MIN_INLIER_RATIO = 0.25
MAX_ROT_DEG = 5.0
RANSAC_ITERS = 300
MAX_CANDIDATES = 8
FALSE_FIX_M = 5.0
KEYFRAME_SPACING = 0.4  # of the footprint's short side
QUERY_EVERY = 3
PRIOR_OFFSET_M = (3.0, -3.36)
GATE_M = 3.0 + 0.05 * 150.0  # 10.5 m, as the Rust bench's crossings
OPEN_GATE_M = 3.0 + 0.05 * 2000.0  # 103 m, as its false-fix legs

# Mapped legs (flown with GPS: keyframes).
MAPS = [
    dict(leg="straight", length_m=300, height_m=50, speed_m_s=10, heading_deg=90, start_over="residential"),
    dict(leg="straight", length_m=200, height_m=50, speed_m_s=10, heading_deg=0, start_over="grass",
         start_x_m=-1500, start_y_m=0),
]
# Crossings: (map index, distance along it m, crossing angle deg, height m, speed m/s, length m).
CROSSINGS = [
    (0, 60.0, 90.0, 50.0, 10.0, 160.0),
    (0, 120.0, 60.0, 80.0, 10.0, 200.0),
    (0, 180.0, 30.0, 35.0, 8.0, 160.0),
    (0, 240.0, -60.0, 65.0, 12.0, 200.0),
    (1, 100.0, 90.0, 50.0, 8.0, 160.0),  # over the repetitive grass
]
# Unmapped legs: (map whose middle the prior is moved onto, leg).
UNMAPPED = [
    (0, dict(leg="straight", length_m=160, height_m=50, speed_m_s=10, heading_deg=90, start_over="farmland",
             start_x_m=0, start_y_m=-1200)),
    (1, dict(leg="straight", length_m=160, height_m=50, speed_m_s=8, heading_deg=0, start_over="grass",
             start_x_m=1500, start_y_m=1500)),
]


# ----------------------------------------------------------------------------- geometry

def rot_x(a: float) -> np.ndarray:
    s, c = math.sin(a), math.cos(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=float)


def rot_y(a: float) -> np.ndarray:
    s, c = math.sin(a), math.cos(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=float)


def rot_z(a: float) -> np.ndarray:
    s, c = math.sin(a), math.cos(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=float)


R_ENU_NED = np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1]], dtype=float)


class Camera:
    def __init__(self, camera_json: Path) -> None:
        c = json.loads(camera_json.read_text())["intrinsics"]
        self.w, self.h = int(c["width_px"]), int(c["height_px"])
        self.fx, self.fy, self.cx, self.cy = c["fx_px"], c["fy_px"], c["cx_px"], c["cy_px"]
        self.k = np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=float)
        self.dist = np.array([c.get("k1", 0.0), c.get("k2", 0.0), 0.0, 0.0, 0.0], dtype=float)
        self.r_body_cam = np.array(c["R_body_cam"], dtype=float)

    def short_side_m(self, height_m: float) -> float:
        return min(self.w * height_m / self.fx, self.h * height_m / self.fy)

    def ground_offsets(self, pts: np.ndarray, row: dict) -> tuple[np.ndarray, np.ndarray]:
        """ENU ground offsets (N x 2, m) from the point below the lens of pixels (N x 2),
        and the mask of the pixels whose ray meets the ground (as GroundProjector)."""
        if len(pts) == 0:
            return np.zeros((0, 2)), np.zeros(0, dtype=bool)
        if np.any(self.dist != 0):
            pts = cv2.undistortPoints(pts.reshape(-1, 1, 2).astype(np.float64), self.k, self.dist,
                                      P=self.k).reshape(-1, 2)
        r = R_ENU_NED @ rot_z(row["yaw_rad"]) @ rot_y(row["pitch_rad"]) @ rot_x(row["roll_rad"]) @ self.r_body_cam
        rays = np.stack([(pts[:, 0] - self.cx) / self.fx, (pts[:, 1] - self.cy) / self.fy, np.ones(len(pts))])
        e = (r @ rays).T
        ok = e[:, 2] <= -0.05 * np.linalg.norm(e, axis=1)
        s = row["z_u_m"] / np.where(ok, -e[:, 2], 1.0)
        return e[:, :2] * s[:, None], ok


# ----------------------------------------------------------------------------- detectors

def _factory(name: str):
    """(create, norm, one_pass, how the budget is reached) for a detector, or None if this cv2
    lacks it. one_pass: detect and describe everything, then keep the bucketed 500 (cheaper
    for AKAZE, whose compute() rebuilds the nonlinear scale space); otherwise detect, bucket,
    then describe only the kept ones (as keyframes.rs; cheaper for the others)."""
    def find(attr: str):
        if hasattr(cv2, attr):
            return getattr(cv2, attr)
        xf = getattr(cv2, "xfeatures2d", None)
        return getattr(xf, attr, None) if xf is not None else None

    if name in ("orb", "orb-fast7"):
        f = find("ORB_create")
        fast = 12 if name == "orb" else 7
        return f and (lambda: f(4 * BUDGET, 1.2, 8, 31, 0, 2, cv2.ORB_HARRIS_SCORE, 31, fast), cv2.NORM_HAMMING, False,
                      f"ORB nfeatures 2000 (4x budget), 8 levels x 1.2, FAST {fast}, Harris score"
                      + (" (as keyframes.rs)" if fast == 12 else ""))
    if name == "akaze":
        f = find("AKAZE_create")
        return f and (lambda: f(threshold=5e-5), cv2.NORM_HAMMING, True,
                      "AKAZE MLDB 486 bit, threshold 5e-5 (default 1e-3 finds 0 on the grass), 4 octaves, "
                      "detectAndCompute then keep")
    if name == "sift":
        f = find("SIFT_create")
        return f and (lambda: f(0, 3, 0.01), cv2.NORM_L2, False,
                      "SIFT nfeatures 0 (all), contrastThreshold 0.01 (default 0.04 finds ~11 on the grass), "
                      "float32 descriptors")
    if name == "brisk":
        f = find("BRISK_create")
        return f and (lambda: f(10, 3), cv2.NORM_HAMMING, False,
                      "BRISK threshold 10 (default 30 finds 0 on the grass), 3 octaves")
    raise ValueError(name)


def bucket(kps, w: int, h: int, budget: int = BUDGET):
    """The strongest per cell of a GRID, equal shares, leftovers to the strongest of the rest
    (OrbExtractor::bucket). Returns indices into kps."""
    gx, gy = GRID
    cells = [[] for _ in range(gx * gy)]
    for i, k in enumerate(kps):
        cx = min(int(k.pt[0] / w * gx), gx - 1)
        cy = min(int(k.pt[1] / h * gy), gy - 1)
        cells[cy * gx + cx].append(i)
    share = budget // (gx * gy)
    kept, rest = [], []
    for c in cells:
        c.sort(key=lambda i: -kps[i].response)
        kept += c[:share]
        rest += c[share:]
    rest.sort(key=lambda i: -kps[i].response)
    return kept + rest[: max(0, budget - len(kept))]


class Extractor:
    def __init__(self, name: str, cam: Camera) -> None:
        create, self.norm, self.one_pass, self.how = _factory(name)
        self.det = create()
        self.cam = cam
        self.ms: list[float] = []
        self.detected: list[int] = []
        self.kept: list[int] = []
        self.desc_bytes = 0

    def extract(self, img: np.ndarray, row: dict) -> tuple[np.ndarray, np.ndarray]:
        """(ground offsets N x 2 from the point below the lens, descriptors N x D)."""
        t0 = time.perf_counter()
        if self.one_pass:
            kps, desc = self.det.detectAndCompute(img, None)
            idx = bucket(kps, self.cam.w, self.cam.h)
            sel = [kps[i] for i in idx]
            desc = desc[idx] if desc is not None and idx else None
        else:
            kps = self.det.detect(img, None)
            sel = [kps[i] for i in bucket(kps, self.cam.w, self.cam.h)]
            sel, desc = self.det.compute(img, sel)
        pts = np.array([k.pt for k in sel], dtype=np.float64).reshape(-1, 2)
        off, ok = self.cam.ground_offsets(pts, row)
        self.ms.append(1e3 * (time.perf_counter() - t0))
        self.detected.append(len(kps))
        self.kept.append(int(ok.sum()))
        if desc is None:
            return np.zeros((0, 2)), np.zeros((0, 1), dtype=np.uint8)
        self.desc_bytes = desc.shape[1] * desc.itemsize
        return off[ok], desc[ok]


# ----------------------------------------------------------------------------- matching

def fit_rigid(a: np.ndarray, b: np.ndarray, seed: int):
    """2-D rigid RANSAC b = c + R(theta) a (ransac.rs): (c, theta, inlier mask) or None."""
    n = len(a)
    if n < 2:
        return None
    rng = np.random.default_rng(seed)
    i = rng.integers(0, n, RANSAC_ITERS)
    j = rng.integers(0, n, RANSAC_ITERS)
    da, db = a[j] - a[i], b[j] - b[i]
    la, lb = np.hypot(da[:, 0], da[:, 1]), np.hypot(db[:, 0], db[:, 1])
    th = np.arctan2(db[:, 1], db[:, 0]) - np.arctan2(da[:, 1], da[:, 0])
    th = (th + np.pi) % (2 * np.pi) - np.pi
    max_th = math.radians(MAX_ROT_DEG)
    keep = (i != j) & (la >= 4 * INLIER_M) & (np.abs(la - lb) <= 2 * INLIER_M) & (np.abs(th) <= max_th)
    if not keep.any():
        return None
    i, th = i[keep], th[keep]
    cs, sn = np.cos(th), np.sin(th)
    c = b[i] - np.stack([cs * a[i, 0] - sn * a[i, 1], sn * a[i, 0] + cs * a[i, 1]], axis=1)

    def resid(c, t):
        ct, st = math.cos(t), math.sin(t)
        return np.hypot(c[0] + ct * a[:, 0] - st * a[:, 1] - b[:, 0], c[1] + st * a[:, 0] + ct * a[:, 1] - b[:, 1])

    # residuals of every hypothesis: H x N
    rx = c[:, 0:1] + cs[:, None] * a[None, :, 0] - sn[:, None] * a[None, :, 1] - b[None, :, 0]
    ry = c[:, 1:2] + sn[:, None] * a[None, :, 0] + cs[:, None] * a[None, :, 1] - b[None, :, 1]
    count = (np.hypot(rx, ry) <= INLIER_M).sum(axis=1)
    k = int(np.argmax(count))
    cc, t = c[k], float(th[k])
    for _ in range(3):
        m = resid(cc, t) <= INLIER_M
        if m.sum() < 2:
            return None
        ca, cb = a[m].mean(axis=0), b[m].mean(axis=0)
        pa, pb = a[m] - ca, b[m] - cb
        t = math.atan2(float((pa[:, 0] * pb[:, 1] - pa[:, 1] * pb[:, 0]).sum()), float((pa * pb).sum()))
        cc = cb - np.array([math.cos(t) * ca[0] - math.sin(t) * ca[1], math.sin(t) * ca[0] + math.cos(t) * ca[1]])
    m = resid(cc, t) <= INLIER_M
    if m.sum() < 2 or abs(t) > max_th:
        return None
    return cc, t, m


class Keyframe:
    def __init__(self, kid: int, row: dict, short_m: float, pts_m: np.ndarray, desc: np.ndarray) -> None:
        self.id, self.row, self.short_m = kid, row, short_m
        self.center = np.array([row["center_x_e_m"], row["center_y_n_m"]])
        self.pts_m, self.desc = pts_m, desc


def query(ex: Extractor, matcher, kfs: list, img, row: dict, prior: np.ndarray, gate: float):
    """Best accepted fix over the candidates: (position, inliers, ratio) or None; (ms of
    matching + RANSAC, ms of RANSAC alone); number of candidates."""
    centers = np.array([k.center for k in kfs])
    d = np.hypot(*(centers - prior).T)
    short = np.array([k.short_m for k in kfs])
    cand = [kfs[i] for i in np.argsort(d) if d[i] <= gate + 0.5 * short[i]][:MAX_CANDIDATES]
    if not cand:
        return None, None, 0
    off, desc = ex.extract(img, row)
    t0 = time.perf_counter()
    best = None
    t_ransac = 0.0
    for kf in cand:
        if len(desc) < 2 or len(kf.desc) < 2:
            continue
        pairs = [m for m in matcher.knnMatch(desc, kf.desc, k=2) if len(m) == 2 and m[0].distance < RATIO * m[1].distance]
        if len(pairs) < MIN_INLIERS:
            continue
        t1 = time.perf_counter()
        a = off[[m[0].queryIdx for m in pairs]]
        b = kf.pts_m[[m[0].trainIdx for m in pairs]]
        fit = fit_rigid(a, b, (int(row["t_us"]) ^ kf.id) & 0xFFFFFFFF)
        t_ransac += time.perf_counter() - t1
        if fit is None:
            continue
        n = int(fit[2].sum())
        ratio = n / len(pairs)
        if n >= MIN_INLIERS and ratio >= MIN_INLIER_RATIO and (best is None or n > best[1]):
            best = (fit[0], n, ratio)
    return best, (1e3 * (time.perf_counter() - t0), 1e3 * t_ransac), len(cand)


# ----------------------------------------------------------------------------- scenarios

def render_all(out: Path, python: str) -> dict:
    """Renders (or reuses) every leg; returns {name: (dir, truth rows, meta)}."""
    sc = {}
    saved = sys.executable
    sys.executable = python  # vision_scenarios.render() runs the renderer with sys.executable
    try:
        maps = []
        for i, leg in enumerate(MAPS):
            d = out / f"map{i}"
            maps.append(vision_scenarios.render(d, RATE_HZ, SEED, **leg))
            sc[f"map{i}"] = (d, maps[-1], dict(kind="map"))
        for i, (mi, s, ang, h, v, length) in enumerate(CROSSINGS):
            x, y, hdg = vision_scenarios.point_along(maps[mi], s)
            heading = (hdg + ang) % 360.0
            hr = math.radians(heading)
            sx, sy = x - 0.5 * length * math.sin(hr), y - 0.5 * length * math.cos(hr)
            leg = dict(leg="straight", length_m=length, height_m=h, speed_m_s=v, heading_deg=round(heading, 3),
                       start_x_m=round(sx, 3), start_y_m=round(sy, 3), start_t_s=1000.0 + 100.0 * i)
            d = out / f"cross{i}"
            rows = vision_scenarios.render(d, RATE_HZ, SEED, **leg)
            sc[f"cross{i}"] = (d, rows, dict(kind="cross", map=mi, angle_deg=ang, height_m=h, grass=(mi == 1)))
        for i, (mi, leg) in enumerate(UNMAPPED):
            d = out / f"unmapped{i}"
            rows = vision_scenarios.render(d, RATE_HZ, SEED, **leg)
            m = maps[mi]
            half = 0.5 * sum(math.hypot(b["x_e_m"] - a["x_e_m"], b["y_n_m"] - a["y_n_m"]) for a, b in zip(m, m[1:]))
            mx, my, _ = vision_scenarios.point_along(m, half)
            mid = rows[len(rows) // 2]
            sc[f"unmapped{i}"] = (d, rows, dict(kind="unmapped", map=mi, region=leg["start_over"],
                                                prior_offset_m=[mx - mid["x_e_m"], my - mid["y_n_m"]]))
    finally:
        sys.executable = saved
    return sc


def image(d: Path, seq: int):
    img = cv2.imread(str(d / f"{seq:06d}.png"), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise FileNotFoundError(d / f"{seq:06d}.png")
    return img


def pct(v: list, q: float):
    return float(np.percentile(v, q)) if v else None


def run_detector(name: str, sc: dict, cam: Camera, verbose: bool) -> dict:
    ex = Extractor(name, cam)
    matcher = cv2.BFMatcher(ex.norm, crossCheck=False)
    # Map.
    kfs: list[Keyframe] = []
    for key in sorted(k for k in sc if sc[k][2]["kind"] == "map"):
        d, rows, _ = sc[key]
        last = None
        for row in rows:
            c = np.array([row["center_x_e_m"], row["center_y_n_m"]])
            short = cam.short_side_m(row["z_u_m"])
            if last is not None and np.hypot(*(c - last)) <= KEYFRAME_SPACING * short:
                continue
            off, desc = ex.extract(image(d, row["seq"]), row)
            pts = off + np.array([row["x_e_m"], row["y_n_m"]])
            kfs.append(Keyframe(len(kfs), row, short, pts, desc))
            last = c
    n_kf = len(kfs)
    kf_features = [len(k.desc) for k in kfs]
    # Queries.
    legs = {}
    match_ms, ransac_ms, errs = [], [], []
    for key in sorted(k for k in sc if sc[k][2]["kind"] in ("cross", "unmapped")):
        d, rows, meta = sc[key]
        unmapped = meta["kind"] == "unmapped"
        offset = np.array(meta["prior_offset_m"]) if unmapped else np.array(PRIOR_OFFSET_M)
        gate = OPEN_GATE_M if unmapped else GATE_M
        st = dict(queries=0, with_candidates=0, eligible=0, eligible_fp=0, correct=0, correct_fp=0,
                  accepted=0, false=0, errors=[])
        for row in rows[::QUERY_EVERY]:
            st["queries"] += 1
            truth = np.array([row["x_e_m"], row["y_n_m"]])
            c = np.array([row["center_x_e_m"], row["center_y_n_m"]])
            elig = elig_fp = False
            if not unmapped:
                dk = [(np.hypot(*(c - k.center)), k.short_m) for k in kfs]
                elig = any(dd <= 0.3 * s for dd, s in dk)
                elig_fp = any(dd <= 0.5 * s for dd, s in dk)
            fix, ms, ncand = query(ex, matcher, kfs, image(d, row["seq"]), row, truth + offset, gate)
            if ncand:
                st["with_candidates"] += 1
                match_ms.append(ms[0])
                ransac_ms.append(ms[1])
            st["eligible"] += elig
            st["eligible_fp"] += elig_fp
            if fix is None:
                continue
            st["accepted"] += 1
            e = float(np.hypot(*(fix[0] - truth)))
            if e > FALSE_FIX_M or unmapped:
                st["false"] += 1
                if verbose:
                    print(f"  {name} {key} seq {row['seq']}: FALSE fix {e:.1f} m, {fix[1]} inliers", file=sys.stderr)
                continue
            st["errors"].append(e)
            st["correct"] += elig
            st["correct_fp"] += elig_fp
        errs += st["errors"]
        legs[key] = st
        if verbose:
            print(f"  {name} {key}: {st['queries']} queries, {st['eligible']} eligible, {st['correct']} correct, "
                  f"{st['accepted']} accepted, {st['false']} false", file=sys.stderr)
    main = [v for k, v in legs.items() if sc[k][2]["kind"] == "cross" and not sc[k][2]["grass"]]
    grass = [v for k, v in legs.items() if sc[k][2]["kind"] == "cross" and sc[k][2]["grass"]]

    def ratio(vs, num, den):
        den_ = sum(v[den] for v in vs)
        return (sum(v[num] for v in vs) / den_) if den_ else None

    return {
        "detector": name,
        "how": ex.how,
        "keyframes": n_kf,
        "features_per_keyframe_mean": float(np.mean(kf_features)) if kf_features else 0.0,
        "features_per_keyframe_min": int(min(kf_features)) if kf_features else 0,
        "detected_before_bucketing_median": pct(ex.detected, 50),
        "recall": ratio(main, "correct", "eligible"),
        "eligible": sum(v["eligible"] for v in main),
        "recall_in_footprint": ratio(main, "correct_fp", "eligible_fp"),
        "eligible_in_footprint": sum(v["eligible_fp"] for v in main),
        "recall_grass": ratio(grass, "correct", "eligible"),
        "eligible_grass": sum(v["eligible"] for v in grass),
        "fixes": len(errs),
        "fix_err_median_m": pct(errs, 50),
        "fix_err_p95_m": pct(errs, 95),
        "fix_err_max_m": max(errs) if errs else None,
        "false_fixes": sum(v["false"] for v in legs.values()),
        "false_fixes_unmapped": sum(v["false"] for k, v in legs.items() if sc[k][2]["kind"] == "unmapped"),
        "queries_unmapped": sum(v["queries"] for k, v in legs.items() if sc[k][2]["kind"] == "unmapped"),
        "queries_with_candidates": sum(v["with_candidates"] for v in legs.values()),
        "extract_ms_median": pct(ex.ms, 50),
        "extract_ms_mean": float(np.mean(ex.ms)) if ex.ms else None,
        "match_ransac_ms_median": pct(match_ms, 50),
        "match_ransac_ms_p95": pct(match_ms, 95),
        "ransac_ms_median": pct(ransac_ms, 50),
        "descriptor_bytes": ex.desc_bytes,
        "bytes_per_feature": ex.desc_bytes + 8,  # + ground position, 2 x f32
        "legs": {k: {kk: vv for kk, vv in v.items() if kk != "errors"} for k, v in legs.items()},
    }


def fmt(v, spec: str = ".1f", pctg: bool = False) -> str:
    if v is None:
        return "-"
    return f"{100 * v:.1f} %" if pctg else format(v, spec)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=str(ROOT / "target" / "detector-compare"))
    ap.add_argument("--detectors", default="orb,orb-fast7,akaze,sift,brisk")
    ap.add_argument("--render-python", default=shutil.which("python3") or sys.executable,
                    help="interpreter for sitl/camera_renderer.py (default: python3 on PATH)")
    ap.add_argument("--json", action="store_true", help="last line: one JSON object")
    ap.add_argument("--verbose", action="store_true")
    a = ap.parse_args()
    cv2.setNumThreads(1)
    t_start = time.perf_counter()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    sc = render_all(out, a.render_python)
    t_render = time.perf_counter() - t_start
    cam = Camera(out / "map0" / "camera.json")
    results, skipped = [], []
    for name in [n.strip() for n in a.detectors.split(",") if n.strip()]:
        if not _factory(name):
            skipped.append(name)
            print(f"{name}: not in this cv2 ({cv2.__version__}), skipped", file=sys.stderr)
            continue
        t0 = time.perf_counter()
        r = run_detector(name, sc, cam, a.verbose)
        r["wall_s"] = time.perf_counter() - t0
        results.append(r)
        print(f"{name}: done in {r['wall_s']:.0f} s", file=sys.stderr)

    print(f"OpenCV {cv2.__version__}, numpy {np.__version__}, one OpenCV thread; scenarios in {out} "
          f"(render/reuse {t_render:.0f} s)")
    hdr = ["detector", "recall", "in footprint", "grass", "err med/p95 m", "false (unmapped)",
           "extract ms", "match+RANSAC ms med/p95", "B/feature", "feat/kf"]
    rows = []
    for r in results:
        rows.append([
            r["detector"],
            f"{fmt(r['recall'], pctg=True)} of {r['eligible']}",
            f"{fmt(r['recall_in_footprint'], pctg=True)} of {r['eligible_in_footprint']}",
            f"{fmt(r['recall_grass'], pctg=True)} of {r['eligible_grass']}",
            f"{fmt(r['fix_err_median_m'], '.2f')} / {fmt(r['fix_err_p95_m'], '.2f')}",
            f"{r['false_fixes']} ({r['false_fixes_unmapped']} of {r['queries_unmapped']})",
            fmt(r["extract_ms_median"]),
            f"{fmt(r['match_ransac_ms_median'])} / {fmt(r['match_ransac_ms_p95'])}",
            str(r["bytes_per_feature"]),
            f"{r['features_per_keyframe_mean']:.0f}",
        ])
    print("| " + " | ".join(hdr) + " |")
    print("|" + "---|" * len(hdr))
    for row in rows:
        print("| " + " | ".join(row) + " |")
    for r in results:
        print(f"  {r['detector']}: {r['how']}; median {r['detected_before_bucketing_median']:.0f} detected, "
              f"bucketed to {BUDGET}; {r['keyframes']} keyframes, {r['fixes']} correct fixes, "
              f"RANSAC alone {r['ransac_ms_median']:.1f} ms/query (median), {r['queries_with_candidates']} queries "
              f"with candidates")
    if a.json:
        print(json.dumps({"opencv": cv2.__version__, "results": results, "skipped": skipped,
                          "render_s": t_render, "wall_s": time.perf_counter() - t_start}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
