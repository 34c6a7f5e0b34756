"""What a swarm worker's telemetry costs, four ways side by side in one run.

A fleet of --count vehicles on a real MAVLink bridge (real sockets on
loopback, the swarm layout's ports from --instance-base, every destination
bound here and drained outside the timing) is stepped for --duration
simulated seconds, and only the bridge's ``on_timer`` is timed, in CPU time
of this thread: what the streams cost to encode, frame and send (the
per-vehicle paths' Snapshots included). The ways:

  before     pymavlink's pack, one sendto per frame (the code before bundling)
  bundled    pymavlink's pack, one datagram per link and instant
  framed     our framing (framing.Framer), bundled: the per-vehicle path today
  batch      the whole fleet's streams at once (fleet_streams), bundled

The ways take turns, --rounds times each, so drift on a busy machine hits all
of them alike; the table shows the median of the rounds and their spread
(min..max). Figures: microseconds per message sent, and the share of one
core per vehicle at 1x (telemetry only; the physics is not timed).

    python tools/bench_telemetry.py                                  # 250 vehicles, PX4's default rates
    python tools/bench_telemetry.py --count 500 --rate-cap 10
    python tools/bench_telemetry.py --count 50 --ways framed,batch   # where batching starts to pay

The first two ways patch the bridge for the measurement only (pymavlink's pack
on the link, no bundling) and restore it.
"""

from __future__ import annotations

import argparse
import contextlib
import socket
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from gcs_bridge.mavlink import link as link_module  # noqa: E402
from gcs_bridge.mavlink.layout import addressing  # noqa: E402
from gcs_bridge.mavlink.link import MavlinkBridge, SwarmMember, UdpLink, ensure_open_file_limit  # noqa: E402
from vehicle.fleet import Fleet  # noqa: E402

WAYS = ("before", "bundled", "framed", "batch")
DRAIN_EVERY_S = 0.02        # simulated seconds between drains of the listening sockets


def _pymavlink_pack(self: UdpLink, msg) -> bytes:
    """UdpLink.pack as it was: pymavlink's pack with the link's MAVLink object."""
    mav = self._mav
    mav.seq = self.framer.seq
    frame = msg.pack(mav)
    self.framer.seq = (mav.seq + 1) & 0xFF
    self.counters.frames_out += 1
    if self._tlog is not None:
        self._tlog.write(frame, self._wall_clock())
    return frame


@contextlib.contextmanager
def way(name: str):
    """The bridge as it sends in way ``name`` (patched back afterwards)."""
    pack, bundles = UdpLink.pack, link_module.bundles
    try:
        if name in ("before", "bundled"):
            UdpLink.pack = _pymavlink_pack
        if name == "before":
            link_module.bundles = lambda pieces, limit=link_module.MAX_BUNDLE_BYTES: pieces
        yield
    finally:
        UdpLink.pack, link_module.bundles = pack, bundles


def listeners(instances: range) -> list[socket.socket]:
    ports = sorted({addressing(i).api_dest for i in instances} | {addressing(i).gcs_dest for i in instances})
    out = []
    for port in ports:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        with contextlib.suppress(OSError):
            s.setsockopt(socket.SOL_SOCKET, getattr(socket, "SO_RCVBUFFORCE", socket.SO_RCVBUF), 16 << 20)
        s.bind(("127.0.0.1", port))
        s.setblocking(False)
        out.append(s)
    return out


def drain(socks: list[socket.socket]) -> int:
    n = 0
    for s in socks:
        for _ in range(100_000):
            try:
                s.recv(65535)
            except BlockingIOError:
                break
            n += 1
    return n


def measure(name: str, args, instances: range, socks: list[socket.socket]) -> dict[str, float]:
    """One round of one way: CPU seconds in on_timer, frames sent, datagrams received."""
    fleet = Fleet(args.count, seeds=list(instances))
    members = [SwarmMember.for_instance(fleet.vehicle(k), i) for k, i in enumerate(instances)]
    with way(name):
        bridge = MavlinkBridge.open_swarm(members, rate_cap_hz=args.rate_cap, batch=(name == "batch"))
        try:
            cpu = 0.0
            received = 0
            steps = round(args.duration / fleet.dt_s)
            next_drain = 0.0
            clock = time.thread_time
            for _ in range(steps):
                fleet.step()
                d = bridge.deadline()
                if d is not None and d <= fleet.time_s + 1e-12:
                    t0 = clock()
                    bridge.on_timer(fleet)
                    cpu += clock() - t0
                if fleet.time_s >= next_drain:
                    received += drain(socks)
                    next_drain = fleet.time_s + DRAIN_EVERY_S
            received += drain(socks)
            totals = bridge.totals()
            datagrams = sum(lk.counters.datagrams_out for e in bridge.endpoints for lk in e.links.values())
        finally:
            bridge.close()
    return {"cpu_s": cpu, "frames": totals["out"], "datagrams": datagrams, "received": received,
            "send_errors": totals["send_errors"]}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--count", type=int, default=250)
    p.add_argument("--duration", type=float, default=4.0, help="simulated seconds per round")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--rate-cap", type=float, default=None)
    p.add_argument("--instance-base", type=int, default=2540, help="network 10 by default: binds no PX4 port")
    p.add_argument("--ways", default=",".join(WAYS), help=f"comma-separated subset of {','.join(WAYS)}")
    args = p.parse_args()
    ways = [w for w in args.ways.split(",") if w]
    unknown = set(ways) - set(WAYS)
    if unknown:
        p.error(f"unknown ways {sorted(unknown)}; choose from {','.join(WAYS)}")
    instances = range(args.instance_base, args.instance_base + args.count)
    ensure_open_file_limit(4 * args.count + 16)
    socks = listeners(instances)
    results: dict[str, list[dict[str, float]]] = {w: [] for w in ways}
    try:
        for r in range(args.rounds):
            for w in ways:
                results[w].append(measure(w, args, instances, socks))
                print(f"round {r + 1}/{args.rounds} {w}: {results[w][-1]['cpu_s']:.3f} s cpu", file=sys.stderr)
    finally:
        for s in socks:
            s.close()
    rates = "PX4's default rates" if args.rate_cap is None else f"rates capped at {args.rate_cap:g} Hz"
    print(f"{args.count} vehicles, {rates}, {args.duration:g} s simulated per round, {args.rounds} rounds "
          "(median, min..max); bridge on_timer only, CPU time")
    print(f"{'way':<9} {'us/message':>22} {'% core/vehicle':>24} {'frames/s/veh':>13} {'datagrams/s/veh':>16}")
    base = None
    for w in ways:
        rs = results[w]
        per_msg = [1e6 * r["cpu_s"] / max(1, r["frames"]) for r in rs]
        per_veh = [100.0 * r["cpu_s"] / args.duration / args.count for r in rs]
        frames = statistics.median(r["frames"] for r in rs) / args.duration / args.count
        grams = statistics.median(r["datagrams"] for r in rs) / args.duration / args.count
        med = statistics.median(per_veh)
        base = med if base is None else base
        ratio = f"x{base / med:.1f}" if med > 0 else ""
        print(f"{w:<9} {statistics.median(per_msg):7.2f} ({min(per_msg):5.2f}..{max(per_msg):5.2f})"
              f" {med:8.4f} ({min(per_veh):.4f}..{max(per_veh):.4f}) {frames:13.1f} {grams:16.1f}   {ratio}")
    errors = sum(r["send_errors"] for rs in results.values() for r in rs)
    if errors:
        print(f"send errors: {errors} (full socket buffers?)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
