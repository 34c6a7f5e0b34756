"""Frames and signs in NED/FRD, pinned by flying: the paper's sign slip in
Eqs. 17-18 would turn every one of these around."""

import math

import pytest

from vehicle.airframe import DEFAULT_AIRFRAME as AF
from vehicle.control import Controller, Gains, Reference
from vehicle.interface import Arm, FlightMode, SetMode, Setpoint, SetpointCommand, Takeoff
from vehicle.params import ParameterStore
from vehicle.plant import FullPlant, esc_inputs
from vehicle.sim import Vehicle


def airborne(yaw_setpoint=None):
    v = Vehicle()
    assert v.submit(Arm()).accepted
    assert v.submit(Takeoff(altitude_m=5.0)).accepted
    v.run_for(8.0)
    if yaw_setpoint is not None:
        fly(v, Setpoint(velocity_mps=(0.0, 0.0, 0.0), yaw_rad=yaw_setpoint), 0.2)
        assert v.submit(SetMode(FlightMode.OFFBOARD)).accepted
        fly(v, Setpoint(velocity_mps=(0.0, 0.0, 0.0), yaw_rad=yaw_setpoint), 8.0)
    return v


def fly(v, sp, seconds, on_step=None):
    """Stream a setpoint at 20 Hz for `seconds` of simulated time."""
    for _ in range(round(seconds / 0.05)):
        v.submit(SetpointCommand(sp))
        for _ in range(50):
            v.step()
            if on_step:
                on_step(v)
        if v.modes.mode is not FlightMode.OFFBOARD:
            assert v.submit(SetMode(FlightMode.OFFBOARD)).accepted


def first_significant(values, threshold=0.005):
    return next(x for x in values if abs(x) > threshold)


def test_north_velocity_step_pitches_nose_down_first_and_converges():
    v = airborne()
    pitch = []
    fly(v, Setpoint(velocity_mps=(2.0, 0.0, 0.0)), 8.0, lambda v: pitch.append(v.snapshot().pitch_rad))
    assert first_significant(pitch) < 0.0
    s = v.snapshot()
    assert s.velocity_ned_mps[0] == pytest.approx(2.0, abs=0.1)
    assert abs(s.velocity_ned_mps[1]) < 0.05


def test_east_velocity_step_rolls_right_first():
    v = airborne()
    roll = []
    fly(v, Setpoint(velocity_mps=(0.0, 2.0, 0.0)), 8.0, lambda v: roll.append(v.snapshot().roll_rad))
    assert first_significant(roll) > 0.0
    assert v.snapshot().velocity_ned_mps[1] == pytest.approx(2.0, abs=0.1)


def test_yaw_reference_plus_90_turns_the_nose_east():
    v = airborne(yaw_setpoint=math.pi / 2)
    s = v.snapshot()
    qw, qx, qy, qz = s.q_wxyz
    nose_n = 1 - 2 * (qy * qy + qz * qz)           # body x axis in NED: first column of R
    nose_e = 2 * (qx * qy + qw * qz)
    assert s.yaw_rad == pytest.approx(math.pi / 2, abs=0.02)
    assert nose_e > 0.99 and abs(nose_n) < 0.05


def test_turning_to_plus_90_is_clockwise_seen_from_above():
    v = airborne()
    rates = []
    fly(v, Setpoint(velocity_mps=(0.0, 0.0, 0.0), yaw_rad=math.pi / 2), 1.0,
        lambda v: rates.append(v.snapshot().omega_frd_radps[2]))
    assert first_significant(rates) > 0.0             # r > 0: clockwise from above (z down)


def test_with_yaw_at_90_a_north_command_still_moves_north():
    v = airborne(yaw_setpoint=math.pi / 2)
    x0, y0 = v.snapshot().position_ned_m[:2]
    fly(v, Setpoint(velocity_mps=(1.0, 0.0, 0.0), yaw_rad=math.pi / 2), 6.0)
    x1, y1 = v.snapshot().position_ned_m[:2]
    assert x1 - x0 > 4.0
    assert abs(y1 - y0) < 0.3


def test_absurd_velocity_demand_keeps_tilt_and_motors_in_range():
    """The controller alone (the modes would reject it): 100 m/s north."""
    plant = FullPlant.from_euler(AF, dt_s=1e-3, position_ned=(0.0, 0.0, -50.0), ground=False)
    ctrl = Controller(AF)
    pv = ParameterStore().values()
    gains = Gains.from_params(pv)
    ref = Reference(z_ref=-50.0, vel_n=100.0, vel_e=-100.0, yaw_ref=1.0)
    w_max = AF.rotor_speed_max_radps
    for k in range(10_000):
        if k % 4 == 0:
            out = ctrl.step(plant.estimate(), ref, gains)
            inputs = esc_inputs(AF, out.rotor_speed_cmd_radps)
            assert abs(out.roll_d) <= pv.tilt_max_rad + 1e-12
            assert abs(out.pitch_d) <= pv.tilt_max_rad + 1e-12
        plant.step(inputs)
        est = plant.estimate()
        assert all(math.isfinite(x) for x in plant.state)
        assert math.acos(min(1.0, math.cos(est.roll) * math.cos(est.pitch))) <= pv.tilt_max_rad + 0.01
        assert all(0.0 <= w <= w_max * (1 + 1e-9) for w in plant.rotor_speeds_radps)
        assert all(0.0 <= u <= AF.voltage_max_v for u in plant.voltages)
