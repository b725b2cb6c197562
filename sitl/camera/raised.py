"""Raised objects with true parallax, and wind-blown vegetation (issue 14, the hard world).

The ground texture (``raster.py``) draws roofs and tree crowns where they stand, flat on the
ground: seen from any pose they move with the ground. With ``RenderOptions.parallax`` the
renderer draws them where a camera would see them, on top of the ground image:

* **Buildings** are prisms. Far to near, each building in view gets the walls that face the
  camera (a quad between the footprint on the ground and the roof outline at the height the
  shadows use: the eaves plus part of the ridge; lit or shaded by the sun, a dark line per
  3 m storey), then its roof: the tile's own roof texture sampled on the roof's plane at
  that height (exact for flat roofs; a pitched roof as one plane). A roof therefore moves
  faster across the image than the ground under it, hides the ground behind it and shows
  walls towards the image's edges. Its flat copy on the ground is always covered (a convex
  prism seen from above its roof hides its own footprint).
* **Tree crowns** are lifted to their height in bands of ``TREE_BAND_M`` (each crown's blobs
  projected at its band's height above the terrain under it, filled with the tile's crown
  texture sampled on that band's plane). The flat crowns left uncovered on the ground
  become the shade under the trees (a blurred, darkened copy: no crown texture).

Not modelled: occlusion between objects beyond the painter's order (buildings far to near,
after all crowns), walls' own texture beyond the storey lines, pitched roof faces at their
true slope, a camera below a roof (such a building stays flat).

``RenderOptions.vegetation_noise`` (amplitude, 0 = off) multiplies the grass, meadow, field
and tree pixels by a world-anchored noise field (cells of ``VEG_CELL_M``) redrawn every
``VEG_GUST_S`` of the frame time: grass and leaves that move in the wind between two views,
so that their texture matches neither the previous frame exactly nor the map at all.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING

import cv2
import numpy as np

from .geometry import ground_to_pixel, homography_ground_to_image, unproject
from .noise import cell_hash01
from .pose import Pose
from .regions import Region

if TYPE_CHECKING:  # pragma: no cover
    from .render import Renderer

TREE_BAND_M = 3.0          # crowns are lifted in height bands this wide
STOREY_M = 3.0             # a dark line on the walls every storey
MIN_CLEARANCE_M = 0.5      # a camera closer than this above a roof leaves it flat
VEG_CELL_M = 0.5           # wind noise cell (world-anchored)
VEG_GUST_S = 0.25          # the wind noise is redrawn this often (frame time)
_VEGETATION = (Region.MEADOW, Region.FIELD, Region.TREE, Region.GRASS)


def _lifted(pose: Pose, z_m: float) -> Pose:
    """The pose as seen from a plane ``z_m`` above the datum (project with z = 0)."""
    return dataclasses.replace(pose, z_u_m=pose.z_u_m - z_m)


class RaisedObjects:
    """Draws buildings and crowns with parallax over a rendered ground image."""

    def __init__(self, renderer: "Renderer") -> None:
        self.r = renderer
        az = math.radians(renderer.world.cfg.sun_azimuth_deg)
        self.sun_xy = np.array([math.sin(az), math.cos(az)])  # towards the sun (east, north)

    # ---- helpers -----------------------------------------------------------------------
    def _project(self, pose: Pose, z_m: float, xy: np.ndarray) -> np.ndarray | None:
        """Distorted pixels of points (N, 2) at height ``z_m``; None if any is behind the camera."""
        px, front = ground_to_pixel(_lifted(pose, z_m), self.r.cam, xy)
        if not bool(front.all()) or not np.all(np.isfinite(px)):
            return None
        return px

    def _plane_sample(self, pose: Pose, z_m: float, mos: tuple, roi: tuple[int, int, int, int],
                      interp: int, border: int) -> np.ndarray:
        """The mosaic seen on the horizontal plane at ``z_m`` in the pixel box ``roi``."""
        arr, x0, y1, res = mos
        u0, v0, u1, v1 = roi
        a = np.array([[res, 0.0, x0 + 0.5 * res], [0.0, -res, y1 - 0.5 * res], [0.0, 0.0, 1.0]])
        h_img = homography_ground_to_image(_lifted(pose, z_m), self.r.cam) @ a
        if not self.r.cam.has_distortion:  # one projective warp of the box (fast path)
            shift = np.array([[1.0, 0.0, -u0], [0.0, 1.0, -v0], [0.0, 0.0, 1.0]])
            return cv2.warpPerspective(arr, shift @ h_img, (u1 - u0, v1 - v0), flags=interp,
                                       borderMode=cv2.BORDER_CONSTANT, borderValue=border)
        gu, gv = self.r.cam.undistorted_grid()
        mx, my = unproject(h_img, gu[v0:v1, u0:u1], gv[v0:v1, u0:u1])
        return cv2.remap(arr, mx.astype(np.float32), my.astype(np.float32), interp, borderMode=cv2.BORDER_CONSTANT, borderValue=border)

    @staticmethod
    def _roi(mask: np.ndarray) -> tuple[int, int, int, int] | None:
        pts = cv2.findNonZero(mask)
        if pts is None:
            return None
        x, y, w, h = cv2.boundingRect(pts)
        return x, y, x + w, y + h

    # ---- the overlay -------------------------------------------------------------------
    def apply(self, pose: Pose, bbox: tuple[float, float, float, float], mos: tuple, img: np.ndarray,
              what: str, ground_cls: np.ndarray | None) -> np.ndarray:
        """``img`` (the ground image, ``what`` = gray or cls) with crowns and buildings drawn
        at their height. ``mos`` is the mosaic the ground was warped from (same kind);
        ``ground_cls`` the ground's region classes (for the shade under lifted crowns)."""
        out = img.copy()
        gray = what == "gray"
        interp = cv2.INTER_LINEAR if gray else cv2.INTER_NEAREST
        border = self.r.opt.haze_dn if gray else int(Region.NONE)
        covered = np.zeros(img.shape, np.uint8)
        blocks = self.r.world.layout.blocks_in(bbox)
        self._crowns(pose, blocks, bbox, mos, out, covered, interp, border)
        if gray and ground_cls is not None:
            shade = (ground_cls == int(Region.TREE)) & (covered == 0)
            if shade.any():
                dim = cv2.blur(img, (15, 15)).astype(np.float32) * 0.55
                out[shade] = dim[shade].astype(np.uint8)
        self._buildings(pose, blocks, bbox, mos, out, interp, border, gray)
        return out

    def _crowns(self, pose: Pose, blocks: list, bbox: tuple, mos: tuple, out: np.ndarray, covered: np.ndarray,
                interp: int, border: int) -> None:
        terrain = self.r.terrain
        x0, y0, x1, y1 = bbox
        centres, radii, tops = [], [], []
        for b in blocks:
            info, blobs = b.tree_info, b.tree_blobs
            if len(info) == 0:
                continue
            sel = (info[:, 0] > x0 - 10) & (info[:, 0] < x1 + 10) & (info[:, 1] > y0 - 10) & (info[:, 1] < y1 + 10)
            if not sel.any():
                continue
            info, blobs = info[sel], blobs[sel]
            base = terrain.height_m(info[:, 0], info[:, 1]) if terrain.enabled else np.zeros(len(info))
            top = base + info[:, 4]
            centres.append((info[:, None, :2] + blobs[:, :, :2]).reshape(-1, 2))
            radii.append(blobs[:, :, 2].ravel())
            tops.append(np.repeat(top, blobs.shape[1]))
        if not centres:
            return
        c, rad, top = np.vstack(centres), np.concatenate(radii), np.concatenate(tops)
        band = np.round(top / TREE_BAND_M) * TREE_BAND_M
        h, w = out.shape[:2]
        for zb in np.unique(band):
            if pose.z_u_m - zb < MIN_CLEARANCE_M:
                continue
            k = band == zb
            cp = c[k]
            px, front = ground_to_pixel(_lifted(pose, float(zb)), self.r.cam, cp)
            pr, _ = ground_to_pixel(_lifted(pose, float(zb)), self.r.cam, cp + np.column_stack([rad[k], 0 * rad[k]]))
            ok = front & np.all(np.isfinite(px), axis=1) & np.all(np.isfinite(pr), axis=1)
            if not ok.any():
                continue
            rpx = np.hypot(*(pr - px).T)
            mask = np.zeros((h, w), np.uint8)
            for (u, v), r in zip(px[ok], rpx[ok]):
                if -r < u < w + r and -r < v < h + r:
                    cv2.circle(mask, (int(round(u * 16)), int(round(v * 16))), max(1, int(round(r * 16))), 1, -1,
                               cv2.LINE_8, 4)
            roi = self._roi(mask)
            if roi is None:
                continue
            u0, v0, u1, v1 = roi
            sample = self._plane_sample(pose, float(zb), mos, roi, interp, border)
            m = mask[v0:v1, u0:u1].view(bool)
            out[v0:v1, u0:u1][m] = sample[m]
            covered[v0:v1, u0:u1][m] = 1

    def _buildings(self, pose: Pose, blocks: list, bbox: tuple, mos: tuple, out: np.ndarray, interp: int,
                   border: int, gray: bool) -> None:
        terrain = self.r.terrain
        cam_xy = np.array([pose.x_e_m, pose.y_n_m])
        items = []
        for b in blocks:
            for bd in b.buildings:
                fp = bd.footprint()
                if fp[:, 0].max() < bbox[0] or fp[:, 0].min() > bbox[2] or fp[:, 1].max() < bbox[1] \
                        or fp[:, 1].min() > bbox[3]:
                    continue
                items.append((float(np.hypot(bd.cx - cam_xy[0], bd.cy - cam_xy[1])), bd, fp))
        items.sort(key=lambda t: -t[0])  # far to near
        h_img, w_img = out.shape[:2]
        for _, bd, fp in items:
            base = float(terrain.height_m(bd.cx, bd.cy)) if terrain.enabled else 0.0
            h_eff = bd.height_m * (1.0 if bd.roof == "flat" else 0.75)
            top = base + h_eff
            if pose.z_u_m - top < MIN_CLEARANCE_M:
                continue
            p_base = self._project(pose, base, fp)
            p_top = self._project(pose, top, fp)
            if p_base is None or p_top is None:
                continue
            allp = np.vstack([p_base, p_top])
            if allp[:, 0].max() < 0 or allp[:, 1].max() < 0 or allp[:, 0].min() >= w_img or allp[:, 1].min() >= h_img:
                continue
            ctr = fp.mean(axis=0)
            for i in range(4):
                a, b2 = fp[i], fp[(i + 1) % 4]
                mid = 0.5 * (a + b2)
                n = np.array([b2[1] - a[1], a[0] - b2[0]])
                n /= max(float(np.hypot(*n)), 1e-9)
                if n @ (mid - ctr) < 0:
                    n = -n
                if n @ (cam_xy - mid) <= 0:
                    continue  # the wall faces away from the camera
                quad = np.array([p_base[i], p_base[(i + 1) % 4], p_top[(i + 1) % 4], p_top[i]])
                if gray:
                    lit = max(0.0, float(n @ self.sun_xy))
                    tone = float(np.clip(bd.tone * (0.5 + 0.4 * lit) + 15.0, 5, 245))
                    cv2.fillPoly(out, [np.round(quad * 16).astype(np.int32)], tone, cv2.LINE_8, 4)
                    for k in range(1, int(h_eff // STOREY_M) + 1):
                        z = base + k * STOREY_M
                        if z >= top - 0.3:
                            break
                        pl = self._project(pose, z, np.array([a, b2]))
                        if pl is not None:
                            cv2.line(out, tuple(int(round(v * 16)) for v in pl[0]),
                                     tuple(int(round(v * 16)) for v in pl[1]), tone * 0.6, 1, cv2.LINE_AA, 4)
                else:
                    cv2.fillPoly(out, [np.round(quad * 16).astype(np.int32)], int(Region.BUILDING), cv2.LINE_8, 4)
            mask = np.zeros((h_img, w_img), np.uint8)
            cv2.fillPoly(mask, [np.round(p_top * 16).astype(np.int32)], 1, cv2.LINE_8, 4)
            roi = self._roi(mask)
            if roi is None:
                continue
            u0, v0, u1, v1 = roi
            sample = self._plane_sample(pose, top, mos, roi, interp, border)
            m = mask[v0:v1, u0:u1].view(bool)
            out[v0:v1, u0:u1][m] = sample[m]


def vegetation_noise(pose: Pose, renderer: "Renderer", img: np.ndarray, cls: np.ndarray, amplitude: float,
                     seed: int) -> np.ndarray:
    """``img`` with its vegetation pixels multiplied by wind noise (see the module's docstring)."""
    veg = np.isin(cls, [int(v) for v in _VEGETATION])
    if amplitude <= 0.0 or not veg.any():
        return img
    cam = renderer.cam
    gu, gv = cam.undistorted_grid()
    gx, gy = unproject(homography_ground_to_image(dataclasses.replace(
        pose, z_u_m=max(pose.z_u_m - renderer.ground_under(pose), 1e-3)), cam), gu[::4, ::4], gv[::4, ::4])
    ok = np.isfinite(gx) & np.isfinite(gy)
    ix = np.floor(np.where(ok, gx, 0.0) / VEG_CELL_M).astype(np.int64)
    iy = np.floor(np.where(ok, gy, 0.0) / VEG_CELL_M).astype(np.int64)
    gust = int(math.floor(pose.t_s / VEG_GUST_S))
    n = cell_hash01(ix, iy, seed * 83492791 + gust * 2654435761).astype(np.float32) - 0.5
    factor = cv2.resize(np.where(ok, 1.0 + 2.0 * amplitude * n, 1.0).astype(np.float32),
                        (img.shape[1], img.shape[0]), interpolation=cv2.INTER_LINEAR)
    out = img.astype(np.float32)
    out[veg] *= factor[veg]
    return np.clip(out, 0, 255).astype(np.uint8)
