"""SITL camera renderer: camera model, conventions and geometric correctness of rendered frames."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import cv2  # noqa: E402

from sitl.camera import CameraModel, Pose, Renderer, RenderOptions, World, pixel_to_ground  # noqa: E402
from sitl.camera.geometry import ground_to_pixel, mount_rotation  # noqa: E402

cv2.setNumThreads(1)


@pytest.fixture(scope="module")
def world() -> World:
    return World(seed=1)


# --------------------------------------------------------------------------- independent reference model
def _ref_ground_points(pose: Pose, fx: float, cx: float, cy: float, k1: float, k2: float,
                       u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Ground point of each (distorted) pixel, written from first principles (not using the package).

    Camera looks along body +z (down), image x = body right, image y = body backward; body FRD with
    yaw clockwise from north, pitch nose-up, roll right-wing-down; world ENU.
    """
    xd, yd = (u - cx) / fx, (v - cy) / fx
    xu, yu = xd.copy(), yd.copy()
    for _ in range(40):  # invert x_d = x_u (1 + k1 r^2 + k2 r^4)
        r2 = xu * xu + yu * yu
        f = 1 + k1 * r2 + k2 * r2 * r2
        xu, yu = xd / f, yd / f
    # ray in body FRD: forward = -y_img, right = x_img, down = 1
    ray_b = np.stack([-yu, xu, np.ones_like(xu)], axis=-1)
    cr, sr = math.cos(pose.roll_rad), math.sin(pose.roll_rad)
    cp, sp = math.cos(pose.pitch_rad), math.sin(pose.pitch_rad)
    cyw, syw = math.cos(pose.yaw_rad), math.sin(pose.yaw_rad)
    # NED <- body (standard aerospace DCM transpose)
    r_nb = np.array([
        [cp * cyw, sr * sp * cyw - cr * syw, cr * sp * cyw + sr * syw],
        [cp * syw, sr * sp * syw + cr * cyw, cr * sp * syw - sr * cyw],
        [-sp, sr * cp, cr * cp],
    ])
    ned = ray_b @ r_nb.T
    east, north, down = ned[..., 1], ned[..., 0], ned[..., 2]
    t = pose.z_u_m / down
    return np.stack([pose.x_e_m + t * east, pose.y_n_m + t * north], axis=-1)


def test_default_intrinsics() -> None:
    cam = CameraModel()
    assert (cam.width_px, cam.height_px) == (640, 480)
    assert cam.fx_px == pytest.approx(320.0) and cam.fy_px == pytest.approx(320.0)  # 90 deg HFOV
    assert (cam.cx_px, cam.cy_px) == (319.5, 239.5)
    assert CameraModel(hfov_deg=60).fx_px == pytest.approx(320 / math.tan(math.radians(30)))


def test_attitude_conventions() -> None:
    cam = CameraModel()
    c = np.array([[cam.cx_px, cam.cy_px], [cam.cx_px + 100, cam.cy_px], [cam.cx_px, cam.cy_px - 100]])
    h = 50.0
    d = h * math.tan(math.radians(10))
    # level, yaw 0: north-up map; right = east, up = north
    g = pixel_to_ground(Pose(0, 10, 20, h, 0, 0, 0), cam, c)
    assert g[0] == pytest.approx([10, 20]) and g[1, 0] > 10 and g[2, 1] > 20
    # pitch up -> the belly (and a nadir camera) faces forward (north at yaw 0)
    assert pixel_to_ground(Pose(0, 0, 0, h, 0, math.radians(10), 0), cam, c)[0] == pytest.approx([0, d], abs=1e-6)
    # roll right-wing-down -> the belly faces left (west at yaw 0)
    assert pixel_to_ground(Pose(0, 0, 0, h, math.radians(10), 0, 0), cam, c)[0] == pytest.approx([-d, 0], abs=1e-6)
    # yaw 90 deg = heading east, clockwise: image up = east, image right = south
    g = pixel_to_ground(Pose(0, 0, 0, h, 0, 0, math.pi / 2), cam, c)
    assert g[2, 0] > 10 and abs(g[2, 1]) < 1e-6 and g[1, 1] < -10
    assert pixel_to_ground(Pose(0, 0, 0, h, 0, math.radians(10), math.pi / 2), cam, c)[0] == pytest.approx([d, 0], abs=1e-6)
    # a camera mount pitched 20 deg looks ahead like a pitched vehicle
    cam_t = CameraModel(R_body_cam=mount_rotation(pitch_rad=math.radians(20)))
    assert pixel_to_ground(Pose(0, 0, 0, h, 0, 0, 0), cam_t, c)[0] == pytest.approx([0, h * math.tan(math.radians(20))])


