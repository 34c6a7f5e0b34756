"""The GCS link check (PX4's data link loss, commander's dataLinkCheck), sans-I/O.

A ground station is seen by its HEARTBEAT; :func:`is_gcs_heartbeat` is the one
place that judges whether a heartbeat counts as a GCS (a link-signing check
belongs there). Once a GCS has been seen, no GCS heartbeat for COM_DL_LOSS_T
is a lost link, and the vehicle is told so with a :class:`~vehicle.interface.GcsLink`
command; the next GCS heartbeat tells it the link is back. The vehicle decides
what to do (NAV_DLL_ACT after COM_FAIL_ACT_T); this service only judges the link.

Clocks. The loss waits on a peer, so it counts wall time when the vehicle runs
faster than real time: the link is lost when COM_DL_LOSS_T has passed on
*both* clocks, so a 1 Hz QGC heartbeat is no loss at --speed 20 (wall time
rules) and a loop that stalls behind real time does not lose a live link
either (simulated time rules). The wall clock is given (``wall_clock``,
seconds, monotonic; the link layer or a test provides it). ``deadline()`` is in
simulated time, as the runtime's timers are: the wall time left scaled by the
simulated-per-wall rate seen across calls; ``on_timer`` checks both clocks, so
an early wake-up only re-arms.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Hashable
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink.outbox import Outgoing, VehicleAPI
from vehicle.interface import GcsLink

_RATE_WINDOW_S = 0.05            # wall: re-estimate the simulated/wall rate at most this often
_RATE_LIMITS = (0.01, 1000.0)
_MIN_DEADLINE_STEP_S = 0.001     # simulated: never re-arm closer than this


def is_gcs_heartbeat(msg: mavlink2.MAVLink_message) -> bool:
    """Whether a HEARTBEAT is a ground station's (PX4: MAV_TYPE_GCS). The one place
    a heartbeat is judged as a GCS."""
    return msg.get_type() == "HEARTBEAT" and msg.type == mavlink2.MAV_TYPE_GCS


@dataclass(slots=True)
class GcsLinkCounters:
    gcs_heartbeats: int = 0
    losses: int = 0
    regains: int = 0


class GcsLinkMonitor:
    def __init__(self, vehicle: VehicleAPI, *, wall_clock: Callable[[], float] = time.monotonic) -> None:
        self._vehicle = vehicle
        self._wall = wall_clock
        self._last_sim_s: float | None = None      # the last GCS heartbeat, simulated ...
        self._last_wall_s = 0.0                    # ... and wall time
        self.lost = False
        self.counters = GcsLinkCounters()
        self._seen: tuple[float, float] | None = None   # (sim, wall) for the rate
        self._rate = 1.0
        self._now_s = 0.0

    @property
    def gcs_seen(self) -> bool:
        return self._last_sim_s is not None

    def _observe(self, now_s: float) -> float:
        wall = self._wall()
        if self._seen is None:
            self._seen = (now_s, wall)
        else:
            sim0, wall0 = self._seen
            if wall - wall0 >= _RATE_WINDOW_S:
                if now_s > sim0:
                    self._rate = min(max((now_s - sim0) / (wall - wall0), _RATE_LIMITS[0]), _RATE_LIMITS[1])
                self._seen = (now_s, wall)
        self._now_s = now_s
        return wall

    def _timeout_s(self) -> float:
        return self._vehicle.params.values()["COM_DL_LOSS_T"]

    def handle(self, msg: mavlink2.MAVLink_message, now_s: float, sender: Hashable) -> list[Outgoing]:
        """A HEARTBEAT from a peer. Nothing is sent back (the vehicle's own events say
        "Data link regained")."""
        if not is_gcs_heartbeat(msg):
            return []
        self.counters.gcs_heartbeats += 1
        self._last_wall_s = self._observe(now_s)
        self._last_sim_s = now_s
        if self.lost:
            self.lost = False
            self.counters.regains += 1
            self._vehicle.submit(GcsLink(connected=True))
        return []

    def deadline(self) -> float | None:
        if self._last_sim_s is None or self.lost:
            return None
        timeout = self._timeout_s()
        wall_left = self._last_wall_s + timeout - self._wall_at(self._now_s)
        return max(self._last_sim_s + timeout, self._now_s + max(wall_left * self._rate, _MIN_DEADLINE_STEP_S))

    def _wall_at(self, now_s: float) -> float:
        """The wall time at simulated now_s, from the last observation and the rate."""
        if self._seen is None:
            return self._last_wall_s
        sim0, wall0 = self._seen
        return wall0 + (now_s - sim0) / self._rate

    def on_timer(self, now_s: float) -> list[Outgoing]:
        if self._last_sim_s is None or self.lost:
            return []
        wall = self._observe(now_s)
        timeout = self._timeout_s()
        if now_s - self._last_sim_s > timeout and wall - self._last_wall_s > timeout:
            self.lost = True
            self.counters.losses += 1
            self._vehicle.submit(GcsLink(connected=False))
        return []
