"""The field values of every telemetry stream: one source for one vehicle and for a fleet.

``FIELDS[name](snap, ctx, ns)`` returns the arguments of the stream's pymavlink
message constructor, in its ``fieldnames`` order (trailing extension fields
left out are zero). The math is written against a namespace, as the physics
is (:mod:`vehicle.mathns`):

* :data:`SCALAR_FIELDS` -- ``snap`` is a :class:`~vehicle.interface.Snapshot`,
  ``ctx`` a :class:`~gcs_bridge.mavlink.telemetry.TelemetryContext`; the values
  are Python floats and ints (the per-vehicle encoders of ``telemetry``).
* :data:`ARRAY_FIELDS` -- ``snap`` and ``ctx`` have the same attribute names
  with one numpy element per vehicle (the swarm's batch encoder, from the
  fleet's readout); values are arrays, or scalars the same for every vehicle.

So a value a ground station reads is computed by the same expression for a
solo vehicle and for vehicle k of a swarm. Where Python and numpy round
differently the namespace makes them agree: integers are rounded half to
even in both (``round`` and ``np.rint``), a hypotenuse is ``sqrt(a*a + b*b)``
in both (``math.hypot`` rounds differently in the last bit), degrees are a
multiplication by 180/pi in both. What remains is numpy's asin/atan2 against
libm's, which may differ in the last bit of a double (the attitude angles,
latitude/longitude); that reaches the wire only on a float32 rounding tie or
an integer's half, about once in 10^7 values.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink.geodesy import reproject
from vehicle.interface import FlightMode
from vehicle.mathns import Array, Scalar

UINT16_MAX = 0xFFFF
INT16_MAX = 0x7FFF
INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1
RAD_TO_DEG = 180.0 / math.pi      # math.degrees(x) is x * RAD_TO_DEG; so is np.degrees

# PX4's base_mode bits per mode (commander's get_mavlink_mode_state): every mode
# we fly is stabilized and guided; the auto modes and offboard also say AUTO,
# POSCTL and ALTCTL say MANUAL_INPUT (the stick modes).
MODE_FLAGS: dict[FlightMode, int] = {
    FlightMode.POSCTL: mavlink2.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED,
    FlightMode.ALTCTL: mavlink2.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED,
    FlightMode.OFFBOARD: mavlink2.MAV_MODE_FLAG_AUTO_ENABLED,
    FlightMode.TAKEOFF: mavlink2.MAV_MODE_FLAG_AUTO_ENABLED,
    FlightMode.HOLD: mavlink2.MAV_MODE_FLAG_AUTO_ENABLED,
    FlightMode.RTL: mavlink2.MAV_MODE_FLAG_AUTO_ENABLED,
    FlightMode.LAND: mavlink2.MAV_MODE_FLAG_AUTO_ENABLED,
    FlightMode.MISSION: mavlink2.MAV_MODE_FLAG_AUTO_ENABLED,
}
BASE_MODE_FLAGS = (
    mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    | mavlink2.MAV_MODE_FLAG_STABILIZE_ENABLED
    | mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED
)


class ScalarFields(Scalar):
    """Field math on one vehicle's floats (vehicle.mathns.Scalar, plus rounding)."""

    @staticmethod
    def rint(x) -> int:
        return round(x)

    @staticmethod
    def clamp_int(x, lo: int, hi: int) -> int:
        """Round half to even and clamp; 0 for NaN or an infinity."""
        if not math.isfinite(x):
            return 0
        r = round(x)
        return lo if r < lo else (hi if r > hi else r)

    @staticmethod
    def wrap(x: int, period: int) -> int:
        return x % period

    @staticmethod
    def hypot(a, b):
        return math.sqrt(a * a + b * b)

    @staticmethod
    def integer(x) -> int:
        return int(x)

    @staticmethod
    def mode_flags(mode: FlightMode) -> int:
        return MODE_FLAGS.get(mode, 0)

    @staticmethod
    def custom_mode(mode: FlightMode) -> int:
        return mode.px4_custom_mode


class ArrayFields(Array):
    """The same over numpy arrays, one element per vehicle. Integers come out as
    integral float64 (exact below 2^53); packing casts them to the field's type."""

    rint = staticmethod(np.rint)

    @staticmethod
    def clamp_int(x, lo: int, hi: int):
        return np.where(np.isfinite(x), np.minimum(np.maximum(np.rint(x), lo), hi), 0.0)

    @staticmethod
    def wrap(x, period: int):
        return np.mod(x, period)

    @staticmethod
    def integer(x):
        return x

    @staticmethod
    def mode_flags(mode):
        return mode.flags          # a ModeColumns: the vehicles' MODE_FLAGS

    @staticmethod
    def custom_mode(mode):
        return mode.custom         # ... and their PX4 custom modes


SCALAR_FIELDS = ScalarFields()
ARRAY_FIELDS = ArrayFields()


def e7(deg, ns):
    """Degrees -> 1e-7 degrees, as an integer."""
    return ns.rint(deg * 1e7)


def heading_cdeg(angle_rad, ns):
    """An angle -> 0..35999 centidegrees."""
    return ns.wrap(ns.rint(angle_rad * RAD_TO_DEG * 100.0), 36000)


def altitude_amsl_mm(ctx, z_down_m, ns):
    return ns.clamp_int((ctx.home_alt_m - z_down_m) * 1000.0, INT32_MIN, INT32_MAX)


# ---- HEARTBEAT ---------------------------------------------------------------


def base_mode(snap, ns):
    return BASE_MODE_FLAGS | ns.mode_flags(snap.mode) | ns.where(snap.armed, mavlink2.MAV_MODE_FLAG_SAFETY_ARMED, 0)


def system_status(snap, ns):
    """PX4's HEARTBEAT system_status: EMERGENCY after a crash, CRITICAL while a
    failsafe is in effect, else ACTIVE armed and STANDBY disarmed."""
    h = snap.health
    armed = ns.where(snap.armed, mavlink2.MAV_STATE_ACTIVE, mavlink2.MAV_STATE_STANDBY)
    return ns.where(h.crashed, mavlink2.MAV_STATE_EMERGENCY, ns.where(h.failsafe, mavlink2.MAV_STATE_CRITICAL, armed))


def heartbeat(snap, ctx, ns) -> tuple:
    return (
        mavlink2.MAV_TYPE_QUADROTOR,                  # type
        mavlink2.MAV_AUTOPILOT_PX4,                   # autopilot
        base_mode(snap, ns),                          # base_mode
        ns.custom_mode(snap.mode),                    # custom_mode
        system_status(snap, ns),                      # system_status
        3,                                            # mavlink_version
    )


# ---- attitude and position ---------------------------------------------------


def attitude(snap, ctx, ns) -> tuple:
    p, q, r = snap.omega_frd_radps
    return (snap.time_boot_ms, snap.roll_rad, snap.pitch_rad, snap.yaw_rad, p, q, r)


def attitude_quaternion(snap, ctx, ns) -> tuple:
    w, x, y, z = snap.q_wxyz
    p, q, r = snap.omega_frd_radps
    return (snap.time_boot_ms, w, x, y, z, p, q, r, (0.0, 0.0, 0.0, 0.0))


def local_position_ned(snap, ctx, ns) -> tuple:
    x, y, z = snap.position_ned_m
    vx, vy, vz = snap.velocity_ned_mps
    return (snap.time_boot_ms, x, y, z, vx, vy, vz)


def global_position_int(snap, ctx, ns) -> tuple:
    x, y, z = snap.position_ned_m
    vx, vy, vz = snap.velocity_ned_mps
    lat, lon = reproject(ctx.map_ref, x, y, ns)
    return (
        snap.time_boot_ms,
        e7(lat, ns),                                              # lat
        e7(lon, ns),                                              # lon
        altitude_amsl_mm(ctx, z, ns),                             # alt
        ns.clamp_int(-z * 1000.0, INT32_MIN, INT32_MAX),          # relative_alt
        ns.clamp_int(vx * 100.0, -32768, 32767),                  # vx
        ns.clamp_int(vy * 100.0, -32768, 32767),                  # vy
        ns.clamp_int(vz * 100.0, -32768, 32767),                  # vz
        heading_cdeg(snap.yaw_rad, ns),                           # hdg
    )


