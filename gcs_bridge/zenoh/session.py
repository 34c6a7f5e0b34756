"""Zenoh session options: command-line flags -> a validated ZenohOptions -> a
zenoh.Config. No session is opened here.

Defaults (DESIGN.md, "Zenoh mirror"): a peer listening on
tcp/127.0.0.1:(7447 + instance), multicast scouting off everywhere, so a vehicle
is only ever reached by an endpoint someone typed. In client mode the vehicle
listens on nothing and connects to a router, by default the one
``mavquad router`` starts on tcp/127.0.0.1:7446.

Why client mode with a router across machines: zenoh 1.9 and later (checked
with 1.10.2) route between peers only over direct peer-to-peer links; a router
does not relay between two peers that are attached to it but not to each other
(on one host the peers find each other by gossip and connect directly, which
hides the problem until they are on different networks). Clients are always
served through their router.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass

DEFAULT_PREFIX = "mavquad"
PEER_BASE_PORT = 7447          # instance N listens on 7447 + N (zenohd's own default port for N = 0)
ROUTER_DEFAULT_ENDPOINT = "tcp/127.0.0.1:7446"   # `mavquad router`; 7446 is zenoh's UDP scouting port, TCP is free
MODES = ("peer", "client")

# A client tries its router for this long at open, then the mirror retries in the
# background (zenoh.open refuses a client without a reachable router).
CLIENT_OPEN_TIMEOUT_MS = 1000
# A peer does not wait for its connect endpoints at open; zenoh keeps retrying them
# in the background with this back-off.
RETRY = {"period_init_ms": 250, "period_max_ms": 2000, "period_increase_factor": 2}


class ZenohOptionsError(ValueError):
    """A zenoh flag has a value we cannot use (the user's mistake: say which flag)."""


@dataclass(frozen=True, slots=True)
class ZenohOptions:
    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    prefix: str = DEFAULT_PREFIX

    def __post_init__(self) -> None:
        if self.mode not in MODES + ("router",):
            raise ZenohOptionsError(f"--zenoh-mode must be one of {', '.join(MODES)}, not {self.mode!r}")
        if self.mode == "client" and self.listen:
            raise ZenohOptionsError("--zenoh-listen: a zenoh client does not listen; use --zenoh-mode peer")
        if self.mode == "client" and not self.connect:
            raise ZenohOptionsError("--zenoh-mode client needs --zenoh-connect (a router's endpoint)")
        for flag, endpoints in (("--zenoh-listen", self.listen), ("--zenoh-connect", self.connect)):
            for ep in endpoints:
                check_endpoint(ep, flag)
        check_prefix(self.prefix)


def check_endpoint(endpoint: str, flag: str = "endpoint") -> None:
    proto, sep, address = endpoint.partition("/")
    if not sep or not proto or not address:
        raise ZenohOptionsError(f"{flag} {endpoint!r}: expected <proto>/<address>, e.g. tcp/127.0.0.1:7447")


def check_prefix(prefix: str) -> None:
    bad = set("*$?#") & set(prefix)
    if not prefix or prefix.startswith("/") or prefix.endswith("/") or "//" in prefix or bad:
        raise ZenohOptionsError(
            f"--zenoh-prefix {prefix!r}: must be a plain key like 'mavquad' or 'site/a' "
            "(no wildcards, no leading or trailing '/')"
        )


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """The zenoh flags of `mavquad run` (they read --instance from the same parser)."""
    g = parser.add_argument_group("zenoh mirror")
    g.add_argument("--no-zenoh", action="store_true", help="do not start the zenoh mirror")
    g.add_argument(
        "--zenoh-mode", choices=MODES, default="peer",
        help="peer (default: listens for subscribers) or client (attaches to a router)",
    )
    g.add_argument(
        "--zenoh-listen", action="append", default=None, metavar="EP",
        help=f"endpoint to listen on (repeatable); default for a peer tcp/127.0.0.1:({PEER_BASE_PORT}+instance)",
    )
    g.add_argument(
        "--zenoh-connect", action="append", default=None, metavar="EP",
        help=f"endpoint to connect to (repeatable); default for a client {ROUTER_DEFAULT_ENDPOINT} (`mavquad router`)",
    )
    g.add_argument(
        "--zenoh-prefix", default=DEFAULT_PREFIX, metavar="KEY",
        help=f"key prefix: telemetry on <prefix>/<sysid>/... (default {DEFAULT_PREFIX})",
    )


def options_from_args(args: argparse.Namespace, instance: int | None = None) -> ZenohOptions | None:
    """None when --no-zenoh; ZenohOptionsError for a flag we cannot use. The
    instance number comes from ``args.instance`` unless given."""
    if getattr(args, "no_zenoh", False):
        return None
    if instance is None:
        instance = int(getattr(args, "instance", 0) or 0)
    mode = getattr(args, "zenoh_mode", "peer") or "peer"
    listen = tuple(getattr(args, "zenoh_listen", None) or ())
    connect = tuple(getattr(args, "zenoh_connect", None) or ())
    if mode == "peer" and not listen:
        listen = (default_peer_endpoint(instance),)
    if mode == "client" and not connect:
        connect = (ROUTER_DEFAULT_ENDPOINT,)
    return ZenohOptions(mode=mode, listen=listen, connect=connect,
                        prefix=getattr(args, "zenoh_prefix", DEFAULT_PREFIX))


def default_peer_endpoint(instance: int) -> str:
    return f"tcp/127.0.0.1:{PEER_BASE_PORT + instance}"


def session_config(options: ZenohOptions):
    """zenoh.Config for these options (imported lazily: `mavquad paper` never loads zenoh)."""
    import zenoh

    conf = zenoh.Config()
    _insert(conf, "mode", options.mode)
    _insert(conf, "scouting/multicast/enabled", False)
    _insert(conf, "listen/endpoints", list(options.listen))
    _insert(conf, "connect/endpoints", list(options.connect))
    _insert(conf, "connect/retry", RETRY)
    if options.mode == "client":
        _insert(conf, "connect/timeout_ms", CLIENT_OPEN_TIMEOUT_MS)
    else:
        # Peers and routers: open does not wait for endpoints that are not up yet
        # (about 0.5 s), and -1 keeps retrying them in the background for ever
        # (measured with 1.10.2: with 0, a peer tries once and never again).
        _insert(conf, "connect/timeout_ms", -1)
        _insert(conf, "connect/exit_on_failure", False)
    # A listener that cannot bind (port in use) must fail the open, so we can say so.
    _insert(conf, "listen/exit_on_failure", True)
    _insert(conf, "listen/timeout_ms", 0)
    return conf


def _insert(conf, key: str, value) -> None:
    conf.insert_json5(key, json.dumps(value))

