"""WGS84 geodetic <-> local tangent plane (east/north/up) conversions.

Exact ellipsoidal conversion through ECEF, so round trips are good to well below a millimetre
over tens of kilometres. Not meant for use within a few metres of the poles (longitude is
undefined there).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

WGS84_A_M = 6378137.0
"""WGS84 semi-major axis (metres)."""
WGS84_F = 1.0 / 298.257223563
"""WGS84 flattening."""
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
"""WGS84 first eccentricity squared."""


@dataclass(frozen=True)
class LatLonAlt:
    """A geodetic position: degrees and metres above the WGS84 ellipsoid (used as AMSL here)."""

    lat_deg: float
    lon_deg: float
    alt_m: float


@dataclass(frozen=True)
class Enu:
    """A local east/north/up position in metres from a tangent-plane origin."""

    e_m: float
    n_m: float
    u_m: float


def geodetic_to_ecef(lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
    """Geodetic (degrees, metres) to Earth-centred Earth-fixed (metres)."""
    lat = math.radians(lat_deg)
    lon = math.radians(lon_deg)
    sin_lat = math.sin(lat)
    n_m = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * sin_lat * sin_lat)
    x = (n_m + alt_m) * math.cos(lat) * math.cos(lon)
    y = (n_m + alt_m) * math.cos(lat) * math.sin(lon)
    z = (n_m * (1.0 - WGS84_E2) + alt_m) * sin_lat
    return x, y, z


def ecef_to_geodetic(x_m: float, y_m: float, z_m: float) -> tuple[float, float, float]:
    """ECEF (metres) to geodetic (degrees, degrees, metres), by fixed-point iteration.

    The height formula ``p cos(lat) + z sin(lat) - a sqrt(1 - e2 sin^2 lat)`` stays well
    conditioned at every latitude; five iterations converge to < 1e-9 rad near the surface.
    """
    lon = math.atan2(y_m, x_m)
    p = math.hypot(x_m, y_m)
    lat = math.atan2(z_m, p * (1.0 - WGS84_E2))
    alt = 0.0
    for _ in range(6):
        sin_lat = math.sin(lat)
        n_m = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * sin_lat * sin_lat)
        alt = p * math.cos(lat) + z_m * sin_lat - WGS84_A_M * math.sqrt(1.0 - WGS84_E2 * sin_lat * sin_lat)
        lat = math.atan2(z_m, p * (1.0 - WGS84_E2 * n_m / (n_m + alt)))
    return math.degrees(lat), math.degrees(lon), alt


class LocalTangentPlane:
    """East/north/up frame tangent to the ellipsoid at ``origin``.

    Invariant: ``to_lla(to_enu(p)) == p`` to numerical precision, and ``to_enu(origin)`` is
    ``(0, 0, 0)``.
    """

    def __init__(self, origin: LatLonAlt) -> None:
        self.origin = origin
        self._ox, self._oy, self._oz = geodetic_to_ecef(origin.lat_deg, origin.lon_deg, origin.alt_m)
        lat = math.radians(origin.lat_deg)
        lon = math.radians(origin.lon_deg)
        self._sl, self._cl = math.sin(lat), math.cos(lat)
        self._so, self._co = math.sin(lon), math.cos(lon)

    def to_enu(self, lat_deg: float, lon_deg: float, alt_m: float) -> Enu:
        """Geodetic position to local east/north/up metres."""
        x, y, z = geodetic_to_ecef(lat_deg, lon_deg, alt_m)
        dx, dy, dz = x - self._ox, y - self._oy, z - self._oz
        e = -self._so * dx + self._co * dy
        n = -self._sl * self._co * dx - self._sl * self._so * dy + self._cl * dz
        u = self._cl * self._co * dx + self._cl * self._so * dy + self._sl * dz
        return Enu(e, n, u)

    def to_lla(self, e_m: float, n_m: float, u_m: float) -> LatLonAlt:
        """Local east/north/up metres to a geodetic position."""
        dx = -self._so * e_m - self._sl * self._co * n_m + self._cl * self._co * u_m
        dy = self._co * e_m - self._sl * self._so * n_m + self._cl * self._so * u_m
        dz = self._cl * n_m + self._sl * u_m
        lat, lon, alt = ecef_to_geodetic(self._ox + dx, self._oy + dy, self._oz + dz)
        return LatLonAlt(lat, lon, alt)


def wrap_pi(angle_rad: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi
