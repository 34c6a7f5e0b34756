"""A swarm worker's telemetry streams, encoded for its whole fleet at once.

Every vehicle of a worker starts with the same stream rates on each link, so
one :class:`~gcs_bridge.mavlink.telemetry.SharedSchedule` per link says what
is due for all of them, and at such an instant the same messages are due for
hundreds of vehicles. :class:`FleetStreams` then encodes each due message for
all of them in one pass, from the fleet's readout (one (rows, N) array per
physics step, :meth:`vehicle.fleet.Fleet.readout`) and without a Snapshot per
vehicle:

* :class:`FleetColumns` is what the field math reads of a snapshot
  (:mod:`gcs_bridge.mavlink.fields`), one numpy element per vehicle, derived
  from the readout the way ``FleetVehicle.snapshot`` derives it;
* the same field functions as the per-vehicle encoders, on ``ARRAY_FIELDS``;
* payload rows, frames and CRCs for all vehicles (:mod:`gcs_bridge.mavlink.batch`);
* one buffer per link name, sliced per vehicle: one datagram per vehicle,
  link and instant, sent at once (or behind what that link already queued
  at this instant: its events, its own timers' messages).

A vehicle whose rates a client changed on a link has left that link's shared
schedule (``LinkState.set_interval``); its node sends that link's streams per
vehicle again, and the batch skips it. The frames are the per-vehicle path's
bytes exactly (pymavlink's, tests pin it), with each link's own sequence
numbers and counters.

Vehicle events (STATUSTEXT) used to leave with each vehicle's stream timer;
the vehicles of a shared schedule run no timer of their own, so the batch
reads their events when the fleet's mode logic has decided something since
the last look (``Fleet.decisions``; commands arrive as input and are answered
at once) and at least once per second of simulated time.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from functools import cached_property
from typing import TYPE_CHECKING, Any

import numpy as np

from gcs_bridge.mavlink import batch
from gcs_bridge.mavlink.fields import ARRAY_FIELDS, FIELDS, MESSAGE_CLASSES, MODE_FLAGS
from gcs_bridge.mavlink.geodesy import MapReference
from gcs_bridge.mavlink.telemetry import SharedSchedule
from vehicle.dynamics import PlantIndex, euler_from_quaternion
from vehicle.interface import FlightMode, Health, boot_ms
from vehicle.mathns import ARRAY, stack

if TYPE_CHECKING:
    from gcs_bridge.mavlink.link import UdpLink, VehicleEndpoint
    from gcs_bridge.mavlink.node import MavlinkNode

EVENT_SWEEP_S = 1.0          # read every vehicle's events at least this often (simulated seconds)

# The rows of Fleet.readout(): the plant state (PlantIndex), then these.
_S = PlantIndex.SIZE
ROW_ACCELERATION = slice(_S, _S + 3)
ROW_VOLTAGES = slice(_S + 3, _S + 7)
ROW_BATTERY_V = _S + 7
ROW_CURRENT_A = _S + 8
ROW_CONSUMED_MAH = _S + 9
ROW_REMAINING = _S + 10
READOUT_ROWS = _S + 15        # ... thrust, three torques

_CUSTOM_MODE = {mode: mode.px4_custom_mode for mode in FlightMode}
_FLAGS = {mode: MODE_FLAGS.get(mode, 0) for mode in FlightMode}


@dataclass(frozen=True, slots=True)
class BatteryColumns:
    voltage_v: Any
    current_a: Any
    consumed_mah: Any
    remaining: Any


@dataclass(frozen=True, slots=True)
class HealthColumns:
    """The vehicles' Health (vehicle.interface.Health), a bool array per field."""

    gps_ok: np.ndarray
    battery_ok: np.ndarray
    motors_ok: np.ndarray
    prearm_ok: np.ndarray
    failsafe: np.ndarray
    crashed: np.ndarray


