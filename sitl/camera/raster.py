"""Rasterise one world tile (grey texture + region class) from the vector layout.

A tile is drawn on a padded canvas (``PAD_PX`` texels each side) with all
objects whose bounding box meets the padded area, then cropped: because every
object and every noise value is defined in world / global-texel coordinates,
neighbouring tiles join without seams (the padding absorbs blur kernels).

Painter's order: meadow base -> block ground (lawns, lots, fields, grass,
water, tracks, paint lines) -> sidewalks, roads, road markings -> shadows
(buildings, cars, trees; sun from ``sun_azimuth_deg``) -> cars -> tree crowns
-> roofs -> grain, slow illumination variation, optics-like blur.

Grey levels are "scene radiance" in 0-255 DN before any camera effect.
"""

from __future__ import annotations

import math
from typing import Callable

import cv2
import numpy as np

from .layout import Block, Building, Layout, RoadSeg, bbox_overlap, oriented_rect
from .noise import mix_seed, value_noise, white_noise
from .regions import Region

PAD_PX = 12
SHIFT = 3
_SC = 1 << SHIFT

# Fixed noise fields: tag -> lattice cell size in texels (0.125 m texels by default).
_FIELDS = {"A": 256, "B": 64, "C": 16, "D": 5, "E": 3, "F": 10, "G": 2}
_FIELD_TAG = {k: 100 + n for n, k in enumerate(_FIELDS)}


