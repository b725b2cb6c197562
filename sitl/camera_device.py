"""The SITL camera as a camera device: ``homeward camera-latency`` on the renderer's raw stream
(docs/vision.md, "A real camera device"). Used by tests/sitl/test_camera_device.py and
``scripts/bench-vision``; as a command it prints one JSON object:

    python3 sitl/camera_device.py [--hold-ms 50] [--frames 200] [--binary target/debug/homeward]

measures the stamps' delay with nothing subtracted, then again with the measured median as
``latency_ms``, and reports both.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import homing_run  # noqa: E402
from homing_run import free_tcp_port, gst_raw_pipeline  # noqa: E402


def measure(binary: Path, hold_ms: float, latency_ms: float, frames: int = 60) -> dict:
    """``homeward camera-latency`` (its JSON report) on a renderer flying a straight leg that
    holds each raw frame ``hold_ms`` and writes its exposure instant into it."""
    port = free_tcp_port()
    renderer = subprocess.Popen(
        [sys.executable, str(homing_run.RENDERER), "--leg", "straight", "--length-m", "300",
         "--raw-tcp-port", str(port), "--raw-stamp", "--raw-latency-ms", str(hold_ms),
         "--wait-client-s", "30", "--max-frames", str(frames + 60), "--log-level", "WARNING"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        time.sleep(0.5)
        out = subprocess.run(
            [str(binary), "camera-latency", "--frames", gst_raw_pipeline(port), "--latency-ms", str(latency_ms),
             "--frames-n", str(frames), "--json"],
            capture_output=True, text=True, timeout=120)
        if out.returncode != 0:
            raise RuntimeError(f"camera-latency failed: {out.stderr.strip()}")
        return json.loads(out.stdout.strip().splitlines()[-1])
    finally:
        renderer.kill()
        renderer.wait(timeout=5)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--hold-ms", type=float, default=50.0, help="the camera's latency the renderer simulates")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--binary", type=Path, default=homing_run.default_binary())
    a = ap.parse_args()
    raw = measure(a.binary, a.hold_ms, 0.0, a.frames)
    comp = measure(a.binary, a.hold_ms, round(raw["delivery_ms_p50"], 1), a.frames)
    print(json.dumps({
        "held_ms": a.hold_ms,
        "capture_latency_ms": raw["delivery_ms_p50"],
        "capture_latency_ms_p95": raw["delivery_ms_p95"],
        "stamp_error_ms_p50": comp["stamp_error_ms_p50"],
        "stamp_error_ms_abs_p95": comp["stamp_error_ms_abs_p95"],
        "stamp_error_ms_abs_max": comp["stamp_error_ms_abs_max"],
        "uncompensated": raw, "compensated": comp}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
