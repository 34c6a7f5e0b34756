"""MAVLink's events protocol, sending side, as PX4's mavlink_events.cpp runs it. Sans-I/O.

Each EVENT a vehicle sends gets the next number of its own 16-bit sequence
(wrapping). The last :data:`BUFFER_EVENTS` events are kept, so a client that
saw a gap in the sequence can ask for them again with REQUEST_EVENT; each
requested sequence is answered with its EVENT, or with RESPONSE_EVENT_ERROR
(reason UNAVAILABLE, and the oldest sequence still held after it) when it is no
longer held. CURRENT_EVENT_SEQUENCE goes out once a second (and when a client
asks) with the latest sequence; its RESET flag is set while nothing was sent
yet, as PX4 sets it for an empty buffer (a client then starts afresh rather
than requesting events a rebooted vehicle never had).

:class:`EventSender` holds no socket and reads no clock: ``emit`` and
``handle`` return the messages to send, ``deadline``/``on_timer`` pace the
1 Hz sequence. One sender per vehicle (events are the vehicle's, for all its
links, as PX4 sends them on every MAVLink instance).

The messages are generated with pymavlink's mavgen (``component_messages``)
because the pinned pymavlink's common dialect lacks them: the links' parser
hands REQUEST_EVENT over as an unknown message, which :func:`decode_unknown`
decodes (checking its CRC) with the generated dialect.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

from gcs_bridge.mavlink import component_messages as events_dialect
from gcs_bridge.mavlink.component_messages import (
    MAV_EVENT_CURRENT_SEQUENCE_FLAGS_RESET,
    MAV_EVENT_ERROR_REASON_UNAVAILABLE,
    MAVLINK_MSG_ID_REQUEST_EVENT,
    MAVLink_current_event_sequence_message,
    MAVLink_event_message,
    MAVLink_response_event_error_message,
)

BUFFER_EVENTS = 20               # recent events held for REQUEST_EVENT (a report is 2 + one per failing check)
SEQUENCE_PERIOD_S = 1.0          # PX4's current_sequence_interval
ARGUMENTS_BYTES = 40             # EVENT.arguments
MAV_COMP_ID_ALL = 0
_SEQ_MASK = 0xFFFF


@dataclass(frozen=True, slots=True)
class SentEvent:
    """One event as sent: what a REQUEST_EVENT gets again."""

    sequence: int
    message: MAVLink_event_message


@dataclass(slots=True)
class EventCounters:
    sent: int = 0                # new events
    resent: int = 0              # answered REQUEST_EVENT
    unavailable: int = 0         # RESPONSE_EVENT_ERROR sent
    bad_requests: int = 0        # undecodable REQUEST_EVENT frames
    clamped_requests: int = 0    # ranges longer than the buffer


class EventSender:
    def __init__(self, sysid: int, compid: int, buffer_events: int = BUFFER_EVENTS) -> None:
        if buffer_events < 1:
            raise ValueError("buffer_events must be at least 1")
        self.sysid = sysid
        self.compid = compid
        self._buffer: deque[SentEvent] = deque(maxlen=buffer_events)
        self._latest = _SEQ_MASK      # the next event gets sequence 0
        self._next_sequence_s: float | None = 0.0
        self.counters = EventCounters()

    @property
    def latest_sequence(self) -> int:
        return self._latest

    # ---- sending ---------------------------------------------------------------

    def emit(self, event_id: int, log_levels: int, arguments: bytes, now_s: float) -> MAVLink_event_message:
        """A new event: the next sequence, kept for REQUEST_EVENT."""
        if len(arguments) > ARGUMENTS_BYTES:
            raise ValueError(f"event {event_id:#x}: {len(arguments)} argument bytes, at most {ARGUMENTS_BYTES}")
        self._latest = (self._latest + 1) & _SEQ_MASK
        msg = MAVLink_event_message(MAV_COMP_ID_ALL, 0, event_id & 0xFFFFFFFF, int(now_s * 1000) & 0xFFFFFFFF,
                                    self._latest, log_levels & 0xFF,
                                    list(arguments.ljust(ARGUMENTS_BYTES, b"\x00")))
        self._buffer.append(SentEvent(self._latest, msg))
        self.counters.sent += 1
        return msg

    def current_sequence(self) -> MAVLink_current_event_sequence_message:
        flags = MAV_EVENT_CURRENT_SEQUENCE_FLAGS_RESET if not self._buffer else 0
        return MAVLink_current_event_sequence_message(self._latest, flags)

    # ---- requests --------------------------------------------------------------

    def handle(self, msg, now_s: float) -> list:
        """REQUEST_EVENT -> each requested sequence's EVENT or RESPONSE_EVENT_ERROR
        (first..last inclusive, wrapping, as PX4 iterates it). A range longer than
        the buffer is answered for its first buffer-length sequences only (more
        cannot be held; an answer of 65536 messages would stall the loop)."""
        if msg.target_system not in (0, self.sysid) or msg.target_component not in (0, self.compid):
            return []
        count = ((msg.last_sequence - msg.first_sequence) & _SEQ_MASK) + 1
        if count > self._buffer.maxlen:
            count = self._buffer.maxlen
            self.counters.clamped_requests += 1
        held = {e.sequence: e for e in self._buffer}
        out: list = []
        for i in range(count):
            seq = (msg.first_sequence + i) & _SEQ_MASK
            event = held.get(seq)
            if event is not None:
                out.append(event.message)
                self.counters.resent += 1
            else:
                out.append(MAVLink_response_event_error_message(
                    msg.get_srcSystem(), msg.get_srcComponent(), seq, self._oldest_after(seq),
                    MAV_EVENT_ERROR_REASON_UNAVAILABLE))
                self.counters.unavailable += 1
        return out

    def _oldest_after(self, sequence: int) -> int:
        """PX4's get_oldest_sequence_after: the held sequence nearest after ``sequence``
        (modulo 2**16), or the latest if none."""
        best, best_diff = self._latest, _SEQ_MASK + 1
        for e in self._buffer:
            diff = (e.sequence - sequence) & _SEQ_MASK
            if e.sequence != sequence and diff < best_diff:
                best, best_diff = e.sequence, diff
        return best

    # ---- timer -----------------------------------------------------------------

    def deadline(self) -> float | None:
        return self._next_sequence_s

    def on_timer(self, now_s: float) -> list:
        if self._next_sequence_s is None or now_s < self._next_sequence_s:
            return []
        self._next_sequence_s = now_s + SEQUENCE_PERIOD_S
        return [self.current_sequence()]


def decode_unknown(msg):
    """A frame the common dialect does not know, decoded with the events' dialect;
    None if it is no message of ours or fails its CRC."""
    if msg.get_type() != f"UNKNOWN_{MAVLINK_MSG_ID_REQUEST_EVENT}":
        return None
    try:
        return events_dialect.MAVLink(None, 0, 0).decode(bytearray(msg.data))
    except Exception:   # noqa: BLE001 -- pymavlink raises MAVError (and struct.error) on bad frames
        return None
