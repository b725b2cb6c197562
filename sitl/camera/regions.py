"""Ground region classes of the synthetic world (what is under a point)."""

from __future__ import annotations

from enum import IntEnum


class Region(IntEnum):
    """Surface class stored per texel (uint8) alongside the grey texture.

    ``GRASS`` is the *designated repetitive grass* class (near-periodic,
    low-distinctiveness texture) that relocalisation benchmarks use to count
    false fixes. Ordinary lawns, verges and pastures are ``MEADOW``.
    """

    NONE = 0       # nothing (sky / beyond range); never stored in tiles
    MEADOW = 1     # natural ground, verges, lawns, gardens, pasture-like areas
    ROAD = 2       # asphalt: roads, parking lots
    PAVED = 3      # concrete: sidewalks, driveways, yards, park paths
    BUILDING = 4   # roofs
    FIELD = 5      # crop fields with row patterns
    TREE = 6       # tree / bush crowns, forest floor
    GRASS = 7      # designated repetitive grass region
    WATER = 8      # ponds, pools
    SOIL = 9       # dirt tracks, farmyards, bare ground

    @property
    def label(self) -> str:
        """Lower-case name, e.g. ``"grass"``."""
        return self.name.lower()

    @classmethod
    def from_label(cls, label: str) -> "Region":
        """Inverse of :attr:`label` (case-insensitive)."""
        return cls[label.strip().upper()]
