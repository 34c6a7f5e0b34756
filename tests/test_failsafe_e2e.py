"""Failsafes end to end: `mavquad run` in a subprocess, a real pymavlink GCS over
loopback UDP. The GCS link loss at --speed 20 (a 1 Hz heartbeat is no loss;
silence is, then RTL after PX4's hold), failure injection behind
SYS_FAILURE_EN (a motor off: the STATUSTEXT, the crash report, EMERGENCY,
disarmed), GPS lost (PX4's fallback, the health bits) and pre-arm refusals.
Simulated time from the telemetry; every loop bounded in count and wall time.
Instances 5-7 belong to this module (PX4's port layout).
"""

from __future__ import annotations

import math
import time

from pymavlink.dialects.v20 import common as mavlink2

from test_mavlink_e2e import connect, take_off
from vehicle.interface import FlightMode
from vehicle.params import ParameterStore

M = mavlink2
INJECT = M.MAV_CMD_INJECT_FAILURE
GPS_BIT = M.MAV_SYS_STATUS_SENSOR_GPS
PREARM_BIT = M.MAV_SYS_STATUS_PREARM_CHECK


def _ours(c, m) -> bool:
    return m.get_srcSystem() == c.sysid


def _heartbeat(c, cond):
    return c.wait_type("HEARTBEAT", lambda m: _ours(c, m) and cond(m))


def _text(c, prefix: str) -> str:
    """The first STATUSTEXT so far (or to come) that starts with prefix."""
    def found():
        return next((t for t in c.texts if t.startswith(prefix)), None)
    if found() is None:
        c.wait(lambda m: found() is not None, what=f"STATUSTEXT {prefix!r}")
    return found()


def test_gcs_link_loss_at_speed_20_returns_after_the_hold_and_a_1hz_heartbeat_is_no_loss(mavquad_vehicle):
    v = mavquad_vehicle(5, speed=20, extra=["--param", "NAV_DLL_ACT=2", "--param", "COM_DL_LOSS_T=5"])
    c = connect(v, "gcs")
    try:
        take_off(c)
        last_beat = [time.monotonic()]

        def beat(m):                                  # QGC: one GCS heartbeat a wall second
            if time.monotonic() - last_beat[0] >= 1.0:
                c.send_heartbeat()
                last_beat[0] = time.monotonic()
            return False

        start_ms = c.sim_ms
        c.until_sim(start_ms + 100_000, on_message=beat)   # 100 s simulated: 20 s between beats, 4x COM_DL_LOSS_T
        assert not any("ground station lost" in t for t in c.texts), c.texts
        assert c.mode() is FlightMode.HOLD
        silent_from = last_beat[0]
        _text(c, "Connection to ground station lost")
        assert time.monotonic() - silent_from >= 5.0       # judged on the wall clock
        _text(c, "Failsafe activated: entering Hold for 5 seconds")
        lost_ms = c.sim_ms
        _heartbeat(c, lambda m: m.system_status == M.MAV_STATE_CRITICAL)
        _heartbeat(c, lambda m: FlightMode.from_custom_mode(m.custom_mode) is FlightMode.RTL)
        assert 4500 <= c.sim_ms - lost_ms <= 6500, (lost_ms, c.sim_ms)   # PX4's COM_FAIL_ACT_T hold
        assert "Failsafe activated: switching to RTL" in c.texts
        c.send_heartbeat()
        _text(c, "Data link regained")
    finally:
        c.close()


def test_injection_is_denied_until_sys_failure_en_then_a_motor_off_is_a_crash(mavquad_vehicle):
    v = mavquad_vehicle(6, speed=10)
    c = connect(v)
    try:
        take_off(c, altitude_m=2.5)
        c.command(INJECT, 101, 1, 1, expect=M.MAV_RESULT_DENIED)
        assert "SYS_FAILURE_EN" in _text(c, "Failure injection disabled")
        c.conn.mav.param_set_send(c.sysid, 1, b"SYS_FAILURE_EN", 1.0, M.MAV_PARAM_TYPE_REAL32)
        c.wait_type("PARAM_VALUE", lambda m: m.param_id == "SYS_FAILURE_EN" and m.param_value == 1.0)
        c.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, 488.0 + 8.0)
        c.wait_type("LOCAL_POSITION_NED", lambda m: -m.z > 7.5)
        c.command(INJECT, 101, 1, 1)                          # motor 1 off
        _text(c, "Motor 1 failed")
        hb = _heartbeat(c, lambda m: m.system_status == M.MAV_STATE_EMERGENCY)
        assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        assert _text(c, "Critical failure detected: lockdown")
        c.wait_type("SYS_STATUS", lambda m: not m.onboard_control_sensors_health & M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)
        c.command(INJECT, 101, 9, 1, expect=M.MAV_RESULT_UNSUPPORTED)   # no such failure type
    finally:
        c.close()


