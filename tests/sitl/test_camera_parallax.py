"""SITL camera renderer: buildings and crowns at their height (true parallax) and wind on the
vegetation (sitl/camera/raised.py)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import cv2  # noqa: E402

from sitl.camera import CameraModel, Pose, Renderer, World, WorldConfig  # noqa: E402
from sitl.camera.geometry import ground_to_pixel  # noqa: E402
from sitl.camera.raised import _lifted  # noqa: E402
from sitl.camera.regions import Region  # noqa: E402
from sitl.camera.render import RenderOptions  # noqa: E402

cv2.setNumThreads(1)


def _tall_flat_building(world: World):  # noqa: ANN202
    """The tallest flat-roofed building of the nearest industrial block."""
    info = world.nearest_block("industrial")
    assert info is not None
    block = world.layout.block(info["i"], info["j"])
    flat = [b for b in block.buildings if b.roof == "flat" and b.height_m >= 8.0]
    assert flat, "no tall flat building in the industrial block"
    return max(flat, key=lambda b: b.height_m)


def test_a_roof_appears_where_its_height_puts_it_and_moves_faster_than_the_ground() -> None:
    world = World(WorldConfig(seed=1))
    bd = _tall_flat_building(world)
    cam = CameraModel()
    raised = Renderer(world, cam, options=RenderOptions(parallax=True))
    centre = np.array([[bd.cx, bd.cy]])
    moved = []
    for dx_m in (-25.0, -15.0):  # the camera west of the building, at 45 m, nadir
        pose = Pose(0.0, bd.cx + dx_m, bd.cy, 45.0, 0.0, 0.0, 0.0)
        cls_raised, _ = raised.ideal(pose, "cls")
        p_ground = ground_to_pixel(pose, cam, centre)[0][0]
        p_roof = ground_to_pixel(_lifted(pose, bd.height_m), cam, centre)[0][0]
        # the roof's centre is farther from the principal point than its footprint's centre ...
        assert abs(p_roof[0] - cam.cx_px) > abs(p_ground[0] - cam.cx_px) + 5.0
        u, v = int(round(p_roof[0])), int(round(p_roof[1]))
        assert cls_raised[v, u] == int(Region.BUILDING)
        # ... and from the footprint's near edge to the roof's centre it is building (wall, roof)
        west = np.array([[bd.footprint()[:, 0].min() + 0.2, bd.cy]])
        pw = ground_to_pixel(pose, cam, west)[0][0]
        gap = [int(round(x)) for x in np.linspace(pw[0] - 1.0, p_roof[0], 6)]
        assert all(cls_raised[v, x] == int(Region.BUILDING) for x in gap[1:-1])
        moved.append((p_ground[0], p_roof[0]))
    # motion parallax: between the two poses the roof moved more pixels than the ground
    (g0, r0), (g1, r1) = moved
    assert abs(r1 - r0) > abs(g1 - g0) * (45.0 / (45.0 - bd.height_m)) * 0.99


def test_a_camera_below_the_roofs_renders_them_flat_and_the_wind_moves_only_vegetation() -> None:
    world = World(WorldConfig(seed=1))
    bd = _tall_flat_building(world)
    cam = CameraModel()
    low = Pose(0.0, bd.cx + 30.0, bd.cy, bd.height_m - 1.0, 0.0, 0.0, 0.0)
    flat = Renderer(world, cam).ideal(low)[0]
    raised = Renderer(world, cam, options=RenderOptions(parallax=True)).ideal(low)[0]
    cls = Renderer(world, cam).ideal(low, "cls")[0]
    still = cls != int(Region.TREE)  # crowns lower than the camera are still lifted
    assert np.array_equal(flat[still & (cls == int(Region.BUILDING))], raised[still & (cls == int(Region.BUILDING))])

    info = world.nearest_block("residential")
    pose = Pose(10.0, info["center_m"][0], info["center_m"][1], 40.0, 0.0, 0.0, 0.0)
    windy = Renderer(world, cam, options=RenderOptions(vegetation_noise=0.2))
    a = windy.ideal(pose)[0].astype(int)
    b = windy.ideal(Pose(10.3, pose.x_e_m, pose.y_n_m, 40.0, 0.0, 0.0, 0.0))[0].astype(int)  # the next gust
    c = windy.ideal(Pose(10.01, pose.x_e_m, pose.y_n_m, 40.0, 0.0, 0.0, 0.0))[0].astype(int)  # same gust
    cls = windy.ideal(pose, "cls")[0]
    veg = np.isin(cls, [int(Region.MEADOW), int(Region.GRASS), int(Region.TREE), int(Region.FIELD)])
    hard = np.isin(cls, [int(Region.ROAD), int(Region.BUILDING), int(Region.PAVED)])
    assert veg.mean() > 0.2 and hard.mean() > 0.1
    assert np.abs(a - b)[veg].mean() > 4.0  # grass and leaves changed
    assert np.array_equal(a[hard], b[hard])  # roads and roofs did not
    assert np.array_equal(a, c)  # deterministic within a gust
