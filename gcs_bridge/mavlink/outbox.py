"""What the MAVLink services hand back, and the STATUSTEXT helpers they share.

Services are sans-I/O: they return :class:`Outgoing` items and the link layer
delivers them. ``to`` is the peer a request came from (an opaque token the link
layer gave the service with the request) or :data:`EVERYONE` for messages every
connected client should see (STATUSTEXT, a changed parameter).
"""

from __future__ import annotations

from collections.abc import Hashable
from dataclasses import dataclass
from typing import Protocol

from pymavlink.dialects.v20 import common as mavlink2

from vehicle.interface import Command, CommandResult, Severity, Snapshot
from vehicle.params import ParameterStore

EVERYONE = None
"""Outgoing.to for a broadcast: every link, every peer of each link."""

STATUSTEXT_CHUNK = 50   # STATUSTEXT.text is char[50]


@dataclass(frozen=True, slots=True)
class Outgoing:
    message: mavlink2.MAVLink_message
    to: Hashable | None = EVERYONE


class StatusTextEncoder:
    """Text -> STATUSTEXT messages; longer texts are split into MAVLink 2 chunks
    (same non-zero id, chunk_seq 0, 1, ...), as the STATUSTEXT spec describes.

    A receiver knows the last chunk by its NUL ("any null character in the text
    field is taken to mean this was the last chunk"); MAVSDK keeps waiting after
    a full 50-byte chunk. So a chunked text whose length is a multiple of 50
    ends with one empty chunk.
    """

    def __init__(self) -> None:
        self._next_id = 1

    def encode(self, severity: Severity | int, text: str) -> list[mavlink2.MAVLink_statustext_message]:
        data = text.encode("utf-8", errors="replace")
        if len(data) <= STATUSTEXT_CHUNK:
            return [mavlink2.MAVLink_statustext_message(int(severity), data, 0, 0)]
        chunk_id = self._next_id
        self._next_id = self._next_id % 0xFFFF + 1
        chunks = [data[i:i + STATUSTEXT_CHUNK] for i in range(0, len(data), STATUSTEXT_CHUNK)]
        if len(chunks[-1]) == STATUSTEXT_CHUNK:
            chunks.append(b"")      # the terminating NUL the last full chunk could not carry
        return [mavlink2.MAVLink_statustext_message(int(severity), c, chunk_id, seq) for seq, c in enumerate(chunks)]


class RateLimitedNotice:
    """One kind of complaint (e.g. "setpoint rejected") at most once per interval.

    A flood of bad input must not become a flood of STATUSTEXT. The first
    complaint goes out at once; the ones within ``interval_s`` after it are
    counted, and when the interval is over (``deadline``/``on_timer``) one
    summary says how many more there were and repeats the latest reason.
    """

    def __init__(self, encoder: StatusTextEncoder, *, interval_s: float = 1.0, what: str = "rejected") -> None:
        self._encoder = encoder
        self._interval_s = interval_s
        self._what = what
        self._last_sent_s: float | None = None
        self._suppressed = 0
        self._latest: tuple[Severity, str] | None = None
        self.total = 0

    def offer(self, severity: Severity, text: str, now_s: float) -> list[Outgoing]:
        self.total += 1
        if self._last_sent_s is not None and now_s - self._last_sent_s < self._interval_s:
            self._suppressed += 1
            self._latest = (severity, text)
            return []
        self._last_sent_s = now_s
        return [Outgoing(m) for m in self._encoder.encode(severity, text)]

    def deadline(self) -> float | None:
        if not self._suppressed or self._last_sent_s is None:
            return None
        return self._last_sent_s + self._interval_s

    def on_timer(self, now_s: float) -> list[Outgoing]:
        deadline = self.deadline()
        if deadline is None or now_s < deadline or self._latest is None:
            return []
        severity, text = self._latest
        summary = f"{self._suppressed} more {self._what}; last: {text}"
        self._suppressed = 0
        self._latest = None
        self._last_sent_s = now_s
        return [Outgoing(m) for m in self._encoder.encode(severity, summary)]


# ---- what a service needs from the vehicle -----------------------------------

class VehicleAPI(Protocol):
    """The part of vehicle.sim.Vehicle the MAVLink services call."""

    params: ParameterStore

    def submit(self, command: Command) -> CommandResult: ...

    def snapshot(self) -> Snapshot: ...


def addressed_to_us(msg: mavlink2.MAVLink_message, sysid: int, compid: int) -> bool:
    """MAVLink routing rule for a targeted message: 0 is a broadcast."""
    target_system = getattr(msg, "target_system", 0)
    target_component = getattr(msg, "target_component", 0)
    return target_system in (0, sysid) and target_component in (0, compid)