# A simulated receiver with a good 3D fix: fixed accuracy figures (PX4 SITL's
# simulated GPS reports similar ones).
GPS_SATELLITES = 10
GPS_HDOP_X100 = 80
GPS_H_ACC_MM = 500
GPS_V_ACC_MM = 800
GPS_VEL_ACC_MMPS = 200
GPS_COG_MIN_SPEED_MPS = 0.05      # below this, course over ground is unknown


def gps_raw_int(snap, ctx, ns) -> tuple:
    x, y, z = snap.position_ned_m
    vx, vy, _ = snap.velocity_ned_mps
    lat, lon = reproject(ctx.map_ref, x, y, ns)
    alt_mm = altitude_amsl_mm(ctx, z, ns)
    ground_speed = ns.hypot(vx, vy)
    return (
        snap.time_usec,
        ns.where(snap.health.gps_ok, mavlink2.GPS_FIX_TYPE_3D_FIX, mavlink2.GPS_FIX_TYPE_NO_FIX),   # fix_type
        e7(lat, ns), e7(lon, ns), alt_mm,                             # lat, lon, alt
        GPS_HDOP_X100, GPS_HDOP_X100,                                 # eph, epv
        ns.clamp_int(ground_speed * 100.0, 0, UINT16_MAX - 1),        # vel
        ns.where(ground_speed > GPS_COG_MIN_SPEED_MPS, heading_cdeg(ns.atan2(vy, vx), ns), UINT16_MAX),  # cog
        ns.where(snap.health.gps_ok, GPS_SATELLITES, 0),             # satellites_visible
        alt_mm,                        # alt_ellipsoid: no geoid model, ellipsoid height = AMSL
        GPS_H_ACC_MM, GPS_V_ACC_MM, GPS_VEL_ACC_MMPS,                 # h_acc, v_acc, vel_acc
        0,                                                            # hdg_acc
        0,                                                            # yaw: 0 = no GPS heading
    )


def home_position(snap, ctx, ns) -> tuple:
    """Home: the local NED origin on the ground, until DO_SET_HOME moves it
    (snap.home_ned_m; the origin, ctx's home, stays where it was, as PX4's does)."""
    x, y, z = snap.home_ned_m
    lat, lon = reproject(ctx.map_ref, x, y, ns)
    return (
        e7(lat, ns),                                                  # latitude
        e7(lon, ns),                                                  # longitude
        altitude_amsl_mm(ctx, z, ns),                                 # altitude
        x, y, z,                                                      # x, y, z
        (1.0, 0.0, 0.0, 0.0),                                         # q
        0.0, 0.0, 0.0,                                                # approach_x, _y, _z
        snap.time_usec,
    )


