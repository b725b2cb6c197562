#!/usr/bin/env python3
"""Fake PX4 / ArduPilot autopilot for Homeward SITL tests (thin entry point).

    python3 sitl/fake_autopilot.py --flavour px4 --mavlink udpout:127.0.0.1:14540

See sitl/README-fake-autopilot.md. The package ``sitl/fake_autopilot/`` does the work; Python
imports that package (a directory wins over this module of the same name).
"""

import os
import sys

os.environ.setdefault("MAVLINK20", "1")
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from fake_autopilot.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
