"""SITL camera renderer: terrain relief (sitl/terrain.py) and its true perspective projection."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import cv2  # noqa: E402

from sitl.camera import CameraModel, Pose, Renderer, World, WorldConfig  # noqa: E402
from sitl.camera.cli import main as camera_main  # noqa: E402
from sitl.camera.geometry import rot_enu_from_cam  # noqa: E402
from sitl.camera.render import RenderOptions  # noqa: E402
from sitl.terrain import Terrain  # noqa: E402

cv2.setNumThreads(1)


def test_terrain_is_seeded_bounded_zero_at_home_and_the_same_on_floats_and_arrays() -> None:
    t, u, v = Terrain(3, 30.0), Terrain(3, 30.0), Terrain(4, 30.0)
    xs = np.linspace(-1500.0, 1500.0, 301)
    gx, gy = np.meshgrid(xs, xs)
    h = t.height_m(gx, gy)
    assert t.height_m(0.0, 0.0) == 0.0
    assert np.array_equal(h, u.height_m(gx, gy))
    assert not np.allclose(h, v.height_m(gx, gy))
    assert np.abs(h).max() <= 30.0 and h.max() - h.min() > 25.0  # real hills, within the bound
    # the fake autopilot evaluates single floats without numpy: the very same values
    for x, y in [(12.5, -40.0), (-733.0, 250.25), (1499.0, 3.0)]:
        assert t.height_m(x, y) == float(t.height_m(np.array([x]), np.array([y]))[0])
    # the analytic gradient is the height's derivative
    hh, dx, dy = t.height_and_gradient(np.array([100.0]), np.array([-50.0]))
    e = 1e-3
    assert dx[0] == pytest.approx((t.height_m(100.0 + e, -50.0) - t.height_m(100.0 - e, -50.0)) / (2 * e), abs=1e-6)
    assert dy[0] == pytest.approx((t.height_m(100.0, -50.0 + e) - t.height_m(100.0, -50.0 - e)) / (2 * e), abs=1e-6)
    assert Terrain(3, 0.0).height_m(55.0, 9.0) == 0.0
    with pytest.raises(ValueError):
        Terrain(1, float("nan"))


def test_a_ray_hits_the_terrain_where_the_height_field_is() -> None:
    t = Terrain(1, 30.0)
    for o, d in [((0.0, 0.0, 40.0), (0.0, 0.0, -1.0)), ((200.0, -100.0, 60.0), (0.3, 0.2, -0.93))]:
        n = math.sqrt(sum(c * c for c in d))
        d = tuple(c / n for c in d)
        s = t.ray_hit(o, d)
        assert s is not None
        p = [o[k] + s * d[k] for k in range(3)]
        assert p[2] == pytest.approx(t.height_m(p[0], p[1]), abs=1e-6)
    assert t.ray_hit((0.0, 0.0, 40.0), (0.0, 0.0, 1.0)) is None


def _ideal(world: World, pose: Pose, grid_px: int = 8) -> np.ndarray:
    return Renderer(world, CameraModel(), options=RenderOptions(relief_grid_px=grid_px)).ideal(pose)[0]


def test_the_interpolated_grid_is_within_a_few_centimetres_of_casting_every_pixel() -> None:
    world = World(WorldConfig(seed=1, relief_m=30.0))
    pose = Pose(0.0, 150.0, -80.0, 45.0 + float(world.terrain.height_m(150.0, -80.0)), 0.08, -0.06, 0.7)
    coarse = Renderer(world, CameraModel(), options=RenderOptions(relief_grid_px=8))
    exact = Renderer(world, CameraModel(), options=RenderOptions(relief_grid_px=1))
    cx, cy, cs, _ = coarse.relief_nodes(pose)
    ex, ey, es, _ = exact.relief_nodes(pose)
    # interpolate the coarse nodes to every pixel as the renderer does
    u, v = coarse._node_map
    ix = cv2.remap(cx.astype(np.float32), u, v, cv2.INTER_LINEAR)
    iy = cv2.remap(cy.astype(np.float32), u, v, cv2.INTER_LINEAR)
    err = np.hypot(ix - ex, iy - ey)
    assert np.isfinite(es).all()
    assert float(np.percentile(err, 99.9)) < 0.06, float(err.max())  # half a texel (0.125 m)
    # and the images agree (bilinear texture sampling of nearly the same points)
    diff = np.abs(coarse.ideal(pose)[0].astype(int) - exact.ideal(pose)[0].astype(int))
    assert np.median(diff) <= 2


def _project(pose: Pose, cam: CameraModel, p: np.ndarray) -> np.ndarray:
    r_ce = rot_enu_from_cam(pose.roll_rad, pose.pitch_rad, pose.yaw_rad, cam).T
    pc = r_ce @ (p - np.array([pose.x_e_m, pose.y_n_m, pose.z_u_m]))
    return np.array([cam.fx_px * pc[0] / pc[2] + cam.cx_px, cam.fy_px * pc[1] / pc[2] + cam.cy_px])


def test_parallax_is_real_a_hill_moves_across_the_image_as_its_height_says() -> None:
    """Two nadir frames 16 m apart at one height: a textured patch on the terrain is found in
    the second frame where the pinhole projection of its 3-D point says (within 1.5 px), not
    where a flat ground at the home height would put it (off by more than 5 px)."""
    world = World(WorldConfig(seed=1, relief_m=30.0))
    t = world.terrain
    cam = CameraModel()
    xs = np.arange(-600.0, 600.0, 10.0)
    gx, gy = np.meshgrid(xs, xs)
    h = t.height_m(gx, gy)
    k = np.unravel_index(np.argmax(np.abs(h)), h.shape)
    x0, y0 = float(gx[k]), float(gy[k])
    z = float(t.height_m(x0, y0))
    assert abs(z) > 12.0
    height_m = z + 40.0
    a = Pose(0.0, x0 - 8.0, y0, height_m, 0.0, 0.0, 0.0)
    b = Pose(0.0, x0 + 8.0, y0, height_m, 0.0, 0.0, 0.0)
    ia, ib = _ideal(world, a), _ideal(world, b)
    checked = 0
    for dx, dy in [(dx, dy) for dx in (-8.0, -4.0, 0.0, 4.0, 8.0) for dy in (-10.0, -5.0, 0.0, 5.0, 10.0)]:
        p = np.array([x0 + dx, y0 + dy, float(t.height_m(x0 + dx, y0 + dy))])
        ua, ub = _project(a, cam, p), _project(b, cam, p)
        # where the flat-ground model predicts it: the ray of ua meets z = 0, seen from b
        ra = p - np.array([a.x_e_m, a.y_n_m, a.z_u_m])
        g0 = np.array([a.x_e_m, a.y_n_m, a.z_u_m]) + ra * (a.z_u_m / -ra[2])
        flat = _project(b, cam, g0)
        r = 15
        c0, r0 = int(round(ua[0])), int(round(ua[1]))
        tpl = ia[r0 - r:r0 + r + 1, c0 - r:c0 + r + 1]
        if tpl.std() < 4.0:
            continue  # too plain to match
        res = cv2.matchTemplate(ib, tpl, cv2.TM_CCOEFF_NORMED)
        _, score, _, loc = cv2.minMaxLoc(res)
        masked = res.copy()
        masked[max(0, loc[1] - 6):loc[1] + 7, max(0, loc[0] - 6):loc[0] + 7] = -1.0
        if masked.max() > score - 0.1:
            continue  # repetitive texture (crop rows, grass): the match is ambiguous
        found = np.array([loc[0] + r + (ua[0] - c0), loc[1] + r + (ua[1] - r0)])
        assert score > 0.8, score
        assert np.hypot(*(found - ub)) < 1.5, (found, ub)
        assert np.hypot(*(flat - ub)) > 5.0, (flat, ub)
        checked += 1
    assert checked >= 3


def test_relief_off_is_the_flat_renderer() -> None:
    pose = Pose(0.0, 20.0, 30.0, 40.0, 0.05, 0.02, 0.4)
    flat = _ideal(World(WorldConfig(seed=2)), pose)
    zero = _ideal(World(WorldConfig(seed=2, relief_m=0.0)), pose)
    hilly = _ideal(World(WorldConfig(seed=2, relief_m=30.0)), pose)
    assert np.array_equal(flat, zero)
    assert not np.array_equal(flat, hilly)


def test_the_truth_log_records_the_ground_height_under_the_camera(tmp_path: Path) -> None:
    truth = tmp_path / "truth.jsonl"
    rc = camera_main(["--leg", "straight", "--length-m", "40", "--height-m", "50", "--speed-m-s", "8",
                      "--start-x-m", "300", "--relief-m", "30", "--terrain-seed", "5", "--no-sensor",
                      "--max-frames", "4", "--truth-out", str(truth), "--log-level", "WARNING"])
    assert rc == 0
    recs = [json.loads(line) for line in truth.read_text().splitlines()]
    assert len(recs) == 4
    t = Terrain(5, 30.0)
    for rec in recs:
        g = t.height_m(rec["x_e_m"], rec["y_n_m"])
        assert rec["ground_u_m"] == pytest.approx(g, abs=1e-3)
        assert rec["height_agl_m"] == pytest.approx(rec["z_u_m"] - g, abs=1e-3)
    assert any(abs(r["ground_u_m"]) > 0.5 for r in recs)


def test_oblique_and_upward_views_over_relief_end_in_haze_not_in_a_huge_allocation() -> None:
    """Grazing lines of sight make Newton diverge: they stay bounded (then haze) and the lattice
    lookup of far-flung points hashes them directly (a 1.8 GiB table before the fix)."""
    world = World(WorldConfig(seed=1, relief_m=30.0))
    r = Renderer(world, CameraModel(k1=-0.1, k2=0.01))
    for pose, haze_min in [(Pose(0.0, 500.0, 500.0, 200.0, 1.2, 0.0, 0.0), 0.3),
                           (Pose(0.0, 0.0, 0.0, 60.0, 0.0, 1.4, 0.0), 0.3),
                           (Pose(0.0, 0.0, 0.0, 60.0, 3.0, 0.0, 0.0), 0.99)]:
        img, _ = r.ideal(pose)
        assert img.shape == (480, 640)
        assert (img == 185).mean() >= haze_min
