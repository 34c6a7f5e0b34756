"""The zenoh mirror: one runtime Port that publishes the vehicle's telemetry on
zenoh and takes JSON commands from it.

Keys, under ``<prefix>/<sysid>/`` (prefix ``mavquad`` by default):

=======================  ======================================================
heartbeat                HEARTBEAT's fields + armed, mode, landed_state (1 Hz)
attitude                 ATTITUDE
attitude_quaternion      ATTITUDE_QUATERNION
local_position_ned       LOCAL_POSITION_NED
global_position_int      GLOBAL_POSITION_INT
battery                  BATTERY_STATUS
motors                   ACTUATOR_OUTPUT_STATUS, the 4 motor outputs 0..1
statustext               the vehicle's messages to the operator, one per event
status                   queryable: the latest full snapshot
alive                    liveliness token while the vehicle runs
cmd/<name>               commands in (put, or get with a payload), see zenoh_commands
cmd/ack                  one ack per command
=======================  ======================================================

Telemetry payloads are built from the same encoder (``gcs_bridge.mavlink.telemetry``)
as the MAVLink messages, on a StreamScheduler with the API link's rates, so a
zenoh sample and the MAVLink message with the same ``time_boot_ms`` carry the
same numbers.

Threads: zenoh runs callbacks on its own threads. Those callbacks only put onto
a queue.SimpleQueue (or, for ``status``, reply with the latest snapshot the
loop thread stored: a frozen Snapshot, so reading it needs no lock and never
touches the vehicle). Everything else -- vehicle.submit, acks, publishing,
declaring -- happens in the loop thread, inside ``poll`` and ``on_timer``.
Telemetry uses congestion control DROP: a slow subscriber loses samples, it
never stalls the loop. A key that no subscriber matches costs nothing: each
publisher has a matching listener, and the loop builds a sample only for keys
someone follows (counted as ``unsubscribed`` otherwise).

Failure is not fatal: if the session cannot start (a busy port), the vehicle
flies on without zenoh and says so once; a client whose router is not up yet
keeps retrying in one background thread; a lost router is reported once and
zenoh reconnects by itself.
"""

from __future__ import annotations

import argparse
import atexit
import queue
import threading
import traceback
from collections.abc import Callable, Mapping
from typing import Any

from gcs_bridge.mavlink import telemetry
from gcs_bridge.zenoh.commands import ParsedCommand, Rejection, parse_command, request_id_of
from gcs_bridge.zenoh.keys import VehicleIdentity
from gcs_bridge.zenoh.payloads import dumps, event_payload, status_payload
from gcs_bridge.zenoh.session import (
    ZenohOptions,
    ZenohOptionsError,
    add_zenoh_arguments,
    options_from_args,
    session_config,
)
from gcs_bridge.zenoh.streams import EVENT_KEY, STREAMS, zenoh_rates_hz
from vehicle.interface import CommandResult, Result, Snapshot, boot_ms

__all__ = ["ZenohMirror", "add_zenoh_arguments", "make_zenoh_port", "STREAMS", "zenoh_rates_hz"]


MAX_QUEUED = 1000          # callbacks refuse (and count) input beyond this backlog
MAX_HANDLED_PER_POLL = 64  # a flood cannot keep poll() from returning to the loop
CLIENT_RETRY_S = 1.0       # between attempts to open a client session whose router is down
CLIENT_MAX_ATTEMPTS = 7200  # about two to four hours of retrying, then give up and say so
CLOSE_JOIN_S = 3.0         # wait at most this long for the opener thread at close

Log = Callable[[str], None]


def _default_log(text: str) -> None:
    print(text, flush=True)


