"""Telemetry: Snapshot -> MAVLink message objects, and when to send each stream.

Two sans-I/O pieces, no sockets and no clock:

* one encoder per stream, ``encode_<name>(snapshot, ctx) -> MAVLink_message``.
  Every value comes from the one snapshot passed in, so the messages sent at
  one instant agree with each other. ``ENCODERS`` maps the MAVLink message name
  to its encoder; the zenoh mirror reuses the same table. The field math is
  :mod:`gcs_bridge.mavlink.fields`, which the swarm's batch encoder runs on
  a whole fleet's arrays.
* :class:`StreamScheduler`: per-link stream rates on absolute time slots
  (slot k of a stream at rate r is at k/r seconds of simulated time), so the
  schedule never drifts however late the caller is, and SET_MESSAGE_INTERVAL
  semantics (-1 disable, 0 default rate).

Message objects are returned unpacked: a link frames them with its own
sequence numbers when it sends them (:mod:`gcs_bridge.mavlink.framing`).

Positions are projected around the home position (``TelemetryContext``) as
PX4 projects them (:mod:`gcs_bridge.mavlink.geodesy`: azimuthal equidistant on
a 6 371 km sphere), so a ground station sees what PX4 would report.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace

from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink import fields
from gcs_bridge.mavlink.fields import SCALAR_FIELDS, UINT16_MAX
from gcs_bridge.mavlink.geodesy import MapReference, project, reproject
from vehicle.interface import Snapshot


# PX4 SITL's default home (Zurich Irchel park), so logs and screenshots look familiar.
DEFAULT_HOME = (47.397742, 8.545594, 488.0)


@dataclass(frozen=True, slots=True)
class CommStats:
    """Link health the vehicle reports about itself in SYS_STATUS.

    errors_comm: datagrams or frames we could not use (bad CRC, truncated,
    unknown message); drop_rate_comm: everything dropped (those, and input
    shed or lost in the socket) as a share of all that arrived, in
    centi-percent (0..10000) as MAVLink defines it; errors_count1..4: the
    drops by reason (gcs_bridge.mavlink.intake).
    """

    errors_comm: int = 0
    drop_rate_comm: int = 0
    errors_count1: int = 0      # bad CRC (autopilot-specific, MAVLink says; PX4 sends 0)
    errors_count2: int = 0      # shed by the input bound (a peer's queue full)
    errors_count3: int = 0      # lost in the socket's buffer (the kernel's count)
    errors_count4: int = 0      # rejected by a link's frame filter (unsigned while signing)

    @classmethod
    def from_counts(cls, errors: int, received: int, dropped: int | None = None,
                    counts: tuple[int, int, int, int] = (0, 0, 0, 0)) -> CommStats:
        """``dropped``: everything not handled (errors by default), the share
        drop_rate_comm reports; ``counts``: errors_count1..4. Each clamps at 65535."""
        dropped = errors if dropped is None else dropped
        total = dropped + received
        rate = 0 if total == 0 else round(10000 * dropped / total)
        c1, c2, c3, c4 = (min(c, UINT16_MAX) for c in counts)
        return cls(min(errors, UINT16_MAX), min(rate, 10000), c1, c2, c3, c4)


# AUTOPILOT_VERSION.uid: "mq" in the top bytes, the vehicle id below.
UID_PREFIX = 0x6D71_0000_0000_0000


@dataclass(frozen=True, slots=True)
class TelemetryContext:
    """What an encoder needs besides the snapshot: who we are and where home is.

    ``instance``: the vehicle's place in a swarm (gcs_bridge.mavlink.layout).
    Sysids repeat from one MAVLink network to the next, so what must be unique
    across a swarm (the uid) comes from the instance; without one (a vehicle
    built by hand) the sysid stands in, which is the same in network 0.
    """

    sysid: int = 1
    compid: int = mavlink2.MAV_COMP_ID_AUTOPILOT1
    home_lat_deg: float = DEFAULT_HOME[0]
    home_lon_deg: float = DEFAULT_HOME[1]
    home_alt_m: float = DEFAULT_HOME[2]     # AMSL
    comm: CommStats = field(default_factory=CommStats)
    instance: int | None = None
    map_ref: MapReference = field(init=False, repr=False, compare=False)    # home, for the projection

    def __post_init__(self) -> None:
        if not 1 <= self.sysid <= 255:
            raise ValueError(f"sysid must be 1..255, got {self.sysid}")
        if self.instance is not None and not 0 <= self.instance < 2**32:
            raise ValueError(f"instance must be a non-negative 32-bit number, got {self.instance}")
        if not -90.0 <= self.home_lat_deg <= 90.0 or not -180.0 <= self.home_lon_deg <= 180.0:
            raise ValueError(f"home ({self.home_lat_deg}, {self.home_lon_deg}) is not a latitude/longitude")
        if not math.isfinite(self.home_alt_m):
            raise ValueError(f"home altitude must be finite, got {self.home_alt_m}")
        object.__setattr__(self, "map_ref", MapReference.at(self.home_lat_deg, self.home_lon_deg))

    @property
    def vehicle_id(self) -> int:
        """1 + instance (zenoh keys); the sysid when no instance was given."""
        return self.sysid if self.instance is None else 1 + self.instance

    @property
    def uid(self) -> int:
        """AUTOPILOT_VERSION.uid: stable for a vehicle id, distinct across a swarm."""
        return UID_PREFIX | self.vehicle_id


# ---- geodesy -----------------------------------------------------------------


def lat_lon_from_ned(ctx: TelemetryContext, north_m: float, east_m: float) -> tuple[float, float]:
    """A local NED offset from home -> latitude, longitude in degrees, as PX4 reports it."""
    return reproject(ctx.map_ref, north_m, east_m)


def ned_from_lat_lon(ctx: TelemetryContext, lat_deg: float, lon_deg: float) -> tuple[float, float]:
    """Inverse of :func:`lat_lon_from_ned` (for SET_POSITION_TARGET_GLOBAL_INT)."""
    return project(ctx.map_ref, lat_deg, lon_deg)


def _clamp_int(value: float, lo: int, hi: int) -> int:
    """Round half to even and clamp; 0 for NaN or an infinity."""
    return SCALAR_FIELDS.clamp_int(value, lo, hi)


# ---- the encoders: the field math of gcs_bridge.mavlink.fields, as pymavlink messages ----


def base_mode(snap: Snapshot) -> int:
    return fields.base_mode(snap, SCALAR_FIELDS)


def _encoder(name: str) -> Callable[[Snapshot, TelemetryContext], mavlink2.MAVLink_message]:
    message_class, field_values = fields.MESSAGE_CLASSES[name], fields.FIELDS[name]

    def encode_stream(snap: Snapshot, ctx: TelemetryContext) -> mavlink2.MAVLink_message:
        return message_class(*field_values(snap, ctx, SCALAR_FIELDS))

    encode_stream.__name__ = encode_stream.__qualname__ = f"encode_{name.lower()}"
    encode_stream.__doc__ = f"{name} of one snapshot ({field_values.__module__}.{field_values.__name__})."
    return encode_stream


encode_heartbeat = _encoder("HEARTBEAT")
encode_sys_status = _encoder("SYS_STATUS")
encode_attitude = _encoder("ATTITUDE")
encode_attitude_quaternion = _encoder("ATTITUDE_QUATERNION")
encode_local_position_ned = _encoder("LOCAL_POSITION_NED")
encode_global_position_int = _encoder("GLOBAL_POSITION_INT")
encode_gps_raw_int = _encoder("GPS_RAW_INT")
encode_battery_status = _encoder("BATTERY_STATUS")
encode_extended_sys_state = _encoder("EXTENDED_SYS_STATE")
encode_home_position = _encoder("HOME_POSITION")
encode_vfr_hud = _encoder("VFR_HUD")
encode_servo_output_raw = _encoder("SERVO_OUTPUT_RAW")
encode_actuator_output_status = _encoder("ACTUATOR_OUTPUT_STATUS")


Encoder = Callable[[Snapshot, TelemetryContext], "mavlink2.MAVLink_message"]

ENCODERS: dict[str, Encoder] = {
    "HEARTBEAT": encode_heartbeat,
    "SYS_STATUS": encode_sys_status,
    "ATTITUDE": encode_attitude,
    "ATTITUDE_QUATERNION": encode_attitude_quaternion,
    "LOCAL_POSITION_NED": encode_local_position_ned,
    "GLOBAL_POSITION_INT": encode_global_position_int,
    "GPS_RAW_INT": encode_gps_raw_int,
    "BATTERY_STATUS": encode_battery_status,
    "EXTENDED_SYS_STATE": encode_extended_sys_state,
    "HOME_POSITION": encode_home_position,
    "VFR_HUD": encode_vfr_hud,
    "SERVO_OUTPUT_RAW": encode_servo_output_raw,
    "ACTUATOR_OUTPUT_STATUS": encode_actuator_output_status,
}

MSGID_BY_NAME: dict[str, int] = {
    name: getattr(mavlink2, f"MAVLINK_MSG_ID_{name}") for name in ENCODERS
}
NAME_BY_MSGID: dict[int, str] = {msgid: name for name, msgid in MSGID_BY_NAME.items()}


def encode(name: str, snap: Snapshot, ctx: TelemetryContext) -> mavlink2.MAVLink_message:
    """Encode one stream by its MAVLink name; KeyError for a message we cannot produce."""
    return ENCODERS[name](snap, ctx)


# What an encoder reads besides the snapshot and the vehicle's identity and home:
# SYS_STATUS carries the comm stats of the MAVLink node that sends it.
PER_SENDER = frozenset({"SYS_STATUS"})


class MessageCache:
    """The messages of the latest snapshot, encoded once for all who send them.

    The MAVLink links and the zenoh mirror send the same streams at the same
    instants (the mirror follows the API link's rates), each from the vehicle's
    one snapshot of that instant. Sharing the encoded message makes "the same
    numbers on both" hold by construction and saves the second sender a
    pymavlink constructor per sample (about 10 us on the cold cache of a
    wake-up). The key is the snapshot's identity: ``Vehicle.snapshot`` returns
    one frozen object per step, and the cache holds it, so an identity is never
    reused. Everyone shares this cache's ``ctx``; ``comm`` is the caller's own,
    and what reads it (``PER_SENDER``) is never cached.

    In a swarm worker the links on a shared schedule do not use the cache
    (their streams are encoded for the whole fleet from its arrays, with the
    same field math and bytes); the mirror then fills it alone, and only for
    the vehicles someone follows.
    """

    __slots__ = ("ctx", "_snap", "_msgs")

    def __init__(self, ctx: TelemetryContext) -> None:
        self.ctx = ctx
        self._snap: Snapshot | None = None
        self._msgs: dict[str, mavlink2.MAVLink_message] = {}

    def encode(self, name: str, snap: Snapshot, comm: CommStats | None = None) -> mavlink2.MAVLink_message:
        """``encode(name, snap, ctx)`` with this cache's ctx (and ``comm``, if given)."""
        if snap is not self._snap:
            self._snap, self._msgs = snap, {}
        msg = self._msgs.get(name)
        if msg is None:
            if name in PER_SENDER:
                return encode(name, snap, self.ctx if comm is None else replace(self.ctx, comm=comm))
            msg = self._msgs[name] = encode(name, snap, self.ctx)
        return msg


# ---- rates -------------------------------------------------------------------

# Default rates in Hz of simulated time, after PX4's mavlink modes: "normal" for a
# ground station link, "onboard" for the API/offboard link (PX4 streams ATTITUDE
# at 100 Hz there; 50 Hz keeps a Python client at x20 speed comfortable).
GCS_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "ATTITUDE": 15.0,
    "ATTITUDE_QUATERNION": 10.0,
    "LOCAL_POSITION_NED": 1.0,
    "GLOBAL_POSITION_INT": 5.0,
    "GPS_RAW_INT": 1.0,
    "BATTERY_STATUS": 0.5,
    "EXTENDED_SYS_STATE": 1.0,
    "HOME_POSITION": 0.5,
    "VFR_HUD": 4.0,
    "SERVO_OUTPUT_RAW": 1.0,
}

