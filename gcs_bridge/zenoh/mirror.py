"""The zenoh mirror: one runtime Port and one zenoh session for one vehicle or a
whole swarm worker's vehicles. A thin shell around ``core.MirrorCore``: it only
moves bytes between zenoh and the core, and between the core and the vehicles.

Keys (``<prefix>`` is ``mavquad`` by default; ``<id>`` is the vehicle id,
1 + instance, which is the sysid in MAVLink network 0):

=============================  ================================================
<prefix>/<id>/<stream>         telemetry, see ``streams.py`` (heartbeat,
                               attitude, ..., statustext)
<prefix>/<id>/status           queryable: the latest full snapshot
<prefix>/<id>/alive            liveliness token while the vehicle runs
<prefix>/<id>/cmd/<name>       commands in (put, or get with a payload), see
                               ``commands.py``
<prefix>/<id>/cmd/ack          one ack per command
<prefix>/swarm/<worker>/state  a worker's columnar sample of all its vehicles
                               (``columns.py``), when given a worker name
=============================  ================================================

A worker with many vehicles declares one command subscriber, one command
queryable and one status queryable on ``<prefix>/*/...`` and ignores the keys
of vehicles it does not serve (another worker answers those); a lone vehicle
declares them on its own id, as it always did.

Threads: zenoh runs callbacks on its own threads. Those callbacks never call
zenoh: they only put a small frozen item onto a queue.SimpleQueue (a query is
kept in the item until the loop answers it; one that is refused is simply
released, which finalises it with no reply). Everything else -- the core,
vehicle.submit, acks, status replies, publishing, declaring publishers --
happens in the loop thread, inside ``poll`` and ``on_timer``. Telemetry uses
congestion control DROP: a slow subscriber loses samples, it never stalls the
loop. A key that no subscriber matches costs nothing: the core builds samples
only for keys someone follows.

Failure is not fatal: if the session cannot start (a busy port), the vehicles
fly on without zenoh and say so once; a client whose router is not up yet
keeps retrying in one background thread; a lost router is reported once and
zenoh reconnects by itself.
"""

from __future__ import annotations

import argparse
import atexit
import queue
import threading
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

from gcs_bridge.mavlink import telemetry
from gcs_bridge.zenoh.core import SWARM_STATE_RATE_HZ, MirrorCore, Sample, VehicleTelemetry
from gcs_bridge.zenoh.keys import VehicleIdentity
from gcs_bridge.zenoh.session import (
    ZenohOptions,
    ZenohOptionsError,
    add_zenoh_arguments,
    options_from_args,
    session_config,
)
from gcs_bridge.zenoh.streams import STREAMS, zenoh_rates_hz
from vehicle.interface import Command, CommandResult, Event, Result, Snapshot

__all__ = ["MirroredVehicle", "ZenohMirror", "add_zenoh_arguments", "make_zenoh_port", "STREAMS", "zenoh_rates_hz"]

MAX_QUEUED = 1000            # callbacks refuse (and count) input beyond this backlog ...
MAX_QUEUED_PER_VEHICLE = 16  # ... plus this many per vehicle of the mirror
MAX_HANDLED_PER_POLL = 64    # a flood cannot keep poll() from returning to the loop ...
HANDLED_PER_POLL_PER_VEHICLE = 4   # ... but a swarm's commands are many: this many more per vehicle
DECLARE_PER_TIMER = 32       # publishers declared per on_timer at most; the rest put through the session
CLIENT_RETRY_S = 1.0         # between attempts to open a client session whose router is down
CLIENT_MAX_ATTEMPTS = 7200   # about two to four hours of retrying, then give up and say so
CLOSE_JOIN_S = 3.0           # wait at most this long for the opener thread at close

Log = Callable[[str], None]


def _default_log(text: str) -> None:
    print(text, flush=True)


class MirrorableVehicle(Protocol):
    """What the mirror needs of a vehicle (vehicle.sim.Vehicle, or one of a batch)."""

    def snapshot(self) -> Snapshot: ...

    def submit(self, command: Command) -> CommandResult: ...

    def events_since(self, cursor: int) -> tuple[list[Event], int]: ...


class SimClock(Protocol):
    """What the Port methods read of the runtime's ``sim`` argument."""

    @property
    def time_s(self) -> float: ...