class ZenohMirror:
    """A runtime Port (deadline / on_timer / poll / close) for one vehicle."""

    def __init__(
        self,
        options: ZenohOptions,
        sysid: int,
        *,
        messages: telemetry.MessageCache | None = None,
        rates_hz: Mapping[str, float] | None = None,
        log: Log = _default_log,
    ) -> None:
        self.options = options
        self.sysid = sysid
        self.identity = VehicleIdentity(vehicle_id=sysid, sysid=sysid)
        # share the MAVLink bridge's cache: the messages it sent this instant are encoded already
        self.messages = messages or telemetry.MessageCache(telemetry.TelemetryContext(sysid=sysid))
        self.base = f"{options.prefix}/{sysid}"
        self._log = log
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._scheduler = telemetry.StreamScheduler(
            zenoh_rates_hz() if rates_hz is None else rates_hz, available=STREAMS
        )
        self._latest: Snapshot | None = None
        self._session: Any = None
        self._publishers: dict[str, Any] = {}
        self._matching: dict[str, bool] = {}   # per key: does any subscriber match (set by zenoh threads)
        self._ack_publisher: Any = None
        self._event_cursor = 0     # where the mirror is in the vehicle's event log
        self._entities: list[Any] = []      # subscribers, queryables, listeners, token: undeclared at close
        self._routers: set[str] = set()
        self._router_lost_said = False
        self._closed = False
        self._stop = threading.Event()
        self._opener: threading.Thread | None = None
        self.counters: dict[str, int] = {
            "published": 0,
            "unsubscribed": 0,
            "publish_errors": 0,
            "commands": 0,
            "commands_accepted": 0,
            "commands_malformed": 0,
            "commands_denied": 0,
            "commands_dropped": 0,
            "status_queries": 0,
        }

    # ---- life cycle ------------------------------------------------------------

    def start(self, snapshot: Snapshot | None = None) -> bool:
        """Open the session. False if zenoh cannot run at all (the vehicle flies on without it)."""
        import zenoh

        self._latest = snapshot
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
        self._adopt(session)
        return True

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._opener is not None:
            self._opener.join(CLOSE_JOIN_S)
        for entity in reversed(self._entities):
            _quietly(entity.undeclare)
        self._entities.clear()
        for pub in self._publishers.values():
            _quietly(pub.undeclare)
        self._publishers.clear()
        if self._ack_publisher is not None:
            _quietly(self._ack_publisher.undeclare)
            self._ack_publisher = None
        self._drain_at_close()
        if self._session is not None:
            _quietly(self._session.close)
            self._session = None
        try:
            atexit.unregister(self.close)
        except Exception:  # pragma: no cover - interpreter shutting down
            pass

    @property
    def connected(self) -> bool:
        return self._session is not None

    # ---- Port ------------------------------------------------------------------

    def deadline(self) -> float | None:
        return self._scheduler.deadline()

    def on_timer(self, vehicle: Any) -> None:
        snap = vehicle.snapshot()
        self._latest = snap
        due = self._scheduler.due(snap.time_s)
        events, self._event_cursor = vehicle.events_since(self._event_cursor)
        if not (due or events) or not self._publishers:
            return
        # Build every sample first, then put them back to back, so that zenoh
        # batches most of a burst (measured: its tx thread wakes about twice per
        # burst of 3 or 4 samples, not once per sample).
        matching = self._matching
        encode = self.messages.encode
        ready: list[tuple[str, bytes]] = []
        for key in due:
            if not matching.get(key):
                self.counters["unsubscribed"] += 1
                continue
            stream = STREAMS[key]
            try:
                ready.append((key, dumps(stream.build(encode(stream.message, snap), snap))))
            except Exception as exc:   # a bug in an encoder: never into the loop
                self._count_error(key, exc)
        if events:
            if matching.get(EVENT_KEY):
                ready.extend((EVENT_KEY, dumps(event_payload(e))) for e in events)
            else:
                self.counters["unsubscribed"] += len(events)
        publishers = self._publishers
        published = 0
        for key, data in ready:
            try:
                publishers[key].put(data)
                published += 1
            except Exception as exc:   # a closed session: never into the loop
                self._count_error(key, exc)
        self.counters["published"] += published

    def _count_error(self, key: str, exc: Exception) -> None:
        self.counters["publish_errors"] += 1
        if self.counters["publish_errors"] == 1:
            self._log(f"zenoh: publishing {key} failed ({_first_line(exc)}); counting further failures")

    def poll(self, vehicle: Any, timeout_s: float) -> bool:
        if timeout_s <= 0 and self._queue.empty():   # the usual case, several times per wake-up: no exception
            return False
        try:
            item = self._queue.get(timeout=timeout_s) if timeout_s > 0 else self._queue.get_nowait()
        except queue.Empty:
            return False
        for _ in range(MAX_HANDLED_PER_POLL):
            self._handle(vehicle, item)
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                break
        return True

    # ---- loop thread: queue items ---------------------------------------------

    def _handle(self, vehicle: Any, item: tuple) -> None:
        kind = item[0]
        if kind == "cmd":
            _, name, payload, query = item
            self._handle_command(vehicle, name, payload, query)
        elif kind == "transport":
            self._handle_transport(item[1], item[2], item[3])
        elif kind == "session":
            if self._closed:
                _quietly(item[1].close)
            else:
                self._log("zenoh: router reached; mirror running")
                self._adopt(item[1])

    def _handle_command(self, vehicle: Any, name: str, payload: bytes, query: Any) -> None:
        self.counters["commands"] += 1
        parsed = parse_command(name, payload)
        if isinstance(parsed, Rejection):
            self.counters["commands_malformed"] += 1
            unknown = parsed.reason.startswith("unknown command")
            result = CommandResult(Result.UNSUPPORTED if unknown else Result.DENIED, parsed.reason)
            request_id = request_id_of(payload)
        else:
            assert isinstance(parsed, ParsedCommand)
            request_id = parsed.request_id
            try:
                result = vehicle.submit(parsed.command)
            except Exception as exc:   # the vehicle's bug must not stop the loop; report it
                result = CommandResult(Result.FAILED, f"internal error: {_first_line(exc)}")
                self._log("zenoh: vehicle.submit raised:\n" + traceback.format_exc())
            if result.accepted:
                self.counters["commands_accepted"] += 1
            else:
                self.counters["commands_denied"] += 1
            self._latest = vehicle.snapshot()   # a get right after the ack sees the new state
        ack = {
            "command": name,
            "accepted": result.accepted,
            "result": result.result.name,
            "reason": result.reason,
            "time_boot_ms": boot_ms(vehicle.time_s),
        }
        if request_id is not None:
            ack["id"] = request_id
        data = dumps(ack)
        if self._ack_publisher is not None:
            try:
                self._ack_publisher.put(data)
            except Exception:
                self.counters["publish_errors"] += 1
        if query is not None:
            try:
                query.reply(f"{self.base}/cmd/{name}", data, encoding=_json_encoding())
            except Exception:
                self.counters["publish_errors"] += 1
            finally:
                _quietly(query.drop)

    def _handle_transport(self, opened: bool, whatami: str, zid: str) -> None:
        if whatami != "router":
            return
        if opened:
            self._routers.add(zid)
            if self._router_lost_said:
                self._log(f"zenoh: router {zid[:8]} connected again; telemetry flows")
                self._router_lost_said = False
        else:
            self._routers.discard(zid)
            if not self._routers and not self._router_lost_said:
                self._log("zenoh: lost the router; the vehicle flies on (MAVLink unaffected), zenoh reconnects by itself")
                self._router_lost_said = True

    # ---- session setup (loop thread) -------------------------------------------

    def _adopt(self, session: Any) -> None:
        import zenoh

        self._session = session
        enc = zenoh.Encoding.APPLICATION_JSON
        drop = zenoh.CongestionControl.DROP
        for key in (*STREAMS, EVENT_KEY):
            pub = session.declare_publisher(f"{self.base}/{key}", encoding=enc, congestion_control=drop)
            self._entities.append(pub.declare_matching_listener(self._matching_callback(key)))
            self._matching[key] = pub.matching_status.matching   # read after declaring: no change is missed
            self._publishers[key] = pub
        self._ack_publisher = session.declare_publisher(f"{self.base}/cmd/ack", encoding=enc, congestion_control=drop)
        cmd_keys = f"{self.base}/cmd/*"
        self._entities.append(session.declare_subscriber(
            cmd_keys, self._on_command_sample, allowed_origin=zenoh.Locality.REMOTE
        ))
        self._entities.append(session.declare_queryable(cmd_keys, self._on_command_query))
        self._entities.append(session.declare_queryable(f"{self.base}/status", self._on_status_query))
        self._entities.append(session.info.declare_transport_events_listener(self._on_transport_event, history=True))
        self._entities.append(session.liveliness().declare_token(f"{self.base}/alive"))
        how = "listening on " + ", ".join(self.options.listen) if self.options.listen else ""
        if self.options.connect:
            how += ("; " if how else "") + "connecting to " + ", ".join(self.options.connect)
        self._log(f"zenoh: {self.options.mode} {how}; keys {self.base}/** (status, alive, cmd/*)")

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
            self._queue.put(("session", session))
            return
        self._log(f"zenoh: gave up reaching a router after {CLIENT_MAX_ATTEMPTS} attempts")

    def _drain_at_close(self) -> None:
        for _ in range(MAX_QUEUED + 8):
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                return
            if item[0] == "cmd" and item[3] is not None:
                _quietly(item[3].drop)
            elif item[0] == "session":
                _quietly(item[1].close)

    # ---- zenoh threads: enqueue only (and the status reply) ---------------------

    def _backlogged(self) -> bool:
        if self._queue.qsize() >= MAX_QUEUED:
            self.counters["commands_dropped"] += 1
            return True
        return False

    def _on_command_sample(self, sample: Any) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        if name == "ack" or "*" in name or self._backlogged():
            return
        self._queue.put(("cmd", name, sample.payload.to_bytes(), None))

    def _on_command_query(self, query: Any) -> None:
        name = str(query.key_expr).rsplit("/", 1)[-1]
        if name == "ack" or "*" in name or self._backlogged():
            query.drop()   # finalises the query: the querier gets no reply instead of waiting
            return
        payload = query.payload.to_bytes() if query.payload is not None else b""
        self._queue.put(("cmd", name, payload, query))

    def _on_status_query(self, query: Any) -> None:
        with query:  # drop() on exit, so the querier's get finishes
            snap = self._latest
            if snap is None:
                query.reply_err("no snapshot yet")
                return
            self.counters["status_queries"] += 1
            query.reply(f"{self.base}/status", dumps(status_payload(snap, self.identity, self.counters)),
                        encoding=_json_encoding())

    def _matching_callback(self, key: str) -> Callable[[Any], None]:
        def on_matching(status: Any) -> None:
            self._matching[key] = status.matching   # one dict store: atomic, read by the loop thread
        return on_matching

    def _on_transport_event(self, event: Any) -> None:
        import zenoh

        opened = event.kind == zenoh.SampleKind.PUT
        self._queue.put(("transport", opened, str(event.transport.whatami).lower(), str(event.transport.zid)))


# ---- wiring for `mavquad run` ---------------------------------------------------


def make_zenoh_port(
    args: argparse.Namespace,
    vehicle: Any,
    sysid: int,
    messages: telemetry.MessageCache | None = None,
    *,
    log: Log = _default_log,
) -> ZenohMirror | None:
    """The mirror for `mavquad run`'s parsed flags, started; None with --no-zenoh or
    when zenoh cannot start (said once; the vehicle flies on).

    Pass the MAVLink bridge's MessageCache as ``messages``: both then use the same
    home, and each message of an instant is encoded once.
    """
    try:
        options = options_from_args(args)
    except ZenohOptionsError as exc:
        log(f"zenoh: {exc}; the vehicle flies on without zenoh")
        return None
    if options is None:
        return None
    mirror = ZenohMirror(options, sysid, messages=messages, log=log)
    if not mirror.start(vehicle.snapshot()):
        return None
    return mirror


def _json_encoding():
    import zenoh

    return zenoh.Encoding.APPLICATION_JSON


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
