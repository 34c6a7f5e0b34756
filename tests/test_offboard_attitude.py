"""Offboard attitude and body rates (SET_ATTITUDE_TARGET), as PX4 flies them: the
attitude straight into the paper's attitude law (Eq. 33), the thrust into u1, body
rates tracked by the same exact linearization at the rate level."""

from __future__ import annotations

import asyncio
import math

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from vehicle.dynamics import quaternion_from_euler
from vehicle.interface import Arm, AttitudeSetpoint, FlightMode, Result, SetMode, SetpointCommand, Takeoff
from vehicle.sim import Vehicle

from gcs_bridge.mavlink.offboard import SetpointRejected, setpoint_from_attitude_target


def _airborne(alt: float = 20.0) -> Vehicle:
    v = Vehicle()
    v.submit(Arm())
    v.submit(Takeoff(altitude_m=alt))
    v.run_for(16.0)
    return v


def _stream(v: Vehicle, sp: AttitudeSetpoint, seconds: float, *, switch: bool = False, on_step=None) -> None:
    for k in range(round(seconds * 20)):                    # 20 Hz of setpoints
        assert v.submit(SetpointCommand(sp)).accepted
        if switch and k == 5:
            assert v.submit(SetMode(FlightMode.OFFBOARD)).accepted
        for _ in range(50):
            v.step()
        if on_step is not None:
            on_step(k, v.snapshot())


def test_a_30_degree_roll_is_held_within_a_degree():
    v = _airborne()
    hover = v.airframe.hover_thrust_fraction
    sp = AttitudeSetpoint(q_wxyz=quaternion_from_euler(math.radians(30.0), 0.0, 0.3),
                          thrust=hover / math.cos(math.radians(30.0)))
    worst = []

    def check(k, s):
        if k >= 20:                                          # 0.75 s in OFFBOARD to get there
            worst.append(abs(math.degrees(s.roll_rad) - 30.0))
            assert abs(s.pitch_rad) < math.radians(1.0)

    _stream(v, sp, 3.5, switch=True, on_step=check)
    s = v.snapshot()
    assert s.mode is FlightMode.OFFBOARD
    assert max(worst) < 1.0
    assert abs(s.yaw_rad - 0.3) < math.radians(1.0)         # yaw's poles are slower (MQ_YAW_POLE*)
    assert v.snapshot().velocity_ned_mps[1] > 5.0          # rolled right: accelerating east


def test_a_yaw_rate_is_held_and_the_thrust_goes_to_u1():
    v = _airborne()
    hover = v.airframe.hover_thrust_fraction
    sp = AttitudeSetpoint(body_rates_frd_radps=(0.0, 0.0, math.radians(30.0)), thrust=hover)
    rates = []
    _stream(v, sp, 4.0, switch=True, on_step=lambda k, s: rates.append(s.omega_frd_radps[2]) if k >= 20 else None)
    assert all(abs(math.degrees(r) - 30.0) < 1.0 for r in rates)
    s = v.snapshot()
    assert s.thrust_n == pytest.approx(hover * v.airframe.thrust_max_n)
    assert abs(s.roll_rad) < math.radians(1.0) and abs(s.pitch_rad) < math.radians(1.0)


def test_bad_attitude_setpoints_are_refused_with_a_reason():
    v = _airborne(5.0)
    bad = [
        (AttitudeSetpoint(q_wxyz=(math.nan, 0.0, 0.0, 0.0), thrust=0.5), "not a finite number"),
        (AttitudeSetpoint(q_wxyz=(1.0, 0.0, 0.0, 0.0), thrust=1.5), "outside 0..1"),
        (AttitudeSetpoint(q_wxyz=(2.0, 0.0, 0.0, 0.0), thrust=0.5), "norm"),
        (AttitudeSetpoint(q_wxyz=quaternion_from_euler(math.radians(85), 0.0, 0.0), thrust=0.5), "tilt"),
        (AttitudeSetpoint(body_rates_frd_radps=(math.radians(400), 0.0, 0.0), thrust=0.5), "MC_ROLLRATE_MAX"),
        (AttitudeSetpoint(thrust=0.5), "neither an attitude nor a body rate"),
    ]
    for sp, why in bad:
        r = v.submit(SetpointCommand(sp))
        assert r.result is Result.DENIED and why in r.reason, (sp, r)
    assert v.snapshot().counters.setpoints_rejected == len(bad)


def _target(mask: int, q=(1.0, 0.0, 0.0, 0.0), rates=(0.0, 0.0, 0.0), thrust=0.5):
    return mavlink2.MAVLink_set_attitude_target_message(0, 1, 1, mask, q, *rates, thrust)


