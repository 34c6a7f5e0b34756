#!/usr/bin/env python3
"""Benchmark the zenoh mirror: cost per put, extra CPU at default rates, latency.

    python tools/bench_zenoh.py [--seconds 20] [--reps 3] [--cpu both|side-by-side|in-turn]

Prints figures, asserts nothing:

1. microseconds per put: raw ``Publisher.put`` of an ATTITUDE-sized payload in
   a hot loop, and the mirror's per-sample work before the put (encode + JSON);
2. extra CPU of the mirror at the API link's default rates: the CPU of a real
   ``mavquad run`` process at x1 (MAVLink on, default rates) read from
   /proc per thread, with zenoh off, with the mirror but nobody subscribed, and
   with a subscriber in another process following every key; ``--reps`` rounds
   of ``--seconds`` each, after a warm-up. Side by side (the three at once, so
   drifts in the machine's load cancel) and in turn (one at a time on an
   otherwise idle machine, where each wake-up costs the most);
3. latency from the vehicle's put to a subscriber callback in another local
   process (median and 99th percentile), time.monotonic on both sides (one
   system-wide clock on Linux).

Sessions are peers on loopback (7497 for 1 and 3, instances 91-93 on 7538-7540
for 2) with multicast scouting off; subscriber processes are started with ``spawn``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # run from a checkout without installing

BENCH_PORT = 7497


def _subscriber(endpoint: str, key: str, ready, stop, results, max_run_s: float, record: bool = True) -> None:
    """Runs in a spawned process: record (topic, time_boot_ms, monotonic) per sample,
    or with ``record=False`` only count the samples (a cheap consumer)."""
    import queue as _queue

    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("connect/timeout_ms", "-1")
    conf.insert_json5("connect/exit_on_failure", "false")
    got: _queue.SimpleQueue = _queue.SimpleQueue()
    count = [0]
    with zenoh.open(conf) as s:
        def on_sample(sample) -> None:
            if record:
                got.put((time.monotonic(), str(sample.key_expr), sample.payload.to_bytes()))
            count[0] += 1
        sub = s.declare_subscriber(key, on_sample)
        ready.set()
        stop.wait(max_run_s)
        sub.undeclare()
    if not record:
        results.put(count[0])
        return
    out = []
    while not got.empty():
        t, k, data = got.get()
        topic = k.rsplit("/", 1)[-1]
        if topic.startswith("bench"):
            continue
        try:
            out.append((topic, json.loads(data).get("time_boot_ms"), t))
        except ValueError:
            pass
    results.put(out)


ATTITUDE_JSON = json.dumps({"time_boot_ms": 123456, "roll": 0.0123, "pitch": -0.0456, "yaw": 1.5707,
                            "rollspeed": 0.001, "pitchspeed": -0.002, "yawspeed": 0.003}).encode()


def bench_put(session, key: str, n: int = 20000) -> float:
    """Raw Publisher.put of an ATTITUDE-sized JSON payload, in us."""
    import zenoh

    pub = session.declare_publisher(key, encoding=zenoh.Encoding.APPLICATION_JSON,
                                    congestion_control=zenoh.CongestionControl.DROP)
    for _ in range(1000):
        pub.put(ATTITUDE_JSON)
    t0 = time.perf_counter()
    for _ in range(n):
        pub.put(ATTITUDE_JSON)
    dt = time.perf_counter() - t0
    pub.undeclare()
    return dt / n * 1e6


def bench_encode(n: int = 5000) -> float:
    """The mirror's per-sample work before put for ATTITUDE (encoder + payload + JSON), in us."""
    from gcs_bridge.mavlink import telemetry
    from gcs_bridge.zenoh.payloads import dumps
    from gcs_bridge.zenoh.streams import STREAMS
    from vehicle.sim import Vehicle

    ctx = telemetry.TelemetryContext()
    v = Vehicle()
    v.run_for(0.1)
    snap = v.snapshot()
    stream = STREAMS["attitude"]
    encode = telemetry.ENCODERS[stream.message]
    t0 = time.perf_counter()
    for _ in range(n):
        dumps(stream.build(encode(snap, ctx), snap))
    return (time.perf_counter() - t0) / n * 1e6


def run_flight(v, seconds: float, mirror) -> None:
    """A real-time hover with the mirror as its only port (for the latency figures)."""
    from vehicle.interface import Arm, Takeoff
    from vehicle.runtime import Runtime

    v.submit(Arm())
    v.submit(Takeoff(3.0))
    Runtime(v, [mirror], speed=1.0, duration_s=seconds).run()


