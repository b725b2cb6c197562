"""The camera device path (issue 14, item 4): frames that reach the daemon as a real camera's
do, through OpenCV's GStreamer backend, with no timestamp but the host's clock when read.

The SITL renderer serves its frames as a raw pixel stream (``--raw-tcp-port``, no header),
holds each one ``--raw-latency-ms`` (a camera's delivery latency) and, with ``--raw-stamp``,
writes its exposure instant into the top rows (sitl/camera/timestrip.py). ``homeward
camera-latency`` reads them through the daemon's own source code and says how late its
stamps are; the daemon subtracts ``[vision.camera] latency_ms``.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "sitl"))
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import camera_device  # noqa: E402
import homing_run  # noqa: E402
from sitl.camera import timestrip  # noqa: E402
from homing_run import Flight, arrived, fly, short_scenario  # noqa: E402

np = pytest.importorskip("numpy")
BIN = homing_run.default_binary()
needs_bin = pytest.mark.skipif(not BIN.exists(), reason=f"{BIN} not built (scripts/test.sh builds it)")
GST_PLUGINS = Path("/usr/lib/x86_64-linux-gnu/gstreamer-1.0")
needs_gst = pytest.mark.skipif(
    not all((GST_PLUGINS / f"libgst{p}.so").exists() for p in ("tcp", "rawparse", "app")),
    reason="GStreamer's base plugins are not installed (apt install gstreamer1.0-plugins-base; "
           "scripts/setup.sh does)")


def test_the_time_strip_reads_back_and_a_plain_frame_has_none() -> None:
    img = np.full((480, 640), 90, np.uint8)
    for t in (0, 1, 1_234_567_890_123, 2**64 - 1):
        assert timestrip.read(timestrip.write(img, t)) == t
    assert timestrip.read(img) is None
    assert timestrip.read(timestrip.write(img, 5)[:, :100]) is None
    with pytest.raises(ValueError, match="too small"):
        timestrip.write(np.zeros((10, 100), np.uint8), 1)


def measure(hold_ms: float, latency_ms: float, frames: int = 60) -> dict:
    return camera_device.measure(BIN, hold_ms, latency_ms, frames)


@needs_bin
@needs_gst
def test_camera_latency_measures_the_delivery_latency_and_the_configured_one_cancels_it() -> None:
    """A camera 50 ms late: the stamps of the daemon's source are as late, and the measured
    median, configured as ``latency_ms``, leaves them within a few milliseconds of the
    exposure (the median: under load the pipeline's own delay varies, the held 50 ms not)."""
    raw = measure(50.0, 0.0)
    assert raw["frames"] == 60 and raw["frames_without_strip"] == 0, raw
    # Sent 50 ms after the shutter, plus the pipeline (later when a rendering took longer).
    assert 50.0 <= raw["delivery_ms_p50"] <= 50.0 + 30.0, raw
    assert raw["stamp_error_ms_p50"] == pytest.approx(raw["delivery_ms_p50"]), raw
    comp = measure(50.0, round(raw["delivery_ms_p50"], 1))
    assert abs(comp["stamp_error_ms_p50"]) <= 10.0, (raw, comp)
    assert comp["delivery_ms_p50"] >= 50.0, comp


@needs_bin
def test_camera_latency_refuses_a_source_without_a_time_strip(tmp_path: Path) -> None:
    d = tmp_path / "frames"
    d.mkdir()
    cv2 = pytest.importorskip("cv2")
    with open(d / "timestamps.csv", "w") as f:
        f.write("seq,t_us,file\n")
        for i in range(3):
            cv2.imwrite(str(d / f"{i:06d}.png"), np.full((480, 640), 90, np.uint8))
            f.write(f"{i},{i * 50000},{i:06d}.png\n")
    out = subprocess.run([str(BIN), "camera-latency", "--frames", f"dir:{d}", "--frames-n", "3"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode != 0
    assert "time strip" in out.stderr, out.stderr
    bad = subprocess.run([str(BIN), "camera-latency", "--frames", f"dir:{d}", "--latency-ms", "2000"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode != 0 and "--latency-ms" in bad.stderr, bad.stderr


@needs_bin
@needs_gst
def test_homing_on_vision_through_a_camera_device_with_its_latency_subtracted() -> None:
    """The whole pipeline on a camera device: the renderer's raw stream through GStreamer,
    each frame sent 60 ms after its shutter, stamped by the daemon on arrival less its
    configured latency (62 ms: the 60 ms plus the ~2 ms of pipeline `camera-latency`
    measures). Without the subtraction (latency_ms = 0) the same flight, 2026-12-22, made 2
    fixes (median 1.56 m off) and touched down 21 m from home; with it 16 fixes, 0.38-0.40 m,
    0.35-0.44 m (the renderer then sent 60 ms after the end of the rendering, and under CI
    load the rendering's own delay made 0 fixes: now a camera's latency is constant)."""
    scn = short_scenario(30.0, takeoff_alt_m=30)
    r = fly(Flight("px4", scn, duration_s=90.0, vision=True, stop_when=arrived, linger_s=3.0,
                   camera_device=True, camera_device_latency_ms=60.0,
                   config={"vision.camera": {"latency_ms": 62.0}}))
    done = r.first(event="arrived")
    assert done, r.first(event="homing_failed")
    errors = r.fix_errors()
    assert len(errors) >= 3, r.all(event="fix")[:3]
    assert sorted(e for e, _ in errors)[len(errors) // 2] <= 1.0, errors
    land = r.landed_record()
    assert land is not None
    error_m = (land["x_e_m"] ** 2 + land["y_n_m"] ** 2) ** 0.5
    assert error_m <= 3.0, (error_m, land)
