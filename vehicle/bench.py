"""Benchmarks: what one physics step and one controller step cost, and the
real-time factor. Figures are printed, never asserted (a noisy 2-core machine
would make a timed assertion flaky)."""

from __future__ import annotations

import statistics
import time

from vehicle.control import Controller, Gains, Reference
from vehicle.interface import Arm, Takeoff
from vehicle.params import ParameterStore
from vehicle.sim import Vehicle


def _median_us(fn, n: int, repeats: int) -> float:
    """Median over `repeats` batches of the mean cost of one call, in µs."""
    per_call = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        per_call.append((time.perf_counter() - t0) / n * 1e6)
    return statistics.median(per_call)


def bench_core(n: int = 2000, repeats: int = 15) -> dict[str, float]:
    """Costs on the full plant with motors, hovering under closed-loop control."""
    v = _flying_vehicle()                 # airborne, steady: a representative state
    plant = v.plant
    physics_us = _median_us(lambda: plant.step(plant.inputs), n, repeats)
    ctrl = Controller(v.airframe)
    gains = Gains.from_params(ParameterStore().values())
    est = plant.estimate()
    ref = Reference(z_ref=est.z - 0.5, vel_n=1.0, vel_e=-0.5, yaw_ref=0.3)
    control_us = _median_us(lambda: ctrl.step(plant.estimate(), ref, gains), n, repeats)
    vehicle_step_us = _median_us(v.step, n, repeats)   # the real thing: modes + controller + plant
    full_us = physics_us + control_us / v.steps_per_control
    return {
        "physics_step_us": physics_us,
        "control_step_us": control_us,
        "full_step_us": full_us,
        "vehicle_step_us": vehicle_step_us,
        "physics_rate_hz": 1.0 / v.dt_s,
        "control_rate_hz": 1.0 / v.control_dt_s,
        "realtime_factor": v.dt_s * 1e6 / vehicle_step_us,
    }


SWARM_SIZES = (1, 10, 100, 1000, 10_000)


def bench_swarm(sizes: tuple[int, ...] = SWARM_SIZES, repeats: int = 5) -> dict:
    """Cost per vehicle-step of a fleet of n flying vehicles (physics at its rate,
    controller, guidance and mode decisions amortized), the same quantity as the
    solo vehicle_step_us, measured in the same run; and each batch's real-time factor."""
    from vehicle.fleet import Fleet

    single = _median_us(_flying_vehicle().step, 2000, 15)
    rows = []
    for n in sizes:
        fleet = Fleet(n)
        for v in fleet.vehicles:
            v.submit(Arm())
            v.submit(Takeoff(altitude_m=5.0))
        fleet.run_for(1.0)                      # climbing: the controller and the guidance at work
        k = fleet.steps_per_control
        steps = max(8 * k, min(2000, 200_000 // n) // k * k)    # whole control periods
        step_us = _median_us(fleet.step, steps, repeats)
        rows.append({"n": n, "vehicle_step_us": step_us / n, "realtime_factor": fleet.dt_s * 1e6 / step_us})
    return {"single_vehicle_step_us": single, "swarm": rows}


def _flying_vehicle() -> Vehicle:
    v = Vehicle()
    v.submit(Arm())
    v.submit(Takeoff(altitude_m=5.0))
    v.run_for(8.0)
    return v
