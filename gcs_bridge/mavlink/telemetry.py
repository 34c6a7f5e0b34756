"""Telemetry: Snapshot -> MAVLink message objects, and when to send each stream.

Two sans-I/O pieces, no sockets and no clock:

* one encoder per stream, ``encode_<name>(snapshot, ctx) -> MAVLink_message``.
  Every value comes from the one snapshot passed in, so the messages sent at
  one instant agree with each other. ``ENCODERS`` maps the MAVLink message name
  to its encoder; the zenoh mirror reuses the same table.
* :class:`StreamScheduler`: per-link stream rates on absolute time slots
  (slot k of a stream at rate r is at k/r seconds of simulated time), so the
  schedule never drifts however late the caller is, and SET_MESSAGE_INTERVAL
  semantics (-1 disable, 0 default rate).

Message objects are returned unpacked: a link packs them with its own
``MAVLink`` instance (sequence numbers, signing) when it sends them.

Positions are projected around the home position (``TelemetryContext``) as
PX4 projects them (:mod:`gcs_bridge.mavlink.geodesy`: azimuthal equidistant on
a 6 371 km sphere), so a ground station sees what PX4 would report.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace

from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink.geodesy import MapReference, project, reproject

from vehicle.interface import FlightMode, Snapshot


# PX4 SITL's default home (Zurich Irchel park), so logs and screenshots look familiar.
DEFAULT_HOME = (47.397742, 8.545594, 488.0)

UINT16_MAX = 0xFFFF
INT16_MAX = 0x7FFF


@dataclass(frozen=True, slots=True)
class CommStats:
    """Link health the vehicle reports about itself in SYS_STATUS.

    errors_comm: datagrams or frames we could not use (bad CRC, truncated,
    unknown message); drop_rate_comm: the same as a share of all received
    frames, in centi-percent (0..10000) as MAVLink defines it.
    """

    errors_comm: int = 0
    drop_rate_comm: int = 0

    @classmethod
    def from_counts(cls, errors: int, received: int) -> CommStats:
        total = errors + received
        rate = 0 if total == 0 else round(10000 * errors / total)
        return cls(errors_comm=min(errors, UINT16_MAX), drop_rate_comm=min(rate, 10000))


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


def _e7(deg: float) -> int:
    return int(round(deg * 1e7))


def _clamp_int(value: float, lo: int, hi: int) -> int:
    if not math.isfinite(value):
        return 0
    return max(lo, min(hi, int(round(value))))


def _heading_cdeg(yaw_rad: float) -> int:
    """Yaw -> 0..35999 centidegrees."""
    return int(round(math.degrees(yaw_rad) * 100.0)) % 36000


# ---- HEARTBEAT ---------------------------------------------------------------

# PX4's base_mode bits per mode (commander's get_mavlink_mode_state): every mode
# we fly is stabilized and guided; the auto modes and offboard also say AUTO,
# POSCTL says MANUAL_INPUT (it is a stick mode without sticks here).
_MODE_FLAGS = {
    FlightMode.POSCTL: mavlink2.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED,
    FlightMode.ALTCTL: mavlink2.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED,
    FlightMode.OFFBOARD: mavlink2.MAV_MODE_FLAG_AUTO_ENABLED,
    FlightMode.TAKEOFF: mavlink2.MAV_MODE_FLAG_AUTO_ENABLED,
    FlightMode.HOLD: mavlink2.MAV_MODE_FLAG_AUTO_ENABLED,
    FlightMode.RTL: mavlink2.MAV_MODE_FLAG_AUTO_ENABLED,
    FlightMode.LAND: mavlink2.MAV_MODE_FLAG_AUTO_ENABLED,
}


def base_mode(snap: Snapshot) -> int:
    flags = (
        mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        | mavlink2.MAV_MODE_FLAG_STABILIZE_ENABLED
        | mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED
        | _MODE_FLAGS.get(snap.mode, 0)
    )
    if snap.armed:
        flags |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    return flags


def encode_heartbeat(snap: Snapshot, ctx: TelemetryContext) -> mavlink2.MAVLink_heartbeat_message:
    return mavlink2.MAVLink_heartbeat_message(
        type=mavlink2.MAV_TYPE_QUADROTOR,
        autopilot=mavlink2.MAV_AUTOPILOT_PX4,
        base_mode=base_mode(snap),
        custom_mode=snap.mode.px4_custom_mode,
        system_status=mavlink2.MAV_STATE_ACTIVE if snap.armed else mavlink2.MAV_STATE_STANDBY,
        mavlink_version=3,
    )


# ---- attitude and position ---------------------------------------------------


def encode_attitude(snap: Snapshot, ctx: TelemetryContext) -> mavlink2.MAVLink_attitude_message:
    p, q, r = snap.omega_frd_radps
    return mavlink2.MAVLink_attitude_message(
        snap.time_boot_ms, snap.roll_rad, snap.pitch_rad, snap.yaw_rad, p, q, r
    )


def encode_attitude_quaternion(snap: Snapshot, ctx: TelemetryContext) -> mavlink2.MAVLink_attitude_quaternion_message:
    w, x, y, z = snap.q_wxyz
    p, q, r = snap.omega_frd_radps
    return mavlink2.MAVLink_attitude_quaternion_message(
        snap.time_boot_ms, w, x, y, z, p, q, r, (0.0, 0.0, 0.0, 0.0)
    )


def encode_local_position_ned(snap: Snapshot, ctx: TelemetryContext) -> mavlink2.MAVLink_local_position_ned_message:
    x, y, z = snap.position_ned_m
    vx, vy, vz = snap.velocity_ned_mps
    return mavlink2.MAVLink_local_position_ned_message(snap.time_boot_ms, x, y, z, vx, vy, vz)


def encode_global_position_int(snap: Snapshot, ctx: TelemetryContext) -> mavlink2.MAVLink_global_position_int_message:
    x, y, z = snap.position_ned_m
    vx, vy, vz = snap.velocity_ned_mps
    lat, lon = lat_lon_from_ned(ctx, x, y)
    return mavlink2.MAVLink_global_position_int_message(
        time_boot_ms=snap.time_boot_ms,
        lat=_e7(lat),
        lon=_e7(lon),
        alt=_clamp_int((ctx.home_alt_m - z) * 1000.0, -(2**31), 2**31 - 1),
        relative_alt=_clamp_int(-z * 1000.0, -(2**31), 2**31 - 1),
        vx=_clamp_int(vx * 100.0, -32768, 32767),
        vy=_clamp_int(vy * 100.0, -32768, 32767),
        vz=_clamp_int(vz * 100.0, -32768, 32767),
        hdg=_heading_cdeg(snap.yaw_rad),
    )


# A simulated receiver with a good 3D fix: fixed accuracy figures (PX4 SITL's
# simulated GPS reports similar ones).
GPS_SATELLITES = 10
GPS_HDOP_X100 = 80
GPS_H_ACC_MM = 500
GPS_V_ACC_MM = 800
GPS_VEL_ACC_MMPS = 200


def encode_gps_raw_int(snap: Snapshot, ctx: TelemetryContext) -> mavlink2.MAVLink_gps_raw_int_message:
    x, y, z = snap.position_ned_m
    vx, vy, _ = snap.velocity_ned_mps
    lat, lon = lat_lon_from_ned(ctx, x, y)
    alt_mm = _clamp_int((ctx.home_alt_m - z) * 1000.0, -(2**31), 2**31 - 1)
    ground_speed = math.hypot(vx, vy)
    cog = _heading_cdeg(math.atan2(vy, vx)) if ground_speed > 0.05 else UINT16_MAX
    return mavlink2.MAVLink_gps_raw_int_message(
        time_usec=snap.time_usec,
        fix_type=mavlink2.GPS_FIX_TYPE_3D_FIX,
        lat=_e7(lat),
        lon=_e7(lon),
        alt=alt_mm,
        eph=GPS_HDOP_X100,
        epv=GPS_HDOP_X100,
        vel=_clamp_int(ground_speed * 100.0, 0, UINT16_MAX - 1),
        cog=cog,
        satellites_visible=GPS_SATELLITES,
        alt_ellipsoid=alt_mm,   # no geoid model: ellipsoid height = AMSL
        h_acc=GPS_H_ACC_MM,
        v_acc=GPS_V_ACC_MM,
        vel_acc=GPS_VEL_ACC_MMPS,
        hdg_acc=0,
        yaw=0,                  # 0 = no GPS heading
    )


def encode_home_position(snap: Snapshot, ctx: TelemetryContext) -> mavlink2.MAVLink_home_position_message:
    """Home is the local NED origin, on the ground."""
    return mavlink2.MAVLink_home_position_message(
        latitude=_e7(ctx.home_lat_deg),
        longitude=_e7(ctx.home_lon_deg),
        altitude=_clamp_int(ctx.home_alt_m * 1000.0, -(2**31), 2**31 - 1),
        x=0.0, y=0.0, z=0.0,
        q=(1.0, 0.0, 0.0, 0.0),
        approach_x=0.0, approach_y=0.0, approach_z=0.0,
        time_usec=snap.time_usec,
    )


def encode_vfr_hud(snap: Snapshot, ctx: TelemetryContext) -> mavlink2.MAVLink_vfr_hud_message:
    """No airspeed sensor and no wind estimate: airspeed is reported as ground speed."""
    vx, vy, vz = snap.velocity_ned_mps
    ground_speed = math.hypot(vx, vy)
    throttle = sum(snap.motor_output) / 4.0 if snap.armed else 0.0
    return mavlink2.MAVLink_vfr_hud_message(
        airspeed=ground_speed,
        groundspeed=ground_speed,
        heading=int(round(math.degrees(snap.yaw_rad))) % 360,
        throttle=_clamp_int(throttle * 100.0, 0, 100),
        alt=ctx.home_alt_m + snap.altitude_m,
        climb=-vz,
    )


# ---- health, power, state ----------------------------------------------------

# What the simulated aircraft has, all present, enabled and healthy. MAVSDK's
# health flags read GYRO/ACCEL/MAG (calibration ok), GPS (local and global
# position ok) and PREARM_CHECK (armable); QGroundControl shows the rest.
SENSORS_PRESENT = (
    mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink2.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink2.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink2.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink2.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink2.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink2.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink2.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink2.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink2.MAV_SYS_STATUS_AHRS
    | mavlink2.MAV_SYS_STATUS_SENSOR_BATTERY
    | mavlink2.MAV_SYS_STATUS_PREARM_CHECK
)


def encode_sys_status(snap: Snapshot, ctx: TelemetryContext) -> mavlink2.MAVLink_sys_status_message:
    b = snap.battery
    return mavlink2.MAVLink_sys_status_message(
        onboard_control_sensors_present=SENSORS_PRESENT,
        onboard_control_sensors_enabled=SENSORS_PRESENT,
        onboard_control_sensors_health=SENSORS_PRESENT,
        load=0,
        voltage_battery=_clamp_int(b.voltage_v * 1000.0, 0, UINT16_MAX - 1),
        current_battery=_clamp_int(b.current_a * 100.0, -1, INT16_MAX),
        battery_remaining=_clamp_int(b.remaining * 100.0, 0, 100),
        drop_rate_comm=ctx.comm.drop_rate_comm,
        errors_comm=ctx.comm.errors_comm,
        errors_count1=0, errors_count2=0, errors_count3=0, errors_count4=0,
    )


def encode_battery_status(snap: Snapshot, ctx: TelemetryContext) -> mavlink2.MAVLink_battery_status_message:
    """Pack voltage in cell 0, the others UINT16_MAX (MAVLink's rule when cells
    are not measured individually)."""
    b = snap.battery
    voltages = [_clamp_int(b.voltage_v * 1000.0, 0, UINT16_MAX - 1)] + [UINT16_MAX] * 9
    return mavlink2.MAVLink_battery_status_message(
        id=0,
        battery_function=mavlink2.MAV_BATTERY_FUNCTION_ALL,
        type=mavlink2.MAV_BATTERY_TYPE_LIPO,
        temperature=INT16_MAX,          # not measured
        voltages=voltages,
        current_battery=_clamp_int(b.current_a * 100.0, -1, INT16_MAX),
        current_consumed=_clamp_int(b.consumed_mah, 0, 2**31 - 1),
        energy_consumed=-1,
        battery_remaining=_clamp_int(b.remaining * 100.0, 0, 100),
        time_remaining=0,
        charge_state=mavlink2.MAV_BATTERY_CHARGE_STATE_OK,
    )


def encode_extended_sys_state(snap: Snapshot, ctx: TelemetryContext) -> mavlink2.MAVLink_extended_sys_state_message:
    return mavlink2.MAVLink_extended_sys_state_message(
        vtol_state=mavlink2.MAV_VTOL_STATE_UNDEFINED,   # not a VTOL
        landed_state=int(snap.landed_state),
    )


def _pwm(output: float) -> int:
    return _clamp_int(1000.0 + 1000.0 * output, 1000, 2000)


def encode_servo_output_raw(snap: Snapshot, ctx: TelemetryContext) -> mavlink2.MAVLink_servo_output_raw_message:
    """servo1..4 = motors 1 front, 2 right, 3 rear, 4 left, as 1000 + 1000 * output (us)."""
    m1, m2, m3, m4 = (_pwm(o) for o in snap.motor_output)
    return mavlink2.MAVLink_servo_output_raw_message(
        time_usec=snap.time_usec & 0xFFFFFFFF,   # uint32 in this message: wraps after ~71 min
        port=0,
        servo1_raw=m1, servo2_raw=m2, servo3_raw=m3, servo4_raw=m4,
        servo5_raw=0, servo6_raw=0, servo7_raw=0, servo8_raw=0,
    )


def encode_actuator_output_status(snap: Snapshot, ctx: TelemetryContext) -> mavlink2.MAVLink_actuator_output_status_message:
    """Motor outputs 0..1 in actuator[0..3] (same order as SERVO_OUTPUT_RAW)."""
    actuator = list(snap.motor_output) + [0.0] * 28
    return mavlink2.MAVLink_actuator_output_status_message(snap.time_usec, 0b1111, actuator)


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
