"""The geofence, as PX4's navigator checks it: pure geometry in local NED metres.

A fence is what a ground station uploads as a FENCE plan (inclusion and
exclusion polygons, MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION/EXCLUSION with
the vertex count in param1; circles, NAV_FENCE_CIRCLE_INCLUSION/EXCLUSION
with the radius in param1), projected by the bridge into local NED around the
origin (the vehicle knows no latitudes). On top of it, PX4's GF_MAX_HOR_DIST
and GF_MAX_VER_DIST bound the distance and the height from home (0: off).

As PX4's ``Geofence::isInsidePolygonOrCircle``, a position passes only if it is
inside *every* inclusion area and outside every exclusion area (areas are
ANDed), the polygon test is PNPOLY with PX4's comparisons (north plays
latitude, east longitude), a point on a circle's edge is outside it.

The containment functions take the math namespace (:mod:`vehicle.mathns`):
one vehicle's floats, or numpy arrays of many positions. Breaches are not
checked every control step. :class:`FenceMonitor` checks at most at
:data:`CHECK_PERIOD_S` (PX4's navigator loop runs the geofence at about that
rate) and, far from every boundary, only when the vehicle could have reached
the nearest one at its fastest speed -- so a swarm's vehicles, which decide
only on a Watch timer, decide for the fence rarely.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

from vehicle.mathns import SCALAR

# PX4's navigator checks the geofence in its loop (about 5 Hz when idle).
CHECK_PERIOD_S = 0.2
# Far from every boundary, the next check is at most this far away.
CHECK_PERIOD_MAX_S = 5.0


class GeofenceAction(enum.IntEnum):
    """GF_ACTION, with PX4's numbers (geofence_result.GF_ACTION_*)."""

    NONE = 0
    WARNING = 1
    HOLD = 2
    RETURN = 3
    TERMINATE = 4
    LAND = 5


class BreachKind(enum.Enum):
    """What was breached, with the STATUSTEXT PX4 main's geofence check sends."""

    MAX_HORIZONTAL = "Geofence: exceeding maximum distance to Home"
    MAX_VERTICAL = "Geofence: exceeding maximum altitude above Home"
    FENCE = "Geofence: approaching or outside geofence"


@dataclass(frozen=True, slots=True)
class FencePolygon:
    """A simple (not self-intersecting) polygon, vertices in order, in local NED metres."""

    inclusion: bool
    north_m: tuple[float, ...]
    east_m: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.north_m) != len(self.east_m):
            raise ValueError("north_m and east_m must hold one value per vertex")
        if len(self.north_m) < 3:
            raise ValueError(f"a fence polygon has at least 3 vertices, got {len(self.north_m)}")
        if not all(math.isfinite(v) for v in self.north_m + self.east_m):
            raise ValueError("fence vertices must be finite")


@dataclass(frozen=True, slots=True)
class FenceCircle:
    inclusion: bool
    centre_n_m: float
    centre_e_m: float
    radius_m: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.radius_m) and self.radius_m > 0.0):
            raise ValueError(f"radius_m must be positive, got {self.radius_m}")
        if not (math.isfinite(self.centre_n_m) and math.isfinite(self.centre_e_m)):
            raise ValueError("a fence circle's centre must be finite")


@dataclass(frozen=True, slots=True)
class Geofence:
    """The areas of one fence plan; empty: no area restricts the vehicle."""

    polygons: tuple[FencePolygon, ...] = ()
    circles: tuple[FenceCircle, ...] = ()

    @property
    def empty(self) -> bool:
        return not self.polygons and not self.circles


# ---- geometry: floats or arrays ------------------------------------------------


def inside_polygon(polygon: FencePolygon, north_m, east_m, ns=SCALAR):
    """PNPOLY as PX4's Geofence::insidePolygon writes it (north for lat, east for lon)."""
    inside = north_m != north_m            # False (or all False) of the right shape
    vn, ve = polygon.north_m, polygon.east_m
    j = len(vn) - 1
    for i in range(len(vn)):
        if ve[j] != ve[i]:                 # PX4 divides by (lon_j - lon_i); such an edge never crosses
            crosses = ((ve[i] >= east_m) != (ve[j] >= east_m)) & \
                (north_m <= (vn[j] - vn[i]) * (east_m - ve[i]) / (ve[j] - ve[i]) + vn[i])
            inside = inside ^ crosses
        j = i
    return inside


