"""Procedural vector layout of the synthetic world (road network, land-use blocks).

Everything is in the local ENU frame: ``x_e_m`` east, ``y_n_m`` north, metres,
flat ground at z = 0. The layout is unbounded and lazily generated: every road
line, road segment and block is a pure function of (world seed, integer
indices), so any part of the world can be generated in any order and always
comes out the same.

Structure
---------
* Road lines: "vertical" lines ``i`` (roughly north-south) at
  ``x ~ (i - 0.5) * block_m + jitter`` and "horizontal" lines ``j`` (roughly
  east-west) at ``y ~ (j - 0.5) * block_m + jitter``; some lines wobble sinusoidally (curved
  roads). Every 4th line is a main road (11 m, edge lines, dashed centre line).
* Road segments: the piece of a line between two consecutive crossings; minor
  segments exist with probability 0.72 (dead ends and T junctions appear).
* Blocks: the cell between lines ``i, i+1`` and ``j, j+1``; its *interior*
  rectangle (clear of roads, sidewalks and verges) holds one land use:
  residential, industrial, farmland, forest, park, grass (designated
  repetitive-grass region) or meadow. Block (0, 0) contains the origin and is
  always a park.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from .noise import mix_seed
from .regions import Region

RESIDENTIAL = "residential"
INDUSTRIAL = "industrial"
FARMLAND = "farmland"
FOREST = "forest"
PARK = "park"
GRASS = "grass"
MEADOW = "meadow"
BLOCK_KINDS = (RESIDENTIAL, INDUSTRIAL, FARMLAND, FOREST, PARK, GRASS, MEADOW)
_URBAN_KINDS = {RESIDENTIAL, INDUSTRIAL, PARK}

_MASK32 = 0xFFFFFFFF
MAIN_ROAD_EVERY = 4
MAIN_ROAD_WIDTH_M = 11.0
SIDEWALK_M = 2.0
VERGE_M = 2.0
MAX_WOBBLE_M = 8.0
BLOCK_MARGIN_M = 25.0  # how far block objects (trees, shadows) may spill out of the interior


def _rng(*parts: int) -> np.random.Generator:
    return np.random.default_rng([p & _MASK32 for p in parts])


def rect_pts(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    """Axis-aligned rectangle as a (4, 2) polygon, metres."""
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


def oriented_rect(cx: float, cy: float, half_len_m: float, half_wid_m: float, angle_rad: float) -> np.ndarray:
    """Rectangle centred at (cx, cy), long axis at ``angle_rad`` (CCW from east)."""
    u = np.array([math.cos(angle_rad), math.sin(angle_rad)])
    v = np.array([-u[1], u[0]])
    c = np.array([cx, cy])
    return np.array([c - half_len_m * u - half_wid_m * v, c + half_len_m * u - half_wid_m * v,
                     c + half_len_m * u + half_wid_m * v, c - half_len_m * u + half_wid_m * v])


def ellipse_pts(cx: float, cy: float, ax_m: float, ay_m: float, angle_rad: float, n: int = 48) -> np.ndarray:
    """Ellipse polygon (n, 2), metres."""
    t = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    ex, ey = ax_m * np.cos(t), ay_m * np.sin(t)
    ca, sa = math.cos(angle_rad), math.sin(angle_rad)
    return np.stack([cx + ca * ex - sa * ey, cy + sa * ex + ca * ey], axis=1)


def _bbox(pts: np.ndarray, grow_m: float = 0.0) -> tuple[float, float, float, float]:
    return (float(pts[:, 0].min() - grow_m), float(pts[:, 1].min() - grow_m),
            float(pts[:, 0].max() + grow_m), float(pts[:, 1].max() + grow_m))


def bbox_overlap(a: tuple[float, float, float, float], b: tuple[float, float, float, float]) -> bool:
    """True if two (x0, y0, x1, y1) boxes intersect."""
    return a[0] <= b[2] and b[0] <= a[2] and a[1] <= b[3] and b[1] <= a[3]


# --------------------------------------------------------------------------- primitives
@dataclass
class Area:
    """Filled polygon with a named procedural texture ``style`` and base ``tone`` (0-255)."""

    pts_m: np.ndarray
    region: Region
    style: str  # meadow | lawn | concrete | asphalt | soil | water | forest_floor
    tone: float


@dataclass
class FieldParcel:
    """Crop field with a row pattern. Rows run along ``theta_rad`` (CCW from east)."""

    pts_m: np.ndarray
    style: str  # crop | plowed | stubble | pasture
    base: float
    amp: float
    theta_rad: float
    period_m: float
    tram_m: float
    headland_m: float


@dataclass
class GrassArea:
    """Designated repetitive-grass region (near-periodic texture + mowing stripes)."""

    pts_m: np.ndarray
    base: float
    stripe_axis: int  # 0: stripes run east-west (vary with y); 1: run north-south (vary with x)
    stripe_w_m: float
    stripe_amp: float


@dataclass
class Line:
    """Polyline of ``width_m``; ``region`` None means paint only (class unchanged)."""

    pts_m: np.ndarray
    width_m: float
    tone: float
    region: Region | None = None
    closed: bool = False


@dataclass
class Building:
    """Rectangular building, long axis at ``angle_rad`` (CCW from east)."""

    cx: float
    cy: float
    half_len_m: float
    half_wid_m: float
    angle_rad: float
    height_m: float
    roof: str  # hip | gable | flat
    tone: float
    details: list[tuple[str, float, float, float, float, float]] = field(default_factory=list)
    # details: (kind, cx, cy, half_len_m, half_wid_m, tone) kind in {"box", "skylight"}

    def footprint(self) -> np.ndarray:
        return oriented_rect(self.cx, self.cy, self.half_len_m, self.half_wid_m, self.angle_rad)


@dataclass
class Car:
    """Vehicle (car or truck) seen from above."""

    cx: float
    cy: float
    angle_rad: float
    tone: float
    half_len_m: float = 2.2
    half_wid_m: float = 0.9


@dataclass
class RoadSeg:
    """A road segment polyline with its markings."""

    pts_m: np.ndarray
    width_m: float
    tone: float
    main: bool
    centerline: bool
    edge_lines: bool
    sidewalk_m: float
    gap_start_m: float  # leave markings out near the crossing at the start ...
    gap_end_m: float    # ... and at the end
    zebra_start: bool = False
    zebra_end: bool = False
    bbox: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        self.bbox = _bbox(self.pts_m, self.width_m / 2 + self.sidewalk_m + 1.0)


@dataclass
class Block:
    """One land-use block and its generated primitives."""

    i: int
    j: int
    kind: str
    interior: tuple[float, float, float, float]  # x0, y0, x1, y1 (m)
    bbox: tuple[float, float, float, float]
    areas: list[Area] = field(default_factory=list)
    fields: list[FieldParcel] = field(default_factory=list)
    grass: list[GrassArea] = field(default_factory=list)
    lines: list[Line] = field(default_factory=list)
    streets: list[RoadSeg] = field(default_factory=list)
    buildings: list[Building] = field(default_factory=list)
    cars: list[Car] = field(default_factory=list)
    # trees: (N, 4 blobs, 3) blob offsets/radius (m) around tree centre + per-tree (N, 5): x, y, r, tone, h
    tree_blobs: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 3)))
    tree_info: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))

    def info(self) -> dict:
        """JSON-friendly summary (what benchmarks need to pick a test area)."""
        x0, y0, x1, y1 = self.interior
        return {"i": self.i, "j": self.j, "kind": self.kind,
                "interior_m": [round(x0, 2), round(y0, 2), round(x1, 2), round(y1, 2)],
                "center_m": [round((x0 + x1) / 2, 2), round((y0 + y1) / 2, 2)]}


@dataclass(frozen=True)
class RoadLine:
    """A road line: ``coord(t) = base + amp * sin(2 pi t / wavelength + phase)``."""

    base_m: float
    amp_m: float
    wavelength_m: float
    phase_rad: float
    width_m: float
    main: bool
    centerline: bool

    def at(self, t: np.ndarray | float) -> np.ndarray | float:
        return self.base_m + self.amp_m * np.sin(2.0 * np.pi * np.asarray(t) / self.wavelength_m + self.phase_rad)


class _Lru(OrderedDict):
    def __init__(self, cap: int) -> None:
        super().__init__()
        self.cap = cap

    def put(self, k, v):  # noqa: ANN001, ANN201
        self[k] = v
        if len(self) > self.cap:
            self.popitem(last=False)
        return v

    def get_lru(self, k):  # noqa: ANN001, ANN201
        v = self.get(k)
        if v is not None:
            self.move_to_end(k)
        return v


# --------------------------------------------------------------------------- layout
class Layout:
    """Seeded, unbounded road network and land-use blocks (see module docstring)."""

    def __init__(self, seed: int, block_m: float = 220.0, jitter_m: float = 30.0,
                 sun_azimuth_deg: float = 150.0) -> None:
        self.seed = int(seed)
        self.block_m = float(block_m)
        self.jitter_m = float(jitter_m)
        self.sun_azimuth_deg = sun_azimuth_deg
        self._lines: dict[tuple[int, int], RoadLine] = {}
        self._blocks = _Lru(512)
        self._segs = _Lru(2048)

    # ---- road lines ---------------------------------------------------------
    def line(self, axis: int, k: int) -> RoadLine:
        """Road line ``k``; axis 0 = "vertical" (x = f(y)), axis 1 = "horizontal" (y = f(x))."""
        key = (axis, k)
        ln = self._lines.get(key)
        if ln is None:
            r = _rng(self.seed, 0x7A11, axis, k)
            main = k % MAIN_ROAD_EVERY == 0
            # lines sit half a block off the origin so that (0, 0) is inside block (0, 0)
            base = (k - 0.5) * self.block_m + r.uniform(-self.jitter_m, self.jitter_m)
            curved = r.random() < 0.45
            amp = r.uniform(2.0, MAX_WOBBLE_M) if curved else 0.0
            wl = r.uniform(300.0, 700.0)
            ph = r.uniform(0.0, 2 * math.pi)
            width = MAIN_ROAD_WIDTH_M if main else r.uniform(6.0, 7.5)
            centerline = True if main else bool(r.random() < 0.6)
            ln = RoadLine(base, amp, wl, ph, width, main, centerline)
            if len(self._lines) > 8192:
                self._lines.clear()
            self._lines[key] = ln
        return ln

    def vline(self, i: int) -> RoadLine:
        return self.line(0, i)

    def hline(self, j: int) -> RoadLine:
        return self.line(1, j)

    def node(self, i: int, j: int) -> tuple[float, float]:
        """Crossing point of vertical line ``i`` and horizontal line ``j`` (m)."""
        v, h = self.vline(i), self.hline(j)
        y = h.base_m
        x = v.base_m
        for _ in range(6):
            x = float(v.at(y))
            y = float(h.at(x))
        return x, y

    def seg_exists(self, axis: int, k: int, m: int) -> bool:
        """Whether the segment of line (axis, k) between crossings m and m+1 exists."""
        if k % MAIN_ROAD_EVERY == 0:
            return True
        return bool(_rng(self.seed, 0x5E6, axis, k, m).random() < 0.72)

    def _sidewalk(self, axis: int, k: int, m: int) -> float:
        if axis == 0:  # vertical segment between blocks (k-1, m) and (k, m)
            kinds = (self.block_kind(k - 1, m), self.block_kind(k, m))
        else:
            kinds = (self.block_kind(m, k - 1), self.block_kind(m, k))
        return SIDEWALK_M if any(kd in _URBAN_KINDS for kd in kinds) else 0.0

    def segment(self, axis: int, k: int, m: int) -> RoadSeg | None:
        """Road segment of line (axis, k) between crossings m and m+1, or None."""
        key = (axis, k, m)
        if key in self._segs:
            return self._segs.get_lru(key) or None
        seg: RoadSeg | None = None
        if self.seg_exists(axis, k, m):
            ln = self.line(axis, k)
            if axis == 0:
                a, b = self.node(k, m), self.node(k, m + 1)
                n = max(2, int(abs(b[1] - a[1]) / 3.0) + 1)
                ts = np.linspace(a[1], b[1], n)
                pts = np.stack([ln.at(ts), ts], axis=1)
            else:
                a, b = self.node(m, k), self.node(m + 1, k)
                n = max(2, int(abs(b[0] - a[0]) / 3.0) + 1)
                ts = np.linspace(a[0], b[0], n)
                pts = np.stack([ts, ln.at(ts)], axis=1)
            pts[0], pts[-1] = a, b
            other = 1 - axis
            # crossing road at the start (crossing index m) and end (m + 1)?
            gaps, crosses = [], []
            for cm in (m, m + 1):
                cross_ln = self.line(other, cm)
                exists = self.seg_exists(other, cm, k - 1) or self.seg_exists(other, cm, k)
                crosses.append(exists and cross_ln.main)
                gaps.append(cross_ln.width_m / 2 + SIDEWALK_M + 1.0 if exists else 0.0)
            r = _rng(self.seed, 0x5E7, axis, k, m)
            sidewalk = self._sidewalk(axis, k, m)
            seg = RoadSeg(pts, ln.width_m, float(r.uniform(-9, 9)), ln.main, ln.centerline, ln.main,
                          sidewalk, gaps[0], gaps[1],
                          zebra_start=bool(ln.main and crosses[0] and sidewalk > 0),
                          zebra_end=bool(ln.main and crosses[1] and sidewalk > 0))
        self._segs.put(key, seg if seg is not None else False)
        return seg

    def _index_range(self, lo: float, hi: float) -> range:
        pad = self.jitter_m + MAX_WOBBLE_M + BLOCK_MARGIN_M + MAIN_ROAD_WIDTH_M
        return range(math.floor((lo - pad) / self.block_m) - 1, math.floor((hi + pad) / self.block_m) + 2)

    def roads_in(self, bbox: tuple[float, float, float, float]) -> list[RoadSeg]:
        """Road segments (network and block streets) whose bbox meets ``bbox``."""
        out: list[RoadSeg] = []
        irange = self._index_range(bbox[0], bbox[2])
        jrange = self._index_range(bbox[1], bbox[3])
        for i in irange:
            for j in jrange:
                for axis, k, m in ((0, i, j), (1, j, i)):
                    s = self.segment(axis, k, m)
                    if s is not None and bbox_overlap(s.bbox, bbox):
                        out.append(s)
        for b in self.blocks_in(bbox):
            out.extend(s for s in b.streets if bbox_overlap(s.bbox, bbox))
        return out

    # ---- blocks -------------------------------------------------------------
    def block_kind(self, i: int, j: int) -> str:
        """Land use of block (i, j); clustered (towns vs countryside) by a coarse noise.

        Block (0, 0), around the origin (the usual home / take-off point), is always a park.
        """
        if i == 0 and j == 0:
            return PARK
        # smooth "urbanness" over block indices, lattice every 3 blocks
        def lat(a: int, b: int) -> float:
            return float(_rng(self.seed, 0x0B5, a, b).random())

        fi, fj = i / 3.0, j / 3.0
        a0, b0 = math.floor(fi), math.floor(fj)
        u, v = fi - a0, fj - b0
        urban = ((1 - u) * (1 - v) * lat(a0, b0) + u * (1 - v) * lat(a0 + 1, b0)
                 + (1 - u) * v * lat(a0, b0 + 1) + u * v * lat(a0 + 1, b0 + 1))
        r = _rng(self.seed, 0xB10C, i, j).random()
        if urban > 0.55:
            table = ((RESIDENTIAL, 0.55), (INDUSTRIAL, 0.2), (PARK, 0.12), (GRASS, 0.13))
        else:
            table = ((FARMLAND, 0.42), (GRASS, 0.2), (FOREST, 0.2), (MEADOW, 0.1), (RESIDENTIAL, 0.08))
        acc = 0.0
        for kind, p in table:
            acc += p
            if r < acc:
                return kind
        return table[-1][0]

    def interior(self, i: int, j: int) -> tuple[float, float, float, float]:
        """Interior rectangle (x0, y0, x1, y1) of block (i, j), clear of roads."""
        w, e, s, n = self.vline(i), self.vline(i + 1), self.hline(j), self.hline(j + 1)

        def m(ln: RoadLine) -> float:
            return ln.amp_m + ln.width_m / 2 + SIDEWALK_M + VERGE_M

        return (w.base_m + m(w), s.base_m + m(s), e.base_m - m(e), n.base_m - m(n))

    def block(self, i: int, j: int) -> Block:
        """Generated contents of block (i, j) (cached)."""
        key = (i, j)
        b = self._blocks.get_lru(key)
        if b is not None:
            return b
        kind = self.block_kind(i, j)
        inner = self.interior(i, j)
        bb = (inner[0] - BLOCK_MARGIN_M, inner[1] - BLOCK_MARGIN_M, inner[2] + BLOCK_MARGIN_M, inner[3] + BLOCK_MARGIN_M)
        b = Block(i, j, kind, inner, bb)
        _GENERATORS[kind](self, _rng(self.seed, 0xB1, i, j), b)
        return self._blocks.put(key, b)

    def blocks_in(self, bbox: tuple[float, float, float, float]) -> list[Block]:
        """Blocks whose (margin-grown) bbox meets ``bbox``."""
        out = []
        for i in self._index_range(bbox[0], bbox[2]):
            for j in self._index_range(bbox[1], bbox[3]):
                inner = self.interior(i, j)
                bb = (inner[0] - BLOCK_MARGIN_M, inner[1] - BLOCK_MARGIN_M,
                      inner[2] + BLOCK_MARGIN_M, inner[3] + BLOCK_MARGIN_M)
                if bbox_overlap(bb, bbox):
                    out.append(self.block(i, j))
        return out

    def block_infos(self, bbox: tuple[float, float, float, float]) -> list[dict]:
        """Kind and interior of blocks whose interior meets ``bbox`` (no content generation)."""
        out = []
        for i in self._index_range(bbox[0], bbox[2]):
            for j in self._index_range(bbox[1], bbox[3]):
                inner = self.interior(i, j)
                if bbox_overlap(inner, bbox):
                    x0, y0, x1, y1 = inner
                    out.append({"i": i, "j": j, "kind": self.block_kind(i, j),
                                "interior_m": [round(x0, 2), round(y0, 2), round(x1, 2), round(y1, 2)],
                                "center_m": [round((x0 + x1) / 2, 2), round((y0 + y1) / 2, 2)]})
        return out


# --------------------------------------------------------------------------- generators
_ROOF_TONES = (62, 72, 84, 95, 105, 118, 135, 150, 165, 180)
_CAR_TONES = (25, 35, 45, 60, 95, 120, 150, 175, 200, 215, 225)


def _tree(blobs: list, info: list, r: np.random.Generator, x: float, y: float, rad: float,
          tone: float | None = None) -> None:
    """Append one tree made of 4 overlapping blobs (lumpy crown)."""
    ang = r.uniform(0, 2 * math.pi, 4)
    dist = r.uniform(0.15, 0.45, 4) * rad
    rr = r.uniform(0.5, 0.75, 4) * rad
    dist[0], rr[0] = 0.0, 0.8 * rad
    blobs.append(np.stack([dist * np.cos(ang), dist * np.sin(ang), rr], axis=1))
    info.append((x, y, rad, r.uniform(-14, 12) if tone is None else tone, rad * r.uniform(2.2, 3.6)))


def _finish_trees(b: Block, blobs: list, info: list) -> None:
    if blobs:
        b.tree_blobs = np.array(blobs, dtype=np.float64)
        b.tree_info = np.array(info, dtype=np.float64)


def _house(r: np.random.Generator, cx: float, cy: float, w_m: float, d_m: float, ang: float) -> Building:
    roof = "hip" if r.random() < 0.5 else "gable"
    # long axis along the larger dimension
    if w_m >= d_m:
        hl, hw, a = w_m / 2, d_m / 2, ang
    else:
        hl, hw, a = d_m / 2, w_m / 2, ang + math.pi / 2
    return Building(cx, cy, hl, hw, a, r.uniform(6.0, 9.0), roof,
                    float(r.choice(_ROOF_TONES)) + r.uniform(-6, 6))


def _gen_residential(lay: Layout, r: np.random.Generator, b: Block) -> None:
    x0, y0, x1, y1 = b.interior
    blobs: list = []
    tinfo: list = []
    b.areas.append(Area(rect_pts(x0, y0, x1, y1), Region.MEADOW, "lawn", r.uniform(120, 134)))
    street_y = None
    hw_street = 3.0 + 1.5 + 1.0
    if y1 - y0 > 120:
        street_y = (y0 + y1) / 2 + r.uniform(-5, 5)
        wx = float(lay.vline(b.i).at(street_y))
        ex = float(lay.vline(b.i + 1).at(street_y))
        b.streets.append(RoadSeg(np.array([[wx, street_y], [ex, street_y]]), 6.0, r.uniform(-6, 10),
                                 False, False, False, 1.5, 0.0, 0.0))
    # frontages: (origin, along unit, inward unit, length, max lot depth)
    fr: list[tuple[np.ndarray, np.ndarray, np.ndarray, float, float]] = []
    ex_, ey_ = np.array([1.0, 0.0]), np.array([0.0, 1.0])
    xa, xb = x0 + 32.0, x1 - 32.0
    if street_y is None:
        depth = (y1 - y0) / 2 - 0.5
        fr.append((np.array([xa, y0]), ex_, ey_, xb - xa, depth))
        fr.append((np.array([xa, y1]), ex_, -ey_, xb - xa, depth))
        yranges = [(y0 + 40.0, y1 - 40.0)]
    else:
        d_s = (street_y - hw_street - y0) / 2 - 0.5
        d_n = (y1 - street_y - hw_street) / 2 - 0.5
        fr.append((np.array([xa, y0]), ex_, ey_, xb - xa, d_s))
        fr.append((np.array([xa, y1]), ex_, -ey_, xb - xa, d_n))
        fr.append((np.array([xa, street_y - hw_street]), ex_, -ey_, xb - xa, d_s))
        fr.append((np.array([xa, street_y + hw_street]), ex_, ey_, xb - xa, d_n))
        yranges = [(y0 + 40.0, street_y - 40.0), (street_y + 40.0, y1 - 40.0)]
    for ya, yb in yranges:
        if yb - ya > 20:
            fr.append((np.array([x0, ya]), ey_, ex_, yb - ya, 30.0))
            fr.append((np.array([x1, ya]), ey_, -ex_, yb - ya, 30.0))
    for o, d, n, length, max_depth in fr:
        base_ang = math.atan2(d[1], d[0])
        s = r.uniform(0, 4)
        while True:
            lot_w = r.uniform(16, 24)
            if s + lot_w > length:
                break
            mid = s + lot_w / 2
            hw_ = r.uniform(8, min(13, lot_w - 5))
            hd = r.uniform(8, 12)
            setback = r.uniform(5, 9)
            lot_depth = max(setback + hd + 3.0, min(45.0, max_depth))
            p_lot = o + d * s
            lot = np.array([p_lot, p_lot + d * lot_w, p_lot + d * lot_w + n * lot_depth, p_lot + n * lot_depth])
            b.areas.append(Area(lot, Region.MEADOW, "lawn", r.uniform(112, 142)))
            c = o + d * (mid + r.uniform(-1, 1)) + n * (setback + hd / 2)
            ang = base_ang + math.radians(r.uniform(-2, 2))
            b.buildings.append(_house(r, float(c[0]), float(c[1]), hw_, hd, ang))
            # driveway beside the house, from the frontage to the house
            side = 1.0 if r.random() < 0.5 else -1.0
            off = side * (hw_ / 2 + 1.8)
            if abs(off) + 1.5 < lot_w / 2:
                dc = o + d * (mid + off)
                dlen = setback + hd * 0.6
                drive = np.array([dc - d * 1.5, dc + d * 1.5, dc + d * 1.5 + n * dlen, dc - d * 1.5 + n * dlen])
                b.areas.append(Area(drive, Region.PAVED, "concrete", r.uniform(140, 175)))
                if r.random() < 0.45:
                    cc = dc + n * r.uniform(2.5, max(2.6, dlen - 2.5))
                    b.cars.append(Car(float(cc[0]), float(cc[1]), math.atan2(n[1], n[0]), float(r.choice(_CAR_TONES))))
            if r.random() < 0.5:  # fence along the lot side
                b.lines.append(Line(np.array([p_lot, p_lot + n * lot_depth]), 0.15, r.uniform(70, 100)))
            for _ in range(r.integers(0, 4)):  # back-garden trees
                tp = o + d * (s + r.uniform(2, lot_w - 2)) + n * r.uniform(setback + hd + 2.5, lot_depth - 1.0)
                _tree(blobs, tinfo, r, float(tp[0]), float(tp[1]), r.uniform(1.8, 3.6))
            if r.random() < 0.2:  # shed
                sp = o + d * (s + r.uniform(3, lot_w - 3)) + n * (lot_depth - 3)
                b.buildings.append(Building(float(sp[0]), float(sp[1]), 1.8, 1.3, ang, 2.5, "flat",
                                            r.uniform(90, 170)))
            elif r.random() < 0.08:  # pool
                pp = o + d * mid + n * (setback + hd + 5)
                b.areas.append(Area(oriented_rect(float(pp[0]), float(pp[1]), 3.5, 2.0, ang),
                                    Region.WATER, "pool", r.uniform(95, 120)))
            if r.random() < 0.55:  # street tree in the front garden
                tp = o + d * (s + r.uniform(1, lot_w - 1)) + n * 1.5
                _tree(blobs, tinfo, r, float(tp[0]), float(tp[1]), r.uniform(2.0, 3.4))
            s += lot_w
    _finish_trees(b, blobs, tinfo)


def _gen_industrial(lay: Layout, r: np.random.Generator, b: Block) -> None:
    x0, y0, x1, y1 = b.interior
    blobs: list = []
    tinfo: list = []
    b.areas.append(Area(rect_pts(x0, y0, x1, y1), Region.PAVED, "concrete", r.uniform(125, 150)))
    ncol = 2 if x1 - x0 > 150 else 1
    nrow = 2 if y1 - y0 > 150 else 1
    cw, ch = (x1 - x0) / ncol, (y1 - y0) / nrow
    for ci in range(ncol):
        for cj in range(nrow):
            cx0, cy0 = x0 + ci * cw, y0 + cj * ch
            if r.random() < 0.15:  # empty lot: truck parking / storage
                b.areas.append(Area(rect_pts(cx0 + 8, cy0 + 8, cx0 + cw - 8, cy0 + ch - 8), Region.SOIL, "soil",
                                    r.uniform(120, 150)))
                continue
            bw, bh = cw * r.uniform(0.45, 0.7), ch * r.uniform(0.35, 0.55)
            bx = cx0 + cw / 2 + r.uniform(-0.1, 0.1) * cw
            by = cy0 + ch - 10 - bh / 2
            tone = r.uniform(140, 215)
            bd = Building(bx, by, bw / 2, bh / 2, 0.0, r.uniform(7, 14), "flat", tone)
            for _ in range(r.integers(3, 10)):
                bd.details.append(("box", bx + r.uniform(-0.8, 0.8) * (bw / 2 - 3), by + r.uniform(-0.8, 0.8) * (bh / 2 - 3),
                                   r.uniform(0.6, 1.6), r.uniform(0.6, 1.4), min(250.0, tone + r.uniform(25, 45))))
            if r.random() < 0.6:
                for k in range(int(bw // 9) - 1):
                    sx = bx - bw / 2 + 9 * (k + 1)
                    bd.details.append(("skylight", sx, by, 1.0, bh / 2 - 4, max(30.0, tone - r.uniform(45, 80))))
            b.buildings.append(bd)
            # parking lot south of the building
            py1 = by - bh / 2 - 4
            py0 = max(cy0 + 6, py1 - 30)
            if py1 - py0 > 12:
                px0, px1 = bx - bw / 2, bx + bw / 2
                b.areas.append(Area(rect_pts(px0, py0, px1, py1), Region.ROAD, "asphalt", r.uniform(-8, 6)))
                for row_y, facing in ((py1 - 0.5, -1.0), (py0 + 0.5, 1.0)):
                    xs = np.arange(px0 + 2, px1 - 2, 2.6)
                    for sx in xs:
                        b.lines.append(Line(np.array([[sx, row_y], [sx, row_y + facing * 5.0]]), 0.12, 205.0))
                        if r.random() < 0.55 and sx + 2.6 < px1 - 2:
                            b.cars.append(Car(sx + 1.3, row_y + facing * 2.5, math.pi / 2 + r.normal(0, 0.03),
                                              float(r.choice(_CAR_TONES))))
            if r.random() < 0.5:  # trucks at the loading side
                for k in range(r.integers(1, 4)):
                    b.cars.append(Car(bx + bw / 2 + 6 + 4 * k, by + r.uniform(-5, 5), math.pi / 2,
                                      r.uniform(170, 235), 6.5, 1.25))
    for _ in range(r.integers(4, 14)):  # perimeter trees
        if r.random() < 0.5:
            tx, ty = r.uniform(x0, x1), (y0 + 2.5 if r.random() < 0.5 else y1 - 2.5)
        else:
            tx, ty = (x0 + 2.5 if r.random() < 0.5 else x1 - 2.5), r.uniform(y0, y1)
        _tree(blobs, tinfo, r, tx, ty, r.uniform(2.0, 3.5))
    _finish_trees(b, blobs, tinfo)


def _split(r: np.random.Generator, rect: tuple[float, float, float, float], depth: int,
           leaves: list, tracks: list) -> None:
    x0, y0, x1, y1 = rect
    w, h = x1 - x0, y1 - y0
    if depth >= 2 or max(w, h) < 90 or (depth >= 1 and r.random() < 0.3):
        leaves.append(rect)
        return
    if w >= h:
        xs = x0 + w * r.uniform(0.35, 0.65)
        tracks.append(np.array([[xs, y0], [xs, y1]]))
        _split(r, (x0, y0, xs - 1.75, y1), depth + 1, leaves, tracks)
        _split(r, (xs + 1.75, y0, x1, y1), depth + 1, leaves, tracks)
    else:
        ys = y0 + h * r.uniform(0.35, 0.65)
        tracks.append(np.array([[x0, ys], [x1, ys]]))
        _split(r, (x0, y0, x1, ys - 1.75), depth + 1, leaves, tracks)
        _split(r, (x0, ys + 1.75, x1, y1), depth + 1, leaves, tracks)


def _hedgerow(r: np.random.Generator, blobs: list, tinfo: list, p0: np.ndarray, p1: np.ndarray) -> None:
    length = float(np.hypot(*(p1 - p0)))
    d = (p1 - p0) / max(length, 1e-9)
    s = r.uniform(0, 3)
    while s < length:
        if r.random() > 0.12:
            q = p0 + d * s + np.array([-d[1], d[0]]) * r.normal(0, 0.5)
            _tree(blobs, tinfo, r, float(q[0]), float(q[1]), r.uniform(1.4, 2.8))
        s += r.uniform(2.6, 4.0)


def _gen_farmland(lay: Layout, r: np.random.Generator, b: Block) -> None:
    x0, y0, x1, y1 = b.interior
    blobs: list = []
    tinfo: list = []
    leaves: list = []
    tracks: list = []
    _split(r, b.interior, 0, leaves, tracks)
    b.areas.append(Area(rect_pts(x0, y0, x1, y1), Region.SOIL, "soil", r.uniform(135, 155)))
    for lx0, ly0, lx1, ly1 in leaves:
        style = str(r.choice(["crop", "crop", "crop", "plowed", "plowed", "stubble", "pasture"]))
        if r.random() < 0.65:
            theta = 0.0 if (lx1 - lx0) >= (ly1 - ly0) else math.pi / 2
            if r.random() < 0.35:
                theta += math.pi / 2
        else:
            theta = r.uniform(0, math.pi)
        base = {"crop": r.uniform(85, 130), "plowed": r.uniform(95, 135), "stubble": r.uniform(150, 180),
                "pasture": r.uniform(105, 125)}[style]
        amp = {"crop": r.uniform(10, 20), "plowed": r.uniform(12, 22), "stubble": r.uniform(4, 8),
               "pasture": 0.0}[style]
        period = {"crop": r.uniform(0.75, 1.8), "plowed": r.uniform(0.8, 1.5), "stubble": r.uniform(0.6, 1.0),
                  "pasture": 1.0}[style]
        head = r.uniform(6, 10) if style in ("crop", "plowed") and r.random() < 0.6 else 0.0
        b.fields.append(FieldParcel(rect_pts(lx0 + 0.5, ly0 + 0.5, lx1 - 0.5, ly1 - 0.5), style, base, amp, theta,
                                    period, r.uniform(18, 26), head))
    for t in tracks:
        b.lines.append(Line(t, 3.0, r.uniform(140, 165), Region.SOIL))
        if r.random() < 0.4:
            off = np.array([2.6, 0.0]) if t[0, 0] == t[1, 0] else np.array([0.0, 2.6])
            _hedgerow(r, blobs, tinfo, t[0] + off, t[1] + off)
    for p0, p1 in (((x0, y0), (x1, y0)), ((x0, y1), (x1, y1)), ((x0, y0), (x0, y1)), ((x1, y0), (x1, y1))):
        if r.random() < 0.35:
            _hedgerow(r, blobs, tinfo, np.array(p0, float), np.array(p1, float))
    if r.random() < 0.3:  # farmyard in a corner
        fx = x0 + 5 if r.random() < 0.5 else x1 - 50
        fy = y0 + 5 if r.random() < 0.5 else y1 - 40
        b.areas.append(Area(rect_pts(fx, fy, fx + 45, fy + 35), Region.SOIL, "soil", r.uniform(125, 150)))
        b.buildings.append(Building(fx + 15, fy + 22, 13.0, 6.0, 0.0, 8.0, "gable", r.uniform(80, 160)))
        b.buildings.append(Building(fx + 36, fy + 10, 5.0, 4.0, math.pi / 2, 5.0, "flat", r.uniform(110, 190)))
        for _ in range(4):
            _tree(blobs, tinfo, r, fx + r.uniform(0, 45), fy + r.uniform(30, 40), r.uniform(2.5, 4.0))
    _finish_trees(b, blobs, tinfo)


def _gen_forest(lay: Layout, r: np.random.Generator, b: Block) -> None:
    x0, y0, x1, y1 = b.interior
    b.areas.append(Area(rect_pts(x0, y0, x1, y1), Region.TREE, "forest_floor", r.uniform(45, 60)))
    sp = r.uniform(4.2, 5.2)
    gx, gy = np.meshgrid(np.arange(x0 + 1, x1 - 1, sp), np.arange(y0 + 1, y1 - 1, sp))
    gx = gx.ravel() + r.uniform(-1.6, 1.6, gx.size)
    gy = gy.ravel() + r.uniform(-1.6, 1.6, gy.size)
    keep = r.random(gx.size) > 0.07
    blobs: list = []
    tinfo: list = []
    for x, y in zip(gx[keep], gy[keep]):
        _tree(blobs, tinfo, r, float(x), float(y), r.uniform(2.0, 3.8))
    _finish_trees(b, blobs, tinfo)


def _gen_park(lay: Layout, r: np.random.Generator, b: Block) -> None:
    x0, y0, x1, y1 = b.interior
    blobs: list = []
    tinfo: list = []
    b.areas.append(Area(rect_pts(x0, y0, x1, y1), Region.MEADOW, "lawn", r.uniform(122, 138)))
    w, h = x1 - x0, y1 - y0
    if r.random() < 0.7:
        pc = (x0 + w * r.uniform(0.3, 0.7), y0 + h * r.uniform(0.3, 0.7))
        ax, ay = r.uniform(12, 28), r.uniform(8, 18)
        ang = r.uniform(0, math.pi)
        b.areas.append(Area(ellipse_pts(pc[0], pc[1], ax + 1.5, ay + 1.5, ang), Region.SOIL, "soil", 150.0))
        b.areas.append(Area(ellipse_pts(pc[0], pc[1], ax, ay, ang), Region.WATER, "water", r.uniform(40, 60)))
    for k in range(2):  # two curving footpaths across the park
        t = np.linspace(0, 1, 40)
        if k == 0:
            xs = x0 + t * w
            ys = y0 + h * (r.uniform(0.2, 0.8) + 0.15 * np.sin(2 * math.pi * (t * r.uniform(0.6, 1.4) + r.random())))
        else:
            ys = y0 + t * h
            xs = x0 + w * (r.uniform(0.2, 0.8) + 0.15 * np.sin(2 * math.pi * (t * r.uniform(0.6, 1.4) + r.random())))
        b.lines.append(Line(np.stack([xs, ys], 1), 2.5, r.uniform(160, 185), Region.PAVED))
    if r.random() < 0.5:
        px, py = x0 + w * r.uniform(0.1, 0.7), y0 + h * r.uniform(0.1, 0.7)
        b.areas.append(Area(rect_pts(px, py, px + 18, py + 14), Region.SOIL, "soil", r.uniform(150, 170)))
    for _ in range(r.integers(5, 10)):
        cx, cy = r.uniform(x0 + 8, x1 - 8), r.uniform(y0 + 8, y1 - 8)
        for _ in range(r.integers(3, 11)):
            _tree(blobs, tinfo, r, cx + r.normal(0, 7), cy + r.normal(0, 7), r.uniform(2.2, 4.5))
    for _ in range(r.integers(12, 30)):  # solitary trees and bushes
        _tree(blobs, tinfo, r, r.uniform(x0 + 3, x1 - 3), r.uniform(y0 + 3, y1 - 3), r.uniform(1.0, 4.0))
    for _ in range(r.integers(3, 9)):  # flower beds
        b.areas.append(Area(ellipse_pts(r.uniform(x0 + 6, x1 - 6), r.uniform(y0 + 6, y1 - 6), r.uniform(1.5, 4.0),
                                        r.uniform(1.0, 2.5), r.uniform(0, math.pi), 24), Region.SOIL, "soil",
                            r.uniform(85, 115)))
    _finish_trees(b, blobs, tinfo)


def _gen_grass(lay: Layout, r: np.random.Generator, b: Block) -> None:
    x0, y0, x1, y1 = b.interior
    b.grass.append(GrassArea(rect_pts(x0, y0, x1, y1), r.uniform(108, 122), int(r.integers(0, 2)),
                             r.uniform(4.0, 7.0), r.uniform(3.0, 6.0)))


def _gen_meadow(lay: Layout, r: np.random.Generator, b: Block) -> None:
    x0, y0, x1, y1 = b.interior
    blobs: list = []
    tinfo: list = []
    b.areas.append(Area(rect_pts(x0, y0, x1, y1), Region.MEADOW, "meadow", r.uniform(110, 132)))
    if r.random() < 0.6:
        t = np.linspace(0, 1, 30)
        xs = x0 + t * (x1 - x0)
        ys = y0 + (y1 - y0) * (r.uniform(0.2, 0.8) + r.uniform(-0.3, 0.3) * t + 0.05 * np.sin(6 * t))
        b.lines.append(Line(np.stack([xs, ys], 1), 2.5, r.uniform(135, 160), Region.SOIL))
    for _ in range(r.integers(10, 35)):
        _tree(blobs, tinfo, r, r.uniform(x0, x1), r.uniform(y0, y1), r.uniform(0.8, 2.4))
    _finish_trees(b, blobs, tinfo)


_GENERATORS = {RESIDENTIAL: _gen_residential, INDUSTRIAL: _gen_industrial, FARMLAND: _gen_farmland,
               FOREST: _gen_forest, PARK: _gen_park, GRASS: _gen_grass, MEADOW: _gen_meadow}

__all__ = ["Layout", "Block", "RoadSeg", "Area", "FieldParcel", "GrassArea", "Line", "Building", "Car",
           "BLOCK_KINDS", "bbox_overlap", "rect_pts", "oriented_rect", "mix_seed"]
