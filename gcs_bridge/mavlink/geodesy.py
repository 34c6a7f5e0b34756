"""Local NED <-> latitude/longitude, as PX4 converts them (lib/geo's map projection).

PX4 projects around its reference (home) with the azimuthal equidistant
projection on a sphere of radius 6 371 000 m, so a ground station that plans a
mission kilometres away sees the positions PX4 itself would report. A flat
earth on the equatorial radius differs by about 11 m at 10 km; a WGS-84 tangent
plane by tens of metres. Functions take the math namespace of
:mod:`vehicle.mathns`: floats for one vehicle, numpy arrays for a swarm's
columnar sample, from one source.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from vehicle.mathns import SCALAR

EARTH_RADIUS_M = 6371000.0      # PX4's CONSTANTS_RADIUS_OF_EARTH
_TINY = 2.220446049250313e-16   # DBL_EPSILON: PX4's "at the reference" test


@dataclass(frozen=True, slots=True)
class MapReference:
    """The projection's centre (home), with its trigonometry done once."""

    lat_rad: float
    lon_rad: float
    sin_lat: float
    cos_lat: float

    @classmethod
    def at(cls, lat_deg: float, lon_deg: float) -> MapReference:
        lat, lon = math.radians(lat_deg), math.radians(lon_deg)
        return cls(lat, lon, math.sin(lat), math.cos(lat))


def project(ref: MapReference, lat_deg, lon_deg, ns=SCALAR):
    """(north, east) metres of a latitude/longitude from the reference (PX4's project)."""
    lat = lat_deg * (math.pi / 180.0)
    lon = lon_deg * (math.pi / 180.0)
    sin_lat, cos_lat = ns.sin(lat), ns.cos(lat)
    d_lon = lon - ref.lon_rad
    cos_d_lon = ns.cos(d_lon)
    c = ns.acos(ns.clip(ref.sin_lat * sin_lat + ref.cos_lat * cos_lat * cos_d_lon, -1.0, 1.0))
    at_ref = abs(c) < _TINY
    k = ns.where(at_ref, 1.0, c / ns.sin(ns.where(at_ref, 1.0, c)))
    north = k * (ref.cos_lat * sin_lat - ref.sin_lat * cos_lat * cos_d_lon) * EARTH_RADIUS_M
    east = k * cos_lat * ns.sin(d_lon) * EARTH_RADIUS_M
    return north, east


def reproject(ref: MapReference, north_m, east_m, ns=SCALAR):
    """(lat, lon) degrees of a local (north, east) offset from the reference (PX4's reproject)."""
    x = north_m / EARTH_RADIUS_M
    y = east_m / EARTH_RADIUS_M
    c = ns.sqrt(x * x + y * y)
    at_ref = abs(c) <= _TINY
    c_safe = ns.where(at_ref, 1.0, c)
    sin_c, cos_c = ns.sin(c), ns.cos(c)
    lat = ns.asin(ns.clip(cos_c * ref.sin_lat + (x * sin_c * ref.cos_lat) / c_safe, -1.0, 1.0))
    lon = ref.lon_rad + ns.atan2(y * sin_c, c * ref.cos_lat * cos_c - x * ref.sin_lat * sin_c)
    lat = ns.where(at_ref, ref.lat_rad, lat)
    lon = ns.where(at_ref, ref.lon_rad, lon)
    return lat * (180.0 / math.pi), lon * (180.0 / math.pi)