def inside_circle(circle: FenceCircle, north_m, east_m, ns=SCALAR):
    """Strictly inside (PX4: dx^2 + dy^2 < r^2)."""
    dn, de = north_m - circle.centre_n_m, east_m - circle.centre_e_m
    return dn * dn + de * de < circle.radius_m * circle.radius_m


def inside_fence(fence: Geofence, north_m, east_m, ns=SCALAR):
    """Inside every inclusion area and outside every exclusion area (PX4's AND of areas)."""
    ok = north_m == north_m                # True where the position is a number
    for p in fence.polygons:
        ok = ok & (inside_polygon(p, north_m, east_m, ns) == p.inclusion)
    for c in fence.circles:
        ok = ok & (inside_circle(c, north_m, east_m, ns) == c.inclusion)
    return ok


def _segment_distance(n, e, n1, e1, n2, e2, ns=SCALAR):
    dn, de = n2 - n1, e2 - e1
    length2 = dn * dn + de * de
    t = ns.clip(((n - n1) * dn + (e - e1) * de) / length2, 0.0, 1.0) if length2 > 0.0 else 0.0
    return ns.hypot(n - (n1 + t * dn), e - (e1 + t * de))


def boundary_distance_m(fence: Geofence, north_m, east_m, ns=SCALAR):
    """Horizontal distance to the nearest edge of any area (inf for an empty fence)."""
    d = math.inf
    for p in fence.polygons:
        vn, ve = p.north_m, p.east_m
        for i in range(len(vn)):
            j = (i + 1) % len(vn)
            d = ns.minimum(d, _segment_distance(north_m, east_m, vn[i], ve[i], vn[j], ve[j], ns))
    for c in fence.circles:
        d = ns.minimum(d, abs(ns.hypot(north_m - c.centre_n_m, east_m - c.centre_e_m) - c.radius_m))
    return d


def areas_containing(fence: Geofence, north_m: float, east_m: float) -> Geofence:
    """The areas a point satisfies (PX4's Geofence::_updateFence keeps only those that
    home -- and, when flying with a GF_ACTION, the vehicle -- satisfy)."""
    return Geofence(tuple(p for p in fence.polygons if inside_polygon(p, north_m, east_m) == p.inclusion),
                    tuple(c for c in fence.circles if inside_circle(c, north_m, east_m) == c.inclusion))


def home_inside_fence(fence: Geofence, home_n_m: float = 0.0, home_e_m: float = 0.0) -> bool:
    """Whether home satisfies the fence's areas (PX4's pre-arm "home inside the fence")."""
    return bool(inside_fence(fence, home_n_m, home_e_m))


@dataclass(frozen=True, slots=True)
class FenceLimits:
    """GF_MAX_HOR_DIST / GF_MAX_VER_DIST in metres from home; 0 (or less) is off."""

    max_horizontal_m: float = 0.0
    max_vertical_m: float = 0.0


