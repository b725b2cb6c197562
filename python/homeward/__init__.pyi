"""Type stubs of the ``homeward`` package (see ``homeward/__init__.py``)."""

import os
from typing import Any, Dict, List, Optional, Union

import numpy as np
import numpy.typing as npt

__version__: str

PathLike = Union[str, os.PathLike[str]]

class Flight:
    dir: str
    version: int
    manifest: Dict[str, Any]
    closing: Dict[str, Any]
    summary: Dict[str, Any]
    events: List[Dict[str, Any]]
    plans: List[Dict[str, Any]]
    setpoints: List[Dict[str, Any]]
    tlog_counts: Dict[str, int]
    notes: List[str]
    estimates: npt.NDArray[np.float64]
    fixes: npt.NDArray[np.float64]
    keyframes: npt.NDArray[np.float64]
    gps: npt.NDArray[np.float64]
    def __init__(self, path: PathLike) -> None: ...
    def geojson(self) -> Dict[str, Any]: ...
    def kml(self) -> str: ...
    def html(self) -> str: ...

def plan(request: Optional[Union[Dict[str, Any], str]] = ..., **fields: Any) -> Dict[str, Any]: ...
def study(
    *,
    vertices: int = ...,
    side_m: float = ...,
    graphs: int = ...,
    runs: int = ...,
    drift_ratio: float = ...,
    alpha_deg: float = ...,
    seed: int = ...,
    threads: int = ...,
    strategy: str = ...,
    drift_model: str = ...,
    crossing: str = ...,
    family: str = ...,
    reloc_radius_m: float = ...,
) -> Dict[str, Any]: ...
