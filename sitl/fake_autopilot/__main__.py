"""``python3 -m fake_autopilot`` (with ``sitl/`` on ``sys.path``) runs the CLI."""

import sys

from .cli import main

sys.exit(main())
