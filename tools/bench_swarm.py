"""The swarm on its real-time loop: CPU share, stalls and achieved stream rates.

Runs a real `mavquad swarm` (worker processes, real sockets) for --duration
simulated seconds and listens where its GCS links send (14550 for network 0,
each further network's port), counting frames by vehicle and message from the
MAVLink header alone (no decode, so the listener stays cheap beside the
swarm). Prints the swarm's own summary figures (real-time factor, stalls,
CPU of all workers), the CPU per vehicle, the listener's own CPU and how the
whole machine's CPU was spent meanwhile (user, system, softirq, idle, from
/proc/stat), each stall as a worker told it, and per message the median rate
across vehicles against the rate asked for.

    python tools/bench_swarm.py --count 1000 --rate-cap 10 --duration 60
    python tools/bench_swarm.py --count 250 --duration 30          # PX4's default rates
    python tools/bench_swarm.py --count 200 --profile              # where one worker's time goes

--profile runs one worker's share of the swarm in this process under cProfile
instead (same vehicles, links and rates) and prints the functions that take the
time.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import selectors
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from gcs_bridge.mavlink.layout import addressing  # noqa: E402
from gcs_bridge.mavlink.telemetry import GCS_RATES_HZ, NAME_BY_MSGID  # noqa: E402

SUMMARY = re.compile(r"real-time factor (?P<rtf>[\d.]+), cpu (?P<cpu>\d+)%, stalls (?P<stalls>\d+)")


def frames(data: bytes):
    """(sysid, msgid) of each MAVLink 2 / 1 frame in a datagram, from the header alone."""
    i, n = 0, len(data)
    while i + 8 <= n:
        magic = data[i]
        if magic == 0xFD and i + 12 <= n:
            length, incompat = data[i + 1], data[i + 2]
            yield data[i + 5], data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16
            i += 12 + length + (13 if incompat & 1 else 0)
        elif magic == 0xFE:
            yield data[i + 3], data[i + 5]
            i += 8 + data[i + 1]
        else:
            return


def listen(ports: list[int], seconds: float) -> tuple[Counter, float]:
    """Count (network port, sysid, message) for `seconds` of wall time on each port."""
    sel = selectors.DefaultSelector()
    socks = []
    for port in ports:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
        s.bind(("127.0.0.1", port))
        s.setblocking(False)
        sel.register(s, selectors.EVENT_READ, port)
        socks.append(s)
    counts: Counter = Counter()
    t0 = time.monotonic()
    end = t0 + seconds
    try:
        while time.monotonic() < end:
            for key, _ in sel.select(timeout=0.2):
                for _ in range(256):
                    try:
                        data = key.fileobj.recv(65535)
                    except BlockingIOError:
                        break
                    for sysid, msgid in frames(data):
                        counts[(key.data, sysid, msgid)] += 1
    finally:
        for s in socks:
            s.close()
    return counts, time.monotonic() - t0


def cpu_times() -> list[int]:
    """The machine's CPU time so far, in clock ticks: user, nice, system, idle,
    iowait, irq, softirq, steal (the first line of /proc/stat)."""
    with open("/proc/stat") as f:
        return [int(x) for x in f.readline().split()[1:9]]


def machine_share(before: list[int], after: list[int]) -> dict[str, float]:
    """Each kind of CPU time between two cpu_times(), as % of all of the machine's."""
    d = [b - a for a, b in zip(before, after)]
    total = sum(d) or 1
    names = ("user", "nice", "system", "idle", "iowait", "irq", "softirq", "steal")
    return {name: 100.0 * x / total for name, x in zip(names, d)}


