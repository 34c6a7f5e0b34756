"""QGroundControl's Fly view: "Go to location" and Pause (DO_REPOSITION), and
DO_CHANGE_SPEED, with PX4's semantics."""

from __future__ import annotations

import asyncio
import math

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink.commands import CommandArgs
from gcs_bridge.mavlink.flyview import INT32_MAX, reposition_from
from gcs_bridge.mavlink.geodesy import reproject
from gcs_bridge.mavlink.telemetry import TelemetryContext
from vehicle.interface import Arm, ChangeSpeed, FlightMode, Reposition, Result, ReturnToLaunch, Takeoff
from vehicle.sim import Vehicle

CTX = TelemetryContext()
CHANGE_MODE = mavlink2.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE


def _int_args(lat_e7, lon_e7, alt, *, speed=-1.0, flags=CHANGE_MODE, yaw=math.nan,
              frame=mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
    return CommandArgs(mavlink2.MAV_CMD_DO_REPOSITION, (speed, flags, 0.0, yaw, float(lat_e7), float(lon_e7), alt), frame)


def test_reposition_reads_both_command_forms_as_px4():
    lat, lon = reproject(CTX.map_ref, 40.0, -20.0)
    rp = reposition_from(_int_args(round(lat * 1e7), round(lon * 1e7), 12.0, speed=4.0, yaw=90.0), CTX)
    assert rp.north_m == pytest.approx(40.0, abs=0.02) and rp.east_m == pytest.approx(-20.0, abs=0.02)
    assert rp.down_m == -12.0 and rp.speed_mps == 4.0 and rp.yaw_rad == pytest.approx(math.pi / 2) and rp.change_mode
    pause = reposition_from(_int_args(INT32_MAX, INT32_MAX, math.nan), CTX)          # QGC's Pause
    assert (pause.north_m, pause.east_m, pause.down_m, pause.speed_mps) == (None, None, None, None)
    amsl = reposition_from(_int_args(INT32_MAX, INT32_MAX, CTX.home_alt_m + 7.0, frame=mavlink2.MAV_FRAME_GLOBAL_INT), CTX)
    assert amsl.down_m == pytest.approx(-7.0)
    long = reposition_from(CommandArgs(192, (-1.0, 1.0, 0.0, math.nan, math.nan, math.nan, math.nan), None), CTX)
    assert long.north_m is None and long.down_m is None
    assert "frame" in reposition_from(_int_args(0, 0, 0.0, frame=mavlink2.MAV_FRAME_LOCAL_NED), CTX)


def _airborne() -> Vehicle:
    v = Vehicle()
    v.submit(Arm())
    v.submit(Takeoff(altitude_m=5.0))
    v.run_for(8.0)
    return v


def test_go_to_location_arrives_at_the_asked_speed_and_holds():
    v = _airborne()
    assert v.submit(Reposition(30.0, -10.0, -8.0, speed_mps=4.0)).accepted
    fastest = 0.0
    for _ in range(30):
        v.run_for(1.0)
        fastest = max(fastest, math.hypot(*v.snapshot().velocity_ned_mps[:2]))
    s = v.snapshot()
    assert s.mode is FlightMode.HOLD
    assert math.dist(s.position_ned_m, (30.0, -10.0, -8.0)) < 0.5
    assert 3.5 < fastest < 4.3


def test_pause_holds_where_the_vehicle_is():
    v = _airborne()
    v.submit(Reposition(100.0, 0.0, None, speed_mps=5.0))
    v.run_for(4.0)
    here = v.snapshot().position_ned_m
    assert v.submit(Reposition()).accepted                                      # every axis kept: a pause
    v.run_for(10.0)
    s = v.snapshot()
    assert s.position_ned_m[0] < here[0] + 5.0 and math.hypot(*s.velocity_ned_mps[:2]) < 0.3


def test_reposition_refusals_and_the_speed_change():
    grounded = Vehicle()
    assert grounded.submit(Reposition(10.0, 0.0, -5.0)).result is Result.TEMPORARILY_REJECTED
    v = _airborne()
    assert v.submit(Reposition(math.nan, 0.0, -5.0)).result is Result.DENIED
    assert v.submit(Reposition(5.0, 0.0, -5.0, speed_mps=50.0)).result is Result.DENIED
    assert v.submit(Reposition(1e6, 0.0, -5.0)).result is Result.DENIED
    assert v.submit(ChangeSpeed(2.0)).accepted
    assert v.submit(ChangeSpeed(-3.0)).result is Result.DENIED
    v.submit(Reposition(30.0, 0.0, None))
    v.run_for(20.0)
    v.submit(ReturnToLaunch())
    fastest = 0.0
    for _ in range(40):
        v.run_for(1.0)
        fastest = max(fastest, math.hypot(*v.snapshot().velocity_ned_mps[:2]))
    assert 1.5 < fastest < 2.3                                                  # RTL returned at the changed speed


def test_mavlink_go_to_location_and_pause(mavquad_vehicle):
    from test_mavlink_e2e import connect, take_off

    v = mavquad_vehicle(36, speed=4)
    c = connect(v)
    try:
        take_off(c)
        lat, lon = reproject(CTX.map_ref, 25.0, 5.0)
        c.conn.mav.command_int_send(v.sysid, 1, mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                    mavlink2.MAV_CMD_DO_REPOSITION, 0, 0, 5.0, CHANGE_MODE, 0, math.nan,
                                    round(lat * 1e7), round(lon * 1e7), 6.0)
        ack = c.wait_type("COMMAND_ACK", lambda m: m.command == mavlink2.MAV_CMD_DO_REPOSITION)
        assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
        c.wait_type("LOCAL_POSITION_NED", lambda m: math.dist((m.x, m.y, m.z), (25.0, 5.0, -6.0)) < 0.5)
        c.command(mavlink2.MAV_CMD_DO_CHANGE_SPEED, 1, 3.0, -1)
        bad = c.command(mavlink2.MAV_CMD_DO_REPOSITION, -1, CHANGE_MODE, 0, math.nan, 91.0, 0.0, 5.0, expect=None)
        assert bad.result == mavlink2.MAV_RESULT_DENIED
    finally:
        c.close()


def test_mavsdk_goto_location_and_set_current_speed(mavquad_vehicle):
    pytest.importorskip("mavsdk")
    v = mavquad_vehicle(35, speed=2)
    asyncio.run(asyncio.wait_for(_mavsdk_goto(v), 180))


async def _mavsdk_goto(v) -> None:
    from mavsdk import ComponentType
    from mavsdk.asyncio import Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    from test_mavsdk import discover, first

    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as m:
        system = await discover(m, v.api_destination)
        action, telemetry = ActionAsync(system), TelemetryAsync(system)
        await action.arm()
        await action.takeoff()
        await first(telemetry.subscribe_position(), lambda p: p.relative_altitude_m > 2.0, 30.0, "a takeoff")
        await action.set_current_speed(3.0)
        lat, lon = reproject(CTX.map_ref, 15.0, 0.0)
        await action.goto_location(lat, lon, CTX.home_alt_m + 4.0, 0.0)          # AMSL, as MAVSDK sends it
        await first(telemetry.subscribe_position_velocity_ned(),
                    lambda pv: abs(pv.position.north_m - 15.0) < 0.5 and abs(pv.position.down_m + 4.0) < 0.5,
                    60.0, "the vehicle at the location")
        await action.land()