def vfr_hud(snap, ctx, ns) -> tuple:
    """No airspeed sensor and no wind estimate: airspeed is reported as ground speed."""
    vx, vy, vz = snap.velocity_ned_mps
    m1, m2, m3, m4 = snap.motor_output
    ground_speed = ns.hypot(vx, vy)
    throttle = ns.where(snap.armed, (m1 + m2 + m3 + m4) / 4.0, 0.0)
    return (
        ground_speed,                                                 # airspeed
        ground_speed,                                                 # groundspeed
        ns.wrap(ns.rint(snap.yaw_rad * RAD_TO_DEG), 360),             # heading
        ns.clamp_int(throttle * 100.0, 0, 100),                       # throttle
        ctx.home_alt_m + snap.altitude_m,                             # alt
        -vz,                                                          # climb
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


def sensors_health(snap, ns):
    """SENSORS_PRESENT less what has failed: GPS, battery, motors, the pre-arm checks
    (the bits QGroundControl's health panel and MAVSDK's health flags read)."""
    h = snap.health
    failed = (ns.where(h.gps_ok, 0, mavlink2.MAV_SYS_STATUS_SENSOR_GPS)
              | ns.where(h.battery_ok, 0, mavlink2.MAV_SYS_STATUS_SENSOR_BATTERY)
              | ns.where(h.motors_ok, 0, mavlink2.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)
              | ns.where(h.prearm_ok, 0, mavlink2.MAV_SYS_STATUS_PREARM_CHECK))
    return SENSORS_PRESENT & ~failed


def sys_status(snap, ctx, ns) -> tuple:
    """``ctx.comm``: the sending node's link health (its CommStats)."""
    b = snap.battery
    return (
        SENSORS_PRESENT, SENSORS_PRESENT, ns.integer(sensors_health(snap, ns)),   # present, enabled, health
        0,                                                            # load
        ns.clamp_int(b.voltage_v * 1000.0, 0, UINT16_MAX - 1),        # voltage_battery
        ns.clamp_int(b.current_a * 100.0, -1, INT16_MAX),             # current_battery
        ns.clamp_int(b.remaining * 100.0, 0, 100),                    # battery_remaining
        ctx.comm.drop_rate_comm,
        ctx.comm.errors_comm,
        ctx.comm.errors_count1, ctx.comm.errors_count2,               # bad CRC, shed by the input bound
        ctx.comm.errors_count3, ctx.comm.errors_count4,               # kernel drops, rejected (telemetry.CommStats)
    )


def battery_status(snap, ctx, ns) -> tuple:
    """Pack voltage in cell 0, the others UINT16_MAX (MAVLink's rule when cells
    are not measured individually)."""
    b = snap.battery
    return (
        0,                                                            # id
        mavlink2.MAV_BATTERY_FUNCTION_ALL,
        mavlink2.MAV_BATTERY_TYPE_LIPO,
        INT16_MAX,                                                    # temperature: not measured
        (ns.clamp_int(b.voltage_v * 1000.0, 0, UINT16_MAX - 1),) + (UINT16_MAX,) * 9,   # voltages
        ns.clamp_int(b.current_a * 100.0, -1, INT16_MAX),             # current_battery
        ns.clamp_int(b.consumed_mah, 0, INT32_MAX),                   # current_consumed
        -1,                                                           # energy_consumed
        ns.clamp_int(b.remaining * 100.0, 0, 100),                    # battery_remaining
        0,                                                            # time_remaining
        mavlink2.MAV_BATTERY_CHARGE_STATE_OK,
    )


def extended_sys_state(snap, ctx, ns) -> tuple:
    return (mavlink2.MAV_VTOL_STATE_UNDEFINED, ns.integer(snap.landed_state))   # not a VTOL


def pwm_us(output, ns):
    return ns.clamp_int(1000.0 + 1000.0 * output, 1000, 2000)


def servo_output_raw(snap, ctx, ns) -> tuple:
    """servo1..4 = motors 1 front, 2 right, 3 rear, 4 left, as 1000 + 1000 * output (us)."""
    m1, m2, m3, m4 = snap.motor_output
    return (
        snap.time_usec & 0xFFFFFFFF,     # uint32 in this message: wraps after ~71 min
        0,                               # port
        pwm_us(m1, ns), pwm_us(m2, ns), pwm_us(m3, ns), pwm_us(m4, ns),
        0, 0, 0, 0,                      # servo5..8
    )


def actuator_output_status(snap, ctx, ns) -> tuple:
    """Motor outputs 0..1 in actuator[0..3] (same order as SERVO_OUTPUT_RAW)."""
    return (snap.time_usec, 0b1111, tuple(snap.motor_output) + (0.0,) * 28)


FieldFunction = Callable[..., tuple]

FIELDS: dict[str, FieldFunction] = {
    "HEARTBEAT": heartbeat,
    "SYS_STATUS": sys_status,
    "ATTITUDE": attitude,
    "ATTITUDE_QUATERNION": attitude_quaternion,
    "LOCAL_POSITION_NED": local_position_ned,
    "GLOBAL_POSITION_INT": global_position_int,
    "GPS_RAW_INT": gps_raw_int,
    "BATTERY_STATUS": battery_status,
    "EXTENDED_SYS_STATE": extended_sys_state,
    "HOME_POSITION": home_position,
    "VFR_HUD": vfr_hud,
    "SERVO_OUTPUT_RAW": servo_output_raw,
    "ACTUATOR_OUTPUT_STATUS": actuator_output_status,
}

MESSAGE_CLASSES: dict[str, type[mavlink2.MAVLink_message]] = {
    name: mavlink2.mavlink_map[getattr(mavlink2, f"MAVLINK_MSG_ID_{name}")] for name in FIELDS
}
