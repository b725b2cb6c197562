"""SITL camera renderer: sensor model (noise, exposure / gain changes, motion blur, vignetting)."""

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

from sitl.camera import CameraModel, Pose, Renderer, SensorConfig, SensorModel, World  # noqa: E402
from sitl.camera.sensor import ExposureModel, motion_kernel  # noqa: E402

cv2.setNumThreads(1)


@pytest.fixture(scope="module")
def world() -> World:
    return World(seed=1)


def _sharpness_v(img: np.ndarray) -> float:
    """Mean squared vertical gradient (DN^2): falls when the image is smeared vertically."""
    return float(np.mean(np.diff(img.astype(np.float32), axis=0) ** 2))


def test_noise_is_reproducible_and_signal_dependent() -> None:
    s = SensorModel(SensorConfig(seed=5, exposure_changes=False, optics_blur_px=0, vignetting=0), 64, 64)
    dark = np.full((64, 64), 20, np.uint8)
    bright = np.full((64, 64), 200, np.uint8)
    a1, a2, a3 = s.apply(dark, 1.0, frame_key=7), s.apply(dark, 1.0, frame_key=7), s.apply(dark, 1.0, frame_key=8)
    assert np.array_equal(a1, a2) and not np.array_equal(a1, a3)
    sd_dark = s.apply(dark, 1.0, frame_key=9).astype(np.float32).std()
    sd_bright = s.apply(bright, 1.0, frame_key=9).astype(np.float32).std()
    # read noise 2 DN, shot 0.12 DN^2/DN: sqrt(4 + 2.4) = 2.5 DN dark vs sqrt(4 + 24) = 5.3 DN bright
    assert 2.0 < sd_dark < 3.1 and 4.6 < sd_bright < 6.0, (sd_dark, sd_bright)
    off = SensorModel(SensorConfig(enabled=False), 64, 64)
    assert np.array_equal(off.apply(dark, 1.0), dark)


def test_exposure_drifts_and_steps_deterministically() -> None:
    cfg = SensorConfig(seed=3)
    m1, m2 = ExposureModel(cfg), ExposureModel(cfg)
    ts = np.arange(0.0, 600.0, 0.5)
    g1 = np.array([m1.state(t)[1] for t in ts])
    g2 = np.array([m2.state(t)[1] for t in ts[::-1]])[::-1]  # order of queries must not matter
    assert np.allclose(g1, g2)
    e = np.array([m1.state(t)[0] for t in ts])
    assert np.all((e >= cfg.min_exposure_ms * 1e-3) & (e <= cfg.max_exposure_ms * 1e-3))
    assert e.max() / e.min() > 1.3  # the auto-exposure works
    assert 0.5 < g1.min() and g1.max() < 2.0
    jumps = np.abs(np.diff(np.log(g1)))
    assert jumps.max() > 0.1  # occasional steps (cloud shadow / AE lag) ...
    assert np.median(jumps) < 0.01  # ... on top of a slow drift
    fixed = ExposureModel(SensorConfig(exposure_changes=False, exposure_ms=4.0))
    assert fixed.state(123.0) == (pytest.approx(0.004), 1.0)


def test_motion_blur_grows_with_speed_times_exposure(world: World) -> None:
    cam = CameraModel()
    x, y = world.nearest_block("residential", 0, 0)["center_m"]
    sharp = {}
    for speed, exp_ms in ((0.5, 2.0), (15.0, 10.0), (15.0, 30.0)):  # 0.006, 1.0 and 2.9 px of blur
        cfg = SensorConfig(seed=1, exposure_ms=exp_ms, exposure_changes=False, read_noise_dn=0, shot_noise_dn2_per_dn=0)
        r = Renderer(world, cam, SensorModel(cfg, 640, 480))

        def pose_at(t: float, v: float = speed) -> Pose:  # level flight heading east through (x, y) at t = 11
            return Pose(t, x + v * (t - 11.0), y, 50.0, 0.0, 0.0, math.pi / 2)

        f = r.render(pose_at(11.0), 11.0, pose_at=pose_at)
        # heading east at 50 m: image up = east, so the image moves down by speed * exposure * f / h
        expect = speed * exp_ms * 1e-3 * 320 / 50
        assert f.blur_px[1] == pytest.approx(expect, rel=0.02, abs=0.01) and abs(f.blur_px[0]) < 0.01
        sharp[(speed, exp_ms)] = _sharpness_v(f.gray)
    assert sharp[(0.5, 2.0)] > 1.2 * sharp[(15.0, 10.0)] > 1.4 * sharp[(15.0, 30.0)], sharp
    k = motion_kernel(6.0, 0.0)
    assert k is not None and k.sum() == pytest.approx(1.0) and motion_kernel(0.1, 0.1) is None


def test_vignetting_darkens_corners() -> None:
    s = SensorModel(SensorConfig(seed=1, exposure_changes=False, read_noise_dn=0, shot_noise_dn2_per_dn=0,
                                 vignetting=0.3, optics_blur_px=0), 640, 480)
    out = s.apply(np.full((480, 640), 200, np.uint8), 0.0).astype(np.float32)
    assert out[240, 320] == pytest.approx(200, abs=1) and out[0, 0] == pytest.approx(140, abs=1.5)