def test_gps_lost_fails_the_prearm_check_and_in_flight_descends(mavquad_vehicle):
    v = mavquad_vehicle(7, speed=10, extra=["--param", "SYS_FAILURE_EN=1"])
    c = connect(v)
    try:
        c.command(INJECT, 4, 1, 0)                            # GPS off, on the ground
        c.wait_type("GPS_RAW_INT", lambda m: m.fix_type == M.GPS_FIX_TYPE_NO_FIX and m.satellites_visible == 0)
        c.wait_type("SYS_STATUS", lambda m: not m.onboard_control_sensors_health & GPS_BIT
                    and not m.onboard_control_sensors_health & PREARM_BIT
                    and m.onboard_control_sensors_present & GPS_BIT)
        c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, expect=M.MAV_RESULT_DENIED)
        assert _text(c, "Preflight Fail: GPS lost")
        assert any(t.startswith("Arming denied") for t in c.texts)
        c.command(INJECT, 4, 0, 0)                            # GPS back
        c.wait_type("SYS_STATUS", lambda m: m.onboard_control_sensors_health & PREARM_BIT)
        take_off(c)
        c.command(INJECT, 4, 1, 0)                            # GPS off in flight: PX4's Descend
        _text(c, "Failsafe activated: Autopilot disengaged, switching to Descend")
        hb = _heartbeat(c, lambda m: FlightMode.from_custom_mode(m.custom_mode) is FlightMode.LAND)
        assert hb.system_status in (M.MAV_STATE_CRITICAL, M.MAV_STATE_ACTIVE)
        c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3,
                  expect=M.MAV_RESULT_TEMPORARILY_REJECTED)           # no HOLD without a position
        c.wait_type("EXTENDED_SYS_STATE", lambda m: m.landed_state == M.MAV_LANDED_STATE_ON_GROUND)
    finally:
        c.close()


def test_mavsdk_failure_plugin_injects_gps_loss_and_sees_the_health_and_the_arming_refusal(mavquad_vehicle):
    """MAVSDK 4.1's Failure plugin (QGC and MAVSDK users' way in): inject, read the
    health it derives from SYS_STATUS, and have the arming refused. Instance 8."""
    import asyncio

    import pytest
    mavsdk = pytest.importorskip("mavsdk")
    from mavsdk.asyncio import Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
    from mavsdk.asyncio.plugins.failure import FailureAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    from mavsdk.plugins.failure.failure import FailureType, FailureUnit
    from test_mavsdk import discover, first

    v = mavquad_vehicle(8, speed=3, extra=["--param", "SYS_FAILURE_EN=1"])

    async def flow() -> None:
        cfg = Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION)
        async with Mavsdk(cfg) as m:
            system = await discover(m, v.api_destination)
            tel, act, fail = TelemetryAsync(system), ActionAsync(system), FailureAsync(system)
            await first(tel.subscribe_health(), lambda h: h.is_armable, 10, "armable")
            await fail.inject(FailureUnit.SENSOR_GPS, FailureType.OFF, 0)
            health = await first(tel.subscribe_health(), lambda h: not h.is_global_position_ok, 10, "GPS not ok")
            assert not health.is_armable
            with pytest.raises(ActionError) as refused:
                await act.arm()
            assert refused.value.result.name == "COMMAND_DENIED", refused.value.result
            await fail.inject(FailureUnit.SENSOR_GPS, FailureType.OK, 0)
            await first(tel.subscribe_health(), lambda h: h.is_armable and h.is_global_position_ok, 10, "healthy")

    asyncio.run(asyncio.wait_for(flow(), 90))


def test_mavproxy_long_inject_failure_is_denied_then_accepted(mavquad_vehicle, tmp_path):
    """MAVProxy's `long INJECT_FAILURE unit type instance` (the README's way in). Instance 9."""
    import pytest
    from test_mavproxy import MAVPROXY, MavproxySession
    if MAVPROXY is None:
        pytest.skip("MAVProxy is not installed")
    v = mavquad_vehicle(9, speed=2)
    mp = MavproxySession(v.gcs_port, v.sysid, tmp_path)
    try:
        mp.expect(f"Detected vehicle {v.sysid}:1", 15)
        mp.expect(f"Received {len(ParameterStore().names())} parameters", 20)   # before `param set`
        mp.send("long INJECT_FAILURE 101 1 1")
        mp.expect("INJECT_FAILURE: DENIED", 10)
        assert any("Failure injection disabled" in line for line in mp.transcript), mp.tail()
        mp.send("param set SYS_FAILURE_EN 1")
        for _ in range(20):                                   # bounded: until the vehicle's value reads 1
            mp.send("param show SYS_FAILURE_EN")
            if float(mp.expect("SYS_FAILURE_EN", 5).split()[-1]) == 1.0:
                break
            time.sleep(0.2)
        mp.send("long INJECT_FAILURE 4 1 0")
        mp.expect("INJECT_FAILURE: ACCEPTED", 10)
        if not any("GPS lost" in line for line in mp.transcript):    # the event may follow the ACK
            mp.expect("GPS lost", 5)
    finally:
        mp.close()
