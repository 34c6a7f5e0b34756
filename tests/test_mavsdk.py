"""The real MAVSDK 4.1 client (native ctypes binding, no mavsdk_server) flies the vehicle.

MAVSDK keeps wall-clock time: 0.5 s per command try, 4 tries, a 3 s heartbeat
timeout and setpoints at 20 Hz wall. The vehicle runs at SPEED simulated
seconds per wall second, so it receives the setpoints at 20/SPEED Hz of
simulated time. That rate must stay well above the offboard-loss rule
(COM_OF_LOSS_T = 1 s, PX4's "> 2 Hz"), so SPEED stays at 3 or below.
Every wait below is bounded in wall time.

Instances 30-33 (API link: MAVSDK listens on 14540+N, the vehicle sends
from 14580+N).
"""

from __future__ import annotations

import asyncio
import math
import time

import pytest

mavsdk = pytest.importorskip("mavsdk")

from mavsdk import ComponentType  # noqa: E402
from mavsdk.asyncio import Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityBodyYawspeed, VelocityNedYaw  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync  # noqa: E402

from vehicle.params import ParameterStore  # noqa: E402

SPEED = 3.0


def sim(seconds: float) -> float:
    """Wall seconds that cover ``seconds`` of simulated time, with margin for slow machines."""
    return seconds / SPEED * 2.0 + 3.0


async def first(subscription, predicate=lambda value: True, timeout_s: float = 10.0, what: str = "a value"):
    """The first value of a MAVSDK subscription that satisfies ``predicate``, within ``timeout_s`` (wall)."""
    last = []

    async def scan():
        async for value in subscription:
            last[:] = [value]
            if predicate(value):
                return value

    try:
        return await asyncio.wait_for(scan(), timeout_s)
    except asyncio.TimeoutError:
        pytest.fail(f"no {what} within {timeout_s:.1f} s (last seen: {last[0] if last else 'nothing'})")
    finally:
        await subscription.aclose()


async def discover(mavsdk_instance: Mavsdk, port: int):
    await mavsdk_instance.add_any_connection(f"udpin://127.0.0.1:{port}")
    system = await mavsdk_instance.first_autopilot(timeout_s=10.0)
    assert system is not None, f"MAVSDK found no autopilot on udpin://127.0.0.1:{port} within 10 s"
    return system


def test_mavsdk_asyncio_full_flight(mavquad_vehicle):
    v = mavquad_vehicle(30, speed=SPEED)
    asyncio.run(asyncio.wait_for(_full_flight(v), 240))


