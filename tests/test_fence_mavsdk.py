"""MAVSDK 4.1 (native binding): the Geofence plugin's upload is enforced with
PX4's breach text and GF_ACTION's HOLD, and Action.do_orbit flies an orbit of
the asked radius while ORBIT_EXECUTION_STATUS goes out. Action.goto_location
and set_current_speed are flown in test_flyview.

MAVSDK keeps wall-clock time, so the vehicle runs at SPEED 2 (see
test_mavsdk). A pymavlink ground station on the GCS link watches for
ORBIT_EXECUTION_STATUS meanwhile. Every wait is bounded in wall time.
Instance 18.
"""

from __future__ import annotations

import asyncio
import math

import pytest

mavsdk = pytest.importorskip("mavsdk")

from mavsdk import ComponentType  # noqa: E402
from mavsdk.asyncio import Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.geofence import GeofenceAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync  # noqa: E402
from mavsdk.plugins.action import OrbitYawBehavior  # noqa: E402
from mavsdk.plugins.geofence import FenceType, GeofenceData, Point, Polygon  # noqa: E402
from test_fence_e2e import ALT_AMSL, FENCE_HALF_M, _lat_lon  # noqa: E402
from test_mavsdk import discover, first  # noqa: E402
from test_mission_e2e import Gcs  # noqa: E402

from gcs_bridge.mavlink.layout import addressing  # noqa: E402
from vehicle.geofence import BreachKind  # noqa: E402

SPEED = 2.0


def sim(seconds: float) -> float:
    return seconds / SPEED * 2.0 + 5.0


def test_mavsdk_geofence_upload_breach_and_do_orbit(mavquad_vehicle):
    v = mavquad_vehicle(18, speed=SPEED)
    asyncio.run(asyncio.wait_for(_flight(v), 300))


async def _flight(v) -> None:
    a = addressing(v.instance)
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as m:
        system = await discover(m, v.api_destination)
        tel, act, fence = TelemetryAsync(system), ActionAsync(system), GeofenceAsync(system)
        corners = [(FENCE_HALF_M, FENCE_HALF_M), (FENCE_HALF_M, -FENCE_HALF_M), (-FENCE_HALF_M, -FENCE_HALF_M),
                   (-FENCE_HALF_M, FENCE_HALF_M)]
        polygon = Polygon([Point(*_lat_lon(n, e)) for n, e in corners], FenceType.INCLUSION)
        await fence.upload_geofence(GeofenceData(polygons=[polygon]))

        await act.arm()
        await act.takeoff()
        await first(tel.subscribe_position_velocity_ned(), lambda p: p.position.down_m < -2.2, sim(15), "a takeoff")
        await first(tel.subscribe_flight_mode(), lambda mode: mode == FlightMode.HOLD, sim(10), "HOLD")
        breach = asyncio.ensure_future(first(tel.subscribe_status_text(), lambda t: t.text == BreachKind.FENCE.value,
                                             sim(40), "the breach STATUSTEXT"))
        await asyncio.sleep(0)                                   # subscribed before the flight out
        lat, lon = _lat_lon(70.0, 0.0)
        await act.goto_location(lat, lon, ALT_AMSL + 3.0, 0.0)
        await breach
        held = await first(tel.subscribe_position_velocity_ned(),
                           lambda p: math.hypot(p.velocity.north_m_s, p.velocity.east_m_s) < 0.3
                           and p.position.north_m > FENCE_HALF_M - 1.0, sim(20), "a stop past the fence")
        assert held.position.north_m < FENCE_HALF_M + 8.0         # GF_ACTION 2 (PX4's default): hold there

        # an orbit around a point inside the fence: radius 8 m, 2 m/s, facing the centre
        centre_n, centre_e = 20.0, 0.0
        lat, lon = _lat_lon(centre_n, centre_e)
        gcs = await asyncio.to_thread(Gcs, a.gcs_bind, a.sysid)
        try:
            await act.do_orbit(8.0, 2.0, OrbitYawBehavior.HOLD_FRONT_TO_CIRCLE_CENTER, lat, lon, ALT_AMSL + 4.0)
            status = await asyncio.to_thread(gcs.recv, {"ORBIT_EXECUTION_STATUS"}, wall_s=sim(5))
            assert status is not None and status.radius == 8.0
            assert (status.x, status.y) == (round(lat * 1e7), round(lon * 1e7))
        finally:
            gcs.close()
        await first(tel.subscribe_position_velocity_ned(),
                    lambda p: abs(math.hypot(p.position.north_m - centre_n, p.position.east_m - centre_e) - 8.0) < 0.5,
                    sim(30), "on the circle")
        radii = []

        async def sample():
            async for p in tel.subscribe_position_velocity_ned():
                radii.append(math.hypot(p.position.north_m - centre_n, p.position.east_m - centre_e))
                if len(radii) >= 60:
                    return

        await asyncio.wait_for(sample(), sim(20))
        assert max(abs(r - 8.0) for r in radii[10:]) < 1.0
        await act.land()
        await first(tel.subscribe_in_air(), lambda air: not air, sim(30), "landed")
