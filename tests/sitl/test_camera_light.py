"""SITL camera renderer: a lighting change between mapping and homing (the sun moved)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from sitl.camera import Region, World, WorldConfig  # noqa: E402
from sitl.camera.sun import declination_hour_angle, sun_later, sun_position  # noqa: E402


def test_the_sun_model_inverts_and_moves_west_at_15_degrees_of_hour_angle_per_hour() -> None:
    for az, el in ((150.0, 55.0), (95.0, 20.0), (240.0, 35.0)):
        dec, ha = declination_hour_angle(az, el)
        az2, el2 = sun_position(dec, ha)
        assert az2 == pytest.approx(az, abs=1e-9) and el2 == pytest.approx(el, abs=1e-9)
        assert sun_later(az, el, 0.0) == pytest.approx((az, el), abs=1e-9)
    # The world's default sun at 48 deg N: 10:50 solar time, declination 16 deg.
    dec, ha = declination_hour_angle(150.0, 55.0)
    assert dec == pytest.approx(16.04, abs=0.01) and ha == pytest.approx(-17.36, abs=0.01)
    az60, el60 = sun_later(150.0, 55.0, 60.0)
    az90, el90 = sun_later(150.0, 55.0, 90.0)
    assert (az60, el60) == pytest.approx((175.72, 57.98), abs=0.01)
    assert (az90, el90) == pytest.approx((189.29, 57.77), abs=0.01)
    # An hour earlier it was lower and farther east; an hour later and back is where it was.
    az_m60, el_m60 = sun_later(150.0, 55.0, -60.0)
    assert az_m60 < 150.0 and el_m60 < 55.0
    assert sun_later(az60, el60, -60.0) == pytest.approx((150.0, 55.0), abs=1e-9)


@pytest.mark.parametrize("az, el, minutes", [
    (150.0, 0.0, 60.0), (150.0, 91.0, 60.0), (float("nan"), 55.0, 60.0), (150.0, 55.0, float("inf")),
    (150.0, 55.0, 480.0),  # 18:50 solar time: 3.7 deg high
])
def test_the_sun_model_refuses_what_it_cannot_place(az: float, el: float, minutes: float) -> None:
    with pytest.raises(ValueError):
        sun_later(az, el, minutes)


def _built_up_tile(world: World) -> tuple[int, int]:
    for tx in range(-3, 4):
        for ty in range(-3, 4):
            if np.mean(world.tile(tx, ty).cls == int(Region.BUILDING)) > 0.05:
                return tx, ty
    raise AssertionError("no built-up tile near the origin")


def test_a_later_sun_moves_the_shadows_and_keeps_the_ground() -> None:
    now = World(WorldConfig(seed=1))
    tx, ty = _built_up_tile(now)
    az, el = sun_later(150.0, 55.0, 60.0)
    later = World(WorldConfig(seed=1, sun_azimuth_deg=az, sun_elevation_deg=el))
    a, b = now.tile(tx, ty), later.tile(tx, ty)
    # The same world: every texel's class is unchanged.
    assert np.array_equal(a.cls, b.cls)
    diff = np.abs(a.gray[0].astype(np.int16) - b.gray[0].astype(np.int16)) > 8
    # The shadows moved: a visible share of the tile changed, but most of it did not.
    assert 0.01 < diff.mean() < 0.3, diff.mean()
    # Shadows fall on the ground beside the buildings: most changed texels are not roofs
    # (roofs change only their shading, a few grey levels).
    assert np.mean(a.cls[diff] != int(Region.BUILDING)) > 0.5


def test_the_renderer_cli_refuses_a_sun_that_has_set(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, str(REPO / "sitl" / "camera_renderer.py"), "--leg", "straight",
                        "--length-m", "10", "--out", str(tmp_path / "f"), "--sun-later-min", "600"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode != 0
    assert "--sun-later-min" in r.stderr and "choose a shorter change" in r.stderr


def _render_leg(out: Path, *extra: str) -> list[np.ndarray]:
    import cv2
    args = [sys.executable, str(REPO / "sitl" / "camera_renderer.py"), "--leg", "straight", "--length-m", "12",
            "--speed-m-s", "8", "--height-m", "40", "--start-over", "residential", "--rate-hz", "10",
            "--start-t-s", "10", "--out", str(out), "--truth-out", str(out / "truth.jsonl"),
            "--log-level", "WARNING", *extra]
    r = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    rows = (out / "timestamps.csv").read_text().splitlines()[1:]
    return [cv2.imread(str(out / row.split(",")[2]), cv2.IMREAD_GRAYSCALE) for row in rows]


def test_a_sun_change_within_a_run_switches_at_its_time(tmp_path: Path) -> None:
    before = _render_leg(tmp_path / "a")
    after = _render_leg(tmp_path / "b", "--sun-later-min", "60")
    switched = _render_leg(tmp_path / "c", "--sun-later-min", "60", "--sun-change-at-s", "10.75")
    assert len(before) == len(after) == len(switched) >= 12
    # Frames at 10.0 .. 10.7 s keep the first sun, those from 10.8 s on have the later one.
    k = 8
    for i, img in enumerate(switched):
        ref, other = (before[i], after[i]) if i < k else (after[i], before[i])
        assert np.array_equal(img, ref), i
        assert not np.array_equal(img, other), i
    # The truth says which sun lit each frame.
    import json
    rows = [json.loads(line) for line in (tmp_path / "c" / "truth.jsonl").read_text().splitlines()]
    az_later = sun_later(150.0, 55.0, 60.0)[0]
    assert [r["sun_azimuth_deg"] for r in rows] == pytest.approx([150.0] * k + [az_later] * (len(rows) - k), abs=1e-3)
    assert all("sun_azimuth_deg" not in json.loads(line)
               for line in (tmp_path / "a" / "truth.jsonl").read_text().splitlines())


def test_a_live_sun_change_swaps_in_a_prefetched_world_without_haze() -> None:
    """Live (one new tile a frame, the rest haze), the later-sun world is prefetched from
    SUN_PREFETCH_LEAD_S before the change: the change shows the later sun and no haze; before,
    it swapped in an empty world and most of the next frames were haze."""
    import cv2

    from sitl.camera.cli import SUN_PREFETCH_LEAD_S, App, build_parser
    from sitl.camera.pose import generate_leg

    cv2.setNumThreads(1)
    change, rate = 7.0, 10.0
    common = ["--width", "320", "--height", "240", "--no-sensor", "--prefetch-tilt-deg", "0",
              "--rate-hz", str(rate), "--sun-later-min", "60"]
    app = App(build_parser().parse_args([*common, "--sun-change-at-s", str(change)]))
    app.world.max_new_tiles = 1  # as run_live
    later = app.later_world
    tr = generate_leg("straight", 80.0, 50.0, 8.0, 0.0, 0.0, 60.0, t0_s=0.0, seed=1)
    hazed, first_after = [], None
    for k in range(int(8.5 * rate)):
        t = k / rate
        pose = tr.pose_at(t)
        app.change_sun_if_due(t)
        w = app.world
        h0 = w.tiles_hazed
        fr = app.renderer.render(pose, t, pose_at=tr.pose_at)
        hazed.append(w.tiles_hazed - h0)
        if first_after is None and t >= change:
            first_after = (pose, t, fr.gray)
        if t < change - SUN_PREFETCH_LEAD_S:
            assert later.tiles_generated == 0, t  # the later world waits for the lead time
        p0 = tr.pose_at(t - 0.5)
        # a budget no machine exhausts: the look-ahead box is prefetched whole (deterministic)
        app.prefetch(pose, ((pose.x_e_m - p0.x_e_m) / 0.5, (pose.y_n_m - p0.y_n_m) / 0.5), 60.0, t)
    # Only the very first frame (an empty cache at start-up) shows haze; none at the change.
    assert hazed[0] > 0 and hazed[1:] == [0] * (len(hazed) - 1), hazed
    assert app.world is later and app.later_world is None
    az_later = sun_later(150.0, 55.0, 60.0)[0]
    assert app.world.cfg.sun_azimuth_deg == pytest.approx(az_later) and app.world.max_new_tiles == 1
    assert app.world.tiles_hazed == hazed[0]  # the statistics carry over
    # The prefetched tiles are the ones generated on demand: the first frame after the change is
    # the one a run under the later sun throughout renders.
    pose, t, img = first_after
    ref = App(build_parser().parse_args(common)).renderer.render(pose, t, pose_at=tr.pose_at)
    assert np.array_equal(img, ref.gray)
