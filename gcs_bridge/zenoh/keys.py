"""Who a mirrored vehicle is, and the zenoh keys it uses (sans-I/O: strings in,
strings out; no session).

A swarm numbers its vehicles by instance 0, 1, 2, ... (DESIGN.md, "Swarms").
MAVLink system ids are 8-bit, so vehicle ``i`` flies in MAVLink network
``i // 254`` with sysid ``1 + i % 254``; on zenoh it is vehicle ``1 + i``, one
id for the whole swarm. In network 0 the vehicle id equals the sysid, so a
single vehicle's keys are ``<prefix>/<sysid>/...`` as they always were.

Keys under ``<prefix>/<vehicle_id>/``: one per telemetry stream, ``status``
(queryable), ``alive`` (liveliness token), ``cmd/<name>`` (commands in) and
``cmd/ack``. A worker that mirrors many vehicles also publishes
``<prefix>/swarm/<worker>/state``, one columnar sample for all of them.

:func:`key_matches` answers "is this concrete key inside that key expression"
with zenoh's wildcards (``*`` one chunk, ``**`` any number of chunks, ``$*``
part of a chunk), so the core can tell which of its vehicles a wildcard query
addresses without asking zenoh.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import lru_cache

SYSIDS_PER_NETWORK = 254      # sysid 0 is broadcast and 255 is the ground station's by custom
SWARM_CHUNK = "swarm"         # <prefix>/swarm/<worker>/state: never a vehicle id (those are numbers)
_WILDCARD_CHARS = frozenset("*$?#")


class KeyNameError(ValueError):
    """A prefix, worker name or id we cannot build keys from (our caller's mistake)."""


@dataclass(frozen=True, slots=True)
class VehicleIdentity:
    """One vehicle's names: its zenoh id, and its MAVLink sysid and network."""

    vehicle_id: int   # the key chunk after the prefix; 1 + instance in a swarm
    sysid: int        # MAVLink system id, 1..255
    network: int = 0  # which MAVLink network (set of 254 sysids) the vehicle is in

    def __post_init__(self) -> None:
        for name, value in (("vehicle_id", self.vehicle_id), ("sysid", self.sysid), ("network", self.network)):
            if isinstance(value, bool) or not isinstance(value, int):
                raise KeyNameError(f"{name} must be an integer, got {value!r}")
        if self.vehicle_id < 1:
            raise KeyNameError(f"vehicle_id must be 1 or more, got {self.vehicle_id}")
        if not 1 <= self.sysid <= 255:
            raise KeyNameError(f"sysid must be 1..255, got {self.sysid}")
        if self.network < 0:
            raise KeyNameError(f"network must be 0 or more, got {self.network}")

    @classmethod
    def of_instance(cls, instance: int) -> VehicleIdentity:
        """Vehicle ``instance`` of a swarm: id 1 + instance, network instance // 254,
        sysid 1 + instance % 254."""
        if isinstance(instance, bool) or not isinstance(instance, int) or instance < 0:
            raise KeyNameError(f"instance must be an integer 0 or more, got {instance!r}")
        return cls(vehicle_id=1 + instance, sysid=1 + instance % SYSIDS_PER_NETWORK,
                   network=instance // SYSIDS_PER_NETWORK)


def check_chunk(text: str, what: str) -> str:
    """A single key chunk we can publish under: non-empty, no '/', no wildcard characters."""
    if not isinstance(text, str) or not text or "/" in text or _WILDCARD_CHARS & set(text):
        raise KeyNameError(f"{what} {text!r} must be one plain key chunk (no '/', '*', '$', '?', '#')")
    return text


@dataclass(frozen=True, slots=True)
class KeySpace:
    """Every key of the mirror under one prefix."""

    prefix: str = "mavquad"

    def __post_init__(self) -> None:
        p = self.prefix
        if not p or p.startswith("/") or p.endswith("/") or "//" in p or _WILDCARD_CHARS & set(p):
            raise KeyNameError(f"prefix {p!r} must be a plain key like 'mavquad' or 'site/a'")

    def base(self, vehicle_id: int) -> str:
        return f"{self.prefix}/{vehicle_id}"

    def telemetry(self, vehicle_id: int, stream: str) -> str:
        return f"{self.prefix}/{vehicle_id}/{stream}"

    def status(self, vehicle_id: int) -> str:
        return f"{self.prefix}/{vehicle_id}/status"

    def alive(self, vehicle_id: int) -> str:
        return f"{self.prefix}/{vehicle_id}/alive"

    def command(self, vehicle_id: int, name: str) -> str:
        return f"{self.prefix}/{vehicle_id}/cmd/{name}"

    def ack(self, vehicle_id: int) -> str:
        return f"{self.prefix}/{vehicle_id}/cmd/ack"

    def swarm_state(self, worker: str) -> str:
        return f"{self.prefix}/{SWARM_CHUNK}/{check_chunk(worker, 'worker name')}/state"

    def vehicle_chunk(self, vehicle_ids: tuple[int, ...]) -> str:
        """The id itself for one vehicle, ``*`` for several: one declaration per
        worker instead of one per vehicle, and a lone vehicle keeps exactly the
        subscriptions it always had."""
        return str(vehicle_ids[0]) if len(vehicle_ids) == 1 else "*"

    def command_key_parts(self, key: str) -> tuple[str, str] | None:
        """``<prefix>/<chunk>/cmd/<name>`` -> (chunk, name); None for any other shape."""
        head = self.prefix + "/"
        if not key.startswith(head):
            return None
        parts = key[len(head):].split("/")
        if len(parts) != 3 or parts[1] != "cmd":
            return None
        return parts[0], parts[2]


def is_wild(key_expr: str) -> bool:
    return "*" in key_expr or "$" in key_expr


def parse_vehicle_id(chunk: str) -> int | None:
    """A key chunk as a vehicle id: plain decimal digits, no sign, no leading zero."""
    if not chunk.isascii() or not chunk.isdigit() or (len(chunk) > 1 and chunk[0] == "0"):
        return None
    return int(chunk)


def key_matches(key_expr: str, key: str) -> bool:
    """Whether the concrete ``key`` is one of the keys ``key_expr`` denotes (zenoh's
    ``*``, ``**`` and ``$*``; a chunk starting with ``@`` is matched only literally,
    as zenoh does)."""
    return _match(tuple(key_expr.split("/")), tuple(key.split("/")))


@lru_cache(maxsize=4096)
def _match(pattern: tuple[str, ...], key: tuple[str, ...]) -> bool:
    if not pattern:
        return not key
    head, rest = pattern[0], pattern[1:]
    if head == "**":
        # zero chunks, or one more (never a verbatim '@' chunk)
        return _match(rest, key) or (bool(key) and not key[0].startswith("@") and _match(pattern, key[1:]))
    if not key:
        return False
    return _chunk_matches(head, key[0]) and _match(rest, key[1:])


def _chunk_matches(pattern: str, chunk: str) -> bool:
    if pattern == chunk:
        return True
    if chunk.startswith("@") or pattern.startswith("@"):
        return False
    if pattern == "*":
        return True
    if "$*" in pattern:
        return _chunk_regex(pattern).fullmatch(chunk) is not None
    return False


@lru_cache(maxsize=256)
def _chunk_regex(pattern: str) -> re.Pattern[str]:
    return re.compile(".*".join(re.escape(part) for part in pattern.split("$*")), re.DOTALL)
