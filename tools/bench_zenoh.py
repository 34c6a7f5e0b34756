#!/usr/bin/env python3
"""Benchmark the zenoh mirror: cost per put, extra CPU at default rates, latency.

    python tools/bench_zenoh.py [--seconds 5]

Prints figures, asserts nothing:

1. microseconds per put: raw ``Publisher.put`` of an ATTITUDE-sized payload,
   and the mirror's whole per-sample path (encode + JSON + put);
2. extra CPU of the mirror at the API link's default rates: the same real-time
   flight (x1) with and without the mirror, CPU seconds per wall second, with
   a subscriber in another process so every sample really leaves;
3. latency from the vehicle's put to a subscriber callback in another local
   process (median and 99th percentile), time.monotonic on both sides (one
   system-wide clock on Linux).

Sessions here are peers on loopback ports 7497-7499 with multicast scouting off;
the subscriber process is started with ``spawn`` before any session exists here.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

BENCH_PORT = 7497


def _subscriber(endpoint: str, key: str, ready, stop, results, max_run_s: float) -> None:
    """Runs in a spawned process: record (topic, time_boot_ms, monotonic) per sample."""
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
    with zenoh.open(conf) as s:
        def on_sample(sample) -> None:
            got.put((time.monotonic(), str(sample.key_expr), sample.payload.to_bytes()))
        sub = s.declare_subscriber(key, on_sample)
        ready.set()
        stop.wait(max_run_s)
        sub.undeclare()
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


def bench_encode(ctx, n: int = 5000) -> float:
    """The mirror's per-sample work before put for ATTITUDE (encoder + payload + JSON), in us."""
    from gcs_bridge import telemetry
    from gcs_bridge.zenoh_mirror import STREAMS
    from gcs_bridge.zenoh_payloads import dumps
    from vehicle.sim import Vehicle

    v = Vehicle()
    v.run_for(0.1)
    snap = v.snapshot()
    stream = STREAMS["attitude"]
    encode = telemetry.ENCODERS[stream.message]
    t0 = time.perf_counter()
    for _ in range(n):
        dumps(stream.build(encode(snap, ctx), snap))
    return (time.perf_counter() - t0) / n * 1e6


def run_flight(seconds: float, mirror) -> tuple[float, float]:
    """A real-time hover, with the mirror as its only port or with no port; (cpu_s, wall_s)."""
    from vehicle.interface import Arm, Takeoff
    from vehicle.runtime import Runtime
    from vehicle.sim import Vehicle

    v = Vehicle()
    v.submit(Arm())
    v.submit(Takeoff(3.0))
    rt = Runtime(v, [mirror] if mirror is not None else [], speed=1.0, duration_s=seconds)
    c0, w0 = time.process_time(), time.perf_counter()
    rt.run()
    return time.process_time() - c0, time.perf_counter() - w0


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
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="length of each real-time flight")
    args = ap.parse_args(argv)

    endpoint = f"tcp/127.0.0.1:{BENCH_PORT}"
    ctx = mp.get_context("spawn")
    ready, stop, results = ctx.Event(), ctx.Event(), ctx.Queue()
    sub = ctx.Process(target=_subscriber, args=(endpoint, "mavquad/1/*", ready, stop, results, 4 * args.seconds + 60))
    sub.start()                      # before any session exists in this process

    from importlib.metadata import version

    from gcs_bridge.zenoh_mirror import ZenohMirror, zenoh_rates_hz
    from gcs_bridge.zenoh_session import ZenohOptions

    cpu0, wall0 = run_flight(args.seconds, None)          # baseline: no zenoh at all

    mirror = ZenohMirror(ZenohOptions(listen=(endpoint,)), 1, log=lambda t: None)
    try:
        assert mirror.start(None), "zenoh did not start"
        ready.wait(30.0)
        for _ in range(200):   # the subscriber connects (zenoh retries with back-off) ...
            if mirror._session.info.peers_zid():
                break
            time.sleep(0.05)
        else:
            print("bench_zenoh: the subscriber process did not connect", file=sys.stderr)
        time.sleep(0.5)        # ... and declares its interest
        us_put = bench_put(mirror._session, "mavquad/1/bench_put")
        us_encode = bench_encode(mirror.ctx)
        sent: list = []
        for topic, pub in list(mirror._publishers.items()):
            mirror._publishers[topic] = _TimedPublisher(pub, topic, sent)
        cpu1, wall1 = run_flight(args.seconds, mirror)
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
    base, with_m = cpu0 / wall0 * 100.0, cpu1 / wall1 * 100.0
    print(f"  CPU of the process, x1 hover for {args.seconds:g} s: without zenoh {base:5.1f} %, "
          f"with the mirror {with_m:5.1f} %, extra {with_m - base:+5.1f} % of one core "
          f"({(cpu1 / wall1 - cpu0 / wall0) * wall1 / max(1, len(sent)) * 1e6:.0f} us of CPU per sample sent)")
    if lat:
        p99 = lat[min(len(lat) - 1, int(0.99 * len(lat)))]
        print(f"  latency put -> subscriber callback in another process: median {statistics.median(lat):.0f} us, "
              f"p99 {p99:.0f} us ({len(lat)} of {len(sent)} samples matched)")
    else:
        print(f"  latency: no samples matched ({len(sent)} sent, {len(received)} received)")
    print(f"  mirror counters: {mirror.counters}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