async def _full_flight(v) -> None:
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as m:
        system = await discover(m, v.api_destination)
        assert await system.get_system_id() == v.sysid
        assert (await system.autopilot_type()).name == "PX4"
        tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)

        # Telemetry on the ground: level, at home, disarmed, in HOLD, healthy.
        euler = await first(tel.subscribe_attitude_euler(), what="attitude")
        assert abs(euler.roll_deg) < 2 and abs(euler.pitch_deg) < 2
        pvn = await first(tel.subscribe_position_velocity_ned(), what="position_velocity_ned")
        assert abs(pvn.position.down_m) < 0.1 and math.hypot(pvn.velocity.north_m_s, pvn.velocity.east_m_s) < 0.1
        await first(tel.subscribe_health_all_ok(), lambda ok: ok, 10, "health_all_ok True")
        health = await first(tel.subscribe_health(), what="health")
        assert health.is_armable and health.is_home_position_ok and health.is_global_position_ok
        assert await first(tel.subscribe_armed(), what="armed") is False
        assert await first(tel.subscribe_flight_mode(), what="flight mode") == FlightMode.HOLD
        assert await first(tel.subscribe_landed_state(), what="landed state") == LandedState.ON_GROUND
        assert await first(tel.subscribe_in_air(), what="in_air") is False

        # Takeoff altitude is PX4's MIS_TAKEOFF_ALT, through the parameter protocol.
        await act.set_takeoff_altitude(3.0)
        assert await act.get_takeoff_altitude() == pytest.approx(3.0)

        await act.arm()
        await first(tel.subscribe_armed(), lambda armed: armed, 5, "armed True")
        await act.takeoff()
        await first(tel.subscribe_in_air(), lambda air: air, sim(5), "in_air True")
        await first(tel.subscribe_position_velocity_ned(), lambda p: p.position.down_m < -2.7, sim(15),
                    "altitude 2.7 m after takeoff")
        await first(tel.subscribe_flight_mode(), lambda mode: mode == FlightMode.HOLD, sim(10),
                    "HOLD after the takeoff climb")

        # Offboard, NED velocity: 1 m/s north while turning to face east (yaw 90).
        await off.set_velocity_ned(VelocityNedYaw(1.0, 0.0, 0.0, 90.0))
        await off.start()
        await first(tel.subscribe_flight_mode(), lambda mode: mode == FlightMode.OFFBOARD, 5, "OFFBOARD")
        start = (await first(tel.subscribe_position_velocity_ned())).position
        fast = await first(tel.subscribe_position_velocity_ned(), lambda p: p.velocity.north_m_s > 0.8, sim(8),
                           "north velocity 0.8 m/s")
        assert abs(fast.velocity.east_m_s) < 0.3
        await first(tel.subscribe_attitude_euler(), lambda e: abs(e.yaw_deg - 90.0) < 5.0, sim(10), "yaw 90 deg")
        moved = await first(tel.subscribe_position_velocity_ned(),
                            lambda p: p.position.north_m > start.north_m + 2.0, sim(8), "2 m north")
        assert abs(moved.position.down_m + 3.0) < 0.7, "altitude held within 0.7 m during the NED leg"

        # Offboard, body velocity: forward while facing east means east in NED.
        await off.set_velocity_body(VelocityBodyYawspeed(1.0, 0.0, 0.0, 0.0))
        east = await first(tel.subscribe_position_velocity_ned(), lambda p: p.velocity.east_m_s > 0.8, sim(8),
                           "east velocity 0.8 m/s from body-forward")
        assert abs(east.velocity.north_m_s) < 0.3
        assert await off.is_active()

        await off.stop()
        await first(tel.subscribe_flight_mode(), lambda mode: mode == FlightMode.HOLD, 5, "HOLD after offboard stop")
        await first(tel.subscribe_position_velocity_ned(),
                    lambda p: math.hypot(p.velocity.north_m_s, p.velocity.east_m_s) < 0.3, sim(10), "a stop in HOLD")

        await act.land()
        await first(tel.subscribe_flight_mode(), lambda mode: mode == FlightMode.LAND, 5, "LAND mode")
        await first(tel.subscribe_in_air(), lambda air: not air, sim(20), "in_air False after landing")
        await first(tel.subscribe_landed_state(), lambda s: s == LandedState.ON_GROUND, 5, "ON_GROUND")
        await first(tel.subscribe_armed(), lambda armed: not armed, sim(10), "auto-disarm after landing")
        final = await first(tel.subscribe_position_velocity_ned())
        assert abs(final.position.down_m) < 0.2


def poll(predicate, timeout_s: float, what: str) -> None:
    """Wait (bounded, wall clock) until a cached sync-API value satisfies ``predicate``."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f"no {what} within {timeout_s:.1f} s")
        time.sleep(0.05)


def test_mavsdk_sync_api_telemetry_params_arm_disarm(mavquad_vehicle):
    """The blocking API: discovery, cached telemetry, every parameter, arm and disarm on the ground."""
    from mavsdk import Configuration as SyncConfiguration
    from mavsdk import Mavsdk as SyncMavsdk
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.param import Param
    from mavsdk.plugins.telemetry import Telemetry

    v = mavquad_vehicle(31, speed=SPEED)
    m = SyncMavsdk(SyncConfiguration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        m.add_any_connection_with_handle(f"udpin://127.0.0.1:{v.api_destination}")
        system = m.first_autopilot(10.0)
        assert system is not None
        assert system.get_system_id() == v.sysid
        tel, act, par = Telemetry(system), Action(system), Param(system)

        poll(tel.health_all_ok, 10, "health_all_ok")
        # Cached getters read UNKNOWN until the first EXTENDED_SYS_STATE / HEARTBEAT arrives.
        poll(lambda: tel.landed_state() != LandedState.UNKNOWN, 5, "EXTENDED_SYS_STATE")
        poll(lambda: tel.flight_mode() != FlightMode.UNKNOWN, 5, "a flight mode")
        assert tel.flight_mode() == FlightMode.HOLD
        assert tel.landed_state() == LandedState.ON_GROUND
        assert tel.in_air() is False
        assert abs(tel.position_velocity_ned().position.down_m) < 0.1
        assert abs(tel.attitude_euler().roll_deg) < 2

        params = par.get_all_params()
        names = {p.name for p in params.float_params} | {p.name for p in params.int_params}
        assert names == set(ParameterStore().names())
        assert par.get_param_float("MIS_TAKEOFF_ALT") == pytest.approx(ParameterStore().get("MIS_TAKEOFF_ALT"))

        act.arm()
        poll(tel.armed, 5, "armed True")
        act.disarm()
        poll(lambda: not tel.armed(), 5, "armed False")
    finally:
        m.destroy()
