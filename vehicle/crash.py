"""Crash detection beside the landing detector: a flip and a hard ground impact.

* **Flip** -- PX4's failure detector (FD_FAIL_R / FD_FAIL_P with their trigger
  times FD_FAIL_R_TTRI / FD_FAIL_P_TTRI): roll or pitch beyond its limit for
  its trigger time while armed is an attitude failure.
* **Ground impact** -- reaching the ground faster than MQ_IMPACT_SPD. The
  ground contact stops the vehicle within one physics step, so the speed is
  taken on the way down: a watch wakes the modes while the vehicle is less
  than IMPACT_LOOKAHEAD_S from the ground at more than that speed, the
  detector keeps the speed, and the touchdown that follows (the ground watch)
  is the impact.

Either is reported as PX4 reports a critical failure and the vehicle disarms
(lockdown). The detector never runs per step: it adds conditions to the modes'
:class:`~vehicle.guidance.Watch` (tilt limits, the impact window) and timers,
so a swarm evaluates them over arrays like every other watch. Between the
wake that sees a tilt and its trigger time the tilt is checked again at the
timer, not every step (PX4's hysteresis, sampled at its two ends).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from vehicle.control import Estimate
from vehicle.params import ParamValues

# The impact window: this close to the ground in time (height over descent rate).
IMPACT_LOOKAHEAD_S = 0.05
# A descent speed seen this long before the touchdown still counts for it.
IMPACT_MEMORY_S = 0.2


class CrashKind(enum.Enum):
    FLIP = "flip"
    IMPACT = "impact"


@dataclass(frozen=True, slots=True)
class Crash:
    kind: CrashKind
    text: str          # PX4-style operator message


class CrashDetector:
    def __init__(self) -> None:
        self.crashed = False                 # since the last arming
        self._tilt_since_s: float | None = None
        self._descent_mps = 0.0              # the last fast descent seen near the ground ...
        self._descent_at_s = -math.inf       # ... and when

    def on_arm(self) -> None:
        self.crashed = False
        self._tilt_since_s = None

    def detect(self, now: float, est: Estimate, armed: bool, touched_down: bool, pv: ParamValues) -> Crash | None:
        """At a decision: ``touched_down`` -- the vehicle reached the ground since the
        last decision (it is on it now and was not before)."""
        if est.vz >= pv["MQ_IMPACT_SPD"] and est.z + est.vz * IMPACT_LOOKAHEAD_S >= 0.0:
            self._descent_mps, self._descent_at_s = est.vz, now
        if touched_down and now - self._descent_at_s <= IMPACT_MEMORY_S:
            speed, self._descent_at_s = self._descent_mps, -math.inf
            self.crashed = True
            return Crash(CrashKind.IMPACT, f"Crash detected: ground impact at {speed:.1f} m/s")
        if not armed:
            self._tilt_since_s = None
            return None
        roll_x, pitch_x = tilt_exceeded(est, pv)
        if not (roll_x or pitch_x):
            self._tilt_since_s = None
            return None
        if self._tilt_since_s is None:
            self._tilt_since_s = now
        trigger_s = min(pv["FD_FAIL_R_TTRI"] if roll_x else math.inf, pv["FD_FAIL_P_TTRI"] if pitch_x else math.inf)
        if now - self._tilt_since_s + 1e-9 < trigger_s:
            return None
        self._tilt_since_s = None
        self.crashed = True
        axis = "roll" if roll_x else "pitch"
        angle = math.degrees(est.roll if roll_x else est.pitch)
        return Crash(CrashKind.FLIP, f"Critical failure detected: lockdown ({axis} {angle:.0f} deg)")

    def timers(self, pv: ParamValues) -> list[float]:
        """When a tilt seen must be looked at again (its trigger time)."""
        if self._tilt_since_s is None:
            return []
        return [self._tilt_since_s + min(pv["FD_FAIL_R_TTRI"], pv["FD_FAIL_P_TTRI"])]

    def watch(self, armed: bool, landed: bool, pv: ParamValues) -> dict[str, float]:
        """The Watch fields that wake the modes for a crash (a tilt, the impact window)."""
        fields: dict[str, float] = {}
        if armed and self._tilt_since_s is None:
            fields.update(roll_above_rad=math.radians(pv["FD_FAIL_R"]), pitch_above_rad=math.radians(pv["FD_FAIL_P"]))
        if not landed:
            fields.update(impact_speed_mps=pv["MQ_IMPACT_SPD"], impact_lookahead_s=IMPACT_LOOKAHEAD_S)
        return fields


def tilt_exceeded(est: Estimate, pv: ParamValues) -> tuple[bool, bool]:
    """(roll beyond FD_FAIL_R, pitch beyond FD_FAIL_P)."""
    return abs(est.roll) > math.radians(pv["FD_FAIL_R"]), abs(est.pitch) > math.radians(pv["FD_FAIL_P"])
