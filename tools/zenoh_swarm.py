#!/usr/bin/env python3
"""Fly several simulated vehicles in one process, mirrored on one zenoh session.

    python tools/zenoh_swarm.py --vehicles 3                    # ids 1..3, peer on tcp/127.0.0.1:7447
    python tools/zenoh_swarm.py --vehicles 20 --first-instance 250 --worker w1 --speed max --duration 60
    python tools/zenoh_swarm.py --vehicles 5 --mode client --connect tcp/127.0.0.1:7446   # via `mavquad router`

What a swarm worker does on zenoh, without MAVLink: one ZenohMirror for a list
of vehicles, each with its own keys (``<prefix>/<1 + instance>/...``), status,
alive token and commands, plus the columnar sample of them all on
``<prefix>/swarm/<worker>/state``. The vehicles are solo ``vehicle.sim.Vehicle``
objects stepped together on one simulated clock by ``vehicle.runtime.Runtime``.
Vehicle i's home is ``--spacing`` metres east of vehicle i-1's.

Prints ``zenoh_swarm ready: ...`` once the session is up, stops on SIGINT or
SIGTERM or after ``--duration`` simulated seconds (exit status 0), and prints a
summary line.
"""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from gcs_bridge.mavlink import telemetry  # noqa: E402
from gcs_bridge.zenoh.keys import KeyNameError, VehicleIdentity  # noqa: E402
from gcs_bridge.zenoh.mirror import MirroredVehicle, ZenohMirror  # noqa: E402
from gcs_bridge.zenoh.session import (  # noqa: E402
    PEER_BASE_PORT,
    ROUTER_DEFAULT_ENDPOINT,
    ZenohOptions,
    ZenohOptionsError,
)
from vehicle.runtime import Runtime  # noqa: E402
from vehicle.sim import Vehicle  # noqa: E402

READY_PREFIX = "zenoh_swarm ready:"


class Lockstep:
    """Solo vehicles on one simulated clock: what Runtime needs of "the vehicle".

    Every vehicle takes the same fixed steps, so they all share one ``time_s``.
    """

    def __init__(self, vehicles: list[Vehicle]) -> None:
        first = vehicles[0]
        if any(v.dt_s != first.dt_s or v.steps_per_control != first.steps_per_control for v in vehicles):
            raise ValueError("vehicles: all must have the same physics and control rates")
        self.vehicles = vehicles
        self.dt_s = first.dt_s
        self.steps_per_control = first.steps_per_control

    @property
    def steps(self) -> int:
        return self.vehicles[0].steps

    @property
    def time_s(self) -> float:
        return self.vehicles[0].time_s

    def step(self) -> None:
        for v in self.vehicles:
            v.step()


def _speed(text: str) -> float | None:
    if text.strip().lower() in ("max", "inf", "fast"):
        return None
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"speed must be positive or 'max', got {text!r}")
    return value


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=3, help="how many vehicles (default 3)")
    ap.add_argument("--first-instance", type=int, default=0, metavar="I",
                    help="instance of the first vehicle; vehicle ids are 1 + instance (default 0)")
    ap.add_argument("--worker", default="w0", help="worker name in <prefix>/swarm/<worker>/state (default w0)")
    ap.add_argument("--speed", type=_speed, default=1.0, metavar="K|max", help="simulated seconds per wall second")
    ap.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S simulated seconds")
    ap.add_argument("--spacing", type=float, default=5.0, metavar="M", help="metres east between homes (default 5)")
    ap.add_argument("--mode", choices=("peer", "client"), default="peer", help="zenoh mode (default peer)")
    ap.add_argument("--listen", action="append", default=None, metavar="EP",
                    help=f"endpoint to listen on as a peer (default tcp/127.0.0.1:{PEER_BASE_PORT})")
    ap.add_argument("--connect", action="append", default=None, metavar="EP",
                    help=f"endpoint to connect to (a client's default: {ROUTER_DEFAULT_ENDPOINT})")
    ap.add_argument("--prefix", default="mavquad", help="key prefix (default mavquad)")
    args = ap.parse_args(argv)
    if args.vehicles < 1 or args.first_instance < 0:
        ap.error("--vehicles must be at least 1 and --first-instance at least 0")

    listen = tuple(args.listen or ()) or ((f"tcp/127.0.0.1:{PEER_BASE_PORT}",) if args.mode == "peer" else ())
    connect = tuple(args.connect or ()) or ((ROUTER_DEFAULT_ENDPOINT,) if args.mode == "client" else ())
    try:
        options = ZenohOptions(mode=args.mode, listen=listen, connect=connect, prefix=args.prefix)
        base = telemetry.TelemetryContext()
        members = []
        for k in range(args.vehicles):
            identity = VehicleIdentity.of_instance(args.first_instance + k)
            lat, lon = telemetry.lat_lon_from_ned(base, 0.0, k * args.spacing)
            ctx = telemetry.TelemetryContext(sysid=identity.sysid, home_lat_deg=lat, home_lon_deg=lon)
            members.append(MirroredVehicle(identity, Vehicle(seed=identity.vehicle_id), telemetry.MessageCache(ctx)))
        mirror = ZenohMirror(options, members, worker=args.worker)
    except (ZenohOptionsError, KeyNameError, ValueError) as exc:
        print(f"zenoh_swarm: {exc}", file=sys.stderr)
        return 2

    flock = Lockstep([m.vehicle for m in members])
    runtime = Runtime(flock, [mirror], speed=args.speed, duration_s=args.duration)  # type: ignore[arg-type]
    previous = {sig: signal.signal(sig, lambda *_: runtime.request_stop()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        if not mirror.start():
            return 1
        ids = [m.identity.vehicle_id for m in members]
        print(f"{READY_PREFIX} vehicles={len(ids)} ids={ids[0]}..{ids[-1]} worker={args.worker} "
              f"state={mirror.core.swarm_key}", flush=True)
        stats = runtime.run()
    finally:
        mirror.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print(f"zenoh_swarm: sim {stats.sim_time_s:.2f} s in {stats.wall_time_s:.2f} s wall "
          f"(real-time factor {stats.realtime_factor:.2f}, cpu {stats.cpu_fraction:.0%}); {mirror.counters}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