# one vehicle instance per configuration, so they can also run side by side:
# instance N binds the swarm layout's MAVLink ports, zenoh tcp/127.0.0.1:(7447+N), sysid N+1
CONFIGS = {"zenoh off": 91, "mirror, nobody subscribed": 92, "mirror, every key followed": 93}
FOLLOWED = "mirror, every key followed"
WARM_UP_S = 3.0


def measure(configs: list[str], seconds: float, spawn_ctx) -> tuple[dict[str, dict[str, float]], float]:
    """`mavquad run` at x1 for each configuration at once: per configuration and
    thread, % of one core over ``seconds`` after a warm-up; and the samples/s
    the follower of every key received (0 if it was not among them)."""
    from gcs_bridge.cli.bench_runtime import cpu_by_thread, start_vehicle, stop_process

    procs = {}
    sub = None
    try:
        for config in configs:
            cmd = [sys.executable, "-m", "gcs_bridge.cli", "run", "--instance", str(CONFIGS[config]),
                   "--duration", f"{seconds + WARM_UP_S + 30:g}"]      # a bound, should we be killed
            if config == "zenoh off":
                cmd.append("--no-zenoh")
            procs[config] = start_vehicle(cmd, cwd=str(REPO))
        if FOLLOWED in configs:
            instance = CONFIGS[FOLLOWED]
            ready, stop, results = spawn_ctx.Event(), spawn_ctx.Event(), spawn_ctx.Queue()
            sub = spawn_ctx.Process(target=_subscriber, args=(
                f"tcp/127.0.0.1:{7447 + instance}", f"mavquad/{instance + 1}/**", ready, stop, results,
                seconds + WARM_UP_S + 60, False))
            sub.start()
            ready.wait(30.0)
        time.sleep(WARM_UP_S)
        before, t0 = {c: cpu_by_thread(p.pid) for c, p in procs.items()}, time.monotonic()
        time.sleep(seconds)
        after, wall = {c: cpu_by_thread(p.pid) for c, p in procs.items()}, time.monotonic() - t0
    finally:
        for proc in procs.values():
            stop_process(proc)
    received = 0.0
    if sub is not None:
        stop.set()
        received = results.get(timeout=30.0) / (seconds + WARM_UP_S)
        sub.join(timeout=10.0)
    out: dict[str, dict[str, float]] = {}
    for config, proc in procs.items():
        by_name = out[config] = {}
        for (tid, name), cpu in after[config].items():
            label = "loop" if tid == proc.pid else name      # the main thread runs the vehicle and its ports
            by_name[label] = by_name.get(label, 0.0) + (cpu - before[config].get((tid, name), 0.0)) / wall * 100.0
    return out, received


def bench_process_cpu(seconds: float, reps: int, side_by_side: bool, spawn_ctx) -> None:
    runs: dict[str, list[dict[str, float]]] = {c: [] for c in CONFIGS}
    received: list[float] = []
    for _ in range(reps):
        # side by side: the three at once, so the machine's load changes hit all three alike;
        # in turn: one at a time on an otherwise idle machine, alternating
        batches = [list(CONFIGS)] if side_by_side else [[c] for c in CONFIGS]
        for batch in batches:
            by_config, rx = measure(batch, seconds, spawn_ctx)
            for config, by_name in by_config.items():
                runs[config].append(by_name)
            if rx:
                received.append(rx)

    def mean_of(config: str, label: str | None = None) -> float:
        vals = [sum(r.values()) if label is None else r.get(label, 0.0) for r in runs[config]]
        return statistics.mean(vals)

    base = mean_of("zenoh off")
    how = "side by side" if side_by_side else "one at a time, in turn"
    print(f"  CPU of `mavquad run` at x1 (MAVLink and the mirror at default rates), {how}, % of one core, "
          f"mean of {reps} runs of {seconds:g} s:")
    for config in CONFIGS:
        total = mean_of(config)
        each = " ".join(f"{sum(r.values()):.2f}" for r in runs[config])
        line = f"    {config:28s} {total:5.2f} %  (runs: {each})"
        if config != "zenoh off":
            threads = sorted({k for r in runs[config] for k in r if k != "loop"})
            zenoh_threads = sum(mean_of(config, k) for k in threads)
            line += (f"  extra {total - base:+.2f}: loop thread {mean_of(config, 'loop') - mean_of('zenoh off', 'loop'):+.2f}, "
                     f"zenoh's threads {zenoh_threads:.2f}")
        if config == FOLLOWED and received:
            line += f"; the follower received {statistics.mean(received):.0f} samples/s"
        print(line, flush=True)