@dataclass(frozen=True, slots=True)
class MirroredVehicle:
    """One vehicle of the mirror: who it is, the vehicle itself, and the encoder
    cache it shares with its MAVLink node (None: the mirror makes its own, with
    the default home)."""

    identity: VehicleIdentity
    vehicle: MirrorableVehicle
    messages: telemetry.MessageCache | None = None


# ---- what the zenoh threads hand to the loop thread ---------------------------------


@dataclass(frozen=True, slots=True)
class _CommandIn:
    key: str
    payload: bytes
    query: Any = None            # a zenoh Query when the command came as a get


@dataclass(frozen=True, slots=True)
class _StatusQuery:
    key_expr: str
    query: Any


@dataclass(frozen=True, slots=True)
class _InterestIn:
    key: str
    matching: bool


@dataclass(frozen=True, slots=True)
class _TransportIn:
    opened: bool
    whatami: str
    zid: str


@dataclass(slots=True)
class _Declared:
    """A session and everything declared on it (built by whichever thread opened it)."""

    session: Any
    publishers: dict[str, Any] = field(default_factory=dict)
    entities: list[Any] = field(default_factory=list)   # listeners, subscribers, queryables, tokens


@dataclass(frozen=True, slots=True)
class _SessionReady:
    declared: _Declared


class _Snapshots:
    """vehicle id -> snapshot, taken only when the core asks (it asks only for followed vehicles)."""

    __slots__ = ("_vehicles", "_taken")

    def __init__(self, vehicles: dict[int, MirrorableVehicle]) -> None:
        self._vehicles = vehicles
        self._taken: dict[int, Snapshot] = {}

    def __getitem__(self, vehicle_id: int) -> Snapshot:
        snap = self._taken.get(vehicle_id)
        if snap is None:
            snap = self._taken[vehicle_id] = self._vehicles[vehicle_id].snapshot()
        return snap