def test_projection_round_trip_with_distortion() -> None:
    cam = CameraModel(k1=-0.18, k2=0.04)
    p = Pose(0, 5, -7, 60, 0.1, -0.2, 2.5)
    uv = np.array([[0, 0], [639, 479], [100, 400], [319.5, 239.5], [600, 30]], float)
    g = pixel_to_ground(p, cam, uv)
    back, front = ground_to_pixel(p, cam, g)
    assert front.all()
    assert back == pytest.approx(uv, abs=1e-6)
    ref = _ref_ground_points(p, cam.fx_px, cam.cx_px, cam.cy_px, cam.k1, cam.k2, uv[:, 0], uv[:, 1])
    assert g == pytest.approx(ref, abs=1e-6)


@pytest.mark.parametrize("pose,k1,k2", [
    (Pose(10.0, 103.0, 123.0, 50.0, 0.0, 0.0, 0.0), 0.0, 0.0),
    (Pose(10.0, -110.0, -120.0, 45.0, math.radians(12), math.radians(-8), math.radians(35)), 0.0, 0.0),
    (Pose(10.0, 300.0, -330.0, 70.0, math.radians(-6), math.radians(15), math.radians(-150)), 0.0, 0.0),
    (Pose(10.0, -320.0, 90.0, 40.0, math.radians(5), math.radians(5), math.radians(100)), -0.2, 0.05),
])
def test_rendered_frame_matches_the_ground_texture(world: World, pose: Pose, k1: float, k2: float) -> None:
    """Every pixel of a noise-free frame shows the texture at the ground point predicted by an
    independent projection model (with roll/pitch/yaw, with and without distortion)."""
    cam = CameraModel(k1=k1, k2=k2)
    r = Renderer(world, cam, None, RenderOptions(force_level=0))
    img, lvl = r.ideal(pose)
    assert lvl == 0
    v, u = np.mgrid[8:472:12, 8:632:12].astype(np.float64)
    g = _ref_ground_points(pose, cam.fx_px, cam.cx_px, cam.cy_px, k1, k2, u, v)
    expect = world.sample(g[..., 0], g[..., 1], level=0)
    got = img[v.astype(int), u.astype(int)].astype(np.float32)
    err = np.abs(got - expect)
    assert np.median(err) <= 1.0 and np.percentile(err, 95) <= 4.0, (np.median(err), np.percentile(err, 95))
    # a wrong convention would decorrelate completely; check the correlation is near 1
    assert np.corrcoef(got.ravel(), expect.ravel())[0, 1] > 0.98


