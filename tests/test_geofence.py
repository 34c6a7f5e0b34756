"""The geofence's geometry and its breach actions, rally points for RTL, DO_SET_HOME:
PX4's semantics, without sockets (the end-to-end flights are in test_fence_e2e)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vehicle.geofence import (
    BreachKind,
    FenceCircle,
    FenceError,
    FenceLimits,
    FenceMonitor,
    FencePolygon,
    Geofence,
    breaches,
    fence_from_items,
    home_inside_fence,
    inside_circle,
    inside_fence,
    inside_polygon,
)
from vehicle.interface import (
    Arm,
    FlightMode,
    Reposition,
    Result,
    ReturnToLaunch,
    SetHome,
    Takeoff,
    UseGeofence,
    UseRallyPoints,
)
from vehicle.mathns import ARRAY
from vehicle.params import ParameterStore
from vehicle.plan import GeoPoint, PlanItem
from vehicle.rally import RallyPoint, RtlDestinationKind, rtl_destination
from vehicle.sim import Vehicle

SQUARE = FencePolygon(True, (10.0, 10.0, -10.0, -10.0), (10.0, -10.0, -10.0, 10.0))
# a concave "L": the square's north-east quarter cut away
ELL = FencePolygon(True, (10.0, 10.0, -10.0, -10.0, 0.0, 0.0), (0.0, -10.0, -10.0, 10.0, 10.0, 0.0))


def test_polygon_containment_inside_outside_and_concave():
    assert inside_polygon(SQUARE, 0.0, 0.0) and inside_polygon(SQUARE, 9.9, -9.9)
    assert not inside_polygon(SQUARE, 10.1, 0.0) and not inside_polygon(SQUARE, 0.0, -30.0)
    assert inside_polygon(ELL, 5.0, -5.0) and inside_polygon(ELL, -5.0, 5.0)
    assert not inside_polygon(ELL, 5.0, 5.0)                        # the notch of the L


def test_polygon_edges_follow_px4s_comparisons():
    # PNPOLY as PX4 writes it: (lon_i >= lon) != (lon_j >= lon) and lat <= crossing.
    # A point on the north or east edge is inside, on the south or west edge outside.
    assert inside_polygon(SQUARE, 10.0, 0.0) and inside_polygon(SQUARE, 0.0, 10.0)
    assert not inside_polygon(SQUARE, -10.0, 0.0) and not inside_polygon(SQUARE, 0.0, -10.0)
    assert inside_polygon(SQUARE, 10.0, 10.0) and not inside_polygon(SQUARE, -10.0, -10.0)   # corners likewise
    # an edge along a meridian (lon_i == lon_j) never divides by zero
    assert inside_polygon(FencePolygon(True, (0.0, 5.0, 0.0), (0.0, 0.0, 5.0)), 1.0, 1.0)


def test_circle_edge_is_outside_and_arrays_match_scalars():
    c = FenceCircle(True, 0.0, 0.0, 5.0)
    assert inside_circle(c, 3.0, 3.9) and not inside_circle(c, 3.0, 4.0)
    fence = Geofence((ELL,), (FenceCircle(False, -5.0, -5.0, 2.0),))
    rng = np.random.default_rng(1)
    n, e = rng.uniform(-15, 15, 500), rng.uniform(-15, 15, 500)
    batch = inside_fence(fence, n, e, ARRAY)
    assert batch.shape == (500,) and 0 < batch.sum() < 500
    assert list(batch) == [inside_fence(fence, float(a), float(b)) for a, b in zip(n, e)]


def test_areas_are_anded_as_px4_does():
    square, exclusion = SQUARE, FenceCircle(False, 0.0, 0.0, 3.0)
    fence = Geofence((square,), (exclusion,))
    assert inside_fence(fence, 5.0, 5.0)
    assert not inside_fence(fence, 1.0, 1.0)                          # in the exclusion circle
    assert not inside_fence(fence, 20.0, 0.0)                         # outside the inclusion
    two = Geofence((), (FenceCircle(True, 0.0, 0.0, 5.0), FenceCircle(True, 8.0, 0.0, 5.0)))
    assert inside_fence(two, 4.0, 0.0) and not inside_fence(two, 0.0, 0.0)   # inside both, not either
    assert home_inside_fence(fence, 5.0, 5.0) and not home_inside_fence(fence)
    assert inside_fence(Geofence(), 1e6, 1e6)                          # empty: no restriction


def test_max_distances_count_from_home():
    limits = FenceLimits(max_horizontal_m=50.0, max_vertical_m=20.0)
    home = (100.0, 0.0, 0.0)
    assert breaches(Geofence(), limits, 140.0, 0.0, -10.0, home) == ()
    assert breaches(Geofence(), limits, 0.0, 0.0, -10.0, home) == (BreachKind.MAX_HORIZONTAL,)
    assert breaches(Geofence(), limits, 100.0, 0.0, -25.0, home) == (BreachKind.MAX_VERTICAL,)
    assert breaches(Geofence(), FenceLimits(), 1e5, 1e5, -1e4) == ()   # 0: off


def test_bad_geometry_is_refused_with_the_argument_named():
    with pytest.raises(ValueError, match="at least 3"):
        FencePolygon(True, (0.0, 1.0), (0.0, 1.0))
    with pytest.raises(ValueError, match="radius_m"):
        FenceCircle(True, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="finite"):
        FencePolygon(True, (0.0, 1.0, math.nan), (0.0, 1.0, 2.0))


def _vertex(command, count, lat, lon):
    return PlanItem(command, (float(count), 0.0, 0.0, 0.0), GeoPoint(lat, lon, 0.0))


def test_fence_plan_items_group_into_polygons_and_circles():
    project = lambda lat, lon: (lat * 100.0, lon * 100.0)           # noqa: E731 - a toy projection
    items = [_vertex(5001, 3, 0.0, 0.0), _vertex(5001, 3, 1.0, 0.0), _vertex(5001, 3, 0.0, 1.0),
             PlanItem(5000, position=GeoPoint(0.1, 0.1, 0.0)),        # a return point: skipped, as PX4
             _vertex(5004, 7.5, 0.2, 0.2)]
    fence = fence_from_items(items, project)
    assert len(fence.polygons) == 1 and fence.polygons[0].north_m == (0.0, 100.0, 0.0)
    assert fence.circles == (FenceCircle(False, 20.0, 20.0, 7.5),)
    with pytest.raises(FenceError, match="item 0 needs 3 vertices"):
        fence_from_items(items[:2] + [_vertex(5001, 4, 0.0, 1.0), _vertex(5001, 4, 0.0, 1.0)], project)
    with pytest.raises(FenceError, match="too few"):
        fence_from_items([_vertex(5002, 2, 0.0, 0.0), _vertex(5002, 2, 1.0, 0.0)], project)


def test_the_monitor_checks_rarely_far_from_the_fence_and_acts_once():
    m = FenceMonitor()
    m.set_fence(Geofence((FencePolygon(True, (500.0, 500.0, -500.0, -500.0), (500.0, -500.0, -500.0, 500.0)),)), 0.0)
    assert m.check(0.0, 0.0, 0.0, -5.0, FenceLimits(), (0.0, 0.0, 0.0), 12.0, 3.0) == ()
    assert m.next_check_s == pytest.approx(5.0)                        # 500 m away: not before 5 s
    m.check(1.0, 498.0, 0.0, -5.0, FenceLimits(), (0.0, 0.0, 0.0), 12.0, 3.0)
    assert m.next_check_s == pytest.approx(1.2)                        # 2 m away: PX4's 0.2 s
    assert m.check(1.2, 501.0, 0.0, -5.0, FenceLimits(), (0.0, 0.0, 0.0), 12.0, 3.0) == (BreachKind.FENCE,)
    assert m.check(1.4, 502.0, 0.0, -5.0, FenceLimits(), (0.0, 0.0, 0.0), 12.0, 3.0) == ()   # still out: once


def test_rally_point_closer_than_home_wins_per_rtl_type():
    rally = (RallyPoint(100.0, 0.0), RallyPoint(0.0, 200.0))
    near_rally = rtl_destination(90.0, 0.0, 0.0, 0.0, rally, 0)
    assert near_rally.kind is RtlDestinationKind.RALLY and near_rally.north_m == 100.0
    assert rtl_destination(10.0, 0.0, 0.0, 0.0, rally, 0).kind is RtlDestinationKind.HOME
    assert rtl_destination(10.0, 0.0, 0.0, 0.0, rally, 1).kind is RtlDestinationKind.RALLY   # type 1: a rally point
    assert rtl_destination(10.0, 0.0, 0.0, 0.0, (), 1).kind is RtlDestinationKind.HOME


def _airborne(**params) -> Vehicle:
    v = Vehicle(params=ParameterStore(params))
    v.submit(Arm())
    v.submit(Takeoff(altitude_m=5.0))
    v.run_for(7.0)
    return v


def _fly_out(v: Vehicle, north_m: float, seconds: float) -> list[str]:
    texts = [e.text for e in v.drain_events()]
    v.submit(Reposition(north_m, 0.0, None, speed_mps=5.0))
    for _ in range(round(seconds)):
        v.run_for(1.0)
        texts += [e.text for e in v.drain_events()]
    return texts


@pytest.mark.parametrize("action, mode", [(1, FlightMode.HOLD), (2, FlightMode.HOLD), (3, FlightMode.RTL),
                                          (5, FlightMode.LAND)])
def test_each_gf_action_on_a_breach(action, mode):
    v = _airborne(GF_ACTION=float(action), RTL_RETURN_ALT=8.0)
    v.submit(UseGeofence(Geofence((), (FenceCircle(True, 0.0, 0.0, 20.0),))))
    texts = _fly_out(v, 60.0, 12.0)
    assert texts.count(BreachKind.FENCE.value) == 1
    s = v.snapshot()
    assert s.mode is mode
    if action == 1:                                    # a warning only: the reposition went on
        assert s.position_ned_m[0] > 50.0
    else:
        assert f"Failsafe activated: switching to {mode.name}" in texts
        assert s.position_ned_m[0] < 30.0              # stopped near the fence (or on the way back)


def test_terminate_stops_the_motors_and_max_distance_counts_from_the_new_home():
    v = _airborne(GF_ACTION=4.0, GF_MAX_HOR_DIST=30.0)
    assert v.submit(SetHome((10.0, 0.0, 0.0))).accepted
    assert v.snapshot().home_ned_m == (10.0, 0.0, 0.0)
    texts = _fly_out(v, 80.0, 12.0)
    assert BreachKind.MAX_HORIZONTAL.value in texts and "Failsafe activated: flight termination" in texts
    s = v.snapshot()
    assert not s.armed and 39.0 < s.position_ned_m[0] < 50.0           # breached at 40 m north of the origin
    assert v.submit(SetHome((math.nan, 0.0, 0.0))).result is Result.DENIED


def test_rtl_lands_at_the_nearer_rally_point():
    v = _airborne(RTL_RETURN_ALT=6.0)
    v.submit(UseRallyPoints((RallyPoint(40.0, 0.0), RallyPoint(-40.0, 0.0))))
    v.submit(Reposition(30.0, 5.0, None, speed_mps=5.0))
    v.run_for(12.0)
    v.submit(ReturnToLaunch())
    texts = []
    for _ in range(60):
        v.run_for(1.0)
        texts += [e.text for e in v.drain_events()]
        if v.snapshot().landed_state == 1:
            break
    s = v.snapshot()
    assert "RTL: landing at rally point" in texts
    assert math.hypot(s.position_ned_m[0] - 40.0, s.position_ned_m[1]) < 0.6 and s.position_ned_m[2] > -0.1


def test_areas_home_or_the_flying_vehicle_would_breach_are_discarded_as_px4_does():
    v = Vehicle()
    keep, away = FenceCircle(True, 0.0, 0.0, 50.0), FenceCircle(True, 200.0, 0.0, 20.0)
    assert v.submit(UseGeofence(Geofence((), (keep, away)))).accepted
    assert v.modes.fence.fence.circles == (keep,)
    assert "Geofence invalid, doesn't contain Home position" in [e.text for e in v.drain_events()]
    flying = _airborne()
    flying.submit(Reposition(30.0, 0.0, None, speed_mps=5.0))
    flying.run_for(10.0)
    flying.drain_events()
    home_only = FenceCircle(False, 30.0, 0.0, 5.0)       # excludes where the vehicle is, not home
    flying.submit(UseGeofence(Geofence((), (keep, home_only))))
    assert flying.modes.fence.fence.circles == (keep,)
    assert "Geofence invalid, doesn't contain current vehicle position" in [e.text for e in flying.drain_events()]
