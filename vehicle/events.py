"""Operator messages of one vehicle, for several readers (the MAVLink bridge, the
zenoh mirror): the last EVENT_LOG_LEN, numbered from 0; each reader keeps its own
cursor, so no reader drains another's."""

from __future__ import annotations

from collections import deque

from vehicle.interface import Event

EVENT_LOG_LEN = 256   # events kept for readers that lag (a STATUSTEXT burst is a few)


class EventLog:
    def __init__(self) -> None:
        self._log: deque[Event] = deque(maxlen=EVENT_LOG_LEN)
        self._count = 0

    def extend(self, events: list[Event]) -> None:
        self._log.extend(events)
        self._count += len(events)

    def since(self, cursor: int) -> tuple[list[Event], int]:
        """Events numbered ``cursor`` and later, and the cursor to pass next time.
        A reader more than EVENT_LOG_LEN events behind gets the newest EVENT_LOG_LEN only."""
        if cursor >= self._count:
            return [], self._count
        first = self._count - len(self._log)
        return list(self._log)[max(0, cursor - first):], self._count


class ModeEvents:
    """One vehicle's events: what its flight modes queued, moved into an :class:`EventLog`
    when a reader asks, and one reader's cursor kept for :meth:`drain`."""

    def __init__(self, modes) -> None:
        self._modes = modes
        self._log = EventLog()
        self._drained_upto = 0

    def since(self, cursor: int) -> tuple[list[Event], int]:
        if self._modes.events:
            self._log.extend(self._modes.events)
            self._modes.events = []
        return self._log.since(cursor)

    def drain(self) -> list[Event]:
        events, self._drained_upto = self.since(self._drained_upto)
        return events
