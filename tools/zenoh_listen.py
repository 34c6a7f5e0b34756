#!/usr/bin/env python3
"""Follow mavquad vehicles on zenoh: a live table, one line per vehicle.

    python tools/zenoh_listen.py                      # vehicle 0's peer, tcp/127.0.0.1:7447
    python tools/zenoh_listen.py --instances 3        # vehicles 0..2 (peers on 7447..7449)
    python tools/zenoh_listen.py --router             # everything behind `mavquad router`
    python tools/zenoh_listen.py --router --swarm     # only the swarm workers' columnar samples
    python tools/zenoh_listen.py --json --count 100   # raw samples, one JSON line each

Needs only eclipse-zenoh (no mavquad import), so it doubles as an example of
subscribing from Python. The callbacks only enqueue; the main thread prints.
Multicast scouting is off: it connects to exactly the endpoints given.
"""

from __future__ import annotations

import argparse
import json
import math
import queue
import sys
import time

import zenoh

PEER_BASE_PORT = 7447
ROUTER_ENDPOINT = "tcp/127.0.0.1:7446"
MAX_SAMPLES_PER_TICK = 100_000   # bound the drain between two refreshes
MESSAGE_WIDTH = 48               # of the vehicle's last statustext, in the table


def session_config(mode: str, connect: list[str]) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("listen/endpoints", "[]")
    if mode == "peer":
        # do not wait at open for vehicles that are not up yet; keep retrying them
        conf.insert_json5("connect/timeout_ms", "-1")
        conf.insert_json5("connect/exit_on_failure", "false")
    return conf


def endpoints(args: argparse.Namespace) -> tuple[str, list[str]]:
    if args.router:
        return "client", [args.router_endpoint]
    if args.connect:
        return args.mode, list(args.connect)
    return args.mode, [f"tcp/127.0.0.1:{PEER_BASE_PORT + i}" for i in range(args.instances)]


class Row:
    """What we know about one vehicle, from its latest samples."""

    def __init__(self) -> None:
        self.alive: bool | None = None
        self.latest: dict[str, dict] = {}
        self.counts: dict[str, int] = {}
        self.last_wall = 0.0
        self.rate_window: list[float] = []   # wall times of attitude samples, last 2 s

    def update(self, topic: str, payload: dict, now: float) -> None:
        self.latest[topic] = payload
        self.counts[topic] = self.counts.get(topic, 0) + 1
        self.last_wall = now
        if topic == "attitude":
            self.rate_window.append(now)
            cut = now - 2.0
            while self.rate_window and self.rate_window[0] < cut:
                self.rate_window.pop(0)

    def line(self, sysid: str, now: float) -> str:
        hb = self.latest.get("heartbeat", {})
        att = self.latest.get("attitude", {})
        pos = self.latest.get("local_position_ned", {})
        bat = self.latest.get("battery", {})
        text = self.latest.get("statustext", {}).get("text", "")
        alive = {True: "up", False: "GONE", None: "?"}[self.alive]
        rate = len(self.rate_window) / 2.0 if self.rate_window else 0.0
        age = now - self.last_wall if self.last_wall else math.inf
        return (
            f"{sysid:>5} {alive:>4} {hb.get('mode', '-'):>8} {_armed(hb):>5} {hb.get('landed_state', '-'):>9} "
            f"{_f(pos.get('x')):>8} {_f(pos.get('y')):>8} {_f(_neg(pos.get('z'))):>7} "
            f"{_deg(att.get('roll')):>6} {_deg(att.get('pitch')):>6} {_deg(att.get('yaw')):>6} "
            f"{_pct(bat.get('battery_remaining')):>5} {rate:>6.1f} {_f(pos.get('time_boot_ms', 0) / 1000.0, 1):>8} "
            f"{_f(age, 1):>5}  {text[:MESSAGE_WIDTH]}"
        )


HEADER = (f"{'id':>5} {'live':>4} {'mode':>8} {'armed':>5} {'landed':>9} {'north_m':>8} {'east_m':>8} "
          f"{'alt_m':>7} {'roll':>6} {'pitch':>6} {'yaw':>6} {'batt':>5} {'att_hz':>6} {'sim_s':>8} {'age_s':>5}  "
          "last message")


def _f(v, digits: int = 2) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def _neg(v):
    return None if v is None else -v


def _deg(v) -> str:
    return "-" if v is None else f"{math.degrees(v):.1f}"


def _pct(v) -> str:
    return "-" if v is None or v < 0 else f"{v}%"


def _armed(hb: dict) -> str:
    return "-" if "armed" not in hb else ("ARMED" if hb["armed"] else "no")


def split_key(key: str) -> tuple[str, str] | None:
    """'<prefix>/<id>/<topic>' -> (id, topic); 'cmd/ack' keeps its two parts;
    '<prefix>/swarm/<worker>/state' -> (worker, 'swarm')."""
    parts = key.split("/")
    if len(parts) >= 4 and parts[-3] == "swarm" and parts[-1] == "state":
        return parts[-2], "swarm"
    if len(parts) >= 4 and parts[-2] == "cmd":
        return parts[-3], "cmd/" + parts[-1]
    if len(parts) >= 3:
        return parts[-2], parts[-1]
    return None