def run(args) -> int:
    instances = range(args.instance_base, args.instance_base + args.count)
    gcs_ports = sorted({addressing(i).gcs_dest for i in instances})
    manifest = Path(tempfile.mkdtemp()) / "manifest.json"
    cmd = [sys.executable, "-u", "-m", "gcs_bridge.cli", "swarm", "--count", str(args.count),
           "--instance-base", str(args.instance_base), "--duration", str(args.duration), "--manifest", str(manifest)]
    if args.workers:
        cmd += ["--workers", str(args.workers)]
    if args.rate_cap:
        cmd += ["--rate-cap", str(args.rate_cap)]
    if not args.zenoh:
        cmd.append("--no-zenoh")
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    lines = []
    try:
        for line in proc.stdout:            # up to the ready line (the swarm bounds its own start)
            lines.append(line.rstrip())
            if line.startswith("mavquad ready:"):
                break
        else:
            print("\n".join(lines))
            return 1
        t_ready = time.monotonic()
        machine0, own0 = cpu_times(), time.process_time()
        counts, listened = listen(gcs_ports, max(1.0, args.duration - 2.0))
        machine = machine_share(machine0, cpu_times())
        listener_cpu = 100.0 * (time.process_time() - own0) / listened
        out, _ = proc.communicate(timeout=args.duration * 3 + 60)
        lines += out.splitlines()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    summary = next((line for line in lines if line.startswith(f"mavquad swarm: {args.count} vehicles on")), "")
    m = SUMMARY.search(summary)
    print(summary)
    if m is None:
        print("\n".join(lines[-20:]))
        return 1
    cpu = float(m["cpu"])
    caps = {name: min(rate, args.rate_cap) if args.rate_cap else rate for name, rate in GCS_RATES_HZ.items()}
    per_msg: dict[str, list[float]] = {}
    for (port, sysid, msgid), n in counts.items():
        name = NAME_BY_MSGID.get(msgid)
        if name in caps:
            per_msg.setdefault(name, []).append(n / listened)
    vehicles_heard = len({(port, sysid) for port, sysid, _ in counts})
    result = {
        "count": args.count, "rate_cap_hz": args.rate_cap, "zenoh": args.zenoh, "duration_s": args.duration,
        "realtime_factor": float(m["rtf"]), "stalls": int(m["stalls"]), "cpu_percent": cpu,
        "cpu_percent_per_vehicle": cpu / args.count, "vehicles_heard_on_gcs": vehicles_heard,
        "gcs_rates_hz": {name: {"median": statistics.median(rates), "asked": caps[name],
                                "vehicles": len(rates)} for name, rates in sorted(per_msg.items())},
        "listened_s": listened, "ready_after_s": t_ready,
        "listener_cpu_percent": listener_cpu, "machine_percent": machine,
        "stall_lines": [line for line in lines if " behind at " in line],
    }
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"vehicles: {args.count}; heard on the GCS port(s) {gcs_ports}: {vehicles_heard}")
    print(f"real-time factor {result['realtime_factor']:.2f}, stalls {result['stalls']}, CPU of all workers "
          f"{cpu:.0f} % of one core = {result['cpu_percent_per_vehicle']:.3f} % per vehicle")
    print(f"this listener: {listener_cpu:.0f} % of one core; the whole machine while it listened: "
          + ", ".join(f"{k} {v:.1f} %" for k, v in machine.items() if v >= 0.05))
    for line in result["stall_lines"]:
        print(f"  {line}")
    print(f"GCS link streams over {listened:.1f} s wall (median across vehicles / asked):")
    for name, r in result["gcs_rates_hz"].items():
        print(f"  {name:<22} {r['median']:6.2f} / {r['asked']:5.2f} Hz  ({r['vehicles']} vehicles)")
    return 0


def profile(args) -> int:
    import cProfile
    import pstats

    from gcs_bridge.swarm.worker import swarm_worker, worker_spec
    from gcs_bridge.mavlink.telemetry import DEFAULT_HOME

    workers = args.workers or os.cpu_count() or 1
    share = list(range(args.instance_base, args.instance_base + args.count // workers))
    spec = worker_spec(worker=0, instances=share, speed=1.0, duration_s=min(args.duration, 20.0),
                       rate_cap_hz=args.rate_cap, seed=0, bind=None, gcs_host="127.0.0.1", home=DEFAULT_HOME,
                       zenoh=None, airframe=None, params=[])
    prof = cProfile.Profile()
    result = prof.runcall(swarm_worker, spec, lambda report: None, lambda: False)
    print(f"one worker of {workers}: {len(share)} vehicles, sim {result['sim_s']:.1f} s in {result['wall_s']:.1f} s "
          f"wall, cpu {100 * result['cpu_s'] / result['wall_s']:.0f} % (under the profiler), stalls {result['stalls']}")
    pstats.Stats(prof).sort_stats("tottime").print_stats(25)
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--count", type=int, default=250)
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--rate-cap", type=float, default=None)
    p.add_argument("--duration", type=float, default=30.0, help="simulated seconds (at 1x)")
    p.add_argument("--instance-base", type=int, default=40)
    p.add_argument("--zenoh", action=argparse.BooleanOptionalAction, default=True, help="the zenoh mirror (default on)")
    p.add_argument("--profile", action="store_true", help="profile one worker's share in this process instead")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    return profile(args) if args.profile else run(args)


if __name__ == "__main__":
    sys.exit(main())
