"""`mavquad swarm`: N whole vehicles on W workers, on this machine or on a Ray cluster.

Each worker is a process (started with ``spawn``) or a Ray actor that steps a
batch of vehicles over arrays (:mod:`gcs_bridge.swarm.worker`). Every vehicle
is a whole PX4-flavoured vehicle, exactly as `mavquad run`: its own sysid, both
links on the swarm layout's ports (:mod:`gcs_bridge.mavlink.layout`), every
MAVLink service, and its zenoh keys.

Prints a progress line while a large swarm binds, one line starting with
``mavquad ready:`` once every vehicle is bound (after the manifest, if asked
for, is written), and one summary line at exit. A worker that fails or dies
stops the whole swarm with a message naming it (exit status 1); nothing waits
without a bound.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path

from gcs_bridge.cli.run import READY_PREFIX, _home, _param, _positive, _speed

START_TIMEOUT_S = 60.0          # + START_TIMEOUT_PER_VEHICLE_S each: workers must bind by then
START_TIMEOUT_PER_VEHICLE_S = 0.05
STOP_GRACE_S = 15.0
PROGRESS_EVERY_S = 1.0


def add_parser(sub: argparse._SubParsersAction) -> None:
    from gcs_bridge.mavlink.telemetry import DEFAULT_HOME
    from gcs_bridge.zenoh.session import add_zenoh_arguments

    p = sub.add_parser("swarm", help="fly N vehicles on W worker processes (or Ray actors); one GCS sees them all",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--count", type=int, required=True, metavar="N", help="number of vehicles")
    p.add_argument("--workers", type=int, default=None, metavar="W",
                   help="worker processes (or Ray actors), each stepping a batch "
                        "(default: one per core, at most one per 100 vehicles)")
    p.add_argument("--speed", type=_speed, default=1.0, metavar="K|max",
                   help="simulated seconds per wall second, or 'max' (default 1)")
    p.add_argument("--duration", type=_positive, default=None, metavar="S", help="stop after S simulated seconds")
    p.add_argument("--rate-cap", type=_positive, default=None, metavar="HZ",
                   help="no stream of any vehicle, on either link, faster than HZ")
    p.add_argument("--manifest", type=Path, default=None, metavar="FILE",
                   help="write every vehicle's ports and keys as JSON before the ready line")
    p.add_argument("--instance-base", type=int, default=0, metavar="B", help="first instance number (default 0)")
    p.add_argument("--seed", type=int, default=0, help="random seed; vehicle i uses seed + i")
    p.add_argument("--bind", default=None, metavar="ADDR",
                   help="address to bind every link to (default 127.0.0.1; under --ray, each node's own address)")
    p.add_argument("--gcs-host", default="127.0.0.1", metavar="HOST",
                   help="the ground station's machine: both links send there (default 127.0.0.1)")
    p.add_argument("--home", type=_home, default=DEFAULT_HOME, metavar="LAT,LON,ALT", help="home of every vehicle")
    p.add_argument("--param", type=_param, action="append", default=[], metavar="NAME=VALUE",
                   help="set a parameter of every vehicle at start (repeatable)")
    p.add_argument("--airframe", default=None, metavar="FILE", help="airframe TOML file for every vehicle")
    p.add_argument("--params-dir", default=None, metavar="DIR",
                   help="vehicle i keeps its parameters in DIR/vehicle-<1+i>.params (QGroundControl's format; "
                        "created from the defaults if missing, saved after every accepted PARAM_SET)")
    p.add_argument("--signing-key", default=None, metavar="FILE",
                   help="MAVLink 2 signing for every vehicle with the one key in FILE (64 hexadecimal characters); "
                        "each vehicle keeps its own streams and timestamp, SETUP_SIGNING cannot change the swarm's "
                        "key, zenoh commands are refused")
    p.add_argument("--ray", default=None, metavar="local|ADDRESS",
                   help="place the workers as Ray actors: 'local' starts a Ray on 127.0.0.1, or a cluster address")
    add_zenoh_arguments(p)
    p.set_defaults(func=swarm_command)


def _fail(text: str) -> int:
    print(f"mavquad swarm: {text}", file=sys.stderr, flush=True)
    return 2


VEHICLES_PER_WORKER_MIN = 100   # below this a worker's fixed cost per step outweighs a second core


def default_workers(count: int) -> int:
    """One worker per core, but no more than one per VEHICLES_PER_WORKER_MIN vehicles:
    every worker pays a fixed cost per physics step (numpy's per-call overhead,
    about 0.4 ms here), which a small batch does not amortize."""
    return max(1, min(os.cpu_count() or 1, -(-count // VEHICLES_PER_WORKER_MIN)))


def plan_workers(instances: list[int], workers: int) -> list[list[int]]:
    """Contiguous, nearly equal batches (consecutive instances share a worker)."""
    size, extra = divmod(len(instances), workers)
    out, start = [], 0
    for w in range(workers):
        n = size + (1 if w < extra else 0)
        out.append(instances[start:start + n])
        start += n
    return out


def _zenoh_spec(args: argparse.Namespace, first_instance: int) -> dict | None:
    from gcs_bridge.zenoh.session import options_from_args

    options = options_from_args(args, instance=first_instance)
    if options is None:
        return None
    return {"mode": options.mode, "listen": list(options.listen), "connect": list(options.connect),
            "prefix": options.prefix}


def _check_params_dir(directory: str, instances: list[int]) -> None:
    """Refuse a malformed vehicle file before any worker binds a port (the workers
    create the missing ones)."""
    from gcs_bridge.mavlink.layout import addressing
    from vehicle.params_file import read_params_file, vehicle_params_path

    for instance in instances:
        path = vehicle_params_path(directory, addressing(instance).vehicle_id)
        if path.exists():
            read_params_file(path)


def _check_signing_key(path: str) -> None:
    """Refuse a missing or malformed swarm key before any worker binds a port
    (SigningKeyError, a ValueError, names the file, never the key)."""
    from gcs_bridge.mavlink.signing_store import KeyStore, SigningKeyError

    key, _ = KeyStore(Path(path), read_only=True).load()
    if key is None:
        raise SigningKeyError(f"{path}: no key (a swarm's key file must exist and hold a non-zero key)")


def swarm_command(args: argparse.Namespace) -> int:
    from gcs_bridge.mavlink.layout import MAX_INSTANCES, LayoutError, check_layout
    from gcs_bridge.swarm.placement import DIED, DONE, FAILED, KILLED, PlacementError, place_workers
    from gcs_bridge.swarm.worker import swarm_worker, worker_spec
    from gcs_bridge.mavlink.signing_store import SigningKeyError
    from gcs_bridge.zenoh.session import ZenohOptionsError
    from vehicle.airframe import AirframeError, load_airframe
    from vehicle.params import ParameterError, ParameterStore

    if args.count < 1:
        return _fail(f"--count must be at least 1, got {args.count}")
    if not 0 <= args.instance_base or args.instance_base + args.count > MAX_INSTANCES:
        return _fail(f"instances {args.instance_base}..{args.instance_base + args.count - 1} do not fit the layout "
                     f"(0..{MAX_INSTANCES - 1} per host)")
    workers = args.workers if args.workers is not None else default_workers(args.count)
    if workers < 1:
        return _fail(f"--workers must be at least 1, got {workers}")
    workers = min(workers, args.count)
    instances = list(range(args.instance_base, args.instance_base + args.count))
    try:
        check_layout(instances[-1] + 1)   # everything up to the last: collisions with lower instances too
    except LayoutError as exc:
        return _fail(str(exc))
    try:   # refuse what every worker would refuse, before any starts
        ParameterStore(dict(args.param))
        if args.airframe is not None:
            load_airframe(args.airframe)
        if args.params_dir is not None:
            _check_params_dir(args.params_dir, instances)
        if args.signing_key is not None:
            _check_signing_key(args.signing_key)
    except ParameterError as exc:
        return _fail(f"--param {exc}")
    except AirframeError as exc:
        return _fail(str(exc))
    except SigningKeyError as exc:
        return _fail(f"--signing-key {exc}")
    except ValueError as exc:      # a params file: its name and line
        return _fail(f"--params-dir {exc}")
    batches = plan_workers(instances, workers)
    try:
        specs = [worker_spec(worker=w, instances=batch, speed=args.speed, duration_s=args.duration,
                             rate_cap_hz=args.rate_cap, seed=args.seed, bind=args.bind, gcs_host=args.gcs_host,
                             home=args.home, zenoh=_zenoh_spec(args, batch[0]), airframe=args.airframe,
                             params=args.param, params_dir=args.params_dir,
                             signing_key=None if args.signing_key is None else str(Path(args.signing_key).resolve()))
                 for w, batch in enumerate(batches)]
    except ZenohOptionsError as exc:
        return _fail(str(exc))
    backend = "process" if args.ray is None else "ray"
    options = {} if args.ray is None else {"address": args.ray}
    stop_requested = []

    def on_signal(signum, frame):
        stop_requested.append(signum)

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    wall0 = time.monotonic()
    # A local Ray's daemons (GCS server, raylet) are this process's children, in its
    # process group: a SIGTERM to the group would kill them under the workers before
    # these report. Started with SIGTERM blocked, they inherit the mask and leave the
    # stop to us (ray.shutdown still ends them, with SIGKILL after its 1 s grace).
    local_ray = args.ray == "local"
    if local_ray:
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
    try:
        workers_ = place_workers(swarm_worker, specs, backend=backend, **options)
    except BaseException as exc:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if local_ray:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM})
        if isinstance(exc, PlacementError):
            return _fail(str(exc))
        raise
    # ray.init replaced SIGTERM's handler with one that exits at once: ours again,
    # before unblocking, so a SIGTERM that came meanwhile is a clean stop
    for sig in previous:
        signal.signal(sig, on_signal)
    if local_ray:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM})
    from vehicle.plant_kernel import fleet_kernel

    if fleet_kernel() is None:
        print("mavquad swarm: numba is not installed, so the plant steps over numpy arrays; "
              "pip install -e '.[fast]' for about 10x less CPU per vehicle", flush=True)
    print(f"mavquad swarm: {args.count} vehicles (instances {instances[0]}..{instances[-1]}) on {len(specs)} "
          f"{'Ray actors' if backend == 'ray' else 'worker processes'}, speed "
          f"{'max' if args.speed is None else f'{args.speed:g}x'}", flush=True)
    manifest: list[dict] = []
    zenoh_by_worker: dict[int, list[str]] = {}
    failure: str | None = None
    results: dict[int, dict] = {}
    try:
        with workers_:
            failure = _await_bound(workers_, specs, manifest, zenoh_by_worker, stop_requested, args)
            if failure is None and not stop_requested:
                manifest.sort(key=lambda v: v["instance"])
                if args.manifest is not None:
                    _write_manifest(args.manifest, manifest, specs, zenoh_by_worker)
                hosts = sorted({v["host"] for v in manifest})
                print(f"{READY_PREFIX} swarm vehicles={len(manifest)} workers={len(specs)} "
                      f"instances={instances[0]}..{instances[-1]} hosts={','.join(hosts)}"
                      + (f" manifest={args.manifest}" if args.manifest is not None else ""), flush=True)
                failure = _fly(workers_, stop_requested, results)
            for event in workers_.stopping(STOP_GRACE_S):
                if event["kind"] == DONE:
                    results[event["worker"]] = event["result"]
                elif event["kind"] in (FAILED, DIED, KILLED) and failure is None and not stop_requested:
                    failure = _describe(event)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    _summary(args.count, len(specs), results, time.monotonic() - wall0)
    if failure is not None:
        print(f"mavquad swarm: {failure}; the swarm stopped", file=sys.stderr, flush=True)
        return 1
    return 0


def _describe(event: dict) -> str:
    where = f" on {event['node_ip']}" if event.get("node_ip") else ""
    return f"worker {event['worker']}{where} {event['kind']}: {event.get('error') or 'no reason given'}"


def _await_bound(workers, specs, manifest, zenoh_by_worker, stop_requested, args) -> str | None:
    """Wait (bounded) until every worker reported its vehicles bound; progress lines."""
    from gcs_bridge.swarm.placement import DONE, REPORT, TERMINAL

    expected = sum(len(s["instances"]) for s in specs)
    limit_s = START_TIMEOUT_S + START_TIMEOUT_PER_VEHICLE_S * expected
    deadline = time.monotonic() + limit_s
    bound_workers: set[int] = set()
    last_progress = time.monotonic()
    while len(bound_workers) < len(specs):
        if stop_requested:
            return None
        if time.monotonic() > deadline:
            return f"only {len(manifest)} of {expected} vehicles bound within {limit_s:.0f} s"
        for event in workers.poll(0.5):
            kind = event["kind"]
            if kind == REPORT:
                report = event["report"]
                if report.get("kind") == "bound":
                    manifest.extend(report["vehicles"])
                    zenoh_by_worker[event["worker"]] = report.get("zenoh_listen", [])
                    bound_workers.add(event["worker"])
                elif report.get("kind") == "log":
                    print(f"mavquad swarm: {report['text']}", flush=True)
            elif kind in TERMINAL:
                if kind == DONE:
                    continue          # a worker whose duration ended before the others bound
                return _describe(event)
        if expected >= 100 and time.monotonic() - last_progress >= PROGRESS_EVERY_S:
            print(f"mavquad swarm: {len(manifest)}/{expected} vehicles bound", flush=True)
            last_progress = time.monotonic()
    return None


def _fly(workers, stop_requested, results) -> str | None:
    """Until every worker is done (its duration), a signal, or a worker fails."""
    from gcs_bridge.swarm.placement import DONE, REPORT, TERMINAL

    while workers.running:
        if stop_requested:
            return None
        for event in workers.poll(0.5):
            kind = event["kind"]
            if kind == DONE:
                results[event["worker"]] = event["result"]
            elif kind in TERMINAL:
                return _describe(event)
            elif kind == REPORT and event["report"].get("kind") == "log":
                print(f"mavquad swarm: {event['report']['text']}", flush=True)
    return None


def _write_manifest(path: Path, vehicles: list[dict], specs: list[dict], zenoh_by_worker: dict[int, list[str]]) -> None:
    body = {
        "vehicles": vehicles,
        "workers": [{"worker": s["worker"], "instances": [s["instances"][0], s["instances"][-1]],
                     "host": next((v["host"] for v in vehicles if v["worker"] == s["worker"]), None),
                     "zenoh_listen": zenoh_by_worker.get(s["worker"], [])} for s in specs],
    }
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(body, indent=1) + "\n")
    os.replace(tmp, path)


def _summary(count: int, workers: int, results: dict[int, dict], wall_s: float) -> None:
    rs = list(results.values())
    sim = min((r["sim_s"] for r in rs), default=0.0)
    run_wall = max((r["wall_s"] for r in rs), default=0.0)
    cpu = sum(r["cpu_s"] for r in rs)
    stalls = sum(r["stalls"] for r in rs)
    mav_in = sum(r["mavlink"].get("in", 0) for r in rs)
    mav_out = sum(r["mavlink"].get("out", 0) for r in rs)
    bad = sum(r["mavlink"].get("bad", 0) for r in rs)
    foreign = sum(r["mavlink"].get("foreign", 0) for r in rs)
    shed = sum(r["mavlink"].get("shed", 0) for r in rs)                  # input over the per-peer bound
    kernel_drops = sum(r["mavlink"].get("kernel_drops", 0) for r in rs)  # lost in the sockets' buffers
    rtf = sim / run_wall if run_wall > 0 else 0.0
    cpu_pct = 100.0 * cpu / run_wall if run_wall > 0 else 0.0
    print(f"mavquad swarm: {count} vehicles on {workers} workers, sim {sim:.2f} s in {run_wall:.2f} s wall "
          f"(real-time factor {rtf:.2f}, cpu {cpu_pct:.0f}%, stalls {stalls}); "
          f"mavlink in={mav_in} out={mav_out} bad={bad} foreign={foreign} shed={shed} kernel_drops={kernel_drops}; "
          f"workers reporting {len(rs)}/{workers}; {wall_s:.1f} s in all", flush=True)
