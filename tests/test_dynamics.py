"""Physics sanity of the full plant: conservation, trim, unit quaternion, ground,
and one source of equations for one vehicle and for a swarm."""

import math
import random

import numpy as np
import pytest

from vehicle.airframe import DEFAULT_AIRFRAME as AF
from vehicle.dynamics import (
    ARRAY, PlantIndex, PlantInputs, PlantParams, PlantState, ground_contact, hover_state, normalize_quaternion,
    plant_derivative, quaternion_from_euler, rk4_step,
)
from vehicle.sim import Vehicle

H = 1e-3


def _rot_energy_momentum(s, P):
    qw, qx, qy, qz = s[6:10]
    p, q, r = s[10:13]
    e = 0.5 * (P.jx * p * p + P.jy * q * q + P.jz * r * r)
    lb = (P.jx * p, P.jy * q, P.jz * r)
    R = [[1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)],
         [2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)],
         [2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)]]
    lw = [sum(R[i][j] * lb[j] for j in range(3)) for i in range(3)]
    return e, lw


def test_torque_free_tumbling_conserves_energy_and_angular_momentum():
    P = PlantParams.from_airframe(AF, body_drag=False)
    q = quaternion_from_euler(0.3, -0.2, 1.0)
    s = list(PlantState(0, 0, -100, 0, 0, 0, *q, 1.5, -2.0, 0.7, 0, 0, 0, 0))
    u = PlantInputs(0, 0, 0, 0, 0, 0, 0)
    e0, l0 = _rot_energy_momentum(s, P)
    for _ in range(10_000):                      # 10 s at 1 kHz
        s = normalize_quaternion(rk4_step(plant_derivative, s, u, P, H))
    e1, l1 = _rot_energy_momentum(s, P)
    assert abs(e1 - e0) / e0 < 1e-8
    assert math.dist(l1, l0) / math.hypot(*l0) < 1e-8


def test_hover_at_trim_rotor_speed_stays_put():
    P = PlantParams.from_airframe(AF)
    s = list(hover_state(AF, z_d_m=-10.0))
    v = AF.motor_voltage_for_speed(AF.hover_speed_radps)
    u = PlantInputs(v, v, v, v, 0, 0, 0)
    for _ in range(10_000):
        s = normalize_quaternion(rk4_step(plant_derivative, s, u, P, H))
    assert math.dist(s[0:3], (0.0, 0.0, -10.0)) < 1e-3


def test_quaternion_norm_stays_one_while_flying():
    v = Vehicle()
    from vehicle.interface import Arm, Takeoff
    v.submit(Arm())
    v.submit(Takeoff(altitude_m=3.0))
    worst = 0.0
    for _ in range(5000):
        v.step()
        qw, qx, qy, qz = v.plant.state[PlantIndex.QUATERNION]
        worst = max(worst, abs(math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz) - 1.0))
    assert worst < 1e-12


def test_disarmed_vehicle_rests_on_the_ground_for_a_minute():
    v = Vehicle()
    zs = []
    for _ in range(60):
        v.run_for(1.0)
        zs.append(v.plant.state[PlantIndex.Z])
    assert zs == [0.0] * 60
    assert v.snapshot().velocity_ned_mps == (0.0, 0.0, 0.0)


def test_falling_vehicle_stops_at_the_ground():
    P = PlantParams.from_airframe(AF)
    s = list(PlantState(0, 0, -2.0, 0, 0, 3.0, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))
    u = PlantInputs(0, 0, 0, 0, 0, 0, 0)
    for _ in range(3000):
        s = ground_contact(normalize_quaternion(rk4_step(plant_derivative, s, u, P, H)))
        assert s[2] <= 0.0
    assert s[2] == 0.0 and s[5] == 0.0


def test_one_source_of_equations_for_one_vehicle_and_a_swarm():
    """The same functions over numpy arrays (structure of arrays) give the very same numbers."""
    P = PlantParams.from_airframe(AF)
    rng = random.Random(7)
    n = 16
    states = []
    inputs = []
    for _ in range(n):
        q = quaternion_from_euler(rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-3, 3))
        states.append([rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-5, 0.01),
                       *(rng.uniform(-2, 2) for _ in range(3)), *q,
                       *(rng.uniform(-1, 1) for _ in range(3)), *(rng.uniform(300, 700) for _ in range(4))])
        inputs.append([rng.uniform(0, 11) for _ in range(4)] + [rng.uniform(-3, 3) for _ in range(3)])
    batch_s = [np.array(col) for col in zip(*states)]
    batch_u = PlantInputs(*(np.array(col) for col in zip(*inputs)))
    for _ in range(200):
        batch_s = ground_contact(normalize_quaternion(rk4_step(plant_derivative, batch_s, batch_u, P, H), ARRAY), ARRAY)
        states = [ground_contact(normalize_quaternion(rk4_step(plant_derivative, s, PlantInputs(*u), P, H)))
                  for s, u in zip(states, inputs)]
    scalar = np.array(states).T
    assert np.array_equal(np.array(batch_s), scalar)     # bit for bit


def test_body_drag_opposes_motion_and_wind_pushes_downwind():
    P = PlantParams.from_airframe(AF)
    s = list(hover_state(AF, z_d_m=-10.0))
    s[3] = 5.0                                           # flying north at 5 m/s
    v = AF.motor_voltage_for_speed(AF.hover_speed_radps)
    d = plant_derivative(s, PlantInputs(v, v, v, v, 0, 0, 0), P)
    assert d[3] < 0.0                                    # drag decelerates
    s[3] = 0.0
    d = plant_derivative(s, PlantInputs(v, v, v, v, 0.0, 4.0, 0.0), P)
    assert d[4] > 0.0                                    # east wind pushes east


def test_motor_failure_spins_the_rotor_down_without_nan():
    from vehicle.interface import Arm, Takeoff
    v = Vehicle()
    v.submit(Arm())
    v.submit(Takeoff(altitude_m=20.0))
    v.run_for(10.0)
    v.fail_motor(1)
    v.run_for(1.0)
    snap = v.snapshot()
    assert snap.rotor_speed_radps[0] < 5.0
    assert all(math.isfinite(x) for x in v.plant.state)
    assert any("Motor 1 failed" in e.text for e in v.drain_events())
    with pytest.raises(ValueError):
        v.fail_motor(5)