class ZenohMirror:
    """A runtime Port (deadline / on_timer / poll / close) for a list of vehicles,
    on one zenoh session. ``worker`` names the swarm sample's key
    (``<prefix>/swarm/<worker>/state``); None publishes none."""

    def __init__(
        self,
        options: ZenohOptions,
        vehicles: Sequence[MirroredVehicle],
        *,
        worker: str | None = None,
        rates_hz: dict[str, float] | None = None,
        swarm_rate_hz: float = SWARM_STATE_RATE_HZ,
        log: Log = _default_log,
    ) -> None:
        self.options = options
        described = [
            VehicleTelemetry(v.identity, v.messages or telemetry.MessageCache(
                telemetry.TelemetryContext(sysid=v.identity.sysid)))
            for v in vehicles
        ]
        self.core = MirrorCore(described, prefix=options.prefix, worker=worker,
                               rates_hz=rates_hz, swarm_rate_hz=swarm_rate_hz)
        self._vehicles: dict[int, MirrorableVehicle] = {v.identity.vehicle_id: v.vehicle for v in vehicles}
        self._cursors: dict[int, int] = {}   # per vehicle, where the mirror is in its event log
        self._log = log
        n = len(vehicles)
        self._max_queued = MAX_QUEUED + MAX_QUEUED_PER_VEHICLE * n
        self._per_poll = MAX_HANDLED_PER_POLL + HANDLED_PER_POLL_PER_VEHICLE * (n - 1)
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._declared: _Declared | None = None
        self._encodings: dict[str, Any] = {}
        self._routers: set[str] = set()
        self._router_lost_said = False
        self._error_said = False
        self._closed = False
        self._stop = threading.Event()
        self._opener: threading.Thread | None = None
        self.shell_counters: dict[str, int] = {"publish_errors": 0, "commands_dropped": 0}

    @property
    def counters(self) -> dict[str, int]:
        """The mirror's own counts (the per-vehicle ones are in each status reply)."""
        return {**self.core.counters, **self.shell_counters}

    # ---- life cycle ------------------------------------------------------------

    def start(self) -> bool:
        """Open the session. False if zenoh cannot run at all (the vehicles fly on without it)."""
        import zenoh

        try:
            session = zenoh.open(session_config(self.options))
        except zenoh.ZError as exc:
            if self.options.mode == "client" and "Unable to connect" in str(exc):
                where = ", ".join(self.options.connect)
                self._log(f"zenoh: no router reachable at {where}; flying on, retrying every "
                          f"{CLIENT_RETRY_S:.0f} s in the background")
                self._opener = threading.Thread(target=self._open_in_background, name="zenoh-open", daemon=True)
                self._opener.start()
                atexit.register(self.close)
                return True
            self._log(f"zenoh: cannot start ({_first_line(exc)}); the vehicle flies on without zenoh")
            return False
        atexit.register(self.close)   # a live callback subscriber at interpreter exit hangs the process
        self._adopt(self._declare(session))
        return True

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._opener is not None:
            self._opener.join(CLOSE_JOIN_S)
        if self._declared is not None:
            _undeclare(self._declared)
            self._declared = None
        self._drain_at_close()
        try:
            atexit.unregister(self.close)
        except Exception:  # pragma: no cover - interpreter shutting down
            pass

    @property
    def connected(self) -> bool:
        return self._declared is not None

    @property
    def session(self) -> Any:
        """The zenoh session once open (None before, or without zenoh); for tools and benchmarks."""
        return None if self._declared is None else self._declared.session

    # ---- Port ------------------------------------------------------------------

    def deadline(self) -> float | None:
        return self.core.deadline()

    def on_timer(self, sim: SimClock) -> None:
        core = self.core
        samples = core.on_timer(sim.time_s, _Snapshots(self._vehicles))
        for i in core.event_readers():
            events, self._cursors[i] = self._vehicles[i].events_since(self._cursors.get(i, 0))
            if events:
                samples += core.on_events(i, events)
        if core.first_error is not None and not self._error_said:
            self._error_said = True
            self._log(f"zenoh: building a sample failed ({core.first_error}); counting further failures")
        if samples and self._declared is not None:
            # Put the burst back to back, after building it all, so that zenoh
            # batches most of it (measured: its tx thread wakes about twice per
            # burst of 3 or 4 samples, not once per sample).
            self._put_all(samples)

    def poll(self, sim: SimClock, timeout_s: float) -> bool:
        if timeout_s <= 0 and self._queue.empty():   # the usual case, several times per wake-up: no exception
            return False
        try:
            item = self._queue.get(timeout=timeout_s) if timeout_s > 0 else self._queue.get_nowait()
        except queue.Empty:
            return False
        for _ in range(self._per_poll):
            self._handle(sim, item)
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                break
        return True

    # ---- loop thread -----------------------------------------------------------

    def _put_all(self, samples: list[Sample]) -> None:
        import zenoh

        declared = self._declared
        assert declared is not None
        publishers = declared.publishers
        budget = DECLARE_PER_TIMER
        errors = 0
        for s in samples:
            try:
                pub = publishers.get(s.key)
                if pub is None and budget > 0:
                    budget -= 1
                    pub = publishers[s.key] = declared.session.declare_publisher(
                        s.key, encoding=self._encoding(s.encoding), congestion_control=zenoh.CongestionControl.DROP)
                if pub is not None:
                    pub.put(s.payload)
                else:
                    declared.session.put(s.key, s.payload, encoding=self._encoding(s.encoding),
                                         congestion_control=zenoh.CongestionControl.DROP)
            except Exception as exc:   # a closed session: never into the loop
                errors += 1
                if self.shell_counters["publish_errors"] + errors == 1:
                    self._log(f"zenoh: publishing {s.key} failed ({_first_line(exc)}); counting further failures")
        self.shell_counters["publish_errors"] += errors

    def _encoding(self, name: str) -> Any:
        enc = self._encodings.get(name)
        if enc is None:
            import zenoh

            enc = self._encodings[name] = zenoh.Encoding(name)
        return enc

    def _reply(self, query: Any, sample: Sample) -> None:
        try:
            query.reply(sample.key, sample.payload, encoding=self._encoding(sample.encoding))
        except Exception:
            self.shell_counters["publish_errors"] += 1

    def _handle(self, sim: SimClock, item: object) -> None:
        if isinstance(item, _InterestIn):
            self.core.on_interest(item.key, item.matching, sim.time_s)
        elif isinstance(item, _CommandIn):
            try:
                for key in self.core.command_keys(item.key):
                    self._handle_command(sim, key, item)
            finally:
                if item.query is not None:
                    _quietly(item.query.drop)
        elif isinstance(item, _StatusQuery):
            try:
                for i in self.core.status_targets(item.key_expr):
                    self._reply(item.query, self.core.status(i, self._vehicles[i].snapshot(), self.shell_counters))
            finally:
                _quietly(item.query.drop)
        elif isinstance(item, _TransportIn):
            self._handle_transport(item)
        elif isinstance(item, _SessionReady):
            if self._closed:
                _undeclare(item.declared)
            else:
                self._log("zenoh: router reached; mirror running")
                self._adopt(item.declared)

    def _handle_command(self, sim: SimClock, key: str, item: _CommandIn) -> None:
        now = sim.time_s
        handled = self.core.handle(key, item.payload, now)
        if handled.command is not None:
            cmd = handled.command
            try:
                result = self._vehicles[cmd.vehicle_id].submit(cmd.command)
            except Exception as exc:   # the vehicle's bug must not stop the loop; report it
                result = CommandResult(Result.FAILED, f"internal error: {_first_line(exc)}")
                self._log("zenoh: vehicle.submit raised:\n" + traceback.format_exc())
            ack = self.core.answer(cmd, result, now)
        elif handled.ack is not None:
            ack = handled.ack
        else:
            return
        if self._declared is not None:
            self._put_all([ack.sample])
        if item.query is not None:
            self._reply(item.query, ack.reply)

    def _handle_transport(self, item: _TransportIn) -> None:
        if item.whatami != "router":
            return
        if item.opened:
            self._routers.add(item.zid)
            if self._router_lost_said:
                self._log(f"zenoh: router {item.zid[:8]} connected again; telemetry flows")
                self._router_lost_said = False
        else:
            self._routers.discard(item.zid)
            if not self._routers and not self._router_lost_said:
                self._log("zenoh: lost the router; the vehicle flies on (MAVLink unaffected), zenoh reconnects by itself")
                self._router_lost_said = True

    def _adopt(self, declared: _Declared) -> None:
        self._declared = declared
        core = self.core
        ids = core.vehicle_ids
        how = "listening on " + ", ".join(self.options.listen) if self.options.listen else ""
        if self.options.connect:
            how += ("; " if how else "") + "connecting to " + ", ".join(self.options.connect)
        if len(ids) == 1:
            what = f"keys {core.keys.base(ids[0])}/** (status, alive, cmd/*)"
        else:
            what = (f"keys {core.keys.prefix}/<id>/** for {len(ids)} vehicles (ids {ids[0]}..{ids[-1]}; "
                    "status, alive, cmd/*)")
        if core.swarm_key is not None:
            what += f", swarm state on {core.swarm_key} at {core.swarm_rate_hz:g} Hz"
        self._log(f"zenoh: {self.options.mode} {how}; {what}")

    # ---- the thread that opens the session (start, or the background opener) ----

    def _declare(self, session: Any) -> _Declared:
        """Declare everything on a fresh session. Runs in the thread that opened it,
        so that a thousand vehicles' declarations never hold up the loop."""
        import zenoh

        declared = _Declared(session)
        core = self.core
        enc = zenoh.Encoding.APPLICATION_JSON
        drop = zenoh.CongestionControl.DROP
        put = self._queue.put
        try:
            for key in core.interest_keys():
                pub = session.declare_publisher(key, encoding=enc, congestion_control=drop)
                declared.publishers[key] = pub   # a probe (wildcard key) is never put on
                declared.entities.append(pub.declare_matching_listener(_on_matching(put, key)))
                put(_InterestIn(key, pub.matching_status.matching))   # read after declaring: no change is missed
            declared.entities.append(session.declare_subscriber(
                core.command_selector, self._on_command_sample, allowed_origin=zenoh.Locality.REMOTE))
            declared.entities.append(session.declare_queryable(core.command_selector, self._on_command_query))
            declared.entities.append(session.declare_queryable(core.status_selector, self._on_status_query))
            declared.entities.append(session.info.declare_transport_events_listener(self._on_transport_event,
                                                                                    history=True))
            liveliness = session.liveliness()
            declared.entities.extend(liveliness.declare_token(key) for key in core.alive_keys)
        except Exception:
            _undeclare(declared)
            raise
        return declared

    def _open_in_background(self) -> None:
        import zenoh

        for _ in range(CLIENT_MAX_ATTEMPTS):
            if self._stop.wait(CLIENT_RETRY_S):
                return
            try:
                session = zenoh.open(session_config(self.options))
            except zenoh.ZError as exc:
                if "Unable to connect" in str(exc):
                    continue
                self._log(f"zenoh: cannot start ({_first_line(exc)}); the vehicle flies on without zenoh")
                return
            try:
                declared = self._declare(session)
            except Exception as exc:
                self._log(f"zenoh: cannot declare the mirror's keys ({_first_line(exc)}); flying on without zenoh")
                return
            self._queue.put(_SessionReady(declared))
            return
        self._log(f"zenoh: gave up reaching a router after {CLIENT_MAX_ATTEMPTS} attempts")

    def _drain_at_close(self) -> None:
        for _ in range(self._max_queued + 8):
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return
            if isinstance(item, _SessionReady):
                _undeclare(item.declared)
            elif isinstance(item, (_CommandIn, _StatusQuery)) and item.query is not None:
                _quietly(item.query.drop)

    # ---- zenoh threads: enqueue only, never call zenoh ---------------------------

    def _backlogged(self) -> bool:
        if self._queue.qsize() >= self._max_queued:
            self.shell_counters["commands_dropped"] += 1
            return True
        return False

    def _on_command_sample(self, sample: Any) -> None:
        key = str(sample.key_expr)
        if key.endswith("/ack") or self._backlogged():   # acks (ours, or another worker's) are not commands
            return
        self._queue.put(_CommandIn(key, sample.payload.to_bytes()))

    def _on_command_query(self, query: Any) -> None:
        key = str(query.key_expr)
        if key.endswith("/ack") or self._backlogged():
            return   # the released query is finalised: the querier gets no reply instead of waiting
        payload = query.payload.to_bytes() if query.payload is not None else b""
        self._queue.put(_CommandIn(key, payload, query))

    def _on_status_query(self, query: Any) -> None:
        if self._backlogged():
            return
        self._queue.put(_StatusQuery(str(query.key_expr), query))

    def _on_transport_event(self, event: Any) -> None:
        import zenoh

        opened = event.kind == zenoh.SampleKind.PUT
        self._queue.put(_TransportIn(opened, str(event.transport.whatami).lower(), str(event.transport.zid)))


