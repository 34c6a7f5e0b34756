"""Where RTL goes: home or a rally point, as PX4's RTL chooses (RTL_TYPE).

PX4 main's RTL_TYPE 0 returns to the closest safe point, home or a rally
point, by the direct path; RTL_TYPE 1 to the closest rally point (or mission
landing) and home only when there is none. Types 2 and 3 follow the mission
and are not flown here: they fall back to type 0. Rally points are local NED
metres (the bridge projects the RALLY plan); the vehicle lands at the chosen
point's position on the ground (the ground is flat: a rally point's altitude
is not used).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass


class RtlDestinationKind(enum.Enum):
    HOME = "home"
    RALLY = "rally point"


@dataclass(frozen=True, slots=True)
class RallyPoint:
    north_m: float
    east_m: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.north_m) and math.isfinite(self.east_m)):
            raise ValueError("a rally point must be finite")


@dataclass(frozen=True, slots=True)
class RtlDestination:
    kind: RtlDestinationKind
    north_m: float
    east_m: float


def rtl_destination(north_m: float, east_m: float, home_n_m: float, home_e_m: float,
                    rally: tuple[RallyPoint, ...], rtl_type: int) -> RtlDestination:
    """The destination RTL flies to from (north_m, east_m)."""
    home = RtlDestination(RtlDestinationKind.HOME, home_n_m, home_e_m)
    nearest = min(rally, key=lambda p: math.hypot(p.north_m - north_m, p.east_m - east_m), default=None)
    if nearest is None:
        return home
    point = RtlDestination(RtlDestinationKind.RALLY, nearest.north_m, nearest.east_m)
    if rtl_type == 1:
        return point
    d_home = math.hypot(home_n_m - north_m, home_e_m - east_m)
    d_rally = math.hypot(nearest.north_m - north_m, nearest.east_m - east_m)
    return point if d_rally < d_home else home
