"""`mavquad bench`: the cost of a physics step and a controller step (and, with
--runtime, of the real-time loop with MAVLink)."""

from __future__ import annotations

import argparse
import json


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="measure the cost of a physics step and a controller step")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.add_argument("--runtime", action="store_true",
                   help="also run the real-time loop with MAVLink: CPU share, pacing drift, setpoint latency")
    p.add_argument("--runtime-seconds", type=float, default=20.0, help="wall seconds for --runtime (default 20)")
    p.add_argument("--swarm", action="store_true",
                   help="the batched core instead: cost per vehicle-step and real-time factor for "
                        "N = 1, 10, 100, 1000, 10000 flying vehicles, beside the single vehicle's")
    p.add_argument("--mission", action="store_true",
                   help="with --swarm: N = 1000 vehicles flying a mission beside N = 1000 hovering (AUTO.MISSION's cost)")
    p.set_defaults(func=run_bench_command)


def run_bench_command(args: argparse.Namespace) -> int:
    if args.swarm:
        return _swarm(args)
    from vehicle.bench import bench_core

    result = bench_core()
    if args.runtime:
        from gcs_bridge.cli.bench_runtime import bench_runtime

        result.update(bench_runtime(args.runtime_seconds))
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"physics step (full plant, motors, RK4 @ {result['physics_rate_hz']:.0f} Hz): {result['physics_step_us']:.1f} us median")
    print(f"controller step (@ {result['control_rate_hz']:.0f} Hz):                  {result['control_step_us']:.1f} us median")
    print(f"full step at default rates (physics + controller amortized): {result['full_step_us']:.1f} us")
    print(f"vehicle step (modes + controller + plant, measured):         {result['vehicle_step_us']:.1f} us")
    print(f"real-time factor (free-running, one vehicle):                {result['realtime_factor']:.1f}x")
    for key, label in (("runtime_cpu_percent", "CPU of one core at 1x with MAVLink (%)"),
                       ("telemetry_messages", "telemetry messages received by the client"),
                       ("setpoints_applied_next_step_percent", "setpoints applied by the next control step (%)"),
                       ("pacing_drift_ms", "pacing drift over the run (ms)"),
                       ("setpoint_latency_control_steps", "setpoint applied after (control steps, max)")):
        if key in result:
            print(f"{label}: {result[key]:.3f}")
    return 0


def _swarm(args: argparse.Namespace) -> int:
    if args.mission:
        from gcs_bridge.cli.bench_mission import bench_swarm_mission, print_swarm_mission

        mission = bench_swarm_mission()
        print(json.dumps(mission)) if args.json else print_swarm_mission(mission)
        return 0
    from vehicle.bench import bench_swarm

    result = bench_swarm()
    if args.json:
        print(json.dumps(result))
        return 0
    single = result["single_vehicle_step_us"]
    print(f"single vehicle step (mavquad run's core):  {single:.2f} us")
    print("swarm of N flying vehicles, per vehicle-step (physics @ 1 kHz, controller, guidance, modes):")
    print(f"  {'N':>6}  {'us/vehicle-step':>15}  {'x cheaper':>9}  {'real-time factor':>16}")
    for row in result["swarm"]:
        print(f"  {row['n']:>6}  {row['vehicle_step_us']:>15.3f}  {single / row['vehicle_step_us']:>9.1f}"
              f"  {row['realtime_factor']:>16.2f}")
    return 0
