"""A swarm runs the solo vehicle's laws over arrays: vehicle k of a fleet follows the
trajectory of a solo vehicle given the same commands at the same instants."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from vehicle.airframe import DEFAULT_AIRFRAME
from vehicle.fleet import Fleet
from vehicle.interface import (
    Arm, FlightMode, Land, Result, SetMode, Setpoint, SetpointCommand, SetpointFrame, Takeoff,
)
from vehicle.sim import Vehicle

TOLERANCE_M = 1e-9


def _script(step: int):
    """Commands by physics step (1 kHz): take off, fly offboard velocity then
    position setpoints with yaw, then land. One list, given to both vehicles."""
    if step == 100:
        return [Arm()]
    if step == 200:
        return [Takeoff(altitude_m=6.0)]
    if 8_000 <= step < 40_000 and step % 50 == 0:          # a 20 Hz setpoint stream
        if step < 24_000:
            sp = Setpoint(SetpointFrame.LOCAL_NED, velocity_mps=(2.0, -1.0, -0.3), yaw_rad=0.8)
        else:
            sp = Setpoint(SetpointFrame.LOCAL_NED, position_m=(5.0, 12.0, -4.0), yaw_rate_radps=0.2)
        cmds = [SetpointCommand(sp)]
        if step == 8_100:
            cmds.append(SetMode(FlightMode.OFFBOARD))
        return cmds
    if step == 40_000:
        return [Land()]
    return []


def _fly_side_by_side(fleet: Fleet, k: int, solo: Vehicle, seconds: float) -> float:
    worst = 0.0
    for step in range(round(seconds / solo.dt_s)):
        for cmd in _script(step):
            assert fleet.vehicle(k).submit(cmd) == solo.submit(cmd)
        fleet.step()
        solo.step()
        if step % 100 == 0:
            a, b = fleet.vehicle(k).state()[:3], solo.plant.state[:3]
            worst = max(worst, max(abs(x - y) for x, y in zip(a, b)))
        if step % 5000 == 2500:
            _assert_same_snapshot(fleet.vehicle(k).snapshot(), solo.snapshot())
    return worst


def _numbers(value):
    if isinstance(value, (int, float)):
        return [float(value)]
    if isinstance(value, tuple):
        return [x for v in value for x in _numbers(v)]
    return []


def _assert_same_snapshot(a, b):
    """Every field the bridges serialize: the same, numbers within the tolerance."""
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if dataclasses.is_dataclass(x):
            _assert_same_snapshot(x, y)
        elif _numbers(x):
            assert _numbers(x) == pytest.approx(_numbers(y), abs=1e-9), f.name
        else:
            assert x == y, f.name


def test_vehicle_k_of_a_swarm_follows_its_solo_twin_for_60_s(capsys):
    fleet = Fleet(3, seeds=[0, 1, 2])
    solo = Vehicle(seed=1)
    worst = _fly_side_by_side(fleet, 1, solo, 60.0)
    with capsys.disabled():
        print(f"\n  swarm vs solo over 60 s: worst position difference {worst:.2e} m")
    assert worst <= TOLERANCE_M
    a, b = fleet.vehicle(1).snapshot(), solo.snapshot()
    assert a.mode is b.mode and a.armed == b.armed and a.landed_state is b.landed_state
    assert math.hypot(b.position_ned_m[0], b.position_ned_m[1]) > 10.0      # it did fly somewhere
    assert not b.armed                                                      # landed and auto-disarmed
    for other in (0, 2):                                                    # the others never moved
        s = fleet.vehicle(other).snapshot()
        assert s.position_ned_m == (0.0, 0.0, 0.0) and not s.armed


def test_airframes_may_differ_per_vehicle():
    heavy = dataclasses.replace(DEFAULT_AIRFRAME, mass_kg=0.8)
    fleet = Fleet(2, [DEFAULT_AIRFRAME, heavy])
    solos = [Vehicle(DEFAULT_AIRFRAME, seed=0), Vehicle(heavy, seed=1)]
    for k, solo in enumerate(solos):
        for v in (fleet.vehicle(k), solo):
            assert v.submit(Arm()).result is Result.ACCEPTED
            assert v.submit(Takeoff(altitude_m=3.0)).result is Result.ACCEPTED
    worst = 0.0
    for step in range(4000):
        fleet.step()
        for k, solo in enumerate(solos):
            solo.step()
            if step % 250 == 0:
                worst = max(worst, max(abs(x - y) for x, y in zip(fleet.vehicle(k).state()[:3], solo.plant.state[:3])))
    assert worst <= TOLERANCE_M
    # the heavier one needs more thrust to hover: the constants really are per vehicle
    assert fleet.vehicle(1).snapshot().thrust_n > fleet.vehicle(0).snapshot().thrust_n * 1.2


def test_modes_decide_only_when_something_changed():
    fleet = Fleet(4)
    fleet.run_for(1.0)
    assert fleet.decisions == 4                    # the first control step only: idle vehicles sleep
    fleet.vehicle(2).submit(Arm())
    fleet.run_for(0.02)
    assert fleet.decisions == 5                    # the command woke vehicle 2 alone
    assert fleet.vehicle(2).snapshot().armed and not fleet.vehicle(1).snapshot().armed
    # an armed vehicle idles its rotors; the others get no voltage at all
    assert all(v[2] > 0.0 for v in fleet.voltages) and all(v[1] == 0.0 for v in fleet.voltages)
    fleet.vehicle(2).submit(Takeoff(altitude_m=3.0))
    fleet.run_for(10.0)
    # takeoff detected, takeoff reached: a few decisions in 10 s, not 2500 (one per control step)
    assert 5 < fleet.decisions < 20
    assert fleet.vehicle(2).snapshot().altitude_m == pytest.approx(3.0, abs=0.1)
    fleet.vehicle(1).params.set("MPC_XY_CRUISE", 4.0)     # a parameter change is a reason to decide
    before = fleet.decisions
    fleet.run_for(0.004)
    assert fleet.decisions == before + 1


def test_a_failed_motor_is_an_input_of_that_vehicle_only():
    fleet = Fleet(2)
    for k in range(2):
        fleet.vehicle(k).submit(Arm())
        fleet.vehicle(k).submit(Takeoff(altitude_m=3.0))
    fleet.run_for(4.0)
    fleet.vehicle(0).fail_motor(3)
    fleet.run_for(0.05)
    assert fleet.voltages[2][0] == 0.0 and fleet.voltages[2][1] > 0.0
    events, _ = fleet.vehicle(0).events_since(0)
    assert any("Motor 3 failed" in e.text for e in events)
    assert not any("Motor" in e.text for e in fleet.vehicle(1).events_since(0)[0])


def test_fleet_arguments_are_checked():
    with pytest.raises(ValueError, match="at least one vehicle"):
        Fleet(0)
    with pytest.raises(ValueError, match="seeds has 1 entries for n=2"):
        Fleet(2, seeds=[3])
    with pytest.raises(ValueError, match="motor index"):
        Fleet(1).vehicle(0).fail_motor(5)


def test_the_state_is_one_array_per_variable():
    fleet = Fleet(5)
    assert len(fleet.state) == 17 and all(isinstance(a, np.ndarray) and a.shape == (5,) for a in fleet.state)


def test_the_swarm_benchmark_reports_every_size_beside_the_single_vehicle():
    from vehicle.bench import bench_swarm

    result = bench_swarm(sizes=(1, 3), repeats=1)
    assert [row["n"] for row in result["swarm"]] == [1, 3]
    assert result["single_vehicle_step_us"] > 0.0
    assert all(row["vehicle_step_us"] > 0.0 and row["realtime_factor"] > 0.0 for row in result["swarm"])


class _FleetScript:
    """A runtime Port that submits commands to fleet vehicles at given simulated times."""

    def __init__(self, fleet: Fleet, script):
        self.fleet = fleet
        self.script = sorted(script, key=lambda x: x[0])
        self.i = 0

    def deadline(self):
        return self.script[self.i][0] if self.i < len(self.script) else None

    def on_timer(self, sim):
        while self.i < len(self.script) and self.script[self.i][0] <= sim.time_s + 1e-12:
            _, k, cmd = self.script[self.i]
            assert self.fleet.vehicle(k).submit(cmd).accepted
            self.i += 1

    def poll(self, sim, timeout_s):
        return False

    def close(self):
        pass


def _fleet_run(speed):
    import hashlib

    from vehicle.runtime import Runtime
    from vehicle.sim import Wind

    winds = [Wind(mean_ned_mps=(0.5, -0.3, 0.0), gust_std_mps=0.8, seed=40 + k) for k in range(4)]
    fleet = Fleet(4, winds=winds)
    script = [(0.1, 1, Arm()), (0.12, 3, Arm()), (0.2, 1, Takeoff(altitude_m=2.0)), (0.25, 3, Takeoff(altitude_m=3.0))]
    script += [(1.0 + 0.05 * i, 1, SetpointCommand(Setpoint(velocity_mps=(1.0, 0.5, 0.0), yaw_rate_radps=0.3)))
               for i in range(20)]
    script.append((1.3, 1, SetMode(FlightMode.OFFBOARD)))
    stats = Runtime(fleet, [_FleetScript(fleet, script)], speed=speed, duration_s=2.0).run()
    assert stats.sim_time_s == pytest.approx(2.0)
    digest = hashlib.sha256(np.array(fleet.state).tobytes()).hexdigest()
    return digest, fleet


def test_a_swarm_is_bit_identical_at_1x_10x_and_free_running():
    runs = {speed: _fleet_run(speed) for speed in (1.0, 10.0, None)}
    assert len({digest for digest, _ in runs.values()}) == 1
    fleet = runs[None][1]
    assert fleet.vehicle(1).snapshot().mode is FlightMode.OFFBOARD
    assert fleet.vehicle(3).snapshot().altitude_m > 1.0 and not fleet.vehicle(0).snapshot().armed


def test_the_compiled_plant_step_gives_the_numpy_step_bit_for_bit():
    pytest.importorskip("numba")
    heavy = dataclasses.replace(DEFAULT_AIRFRAME, mass_kg=0.7)
    fleets = [Fleet(3, [DEFAULT_AIRFRAME, heavy, DEFAULT_AIRFRAME], compiled=c) for c in (True, False)]
    for fleet in fleets:
        for k in (0, 1):
            fleet.vehicle(k).submit(Arm())
            fleet.vehicle(k).submit(Takeoff(altitude_m=2.0 + k))
        fleet.run_for(3.0)
    a, b = (np.array(f.state) for f in fleets)
    assert np.array_equal(a, b)
    assert fleets[0].vehicle(1).snapshot().altitude_m > 1.5


def test_the_compiled_solo_plant_step_gives_the_python_step_bit_for_bit():
    pytest.importorskip("numba")
    from vehicle.plant import FullPlant

    vehicles = [Vehicle(), Vehicle()]
    vehicles[1].plant = FullPlant(DEFAULT_AIRFRAME, vehicles[1].plant.state, dt_s=vehicles[1].dt_s, compiled=False)
    assert vehicles[0].plant._kernel is not None and vehicles[1].plant._kernel is None
    for v in vehicles:
        v.submit(Arm())
        v.submit(Takeoff(altitude_m=3.0))
        v.run_for(4.0)
    assert vehicles[0].plant.state == vehicles[1].plant.state
    assert vehicles[0].snapshot().altitude_m > 2.5


def test_the_generated_kernel_spells_out_every_state_and_parameter_field():
    from vehicle.dynamics import PlantParams, PlantState
    from vehicle.plant_kernel import generate

    source = generate()
    n = len(PlantState._fields)
    assert f"S[{n - 1}, i]" in source and f"S[{n}, i]" not in source
    for j, name in enumerate(PlantParams._fields):     # every parameter by its index; the flag by name
        assert (f"PM[{j}, i]" in source) == (name != "body_drag")
    compile(source, "<kernel>", "exec")