def swarm_rows(doc: dict) -> list[tuple[str, dict[str, dict]]]:
    """A columnar swarm sample -> per vehicle id, payloads shaped like its own keys'
    (heartbeat's armed/mode/landed_state, attitude, and the altitude of local_position_ned)."""
    out = []
    for k, vid in enumerate(doc.get("vehicle_id", [])):
        col = {name: values[k] for name, values in doc.items()}
        t = col["time_boot_ms"]
        out.append((str(vid), {
            "heartbeat": {"armed": col["armed"], "mode": col["mode"], "landed_state": col["landed_state"]},
            "attitude": {"roll": col["roll"], "pitch": col["pitch"], "yaw": col["yaw"], "time_boot_ms": t},
            "local_position_ned": {"z": -col["relative_alt"] / 1000.0, "time_boot_ms": t},
        }))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--prefix", default="mavquad", help="key prefix of the vehicles (default mavquad)")
    ap.add_argument("--key", default=None, help="key expression to follow (default <prefix>/**)")
    ap.add_argument("--swarm", action="store_true",
                    help="follow only <prefix>/swarm/*/state: one columnar sample per worker and period")
    ap.add_argument("--connect", action="append", metavar="EP", help="endpoint to connect to (repeatable)")
    ap.add_argument("--mode", choices=("peer", "client"), default="peer", help="zenoh mode with --connect")
    ap.add_argument("--instances", type=int, default=1, help="without --connect: vehicles 0..N-1 on 7447+i")
    ap.add_argument("--router", action="store_true", help=f"client of `mavquad router` ({ROUTER_ENDPOINT})")
    ap.add_argument("--router-endpoint", default=ROUTER_ENDPOINT, help=argparse.SUPPRESS)
    ap.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    ap.add_argument("--count", type=int, default=None, help="stop after this many samples")
    ap.add_argument("--json", action="store_true", help="print every sample as a JSON line instead of the table")
    ap.add_argument("--interval", type=float, default=0.5, help="table refresh period, s")
    args = ap.parse_args(argv)
    key = args.key or (f"{args.prefix}/swarm/*/state" if args.swarm else f"{args.prefix}/**")

    mode, connect = endpoints(args)
    samples: queue.SimpleQueue = queue.SimpleQueue()
    rows: dict[str, Row] = {}
    received = 0
    tty = sys.stdout.isatty() and not args.json
    end = math.inf if args.duration is None else time.monotonic() + args.duration
    if args.duration is None and args.count is None and not tty:
        print("zenoh_listen: not a terminal; give --duration or --count to bound the run", file=sys.stderr)

    with zenoh.open(session_config(mode, connect)) as session:
        sub = session.declare_subscriber(key, lambda s: samples.put(("data", str(s.key_expr), s.payload.to_bytes())))
        live = session.liveliness().declare_subscriber(
            f"{args.prefix}/*/alive",
            lambda s: samples.put(("alive", str(s.key_expr), s.kind == zenoh.SampleKind.PUT)),
            history=True,
        )
        try:
            if not args.json:
                print(f"zenoh_listen: {mode} -> {', '.join(connect)}; following {key}", flush=True)
            next_draw = time.monotonic()
            while True:
                now = time.monotonic()
                if now >= end or (args.count is not None and received >= args.count):
                    break
                timeout = max(0.0, min(end, next_draw) - now)
                try:
                    item = samples.get(timeout=min(timeout, 0.25))
                except queue.Empty:
                    item = None
                for _ in range(MAX_SAMPLES_PER_TICK):
                    if item is None:
                        break
                    received += _take(item, rows, args.json, time.monotonic())
                    if args.count is not None and received >= args.count:
                        break
                    try:
                        item = samples.get_nowait()
                    except queue.Empty:
                        item = None
                if not args.json and time.monotonic() >= next_draw:
                    _draw(rows, tty)
                    next_draw = time.monotonic() + args.interval
            if not args.json:
                _draw(rows, False)
        finally:
            live.undeclare()
            sub.undeclare()
    return 0


def _take(item: tuple, rows: dict[str, Row], as_json: bool, now: float) -> int:
    kind, key, value = item
    parsed = split_key(key)
    if parsed is None:
        return 0
    sysid, topic = parsed
    if kind == "alive":
        row = rows.setdefault(sysid, Row())
        row.alive = value
        if as_json:
            print(json.dumps({"key": key, "alive": value}), flush=True)
        return 0
    try:
        payload = json.loads(value)
    except ValueError:
        payload = {"raw": value.decode("utf-8", "replace")}
    if as_json:
        print(json.dumps({"key": key, "payload": payload}), flush=True)
    if topic == "swarm" and isinstance(payload, dict):
        for vid, by_topic in swarm_rows(payload):
            row = rows.setdefault(vid, Row())
            for name, part in by_topic.items():
                row.update(name, {**row.latest.get(name, {}), **part}, now)
    elif isinstance(payload, dict):
        rows.setdefault(sysid, Row()).update(topic, payload, now)
    return 1


def _draw(rows: dict[str, Row], tty: bool) -> None:
    now = time.monotonic()
    lines = [HEADER] + [rows[s].line(s, now) for s in sorted(rows, key=lambda s: (len(s), s))]
    if tty:
        sys.stdout.write("\x1b[H\x1b[2J" + "\n".join(lines) + "\n")
    else:
        sys.stdout.write("\n".join(lines) + "\n")
    sys.stdout.flush()


if __name__ == "__main__":
    sys.exit(main())
