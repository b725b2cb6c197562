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

With terrain relief (``world.terrain.enabled``, sitl/terrain.py) step 3 is a true
perspective projection of the height field instead: the line of sight of every node of a
coarse grid of image pixels (``relief_grid_px`` apart) is intersected with the terrain
(Newton iterations from the hit of the flat ground at the height under the camera), the
ground coordinates are interpolated bilinearly to every pixel (the terrain is smooth at
that scale: see tests/sitl/test_camera_relief.py for the error) and the mosaic is sampled
there with ``cv2.remap``. Parallax is real: a hill top moves faster across the image than
the valley floor. No occlusion (slopes stay below the lines of sight for relief <= 30 m at
nadir). The mip level uses the height above the ground hit by the optical axis.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from .geometry import (CameraModel, ground_to_pixel, homography_ground_to_image, pixel_rays_enu, pixel_to_ground,
                       rot_enu_from_cam, unproject)
from .noise import cell_hash01
from .pose import Pose
from .raised import RaisedObjects, vegetation_noise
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
    relief_grid_px: int = 8      # relief: pixel spacing of the exactly ray-cast grid
    relief_newton_iters: int = 4  # relief: Newton iterations per grid node (3: 0.6 mm, 4: 1e-10 m)
    # Sub-texel ground detail (flat ground): real ground has texture at every scale (gravel,
    # blades of grass), the tiles stop at 0.125 m a texel. Below a few metres (more than
    # detail_from_px image pixels per texel) a world-anchored value noise of two octaves
    # (detail_cells_m) fades in, full at twice that, so that a landing's last metres show
    # trackable ground instead of a smooth blur. 0 amplitude turns it off.
    detail_amplitude: float = 0.25
    detail_cells_m: tuple[float, float] = (0.02, 0.008)
    detail_from_px: float = 8.0
    # The hard world (sitl/camera/raised.py): buildings and tree crowns drawn at their height
    # (true parallax), and wind noise on the vegetation (amplitude; 0 = off).
    parallax: bool = False
    vegetation_noise: float = 0.0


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
    ground_u_m: float = 0.0         # ground height right under the camera (0 without relief)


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
        self.terrain = world.terrain
        self._relief_cache: tuple[Pose, tuple] | None = None
        self._raised = RaisedObjects(self)
        if self.terrain.enabled:
            g = max(1, int(self.opt.relief_grid_px))
            nu, nv = -(-(w - 1) // g) + 1, -(-(h - 1) // g) + 1
            gu, gv = np.meshgrid(np.arange(nu) * float(g), np.arange(nv) * float(g))
            self._node_shape = gv.shape
            # the grid nodes, then the principal point (the optical axis) as one more ray
            xy = camera.pixel_to_normalized(np.vstack([np.stack([gu.ravel(), gv.ravel()], 1), self._center]))
            self._node_rays_cam = np.column_stack([xy, np.ones(len(xy))])
            u, v = np.meshgrid(np.arange(w, dtype=np.float32) / g, np.arange(h, dtype=np.float32) / g)
            self._node_map = (u, v)  # every output pixel in node-grid coordinates

    # ---- geometry helpers ------------------------------------------------------------
    def clamp(self, pose: Pose) -> Pose:
        """The pose with the height raised to ``min_height_m`` above the ground under it if it is
        lower (landed vehicle, or a hill higher than the barometric height)."""
        floor = self.opt.min_height_m + (float(self.terrain.height_m(pose.x_e_m, pose.y_n_m))
                                         if self.terrain.enabled else 0.0)
        if pose.z_u_m >= floor:
            return pose
        return dataclasses.replace(pose, z_u_m=floor)

    def ground_under(self, pose: Pose) -> float:
        """Ground height (m, ENU up) right under the camera: 0 on flat ground."""
        return float(self.terrain.height_m(pose.x_e_m, pose.y_n_m)) if self.terrain.enabled else 0.0

    def axis_ground(self, pose: Pose) -> tuple[float, float, float] | None:
        """Where the optical axis meets the ground (x, y, z), None if it misses it."""
        if self.terrain.enabled:
            hit = self.relief_nodes(pose)[3]
            return None if hit is None else (hit[0], hit[1], float(self.terrain.height_m(hit[0], hit[1])))
        g = pixel_to_ground(pose, self.cam, self._center)[0]
        return (float(g[0]), float(g[1]), 0.0) if np.all(np.isfinite(g)) else None

    def _flat_equivalent(self, pose: Pose) -> Pose:
        """Relief: the pose lowered by the ground height where the optical axis meets it (the
        local flat-ground stand-in for the mip level and the motion blur)."""
        if not self.terrain.enabled:
            return pose
        hit = self.axis_ground(pose)
        z0 = hit[2] if hit is not None else self.ground_under(pose)
        return dataclasses.replace(pose, z_u_m=max(pose.z_u_m - z0, 1e-3))

    def relief_nodes(self, pose: Pose) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[float, float] | None]:
        """Ray-cast grid: ground x, y (m) and slant range (m, inf = no hit) of every grid node,
        and the ground point (x, y) of the optical axis (None if it misses)."""
        c = self._relief_cache
        if c is not None and c[0] == pose:
            return c[1]
        r = rot_enu_from_cam(pose.roll_rad, pose.pitch_rad, pose.yaw_rad, self.cam)
        d = self._node_rays_cam @ r.T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
        ox, oy, oz = pose.x_e_m, pose.y_n_m, pose.z_u_m
        down = dz < -1e-6
        h0 = self.ground_under(pose)
        s_max = 2.0 * self.opt.max_range_m
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.minimum(np.where(down, (oz - h0) / -dz, 0.0), s_max)
            for _ in range(max(1, self.opt.relief_newton_iters)):  # g(s) = oz + s dz - h(o + s d) = 0
                h, gx, gy = self.terrain.height_and_gradient(ox + s * dx, oy + s * dy)
                g = oz + s * dz - h
                dg = np.minimum(dz - (gx * dx + gy * dy), -0.05)  # grazing rays: bounded step
                s = np.clip(s - g / dg, 0.0, s_max)  # a diverging grazing ray stays bounded (then haze)
            h = self.terrain.height_m(ox + s * dx, oy + s * dy)
            ok = down & (np.abs(oz + s * dz - h) < 0.05)
        s = np.where(ok, s, np.inf)
        gx, gy = ox + np.where(ok, s, 0.0) * dx, oy + np.where(ok, s, 0.0) * dy
        shape = self._node_shape
        axis = (float(gx[-1]), float(gy[-1])) if ok[-1] else None
        out = (gx[:-1].reshape(shape), gy[:-1].reshape(shape), s[:-1].reshape(shape), axis)
        self._relief_cache = (pose, out)
        return out

    def footprint(self, pose: Pose) -> tuple[tuple[float, float, float, float], bool]:
        """Ground bbox (x0, y0, x1, y1) seen by the image, and whether some rays are clamped (haze)."""
        if self.terrain.enabled:
            gx, gy, s, _ = self.relief_nodes(pose)
            seen = s <= self.opt.max_range_m
            clamped = not bool(seen.all())
            if not seen.any():
                return (pose.x_e_m - 1.0, pose.y_n_m - 1.0, pose.x_e_m + 1.0, pose.y_n_m + 1.0), True
            res = self.world.res_m(0) * self.opt.relief_grid_px  # interpolation may reach a node beyond
            return (float(gx[seen].min() - res), float(gy[seen].min() - res), float(gx[seen].max() + res),
                    float(gy[seen].max() + res)), clamped
        return self._flat_footprint(pose, max(pose.z_u_m, 1e-3))

    def tilt_envelope(self, pose: Pose, tilt_deg: float) -> tuple[float, float, float, float]:
        """Ground bbox seen from ``pose``'s position at any attitude tilted up to ``tilt_deg``.

        A multicopter reversing its velocity tilts 30-40 deg within half a second (PX4 SIH at a
        takeover: pitch -18 -> +33 deg, roll -28 deg in 0.4 s), so the camera suddenly sees
        ground far to one side. The live loop prefetches this envelope so that such a view finds
        its tiles generated instead of stalling for a second. Flat-ground approximation at the
        height above the terrain under the vehicle (enough for a prefetch).
        """
        ground = float(self.terrain.height_m(pose.x_e_m, pose.y_n_m)) if self.terrain.enabled else 0.0
        h = max(pose.z_u_m - ground, 1.0)
        t = math.radians(tilt_deg)
        boxes = [self._flat_footprint(Pose(pose.t_s, pose.x_e_m, pose.y_n_m, pose.z_u_m,
                                           t * math.cos(a), t * math.sin(a), pose.yaw_rad), h)[0]
                 for a in np.linspace(0.0, 2.0 * math.pi, 8, endpoint=False)]
        return (min(b[0] for b in boxes), min(b[1] for b in boxes), max(b[2] for b in boxes),
                max(b[3] for b in boxes))

    def _flat_footprint(self, pose: Pose, h: float) -> tuple[tuple[float, float, float, float], bool]:
        """Footprint on a flat ground ``h`` metres below the camera (see :meth:`footprint`)."""
        c = np.array([pose.x_e_m, pose.y_n_m, pose.z_u_m])
        r = rot_enu_from_cam(pose.roll_rad, pose.pitch_rad, pose.yaw_rad, self.cam)
        xy = self.cam.pixel_to_normalized(self._border)
        d = np.column_stack([xy, np.ones(len(xy))]) @ r.T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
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
        pose = self._flat_equivalent(pose)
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
        dz = pose.z_u_m - self._flat_equivalent(pose).z_u_m  # relief: the ground plane at the axis' hit

        def lowered(p: Pose) -> Pose:
            p = self.clamp(p)
            return dataclasses.replace(p, z_u_m=p.z_u_m - dz) if dz else p

        g = pixel_to_ground(lowered(pose), self.cam, self._center)
        if not np.all(np.isfinite(g)):
            return 0.0, 0.0
        pa, _ = ground_to_pixel(lowered(pose_at(t_s - exposure_s / 2)), self.cam, g)
        pb, _ = ground_to_pixel(lowered(pose_at(t_s + exposure_s / 2)), self.cam, g)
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
        if self.opt.parallax or (what == "gray" and self.opt.vegetation_noise > 0.0):
            cls = self._warp(pose, bbox, lvl, "cls") if what == "gray" else img
            if what == "gray" and self.opt.vegetation_noise > 0.0:
                img = vegetation_noise(pose, self, img, cls, self.opt.vegetation_noise, int(self.world.cfg.seed))
            if self.opt.parallax:
                img = self._raised.apply(pose, bbox, self._mosaic(bbox, lvl, what), img, what,
                                         cls if what == "gray" else None)
        if w >= 0.5:
            lvl += 1
        if what == "gray":
            detail = self._detail(pose)
            if detail is not None:
                img = np.clip(img.astype(np.float32) * detail, 0, 255).astype(np.uint8)
        if clamped:
            img[self._relief_haze(pose) if self.terrain.enabled else self._haze_mask(pose)] = self.opt.haze_dn if what == "gray" else int(Region.NONE)
        if what == "gray":
            self.last_level = lvl
        return img, lvl

    def _mosaic(self, bbox: tuple[float, float, float, float], lvl: int, what: str) -> tuple:
        """The mosaic of level ``lvl`` under ``bbox`` (world.mosaic: the last one is reused)."""
        pad = 2 * self.world.res_m(lvl)
        tr = self.world.tile_range((bbox[0] - pad, bbox[1] - pad, bbox[2] + pad, bbox[3] + pad))
        return self.world.mosaic(lvl, *tr, what=what)

    def _warp(self, pose: Pose, bbox: tuple[float, float, float, float], lvl: int, what: str) -> np.ndarray:
        """Warp the mosaic of level ``lvl`` under ``bbox`` into the image."""
        mos, x0, y1, res = self._mosaic(bbox, lvl, what)
        interp = cv2.INTER_LINEAR if what == "gray" else cv2.INTER_NEAREST
        border = self.opt.haze_dn if what == "gray" else int(Region.NONE)
        if self.terrain.enabled:  # per-pixel ground point of the height field -> mosaic texel
            gx, gy, s, _ = self.relief_nodes(pose)
            far = -1e6  # no hit: outside the mosaic (haze border)
            nu = np.where(np.isfinite(s), (gx - x0) / res - 0.5, far).astype(np.float32)
            nv = np.where(np.isfinite(s), (y1 - gy) / res - 0.5, far).astype(np.float32)
            u, v = self._node_map
            mx = cv2.remap(nu, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            my = cv2.remap(nv, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            return cv2.remap(mos, mx, my, interp, borderMode=cv2.BORDER_CONSTANT, borderValue=border)
        # mosaic texel (u, v) -> ground: x = x0 + (u + 0.5) res, y = y1 - (v + 0.5) res
        a = np.array([[res, 0.0, x0 + 0.5 * res], [0.0, -res, y1 - 0.5 * res], [0.0, 0.0, 1.0]])
        h_img_from_mos = homography_ground_to_image(pose, self.cam) @ a
        w, h = self.cam.width_px, self.cam.height_px
        if not self.cam.has_distortion:
            return cv2.warpPerspective(mos, h_img_from_mos, (w, h), flags=interp, borderMode=cv2.BORDER_CONSTANT,
                                       borderValue=border)
        hm = np.linalg.inv(h_img_from_mos).astype(np.float32)
        gu, gv = self.cam.undistorted_grid()
        den = hm[2, 0] * gu + hm[2, 1] * gv + hm[2, 2]
        mx = (hm[0, 0] * gu + hm[0, 1] * gv + hm[0, 2]) / den
        my = (hm[1, 0] * gu + hm[1, 1] * gv + hm[1, 2]) / den
        return cv2.remap(mos, mx, my, interp, borderMode=cv2.BORDER_CONSTANT, borderValue=border)

    def _detail(self, pose: Pose) -> np.ndarray | None:
        """Multiplicative sub-texel detail for a flat-ground frame (float32 H x W), or None
        when the texels are coarse enough on the image (the usual case above ~7 m)."""
        if self.opt.detail_amplitude <= 0.0 or self.terrain.enabled:
            return None
        gsd = self.gsd_m(pose)
        if not (math.isfinite(gsd) and gsd > 0.0):
            return None
        px_per_texel = self.world.cfg.res_m_px / gsd
        fade = min(1.0, max(0.0, (px_per_texel - self.opt.detail_from_px) / self.opt.detail_from_px))
        if fade <= 0.0:
            return None
        # Ground point of every other pixel (half resolution, then resized: the cells are
        # several pixels wide whenever the detail shows).
        gu, gv = self.cam.undistorted_grid()
        gx, gy = unproject(homography_ground_to_image(pose, self.cam), gu[::2, ::2], gv[::2, ::2])
        ok = np.isfinite(gx) & np.isfinite(gy)
        gx, gy = np.where(ok, gx, 0.0), np.where(ok, gy, 0.0)
        seed = int(self.world.cfg.seed)
        total = np.zeros(gx.shape, np.float64)
        weights = (0.6, 0.4)
        for octave, (cell_m, wgt) in enumerate(zip(self.opt.detail_cells_m, weights)):
            fx, fy = gx / cell_m, gy / cell_m
            ix, iy = np.floor(fx), np.floor(fy)
            tx, ty = fx - ix, fy - iy
            tx, ty = tx * tx * (3 - 2 * tx), ty * ty * (3 - 2 * ty)
            ix, iy = ix.astype(np.int64), iy.astype(np.int64)
            salt = seed * 83492791 + octave * 2654435761

            def h(a: np.ndarray, b: np.ndarray) -> np.ndarray:
                return cell_hash01(a, b, salt)

            top = h(ix, iy) * (1 - tx) + h(ix + 1, iy) * tx
            bottom = h(ix, iy + 1) * (1 - tx) + h(ix + 1, iy + 1) * tx
            total += wgt * (top * (1 - ty) + bottom * ty)
        factor = 1.0 + 2.0 * self.opt.detail_amplitude * fade * (total - 0.5)
        factor = np.where(ok, factor, 1.0).astype(np.float32)
        return cv2.resize(factor, (self.cam.width_px, self.cam.height_px), interpolation=cv2.INTER_LINEAR)

    def _relief_haze(self, pose: Pose) -> np.ndarray:
        """Relief: pixels whose line of sight misses the terrain or exceeds max_range_m."""
        s = self.relief_nodes(pose)[2]
        far = (~(s <= self.opt.max_range_m)).astype(np.float32)
        u, v = self._node_map
        return cv2.remap(far, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE) > 0.5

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
        hit = self.axis_ground(pose)
        center = (hit[0], hit[1]) if hit is not None else None
        return Frame(t, gray, bgr, exposure_s, gain, blur, lvl, center, self.ground_under(pose))
