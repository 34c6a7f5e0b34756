"""Wall-time timers for sans-I/O services that run on simulated time.

A timer that waits on a peer (a mission transfer's retry and timeout, the GCS
link check) counts wall time: a vehicle at --speed 20 must not give up on a
ground station that answers at its own pace. The services still live on
simulated time (``handle(msg, now_s)``, ``deadline()``, ``on_timer(now_s)``), so
:class:`WallTimers` reads the wall clock it is given at each call, keeps the
simulated-per-wall rate seen across calls, and turns a wall-time due instant
into a simulated deadline: the wall time left, scaled by that rate. A service
checks the wall clock again in ``on_timer``, so an early wake-up only re-arms.
"""

from __future__ import annotations

import time
from collections.abc import Callable

RATE_WINDOW_S = 0.05              # wall: re-estimate the rate at most this often
RATE_LIMITS = (0.01, 1000.0)      # simulated seconds per wall second
MIN_DEADLINE_STEP_S = 0.001       # simulated: never re-arm a wall timer closer than this


class WallTimers:
    def __init__(self, wall_clock: Callable[[], float] = time.monotonic) -> None:
        """``wall_clock``: seconds, monotonic (the link layer or a test provides it)."""
        self._wall = wall_clock
        self._seen: tuple[float, float] | None = None    # (simulated, wall) of the rate's last sample
        self._rate = 1.0
        self.now_s = 0.0                                 # simulated time of the last call

    @property
    def seen(self) -> bool:
        return self._seen is not None

    def observe(self, now_s: float) -> float:
        """Read the wall clock at simulated now_s (and learn the rate); return it."""
        wall = self._wall()
        if self._seen is None:
            self._seen = (now_s, wall)
        else:
            sim0, wall0 = self._seen
            if wall - wall0 >= RATE_WINDOW_S:
                if now_s > sim0:
                    self._rate = min(max((now_s - sim0) / (wall - wall0), RATE_LIMITS[0]), RATE_LIMITS[1])
                self._seen = (now_s, wall)
        self.now_s = now_s
        return wall

    def advance(self, now_s: float) -> None:
        """Note the simulated time of a call that did not read the wall clock."""
        if self._seen is not None:
            self.now_s = now_s

    def deadline_s(self, due_wall_s: float) -> float:
        """The simulated instant at which wall time due_wall_s is expected (needs ``seen``)."""
        assert self._seen is not None, "observe() first"
        sim0, wall0 = self._seen
        left_wall = due_wall_s - wall0 - (self.now_s - sim0) / self._rate
        return self.now_s + max(left_wall * self._rate, MIN_DEADLINE_STEP_S)