class _TimedPublisher:
    """Wraps a mirror publisher to log (topic, time_boot_ms, monotonic) at each put."""

    def __init__(self, pub, topic: str, log: list) -> None:
        self._pub, self._topic, self._log = pub, topic, log

    def put(self, data: bytes) -> None:
        self._log.append((self._topic, json.loads(data)["time_boot_ms"], time.monotonic()))
        self._pub.put(data)

    def undeclare(self) -> None:
        self._pub.undeclare()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--seconds", type=float, default=20.0, help="length of each CPU measurement (after a warm-up)")
    ap.add_argument("--reps", type=int, default=3, help="rounds of the three CPU configurations")
    ap.add_argument("--cpu", choices=("both", "side-by-side", "in-turn"), default="both",
                    help="run the three CPU configurations side by side, one at a time in turn, or both (default)")
    ap.add_argument("--latency-seconds", type=float, default=5.0, help="length of the latency flight")
    args = ap.parse_args(argv)
    if args.seconds <= 0 or args.reps < 1 or args.latency_seconds <= 0:
        ap.error("--seconds and --latency-seconds must be positive, --reps at least 1")

    endpoint = f"tcp/127.0.0.1:{BENCH_PORT}"
    ctx = mp.get_context("spawn")
    ready, stop, results = ctx.Event(), ctx.Event(), ctx.Queue()
    sub = ctx.Process(target=_subscriber, args=(endpoint, "mavquad/1/*", ready, stop, results,
                                                4 * args.latency_seconds + 60))
    sub.start()                      # before any session exists in this process

    from importlib.metadata import version

    from gcs_bridge.zenoh.keys import VehicleIdentity
    from gcs_bridge.zenoh.mirror import MirroredVehicle, ZenohMirror, zenoh_rates_hz
    from gcs_bridge.zenoh.session import ZenohOptions
    from vehicle.sim import Vehicle

    vehicle = Vehicle()
    mirror = ZenohMirror(ZenohOptions(listen=(endpoint,)), [MirroredVehicle(VehicleIdentity(1, 1), vehicle)],
                         log=lambda t: None)
    try:
        assert mirror.start(), "zenoh did not start"
        ready.wait(30.0)
        for _ in range(200):   # the subscriber connects (zenoh retries with back-off) ...
            if mirror.session.info.peers_zid():
                break
            time.sleep(0.05)
        else:
            print("bench_zenoh: the subscriber process did not connect", file=sys.stderr)
        time.sleep(0.5)        # ... and declares its interest
        us_put = bench_put(mirror.session, "mavquad/1/bench_put")
        us_encode = bench_encode()
        sent: list = []
        publishers = mirror._declared.publishers   # a lone vehicle's: one per key, declared at start
        for key, pub in list(publishers.items()):
            publishers[key] = _TimedPublisher(pub, key.rsplit("/", 1)[-1], sent)
        run_flight(vehicle, args.latency_seconds, mirror)
        time.sleep(0.5)
    finally:
        mirror.close()
        stop.set()
    received = results.get(timeout=60.0)
    sub.join(timeout=10.0)
    if sub.is_alive():
        sub.terminate()

    recv_at = {(k, t): m for k, t, m in received}
    lat = sorted((recv_at[(k, t)] - m) * 1e6 for k, t, m in sent if (k, t) in recv_at)
    rates = zenoh_rates_hz()
    print(f"zenoh mirror benchmark (eclipse-zenoh {version('eclipse-zenoh')}, peer on loopback)")
    print(f"  put, raw Publisher.put of a {len(ATTITUDE_JSON)}-byte JSON, one remote subscriber: {us_put:6.2f} us")
    print(f"  mirror per sample before put, ATTITUDE encode + JSON:            {us_encode:6.2f} us")
    print(f"  default rates: {sum(rates.values()):.1f} samples/s over {len(rates)} keys "
          f"({', '.join(f'{k} {v:g}' for k, v in rates.items())})")
    if lat:
        p99 = lat[min(len(lat) - 1, int(0.99 * len(lat)))]
        print(f"  latency put -> subscriber callback in another process: median {statistics.median(lat):.0f} us, "
              f"p99 {p99:.0f} us ({len(lat)} of {len(sent)} samples matched)")
    else:
        print(f"  latency: no samples matched ({len(sent)} sent, {len(received)} received)")
    sys.stdout.flush()
    if args.cpu in ("both", "side-by-side"):
        bench_process_cpu(args.seconds, args.reps, True, ctx)
    if args.cpu in ("both", "in-turn"):
        bench_process_cpu(args.seconds, args.reps, False, ctx)
    return 0


if __name__ == "__main__":
    sys.exit(main())
