"""Fake autopilot for Homeward SITL tests: a MAVLink 2 multicopter that behaves like PX4 or
ArduCopter in the ways a GPS-denied return-home companion computer cares about.

# Layout

- ``geo``       WGS84 <-> local east/north/up conversions (pure).
- ``vehicle``   truth dynamics: velocity tracking with limits, drag and wind (pure, ``dt`` passed in).
- ``gps``       GPS receiver model and failure injection: fix drop, stop, jamming, spoofing (pure).
- ``estimator`` the fake EKF: what the autopilot *believes*, aided by GPS or external nav, or
                dead-reckoning (pure).
- ``scenario``  scenario JSON: parse, validate (unknown keys are errors), defaults.
- ``flavours``  PX4 and ArduPilot rules: mode tables and encodings, stream defaults, mode-entry
                checks, failsafes, setpoint rules, COMMAND_ACK results (pure).
- ``core``      ``FakeAutopilot``: one owner of all state. MAVLink messages in, MAVLink messages
                out, time passed in by the caller; no sockets, no sleeping.
- ``link``      IO shell: the pymavlink connection and the ground-truth sinks (JSONL file, UDP).
- ``cli``       argument parsing and the real-time loop with SIGTERM/SIGINT handling.

Frames and units: local positions are east/north/up metres from home (``e_m``, ``n_m``,
``u_m``); MAVLink's NED is converted at the edges. ``yaw_rad`` follows MAVLink: 0 = north,
positive clockwise. Time is seconds since the fake started (``t_s``).
"""

import os

# pymavlink chooses MAVLink 1 or 2 from this variable when mavutil is first imported.
os.environ.setdefault("MAVLINK20", "1")

__all__ = ["__version__"]
__version__ = "0.1.0"