ONBOARD_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 5.0,
    "ATTITUDE": 50.0,
    "ATTITUDE_QUATERNION": 50.0,
    "LOCAL_POSITION_NED": 30.0,
    "GLOBAL_POSITION_INT": 50.0,
    "GPS_RAW_INT": 10.0,
    "BATTERY_STATUS": 0.5,
    "EXTENDED_SYS_STATE": 5.0,
    "HOME_POSITION": 0.5,
    "VFR_HUD": 10.0,
    "SERVO_OUTPUT_RAW": 10.0,
}

MAX_RATE_HZ = 250.0   # the control rate: a faster stream would repeat identical samples


class StreamScheduler:
    """When each stream of one link is due, in simulated seconds.

    Stream ``name`` at rate r has its slots at k / r for integer k. ``due(now)``
    returns every stream whose next slot has come and moves it to the first slot
    after ``now``: after a stall a stream is sent once, not in a burst, and the
    schedule stays on its grid (no accumulation of lateness).
    """

    def __init__(self, rates_hz: Mapping[str, float], *, available: Mapping[str, object] = ENCODERS) -> None:
        self._available = available
        self._max_rate_hz = MAX_RATE_HZ
        self._defaults: dict[str, float] = {}
        self._rates: dict[str, float] = {}
        self._next_slot: dict[str, int] = {}
        self._deadline: float | None = None   # cached: the runtime asks after every control step
        self._deadline_stale = True
        for name, hz in rates_hz.items():
            if name not in available:
                raise ValueError(f"no encoder for stream {name!r}")
            if not (math.isfinite(hz) and 0.0 < hz <= MAX_RATE_HZ):
                raise ValueError(f"rate for {name} must be in (0, {MAX_RATE_HZ}] Hz, got {hz}")
            self._defaults[name] = float(hz)
        for name, hz in self._defaults.items():
            self._rates[name] = hz
            self._next_slot[name] = 0

    def copy(self) -> StreamScheduler:
        """An independent scheduler in this one's state (rates, defaults, cap, next slots)."""
        twin = StreamScheduler.__new__(StreamScheduler)
        twin._available = self._available
        twin._max_rate_hz = self._max_rate_hz
        twin._defaults = dict(self._defaults)
        twin._rates = dict(self._rates)
        twin._next_slot = dict(self._next_slot)
        twin._deadline = self._deadline
        twin._deadline_stale = self._deadline_stale
        return twin

    def _name(self, name_or_msgid: str | int) -> str | None:
        if isinstance(name_or_msgid, int):
            name = NAME_BY_MSGID.get(name_or_msgid)
        else:
            name = name_or_msgid
        return name if name in self._available else None

    def rate_hz(self, name_or_msgid: str | int) -> float:
        """Current rate; 0.0 if the stream is off or unknown."""
        name = self._name(name_or_msgid)
        return self._rates.get(name, 0.0) if name else 0.0

    def rates(self) -> dict[str, float]:
        return dict(self._rates)

    def set_interval(self, name_or_msgid: str | int, hz: float, now_s: float = 0.0) -> bool:
        """Set a stream's rate: hz > 0 that rate (capped at MAX_RATE_HZ), 0 the
        link's default (off if it has none), -1 (any negative) off.

        Returns False, changing nothing, for a message this vehicle cannot encode
        or a non-finite rate.
        """
        name = self._name(name_or_msgid)
        if name is None or not math.isfinite(hz):
            return False
        if hz < 0.0:
            rate = 0.0
        elif hz == 0.0:
            rate = self._defaults.get(name, 0.0)
        else:
            rate = min(float(hz), self._max_rate_hz)
        self._deadline_stale = True
        if rate == 0.0:
            self._rates.pop(name, None)
            self._next_slot.pop(name, None)
            return True
        self._rates[name] = rate
        # first slot of the new grid at or after now
        self._next_slot[name] = math.ceil(now_s * rate - 1e-9)
        return True

    @property
    def max_rate_hz(self) -> float:
        return self._max_rate_hz

    def cap_rates(self, max_hz: float, now_s: float = 0.0) -> None:
        """No stream faster than ``max_hz`` from now on: the current rates, the
        link's defaults (SET_MESSAGE_INTERVAL 0) and later requests are all
        capped. A swarm of hundreds of vehicles on one core needs this; a
        capped stream moves to the first slot of its new grid at or after now."""
        if not (math.isfinite(max_hz) and 0.0 < max_hz <= MAX_RATE_HZ):
            raise ValueError(f"rate cap must be in (0, {MAX_RATE_HZ}] Hz, got {max_hz}")
        self._max_rate_hz = float(max_hz)
        for name, hz in self._defaults.items():
            self._defaults[name] = min(hz, self._max_rate_hz)
        for name, rate in self._rates.items():
            if rate > self._max_rate_hz:
                self._rates[name] = self._max_rate_hz
                self._next_slot[name] = math.ceil(now_s * self._max_rate_hz - 1e-9)
        self._deadline_stale = True

    def interval_us(self, name_or_msgid: str | int) -> int:
        """MESSAGE_INTERVAL semantics: interval in us, -1 if off, 0 if not available."""
        name = self._name(name_or_msgid)
        if name is None:
            return 0
        rate = self._rates.get(name)
        return -1 if rate is None else int(round(1e6 / rate))

    def deadline(self) -> float | None:
        if self._deadline_stale:
            rates = self._rates
            self._deadline = min((k / rates[n] for n, k in self._next_slot.items()), default=None)
            self._deadline_stale = False
        return self._deadline

    def due(self, now_s: float) -> list[str]:
        """Streams whose slot has come, in a stable order (HEARTBEAT first)."""
        out: list[str] = []
        for name, k in self._next_slot.items():
            rate = self._rates[name]
            if k / rate <= now_s + 1e-9:
                out.append(name)
                self._next_slot[name] = max(k + 1, math.floor(now_s * rate + 1e-9) + 1)
        if out:
            self._deadline_stale = True
        return out


class SharedSchedule:
    """One link's stream schedule, shared by every vehicle of a swarm worker that
    kept that link's rates.

    A swarm's vehicles are built with the same rates at the same instant, so
    their schedulers would agree slot for slot; one scheduler then says what is
    due for all of them, and the swarm's batch encoder sends it for all of them
    at once (:mod:`gcs_bridge.mavlink.fleet_streams`). A vehicle that changes a
    rate of this link (SET_MESSAGE_INTERVAL) leaves: it continues on a copy of
    this scheduler (so its other streams keep their slots) and ``version``
    counts the change, for whoever keeps the list of members.
    """

    __slots__ = ("link", "streams", "version")

    def __init__(self, link: str, rates_hz: Mapping[str, float], *, rate_cap_hz: float | None = None) -> None:
        self.link = link
        self.streams = StreamScheduler(rates_hz)
        if rate_cap_hz is not None:
            self.streams.cap_rates(rate_cap_hz)
        self.version = 0

    def leave(self) -> StreamScheduler:
        """A member leaves: its own scheduler from now on, a copy of the shared state."""
        self.version += 1
        return self.streams.copy()
