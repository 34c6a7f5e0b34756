"""The fence and rally plans, handed to the vehicle in its own frame (local NED).

The vehicle keeps the plans a ground station uploads as they came (latitudes,
longitudes: vehicle.plan), but it checks its fence and chooses its rally point
in local NED metres and knows no latitudes. :class:`PlanGeometry` projects a
newly stored FENCE or RALLY plan around the origin as PX4 projects positions
(gcs_bridge.mavlink.geodesy) and submits it as
:class:`~vehicle.interface.UseGeofence` / :class:`~vehicle.interface.UseRallyPoints`.
Sans-I/O: ``sync()`` after anything that may have replaced a plan.
"""

from __future__ import annotations

from gcs_bridge.mavlink.outbox import EVERYONE, Outgoing, StatusTextEncoder, VehicleAPI
from gcs_bridge.mavlink.telemetry import TelemetryContext, ned_from_lat_lon
from vehicle.geofence import FenceError, Geofence, fence_from_items
from vehicle.interface import Severity, UseGeofence, UseRallyPoints
from vehicle.plan import PlanKind, PlanStore
from vehicle.rally import RallyPoint


def project_fence(items, ctx: TelemetryContext) -> Geofence:
    """A FENCE plan's areas in local NED (FenceError if the items are not areas)."""
    return fence_from_items(items, lambda lat, lon: ned_from_lat_lon(ctx, lat, lon))


def project_rally(items, ctx: TelemetryContext) -> tuple[RallyPoint, ...]:
    return tuple(RallyPoint(*ned_from_lat_lon(ctx, it.position.lat_deg, it.position.lon_deg))
                 for it in items if it.position is not None)


class PlanGeometry:
    def __init__(self, vehicle: VehicleAPI, ctx: TelemetryContext, plans: PlanStore | None,
                 texts: StatusTextEncoder) -> None:
        self._vehicle = vehicle
        self._ctx = ctx
        self._plans = plans
        self._texts = texts
        self._seen: dict[PlanKind, object] = {}

    def sync(self) -> list[Outgoing]:
        """Submit the fence and the rally points if their plans changed since the last call."""
        plans = self._plans
        if plans is None:
            return []
        out: list[Outgoing] = []
        for kind in (PlanKind.FENCE, PlanKind.RALLY):
            plan = plans.get(kind)
            if self._seen.get(kind) is plan:
                continue
            self._seen[kind] = plan
            if kind is PlanKind.FENCE:
                try:
                    fence = project_fence(plan.items, self._ctx)
                except FenceError as exc:     # uploads are checked first; a plan stored another way
                    out += [Outgoing(m, EVERYONE) for m in self._texts.encode(Severity.CRITICAL, str(exc))]
                    fence = Geofence()
                self._vehicle.submit(UseGeofence(fence))
            else:
                self._vehicle.submit(UseRallyPoints(project_rally(plan.items, self._ctx)))
        return out
