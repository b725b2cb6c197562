"""``python3 -m sitl.camera ...`` is the same as ``python3 sitl/camera_renderer.py ...``."""

import sys

from .cli import main

sys.exit(main())