_HEALTH_FIELDS = tuple(f.name for f in fields(HealthColumns))
assert _HEALTH_FIELDS == tuple(f.name for f in fields(Health))


@dataclass(frozen=True, slots=True)
class ModeColumns:
    """The vehicles' flight modes as what HEARTBEAT needs of them."""

    custom: np.ndarray      # PX4 custom mode
    flags: np.ndarray       # base_mode bits of the mode (fields.MODE_FLAGS)


@dataclass(frozen=True, slots=True)
class CommColumns:
    """Each vehicle's CommStats (telemetry.CommStats.from_counts over arrays)."""

    errors_comm: np.ndarray
    drop_rate_comm: np.ndarray
    errors_count1: np.ndarray | int = 0
    errors_count2: np.ndarray | int = 0
    errors_count3: np.ndarray | int = 0
    errors_count4: np.ndarray | int = 0

    @classmethod
    def from_counts(cls, errors: np.ndarray, received: np.ndarray, dropped: np.ndarray | None = None,
                    counts: np.ndarray | None = None) -> CommColumns:
        """``counts``: errors_count1..4, shape (n, 4)."""
        dropped = errors if dropped is None else dropped
        total = dropped + received
        rate = np.where(total == 0, 0.0, np.rint(10000 * dropped / np.maximum(total, 1)))
        c = np.zeros((len(errors), 4), np.int64) if counts is None else np.minimum(counts, 0xFFFF)
        return cls(np.minimum(errors, 0xFFFF), np.minimum(rate, 10000), c[:, 0], c[:, 1], c[:, 2], c[:, 3])


class FleetColumns:
    """What the field math reads of a Snapshot, for n vehicles at one instant:
    the attribute names of :class:`~vehicle.interface.Snapshot`, an array of n
    (or one value for all) each. Derived values are computed on first use, the
    way ``FleetVehicle.snapshot`` computes them from the same readout."""

    def __init__(self, time_s: float, readout: np.ndarray, gear_inverse, rotor_speed_max_radps,
                 modes: Sequence[Any]) -> None:
        if readout.shape[0] != READOUT_ROWS:
            raise ValueError(f"a fleet readout has {READOUT_ROWS} rows, got {readout.shape[0]}")
        self.time_s = time_s
        self.time_boot_ms = boot_ms(time_s)
        self.time_usec = int(time_s * 1e6 + 0.5)            # Snapshot.time_usec
        r = self._readout = readout
        self.position_ned_m = (r[0], r[1], r[2])
        self.velocity_ned_mps = (r[3], r[4], r[5])
        self.q_wxyz = tuple(r[PlantIndex.QUATERNION])
        self.omega_frd_radps = tuple(r[PlantIndex.BODY_RATES])
        self.altitude_m = -r[2]
        self.battery = BatteryColumns(r[ROW_BATTERY_V], r[ROW_CURRENT_A], r[ROW_CONSUMED_MAH], r[ROW_REMAINING])
        self._gear_inverse = gear_inverse
        self._rotor_speed_max = rotor_speed_max_radps
        self._modes = modes

    @cached_property
    def _euler(self) -> tuple:
        return euler_from_quaternion(*self.q_wxyz, ARRAY)

    @property
    def roll_rad(self):
        return self._euler[0]

    @property
    def pitch_rad(self):
        return self._euler[1]

    @property
    def yaw_rad(self):
        return self._euler[2]

    @cached_property
    def motor_output(self) -> tuple:
        """Rotor speed over its maximum, at most 1 (build_snapshot's motor_output)."""
        g, w_max = self._gear_inverse, self._rotor_speed_max
        return tuple(np.minimum(1.0, (w * g) / w_max) for w in self._readout[PlantIndex.MOTOR_SPEEDS])

    @cached_property
    def armed(self) -> np.ndarray:
        return np.fromiter((m.armed for m in self._modes), bool, len(self._modes))

    @cached_property
    def mode(self) -> ModeColumns:
        n = len(self._modes)
        return ModeColumns(np.fromiter((_CUSTOM_MODE[m.mode] for m in self._modes), np.int64, n),
                           np.fromiter((_FLAGS[m.mode] for m in self._modes), np.int64, n))

    @cached_property
    def home_ned_m(self) -> tuple:
        """Each vehicle's home (FlightModes.home_ned_m), one array per axis."""
        homes = np.array([m.home_ned_m for m in self._modes], dtype=float).reshape(-1, 3)
        return homes[:, 0], homes[:, 1], homes[:, 2]

    @cached_property
    def landed_state(self) -> np.ndarray:
        return np.fromiter((int(m.landed_state) for m in self._modes), np.int64, len(self._modes))

    @cached_property
    def health(self) -> HealthColumns:
        """Each vehicle's Health (the modes' health()), one bool array per field."""
        healths = [m.health() for m in self._modes]
        n = len(healths)
        return HealthColumns(*(np.fromiter((getattr(h, f) for h in healths), bool, n) for f in _HEALTH_FIELDS))


