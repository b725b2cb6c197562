"""Deterministic procedural noise keyed by *global* integer texel coordinates.

Every function here is a pure function of (global texel indices, seed), so a
tile rendered on its own is bit-identical to the same area rendered as part of
a neighbouring tile's padding: tiles join without seams.

Global texel indices: column ``gx`` grows eastwards, row ``gy`` grows
southwards (image convention); texel ``(gx, gy)`` covers the ground square
``x_e_m in [gx*res, (gx+1)*res)``, ``y_n_m in (-(gy+1)*res, -gy*res]``.
"""

from __future__ import annotations

import numpy as np

_U32 = np.uint32
_MASK32 = 0xFFFFFFFF


def _fmix32(h: np.ndarray) -> np.ndarray:
    """32-bit avalanche finaliser (lowbias32). ``h`` must be uint32."""
    h = h ^ (h >> _U32(16))
    h = h * _U32(0x7FEB352D)
    h = h ^ (h >> _U32(15))
    h = h * _U32(0x846CA68B)
    h = h ^ (h >> _U32(16))
    return h


def _to_u32(a: np.ndarray | int) -> np.ndarray:
    return (np.asarray(a, dtype=np.int64) & _MASK32).astype(np.uint32)


def cell_hash01(ix: np.ndarray, iy: np.ndarray, salt: int) -> np.ndarray:
    """A value in [0, 1] per integer cell (ix, iy) (int64 arrays), 16 bits, for a salt: the
    renderer's world-anchored noises (sub-texel detail, wind)."""
    x = (ix * 73856093) ^ (iy * 19349663) ^ salt
    x = (x ^ (x >> 13)) * 1274126177
    return ((x ^ (x >> 16)) & 0xFFFF).astype(np.float64) / 65535.0


def mix_seed(*parts: int) -> int:
    """Combine integers into one 32-bit seed (deterministic, order sensitive)."""
    h = np.array([0x2545F491], dtype=np.uint32)
    for p in parts:
        h = _fmix32(h ^ _to_u32(int(p) & _MASK32) + _U32(0x9E3779B9))
    return int(h[0])


def hash2d(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Hash broadcastable integer arrays ``ix``, ``iy`` to uint32."""
    s = _fmix32(np.array([seed & _MASK32], dtype=np.uint32))[0]
    h = _fmix32(_to_u32(iy) ^ s)
    h = _fmix32(h + _to_u32(ix) * _U32(0x9E3779B1))
    return h


def hash_unit(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Hash to float32 uniformly distributed in [-1, 1)."""
    h = hash2d(ix, iy, seed)
    return (h >> _U32(8)).astype(np.float32) * np.float32(2.0 / 16777216.0) - np.float32(1.0)


def _axis_weights(start: int, n: int, cell_px: float) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Lattice index and smoothstep weight for ``n`` texels starting at ``start``."""
    t = (np.arange(n, dtype=np.float64) + start + 0.5) / cell_px
    i = np.floor(t).astype(np.int64)
    f = (t - i).astype(np.float32)
    s = f * f * (np.float32(3.0) - np.float32(2.0) * f)
    i0 = int(i[0])
    return i - i0, s, i0, int(i[-1] - i0 + 2)


def value_noise(gx0: int, gy0: int, width: int, height: int, cell_px: float, seed: int) -> np.ndarray:
    """Smooth value noise in [-1, 1] on a lattice of ``cell_px`` texels.

    Returns a float32 array (height, width) for texels ``gx0 .. gx0+width-1``
    (columns) and ``gy0 .. gy0+height-1`` (rows), in global texel indices.
    """
    rx, sx, ix0, nx = _axis_weights(gx0, width, cell_px)
    ry, sy, iy0, ny = _axis_weights(gy0, height, cell_px)
    lat = hash_unit(np.arange(ix0, ix0 + nx)[None, :], np.arange(iy0, iy0 + ny)[:, None], seed)
    a = lat[ry] * (1.0 - sy)[:, None] + lat[ry + 1] * sy[:, None]  # (height, nx)
    return a[:, rx] * (1.0 - sx)[None, :] + a[:, rx + 1] * sx[None, :]


def white_noise(gx0: int, gy0: int, width: int, height: int, seed: int) -> np.ndarray:
    """Per-texel white noise in [-1, 1), float32 (height, width)."""
    return hash_unit(np.arange(gx0, gx0 + width)[None, :], np.arange(gy0, gy0 + height)[:, None], seed)


def periodic_patch(n_px: int, seed: int, peak_wavelength_px: float = 5.0) -> np.ndarray:
    """Seamlessly tileable (period ``n_px``) grass-like texture, zero mean, unit std.

    Built in the Fourier domain: random phases under a band-pass envelope
    centred at ``peak_wavelength_px`` plus a weak low-frequency tail (clumps).
    """
    rng = np.random.default_rng([seed & _MASK32, 0x6A55])
    f = np.fft.fftfreq(n_px)
    fx, fy = np.meshgrid(f, f)
    fr = np.hypot(fx, fy)
    f0 = 1.0 / peak_wavelength_px
    env = np.exp(-(((fr - f0) / (0.6 * f0)) ** 2)) + 0.5 / (1.0 + (fr * n_px / 3.0) ** 2)
    env[0, 0] = 0.0
    spec = env * np.exp(2j * np.pi * rng.random((n_px, n_px)))
    patch = np.real(np.fft.ifft2(spec))
    patch = (patch - patch.mean()) / (patch.std() + 1e-12)
    return patch.astype(np.float32)
