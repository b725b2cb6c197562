"""Image-sensor model: optics blur, motion blur, exposure / gain changes, vignetting, noise.

Pipeline per frame (all on float32 DN, 0-255 scale), applied to the ideal
rendered image ``I`` (scene radiance at the nominal exposure):

1. blur: Gaussian PSF (``optics_blur_px`` sigma) and, if the image moved by
   the vector ``v`` px during the exposure, a linear motion-blur kernel of
   length ``|v|`` along ``v`` (``v`` is computed by the renderer from the pose
   at the start and end of the exposure: speed x exposure time / GSD);
2. ``S = I * gain(t) * V(r)`` with vignetting ``V = 1 - vignetting * (r/r_corner)^2``;
3. ``S += N(0, 1) * sqrt(read_noise_dn^2 + shot_noise_dn2_per_dn * S)``
   (read noise + signal-dependent shot-like noise); round, clip to 0-255.

Exposure model (deterministic in ``t_s`` for a seed): scene illumination has a
log level that jumps at Poisson times (rate ``step_rate_hz``; e.g. cloud
shadows) between i.i.d. levels ``U(-1, 1) * step_log_amp``; the auto-exposure
tracks it with a first-order lag ``ae_time_constant_s``. The image brightness
(log) is therefore ``sum_k dL_k exp(-(t - t_k)/tau)`` (a visible step that
fades out) plus a slow drift (three sinusoids, periods 23-71 s, amplitude
``drift_log_amp``) the AE does not remove; the exposure time is
``exposure_ms * exp(-lagged level)`` clamped to [min, max]. The exposure time
drives the motion blur.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import cv2
import numpy as np

from .noise import mix_seed


@dataclass
class SensorConfig:
    """Sensor / exposure parameters (DN = 8-bit digital number)."""

    enabled: bool = True
    read_noise_dn: float = 2.0
    shot_noise_dn2_per_dn: float = 0.12
    exposure_ms: float = 5.0
    min_exposure_ms: float = 0.1
    max_exposure_ms: float = 33.0
    exposure_changes: bool = True
    drift_log_amp: float = 0.10
    step_rate_hz: float = 1.0 / 30.0
    step_log_amp: float = 0.35
    ae_time_constant_s: float = 1.5
    motion_blur: bool = True
    optics_blur_px: float = 0.6
    vignetting: float = 0.25
    seed: int = 1


class ExposureModel:
    """Deterministic auto-exposure / illumination model (see module docstring)."""

    def __init__(self, cfg: SensorConfig) -> None:
        self.cfg = cfg
        self._rng = np.random.default_rng([cfg.seed & 0xFFFFFFFF, 0xE4B0])
        r = np.random.default_rng([cfg.seed & 0xFFFFFFFF, 0xD41F])
        self._drift = [(r.uniform(23.0, 71.0), r.uniform(0, 2 * math.pi)) for _ in range(3)]
        self._t = [0.0]      # step times (s)
        self._lvl = [0.0]    # log level from each step time on
        self._dl = [0.0]     # jump at each step

    def _extend(self, t_s: float) -> None:
        c = self.cfg
        while self._t[-1] <= t_s and c.step_rate_hz > 0:
            self._t.append(self._t[-1] + float(self._rng.exponential(1.0 / c.step_rate_hz)))
            lv = float(self._rng.uniform(-1.0, 1.0)) * c.step_log_amp
            self._dl.append(lv - self._lvl[-1])
            self._lvl.append(lv)

    def state(self, t_s: float) -> tuple[float, float]:
        """(exposure_s, gain) at time ``t_s``; gain multiplies the ideal image."""
        c = self.cfg
        if not c.exposure_changes:
            return c.exposure_ms * 1e-3, 1.0
        self._extend(t_s)
        k = bisect.bisect_right(self._t, t_s) - 1  # index of the last step <= t
        tau = max(1e-3, c.ae_time_constant_s)
        fade = 0.0
        m = k
        while m >= 1 and t_s - self._t[m] < 12 * tau:
            fade += self._dl[m] * math.exp(-(t_s - self._t[m]) / tau)
            m -= 1
        level = self._lvl[max(k, 0)]
        lagged = level - fade
        exp_s = c.exposure_ms * 1e-3 * math.exp(-lagged)
        exp_clamped = min(max(exp_s, c.min_exposure_ms * 1e-3), c.max_exposure_ms * 1e-3)
        drift = c.drift_log_amp * sum(math.sin(2 * math.pi * t_s / p + ph) for p, ph in self._drift) / 1.5
        log_gain = level + math.log(exp_clamped / (c.exposure_ms * 1e-3)) + drift
        return exp_clamped, math.exp(log_gain)


def motion_kernel(vx_px: float, vy_px: float, max_len_px: float = 60.0) -> np.ndarray | None:
    """Normalised linear motion-blur kernel for an image displacement (vx, vy) px; None if < 0.3 px."""
    length = math.hypot(vx_px, vy_px)
    if length < 0.3:
        return None
    if length > max_len_px:
        vx_px, vy_px = vx_px * max_len_px / length, vy_px * max_len_px / length
        length = max_len_px
    k = 2 * int(math.ceil(length / 2.0)) + 3
    c = (k - 1) / 2.0
    img = np.zeros((k, k), np.uint8)
    s = 16.0
    p0 = (int(round((c - vx_px / 2) * s)), int(round((c - vy_px / 2) * s)))
    p1 = (int(round((c + vx_px / 2) * s)), int(round((c + vy_px / 2) * s)))
    cv2.line(img, p0, p1, 255, 1, cv2.LINE_AA, 4)
    ker = img.astype(np.float32)
    tot = float(ker.sum())
    if tot <= 0:
        return None
    return ker / tot


class SensorModel:
    """Applies the sensor pipeline to ideal frames of a fixed size."""

    def __init__(self, cfg: SensorConfig, width_px: int, height_px: int) -> None:
        self.cfg = cfg
        self.exposure = ExposureModel(cfg)
        u, v = np.meshgrid(np.arange(width_px, dtype=np.float32), np.arange(height_px, dtype=np.float32))
        cx, cy = (width_px - 1) / 2.0, (height_px - 1) / 2.0
        r2 = ((u - cx) ** 2 + (v - cy) ** 2) / (cx * cx + cy * cy)
        self.vignette = (1.0 - cfg.vignetting * r2).astype(np.float32)
        self._noise = np.empty((height_px, width_px), np.float32)

    def state(self, t_s: float) -> tuple[float, float]:
        """(exposure_s, gain) at ``t_s``."""
        return self.exposure.state(t_s)

    def apply(self, ideal_u8: np.ndarray, t_s: float, blur_vec_px: tuple[float, float] = (0.0, 0.0),
              frame_key: int = 0) -> np.ndarray:
        """Return the 8-bit sensor image for an ideal 8-bit image. ``frame_key`` seeds the noise."""
        c = self.cfg
        if not c.enabled:
            return ideal_u8
        _, gain = self.state(t_s)
        f = ideal_u8.astype(np.float32)
        ker = motion_kernel(*blur_vec_px) if c.motion_blur else None
        if ker is not None:
            f = cv2.filter2D(f, -1, ker, borderType=cv2.BORDER_REFLECT)
        if c.optics_blur_px > 0:
            f = cv2.GaussianBlur(f, (0, 0), c.optics_blur_px)
        f *= self.vignette * np.float32(gain) if c.vignetting else np.float32(gain)
        if c.read_noise_dn > 0 or c.shot_noise_dn2_per_dn > 0:
            sig = np.maximum(f, 0.0)
            sig *= np.float32(c.shot_noise_dn2_per_dn)
            sig += np.float32(c.read_noise_dn ** 2)
            cv2.sqrt(sig, sig)
            cv2.setRNGSeed(mix_seed(c.seed, frame_key & 0xFFFFFFFF, frame_key >> 32) & 0x7FFFFFFF)
            cv2.randn(self._noise, 0.0, 1.0)
            sig *= self._noise
            f += sig
        f += np.float32(0.5)
        return np.clip(f, 0, 255).astype(np.uint8)
