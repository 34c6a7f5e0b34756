"""The plans a vehicle holds: its mission, its geofence and its rally points.

A ground station uploads them over MAVLink (gcs_bridge.mavlink.mission); the
vehicle keeps them in its own memory, one :class:`PlanStore` per vehicle (in a
swarm every vehicle has its own), and the mission executor, the geofence and
RTL read them from there. Nothing here knows MAVLink's wire format: items are
frozen values in vehicle units (degrees, metres, an explicit altitude
reference), valid by construction.

A plan is replaced whole: a transfer collects items elsewhere and hands the
finished plan to :meth:`PlanStore.replace` in one assignment, so a reader sees
the old plan or the new one, never half of each, and a rejected upload leaves
the previous plan as it was.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass, field


class PlanKind(enum.IntEnum):
    """What a plan is for; the numbers are MAVLink's MAV_MISSION_TYPE."""

    MISSION = 0
    FENCE = 1
    RALLY = 2


class AltitudeReference(enum.Enum):
    AMSL = "amsl"                 # metres above mean sea level
    ABOVE_HOME = "above_home"     # metres above the home position


@dataclass(frozen=True, slots=True)
class GeoPoint:
    """A position on the globe (WGS-84 degrees) with an altitude in metres."""

    lat_deg: float
    lon_deg: float
    alt_m: float
    alt_ref: AltitudeReference = AltitudeReference.ABOVE_HOME

    def __post_init__(self) -> None:
        if not -90.0 <= self.lat_deg <= 90.0:
            raise ValueError(f"lat_deg must be within -90..90, got {self.lat_deg}")
        if not -180.0 <= self.lon_deg <= 180.0:
            raise ValueError(f"lon_deg must be within -180..180, got {self.lon_deg}")
        if not math.isfinite(self.alt_m):
            raise ValueError(f"alt_m must be finite, got {self.alt_m}")


@dataclass(frozen=True, slots=True)
class PlanItem:
    """One item of a plan: a MAVLink command number and its parameters.

    ``position`` is the item's location, or None for an item without one (a
    camera trigger, DO_JUMP, a speed change); then ``extra`` holds the
    command's params 5..7 as plain numbers. ``params`` are params 1..4 exactly
    as sent (NaN is MAVLink's "unset" for many commands, so it is kept).
    Commands the vehicle does not execute (camera, gimbal, ROI) are kept too, so
    a plan downloads back as it was uploaded.
    """

    command: int
    params: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    position: GeoPoint | None = None
    extra: tuple[float, float, float] = (0.0, 0.0, 0.0)
    autocontinue: bool = True

    def __post_init__(self) -> None:
        if not 0 <= self.command <= 0xFFFF:
            raise ValueError(f"command must be a 16-bit MAV_CMD, got {self.command}")
        if len(self.params) != 4 or len(self.extra) != 3:
            raise ValueError("params holds params 1..4 and extra params 5..7")


@dataclass(frozen=True, slots=True)
class Plan:
    """A whole plan of one kind. ``current_seq``: the mission item to fly next
    (0 for an empty plan and for fence and rally, which have no current item)."""

    kind: PlanKind
    items: tuple[PlanItem, ...] = ()
    current_seq: int = 0

    def __post_init__(self) -> None:
        if self.items and not 0 <= self.current_seq < len(self.items):
            raise ValueError(f"current_seq {self.current_seq} is not an item of a {len(self.items)}-item plan")
        if not self.items and self.current_seq != 0:
            raise ValueError("an empty plan has current_seq 0")


# Documented limits, per kind (PX4: CONFIG_NUM_MISSION_ITMES_SUPPORTED 500 mission
# items, dataman's 64 fence points and 32 safe points).
MAX_ITEMS: dict[PlanKind, int] = {PlanKind.MISSION: 500, PlanKind.FENCE: 64, PlanKind.RALLY: 32}


@dataclass(slots=True)
class PlanStore:
    """The vehicle's plans. Replace or read one atomically; ``version`` counts
    changes, so a reader (the executor) can tell that a plan was replaced."""

    _plans: dict[PlanKind, Plan] = field(default_factory=lambda: {k: Plan(k) for k in PlanKind})
    version: int = 0
    _listeners: list[Callable[[], None]] = field(default_factory=list)

    def subscribe(self, listener: Callable[[], None]) -> None:
        """Call ``listener()`` after every change (the flight modes then decide again)."""
        self._listeners.append(listener)

    def get(self, kind: PlanKind) -> Plan:
        return self._plans[kind]

    def replace(self, plan: Plan) -> None:
        if len(plan.items) > MAX_ITEMS[plan.kind]:
            raise ValueError(f"a {plan.kind.name.lower()} plan holds at most {MAX_ITEMS[plan.kind]} items, "
                             f"got {len(plan.items)}")
        self._plans[plan.kind] = plan
        self.version += 1
        for listener in self._listeners:
            listener()

    def clear(self, kind: PlanKind) -> None:
        self.replace(Plan(kind))

    def set_current(self, seq: int) -> bool:
        """Make mission item ``seq`` the next to fly; False if there is no such item."""
        mission = self._plans[PlanKind.MISSION]
        if not 0 <= seq < len(mission.items):
            return False
        self.replace(Plan(PlanKind.MISSION, mission.items, seq))
        return True