class ContextColumns:
    """What the field math reads of a TelemetryContext, for n vehicles; ``comm``
    is set per instant (each vehicle's node counts its own link health)."""

    def __init__(self, contexts: Sequence[Any]) -> None:
        self.home_lat_deg = _column([c.home_lat_deg for c in contexts])
        self.home_lon_deg = _column([c.home_lon_deg for c in contexts])
        self.home_alt_m = _column([c.home_alt_m for c in contexts])
        self.map_ref: MapReference = stack([c.map_ref for c in contexts])
        self.comm: CommColumns | None = None


@dataclass(frozen=True, slots=True)
class _Members:
    """The vehicles still on one shared schedule: their rows in the batch, links, nodes."""

    rows: np.ndarray | None      # positions among the batch's vehicles; None: all of them
    links: list[UdpLink]
    nodes: list[MavlinkNode]
    sysid: Any
    compid: Any


class FleetStreams:
    """The streams of every link on a shared schedule, for a fleet's vehicles.

    ``endpoints[k].vehicle`` is a vehicle of ``fleet`` (``.index`` its column,
    ``.airframe``, ``.modes``), and ``schedules`` the shared schedules their
    nodes were built on. The bridge calls ``deadline()`` and ``on_timer(now)``
    and flushes the links ``on_timer`` returns.
    """

    def __init__(self, fleet, endpoints: Sequence[VehicleEndpoint], schedules: dict[str, SharedSchedule]) -> None:
        self._fleet = fleet
        self._endpoints = list(endpoints)
        vehicles = [e.vehicle for e in self._endpoints]
        columns = np.array([v.index for v in vehicles])
        self._columns = None if np.array_equal(columns, np.arange(fleet.n)) else columns
        self._gear_inverse = _column([1.0 / v.airframe.gear_ratio for v in vehicles])
        self._rotor_speed_max = _column([v.airframe.rotor_speed_max_radps for v in vehicles])
        self._modes = [v.modes for v in vehicles]
        self._ctx = ContextColumns([e.node.ctx for e in self._endpoints])
        self._schedules = dict(schedules)
        self._members: dict[str, tuple[int, _Members]] = {}
        self._decisions_seen = getattr(fleet, "decisions", None)
        self._swept_s = -math.inf
        self.batches = 0            # (link, message) batches encoded
        self.frames = 0             # frames they held

    @property
    def vehicles(self) -> int:
        return len(self._endpoints)

    def deadline(self) -> float | None:
        times = [d for d in (s.streams.deadline() for s in self._schedules.values()) if d is not None]
        return min(times) if times else None

    def members(self, link: str) -> _Members:
        """The vehicles whose ``link`` is still on its shared schedule."""
        schedule = self._schedules[link]
        cached = self._members.get(link)
        if cached is not None and cached[0] == schedule.version:
            return cached[1]
        rows = [k for k, e in enumerate(self._endpoints) if e.node.links[link].shared is schedule]
        ctxs = [self._endpoints[k].node.ctx for k in rows]
        members = _Members(
            rows=None if len(rows) == len(self._endpoints) else np.array(rows, dtype=np.intp),
            links=[self._endpoints[k].links[link] for k in rows],
            nodes=[self._endpoints[k].node for k in rows],
            sysid=_column([c.sysid for c in ctxs], np.uint8),
            compid=_column([c.compid for c in ctxs], np.uint8),
        )
        self._members[link] = (schedule.version, members)
        return members

    def on_timer(self, now_s: float) -> list[UdpLink]:
        """Send every shared stream due at ``now_s`` on the member links (and the
        vehicles' events, see the module docstring). A link that had frames of
        this instant queued gets the batch's behind them; those links are
        returned, to flush."""
        due: dict[str, list[str]] = {}
        limit = now_s + 1e-12
        for name, schedule in self._schedules.items():
            d = schedule.streams.deadline()
            if d is not None and d <= limit:
                names = schedule.streams.due(now_s)
                if names:
                    due[name] = names
        touched: list[UdpLink] = []
        fleet = self._fleet
        decisions = getattr(fleet, "decisions", None)
        if decisions != self._decisions_seen or now_s - self._swept_s >= EVENT_SWEEP_S:
            self._decisions_seen, self._swept_s = decisions, now_s
            for e in self._endpoints:
                if e.queue_events():
                    touched.extend(e.links.values())
        if not due:
            return touched
        readout = fleet.readout()
        if self._columns is not None:
            readout = readout[:, self._columns]
        cols = FleetColumns(fleet.time_s, readout, self._gear_inverse, self._rotor_speed_max, self._modes)
        ctx = self._ctx
        ctx.comm = None
        n = len(self._endpoints)
        payloads: dict[str, np.ndarray] = {}
        for link, names in due.items():
            m = self.members(link)
            if not m.links:
                continue
            seq = np.fromiter((lk.framer.seq for lk in m.links), np.int64, len(m.links))
            frames, lengths = [], []
            for j, name in enumerate(names):
                rows = payloads.get(name)
                if rows is None:
                    if name == "SYS_STATUS" and ctx.comm is None:
                        ctx.comm = self._comm()
                    rows = payloads[name] = batch.packer(MESSAGE_CLASSES[name]).pack(
                        FIELDS[name](cols, ctx, ARRAY_FIELDS), n)
                if m.rows is not None:
                    rows = rows[m.rows]
                f, length = batch.frame_rows(batch.packer(MESSAGE_CLASSES[name]), rows, (seq + j) & 0xFF,
                                             m.sysid, m.compid)
                frames.append(f)
                lengths.append(length)
            data, ends = batch.concatenate_rows(frames, lengths)
            count = len(names)
            start = 0
            for lk, node, end in zip(m.links, m.nodes, ends.tolist()):
                if lk.send_built(data[start:end], count):
                    touched.append(lk)
                node.counters.sent += count
                start = end
            self.batches += count
            self.frames += count * len(m.links)
        return touched

    def _comm(self) -> CommColumns:
        nodes = [e.node for e in self._endpoints]
        n = len(nodes)
        rows = [x.comm_counts() for x in nodes]
        errors = np.fromiter((r[0] for r in rows), np.int64, n)
        received = np.fromiter((r[1] for r in rows), np.int64, n)
        dropped = np.fromiter((r[2] for r in rows), np.int64, n)
        counts = np.array([r[3] for r in rows], np.int64).reshape(n, 4)
        return CommColumns.from_counts(errors, received, dropped, counts)


def _column(values: list, dtype=None):
    """A per-vehicle value: one plain value when every vehicle has the same."""
    if values and all(v == values[0] for v in values):
        return values[0]
    return np.array(values, dtype=dtype)