def _on_matching(put: Callable[[object], None], key: str) -> Callable[[Any], None]:
    def on_matching(status: Any) -> None:
        put(_InterestIn(key, status.matching))
    return on_matching


def _undeclare(declared: _Declared) -> None:
    for entity in reversed(declared.entities):
        _quietly(entity.undeclare)
    declared.entities.clear()
    for pub in declared.publishers.values():
        _quietly(pub.undeclare)
    declared.publishers.clear()
    _quietly(declared.session.close)


# ---- wiring for `mavquad run` ---------------------------------------------------


def make_zenoh_port(
    args: argparse.Namespace,
    vehicle: MirrorableVehicle,
    sysid: int,
    messages: telemetry.MessageCache | None = None,
    *,
    log: Log = _default_log,
) -> ZenohMirror | None:
    """The mirror of one vehicle for `mavquad run`'s parsed flags, started; None
    with --no-zenoh or when zenoh cannot start (said once; the vehicle flies on).

    Its keys are ``<prefix>/<sysid>/...`` (1 + instance unless --sysid says
    otherwise), as they always were. Pass the MAVLink bridge's MessageCache as
    ``messages``: both then use the same home, and each message of an instant is
    encoded once.
    """
    try:
        options = options_from_args(args)
    except ZenohOptionsError as exc:
        log(f"zenoh: {exc}; the vehicle flies on without zenoh")
        return None
    if options is None:
        return None
    identity = VehicleIdentity(vehicle_id=sysid, sysid=sysid, network=0)
    mirror = ZenohMirror(options, [MirroredVehicle(identity, vehicle, messages)], log=log)
    if not mirror.start():
        return None
    return mirror


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    line = text[0] if text else type(exc).__name__
    # zenoh appends " at <source path>:<line>." to its messages; users need the cause
    return line.split(" at /", 1)[0].rstrip(". ")


def _quietly(fn: Callable[[], Any]) -> None:
    try:
        fn()
    except Exception:
        pass
