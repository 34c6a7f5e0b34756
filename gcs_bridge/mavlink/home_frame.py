"""The vehicle's home on the globe, as the mission executor needs it.

The vehicle flies in local NED from home; its plans hold latitudes,
longitudes and AMSL or above-home altitudes. Where home is on the globe is
this bridge's knowledge (``TelemetryContext``: the home every position
message is projected around), so the bridge hands the vehicle this frame
(:class:`vehicle.mission_exec.LocalFrame`), and a plan's positions are
projected exactly as the telemetry projects the vehicle's (PX4's map
projection, :mod:`gcs_bridge.mavlink.geodesy`).
"""

from __future__ import annotations

from dataclasses import dataclass

from gcs_bridge.mavlink.telemetry import TelemetryContext, ned_from_lat_lon
from vehicle.plan import AltitudeReference, GeoPoint


@dataclass(frozen=True, slots=True)
class HomeFrame:
    ctx: TelemetryContext

    def ned_m(self, point: GeoPoint) -> tuple[float, float, float]:
        """(north, east, down) metres from home of a plan position."""
        north, east = ned_from_lat_lon(self.ctx, point.lat_deg, point.lon_deg)
        above_home = point.alt_m if point.alt_ref is AltitudeReference.ABOVE_HOME else point.alt_m - self.ctx.home_alt_m
        return north, east, -above_home
