"""`mavquad router`: a zenoh router in this process, where vehicles and ground
tools in client mode meet.

There is no zenohd binary to install here, and none is needed: a Python session
opened in router mode is a full zenoh router. The default endpoint is
tcp/127.0.0.1:7446, next to the vehicles' own peer ports (7447 + instance), and
it is what ``mavquad run --zenoh-mode client`` and the tools connect to when not
told otherwise. For several machines, listen on an address the others can
reach (``--listen tcp/0.0.0.0:7446``) and join other routers with ``--connect``.
Multicast scouting stays off: routers are found by the endpoints you give.
"""

from __future__ import annotations

import argparse
import queue
import signal
import sys
import threading
import time

from gcs_bridge.zenoh.session import ROUTER_DEFAULT_ENDPOINT, ZenohOptions, ZenohOptionsError

TICK_S = 0.2   # how often the main thread wakes to print connection changes


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "router",
        help="run a zenoh router (vehicles and tools in client mode meet here)",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("--listen", action="append", default=None, metavar="EP",
                   help=f"endpoint to listen on, repeatable (default {ROUTER_DEFAULT_ENDPOINT})")
    p.add_argument("--connect", action="append", default=None, metavar="EP",
                   help="another router to join, repeatable")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: until SIGINT/SIGTERM)")
    p.add_argument("--quiet", action="store_true", help="do not print clients and peers coming and going")
    p.set_defaults(func=run_router)


def run_router(args: argparse.Namespace) -> int:
    import zenoh

    from gcs_bridge.zenoh.session import session_config

    try:
        options = ZenohOptions(mode="router", listen=tuple(args.listen or (ROUTER_DEFAULT_ENDPOINT,)),
                               connect=tuple(args.connect or ()))
    except ZenohOptionsError as exc:
        print(f"mavquad router: {exc}", file=sys.stderr)
        return 2

    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    events: queue.SimpleQueue = queue.SimpleQueue()
    try:
        try:
            session = zenoh.open(session_config(options))
        except zenoh.ZError as exc:
            cause = str(exc).splitlines()[0].split(" at /", 1)[0]
            print(f"mavquad router: cannot start: {cause}", file=sys.stderr, flush=True)
            return 1
        try:
            listener = None if args.quiet else session.info.declare_transport_events_listener(
                lambda ev: events.put(ev), history=False)
            joined = f", joining {', '.join(options.connect)}" if options.connect else ""
            print(f"mavquad router: listening on {', '.join(options.listen)}{joined} "
                  f"(zenoh router {session.zid()}); Ctrl-C to stop", flush=True)
            end = None if args.duration is None else time.monotonic() + args.duration
            while not stop.wait(TICK_S):
                _print_events(events, session)
                if end is not None and time.monotonic() >= end:
                    break
            if listener is not None:
                listener.undeclare()
        finally:
            session.close()
        print("mavquad router: stopped", flush=True)
        return 0
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _print_events(events: queue.SimpleQueue, session) -> None:
    import zenoh

    for _ in range(1000):
        try:
            ev = events.get_nowait()
        except queue.Empty:
            return
        t = ev.transport
        verb = "connected" if ev.kind == zenoh.SampleKind.PUT else "left"
        count = len(session.info.transports())
        print(f"mavquad router: {str(t.whatami).lower()} {str(t.zid)[:8]} {verb} ({count} attached)", flush=True)
