"""Homeward from Python: flight records, the planner and the study.

The work is done by the same Rust library as the ``homeward`` command line (``inspect``,
``plan``, ``study``); this module turns its answers into plain dicts and NumPy arrays.

>>> import homeward
>>> f = homeward.Flight("/var/lib/homeward")      # a state directory: its latest flight
>>> f.summary["outcome"], f.estimates.shape        # doctest: +SKIP
"""

from __future__ import annotations

import json
import os
from typing import Any, Dict, List, Union

import numpy as np

from . import _homeward

__all__ = ["Flight", "plan", "study", "__version__"]
__version__: str = _homeward.__version__

PathLike = Union[str, "os.PathLike[str]"]


class Flight:
    """A flight record read as far as it is readable (``docs/flight-record.md``).

    ``path``: a flight folder (``STATE_DIR/flights/flight-<unix s>``) or a state directory
    (its latest flight; a state directory from before flight records reads as version 0).
    Raises ``OSError`` when ``path`` is neither.

    Attributes (arrays are float64, one row per record line; NaN where a value is absent):

    * ``summary``: dict, the same object as ``homeward inspect PATH --json``.
    * ``estimates``: (N, 6) ``t_s, east_m, north_m, sigma_m, autopilot_east_m,
      autopilot_north_m``: every estimate of the outage and the autopilot's own position.
    * ``fixes``: (N, 6) ``t_s, east_m, north_m, sigma_m, correction_east_m,
      correction_north_m``.
    * ``keyframes``: (N, 6) ``east_m, north_m, up_m, lat_deg, lon_deg, alt_m``.
    * ``gps``: (N, 5) ``t_s, east_m, north_m, height_m, speed_m_s`` from the telemetry log.
    * ``events``, ``plans``, ``setpoints``: lists of dicts (the JSON lines).
    * ``tlog_counts``: dict, telemetry-log frames by message name.
    * ``notes``: list of str, what could not be read.
    * ``version``: int, the record layout version; ``dir``: str, the folder read.
    """

    def __init__(self, path: PathLike) -> None:
        d: Dict[str, Any] = json.loads(_homeward.read_flight(os.fspath(path)))
        self.dir: str = d["dir"]
        self.version: int = d["version"]
        self.manifest: Dict[str, Any] = d["manifest"] or {}
        self.closing: Dict[str, Any] = d["closing"] or {}
        self.summary: Dict[str, Any] = d["summary"]
        self.events: List[Dict[str, Any]] = d["events"]
        self.plans: List[Dict[str, Any]] = d["plans"]
        self.setpoints: List[Dict[str, Any]] = d["setpoints"]
        self.tlog_counts: Dict[str, int] = d["tlog_counts"]
        self.notes: List[str] = d["notes"]
        self.estimates = _array(d["estimates"], 6)
        self.fixes = _array(d["fixes"], 6)
        self.keyframes = _array(d["keyframes"], 6)
        self.gps = _array(d["gps"], 5)

    def geojson(self) -> Dict[str, Any]:
        """The record as a GeoJSON FeatureCollection (WGS84), as ``inspect --geojson``."""
        return json.loads(_homeward.export_flight(self.dir, "geojson"))

    def kml(self) -> str:
        """The record as KML text (WGS84), as ``inspect --kml``."""
        return _homeward.export_flight(self.dir, "kml")

    def html(self) -> str:
        """The self-contained HTML report, as ``inspect --html``."""
        return _homeward.export_flight(self.dir, "html")

    def __repr__(self) -> str:
        s = self.summary
        return f"Flight({self.dir!r}, outcome={s.get('outcome')!r}, legs={len(s.get('legs', []))})"


def _array(rows: List[List[Any]], width: int) -> np.ndarray:
    a = np.array(rows, dtype=np.float64) if rows else np.zeros((0, width))
    return a.reshape(-1, width)


def plan(request: Union[Dict[str, Any], str] = None, **fields: Any) -> Dict[str, Any]:
    """Answers one planner request, as one line of ``homeward plan``.

    ``request``: a dict (or its JSON text) with the service's fields (``keyframes``,
    ``position``, ``alpha_deg``, optional ``edge``, ``strategy``, ``reloc_radius_m``,
    ``relocalized_at``); keyword arguments are merged into it. Returns the answer dict; a bad
    request gets ``{"error": "..."}`` naming the field, as from the service (no exception).
    """
    if isinstance(request, str):
        if fields:
            request = {**json.loads(request), **fields}
        else:
            return json.loads(_homeward.plan(request))
    req = {**(request or {}), **fields}
    return json.loads(_homeward.plan(json.dumps(req, allow_nan=True)))


def study(**args: Any) -> Dict[str, Any]:
    """Runs a Monte-Carlo study, as ``homeward study ... --json`` (the same names, snake
    case: ``vertices=10, side_m=500, graphs=1000, runs=100, drift_ratio=0.05`` or
    ``alpha_deg``, ``seed=1, threads=0, strategy, drift_model="constant", crossing="first",
    family="random", reloc_radius_m=0``) and returns its report dict (``p50``, ``p95``,
    ``p99``, ``mean``, ``failures``, ``wall_s``, ...). Raises ``ValueError`` naming a bad
    argument.
    """
    return json.loads(_homeward.study(json.dumps(args)))