def test_known_ground_point_appears_at_predicted_pixel(world: World) -> None:
    """A dark marker patch painted on the texture shows up where ground_to_pixel predicts."""
    pose = Pose(0.0, 40.0, -25.0, 55.0, math.radians(7), math.radians(-9), math.radians(60))
    cam = CameraModel()
    target = np.array([[52.0, -14.0]])
    (u, v), = ground_to_pixel(pose, cam, target)[0]
    w2 = World(seed=1)
    # paint a 1.5 m black square into the level-0 tile under the target
    tx, ty = w2.tile_index(*target[0])
    t = w2.tile(tx, ty)
    res = w2.cfg.res_m_px
    col = int((target[0, 0] - tx * w2.tile_m) / res)
    row = int(((ty + 1) * w2.tile_m - target[0, 1]) / res)
    t.gray[0][row - 6:row + 6, col - 6:col + 6] = 0
    img, _ = Renderer(w2, cam, None, RenderOptions(force_level=0)).ideal(pose)
    dark = (img < 20).astype(np.uint8)
    m = cv2.moments(dark, binaryImage=True)
    assert m["m00"] > 10
    cu, cv_ = m["m10"] / m["m00"], m["m01"] / m["m00"]
    assert math.hypot(cu - u, cv_ - v) < 1.0, ((cu, cv_), (u, v))


@pytest.mark.parametrize("yaw_deg,roll_deg,pitch_deg", [(0, 0, 0), (90, 0, 0), (0, 8, -6), (-120, -5, 10)])
def test_phase_correlation_shift(world: World, yaw_deg: float, roll_deg: float, pitch_deg: float) -> None:
    """Two frames 2.0 m apart shift by the predicted number of pixels."""
    cam = CameraModel()
    r = Renderer(world, cam, None, RenderOptions(force_level=0))
    x, y = world.nearest_block("residential", 0, 0)["center_m"]
    att = (math.radians(roll_deg), math.radians(pitch_deg), math.radians(yaw_deg))
    p1 = Pose(0.0, x, y + 30, 50.0, *att)
    p2 = Pose(0.0, x + 1.2, y + 30 + 1.6, 50.0, *att)
    a, _ = r.ideal(p1)
    b, _ = r.ideal(p2)
    # predicted image motion of the ground point at the image centre
    g = pixel_to_ground(p1, cam, np.array([[cam.cx_px, cam.cy_px]]))
    pred = ground_to_pixel(p2, cam, g)[0][0] - np.array([cam.cx_px, cam.cy_px])
    if yaw_deg == 0 and roll_deg == 0 and pitch_deg == 0:  # nadir, north-up: content moves west/south
        assert pred == pytest.approx([-1.2 * 320 / 50, 1.6 * 320 / 50], abs=1e-9)
    if yaw_deg == 90 and roll_deg == 0 and pitch_deg == 0:  # heading east: north is image left
        assert pred == pytest.approx([1.6 * 320 / 50, 1.2 * 320 / 50], abs=1e-9)
    s = 96  # central window, where the perspective change of a tilted view is negligible
    ca = a[240 - s:240 + s, 320 - s:320 + s].astype(np.float32)
    cb = b[240 - s:240 + s, 320 - s:320 + s].astype(np.float32)
    win = cv2.createHanningWindow(ca.shape[::-1], cv2.CV_32F)
    (dx, dy), resp = cv2.phaseCorrelate(ca, cb, win)
    assert resp > 0.2
    assert abs(dx - pred[0]) < 0.35 and abs(dy - pred[1]) < 0.35, ((dx, dy), pred)


def test_horizon_and_far_range_show_haze(world: World) -> None:
    cam = CameraModel()
    opt = RenderOptions(max_range_m=150.0, haze_dn=185)
    img, _ = Renderer(world, cam, None, opt).ideal(Pose(0.0, 0.0, 0.0, 40.0, 0.0, math.radians(60), 0.0))
    top, bottom = img[:40], img[-40:]
    assert np.all(top == 185)  # the top of the image looks above the horizon / beyond 150 m
    assert np.mean(bottom == 185) < 0.05


def test_mip_level_follows_height(world: World) -> None:
    cam = CameraModel()
    r = Renderer(world, cam)
    lv = [r.ideal(Pose(0, 0, 0, h, 0, 0, 0))[1] for h in (30, 50, 80, 160)]
    assert lv == sorted(lv) and lv[0] == 0 and lv[-1] >= 1
