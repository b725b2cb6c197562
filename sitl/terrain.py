"""Seeded terrain relief of the SITL world, shared by the camera renderer and the fake autopilot.

One pure function of (seed, relief_m, x_e_m, y_n_m) gives the ground height ``z_u_m`` in the
local ENU frame of the fake's home: the camera renderer (``sitl/camera``) draws the ground
with it, and the fake autopilot's downward rangefinder (DISTANCE_SENSOR) measures it, so
both see the same hills for the same seed.

Model: two octaves of smooth value noise (quintic fade, C2), lattice cells of 240 m and
90 m (weights 1 and 0.45), normalised to f in [-1, 1] and shifted so that the home point
(0, 0) is at height 0 (the fake takes off from, and its barometric height is relative to,
the ground at home)::

    h(x, y) = relief_m * (f(x, y) - f(0, 0)) / (1 + |f(0, 0)|)     so |h| <= relief_m

With ``relief_m = 30`` slopes reach about 0.3 (17 deg) at the steepest, typical hills rise
and fall 10-30 m over 100-300 m. ``relief_m = 0`` is the flat world (h = 0 everywhere).

The code works on Python floats (the fake autopilot, no numpy) and on numpy arrays (the
renderer) with the same integer hash, so both give bit-for-bit the same lattice values.
"""

from __future__ import annotations

import math
from typing import Any

_M32 = 0xFFFFFFFF
OCTAVES = ((240.0, 1.0), (90.0, 0.45))
"""(lattice cell size m, weight) of each octave."""


def _floor(v: Any) -> Any:
    if isinstance(v, float | int):
        return math.floor(v)
    import numpy as np

    return np.floor(v).astype(np.int64)


def _mix(h: Any) -> Any:
    """32-bit avalanche on Python ints or int64 arrays holding values < 2**32 (products < 2**63)."""
    h = (h ^ (h >> 16)) & _M32
    h = (h * 0x45D9F3B) & _M32
    h = (h ^ (h >> 16)) & _M32
    h = (h * 0x45D9F3B) & _M32
    return (h ^ (h >> 16)) & _M32


def _lattice(ix: Any, iy: Any, seed: int) -> Any:
    """Value in [-1, 1] at integer lattice point (ix, iy)."""
    h = _mix((ix & _M32) ^ _mix(seed & _M32))
    h = _mix(h ^ ((iy * 0x27D4EB2D) & _M32))
    return (h & 0xFFFFFF) * (2.0 / 16777216.0) - 1.0


def _fade(t: Any) -> tuple[Any, Any]:
    """Quintic fade and its derivative."""
    return t * t * t * (t * (t * 6.0 - 15.0) + 10.0), 30.0 * t * t * (t * (t - 2.0) + 1.0)


def _octave(x: Any, y: Any, cell_m: float, seed: int) -> tuple[Any, Any, Any]:
    """Value noise and its gradient (per metre) at (x, y). The lattice is shifted by a seeded
    fraction of a cell, so that home (0, 0) is not a lattice point (where the gradient of
    value noise is zero: home would always sit on a flat spot)."""
    su0 = (_mix(seed ^ 0x5BD1E995) & 0xFFFF) / 65536.0
    sv0 = (_mix(seed ^ 0x1B873593) & 0xFFFF) / 65536.0
    u, v = x / cell_m + su0, y / cell_m + sv0
    ix, iy = _floor(u), _floor(v)
    fu, fv = u - ix, v - iy
    su, dsu = _fade(fu)
    sv, dsv = _fade(fv)
    if isinstance(ix, int) or ix.size == 0 or (ix.max() - ix.min() + 2) * (iy.max() - iy.min() + 2) > 65536:
        a, b = _lattice(ix, iy, seed), _lattice(ix + 1, iy, seed)
        c, d = _lattice(ix, iy + 1, seed), _lattice(ix + 1, iy + 1, seed)
    else:  # arrays spanning few lattice points: hash those once, then gather (same values)
        import numpy as np

        x0, y0 = int(ix.min()), int(iy.min())
        table = _lattice(np.arange(x0, int(ix.max()) + 2)[None, :], np.arange(y0, int(iy.max()) + 2)[:, None], seed)
        jx, jy = ix - x0, iy - y0
        a, b, c, d = table[jy, jx], table[jy, jx + 1], table[jy + 1, jx], table[jy + 1, jx + 1]
    k1, k2, k3 = b - a, c - a, a - b - c + d
    val = a + k1 * su + k2 * sv + k3 * su * sv
    gx = (k1 + k3 * sv) * dsu / cell_m
    gy = (k2 + k3 * su) * dsv / cell_m
    return val, gx, gy


