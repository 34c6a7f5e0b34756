"""What saving parameters costs the loop: a QGC bulk upload, in process and end to end.

In process (--vehicles N, default 1000): N parameter stores with their params
files and one saver, as a swarm worker holds them. Every vehicle gets every
parameter set once (what QGC's "load from file" sends to each vehicle). Prints
the loop thread's cost per accepted set with and without the saver attached
(the saver adds only a dirty mark), then how long the saver takes to write all
N files off the loop (one atomic write each, coalesced) and its per-file
latency.

End to end (--burst K, default 5000): a real `mavquad run --params-file` at 1x
for --duration simulated seconds while a pymavlink client sends K PARAM_SETs
as fast as it can; prints the vehicle's real-time factor, stalls and saver
figures from its summary lines.

    python tools/bench_params.py
    python tools/bench_params.py --vehicles 250 --burst 20000 --duration 10
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from vehicle.params import PARAMS, ParameterStore  # noqa: E402
from vehicle.params_file import ParamsFile, open_store  # noqa: E402
from vehicle.params_saver import ParamsSaver  # noqa: E402


def _upload(stores: list[ParameterStore], round_: int) -> float:
    """Set every parameter of every store (alternating between two legal values); seconds taken."""
    t0 = time.perf_counter()
    for store in stores:
        for p in PARAMS:
            store.set(p.name, p.minimum if round_ % 2 else p.maximum)
    return time.perf_counter() - t0


def in_process(vehicles: int) -> None:
    sets = vehicles * len(PARAMS)
    bare = [ParameterStore() for _ in range(vehicles)]
    t_bare = min(_upload(bare, r) for r in range(3))
    with tempfile.TemporaryDirectory() as tmp:
        saver = ParamsSaver(interval_s=0.5)
        stores = []
        for i in range(vehicles):
            file = ParamsFile(Path(tmp) / f"vehicle-{i + 1}.params", sysid=1 + i % 254)
            store, _ = open_store(file)
            saver.attach(store, file, written=True)
            stores.append(store)
        t_saved = _upload(stores, 1)
        t0 = time.perf_counter()
        for _ in range(600_000):          # bounded: until the saver has written them all
            if saver.stats.saves >= vehicles:
                break
            time.sleep(0.001)             # wall-clock wait on a thread; no simulated time here
        t_written = time.perf_counter() - t0
        saver.close()
    print(f"bulk upload: {vehicles} vehicles x {len(PARAMS)} parameters = {sets} sets")
    print(f"  loop thread per set: {1e6 * t_bare / sets:.2f} us without a params file, "
          f"{1e6 * t_saved / sets:.2f} us with the saver (whole upload {1e3 * t_saved:.1f} ms)")
    print(f"  saver: {vehicles} files written {1e3 * t_written:.0f} ms after the upload "
          f"(interval 500 ms); {saver.stats.summary()}")


def end_to_end(burst: int, duration_s: float, instance: int) -> None:
    from pymavlink import mavutil
    from pymavlink.dialects.v20 import common as mavlink2

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "vehicle.params"
        proc = subprocess.Popen([sys.executable, "-u", "-m", "gcs_bridge.cli", "run", "--instance", str(instance),
                                 "--no-zenoh", "--speed", "1", "--duration", str(duration_s),
                                 "--params-file", str(path)], cwd=REPO, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
        assert proc.stdout is not None
        ready = None
        for line in proc.stdout:
            if line.startswith("mavquad ready:"):
                ready = dict(f.split("=", 1) for f in line.split()[2:])
                break
        if ready is None:
            sys.exit("vehicle did not start")
        conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{ready['api']}", source_system=255,
                                          source_component=190, dialect="common")
        names = [p.name.encode() for p in PARAMS]
        t0 = time.perf_counter()
        for k in range(burst):
            p = PARAMS[k % len(PARAMS)]
            conn.mav.param_set_send(int(ready["sysid"]), 1, names[k % len(PARAMS)],
                                    p.minimum if (k // len(PARAMS)) % 2 else p.maximum,
                                    mavlink2.MAV_PARAM_TYPE_REAL32)
        t_send = time.perf_counter() - t0
        out = proc.stdout.read()
        proc.wait(timeout=duration_s * 3 + 30)
        conn.close()
    print(f"end to end: {burst} PARAM_SETs sent in {1e3 * t_send:.0f} ms to a vehicle at 1x for {duration_s:g} s")
    for line in out.splitlines():
        if line.startswith("mavquad run: sim") or "params saves=" in line:
            print("  " + line.removeprefix("mavquad run: "))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=1000)
    ap.add_argument("--burst", type=int, default=5000)
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--instance", type=int, default=639)
    args = ap.parse_args()
    in_process(args.vehicles)
    if args.burst > 0:
        end_to_end(args.burst, args.duration, args.instance)
    return 0


if __name__ == "__main__":
    sys.exit(main())
