"""The sun's position some minutes later, for a lighting change between mapping and homing.

The world's shadows and roof shading are painted from a sun at ``sun_azimuth_deg`` (towards
the sun, clockwise from north) and ``sun_elevation_deg`` (``WorldConfig``). Moving it by a
time needs where on Earth and in the year that sun stands: :func:`sun_later` takes the
latitude (default 48 deg N, central Europe), finds the declination and hour angle at which
the sun stands at the given azimuth and elevation (closed form: the sun's direction turned
from the local east-north-up frame into the equatorial one), advances the hour angle by
15 deg per hour (the declination does not change within hours) and turns it back.

For the world's default sun (150 deg, 55 deg) at 48 deg N: declination 16.0 deg (early May
or early August), 10:50 solar time; 60 minutes later the sun stands at 175.7 deg, 58.0 deg
(the shadows turned 26 deg), 90 minutes later at 189.3 deg, 57.8 deg.
"""

from __future__ import annotations

import math

DEFAULT_LATITUDE_DEG = 48.0
# Below this the renderer's flat shadows (length 1 / tan(elevation)) stop being plausible.
MIN_ELEVATION_DEG = 10.0


def _enu(az_deg: float, el_deg: float) -> tuple[float, float, float]:
    az, el = math.radians(az_deg), math.radians(el_deg)
    return (math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el))


def declination_hour_angle(az_deg: float, el_deg: float,
                           lat_deg: float = DEFAULT_LATITUDE_DEG) -> tuple[float, float]:
    """(declination, hour angle) in degrees of a sun at ``az_deg`` / ``el_deg`` seen from
    ``lat_deg``; the hour angle is negative before solar noon."""
    e, n, u = _enu(az_deg, el_deg)
    phi = math.radians(lat_deg)
    sin_dec = n * math.cos(phi) + u * math.sin(phi)
    dec = math.asin(max(-1.0, min(1.0, sin_dec)))
    ha = math.atan2(-e, u * math.cos(phi) - n * math.sin(phi))
    return math.degrees(dec), math.degrees(ha)


def sun_position(dec_deg: float, ha_deg: float,
                 lat_deg: float = DEFAULT_LATITUDE_DEG) -> tuple[float, float]:
    """(azimuth clockwise from north, elevation) in degrees."""
    dec, ha, phi = math.radians(dec_deg), math.radians(ha_deg), math.radians(lat_deg)
    e = -math.cos(dec) * math.sin(ha)
    n = math.sin(dec) * math.cos(phi) - math.cos(dec) * math.cos(ha) * math.sin(phi)
    u = math.sin(dec) * math.sin(phi) + math.cos(dec) * math.cos(ha) * math.cos(phi)
    return math.degrees(math.atan2(e, n)) % 360.0, math.degrees(math.asin(max(-1.0, min(1.0, u))))


def sun_later(az_deg: float, el_deg: float, minutes: float,
              lat_deg: float = DEFAULT_LATITUDE_DEG) -> tuple[float, float]:
    """Where a sun at ``az_deg`` / ``el_deg`` stands ``minutes`` later (negative: earlier).

    Raises ``ValueError`` if the inputs are not finite, the elevation is not in (0, 90] or
    the sun would be lower than ``MIN_ELEVATION_DEG`` then."""
    for name, v in (("azimuth", az_deg), ("elevation", el_deg), ("minutes", minutes), ("latitude", lat_deg)):
        if not math.isfinite(v):
            raise ValueError(f"sun {name} {v} is not finite")
    if not 0.0 < el_deg <= 90.0:
        raise ValueError(f"sun elevation {el_deg} deg: must be in (0, 90]")
    if not -90.0 < lat_deg < 90.0:
        raise ValueError(f"latitude {lat_deg} deg: must be in (-90, 90)")
    dec, ha = declination_hour_angle(az_deg, el_deg, lat_deg)
    az, el = sun_position(dec, ha + 15.0 * minutes / 60.0, lat_deg)
    if el < MIN_ELEVATION_DEG:
        raise ValueError(f"the sun is {el:.1f} deg high {minutes} min later (below {MIN_ELEVATION_DEG} deg): "
                         "choose a shorter change")
    return az, el