class Terrain:
    """Ground height of the SITL world: ``Terrain(seed, relief_m).height_m(x, y)``."""

    def __init__(self, seed: int = 1, relief_m: float = 0.0) -> None:
        if not (math.isfinite(relief_m) and 0.0 <= relief_m <= 500.0):
            raise ValueError(f"relief_m = {relief_m}: must be within 0..500")
        self.seed = int(seed)
        self.relief_m = float(relief_m)
        self._norm = sum(w for _, w in OCTAVES)
        f0 = self._f(0.0, 0.0)[0]
        self._f0 = f0
        self._scale = self.relief_m / (1.0 + abs(f0))

    @property
    def enabled(self) -> bool:
        return self.relief_m > 0.0

    def _f(self, x: Any, y: Any) -> tuple[Any, Any, Any]:
        val = gx = gy = 0.0
        for k, (cell, w) in enumerate(OCTAVES):
            v, a, b = _octave(x, y, cell, (self.seed * 1000003 + 7919 * (k + 1)) & _M32)
            val, gx, gy = val + w * v, gx + w * a, gy + w * b
        return val / self._norm, gx / self._norm, gy / self._norm

    def height_m(self, x_e_m: Any, y_n_m: Any) -> Any:
        """Ground height above the home ground (m) at ENU (x, y): floats or numpy arrays."""
        if not self.enabled:
            return x_e_m * 0.0
        return self._scale * (self._f(x_e_m, y_n_m)[0] - self._f0)

    def height_and_gradient(self, x_e_m: Any, y_n_m: Any) -> tuple[Any, Any, Any]:
        """(height m, dh/dx, dh/dy) at (x, y)."""
        if not self.enabled:
            z = x_e_m * 0.0
            return z, z, z
        v, gx, gy = self._f(x_e_m, y_n_m)
        return self._scale * (v - self._f0), self._scale * gx, self._scale * gy

    def ray_hit(self, origin: tuple[float, float, float], direction: tuple[float, float, float],
                max_range_m: float = 1000.0) -> float | None:
        """Range (m) along a unit ray from ``origin`` (ENU) to the ground; None if it does not
        reach the ground within ``max_range_m`` (pointing up, or beyond a crest).

        Marches in steps of a tenth of the height above the ground under the current point
        (never over a slope that could hide the hit for slopes < 1), then Newton-refines.
        """
        ox, oy, oz = origin
        dx, dy, dz = direction
        s = 0.0
        for _ in range(400):
            gap = oz + s * dz - self.height_m(ox + s * dx, oy + s * dy)
            if gap <= 0.0:
                break
            step = max(0.05, 0.5 * gap)
            if s + step > max_range_m:
                return None
            s += step
        else:
            return None
        for _ in range(8):  # Newton on g(s) = oz + s dz - h(o + s d)
            h, gx, gy = self.height_and_gradient(ox + s * dx, oy + s * dy)
            g = oz + s * dz - h
            dg = dz - (gx * dx + gy * dy)
            if abs(dg) < 1e-9:
                break
            s_new = s - g / dg
            if abs(s_new - s) < 1e-6:
                s = s_new
                break
            s = s_new
        return s if 0.0 <= s <= max_range_m else None


__all__ = ["Terrain", "OCTAVES"]
