"""The zenoh mirror's protocol core, sans-I/O: key strings, payload bytes and
simulated time in, frozen items out. No session, no thread, no clock, no
vehicle -- the shell (``mirror.py``) moves bytes between zenoh and this class,
and between this class and the vehicles.

One core serves one or many vehicles (a swarm worker's whole batch):

* **telemetry** -- ``deadline()`` and ``on_timer(now, snapshots) -> [Sample]``:
  the streams due at ``now`` (one StreamScheduler for all vehicles, on the API
  link's absolute slots), for the vehicles someone follows, plus the columnar
  swarm sample. ``snapshots[vehicle_id]`` is read only for the vehicles that
  are followed, so the shell can pass a lazy mapping.
* **operator messages** -- ``event_readers()`` names the vehicles whose
  ``statustext`` is followed, ``on_events(vehicle_id, events) -> [Sample]``.
* **commands** -- ``handle(key, payload, now) -> Handled``: a well-formed
  command for one of our vehicles (the shell submits it, then
  ``answer(command, result, now) -> Ack``), or a refusal's final Ack, or
  nothing at all for a key that is not ours (another worker's vehicle, the ack
  key itself). ``command_keys(key_expr)`` expands a wildcard command key to our
  vehicles' keys.
* **status** -- ``status_targets(key_expr)`` and ``status(vehicle_id, snapshot,
  counters) -> Sample``.
* **interest** -- the shell watches ``interest_keys()`` (zenoh matching status)
  and reports every change with ``on_interest(key, matching, now)``. A key
  nobody follows is never encoded.

How interest is told apart per vehicle: a lone vehicle watches each of its
telemetry keys exactly, as the single-vehicle mirror always did. A worker with
many vehicles watches one probe per stream (``<prefix>/*/<stream>``) and one
per vehicle (``<prefix>/<id>/*``): N + 8 matching listeners instead of 8 N
(measured with zenoh 1.10.2: 8000 publishers with matching listeners take
about 5 s and 150 MB to declare, 1000 take 0.2 s). A (vehicle, stream) pair is
encoded when both its probes match. That is exact for the usual subscriptions
(one key, one vehicle's ``*``, one stream's ``*/attitude``, ``**``) and
encodes a little more than needed for a mix of unrelated single keys; what a
subscriber receives is the same either way, since zenoh delivers only what
each subscriber asked for.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol

from gcs_bridge.mavlink import telemetry
from gcs_bridge.zenoh.columns import SwarmStateEncoder
from gcs_bridge.zenoh.commands import ParsedCommand, Rejection, parse_command, request_id_of
from gcs_bridge.zenoh.keys import KeySpace, VehicleIdentity, is_wild, key_matches, parse_vehicle_id
from gcs_bridge.zenoh.payloads import dumps, event_payload, status_payload
from gcs_bridge.zenoh.streams import EVENT_KEY, FOLLOWABLE, STREAMS, zenoh_rates_hz
from vehicle.interface import Command, CommandResult, Event, Result, Snapshot, boot_ms

ENCODING_JSON = "application/json"
DEFAULT_PREFIX = "mavquad"
SWARM_STATE_RATE_HZ = 10.0       # the columnar sample: 10 Hz of simulated time
SWARM_STREAM = "swarm/state"     # its name in the scheduler (not a per-vehicle key)


class Snapshots(Protocol):
    """vehicle id -> its snapshot at ``now``: a dict, or a lazy lookup that takes
    the snapshot only when asked (the core asks only for followed vehicles)."""

    def __getitem__(self, vehicle_id: int) -> Snapshot: ...


# ---- the items ------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Sample:
    """One zenoh put (or a query's reply): where, what, and how it is encoded."""

    key: str
    payload: bytes
    encoding: str = ENCODING_JSON


@dataclass(frozen=True, slots=True)
class VehicleTelemetry:
    """What the core knows of one vehicle: who it is, and the encoder cache it
    shares with the vehicle's MAVLink node (whose ``ctx`` holds its home)."""

    identity: VehicleIdentity
    messages: telemetry.MessageCache


@dataclass(frozen=True, slots=True)
class CommandFor:
    """A well-formed command for one of the core's vehicles: submit it, then answer it."""

    vehicle_id: int
    name: str                        # the key's last chunk: velocity, arm, mode, ...
    command: Command
    request_id: str | int | None = None


@dataclass(frozen=True, slots=True)
class Ack:
    """The one answer to one command: put on ``key``, and the reply to a query on ``reply_key``."""

    key: str                         # <prefix>/<vehicle_id>/cmd/ack
    reply_key: str                   # <prefix>/<vehicle_id>/cmd/<command>
    vehicle: VehicleIdentity
    command: str
    result: Result
    reason: str
    time_boot_ms: int
    request_id: str | int | None = None

    @property
    def accepted(self) -> bool:
        return self.result == Result.ACCEPTED

    @property
    def payload(self) -> bytes:
        body: dict = {
            "command": self.command,
            "accepted": self.accepted,
            "result": self.result.name,
            "reason": self.reason,
            "time_boot_ms": self.time_boot_ms,
            "sysid": self.vehicle.sysid,
            "network": self.vehicle.network,
        }
        if self.request_id is not None:
            body["id"] = self.request_id
        return dumps(body)

    @property
    def sample(self) -> Sample:
        return Sample(self.key, self.payload)

    @property
    def reply(self) -> Sample:
        return Sample(self.reply_key, self.payload)


@dataclass(frozen=True, slots=True)
class Handled:
    """What one incoming command key and payload come to: a ``command`` to submit
    (then ``MirrorCore.answer``), or a refusal's final ``ack``, or neither (the
    key is not one of ours: ignore it, answer nothing)."""

    command: CommandFor | None = None
    ack: Ack | None = None

    def __post_init__(self) -> None:
        if self.command is not None and self.ack is not None:
            raise ValueError("Handled: a command to submit has no ack yet; give one or the other")

    @property
    def ignored(self) -> bool:
        return self.command is None and self.ack is None


class _VehicleCounters:
    """Per vehicle, what the status reply reports under counters.zenoh."""

    __slots__ = ("built", "events", "commands", "commands_accepted", "commands_malformed",
                 "commands_denied", "status_queries")

    def __init__(self) -> None:
        self.built = 0            # telemetry samples handed out
        self.events = 0           # statustext samples handed out
        self.commands = 0
        self.commands_accepted = 0
        self.commands_malformed = 0
        self.commands_denied = 0
        self.status_queries = 0


# ---- the core -------------------------------------------------------------------


class MirrorCore:
    """The mirror's protocol for a fixed list of vehicles (see the module docstring)."""

    def __init__(
        self,
        vehicles: Sequence[VehicleTelemetry],
        *,
        prefix: str = DEFAULT_PREFIX,
        worker: str | None = None,
        rates_hz: Mapping[str, float] | None = None,
        swarm_rate_hz: float = SWARM_STATE_RATE_HZ,
    ) -> None:
        if not vehicles:
            raise ValueError("vehicles: a mirror needs at least one vehicle")
        ids = tuple(v.identity.vehicle_id for v in vehicles)
        if len(set(ids)) != len(ids):
            dup = sorted({i for i in ids if ids.count(i) > 1})
            raise ValueError(f"vehicles: vehicle ids must be unique, {dup} appear more than once")
        self.keys = KeySpace(prefix)
        self.vehicle_ids = ids
        self._vehicles: dict[int, VehicleTelemetry] = {v.identity.vehicle_id: v for v in vehicles}
        chunk = self.keys.vehicle_chunk(ids)
        self.command_selector = f"{prefix}/{chunk}/cmd/*"    # subscriber and queryable
        self.status_selector = f"{prefix}/{chunk}/status"    # queryable
        self.alive_keys = tuple(self.keys.alive(i) for i in ids)
        self.swarm_key = None if worker is None else self.keys.swarm_state(worker)
        self._telemetry_keys = {name: {i: self.keys.telemetry(i, name) for i in ids} for name in FOLLOWABLE}

        # interest: key expression -> what it tells (see the module docstring)
        self._exact: dict[str, str] = {}        # lone vehicle: its key -> stream
        self._stream_probe: dict[str, str] = {}   # <prefix>/*/<stream> -> stream
        self._vehicle_probe: dict[str, int] = {}  # <prefix>/<id>/* -> vehicle id
        if len(ids) == 1:
            self._exact = {self._telemetry_keys[name][ids[0]]: name for name in FOLLOWABLE}
        else:
            self._stream_probe = {f"{prefix}/*/{name}": name for name in FOLLOWABLE}
            self._vehicle_probe = {f"{prefix}/{i}/*": i for i in ids}
        self._matching: dict[str, bool] = dict.fromkeys(self.interest_keys(), False)
        self._followed: dict[str, tuple[int, ...]] = dict.fromkeys(FOLLOWABLE, ())
        self._interest_dirty = False
        self._interest_changed_s = 0.0
        self._events_from_s: dict[int, float] = {}   # vehicle -> events older than this are not published

        rates = zenoh_rates_hz() if rates_hz is None else dict(rates_hz)
        available: dict[str, object] = dict(STREAMS)
        if self.swarm_key is not None:
            rates[SWARM_STREAM] = swarm_rate_hz
            available[SWARM_STREAM] = None
        self._scheduler = telemetry.StreamScheduler(rates, available=available)
        self.swarm_rate_hz = swarm_rate_hz if self.swarm_key is not None else 0.0
        self._swarm_encoder = None if self.swarm_key is None else SwarmStateEncoder(
            [v.identity for v in vehicles], [v.messages.ctx for v in vehicles])
        self._slots = 0                     # telemetry slots per vehicle so far (all streams)
        self._per_vehicle = {i: _VehicleCounters() for i in ids}
        self.counters: dict[str, int] = {   # the mirror's own, whichever vehicle
            "encode_errors": 0,
            "commands_foreign": 0,          # for a vehicle id this mirror does not serve
            "swarm_published": 0,
            "swarm_unsubscribed": 0,
        }
        self.first_error: str | None = None  # the first encoder failure, for the shell to say once

    # ---- what the shell declares ---------------------------------------------------

    def interest_keys(self) -> tuple[str, ...]:
        """Key expressions whose matching status the shell reports with ``on_interest``."""
        keys = (*self._exact, *self._stream_probe, *self._vehicle_probe)
        return keys if self.swarm_key is None else (*keys, self.swarm_key)

    # ---- interest ------------------------------------------------------------------

    def on_interest(self, key: str, matching: bool, now: float) -> None:
        """Zenoh says whether any subscriber matches ``key`` (one of ``interest_keys``)."""
        if key not in self._matching:
            raise ValueError(f"on_interest: {key!r} is not one of this core's interest keys")
        if self._matching[key] != matching:
            self._matching[key] = matching
            self._interest_dirty = True
            self._interest_changed_s = now

    def is_followed(self, vehicle_id: int, stream: str) -> bool:
        self._refresh_interest()
        return vehicle_id in self._followed[stream]

    def _refresh_interest(self) -> None:
        """Rebuild who follows what (after a batch of interest changes: once, O(vehicles))."""
        if not self._interest_dirty:
            return
        self._interest_dirty = False
        m = self._matching
        if self._exact:
            (only,) = self.vehicle_ids
            followed = {name: ((only,) if m[key] else ()) for key, name in self._exact.items()}
        else:
            watched = tuple(i for key, i in self._vehicle_probe.items() if m[key])
            followed = {name: (watched if m[key] else ()) for key, name in self._stream_probe.items()}
        before = set(self._followed[EVENT_KEY])
        for i in followed[EVENT_KEY]:
            if i not in before:    # a new follower of statustext gets what happens from now on
                self._events_from_s[i] = self._interest_changed_s
        self._followed = followed

    # ---- telemetry -----------------------------------------------------------------

    def deadline(self) -> float | None:
        return self._scheduler.deadline()

    def on_timer(self, now: float, snapshots: Snapshots) -> list[Sample]:
        """The samples due at ``now``; ``snapshots[vehicle_id]`` is read only for
        followed vehicles (and for all of them when the swarm sample is followed)."""
        due = self._scheduler.due(now)
        if not due:
            return []
        self._refresh_interest()
        samples: list[Sample] = []
        for name in due:
            if name == SWARM_STREAM:
                self._swarm_sample(snapshots, samples)
                continue
            self._slots += 1
            followed = self._followed[name]
            if not followed:
                continue
            stream = STREAMS[name]
            keys = self._telemetry_keys[name]
            vehicles = self._vehicles
            counters = self._per_vehicle
            for i in followed:
                v = vehicles[i]
                snap = snapshots[i]
                try:
                    payload = stream.build(v.messages.encode(stream.message, snap), snap)
                    payload["sysid"] = v.identity.sysid
                    payload["network"] = v.identity.network
                    samples.append(Sample(keys[i], dumps(payload)))
                except Exception as exc:   # a bug in an encoder: count it, never into the loop
                    self._count_error(keys[i], exc)
                counters[i].built += 1
        return samples

    def _swarm_sample(self, snapshots: Snapshots, out: list[Sample]) -> None:
        assert self.swarm_key is not None and self._swarm_encoder is not None
        if not self._matching[self.swarm_key]:
            self.counters["swarm_unsubscribed"] += 1
            return
        try:
            data = self._swarm_encoder.encode([snapshots[i] for i in self.vehicle_ids])
        except Exception as exc:
            self._count_error(self.swarm_key, exc)
            return
        out.append(Sample(self.swarm_key, data))
        self.counters["swarm_published"] += 1

    def _count_error(self, key: str, exc: Exception) -> None:
        self.counters["encode_errors"] += 1
        if self.first_error is None:
            self.first_error = f"{key}: {type(exc).__name__}: {exc}"

    def event_readers(self) -> tuple[int, ...]:
        """The vehicles whose operator messages someone follows (read their events)."""
        self._refresh_interest()
        return self._followed[EVENT_KEY]

    def on_events(self, vehicle_id: int, events: Iterable[Event]) -> list[Sample]:
        """A vehicle's new events as statustext samples (those from before anyone
        followed its statustext are dropped: a subscriber sees what happens after it came)."""
        v = self._vehicles[vehicle_id]
        since = self._events_from_s.get(vehicle_id, -math.inf)
        key = self._telemetry_keys[EVENT_KEY][vehicle_id]
        out = []
        for e in events:
            if e.time_s + 1e-9 >= since:
                payload = event_payload(e)
                payload["sysid"] = v.identity.sysid
                payload["network"] = v.identity.network
                out.append(Sample(key, dumps(payload)))
        self._per_vehicle[vehicle_id].events += len(out)
        return out

    # ---- commands ------------------------------------------------------------------

    def command_keys(self, key_expr: str) -> tuple[str, ...]:
        """The command keys of our vehicles that ``key_expr`` (a put's key or a
        query's selector, wildcards allowed in front of the command's name) denotes."""
        if not is_wild(key_expr):
            return (key_expr,)
        name = key_expr.rsplit("/", 1)[-1]
        if is_wild(name) or name == "ack":   # a command is always named (and never the ack)
            return ()
        return tuple(k for k in (self.keys.command(i, name) for i in self.vehicle_ids) if key_matches(key_expr, k))

    def handle(self, key: str, payload: bytes, now: float) -> Handled:
        """One command put or query on a concrete key (see ``command_keys``)."""
        parts = self.keys.command_key_parts(key)
        if parts is None:
            return Handled()
        chunk, name = parts
        vehicle_id = parse_vehicle_id(chunk)
        if vehicle_id not in self._vehicles:
            self.counters["commands_foreign"] += 1      # another worker's vehicle answers it
            return Handled()
        if name == "ack" or is_wild(name):
            return Handled()
        counters = self._per_vehicle[vehicle_id]
        counters.commands += 1
        parsed = parse_command(name, payload)
        if isinstance(parsed, Rejection):
            counters.commands_malformed += 1
            unknown = parsed.reason.startswith("unknown command")
            return Handled(ack=self._ack(vehicle_id, name, Result.UNSUPPORTED if unknown else Result.DENIED,
                                         parsed.reason, request_id_of(payload), now))
        assert isinstance(parsed, ParsedCommand)
        return Handled(command=CommandFor(vehicle_id, name, parsed.command, parsed.request_id))

    def answer(self, command: CommandFor, result: CommandResult, now: float) -> Ack:
        """The ack for a command the vehicle has decided."""
        counters = self._per_vehicle[command.vehicle_id]
        if result.accepted:
            counters.commands_accepted += 1
        else:
            counters.commands_denied += 1
        return self._ack(command.vehicle_id, command.name, result.result, result.reason, command.request_id, now)

    def _ack(self, vehicle_id: int, name: str, result: Result, reason: str,
             request_id: str | int | None, now: float) -> Ack:
        return Ack(self.keys.ack(vehicle_id), self.keys.command(vehicle_id, name),
                   self._vehicles[vehicle_id].identity, name, result, reason, boot_ms(now), request_id)

    # ---- status --------------------------------------------------------------------

    def status_targets(self, key_expr: str) -> tuple[int, ...]:
        """Which of our vehicles a status query's selector asks for."""
        if not is_wild(key_expr):
            head, _, tail = key_expr.rpartition("/")
            i = parse_vehicle_id(head.rsplit("/", 1)[-1]) if tail == "status" else None
            return (i,) if i in self._vehicles and self.keys.status(i) == key_expr else ()
        return tuple(i for i in self.vehicle_ids if key_matches(key_expr, self.keys.status(i)))

    def status(self, vehicle_id: int, snapshot: Snapshot, mirror_counters: Mapping[str, int] | None = None) -> Sample:
        """The reply to a status query for one vehicle; ``mirror_counters`` are the
        shell's own (publish errors, dropped commands), reported alongside."""
        c = self._per_vehicle[vehicle_id]
        c.status_queries += 1
        counters = {**self.vehicle_counters(vehicle_id), **self.counters, **(mirror_counters or {})}
        identity = self._vehicles[vehicle_id].identity
        return Sample(self.keys.status(vehicle_id), dumps(status_payload(snapshot, identity, counters)))

    def vehicle_counters(self, vehicle_id: int) -> dict[str, int]:
        c = self._per_vehicle[vehicle_id]
        return {
            "published": c.built + c.events,
            "unsubscribed": self._slots - c.built,   # telemetry slots nobody followed for this vehicle
            "commands": c.commands,
            "commands_accepted": c.commands_accepted,
            "commands_malformed": c.commands_malformed,
            "commands_denied": c.commands_denied,
            "status_queries": c.status_queries,
        }
