"""Sticks (MANUAL_CONTROL) with PX4's semantics: POSCTL and ALTCTL fly them, refuse to
start without them, and a lost stick stream takes NAV_RCL_ACT."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from vehicle.interface import Arm, FlightMode, ManualControl, Result, SetMode, Takeoff
from vehicle.params import ParameterStore
from vehicle.sim import Vehicle

CENTRED = ManualControl(0.0, 0.0, 0.5, 0.0)


def _airborne(params: ParameterStore | None = None, alt: float = 5.0) -> Vehicle:
    v = Vehicle(params=params)
    v.submit(Arm())
    v.submit(Takeoff(altitude_m=alt))
    v.run_for(8.0)
    return v


def _sticks(v: Vehicle, sticks: ManualControl, seconds: float, *, switch_to: FlightMode | None = None) -> None:
    for k in range(round(seconds * 20)):                    # 20 Hz, as QGC's joystick sends
        assert v.submit(sticks).accepted
        if switch_to is not None and k == 1:
            assert v.submit(SetMode(switch_to)).accepted
        for _ in range(50):
            v.step()


@pytest.mark.parametrize("mode", [FlightMode.POSCTL, FlightMode.ALTCTL])
def test_stick_modes_are_refused_before_any_stick_input(mode):
    v = _airborne()
    r = v.submit(SetMode(mode))
    assert r.result is Result.TEMPORARILY_REJECTED and "no manual control input" in r.reason
    assert v.snapshot().mode is FlightMode.HOLD


def test_posctl_flies_north_on_the_stick_and_holds_when_released():
    v = _airborne()
    _sticks(v, ManualControl(1.0, 0.0, 0.5, 0.0), 4.0, switch_to=FlightMode.POSCTL)
    s = v.snapshot()
    assert s.mode is FlightMode.POSCTL
    assert s.velocity_ned_mps[0] > 7.0 and abs(s.velocity_ned_mps[1]) < 0.1      # full stick: MPC_VEL_MANUAL
    assert s.altitude_m == pytest.approx(5.0, abs=0.3)                            # centred throttle holds altitude
    _sticks(v, CENTRED, 8.0)
    held = v.snapshot()
    assert math.hypot(*held.velocity_ned_mps[:2]) < 0.5
    _sticks(v, CENTRED, 2.0)
    assert math.dist(v.snapshot().position_ned_m[:2], held.position_ned_m[:2]) < 0.5


def test_throttle_climbs_and_the_yaw_stick_turns():
    v = _airborne()
    _sticks(v, ManualControl(0.0, 0.0, 1.0, 0.5), 3.0, switch_to=FlightMode.POSCTL)
    s = v.snapshot()
    assert s.velocity_ned_mps[2] < -2.0                                          # climbing
    assert s.omega_frd_radps[2] > math.radians(40.0)                              # turning right


def test_altctl_tilts_by_the_stick():
    v = _airborne()
    _sticks(v, ManualControl(0.0, 1.0, 0.5, 0.0), 2.0, switch_to=FlightMode.ALTCTL)
    s = v.snapshot()
    assert s.mode is FlightMode.ALTCTL
    assert math.degrees(s.roll_rad) == pytest.approx(35.0, abs=1.0)               # MPC_MAN_TILT_MAX


@pytest.mark.parametrize("action, mode", [(1, FlightMode.HOLD), (2, FlightMode.RTL), (3, FlightMode.LAND)])
def test_stick_loss_takes_nav_rcl_act(action, mode):
    v = _airborne(ParameterStore({"NAV_RCL_ACT": action}))
    _sticks(v, CENTRED, 1.0, switch_to=FlightMode.POSCTL)
    v.run_for(0.4)
    assert v.snapshot().mode is FlightMode.POSCTL                                 # within COM_RC_LOSS_T
    v.run_for(0.2)
    assert v.snapshot().mode is mode
    texts = [e.text for e in v.drain_events()]
    assert "Manual control lost" in texts and f"Failsafe activated: switching to {mode.name}" in texts


def test_bad_sticks_are_refused_and_counted():
    v = _airborne()
    r = v.submit(ManualControl(0.0, 0.0, 1.5, 0.0))
    assert r.result is Result.DENIED and "throttle" in r.reason
    off = Vehicle(params=ParameterStore({"COM_RC_IN_MODE": 0}))
    assert "COM_RC_IN_MODE" in off.submit(CENTRED).reason


def test_manual_control_over_mavlink_flies_posctl(mavquad_vehicle):
    from test_mavlink_e2e import connect, take_off

    v = mavquad_vehicle(39, speed=2)
    c = connect(v)
    try:
        take_off(c)
        sent_at = [-10**9]
        stick = [(1000, 0, 500, 0)]                            # full forward, throttle centred
        north = [0.0]
        mode = [None]

        def joystick(m):
            if c.sim_ms - sent_at[0] >= 50:
                sent_at[0] = c.sim_ms
                c.conn.mav.manual_control_send(v.sysid, *stick[0], 0)
            if m.get_type() == "LOCAL_POSITION_NED":
                north[0] = m.x
            if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == v.sysid:
                mode[0] = FlightMode.from_custom_mode(m.custom_mode)
            return False

        c.until_sim(c.sim_ms + 300, on_message=joystick)
        c.command(mavlink2.MAV_CMD_DO_SET_MODE, mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 3, 0)   # POSCTL
        c.until_sim(c.sim_ms + 3000, on_message=joystick)
        assert north[0] > 5.0
        stick[0] = (0, 0, 500, 0)
        c.until_sim(c.sim_ms + 6000, on_message=joystick)
        before = north[0]
        c.until_sim(c.sim_ms + 2000, on_message=joystick)
        assert abs(north[0] - before) < 0.5                    # released: it holds
        assert mode[0] is FlightMode.POSCTL                    # (the joystick kept streaming)
    finally:
        c.close()
