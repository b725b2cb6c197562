"""SITL camera renderer: procedural world (determinism, seams, regions, grass ambiguity)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import cv2  # noqa: E402

from sitl.camera import CameraModel, Pose, Region, Renderer, SensorConfig, SensorModel, World, WorldConfig  # noqa: E402
from sitl.camera.metrics import orb_ambiguity, periodicity  # noqa: E402
from sitl.camera.raster import TileRaster  # noqa: E402

cv2.setNumThreads(1)


@pytest.fixture(scope="module")
def world() -> World:
    return World(WorldConfig(seed=1))


def test_tiles_are_deterministic_for_a_seed() -> None:
    a, b, c = World(seed=7), World(seed=7), World(seed=8)
    for tx, ty in ((3, -2), (0, 0), (-5, 4)):
        ta, tb, tc = a.tile(tx, ty), b.tile(tx, ty), c.tile(tx, ty)
        assert np.array_equal(ta.gray[0], tb.gray[0]) and np.array_equal(ta.cls, tb.cls)
        assert all(np.array_equal(x, y) for x, y in zip(ta.gray, tb.gray))
        assert not np.array_equal(ta.gray[0], tc.gray[0])
    # generation order must not matter
    d = World(seed=7)
    d.tile(-5, 4)
    assert np.array_equal(d.tile(3, -2).gray[0], a.tile(3, -2).gray[0])


def test_rendered_frames_are_deterministic(world: World) -> None:
    cam = CameraModel()
    p = Pose(42.0, 120.0, -60.0, 55.0, 0.05, -0.04, 0.8)
    f1 = Renderer(world, cam, SensorModel(SensorConfig(seed=3), 640, 480)).render(p)
    f2 = Renderer(World(seed=1), CameraModel(), SensorModel(SensorConfig(seed=3), 640, 480)).render(p)
    assert np.array_equal(f1.gray, f2.gray)
    assert f1.exposure_s == f2.exposure_s and f1.gain == f2.gain
    f3 = Renderer(world, cam, SensorModel(SensorConfig(seed=4), 640, 480)).render(p)
    assert not np.array_equal(f1.gray, f3.gray)  # other sensor seed: other noise


def test_tiles_join_without_seams(world: World) -> None:
    """2x2 stitched tiles equal the same area rasterised as one big tile (no seams)."""
    c = world.cfg
    for kind in ("residential", "park"):  # lots of structure crossing tile borders
        tx, ty = world.tile_index(*world.nearest_block(kind, 0, 0)["center_m"])
        a, b = (tx - 1) // 2, (ty - 1) // 2
        big, big_cls = TileRaster(world.layout, c.seed, c.res_m_px, 2 * c.tile_px, a, b, world.grass_patch,
                                  c.sun_azimuth_deg, c.sun_elevation_deg).render()
        mos, *_ = world.mosaic(0, 2 * a, 2 * b, 2 * a + 1, 2 * b + 1)
        cls, *_ = world.mosaic(0, 2 * a, 2 * b, 2 * a + 1, 2 * b + 1, what="cls")
        d = np.abs(big.astype(np.int16) - mos.astype(np.int16))
        # polygon edges may rasterise a texel differently when clipped at another canvas border
        assert d.mean() < 0.02 and np.percentile(d, 99.9) <= 1, (kind, d.mean(), d.max())
        assert np.mean(big_cls != cls) < 1e-4
        assert mos.std() > 12  # the texture has real content


def test_world_covers_2km_with_all_content_kinds(world: World) -> None:
    kinds = {b["kind"] for b in world.blocks_in((-1000.0, -1000.0, 1000.0, 1000.0))}
    assert {"residential", "industrial", "farmland", "forest", "grass"} <= kinds
    # far away tiles exist too (the world is unbounded) and memory stays bounded by the LRU
    small = World(seed=1, max_cached_tiles=4)
    for k in range(8):
        small.tile(40 + k, -40)
    assert small.stats()["tiles_cached"] == 4


def test_region_lookup(world: World) -> None:
    lay = world.layout
    # designated grass: the whole interior of a grass block
    g = world.nearest_block("grass", 0, 0)
    x0, y0, x1, y1 = g["interior_m"]
    xs, ys = np.meshgrid(np.linspace(x0 + 1, x1 - 1, 15), np.linspace(y0 + 1, y1 - 1, 15))
    assert np.all(world.regions_at(xs, ys) == Region.GRASS)
    assert world.region_at(*g["center_m"]) is Region.GRASS
    # a main road: centre line of vertical line 0 between two crossings
    ym = (lay.node(0, 0)[1] + lay.node(0, 1)[1]) / 2
    assert world.region_at(float(lay.vline(0).at(ym)), ym) is Region.ROAD
    # buildings, trees, fields from the vector layout
    r = world.nearest_block("residential", 0, 0)
    house = lay.block(r["i"], r["j"]).buildings[0]
    assert world.region_at(house.cx, house.cy) is Region.BUILDING
    f = world.nearest_block("forest", 0, 0)
    fx, fy = lay.block(f["i"], f["j"]).tree_info[len(lay.block(f["i"], f["j"]).tree_info) // 2, :2]
    assert world.region_at(float(fx), float(fy)) is Region.TREE
    fm = world.nearest_block("farmland", 0, 0)
    fr = world.region_fractions(tuple(fm["interior_m"]), step_m=4.0)
    assert fr.get("field", 0) > 0.6, fr
    assert Region.from_label("grass") is Region.GRASS


def _frame(r: Renderer, x: float, y: float, h: float, yaw: float, t: float) -> np.ndarray:
    return r.render(Pose(t, x, y, h, 0.02, -0.03, yaw)).gray


def test_grass_is_more_self_similar_than_built_up_areas(world: World) -> None:
    """Repetitive grass must be measurably more ambiguous for ORB matching and more periodic."""
    r = Renderer(world, CameraModel(), SensorModel(SensorConfig(seed=1), 640, 480))
    amb: dict[str, list[float]] = {"grass": [], "built": []}
    per: dict[str, list[float]] = {"grass": [], "built": []}
    for kind, group in (("grass", "grass"), ("residential", "built"), ("industrial", "built")):
        for k, (sx, sy) in enumerate(((0.0, 0.0), (400.0, -300.0))):
            b = world.nearest_block(kind, sx, sy)
            cx, cy = b["center_m"]
            yaw = 0.3 * k
            a = _frame(r, cx, cy, 50.0, yaw, 50.0)
            bb = _frame(r, cx + 3.0, cy - 2.0, 52.0, yaw + 0.05, 51.0)  # same place, seen again
            amb[group].append(orb_ambiguity(a, bb)[0])
            per[group].append(periodicity(a))
            if kind == "grass":
                assert world.region_at(cx, cy) is Region.GRASS
    g_amb, b_amb = np.mean(amb["grass"]), np.mean(amb["built"])
    g_per, b_per = np.mean(per["grass"]), np.mean(per["built"])
    assert g_amb > b_amb + 0.15, (amb, per)
    assert min(amb["grass"]) > max(amb["built"]), (amb, per)
    assert g_per > b_per + 0.05, (amb, per)


def test_built_up_areas_are_featureful(world: World) -> None:
    r = Renderer(world, CameraModel(), SensorModel(SensorConfig(seed=1), 640, 480))
    orb = cv2.ORB_create(1000)
    for kind in ("residential", "industrial", "forest"):
        cx, cy = world.nearest_block(kind, 0, 0)["center_m"]
        img = _frame(r, cx, cy, 60.0, 0.0, 20.0)
        assert len(orb.detect(img, None)) > 300, kind
        assert img.std() > 15, kind


def test_a_live_mosaic_generates_at_most_its_budget_of_tiles_and_shows_the_rest_as_haze() -> None:
    """Live mode: a sudden view of unknown ground (a 40 deg tilt at a takeover) must not stall
    the frame stream for a second while ~20 tiles are generated; beyond `max_new_tiles` the
    missing ones are haze for that frame, and the mosaic is built again (not cached) later."""
    from sitl.camera.world import HAZE_GRAY
    w = World(WorldConfig(seed=3))
    w.max_new_tiles = 1
    mos, *_ = w.mosaic(2, 0, 0, 2, 1)  # 6 tiles, none generated yet
    assert w.tiles_generated == 1 and w.tiles_hazed == 5
    tp = w.cfg.tile_px >> 2

    def hazed_blocks(m: np.ndarray) -> int:
        return sum(bool(np.all(m[r:r + tp, c:c + tp] == HAZE_GRAY))
                   for r in range(0, m.shape[0], tp) for c in range(0, m.shape[1], tp))

    assert hazed_blocks(mos) == 5
    w.prefetch((0.0, 0.0, 3 * w.tile_m - 1, 2 * w.tile_m - 1), budget_s=60.0)
    full, *_ = w.mosaic(2, 0, 0, 2, 1)  # not the cached hazy one
    assert w.tiles_hazed == 5 and hazed_blocks(full) == 0
    # Offline (None) is deterministic: every tile, no haze.
    assert np.array_equal(World(WorldConfig(seed=3)).mosaic(2, 0, 0, 2, 1)[0], full)


def test_the_tilt_envelope_holds_every_tilted_footprint() -> None:
    cam = CameraModel()
    w = World(WorldConfig(seed=3))
    r = Renderer(w, cam, SensorModel(SensorConfig(enabled=False), 640, 480))
    pose = Pose(0.0, 10.0, -20.0, 30.0, 0.0, 0.0, 0.4)
    env = r.tilt_envelope(pose, 40.0)
    level = r.footprint(pose)[0]
    assert env[0] < level[0] and env[1] < level[1] and env[2] > level[2] and env[3] > level[3]
    for roll_deg, pitch_deg in ((35.0, 0.0), (-20.0, 33.0), (0.0, -38.0), (25.0, 25.0)):
        fp, _ = r.footprint(Pose(0.0, 10.0, -20.0, 30.0, np.radians(roll_deg), np.radians(pitch_deg), 0.4))
        assert env[0] <= fp[0] + 1e-6 and env[1] <= fp[1] + 1e-6 and env[2] >= fp[2] - 1e-6 and env[3] >= fp[3] - 1e-6, (roll_deg, pitch_deg, fp, env)


def test_sub_texel_detail_shows_only_near_the_ground_and_moves_with_it(world: World) -> None:
    """Below a few metres the 0.125 m texels alone leave nothing to track (the odometry saw no
    motion in a PX4 SIH landing's last metre): the detail fades in there, is anchored to the
    ground (a 2 cm move shifts it by 2 cm of image), and leaves higher views unchanged."""
    from sitl.camera import RenderOptions

    cam = CameraModel(640, 480, hfov_deg=90.0)
    plain = Renderer(world, cam, options=RenderOptions(detail_amplitude=0.0))
    detailed = Renderer(world, cam)

    def pose(x: float, h: float) -> Pose:
        return Pose(t_s=0.0, x_e_m=x, y_n_m=2.0, z_u_m=h, roll_rad=0.0, pitch_rad=0.0, yaw_rad=0.0)

    high_a, _ = plain.ideal(pose(3.0, 30.0))
    high_b, _ = detailed.ideal(pose(3.0, 30.0))
    assert np.array_equal(high_a, high_b)
    low_plain, _ = plain.ideal(pose(3.0, 1.0))
    low, _ = detailed.ideal(pose(3.0, 1.0))
    moved, _ = detailed.ideal(pose(3.02, 1.0))
    assert float(low.std()) > 2.0 * float(low_plain.std()), (low.std(), low_plain.std())
    (dx, dy), _ = cv2.phaseCorrelate(low.astype(np.float64), moved.astype(np.float64))
    expected_px = 0.02 * cam.fx_px / 1.0
    assert abs(np.hypot(dx, dy) - expected_px) < 1.0, (dx, dy, expected_px)
