#!/usr/bin/env python3
"""Benchmark the zenoh mirror's sans-I/O core: JSON encoders, and a swarm's tick.

    python tools/bench_zenoh_core.py [--reps 15] [--vehicles 1000]

Prints figures, asserts nothing; no session is opened.

1. JSON per payload, in microseconds (median of ``--reps`` interleaved runs):
   "before" -- the per-class ``str.format`` template the mirror used (a
   reference copy below), or for heartbeat and status, which had none, the
   standard library's json they went through -- against orjson (what the mirror
   uses now), msgspec (if installed) and the standard library's json, each
   writing the same document; and the columnar sample's JSON from its numpy
   columns.
2. The core at swarm scale: ``on_timer`` for ``--vehicles`` vehicles stepped
   over one simulated second at the default rates, with nobody following, with
   every vehicle's attitude followed (``mavquad/*/attitude``), and with only the
   columnar swarm sample followed; and the columnar sample's encode time and size.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from gcs_bridge.mavlink import telemetry  # noqa: E402
from gcs_bridge.zenoh import payloads  # noqa: E402
from gcs_bridge.zenoh.core import MirrorCore, VehicleTelemetry  # noqa: E402
from gcs_bridge.zenoh.keys import VehicleIdentity  # noqa: E402
from gcs_bridge.zenoh.streams import STREAMS  # noqa: E402
from vehicle.interface import Arm, Takeoff  # noqa: E402
from vehicle.sim import Vehicle  # noqa: E402


# ---- the former template renderer, kept here only to compare against ----------------


class _TemplatePlan:
    """The per-class str.format template the mirror wrote JSON with until orjson
    replaced it (same float32 rounding; falls back to the dict for NaN/Inf/text)."""

    def __init__(self, cls: type) -> None:
        plan = payloads._plan(cls)
        self.plan = plan
        lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
        f32_at = [plan.names.index(n) for n in plan.f32_names]
        slot = {i: k for k, i in enumerate(f32_at)}
        k = len(f32_at)
        for name, n in plan.f32_arrays:
            slot[plan.names.index(name)] = k
            k += n
        n_f32 = k
        parts = []
        for i, name in enumerate(plan.names):
            n = lengths.get(name, 0)
            if i in slot:
                refs = [f"{{{slot[i] + j}}}" for j in range(max(n, 1))]
            else:
                refs = [f"{{{n_f32 + i}[{j}]}}" for j in range(n)] if n else [f"{{{n_f32 + i}}}"]
            parts.append(f'"{name}":' + (f"[{','.join(refs)}]" if n else refs[0]))
        if plan.adds_time:
            parts.append(f'"time_boot_ms":{{{n_f32 + len(plan.names)}}}')
        self.template = "{{" + ",".join(parts) + "}}"

    def json(self, msg, time_boot_ms: int) -> bytes:
        plan = self.plan
        got = plan.get(msg)
        if plan.f32 is None:
            rounded = ()
        else:
            flat = plan.pick_f32(got)
            for name, _ in plan.f32_arrays:
                flat += tuple(getattr(msg, name))
            rounded = plan.f32.unpack(plan.f32.pack(*flat))
        if not math.isfinite(sum(rounded)):
            return payloads.dumps(plan.payload(msg, time_boot_ms))
        return self.template.format(*rounded, *got, time_boot_ms).encode()


# ---- 1. encoders ---------------------------------------------------------------------


def encoders() -> dict[str, object]:
    std = json.JSONEncoder(separators=(",", ":"), allow_nan=False)
    out: dict[str, object] = {"orjson": payloads.dumps, "json (stdlib)": lambda d: std.encode(d).encode()}
    try:
        import msgspec

        out["msgspec"] = msgspec.json.Encoder().encode
    except ImportError:
        print("  (msgspec is not installed: pip install msgspec to compare it too)")
    return out


def bench_encoders(reps: int, n: int) -> None:
    v = Vehicle()
    v.submit(Arm())
    v.submit(Takeoff(3.0))
    v.run_for(4.0)
    snap = v.snapshot()
    ctx = telemetry.TelemetryContext()
    identity = VehicleIdentity(1, 1, 0)
    cases: dict[str, dict[str, object]] = {}
    encs = encoders()
    for key in ("attitude", "attitude_quaternion", "local_position_ned", "global_position_int", "battery"):
        msg = telemetry.ENCODERS[STREAMS[key].message](snap, ctx)
        tpl = _TemplatePlan(type(msg))
        plan = payloads._plan(type(msg))
        t = snap.time_boot_ms
        cases[key] = {"before": lambda m=msg, tpl=tpl: tpl.json(m, t)}
        for name, enc in encs.items():
            cases[key][name] = lambda m=msg, enc=enc, plan=plan: enc(plan.payload(m, t))
    hb = telemetry.encode_heartbeat(snap, ctx)
    status = lambda: payloads.status_payload(snap, identity, {"published": 5})  # noqa: E731
    # heartbeat and status had no template: before orjson they went through the stdlib's json
    before = {"before": encs["json (stdlib)"]}
    cases["heartbeat"] = {name: (lambda enc=enc: enc(payloads.heartbeat_payload(hb, snap)))
                          for name, enc in {**before, **encs}.items()}
    cases["status"] = {name: (lambda enc=enc: enc(status())) for name, enc in {**before, **encs}.items()}
    for key, fns in cases.items():       # every encoder writes the same document
        ref = json.loads(fns["before"]())
        assert all(json.loads(fn()) == ref for fn in fns.values()), key
    print(f"1. JSON per payload, us (median of {reps} interleaved runs of {n}); 'before' is the former "
          "template (for heartbeat and status, which had none, the stdlib json they went through):")
    names = list(next(iter(cases.values())))
    print("   " + f"{'payload':22s}" + "".join(f"{name:>15s}" for name in names))
    for key, fns in cases.items():
        times: dict[str, list[float]] = {name: [] for name in fns}
        for _ in range(reps):
            for name, fn in fns.items():
                t0 = time.perf_counter()
                for _ in range(n):
                    fn()
                times[name].append((time.perf_counter() - t0) / n * 1e6)
        print("   " + f"{key:22s}" + "".join(f"{statistics.median(times[name]):15.2f}" for name in names), flush=True)


def bench_columnar_json(vehicles: int, reps: int) -> None:
    """The columnar sample's columns -> JSON: orjson writes numpy arrays as they are,
    the others need them as lists first."""
    from gcs_bridge.zenoh.columns import SwarmStateEncoder

    flock = [Vehicle(seed=i) for i in range(vehicles)]
    for v in flock:
        v.run_for(0.002)
    identities = [VehicleIdentity.of_instance(i) for i in range(vehicles)]
    columns = SwarmStateEncoder(identities, [telemetry.TelemetryContext(sysid=i.sysid) for i in identities]
                                ).columns([v.snapshot() for v in flock])

    def as_lists() -> dict:
        return {k: (v if isinstance(v, list) else v.tolist()) for k, v in columns.items()}

    fns = {"orjson": lambda: payloads.dumps(columns)}
    for name, enc in encoders().items():
        if name != "orjson":
            fns[f"{name} (tolist)"] = lambda enc=enc: enc(as_lists())
    ref = json.loads(fns["orjson"]())
    assert all(json.loads(fn()) == ref for fn in fns.values())
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(reps):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            for _ in range(20):
                fn()
            times[name].append((time.perf_counter() - t0) / 20 * 1e3)
    print(f"   columnar sample of {vehicles} vehicles, columns -> JSON, ms: "
          + ", ".join(f"{name} {statistics.median(t):.3f}" for name, t in times.items()), flush=True)


# ---- 2. the core at swarm scale -------------------------------------------------------


def bench_swarm(vehicles: int, reps: int) -> None:
    flock = [Vehicle(seed=i) for i in range(vehicles)]
    for v in flock:
        v.run_for(0.01)
    described = [VehicleTelemetry(VehicleIdentity.of_instance(i), telemetry.MessageCache(
        telemetry.TelemetryContext(sysid=VehicleIdentity.of_instance(i).sysid))) for i in range(vehicles)]
    base = {d.identity.vehicle_id: v.snapshot() for d, v in zip(described, flock)}

    def one_second(follow: list[str]) -> tuple[float, int, int]:
        core = MirrorCore(described, worker="w0")
        for key in follow:
            core.on_interest(key, True, 0.0)
        ticks = samples = 0
        spent = 0.0
        for _ in range(10_000):
            t = core.deadline()
            if t is None or t > 1.0:
                break
            # a fresh snapshot per tick, as the vehicles give (MessageCache keys on its identity:
            # every message is encoded anew, as when no MAVLink link sent it this instant);
            # made outside the timing, which is the core's alone
            snaps = {i: _at(s, t) for i, s in base.items()} if follow else base
            t0 = time.perf_counter()
            samples += len(core.on_timer(t, snaps))
            spent += time.perf_counter() - t0
            ticks += 1
        return spent, ticks, samples

    every_vehicle = [f"mavquad/{d.identity.vehicle_id}/*" for d in described]
    configs = {
        "nobody follows": [],
        "mavquad/*/attitude followed": ["mavquad/*/attitude", *every_vehicle],
        "only the swarm sample followed": ["mavquad/swarm/w0/state"],
    }
    print(f"2. the core for {vehicles} vehicles, one simulated second at the default rates "
          f"(median of {reps}):")
    for label, follow in configs.items():
        runs = [one_second(follow) for _ in range(reps)]
        wall = statistics.median(r[0] for r in runs)
        _, ticks, samples = runs[0]
        per = f", {wall / samples * 1e6:.1f} us per sample" if samples else ""
        print(f"   {label:32s} {wall * 1e3:8.1f} ms per simulated second: {ticks} ticks, {samples} samples{per}",
              flush=True)
    from gcs_bridge.zenoh.columns import SwarmStateEncoder

    enc = SwarmStateEncoder([d.identity for d in described], [d.messages.ctx for d in described])
    snaps = list(base.values())
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        for _ in range(20):
            data = enc.encode(snaps)
        times.append((time.perf_counter() - t0) / 20 * 1e3)
    print(f"   one columnar sample of {vehicles} vehicles: {statistics.median(times):.2f} ms to build, "
          f"{len(data) / 1024:.0f} KiB", flush=True)


def _at(snap, t: float):
    import dataclasses

    return dataclasses.replace(snap, time_s=t)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=15, help="runs per figure; the median is printed")
    ap.add_argument("--n", type=int, default=20000, help="payloads per encoder run")
    ap.add_argument("--vehicles", type=int, default=1000, help="vehicles in the swarm figures")
    args = ap.parse_args(argv)
    if args.reps < 1 or args.n < 1 or args.vehicles < 2:
        ap.error("--reps and --n must be at least 1, --vehicles at least 2")
    from importlib.metadata import version

    print(f"zenoh core benchmark (orjson {version('orjson')}, numpy {version('numpy')}, "
          f"Python {sys.version.split()[0]})")
    bench_encoders(args.reps, args.n)
    bench_columnar_json(args.vehicles, args.reps)
    bench_swarm(args.vehicles, max(1, args.reps // 5))
    return 0


if __name__ == "__main__":
    sys.exit(main())
