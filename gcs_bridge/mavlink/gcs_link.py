"""The GCS link check (PX4's data link loss, commander's dataLinkCheck), sans-I/O.

A ground station is seen by its HEARTBEAT; :func:`is_gcs_heartbeat` is the one
place that judges whether a heartbeat counts as a GCS: MAV_TYPE_GCS, and
vouched for by signing (with signing on, an unsigned heartbeat is delivered
but never counts as a ground station). Once a GCS has been seen, no GCS heartbeat for COM_DL_LOSS_T
is a lost link, and the vehicle is told so with a :class:`~vehicle.interface.GcsLink`
command; the next GCS heartbeat tells it the link is back. The vehicle decides
what to do (NAV_DLL_ACT after COM_FAIL_ACT_T); this service only judges the link.

Clocks. The loss waits on a peer, so it counts wall time when the vehicle runs
faster than real time: the link is lost when COM_DL_LOSS_T has passed on
*both* clocks, so a 1 Hz QGC heartbeat is no loss at --speed 20 (wall time
rules) and a loop that stalls behind real time does not lose a live link
either (simulated time rules). The wall clock is given (``wall_clock``,
seconds, monotonic; the link layer or a test provides it) and its timer is
armed in simulated time by :class:`~gcs_bridge.mavlink.wallclock.WallTimers`;
``on_timer`` checks both clocks, so an early wake-up only re-arms.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Hashable
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink.outbox import Outgoing, VehicleAPI
from gcs_bridge.mavlink.wallclock import WallTimers
from vehicle.interface import GcsLink


def is_gcs_heartbeat(msg: mavlink2.MAVLink_message, vouched: bool = True) -> bool:
    """Whether a HEARTBEAT is a ground station's (PX4: MAV_TYPE_GCS), ``vouched``
    being what signing says of its sender. The one place a heartbeat is judged
    as a GCS."""
    return vouched and msg.get_type() == "HEARTBEAT" and msg.type == mavlink2.MAV_TYPE_GCS


@dataclass(slots=True)
class GcsLinkCounters:
    gcs_heartbeats: int = 0
    losses: int = 0
    regains: int = 0


class GcsLinkMonitor:
    def __init__(self, vehicle: VehicleAPI, *, wall_clock: Callable[[], float] = time.monotonic,
                 vouches_for: Callable[[mavlink2.MAVLink_message], bool] = lambda msg: True) -> None:
        """``vouches_for``: signing's trust in a message's sender (Signing.vouches_for)."""
        self._vehicle = vehicle
        self._vouches_for = vouches_for
        self._clock = WallTimers(wall_clock)
        self._last_sim_s: float | None = None      # the last GCS heartbeat, simulated ...
        self._last_wall_s = 0.0                    # ... and wall time
        self.lost = False
        self.counters = GcsLinkCounters()

    @property
    def gcs_seen(self) -> bool:
        return self._last_sim_s is not None

    def _timeout_s(self) -> float:
        return self._vehicle.params.values()["COM_DL_LOSS_T"]

    def handle(self, msg: mavlink2.MAVLink_message, now_s: float, sender: Hashable) -> list[Outgoing]:
        """A HEARTBEAT from a peer. Nothing is sent back (the vehicle's own events say
        "Data link regained")."""
        if not is_gcs_heartbeat(msg, self._vouches_for(msg)):
            return []
        self.counters.gcs_heartbeats += 1
        self._last_wall_s = self._clock.observe(now_s)
        self._last_sim_s = now_s
        if self.lost:
            self.lost = False
            self.counters.regains += 1
            self._vehicle.submit(GcsLink(connected=True))
        return []

    def deadline(self) -> float | None:
        """COM_DL_LOSS_T after the last GCS heartbeat, on both clocks (None: not armed)."""
        if self._last_sim_s is None or self.lost:
            return None
        timeout = self._timeout_s()
        return max(self._last_sim_s + timeout, self._clock.deadline_s(self._last_wall_s + timeout))

    def on_timer(self, now_s: float) -> list[Outgoing]:
        if self._last_sim_s is None or self.lost:
            return []
        wall = self._clock.observe(now_s)
        timeout = self._timeout_s()
        if now_s - self._last_sim_s > timeout and wall - self._last_wall_s > timeout:
            self.lost = True
            self.counters.losses += 1
            self._vehicle.submit(GcsLink(connected=False))
        return []
