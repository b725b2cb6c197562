#!/usr/bin/env python3
"""SITL camera renderer: thin entry point (the code lives in the sitl/camera/ package).

Examples (see sitl/README-camera.md):

    # live: poses from the fake autopilot's --truth-udp, frames to the daemon over TCP
    python3 sitl/camera_renderer.py --pose-udp-port 5611 --tcp-port 5610 --rate-hz 20 --truth-out /tmp/truth.jsonl

    # offline: a generated 500 m leg at 50 m, 8 m/s, rendered to a directory
    python3 sitl/camera_renderer.py --leg straight --length-m 500 --height-m 50 --speed-m-s 8 \
        --out /tmp/leg --truth-out /tmp/leg_truth.jsonl
"""

import os
import sys

# Make "sitl.camera" importable when run as a script from anywhere.
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from sitl.camera.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
