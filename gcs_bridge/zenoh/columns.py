"""The swarm's columnar sample: every vehicle of a worker in one JSON object of
equal-length arrays (pure numpy over snapshots, no session).

A ground station that draws a thousand vehicles wants one sample per update,
not a thousand per tick. ``<prefix>/swarm/<worker>/state`` carries, for the
worker's vehicles in a fixed order:

================  =======================================================
vehicle_id        the key chunk of the vehicle's own keys (1 + instance)
sysid, network    its MAVLink system id and network
time_boot_ms      simulated time of the snapshot, ms
lat, lon          degE7            (GLOBAL_POSITION_INT's fields and units)
alt               mm above MSL
relative_alt      mm above home
vx, vy, vz        cm/s, NED (vz positive down)
hdg               cdeg, 0..35999
roll, pitch, yaw  rad, float32     (ATTITUDE's)
armed             true / false
mode              flight-mode name (HOLD, OFFBOARD, ...)
landed_state      ON_GROUND, IN_AIR, TAKEOFF, LANDING
================  =======================================================

The numbers are the ones the per-vehicle keys and MAVLink carry for the same
instant: the same geodesy (PX4's projection) around each vehicle's home, the same
rounding (half to even), clamping and float32 rounding as the encoders in
``gcs_bridge.mavlink.telemetry`` -- computed over arrays instead of one
pymavlink message per vehicle (a test holds the two equal).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from gcs_bridge.mavlink.geodesy import reproject
from gcs_bridge.mavlink.telemetry import TelemetryContext
from gcs_bridge.zenoh.keys import VehicleIdentity
from gcs_bridge.zenoh.payloads import dumps
from vehicle.interface import Snapshot
from vehicle.mathns import ARRAY, stack

SWARM_FIELDS: tuple[str, ...] = (
    "vehicle_id", "sysid", "network", "time_boot_ms",
    "lat", "lon", "alt", "relative_alt", "vx", "vy", "vz", "hdg",
    "roll", "pitch", "yaw",
    "armed", "mode", "landed_state",
)

INT32 = (-(2**31), 2**31 - 1)
INT16 = (-32768, 32767)


class SwarmStateEncoder:
    """Snapshots of a fixed list of vehicles -> the columnar JSON sample.

    ``identities[i]`` and ``contexts[i]`` (its home) describe vehicle i; the
    per-vehicle constants are arrays built once here.
    """

    def __init__(self, identities: Sequence[VehicleIdentity], contexts: Sequence[TelemetryContext]) -> None:
        if len(identities) != len(contexts):
            raise ValueError(f"identities ({len(identities)}) and contexts ({len(contexts)}) must have one entry per vehicle")
        if not identities:
            raise ValueError("identities: a swarm sample needs at least one vehicle")
        self.count = len(identities)
        self._vehicle_id = np.array([i.vehicle_id for i in identities], dtype=np.int64)
        self._sysid = np.array([i.sysid for i in identities], dtype=np.int64)
        self._network = np.array([i.network for i in identities], dtype=np.int64)
        self._home_lat_deg = np.array([c.home_lat_deg for c in contexts])
        self._home_lon_deg = np.array([c.home_lon_deg for c in contexts])
        self._home_alt_m = np.array([c.home_alt_m for c in contexts])
        self._map_refs = stack([c.map_ref for c in contexts])      # each vehicle's home, as arrays

    def columns(self, snapshots: Sequence[Snapshot]) -> dict[str, np.ndarray | list]:
        """The sample's fields, each an array (or list of names) of length ``count``."""
        if len(snapshots) != self.count:
            raise ValueError(f"snapshots: expected {self.count}, got {len(snapshots)}")
        north, east, down = _rows([s.position_ned_m for s in snapshots])
        vn, ve, vd = _rows([s.velocity_ned_mps for s in snapshots])
        roll, pitch, yaw = _rows([(s.roll_rad, s.pitch_rad, s.yaw_rad) for s in snapshots])
        lat, lon = reproject(self._map_refs, north, east, ARRAY)   # the geodesy of GLOBAL_POSITION_INT
        return {
            "vehicle_id": self._vehicle_id,
            "sysid": self._sysid,
            "network": self._network,
            "time_boot_ms": np.array([s.time_boot_ms for s in snapshots], dtype=np.int64),
            "lat": _rint(lat * 1e7),
            "lon": _rint(lon * 1e7),
            "alt": _clamp_int((self._home_alt_m - down) * 1000.0, *INT32),
            "relative_alt": _clamp_int(-down * 1000.0, *INT32),
            "vx": _clamp_int(vn * 100.0, *INT16),
            "vy": _clamp_int(ve * 100.0, *INT16),
            "vz": _clamp_int(vd * 100.0, *INT16),
            "hdg": np.mod(_rint(np.where(np.isfinite(yaw), np.degrees(yaw) * 100.0, 0.0)), 36000),
            "roll": _float32(roll),
            "pitch": _float32(pitch),
            "yaw": _float32(yaw),
            "armed": np.array([s.armed for s in snapshots], dtype=bool),
            "mode": [s.mode.name for s in snapshots],
            "landed_state": [s.landed_state.name for s in snapshots],
        }

    def encode(self, snapshots: Sequence[Snapshot]) -> bytes:
        return dumps(self.columns(snapshots))


def _rows(triples: list) -> np.ndarray:
    """[(a, b, c), ...] -> a (3, N) array whose rows are contiguous (orjson writes only those)."""
    return np.ascontiguousarray(np.array(triples, dtype=np.float64).reshape(-1, 3).T)


def _float32(x: np.ndarray) -> np.ndarray:
    """What a MAVLink float field carries: rounded to float32, widened back."""
    return x.astype(np.float32).astype(np.float64)


def _rint(x: np.ndarray) -> np.ndarray:
    """int(round(x)) elementwise: half to even, like Python's round."""
    return np.rint(x).astype(np.int64)


def _clamp_int(x: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """telemetry._clamp_int over an array: rounded and clamped; 0 where not finite."""
    finite = np.isfinite(x)
    return np.where(finite, np.clip(np.rint(np.where(finite, x, 0.0)), lo, hi), 0.0).astype(np.int64)
