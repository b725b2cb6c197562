"""Seeded, lazily tiled ground texture of the synthetic world.

Frame: local ENU, ``x_e_m`` east, ``y_n_m`` north, metres; ground is the plane
z = 0, or with ``relief_m > 0`` the height field ``World.terrain`` (sitl/terrain.py, shared
with the fake autopilot's rangefinder; the texture is draped over it as seen from above). The world is unbounded (tiles are generated on demand from the seed);
benchmarks normally stay within a few km of the origin.

Tiles: ``tile_px`` x ``tile_px`` texels of ``res_m_px`` metres (defaults
512 px x 0.125 m = 64 m). Tile (tx, ty) covers ``x in [tx*64, (tx+1)*64)``,
``y in [ty*64, (ty+1)*64)``; its array row 0 is the *north* edge. Each tile
keeps a grey mip pyramid (``levels``, 2x2 box averages: 0.125, 0.25, 0.5,
1 m/px) and a region-class map (uint8 :class:`Region`). Tiles live in an LRU
cache of ``max_cached_tiles`` entries; see :meth:`World.tile_nbytes` for the
memory per tile (~0.58 MiB at defaults, so 192 tiles ~ 112 MiB).
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..terrain import Terrain
from .layout import BLOCK_KINDS, Layout
from .noise import mix_seed, periodic_patch
from .raster import TileRaster
from .regions import Region


@dataclass
class WorldConfig:
    """World generation parameters (all deterministic for a given ``seed``)."""

    seed: int = 1
    res_m_px: float = 0.125       # ground size of a level-0 texel (m)
    tile_px: int = 512            # texels per tile side (must be divisible by 2**(levels-1))
    levels: int = 4               # mip levels (0 .. levels-1)
    max_cached_tiles: int = 192   # LRU capacity (tiles)
    block_m: float = 220.0        # nominal road-grid spacing (m)
    sun_azimuth_deg: float = 150.0   # direction *towards* the sun, clockwise from north (deg)
    sun_elevation_deg: float = 55.0  # sun elevation above the horizon (deg)
    grass_period_px: int = 64        # period of the repetitive grass pattern (texels; 8 m)
    relief_m: float = 0.0            # terrain relief bound (m); 0 = flat ground (sitl/terrain.py)
    terrain_seed: int | None = None  # seed of the relief (default: ``seed``)


@dataclass
class Tile:
    """One generated tile: grey mip pyramid and level-0 region map."""

    tx: int
    ty: int
    gray: list[np.ndarray]
    cls: np.ndarray
    gen_s: float
    _cls_levels: dict[int, np.ndarray] = field(default_factory=dict)

    def cls_level(self, level: int) -> np.ndarray:
        """Region map at mip ``level`` (nearest-neighbour decimation)."""
        if level == 0:
            return self.cls
        a = self._cls_levels.get(level)
        if a is None:
            k = 1 << level
            a = np.ascontiguousarray(self.cls[k // 2::k, k // 2::k])
            self._cls_levels[level] = a
        return a

    @property
    def nbytes(self) -> int:
        return sum(g.nbytes for g in self.gray) + self.cls.nbytes + sum(a.nbytes for a in self._cls_levels.values())


HAZE_GRAY = 150
"""Grey of a tile shown as haze because it was not generated in time (live mode)."""


class World:
    """Lazily generated ground texture + region map, with mosaics for rendering."""

    def __init__(self, config: WorldConfig | None = None, **overrides: object) -> None:
        cfg = config or WorldConfig()
        for k, v in overrides.items():
            if not hasattr(cfg, k):
                raise TypeError(f"unknown WorldConfig field {k!r}")
            setattr(cfg, k, v)
        if cfg.tile_px % (1 << (cfg.levels - 1)):
            raise ValueError("tile_px must be divisible by 2**(levels-1)")
        self.cfg = cfg
        self.terrain = Terrain(cfg.seed if cfg.terrain_seed is None else cfg.terrain_seed, cfg.relief_m)
        self.layout = Layout(cfg.seed, cfg.block_m, sun_azimuth_deg=cfg.sun_azimuth_deg)
        self.grass_patch = periodic_patch(cfg.grass_period_px, mix_seed(cfg.seed, 0x6A55), peak_wavelength_px=9.0)
        self._tiles: OrderedDict[tuple[int, int], Tile] = OrderedDict()
        self.tiles_generated = 0
        self.gen_time_s = 0.0
        self._mosaics: dict[tuple[str, int], tuple[tuple, tuple[np.ndarray, float, float, float]]] = {}
        # Live mode: at most this many tiles are generated for one mosaic; the others show as
        # flat haze for that frame and are left to the prefetch (None: all, deterministic).
        self.max_new_tiles: int | None = None
        self.tiles_hazed = 0

    # ---- geometry --------------------------------------------------------------
    @property
    def tile_m(self) -> float:
        """Ground size of one tile side (m)."""
        return self.cfg.tile_px * self.cfg.res_m_px

    def res_m(self, level: int) -> float:
        """Texel size at mip ``level`` (m)."""
        return self.cfg.res_m_px * (1 << level)

    def tile_index(self, x_e_m: float, y_n_m: float) -> tuple[int, int]:
        """Index (tx, ty) of the tile containing a ground point."""
        return math.floor(x_e_m / self.tile_m), math.floor(y_n_m / self.tile_m)

    def tile_nbytes(self) -> int:
        """Approximate memory of one cached tile (bytes): grey pyramid + region map."""
        t = self.cfg.tile_px
        return sum((t >> k) ** 2 for k in range(self.cfg.levels)) + t * t + sum((t >> k) ** 2 for k in range(1, self.cfg.levels))

    def cache_budget_bytes(self) -> int:
        """Upper bound of the tile cache memory (bytes)."""
        return self.tile_nbytes() * self.cfg.max_cached_tiles

    # ---- tiles -----------------------------------------------------------------
    def has_tile(self, tx: int, ty: int) -> bool:
        return (tx, ty) in self._tiles

    def tile(self, tx: int, ty: int) -> Tile:
        """Tile (tx, ty), generated on first use and kept in the LRU cache."""
        key = (tx, ty)
        t = self._tiles.get(key)
        if t is not None:
            self._tiles.move_to_end(key)
            return t
        t0 = time.perf_counter()
        c = self.cfg
        gray, cls = TileRaster(self.layout, c.seed, c.res_m_px, c.tile_px, tx, ty, self.grass_patch,
                               c.sun_azimuth_deg, c.sun_elevation_deg).render()
        pyr = [gray]
        for _ in range(1, c.levels):
            g = pyr[-1]
            pyr.append(cv2.resize(g, (g.shape[1] // 2, g.shape[0] // 2), interpolation=cv2.INTER_AREA))
        dt = time.perf_counter() - t0
        t = Tile(tx, ty, pyr, cls, dt)
        self.tiles_generated += 1
        self.gen_time_s += dt
        self._tiles[key] = t
        while len(self._tiles) > c.max_cached_tiles:
            self._tiles.popitem(last=False)
        return t

    def tile_range(self, bbox_m: tuple[float, float, float, float]) -> tuple[int, int, int, int]:
        """Inclusive tile index range (tx0, ty0, tx1, ty1) covering a ground bbox (x0, y0, x1, y1)."""
        s = self.tile_m
        return (math.floor(bbox_m[0] / s), math.floor(bbox_m[1] / s), math.floor(bbox_m[2] / s), math.floor(bbox_m[3] / s))

    def mosaic(self, level: int, tx0: int, ty0: int, tx1: int, ty1: int,
               what: str = "gray") -> tuple[np.ndarray, float, float, float]:
        """Stitch tiles tx0..tx1 x ty0..ty1 at mip ``level``.

        Returns ``(array, x0_m, y1_m, res_m)``: array texel (row v, col u) has
        its centre at ``x = x0_m + (u + 0.5) * res_m``, ``y = y1_m - (v + 0.5) * res_m``.
        ``what`` is ``"gray"`` or ``"cls"``. The last mosaic of each kind is
        reused when the same one is asked for again (consecutive frames).
        """
        key = (level, tx0, ty0, tx1, ty1)
        hit = self._mosaics.get((what, level))
        if hit is not None and hit[0] == key:
            return hit[1]
        tp = self.cfg.tile_px >> level
        out = np.empty(((ty1 - ty0 + 1) * tp, (tx1 - tx0 + 1) * tp), np.uint8)
        hazed = self._hazed(tx0, ty0, tx1, ty1)
        for ty in range(ty1, ty0 - 1, -1):
            r = (ty1 - ty) * tp
            for tx in range(tx0, tx1 + 1):
                c = (tx - tx0) * tp
                if (tx, ty) in hazed:
                    out[r:r + tp, c:c + tp] = HAZE_GRAY if what == "gray" else 0
                    continue
                t = self.tile(tx, ty)
                out[r:r + tp, c:c + tp] = t.gray[level] if what == "gray" else t.cls_level(level)
        res = (out, tx0 * self.tile_m, (ty1 + 1) * self.tile_m, self.res_m(level))
        for k in [k for k in self._mosaics if k[0] == what and abs(k[1] - level) > 1]:
            del self._mosaics[k]  # keep at most two neighbouring levels per kind
        if not hazed:  # a mosaic with haze in it is built again next frame
            self._mosaics[(what, level)] = (key, res)
        return res

    def _hazed(self, tx0: int, ty0: int, tx1: int, ty1: int) -> set[tuple[int, int]]:
        """Missing tiles of a mosaic beyond ``max_new_tiles`` (the farthest from its centre)."""
        if self.max_new_tiles is None:
            return set()
        missing = [(tx, ty) for tx in range(tx0, tx1 + 1) for ty in range(ty0, ty1 + 1) if (tx, ty) not in self._tiles]
        if len(missing) <= self.max_new_tiles:
            return set()
        cx, cy = (tx0 + tx1) / 2, (ty0 + ty1) / 2
        missing.sort(key=lambda k: (k[0] - cx) ** 2 + (k[1] - cy) ** 2)
        far = set(missing[self.max_new_tiles:])
        self.tiles_hazed += len(far)
        return far

    def prefetch(self, bbox_m: tuple[float, float, float, float], budget_s: float) -> int:
        """Generate missing tiles in ``bbox_m`` (nearest to its centre first) within ``budget_s``.

        Returns the number of tiles generated. Used by the live loop to hide
        tile generation in the idle time between frames.
        """
        if budget_s <= 0:
            return 0
        tx0, ty0, tx1, ty1 = self.tile_range(bbox_m)
        cx, cy = (tx0 + tx1) / 2, (ty0 + ty1) / 2
        missing = [(tx, ty) for tx in range(tx0, tx1 + 1) for ty in range(ty0, ty1 + 1) if (tx, ty) not in self._tiles]
        missing.sort(key=lambda k: (k[0] - cx) ** 2 + (k[1] - cy) ** 2)
        t_end = time.perf_counter() + budget_s
        n = 0
        mean = self.gen_time_s / max(1, self.tiles_generated) if self.tiles_generated else 0.03
        for k in missing[: max(0, self.cfg.max_cached_tiles // 2)]:
            if time.perf_counter() + 0.5 * mean > t_end:  # on a loaded machine a tile may outgrow the idle time
                break
            self.tile(*k)
            n += 1
        return n

    # ---- queries ---------------------------------------------------------------
    def regions_at(self, x_e_m: np.ndarray, y_n_m: np.ndarray) -> np.ndarray:
        """Region class (uint8, see :class:`Region`) of the texel under each ground point."""
        x = np.atleast_1d(np.asarray(x_e_m, dtype=np.float64))
        y = np.atleast_1d(np.asarray(y_n_m, dtype=np.float64))
        x, y = np.broadcast_arrays(x, y)
        out = np.zeros(x.shape, np.uint8)
        res, tp, s = self.cfg.res_m_px, self.cfg.tile_px, self.tile_m
        tx = np.floor(x / s).astype(np.int64)
        ty = np.floor(y / s).astype(np.int64)
        for key in set(zip(tx.ravel().tolist(), ty.ravel().tolist())):
            sel = (tx == key[0]) & (ty == key[1])
            t = self.tile(*key)
            col = np.clip(np.floor((x[sel] - key[0] * s) / res).astype(np.int64), 0, tp - 1)
            row = np.clip(np.floor(((key[1] + 1) * s - y[sel]) / res).astype(np.int64), 0, tp - 1)
            out[sel] = t.cls[row, col]
        return out

    def region_at(self, x_e_m: float, y_n_m: float) -> Region:
        """Region class under one ground point, e.g. ``world.region_at(10, -3) == Region.GRASS``."""
        return Region(int(self.regions_at(np.array([x_e_m]), np.array([y_n_m]))[0]))

    def region_fractions(self, bbox_m: tuple[float, float, float, float], step_m: float = 1.0) -> dict[str, float]:
        """Fraction of each region class in a ground bbox, sampled every ``step_m``."""
        xs = np.arange(bbox_m[0] + step_m / 2, bbox_m[2], step_m)
        ys = np.arange(bbox_m[1] + step_m / 2, bbox_m[3], step_m)
        gx, gy = np.meshgrid(xs, ys)
        cls = self.regions_at(gx, gy)
        counts = np.bincount(cls.ravel(), minlength=len(Region))
        total = max(1, int(counts.sum()))
        return {Region(k).label: float(c) / total for k, c in enumerate(counts) if c}

    def sample(self, x_e_m: np.ndarray, y_n_m: np.ndarray, level: int = 0) -> np.ndarray:
        """Bilinearly interpolated grey value (float32) at ground points (same sampling as the renderer).

        The points should be local (a mosaic of their bounding box is built).
        """
        x = np.asarray(x_e_m, dtype=np.float64)
        y = np.asarray(y_n_m, dtype=np.float64)
        r = self.res_m(level)
        tx0, ty0, tx1, ty1 = self.tile_range((x.min() - 2 * r, y.min() - 2 * r, x.max() + 2 * r, y.max() + 2 * r))
        mos, x0, y1, res = self.mosaic(level, tx0, ty0, tx1, ty1)
        u = ((x - x0) / res - 0.5).astype(np.float32).reshape(1, -1)
        v = ((y1 - y) / res - 0.5).astype(np.float32).reshape(1, -1)
        out = cv2.remap(mos, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return out.reshape(x.shape).astype(np.float32)

    def blocks_in(self, bbox_m: tuple[float, float, float, float]) -> list[dict]:
        """Land-use blocks (kind, interior rectangle, centre) whose interior meets ``bbox_m``."""
        return self.layout.block_infos(bbox_m)

    def nearest_block(self, kind: str, x_e_m: float = 0.0, y_n_m: float = 0.0,
                      search_m: float = 3000.0) -> dict | None:
        """Nearest block of land use ``kind`` (one of BLOCK_KINDS) to a point, by centre distance."""
        if kind not in BLOCK_KINDS:
            raise ValueError(f"kind must be one of {BLOCK_KINDS}")
        best, best_d = None, math.inf
        for b in self.blocks_in((x_e_m - search_m, y_n_m - search_m, x_e_m + search_m, y_n_m + search_m)):
            if b["kind"] != kind:
                continue
            d = math.hypot(b["center_m"][0] - x_e_m, b["center_m"][1] - y_n_m)
            if d < best_d:
                best, best_d = b, d
        return best

    def stats(self) -> dict:
        """Cache statistics."""
        return {"tiles_cached": len(self._tiles), "tiles_generated": self.tiles_generated,
                "tiles_hazed": self.tiles_hazed,
                "tile_gen_ms_mean": 1e3 * self.gen_time_s / max(1, self.tiles_generated),
                "cache_bytes": sum(t.nbytes for t in self._tiles.values()),
                "cache_budget_bytes": self.cache_budget_bytes()}


__all__ = ["World", "WorldConfig", "Tile", "Region"]