class TileRaster:
    """Draw tile (tx, ty): ground square x in [tx*S, (tx+1)*S), y in [ty*S, (ty+1)*S), S = tile_px*res."""

    def __init__(self, layout: Layout, seed: int, res_m_px: float, tile_px: int, tx: int, ty: int,
                 grass_patch: np.ndarray, sun_azimuth_deg: float, sun_elevation_deg: float) -> None:
        self.lay = layout
        self.seed = seed
        self.res = res_m_px
        self.T = tile_px
        self.P = PAD_PX
        self.n = tile_px + 2 * PAD_PX
        self.X0 = tx * tile_px * res_m_px
        self.Y1 = (ty + 1) * tile_px * res_m_px
        self.gx0 = tx * tile_px - PAD_PX
        self.gy0 = -(ty + 1) * tile_px - PAD_PX
        p_m = PAD_PX * res_m_px
        self.bbox_m = (self.X0 - p_m, self.Y1 - (tile_px + PAD_PX) * res_m_px,
                       self.X0 + (tile_px + PAD_PX) * res_m_px, self.Y1 + p_m)
        self.patch = grass_patch
        az = math.radians(sun_azimuth_deg)
        self.sun = np.array([math.sin(az), math.cos(az)])  # horizontal unit vector towards the sun (E, N)
        self.shadow_per_m = 1.0 / math.tan(math.radians(sun_elevation_deg))
        self.img = np.zeros((self.n, self.n), np.float32)
        self.cls = np.full((self.n, self.n), int(Region.MEADOW), np.uint8)
        self._noise: dict[str, np.ndarray] = {}

    # ---- coordinate helpers --------------------------------------------------
    def N(self, key: str) -> np.ndarray:
        """Full-canvas value-noise field ``key`` (see ``_FIELDS``), cached."""
        a = self._noise.get(key)
        if a is None:
            a = value_noise(self.gx0, self.gy0, self.n, self.n, _FIELDS[key], mix_seed(self.seed, _FIELD_TAG[key]))
            self._noise[key] = a
        return a

    def px(self, pts_m: np.ndarray) -> np.ndarray:
        """World points (N, 2) -> fixed-point canvas pixel coords (N, 2) int32 for cv2 ``shift=SHIFT``."""
        c = ((pts_m[:, 0] - self.X0) / self.res + self.P - 0.5) * _SC
        r = ((self.Y1 - pts_m[:, 1]) / self.res + self.P - 0.5) * _SC
        return np.clip(np.round(np.stack([c, r], axis=1)), -(1 << 26), 1 << 26).astype(np.int32)

    def vec_px(self, v_m: np.ndarray) -> np.ndarray:
        """World displacement (2,) -> canvas displacement (col, row) in pixels."""
        return np.array([v_m[0] / self.res, -v_m[1] / self.res])

    def bbox_px(self, pts_m: np.ndarray, grow_m: float) -> tuple[int, int, int, int] | None:
        c = (pts_m[:, 0] - self.X0) / self.res + self.P - 0.5
        r = (self.Y1 - pts_m[:, 1]) / self.res + self.P - 0.5
        g = grow_m / self.res + 2
        c0, c1 = max(0, int(math.floor(c.min() - g))), min(self.n, int(math.ceil(c.max() + g)) + 1)
        r0, r1 = max(0, int(math.floor(r.min() - g))), min(self.n, int(math.ceil(r.max() + g)) + 1)
        if c0 >= c1 or r0 >= r1:
            return None
        return r0, r1, c0, c1

    def xy(self, r0: int, r1: int, c0: int, c1: int) -> tuple[np.ndarray, np.ndarray]:
        """Metric coordinates of canvas texel centres: x (1, w), y (h, 1), float64."""
        x = self.X0 + (np.arange(c0, c1, dtype=np.float64) - self.P + 0.5) * self.res
        y = self.Y1 - (np.arange(r0, r1, dtype=np.float64) - self.P + 0.5) * self.res
        return x[None, :], y[:, None]

    def th(self, width_m: float) -> int:
        """Line width in metres -> cv2 thickness in pixels (>= 1)."""
        return max(1, int(round(width_m / self.res)))

    # ---- fills ---------------------------------------------------------------
    def _apply(self, mask: np.ndarray, r0: int, c0: int, region: Region | None,
               tex: Callable[[int, int, int, int], np.ndarray]) -> None:
        m = mask.view(bool)
        if not m.any():
            return
        h, w = mask.shape
        t = tex(r0, r0 + h, c0, c0 + w)
        np.copyto(self.img[r0:r0 + h, c0:c0 + w], np.broadcast_to(t, (h, w)), where=m)
        if region is not None:
            self.cls[r0:r0 + h, c0:c0 + w][m] = int(region)

    def fill_poly(self, pts_m: np.ndarray, region: Region | None,
                  tex: Callable[[int, int, int, int], np.ndarray]) -> None:
        """Fill polygon ``pts_m`` with texture function ``tex(r0, r1, c0, c1)``."""
        bb = self.bbox_px(pts_m, 0.0)
        if bb is None:
            return
        r0, r1, c0, c1 = bb
        mask = np.zeros((r1 - r0, c1 - c0), np.uint8)
        cv2.fillPoly(mask, [self.px(pts_m) - np.array([c0 * _SC, r0 * _SC], np.int32)], 1, cv2.LINE_8, SHIFT)
        self._apply(mask, r0, c0, region, tex)

    def fill_line(self, pts_m: np.ndarray, width_m: float, region: Region | None,
                  tex: Callable[[int, int, int, int], np.ndarray], closed: bool = False) -> None:
        """Fill a thick polyline with a texture."""
        bb = self.bbox_px(pts_m, width_m)
        if bb is None:
            return
        r0, r1, c0, c1 = bb
        mask = np.zeros((r1 - r0, c1 - c0), np.uint8)
        cv2.polylines(mask, [self.px(pts_m) - np.array([c0 * _SC, r0 * _SC], np.int32)], closed, 1,
                      self.th(width_m), cv2.LINE_8, SHIFT)
        self._apply(mask, r0, c0, region, tex)

    # ---- textures ------------------------------------------------------------
    def style_tex(self, style: str, tone: float) -> Callable[[int, int, int, int], np.ndarray]:
        """Texture function for a named area style with base ``tone``."""
        N = self.N

        def f(r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
            s = np.s_[r0:r1, c0:c1]
            if style == "meadow":
                return self.meadow[s] + np.float32(tone - 120.0)
            if style == "lawn":
                return tone + 5 * N("B")[s] + 6 * N("C")[s] + 6 * N("D")[s] + 5 * N("E")[s]
            if style == "concrete":
                x, y = self.xy(r0, r1, c0, c1)
                joints = ((np.abs(np.mod(x, 5.0) - 2.5) > 2.42) | (np.abs(np.mod(y, 5.0) - 2.5) > 2.42))
                return tone + 5 * N("B")[s] + 3 * N("D")[s] - np.float32(14.0) * joints.astype(np.float32)
            if style == "asphalt":
                return 82 + tone + 4 * N("B")[s] + 5 * N("E")[s] + 3 * N("C")[s]
            if style == "soil":
                return tone + 8 * N("C")[s] + 6 * N("D")[s] + 3 * N("G")[s]
            if style == "water":
                return tone + 3 * N("B")[s] + 1.5 * N("D")[s]
            if style == "pool":
                return tone + 2 * N("C")[s]
            if style == "forest_floor":
                return tone + 8 * N("C")[s] + 8 * N("E")[s]
            raise ValueError(f"unknown style {style!r}")

        return f

    def field_tex(self, fp, theta_rad: float) -> Callable[[int, int, int, int], np.ndarray]:  # noqa: ANN001
        """Crop-row texture; rows run along ``theta_rad`` (CCW from east)."""
        N = self.N

        def f(r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
            s = np.s_[r0:r1, c0:c1]
            x, y = self.xy(r0, r1, c0, c1)
            q = -x * math.sin(theta_rad) + y * math.cos(theta_rad)  # across-row coordinate (m)
            row = np.cos(q * (2 * math.pi / fp.period_m)).astype(np.float32)
            if fp.style == "crop":
                t = np.mod(q, fp.tram_m) - fp.tram_m / 2
                d = np.minimum(np.abs(t - 0.9), np.abs(t + 0.9)).astype(np.float32)
                return (fp.base + fp.amp * row * (0.7 + 0.3 * N("C")[s]) + 6 * N("B")[s] + 3 * N("D")[s]
                        - 16 * np.exp(-(d / 0.25) ** 2))
            if fp.style == "plowed":
                rr = np.sign(row) * np.sqrt(np.abs(row))
                return fp.base + fp.amp * rr + 7 * N("G")[s] + 5 * N("B")[s] + 3 * N("C")[s]
            if fp.style == "stubble":
                sw = np.cos(q * (2 * math.pi / 5.5)).astype(np.float32)
                return fp.base + fp.amp * row + 7 * sw + 4 * N("C")[s] + 3 * N("D")[s]
            return fp.base + 9 * N("B")[s] + 8 * N("C")[s] + 4 * N("D")[s]  # pasture

        return f

    def grass_tex(self, g) -> Callable[[int, int, int, int], np.ndarray]:  # noqa: ANN001
        """Near-periodic grass: world-fixed tileable patch + mowing stripes + faint non-periodic noise."""
        n = self.patch.shape[0]

        def f(r0: int, r1: int, c0: int, c1: int) -> np.ndarray:
            rows = np.mod(self.gy0 + np.arange(r0, r1), n)
            cols = np.mod(self.gx0 + np.arange(c0, c1), n)
            per = self.patch[rows[:, None], cols[None, :]]
            x, y = self.xy(r0, r1, c0, c1)
            coord = x if g.stripe_axis == 1 else y
            stripes = (g.stripe_amp * np.tanh(2.5 * np.sin(coord * (math.pi / g.stripe_w_m)))).astype(np.float32)
            return g.base + 7.5 * per + stripes + 1.5 * self.N("A")[r0:r1, c0:c1] + 2.0 * self.N("D")[r0:r1, c0:c1]

        return f

    # ---- layers --------------------------------------------------------------
    def _block_ground(self, b: Block) -> None:
        bb = self.bbox_m
        for a in b.areas:
            if bbox_overlap(_pbbox(a.pts_m), bb):
                self.fill_poly(a.pts_m, a.region, self.style_tex(a.style, a.tone))
        for fp in b.fields:
            if not bbox_overlap(_pbbox(fp.pts_m), bb):
                continue
            if fp.headland_m > 0:
                self.fill_poly(fp.pts_m, Region.FIELD, self.field_tex(fp, fp.theta_rad + math.pi / 2))
                x0, y0 = fp.pts_m.min(axis=0)
                x1, y1 = fp.pts_m.max(axis=0)
                h = fp.headland_m
                inner = np.array([[x0 + h, y0 + h], [x1 - h, y0 + h], [x1 - h, y1 - h], [x0 + h, y1 - h]])
                self.fill_poly(inner, Region.FIELD, self.field_tex(fp, fp.theta_rad))
            else:
                self.fill_poly(fp.pts_m, Region.FIELD, self.field_tex(fp, fp.theta_rad))
        for g in b.grass:
            if bbox_overlap(_pbbox(g.pts_m), bb):
                self.fill_poly(g.pts_m, Region.GRASS, self.grass_tex(g))
        for ln in b.lines:
            if not bbox_overlap(_pbbox(ln.pts_m, ln.width_m), bb):
                continue
            if ln.region is None:  # paint line (fences, parking stalls)
                cv2.polylines(self.img, [self.px(ln.pts_m)], ln.closed, float(ln.tone), self.th(ln.width_m),
                              cv2.LINE_8, SHIFT)
            else:
                style = "soil" if ln.region == Region.SOIL else "concrete"
                self.fill_line(ln.pts_m, ln.width_m, ln.region, self.style_tex(style, ln.tone), ln.closed)

    def _roads(self, segs: list[RoadSeg]) -> None:
        if not segs:
            return
        n = self.n
        side = [s for s in segs if s.sidewalk_m > 0]
        if side:
            m = np.zeros((n, n), np.uint8)
            for s in side:
                cv2.polylines(m, [self.px(s.pts_m)], False, 1, self.th(s.width_m + 2 * s.sidewalk_m), cv2.LINE_8, SHIFT)
            self._apply(m, 0, 0, Region.PAVED, self.style_tex("concrete", 158.0))
        m = np.zeros((n, n), np.uint8)
        tone = np.zeros((n, n), np.float32)
        for s in segs:
            p = self.px(s.pts_m)
            cv2.polylines(m, [p], False, 1, self.th(s.width_m), cv2.LINE_8, SHIFT)
            cv2.polylines(tone, [p], False, float(s.tone), self.th(s.width_m), cv2.LINE_8, SHIFT)
        asphalt = self.style_tex("asphalt", 0.0)
        self._apply(m, 0, 0, Region.ROAD, lambda r0, r1, c0, c1: asphalt(r0, r1, c0, c1) + tone[r0:r1, c0:c1])
        paint = np.zeros((n, n), np.uint8)
        for s in segs:
            self._markings(s, paint)
        if paint.any():
            a = paint.astype(np.float32) * np.float32(1.0 / 255.0)
            target = 200.0 + 12.0 * self.N("C")
            self.img += a * (target - self.img)

    def _markings(self, s: RoadSeg, paint: np.ndarray) -> None:
        pts = s.pts_m
        cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
        a0, a1 = s.gap_start_m, cum[-1] - s.gap_end_m
        if a1 - a0 < 2.0:
            return

        def at(sv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            sv = np.asarray(sv, dtype=np.float64)
            p = np.stack([np.interp(sv, cum, pts[:, 0]), np.interp(sv, cum, pts[:, 1])], axis=1)
            q = np.stack([np.interp(sv + 0.5, cum, pts[:, 0]) - np.interp(sv - 0.5, cum, pts[:, 0]),
                          np.interp(sv + 0.5, cum, pts[:, 1]) - np.interp(sv - 0.5, cum, pts[:, 1])], axis=1)
            q /= np.maximum(np.hypot(q[:, 0], q[:, 1]), 1e-9)[:, None]
            return p, np.stack([-q[:, 1], q[:, 0]], axis=1)

        bb = self.bbox_m
        lines: list[tuple[np.ndarray, float]] = []
        if s.centerline:
            period, dash = (12.0, 4.0) if s.main else (9.0, 3.0)
            for k in range(math.floor(a0 / period), math.ceil(a1 / period) + 1):
                u0, u1 = max(a0, k * period), min(a1, k * period + dash)
                if u1 > u0:
                    p, _ = at(np.array([u0, (u0 + u1) / 2, u1]))
                    lines.append((p, 0.15))
        if s.edge_lines:
            sv = np.append(np.arange(a0, a1, 3.0), a1)
            p, nrm = at(sv)
            for sgn in (-1.0, 1.0):
                lines.append((p + sgn * nrm * (s.width_m / 2 - 0.5), 0.2))
        for flag, (u0, u1) in ((s.zebra_start, (a0 + 0.5, a0 + 3.5)), (s.zebra_end, (a1 - 3.5, a1 - 0.5))):
            if flag and a1 - a0 > 10:
                p, nrm = at(np.array([u0, u1]))
                for q in np.arange(-s.width_m / 2 + 0.8, s.width_m / 2 - 0.5, 1.1):
                    lines.append((p + nrm * q, 0.55))
        for p, w in lines:
            if bbox_overlap(_pbbox(p, 1.0), bb):
                cv2.polylines(paint, [self.px(p)], False, 255, self.th(w), cv2.LINE_AA, SHIFT)

    def _shadows(self, blocks: list[Block], trees: list[tuple[np.ndarray, np.ndarray]]) -> None:
        sh = np.zeros((self.n, self.n), np.uint8)
        bb = self.bbox_m
        drew = False
        for b in blocks:
            for bd in b.buildings:
                fp = bd.footprint()
                h_eff = bd.height_m * (1.0 if bd.roof == "flat" else 0.75)  # pitched roofs: eaves + part of the ridge
                sv = -self.sun * h_eff * self.shadow_per_m
                allp = np.vstack([fp, fp + sv])
                if bbox_overlap(_pbbox(allp), bb):
                    hull = cv2.convexHull(allp.astype(np.float32)).reshape(-1, 2).astype(np.float64)
                    cv2.fillPoly(sh, [self.px(hull)], 255, cv2.LINE_8, SHIFT)
                    drew = True
            for c in b.cars:
                fp = oriented_rect(c.cx, c.cy, c.half_len_m, c.half_wid_m, c.angle_rad)
                allp = np.vstack([fp, fp - self.sun * 1.6 * self.shadow_per_m])
                if bbox_overlap(_pbbox(allp), bb):
                    hull = cv2.convexHull(allp.astype(np.float32)).reshape(-1, 2).astype(np.float64)
                    cv2.fillPoly(sh, [self.px(hull)], 255, cv2.LINE_8, SHIFT)
                    drew = True
        for blobs, info in trees:
            off = -self.sun[None, :] * (info[:, 4:5] * self.shadow_per_m)  # (N, 2) shadow offsets (m)
            ctr = (info[:, None, :2] + off[:, None, :] + blobs[:, :, :2]).reshape(-1, 2)
            cp = self.px(ctr).tolist()
            rp = (blobs[:, :, 2].ravel() * (_SC / self.res)).astype(np.int64).tolist()
            for (cx, cy), r in zip(cp, rp):
                cv2.circle(sh, (cx, cy), r, 255, -1, cv2.LINE_8, SHIFT)
            drew = drew or len(rp) > 0
        if drew:
            shf = cv2.GaussianBlur(sh, (0, 0), 1.3).astype(np.float32)
            self.img *= 1.0 - np.float32(0.45 / 255.0) * shf

    def _cars(self, blocks: list[Block]) -> None:
        bb = self.bbox_m
        for b in blocks:
            for c in b.cars:
                body = oriented_rect(c.cx, c.cy, c.half_len_m, c.half_wid_m, c.angle_rad)
                if not bbox_overlap(_pbbox(body), bb):
                    continue
                cv2.fillPoly(self.img, [self.px(body)], float(c.tone), cv2.LINE_8, SHIFT)
                u = np.array([math.cos(c.angle_rad), math.sin(c.angle_rad)])
                if c.half_len_m < 3.0:  # car: windscreen and rear window
                    for off, hl, k in ((0.25, 0.2, 0.35), (-0.55, 0.12, 0.45)):
                        w = oriented_rect(c.cx + u[0] * off * c.half_len_m * 2, c.cy + u[1] * off * c.half_len_m * 2,
                                          hl * c.half_len_m * 2, c.half_wid_m * 0.85, c.angle_rad)
                        cv2.fillPoly(self.img, [self.px(w)], float(c.tone * k + 10), cv2.LINE_8, SHIFT)
                else:  # truck: cab
                    w = oriented_rect(c.cx + u[0] * c.half_len_m * 0.85, c.cy + u[1] * c.half_len_m * 0.85,
                                      c.half_len_m * 0.15, c.half_wid_m, c.angle_rad)
                    cv2.fillPoly(self.img, [self.px(w)], float(c.tone * 0.6), cv2.LINE_8, SHIFT)

    def _trees(self, trees: list[tuple[np.ndarray, np.ndarray]]) -> None:
        if not trees:
            return
        n = self.n
        mask = np.zeros((n, n), np.uint8)
        off = np.zeros((n, n), np.float32)
        hl = np.array([self.sun[0], -self.sun[1]])  # unit vector towards the sun, canvas (col, row)
        for blobs, info in trees:
            ctr = (info[:, None, :2] + blobs[:, :, :2]).reshape(-1, 2)
            cp = self.px(ctr)
            rp = blobs[:, :, 2].ravel() * (_SC / self.res)
            hc = (cp + 0.35 * rp[:, None] * hl[None, :]).astype(np.int64).tolist()
            tones = np.repeat(info[:, 3], blobs.shape[1]).tolist()
            for (cx, cy), (hx, hy), r, tone in zip(cp.tolist(), hc, rp.tolist(), tones):
                cv2.circle(mask, (cx, cy), int(r), 1, -1, cv2.LINE_8, SHIFT)
                cv2.circle(off, (cx, cy), int(r), tone, -1, cv2.LINE_8, SHIFT)
                cv2.circle(off, (hx, hy), int(0.55 * r), tone + 16.0, -1, cv2.LINE_8, SHIFT)
        if not mask.any():
            return
        off = cv2.GaussianBlur(off, (0, 0), 1.6)
        mb = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), 1.6)
        canopy = 64 + off + 9 * self.N("E") + 7 * self.N("F") - 16 * (1.0 - mb)
        m = mask.view(bool)
        self.img[m] = canopy[m]
        self.cls[m] = int(Region.TREE)

    def _buildings(self, blocks: list[Block]) -> None:
        bb = self.bbox_m
        drawn = np.zeros((self.n, self.n), np.uint8)
        for b in blocks:
            for bd in b.buildings:
                fp = bd.footprint()
                if not bbox_overlap(_pbbox(fp), bb):
                    continue
                self._roof(bd, fp)
                cv2.fillPoly(drawn, [self.px(fp)], 1, cv2.LINE_8, SHIFT)
        m = drawn.view(bool)
        if m.any():
            self.img[m] += (4 * self.N("D") + 3 * self.N("B"))[m]
            self.cls[m] = int(Region.BUILDING)

    def _roof(self, bd: Building, fp: np.ndarray) -> None:
        u = np.array([math.cos(bd.angle_rad), math.sin(bd.angle_rad)])
        v = np.array([-u[1], u[0]])
        c = np.array([bd.cx, bd.cy])
        p1, p2, p3, p4 = fp
        img = self.img
        if bd.roof == "flat":
            cv2.fillPoly(img, [self.px(fp)], float(bd.tone), cv2.LINE_8, SHIFT)
            cv2.polylines(img, [self.px(fp)], True, float(min(250.0, bd.tone + 22)), self.th(0.45), cv2.LINE_8, SHIFT)
            sv = -self.sun * 1.0 * self.shadow_per_m
            for kind, dx, dy, hl, hw, tone in bd.details:
                box = oriented_rect(dx, dy, hl, hw, bd.angle_rad)
                if kind == "box":
                    cv2.fillPoly(img, [self.px(box + sv)], float(bd.tone * 0.6), cv2.LINE_8, SHIFT)
                cv2.fillPoly(img, [self.px(box)], float(tone), cv2.LINE_8, SHIFT)
            return
        rh = max(bd.half_len_m - bd.half_wid_m, 0.5) if bd.roof == "hip" else bd.half_len_m
        r1, r2 = c - rh * u, c + rh * u
        faces = [(np.array([p1, p2, r2, r1]), -v), (np.array([p4, p3, r2, r1]), v)]
        if bd.roof == "hip":
            faces += [(np.array([p1, p4, r1]), -u), (np.array([p2, p3, r2]), u)]
        for poly, nrm in faces:
            shade = bd.tone + 24.0 * float(nrm @ self.sun)
            cv2.fillPoly(img, [self.px(poly)], float(np.clip(shade, 5, 250)), cv2.LINE_8, SHIFT)
        cv2.polylines(img, [self.px(np.array([r1, r2]))], False, float(min(250.0, bd.tone + 30)), self.th(0.25),
                      cv2.LINE_8, SHIFT)
        cv2.polylines(img, [self.px(fp)], True, float(bd.tone * 0.7), 1, cv2.LINE_8, SHIFT)

    # ---- main ----------------------------------------------------------------
    def render(self) -> tuple[np.ndarray, np.ndarray]:
        """Return (grey uint8 (T, T), region uint8 (T, T)); row 0 is the north edge."""
        N = self.N
        self.meadow = (120 + 11 * N("A") + 8 * N("B") + 7 * N("C") + 7 * N("D") + 5 * N("E")).astype(np.float32)
        self.img[:] = self.meadow
        bb = self.bbox_m
        blocks = self.lay.blocks_in(bb)
        for b in blocks:
            self._block_ground(b)
        self._roads(self.lay.roads_in(bb))
        trees = []
        for b in blocks:
            if len(b.tree_info) == 0:
                continue
            info = b.tree_info
            g = 1.25 * info[:, 2] + info[:, 4] * self.shadow_per_m + 1.0  # blobs reach 1.2 r from the centre
            sel = ((info[:, 0] + g >= bb[0]) & (info[:, 0] - g <= bb[2])
                   & (info[:, 1] + g >= bb[1]) & (info[:, 1] - g <= bb[3]))
            if sel.any():
                trees.append((b.tree_blobs[sel], info[sel]))
        self._shadows(blocks, trees)
        self._cars(blocks)
        self._trees(trees)
        self._buildings(blocks)
        img = self.img
        img += 3.0 * white_noise(self.gx0, self.gy0, self.n, self.n, mix_seed(self.seed, 0x6A1))
        img *= 1.0 + 0.04 * N("A")
        img = cv2.GaussianBlur(img, (0, 0), 0.55)
        P, T = self.P, self.T
        gray = np.clip(img[P:P + T, P:P + T] + 0.5, 0, 255).astype(np.uint8)
        return gray, self.cls[P:P + T, P:P + T].copy()


def _pbbox(pts: np.ndarray, grow_m: float = 0.0) -> tuple[float, float, float, float]:
    return (float(pts[:, 0].min()) - grow_m, float(pts[:, 1].min()) - grow_m,
            float(pts[:, 0].max()) + grow_m, float(pts[:, 1].max()) + grow_m)
