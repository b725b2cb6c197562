"""The time strip: a frame's exposure instant written into its top rows.

The raw camera stream (``--raw-tcp-port`` with ``--raw-stamp``) carries no header, as a
camera's byte stream does not; the strip lets ``homeward camera-latency`` measure how late a
live source's stamps are (src/vision/latency.rs has the decoder and the same description):

* rows 0-7: the 64 bits of ``t_ns`` (the host's ``CLOCK_MONOTONIC``, nanoseconds; Python's
  ``time.monotonic_ns()``), most significant first; bit ``i`` fills columns
  ``[i * w // 64, (i + 1) * w // 64)``, white (255) = 1, black (0) = 0;
* rows 8-15: the same bits inverted.
"""

from __future__ import annotations

import numpy as np

BITS = 64
BAND_ROWS = 8


def write(img: np.ndarray, t_ns: int) -> np.ndarray:
    """A copy of ``img`` (8-bit grey or BGR, at least 128 x 16) with the strip of ``t_ns``."""
    h, w = img.shape[:2]
    if w < 2 * BITS or h < 2 * BAND_ROWS:
        raise ValueError(f"a {w}x{h} frame is too small for the time strip (at least 128x16)")
    if not 0 <= t_ns < 1 << 64:
        raise ValueError(f"t_ns {t_ns} is not a 64-bit unsigned value")
    out = img.copy()
    for i in range(BITS):
        bit = (t_ns >> (BITS - 1 - i)) & 1
        c0, c1 = i * w // BITS, (i + 1) * w // BITS
        out[0:BAND_ROWS, c0:c1] = 255 if bit else 0
        out[BAND_ROWS:2 * BAND_ROWS, c0:c1] = 0 if bit else 255
    return out


def read(img: np.ndarray) -> int | None:
    """The instant in a frame's strip, or None (tests; the daemon's decoder is Rust's)."""
    h, w = img.shape[:2]
    if w < 2 * BITS or h < 2 * BAND_ROWS:
        return None
    g = img if img.ndim == 2 else img.mean(axis=2)
    v = 0
    for i in range(BITS):
        c0, c1 = i * w // BITS, (i + 1) * w // BITS
        a = float(g[2:6, c0:c1].mean())
        b = float(g[BAND_ROWS + 2:BAND_ROWS + 6, c0:c1].mean())
        if abs(a - b) < 64:
            return None
        v = (v << 1) | int(a > b)
    return v
