"""Landing detection: on the ground, taken off, landed, and the auto disarm on the ground.

PX4's land detector reduced to what the simulated vehicle shows: the skids on
the ground and still (:func:`~vehicle.guidance.on_ground`) for
``LANDED_TIME_S`` is a landing; higher than ``TAKEOFF_DETECT_ALT_M`` above
the ground is a takeoff. Armed on the ground, the vehicle disarms after
COM_DISARM_LAND once it has flown since arming, else after COM_DISARM_PRFLT
(-1: never), counted from the later of arming and landing.

The detector holds its state and answers what happened at one decision; the
flight modes act on it (notify, capture the hold point, disarm). It never
runs per step: :meth:`LandingDetector.timers` and ``ground_seen`` go into the
modes' :class:`~vehicle.guidance.Watch`.
"""

from __future__ import annotations

import enum
import math

from vehicle.guidance import on_ground
from vehicle.params import ParamValues

# A vehicle on the ground (guidance.on_ground) this long has landed; one this high has taken off.
LANDED_TIME_S = 0.3
TAKEOFF_DETECT_ALT_M = 0.1


class GroundEvent(enum.Enum):
    TAKEOFF = "takeoff"            # left the ground (armed or not)
    LANDED = "landed"              # on the ground and still for LANDED_TIME_S
    AUTO_DISARM = "auto_disarm"    # armed on the ground for the auto-disarm delay


class LandingDetector:
    def __init__(self) -> None:
        self.landed = True
        self.landed_since_s: float | None = 0.0    # on the ground since (None: not on it)
        self.armed_since_s = 0.0
        self.took_off_since_arming = False

    @property
    def ground_seen(self) -> bool:
        """On the ground at the last decision (a landing may be under way)."""
        return self.landed_since_s is not None

    def on_arm(self, now: float) -> None:
        self.armed_since_s = now
        self.took_off_since_arming = False

    def detect(self, now: float, z_d_m: float, vz_d_mps: float, armed: bool, pv: ParamValues) -> GroundEvent | None:
        """What the ground says at this decision (at most one event)."""
        if self.landed:
            if z_d_m < -TAKEOFF_DETECT_ALT_M:
                self.landed = False
                self.landed_since_s = None
                if armed:
                    self.took_off_since_arming = True
                return GroundEvent.TAKEOFF
            if armed:
                delay = self.auto_disarm_delay_s(pv)
                if delay >= 0.0 and now - self.auto_disarm_since_s(now) >= delay:
                    return GroundEvent.AUTO_DISARM
            return None
        if on_ground(z_d_m, vz_d_mps):
            if self.landed_since_s is None:
                self.landed_since_s = now
            if now - self.landed_since_s >= LANDED_TIME_S:
                self.landed = True
                self.landed_since_s = now
                return GroundEvent.LANDED
        else:
            self.landed_since_s = None
        return None

    def auto_disarm_delay_s(self, pv: ParamValues) -> float:
        return pv["COM_DISARM_LAND"] if self.took_off_since_arming else pv["COM_DISARM_PRFLT"]

    def auto_disarm_since_s(self, now: float) -> float:
        landed_at = now if self.landed_since_s is None else self.landed_since_s
        return max(landed_at, self.armed_since_s)

    def timers(self, armed: bool, pv: ParamValues) -> list[float]:
        """When the detector must look again: the auto disarm, a landing's end."""
        timers = []
        if self.landed and armed and self.auto_disarm_delay_s(pv) >= 0.0:
            timers.append(self.auto_disarm_since_s(math.inf) + self.auto_disarm_delay_s(pv))
        if not self.landed and self.landed_since_s is not None:
            timers.append(self.landed_since_s + LANDED_TIME_S)
        return timers
