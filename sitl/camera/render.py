"""Render camera frames of the world from a true pose (ground-plane homography).

For a pose the renderer

1. intersects the lines of sight of the image border with the ground (the
   footprint; rays that miss the ground or whose slant range exceeds
   ``max_range_m`` are clamped to that range and shown as haze);
2. picks a mip level from the ground sample distance at the principal point
   (``lod_bias`` trades sharpness against aliasing);
3. stitches only the tiles under the footprint (world.mosaic) and warps them
   with ``cv2.warpPerspective`` (no distortion) or ``cv2.remap`` through the
   precomputed undistortion grid (k1/k2 set);
4. hands the ideal image to the sensor model (blur, exposure, noise).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from .geometry import CameraModel, ground_to_pixel, homography_ground_to_image, pixel_to_ground, rot_enu_from_cam
from .pose import Pose
from .regions import Region
from .sensor import SensorModel
from .world import World

# BGR tint per region class for the optional colour output (multiplies the grey value).
_TINT = np.array([
    (1.00, 1.00, 1.00),  # NONE (haze)
    (0.80, 1.08, 0.95),  # MEADOW
    (1.00, 1.00, 0.98),  # ROAD
    (0.98, 1.00, 1.02),  # PAVED
    (0.92, 0.98, 1.12),  # BUILDING
    (0.75, 1.05, 1.05),  # FIELD
    (0.78, 1.10, 0.90),  # TREE
    (0.72, 1.12, 0.92),  # GRASS
    (1.20, 1.00, 0.85),  # WATER
    (0.80, 0.98, 1.12),  # SOIL
], dtype=np.float32)


@dataclass
class RenderOptions:
    """Renderer tuning."""

    max_range_m: float = 350.0   # lines of sight longer than this show haze
    haze_dn: int = 185           # grey level of haze / sky
    lod_bias: float = 0.4        # mip level = floor(log2(gsd / res0) + lod_bias) ...
    blend_band: float = 0.15     # ... blending two levels within +-0.15 of each switch
    force_level: int | None = None
    max_mosaic_px: int = 4096
    min_height_m: float = 0.3    # the camera never gets closer to the ground (landing gear)


@dataclass
class Frame:
    """One rendered frame and its (non-streamed) metadata."""

    t_s: float
    gray: np.ndarray                # uint8 (H, W)
    bgr: np.ndarray | None          # uint8 (H, W, 3) if colour was asked for
    exposure_s: float
    gain: float
    blur_px: tuple[float, float]    # image motion during the exposure (px)
    level: int                      # mip level used
    center_ground_m: tuple[float, float] | None  # where the optical axis meets the ground


class Renderer:
    """World + camera + sensor -> frames."""

    def __init__(self, world: World, camera: CameraModel, sensor: SensorModel | None = None,
                 options: RenderOptions | None = None) -> None:
        self.world = world
        self.cam = camera
        self.sensor = sensor
        self.opt = options or RenderOptions()
        w, h = camera.width_px, camera.height_px
        # border sample pixels (distorted image) for the footprint
        n = 9
        us, vs = np.linspace(0, w - 1, n), np.linspace(0, h - 1, n)
        self._border = np.concatenate([np.stack([us, np.zeros(n)], 1), np.stack([us, np.full(n, h - 1.0)], 1),
                                       np.stack([np.zeros(n), vs], 1), np.stack([np.full(n, w - 1.0), vs], 1),
                                       [[camera.cx_px, camera.cy_px]]])
        self._center = np.array([[camera.cx_px, camera.cy_px]])
        self.last_level = 0

    # ---- geometry helpers ------------------------------------------------------------
    def clamp(self, pose: Pose) -> Pose:
        """The pose with the height raised to ``min_height_m`` if it is lower (landed vehicle)."""
        if pose.z_u_m >= self.opt.min_height_m:
            return pose
        return dataclasses.replace(pose, z_u_m=self.opt.min_height_m)

    def footprint(self, pose: Pose) -> tuple[tuple[float, float, float, float], bool]:
        """Ground bbox (x0, y0, x1, y1) seen by the image, and whether some rays are clamped (haze)."""
        c = np.array([pose.x_e_m, pose.y_n_m, pose.z_u_m])
        r = rot_enu_from_cam(pose.roll_rad, pose.pitch_rad, pose.yaw_rad, self.cam)
        xy = self.cam.pixel_to_normalized(self._border)
        d = np.column_stack([xy, np.ones(len(xy))]) @ r.T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        h = max(pose.z_u_m, 1e-3)
        with np.errstate(divide="ignore", invalid="ignore"):
            slant = np.where(d[:, 2] < -1e-9, h / -d[:, 2], np.inf)
        clamped = bool(np.any(slant > self.opt.max_range_m))
        s = np.minimum(slant, self.opt.max_range_m)
        # clamped rays: use the horizontal direction at the max range
        horiz = np.hypot(d[:, 0], d[:, 1])
        hmax = math.sqrt(max(self.opt.max_range_m ** 2 - h * h, 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            gx = np.where(slant <= self.opt.max_range_m, c[0] + s * d[:, 0], c[0] + hmax * d[:, 0] / np.maximum(horiz, 1e-9))
            gy = np.where(slant <= self.opt.max_range_m, c[1] + s * d[:, 1], c[1] + hmax * d[:, 1] / np.maximum(horiz, 1e-9))
        gx = np.append(gx, c[0])
        gy = np.append(gy, c[1])
        return (float(gx.min()), float(gy.min()), float(gx.max()), float(gy.max())), clamped

    def gsd_m(self, pose: Pose) -> float:
        """Finest ground sample distance at the principal point (m/px); inf if the axis misses the ground."""
        uv = np.array([[self.cam.cx_px, self.cam.cy_px], [self.cam.cx_px + 1, self.cam.cy_px],
                       [self.cam.cx_px, self.cam.cy_px + 1]])
        g = pixel_to_ground(pose, self.cam, uv)
        if not np.all(np.isfinite(g)):
            return math.inf
        return float(min(np.hypot(*(g[1] - g[0])), np.hypot(*(g[2] - g[0]))))

    def choose_level(self, pose: Pose, bbox: tuple[float, float, float, float]) -> tuple[int, float]:
        """(mip level, blend weight of level + 1) for a pose.

        The continuous level is ``x = log2(gsd / res0) + lod_bias``. Within
        ``blend_band`` of a level boundary the two levels are blended
        (weight of the coarser one ramps 0 -> 1), so the texture detail never
        pops from one frame to the next while most frames need one warp only.
        """
        top = self.world.cfg.levels - 1
        if self.opt.force_level is not None:
            return int(self.opt.force_level), 0.0
        gsd = self.gsd_m(pose)
        if not math.isfinite(gsd):
            return top, 0.0
        x = math.log2(max(gsd, 1e-9) / self.world.cfg.res_m_px) + self.opt.lod_bias
        n = round(x)
        d = x - n
        band = self.opt.blend_band
        if abs(d) < band:  # near the switch from level n-1 to n: blend them
            lvl, w = n - 1, (d + band) / (2 * band)
        else:
            lvl, w = math.floor(x), 0.0
        if lvl < 0:
            lvl, w = 0, 0.0
        if lvl >= top:
            lvl, w = top, 0.0
        while lvl < top and max(bbox[2] - bbox[0], bbox[3] - bbox[1]) / self.world.res_m(lvl) > self.opt.max_mosaic_px:
            lvl, w = lvl + 1, 0.0
        return lvl, w

    def blur_vector_px(self, pose: Pose, t_s: float, exposure_s: float,
                       pose_at: Callable[[float], Pose] | None) -> tuple[float, float]:
        """Image displacement of the ground point at the principal point during the exposure (px)."""
        if pose_at is None or exposure_s <= 0:
            return 0.0, 0.0
        g = pixel_to_ground(pose, self.cam, self._center)
        if not np.all(np.isfinite(g)):
            return 0.0, 0.0
        pa, _ = ground_to_pixel(self.clamp(pose_at(t_s - exposure_s / 2)), self.cam, g)
        pb, _ = ground_to_pixel(self.clamp(pose_at(t_s + exposure_s / 2)), self.cam, g)
        v = pb[0] - pa[0]
        if not np.all(np.isfinite(v)):
            return 0.0, 0.0
        return float(v[0]), float(v[1])

    # ---- rendering -------------------------------------------------------------------
    def ideal(self, pose: Pose, what: str = "gray") -> tuple[np.ndarray, int]:
        """Noise-free image (uint8; ``what="cls"`` renders region classes instead) and mip level used."""
        pose = self.clamp(pose)
        bbox, clamped = self.footprint(pose)
        if what == "gray":
            lvl, w = self.choose_level(pose, bbox)
        else:
            lvl, w = self.last_level, 0.0
        img = self._warp(pose, bbox, lvl, what)
        if w > 0.0:  # transition band: blend with the next coarser level
            img = cv2.addWeighted(img, 1.0 - w, self._warp(pose, bbox, lvl + 1, what), w, 0.0)
            if w >= 0.5:
                lvl += 1
        if clamped:
            img[self._haze_mask(pose)] = self.opt.haze_dn if what == "gray" else int(Region.NONE)
        if what == "gray":
            self.last_level = lvl
        return img, lvl

    def _warp(self, pose: Pose, bbox: tuple[float, float, float, float], lvl: int, what: str) -> np.ndarray:
        """Warp the mosaic of level ``lvl`` under ``bbox`` into the image."""
        res = self.world.res_m(lvl)
        pad = 2 * res
        tr = self.world.tile_range((bbox[0] - pad, bbox[1] - pad, bbox[2] + pad, bbox[3] + pad))
        mos, x0, y1, res = self.world.mosaic(lvl, *tr, what=what)
        # mosaic texel (u, v) -> ground: x = x0 + (u + 0.5) res, y = y1 - (v + 0.5) res
        a = np.array([[res, 0.0, x0 + 0.5 * res], [0.0, -res, y1 - 0.5 * res], [0.0, 0.0, 1.0]])
        h_img_from_mos = homography_ground_to_image(pose, self.cam) @ a
        w, h = self.cam.width_px, self.cam.height_px
        interp = cv2.INTER_LINEAR if what == "gray" else cv2.INTER_NEAREST
        border = self.opt.haze_dn if what == "gray" else int(Region.NONE)
        if not self.cam.has_distortion:
            return cv2.warpPerspective(mos, h_img_from_mos, (w, h), flags=interp, borderMode=cv2.BORDER_CONSTANT,
                                       borderValue=border)
        hm = np.linalg.inv(h_img_from_mos).astype(np.float32)
        gu, gv = self.cam.undistorted_grid()
        den = hm[2, 0] * gu + hm[2, 1] * gv + hm[2, 2]
        mx = (hm[0, 0] * gu + hm[0, 1] * gv + hm[0, 2]) / den
        my = (hm[1, 0] * gu + hm[1, 1] * gv + hm[1, 2]) / den
        return cv2.remap(mos, mx, my, interp, borderMode=cv2.BORDER_CONSTANT, borderValue=border)

    def _haze_mask(self, pose: Pose) -> np.ndarray:
        """Pixels whose line of sight misses the ground or exceeds max_range_m."""
        gu, gv = self.cam.undistorted_grid()
        r = rot_enu_from_cam(pose.roll_rad, pose.pitch_rad, pose.yaw_rad, self.cam)
        xn = (gu - np.float32(self.cam.cx_px)) / np.float32(self.cam.fx_px)
        yn = (gv - np.float32(self.cam.cy_px)) / np.float32(self.cam.fy_px)
        dz = np.float32(r[2, 0]) * xn + np.float32(r[2, 1]) * yn + np.float32(r[2, 2])
        norm = np.sqrt(xn * xn + yn * yn + 1.0)
        # slant = h * norm / -dz  > max_range  <=>  -dz * max_range < h * norm
        return (dz >= 0) | (-dz * np.float32(self.opt.max_range_m) < np.float32(max(pose.z_u_m, 1e-3)) * norm)

    def render(self, pose: Pose, t_s: float | None = None, pose_at: Callable[[float], Pose] | None = None,
               color: bool = False, frame_key: int | None = None) -> Frame:
        """Render a sensor frame at ``pose`` (exposure mid-time ``t_s``, default ``pose.t_s``).

        ``pose_at(t)`` (optional) gives the pose at other times for motion blur.
        Heights below ``min_height_m`` are raised to it.
        ``frame_key`` seeds the sensor noise (default: the timestamp in µs), so a
        frame at a given time is reproducible.
        """
        t = pose.t_s if t_s is None else t_s
        pose = self.clamp(pose)
        ideal, lvl = self.ideal(pose)
        exposure_s, gain = self.sensor.state(t) if self.sensor else (0.0, 1.0)
        blur = self.blur_vector_px(pose, t, exposure_s, pose_at) if self.sensor and self.sensor.cfg.motion_blur else (0.0, 0.0)
        key = int(round(t * 1e6)) if frame_key is None else frame_key
        gray = self.sensor.apply(ideal, t, blur, key) if self.sensor else ideal
        bgr = None
        if color:
            cls, _ = self.ideal(pose, what="cls")
            lut = np.zeros((256, 1, 3), np.uint8)  # per-class tint, 128 = x1.0
            lut[:len(_TINT), 0, :] = np.clip(_TINT * 128.0, 0, 255).astype(np.uint8)
            tint = cv2.LUT(cv2.merge([cls, cls, cls]), lut)
            bgr = cv2.multiply(cv2.merge([gray, gray, gray]), tint, scale=1.0 / 128.0)
        cg = pixel_to_ground(pose, self.cam, self._center)[0]
        center = (float(cg[0]), float(cg[1])) if np.all(np.isfinite(cg)) else None
        return Frame(t, gray, bgr, exposure_s, gain, blur, lvl, center)
