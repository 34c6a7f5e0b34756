"""Local NED <-> lat/lon as PX4 computes it: azimuthal equidistant on a 6 371 km sphere.

The reference points were computed from PX4's formulas (lib/geo, map_projection
reproject) at 40 significant digits, around PX4 SITL's home. A round trip alone
would prove nothing: a flat earth passes it too; these points tell them apart.
"""

import math

import numpy as np
import pytest

from gcs_bridge.mavlink.geodesy import MapReference, project, reproject
from gcs_bridge.mavlink.telemetry import DEFAULT_HOME, TelemetryContext, lat_lon_from_ned, ned_from_lat_lon
from vehicle.mathns import ARRAY

HOME = MapReference.at(DEFAULT_HOME[0], DEFAULT_HOME[1])

# (north m, east m) -> (lat deg, lon deg), from PX4's reproject in 40-digit arithmetic
REFERENCE = [
    ((100.0, 0.0), (47.398641321605919, 8.545594)),
    ((0.0, 1000.0), (47.397741232516452, 8.5588797879005517)),
    ((7071.0678, 7071.0678), (47.461295206878035, 8.6396522190644218)),     # 10 km north-east
    ((-10000.0, 2500.0), (47.307805053109499, 8.5787519012081546)),
]


@pytest.mark.parametrize("ned, latlon", REFERENCE)
def test_reproject_matches_px4_at_100_m_1_km_and_10_km(ned, latlon):
    lat, lon = reproject(HOME, *ned)
    assert lat == pytest.approx(latlon[0], abs=1e-11) and lon == pytest.approx(latlon[1], abs=1e-11)   # ~1 um


@pytest.mark.parametrize("ned, latlon", REFERENCE)
def test_project_is_its_inverse_at_the_reference_points(ned, latlon):
    north, east = project(HOME, *latlon)
    assert north == pytest.approx(ned[0], abs=1e-6) and east == pytest.approx(ned[1], abs=1e-6)


def test_a_flat_earth_would_be_metres_off_at_10_km():
    """The equatorial-radius flat earth this replaced: 11 m wrong at 10 km."""
    (north, east), (lat, _) = REFERENCE[3]
    flat_lat = DEFAULT_HOME[0] + math.degrees(north / 6378137.0)
    assert abs(flat_lat - lat) * 111_000 > 10.0


def test_at_home_and_over_arrays():
    assert reproject(HOME, 0.0, 0.0) == pytest.approx(DEFAULT_HOME[:2], abs=1e-12)
    assert project(HOME, *DEFAULT_HOME[:2]) == (0.0, 0.0)
    norths = np.array([ned[0] for ned, _ in REFERENCE] + [0.0])
    easts = np.array([ned[1] for ned, _ in REFERENCE] + [0.0])
    lat, lon = reproject(HOME, norths, easts, ARRAY)
    for k, (ned, _) in enumerate(REFERENCE):
        assert (lat[k], lon[k]) == pytest.approx(reproject(HOME, *ned), abs=1e-12)
    assert (lat[-1], lon[-1]) == pytest.approx(DEFAULT_HOME[:2], abs=1e-12)


def test_telemetry_reports_positions_on_px4s_projection():
    ctx = TelemetryContext()
    (ned, latlon) = REFERENCE[2]
    assert lat_lon_from_ned(ctx, *ned) == pytest.approx(latlon, abs=1e-11)
    assert ned_from_lat_lon(ctx, *latlon) == pytest.approx(ned, abs=1e-6)
