"""Image self-similarity metrics (used by the tests; handy for benchmarks).

Both are robust, deterministic measures of how *ambiguous* a ground texture is
for feature-based relocalisation:

* :func:`orb_ambiguity` - fraction of ORB features of image A whose best match
  in image B (the same place seen again) fails Lowe's ratio test (best /
  second-best Hamming distance > ``ratio``): repetitive texture offers several
  equally good matches. Typical values at 50 m AGL: repetitive grass ~0.75-0.8,
  residential / industrial ~0.35-0.55.
* :func:`periodicity` - highest normalised autocorrelation of the high-passed
  image at lags between ``rmin_px`` and ``rmax_px`` (1 = perfectly periodic).
  Typical: repetitive grass ~0.4-0.5, residential / industrial ~0.25-0.38.
"""

from __future__ import annotations

import cv2
import numpy as np


def orb_ambiguity(img_a: np.ndarray, img_b: np.ndarray, ratio: float = 0.8, n_features: int = 1000) -> tuple[float, int]:
    """(ambiguous fraction in [0, 1], number of ORB features in A). 1.0 if A or B has < 3 features."""
    orb = cv2.ORB_create(n_features)
    ka, da = orb.detectAndCompute(img_a, None)
    kb, db = orb.detectAndCompute(img_b, None)
    if da is None or db is None or len(da) < 3 or len(db) < 3:
        return 1.0, 0 if da is None else len(da)
    matches = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(da, db, k=2)
    r = np.array([m[0].distance / max(1.0, m[1].distance) for m in matches if len(m) == 2])
    return float(np.mean(r > ratio)) if len(r) else 1.0, len(ka)


def periodicity(img: np.ndarray, rmin_px: float = 10.0, rmax_px: float = 90.0, highpass_sigma_px: float = 8.0) -> float:
    """Max normalised autocorrelation of the high-passed image for lag radii in [rmin_px, rmax_px]."""
    f = img.astype(np.float32)
    if f.ndim == 3:
        f = f.mean(axis=2)
    f = f - cv2.GaussianBlur(f, (0, 0), highpass_sigma_px)
    spec = np.fft.rfft2(f)
    ac = np.fft.irfft2(spec * np.conj(spec), s=f.shape)
    if ac[0, 0] <= 0:
        return 0.0
    ac = np.fft.fftshift(ac) / ac[0, 0]
    h, w = f.shape
    yy, xx = np.mgrid[-(h // 2):h - h // 2, -(w // 2):w - w // 2]
    rr = np.hypot(xx, yy)
    return float(ac[(rr >= rmin_px) & (rr <= rmax_px)].max())
