"""The fake's view of the world's ground: the shared height field and a downward rangefinder.

The height field is ``sitl/terrain.py`` (the camera renderer draws the same one for the same
``--terrain-seed`` and ``--relief-m``). The vehicle's barometric height (``u_m``, what
LOCAL_POSITION_NED and GLOBAL_POSITION_INT.relative_alt report) stays relative to the
ground at home: over a hill the height above the ground is smaller than the relative
altitude, and only the rangefinder (DISTANCE_SENSOR) measures it.
"""

from __future__ import annotations

import math
import os
import random
import sys
from dataclasses import dataclass
from typing import Optional

_SITL = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if _SITL not in sys.path:
    sys.path.insert(0, _SITL)

from terrain import Terrain  # noqa: E402


@dataclass(frozen=True)
class Rangefinder:
    """A downward (MAV_SENSOR_ROTATION_PITCH_270) laser rangefinder fixed to the body."""

    min_m: float = 0.2
    max_m: float = 100.0
    noise_m: float = 0.02

    def __post_init__(self) -> None:
        if not (0.0 <= self.min_m < self.max_m <= 655.0):
            raise ValueError(f"rangefinder range {self.min_m}..{self.max_m} m: need 0 <= min < max <= 655")

    @property
    def min_cm(self) -> int:
        return int(round(self.min_m * 100.0))

    @property
    def max_cm(self) -> int:
        return int(round(self.max_m * 100.0))

    @property
    def covariance_cm2(self) -> int:
        return min(254, int(round((self.noise_m * 100.0) ** 2)))

    def range_m(self, terrain: Terrain, pos_enu_m: tuple[float, float, float], roll_rad: float, pitch_rad: float,
                yaw_rad: float, rng: Optional[random.Random] = None) -> Optional[float]:
        """Range along the body's down axis to the terrain (m, with noise); None beyond
        ``max_m`` (no return); 0 when the sensor is at or under the ground."""
        cr, sr = math.cos(roll_rad), math.sin(roll_rad)
        cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
        cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
        # body +z (down) in NED = third column of Rz(yaw) Ry(pitch) Rx(roll); then to ENU
        n = cy * sp * cr + sy * sr
        e = sy * sp * cr - cy * sr
        d = cp * cr
        x, y, z = pos_enu_m
        if z - terrain.height_m(x, y) <= 0.0:
            return 0.0
        s = terrain.ray_hit(pos_enu_m, (e, n, -d), self.max_m * 1.5)
        if s is None:
            return None
        if rng is not None and self.noise_m > 0:
            s += rng.gauss(0.0, self.noise_m)
        return None if s > self.max_m else max(0.0, s)


__all__ = ["Rangefinder", "Terrain"]
