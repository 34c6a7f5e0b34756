"""`mavquad bench --swarm --mission`: what AUTO.MISSION costs a swarm, per vehicle-step.

Two fleets of N side by side, measured in the same run: one hovering after a
takeoff (no mission), one flying a mission (takeoff, then a square of
waypoints repeated by DO_JUMP, so every vehicle keeps reaching waypoints while
it is measured). The executor decides only when a waypoint's radius or a
timer wakes it, so the difference is the cost of those decisions amortized
over the steps. Medians; figures are printed, never asserted.
"""

from __future__ import annotations

import statistics
import time

from gcs_bridge.mavlink.home_frame import HomeFrame
from gcs_bridge.mavlink.telemetry import TelemetryContext, lat_lon_from_ned
from vehicle.interface import Arm, StartMission, Takeoff
from vehicle.plan import GeoPoint, Plan, PlanItem, PlanKind

SIZES = (1000,)
_WARMUP_S = 8.0          # airborne and on the square before measuring
_SIDE_M = (10.0, 20.0)   # squares of different sizes: the vehicles reach their corners at different steps
_BATCH_S = 1.0           # each timed batch: a second of simulated time (several corners reached per vehicle)


def square_mission(ctx: TelemetryContext, side_m: float) -> Plan:
    """Takeoff to 5 m, four corners of a square, DO_JUMP back to the first corner 1000 times."""
    def at(cmd: int, n: float, e: float, alt: float) -> PlanItem:
        lat, lon = lat_lon_from_ned(ctx, n, e)
        return PlanItem(cmd, (0.0, 0.0, 0.0, float("nan")), GeoPoint(lat, lon, alt))
    corners = [(side_m, 0.0), (side_m, side_m), (0.0, side_m), (0.0, 0.0)]
    items = [at(22, 0.0, 0.0, 5.0)] + [at(16, n, e, 5.0) for n, e in corners]
    items.append(PlanItem(177, (1.0, 1000.0, 0.0, 0.0)))
    return Plan(PlanKind.MISSION, tuple(items))


def _fleet(n: int, mission: bool, ctx: TelemetryContext):
    from vehicle.fleet import Fleet

    fleet = Fleet(n)
    low, high = _SIDE_M
    for k, v in enumerate(fleet.vehicles):
        if mission:
            v.modes.mission.set_local_frame(HomeFrame(ctx))
            v.plans.replace(square_mission(ctx, low + (high - low) * k / n))
            v.submit(StartMission())
        else:
            v.submit(Arm())
            v.submit(Takeoff(altitude_m=5.0))
    fleet.run_for(_WARMUP_S)
    return fleet


def bench_swarm_mission(sizes: tuple[int, ...] = SIZES, repeats: int = 7) -> dict:
    """Per vehicle-step cost of the two fleets, their batches interleaved (one of each
    in turn, so a loaded machine slows both alike); medians of the batches."""
    ctx = TelemetryContext()
    rows = []
    for n in sizes:
        fleets = {"hover": _fleet(n, False, ctx), "mission": _fleet(n, True, ctx)}
        steps = round(_BATCH_S / fleets["hover"].dt_s)
        start = {label: (f.decisions, f.time_s) for label, f in fleets.items()}
        batches: dict[str, list[float]] = {label: [] for label in fleets}
        for _ in range(repeats):
            for label, fleet in fleets.items():
                t0 = time.perf_counter()
                for _ in range(steps):
                    fleet.step()
                batches[label].append((time.perf_counter() - t0) / steps / n * 1e6)
        row: dict[str, float] = {"n": n}
        for label, fleet in fleets.items():
            decisions, t_s = start[label]
            row[f"{label}_vehicle_step_us"] = statistics.median(batches[label])
            row[f"{label}_decisions_per_vehicle_s"] = (fleet.decisions - decisions) / n / (fleet.time_s - t_s)
        row["waypoints_reached_per_vehicle"] = sum(v.modes.mission.progress.reached_count
                                                   for v in fleets["mission"].vehicles) / n
        row["mission_extra_us"] = row["mission_vehicle_step_us"] - row["hover_vehicle_step_us"]
        rows.append(row)
    return {"swarm_mission": rows}


def print_swarm_mission(result: dict) -> None:
    print("AUTO.MISSION in a swarm, per vehicle-step (medians; hovering vs flying a waypoint square):")
    print(f"  {'N':>6}  {'hover us':>9}  {'mission us':>10}  {'extra us':>9}  {'decisions/s hover':>17}"
          f"  {'decisions/s mission':>19}")
    for r in result["swarm_mission"]:
        print(f"  {r['n']:>6}  {r['hover_vehicle_step_us']:>9.3f}  {r['mission_vehicle_step_us']:>10.3f}"
              f"  {r['mission_extra_us']:>9.3f}  {r['hover_decisions_per_vehicle_s']:>17.2f}"
              f"  {r['mission_decisions_per_vehicle_s']:>19.2f}")
        print(f"  items reached per vehicle by the end: {r['waypoints_reached_per_vehicle']:.1f}")
