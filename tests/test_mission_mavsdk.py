"""MAVSDK 4.1 (native binding, as in test_mavsdk) flies missions in AUTO.MISSION.

Mission: upload a plan of waypoints (MAVSDK writes NAV_WAYPOINT items, with
NaN where a value is unset), arm, start (MAVSDK switches to AUTO.MISSION),
follow the progress to "finished" (MAVSDK decides that from MISSION_CURRENT and
MISSION_ITEM_REACHED), and download the plan back. MissionRaw: takeoff,
waypoint, land as raw MISSION_ITEM_INTs, flown to the landing, and downloaded
equal. MAVSDK's timeouts are wall time, so the vehicle runs at SPEED.
Instances 643-644 (their API destination from the swarm layout).
"""

from __future__ import annotations

import asyncio
import math

import pytest

mavsdk = pytest.importorskip("mavsdk")

from mavsdk import ComponentType  # noqa: E402
from mavsdk.asyncio import Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.mission import MissionAsync  # noqa: E402
from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync  # noqa: E402
from mavsdk.plugins.mission.mission import MissionItem, MissionPlan  # noqa: E402
from mavsdk.plugins.mission_raw.mission_raw import MissionItem as RawItem  # noqa: E402
from test_mavsdk import discover, first  # noqa: E402

from gcs_bridge.mavlink.layout import addressing  # noqa: E402
from gcs_bridge.mavlink.telemetry import TelemetryContext, lat_lon_from_ned, ned_from_lat_lon  # noqa: E402

SPEED = 4.0
CTX = TelemetryContext()


def wall(sim_s: float) -> float:
    return sim_s / SPEED * 2.0 + 5.0


def waypoint(n: float, e: float, alt: float) -> MissionItem:
    lat, lon = lat_lon_from_ned(CTX, n, e)
    return MissionItem(latitude_deg=lat, longitude_deg=lon, relative_altitude_m=alt, is_fly_through=True)


def test_mavsdk_mission_upload_start_finish_download(mavquad_vehicle):
    v = mavquad_vehicle(643, speed=SPEED)
    asyncio.run(asyncio.wait_for(_mission(v), 240))


async def _mission(v) -> None:
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as m:
        system = await discover(m, addressing(v.instance).api_dest)
        tel, act, mis = TelemetryAsync(system), ActionAsync(system), MissionAsync(system)
        plan = MissionPlan([waypoint(0.0, 0.0, 5.0), waypoint(12.0, 0.0, 5.0), waypoint(12.0, 12.0, 6.0)])
        await mis.set_return_to_launch_after_mission(False)
        await mis.upload_mission(plan)
        await first(tel.subscribe_health_all_ok(), lambda ok: ok, 10, "health_all_ok True")
        await act.arm()
        await mis.start_mission()
        await first(tel.subscribe_flight_mode(), lambda mode: mode == FlightMode.MISSION, 5, "MISSION mode")
        seen = []

        def progressed(p):
            seen.append((p.current, p.total))
            return p.current == p.total
        await first(mis.subscribe_mission_progress(), progressed, wall(60), "the mission finished")
        assert await mis.is_mission_finished()
        currents = [c for c, _ in seen]
        assert currents == sorted(currents) and seen[-1] == (3, 3)
        # the end of a mission: loitering at its last item (reached inside NAV_ACC_RAD, then settled on it)
        await first(tel.subscribe_position_velocity_ned(),
                    lambda p: math.hypot(p.position.north_m - 12.0, p.position.east_m - 12.0) < 0.3
                    and abs(p.position.down_m + 6.0) < 0.3, wall(15), "loitering at the last waypoint")
        assert await first(tel.subscribe_in_air(), what="in_air") is True
        assert await first(tel.subscribe_flight_mode(), what="flight mode") == FlightMode.MISSION
        got = (await mis.download_mission()).mission_items
        assert len(got) == 3
        for sent, back in zip(plan.mission_items, got):
            assert back.latitude_deg == pytest.approx(sent.latitude_deg, abs=1e-7)
            assert back.longitude_deg == pytest.approx(sent.longitude_deg, abs=1e-7)
            assert back.relative_altitude_m == pytest.approx(sent.relative_altitude_m, abs=1e-3)


def raw(seq: int, command: int, n: float, e: float, alt: float, p1: float = 0.0) -> RawItem:
    lat, lon = lat_lon_from_ned(CTX, n, e)
    return RawItem(seq=seq, frame=6, command=command, current=int(seq == 0), autocontinue=1, param1=p1,
                   param2=0.0, param3=0.0, param4=float("nan"), x=int(round(lat * 1e7)), y=int(round(lon * 1e7)),
                   z=alt, mission_type=0)


def test_mavsdk_mission_raw_flies_to_the_landing(mavquad_vehicle):
    v = mavquad_vehicle(644, speed=SPEED)
    asyncio.run(asyncio.wait_for(_mission_raw(v), 240))


async def _mission_raw(v) -> None:
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as m:
        system = await discover(m, addressing(v.instance).api_dest)
        tel, act, raw_mission = TelemetryAsync(system), ActionAsync(system), MissionRawAsync(system)
        items = [raw(0, 22, 0.0, 0.0, 5.0), raw(1, 16, 10.0, 5.0, 5.0, p1=1.0), raw(2, 21, 10.0, 10.0, 0.0)]
        await raw_mission.upload_mission(items)
        await first(tel.subscribe_health_all_ok(), lambda ok: ok, 10, "health_all_ok True")
        await act.arm()
        await raw_mission.start_mission()
        await first(raw_mission.subscribe_mission_progress(), lambda p: p.current == p.total, wall(80),
                    "the raw mission finished")
        await first(tel.subscribe_landed_state(), lambda s: s == LandedState.ON_GROUND, wall(10), "on the ground")
        pos = await first(tel.subscribe_position_velocity_ned(), what="position")
        assert math.hypot(pos.position.north_m - 10.0, pos.position.east_m - 10.0) < 1.0
        got = await raw_mission.download_mission()
        assert [(i.seq, i.command, i.x, i.y) for i in got] == [(i.seq, i.command, i.x, i.y) for i in items]
        n, e = ned_from_lat_lon(CTX, got[2].x * 1e-7, got[2].y * 1e-7)
        assert math.hypot(n - 10.0, e - 10.0) < 0.01