def test_set_attitude_target_reads_the_mask_as_px4():
    att = setpoint_from_attitude_target(_target(0b111, q=(0.9, 0.1, 0.0, 0.0), thrust=0.4))
    assert att.q_wxyz == pytest.approx((0.9, 0.1, 0.0, 0.0)) and att.thrust == pytest.approx(0.4)
    rates = setpoint_from_attitude_target(_target(mavlink2.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE | 0b011,
                                                  rates=(0.1, 0.2, 0.3)))
    assert rates.q_wxyz is None and rates.body_rates_frd_radps == (None, None, pytest.approx(0.3))
    no_thrust = setpoint_from_attitude_target(_target(mavlink2.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE))
    assert no_thrust.thrust is None
    with pytest.raises(SetpointRejected, match="neither"):
        setpoint_from_attitude_target(_target(mavlink2.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE | 0b111))


# ---- MAVSDK 4.1 over loopback ----------------------------------------------------

SPEED = 2.0


def test_mavsdk_set_attitude_and_set_attitude_rate(mavquad_vehicle):
    pytest.importorskip("mavsdk")
    v = mavquad_vehicle(37, speed=SPEED)
    asyncio.run(asyncio.wait_for(_mavsdk_attitude(v), 180))


async def _mavsdk_attitude(v) -> None:
    from mavsdk import ComponentType
    from mavsdk.asyncio import Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import Attitude, AttitudeRate, OffboardAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    from test_mavsdk import discover, first

    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as m:
        system = await discover(m, v.api_destination)
        action, offboard, telemetry = ActionAsync(system), OffboardAsync(system), TelemetryAsync(system)
        await action.set_takeoff_altitude(20.0)
        await action.arm()
        await action.takeoff()
        await first(telemetry.subscribe_position(), lambda p: p.relative_altitude_m > 19.0, 60.0, "20 m up")
        hover = Vehicle().airframe.hover_thrust_fraction
        attitude = Attitude(30.0, 0.0, 0.0, hover / math.cos(math.radians(30.0)))
        await offboard.set_attitude(attitude)
        await offboard.start()
        await asyncio.sleep(1.5 / SPEED + 0.5)                # wall pace: MAVSDK's own stream runs meanwhile
        euler = await first(telemetry.subscribe_attitude_euler(), lambda e: abs(e.roll_deg - 30.0) < 1.0, 10.0,
                            "a 30 deg roll")
        assert abs(euler.pitch_deg) < 1.0
        rolls = []
        async def sample():
            async for e in telemetry.subscribe_attitude_euler():
                rolls.append(e.roll_deg)
                if len(rolls) >= 20:
                    return
        await asyncio.wait_for(sample(), 10.0)
        assert all(abs(r - 30.0) < 1.0 for r in rolls), rolls
        await offboard.set_attitude_rate(AttitudeRate(0.0, 0.0, 30.0, hover))
        await asyncio.sleep(2.0 / SPEED + 0.5)
        rate = await first(telemetry.subscribe_attitude_angular_velocity_body(),
                           lambda w: abs(math.degrees(w.yaw_rad_s) - 30.0) < 1.0, 10.0, "a 30 deg/s yaw rate")
        assert abs(math.degrees(rate.roll_rad_s)) < 5.0
        await offboard.stop()
        await action.land()


def test_pymavlink_flies_a_30_degree_roll(mavquad_vehicle):
    from test_mavlink_e2e import connect, take_off

    v = mavquad_vehicle(38, speed=2)
    c = connect(v)
    try:
        take_off(c)
        hover = Vehicle().airframe.hover_thrust_fraction
        q = quaternion_from_euler(math.radians(30.0), 0.0, 0.0)
        mask = 0b111                                           # attitude and thrust; body rates ignored
        sent_at = [-10**9]
        rolls: list[float] = []
        rolled_over = [False]                                  # set once the vehicle had 1 s to roll

        def stream(m):
            if c.sim_ms - sent_at[0] >= 50:                    # 20 Hz of simulated time
                sent_at[0] = c.sim_ms
                c.conn.mav.set_attitude_target_send(c.sim_ms, v.sysid, 1, mask, q, 0.0, 0.0, 0.0,
                                                    hover / math.cos(math.radians(30.0)))
            if m.get_type() == "ATTITUDE" and rolled_over[0]:
                rolls.append(math.degrees(m.roll))
            return False

        start = c.sim_ms
        c.until_sim(start + 500, on_message=stream)            # stream first, as PX4 requires
        c.command(mavlink2.MAV_CMD_DO_SET_MODE, mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
        c.until_sim(c.sim_ms + 1000, on_message=stream)        # 1 s to roll over
        rolled_over[0] = True
        c.until_sim(c.sim_ms + 1500, on_message=stream)
        assert len(rolls) > 20 and all(abs(r - 30.0) < 1.0 for r in rolls), rolls[:5]
    finally:
        c.close()