def breaches(fence: Geofence, limits: FenceLimits, north_m: float, east_m: float, down_m: float,
             home: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> tuple[BreachKind, ...]:
    """What a position breaches (PX4: dist_xy < GF_MAX_HOR_DIST, dist_z < GF_MAX_VER_DIST
    from home pass; the areas as :func:`inside_fence`)."""
    out = []
    if limits.max_horizontal_m > 0.0 and math.hypot(north_m - home[0], east_m - home[1]) >= limits.max_horizontal_m:
        out.append(BreachKind.MAX_HORIZONTAL)
    if limits.max_vertical_m > 0.0 and home[2] - down_m >= limits.max_vertical_m:
        out.append(BreachKind.MAX_VERTICAL)
    if not fence.empty and not inside_fence(fence, north_m, east_m):
        out.append(BreachKind.FENCE)
    return tuple(out)


def margin_m(fence: Geofence, limits: FenceLimits, north_m: float, east_m: float, down_m: float,
             home: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> tuple[float, float]:
    """(horizontal, vertical) distance to the nearest limit that could be breached (inf: none)."""
    horizontal = boundary_distance_m(fence, north_m, east_m) if not fence.empty else math.inf
    if limits.max_horizontal_m > 0.0:
        horizontal = min(horizontal, abs(limits.max_horizontal_m - math.hypot(north_m - home[0], east_m - home[1])))
    vertical = abs(limits.max_vertical_m - (home[2] - down_m)) if limits.max_vertical_m > 0.0 else math.inf
    return horizontal, vertical


# ---- the monitor: when to check, and what a breach does --------------------------


@dataclass(slots=True)
class FenceMonitor:
    """One vehicle's fence and breach state. ``check`` is pure over its inputs
    apart from remembering what is breached now (a breach acts once, when it
    begins, as PX4's failsafe does; leaving the breach re-arms it)."""

    fence: Geofence = field(default_factory=Geofence)
    breached: tuple[BreachKind, ...] = ()
    next_check_s: float = math.inf
    checks: int = 0

    def set_fence(self, fence: Geofence, now_s: float) -> None:
        self.fence = fence
        self.next_check_s = now_s

    def check(self, now_s: float, north_m: float, east_m: float, down_m: float, limits: FenceLimits,
              home: tuple[float, float, float], speed_max_mps: float, vz_max_mps: float) -> tuple[BreachKind, ...]:
        """The breaches that began now (empty if none did), and the time of the next check."""
        self.checks += 1
        now_breached = breaches(self.fence, limits, north_m, east_m, down_m, home)
        began = tuple(b for b in now_breached if b not in self.breached)
        self.breached = now_breached
        if self.fence.empty and limits.max_horizontal_m <= 0.0 and limits.max_vertical_m <= 0.0:
            self.next_check_s = math.inf
            return began
        h, v = margin_m(self.fence, limits, north_m, east_m, down_m, home)
        soonest = min(h / max(speed_max_mps, 0.1), v / max(vz_max_mps, 0.1), CHECK_PERIOD_MAX_S)
        self.next_check_s = now_s + max(CHECK_PERIOD_S, soonest)
        return began


# ---- a FENCE plan -> a Geofence ---------------------------------------------------

# MAV_CMD numbers of fence items (MAVLink common.xml).
NAV_FENCE_RETURN_POINT = 5000
NAV_FENCE_POLYGON_VERTEX_INCLUSION = 5001
NAV_FENCE_POLYGON_VERTEX_EXCLUSION = 5002
NAV_FENCE_CIRCLE_INCLUSION = 5003
NAV_FENCE_CIRCLE_EXCLUSION = 5004
_VERTEX = (NAV_FENCE_POLYGON_VERTEX_INCLUSION, NAV_FENCE_POLYGON_VERTEX_EXCLUSION)
_CIRCLE = (NAV_FENCE_CIRCLE_INCLUSION, NAV_FENCE_CIRCLE_EXCLUSION)


class FenceError(ValueError):
    """A fence plan that does not describe areas; ``index`` is the offending item."""

    def __init__(self, index: int, reason: str) -> None:
        super().__init__(reason)
        self.index = index


def fence_from_items(items, project) -> Geofence:
    """The Geofence of a FENCE plan's items (vehicle.plan.PlanItem), each position
    turned into local (north, east) metres by ``project(lat_deg, lon_deg)``.
    A polygon is ``param1`` consecutive vertices of the same kind, as PX4 stores
    them; a return point is skipped (PX4 does not use it either). FenceError
    says which item breaks the plan."""
    polygons: list[FencePolygon] = []
    circles: list[FenceCircle] = []
    i = 0
    while i < len(items):
        item = items[i]
        if item.command == NAV_FENCE_RETURN_POINT:
            i += 1
            continue
        if item.position is None:
            raise FenceError(i, f"Fence: item {i} has no position")
        if item.command in _CIRCLE:
            north, east = project(item.position.lat_deg, item.position.lon_deg)
            radius = item.params[0]
            if not (math.isfinite(radius) and radius > 0.0):
                raise FenceError(i, f"Fence: circle {i} radius {radius} must be positive")
            circles.append(FenceCircle(item.command == NAV_FENCE_CIRCLE_INCLUSION, north, east, radius))
            i += 1
            continue
        if item.command not in _VERTEX:
            raise FenceError(i, f"Fence: command {item.command} is not a fence item")
        count = int(item.params[0] + 0.5) if math.isfinite(item.params[0]) else 0
        if count < 3:
            raise FenceError(i, "Fence: too few vertices")
        group = items[i:i + count]
        if len(group) < count or any(v.command != item.command or v.position is None
                                     or int(v.params[0] + 0.5) != count for v in group):
            raise FenceError(i, f"Fence: polygon at item {i} needs {count} vertices of the same kind")
        ne = [project(v.position.lat_deg, v.position.lon_deg) for v in group]
        polygons.append(FencePolygon(item.command == NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                                     tuple(float(n) for n, _ in ne), tuple(float(e) for _, e in ne)))
        i += count
    return Geofence(tuple(polygons), tuple(circles))
