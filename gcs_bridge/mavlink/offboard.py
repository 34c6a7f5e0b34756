"""Offboard setpoints: SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT -> Setpoint,
SET_ATTITUDE_TARGET -> AttitudeSetpoint. Sans-I/O.

What is read from a setpoint message:

* type_mask (POSITION_TARGET_TYPEMASK): a cleared bit means "use this field".
  Position x/y/z, velocity vx/vy/vz, yaw and yaw rate are honoured per axis
  (an axis with neither position nor velocity is not commanded; the vehicle
  holds it). Acceleration/force fields (bits 6-9) are ignored: the controller
  takes no acceleration feed-forward. A mask that uses nothing else is
  rejected, so a client learns at once that acceleration-only control does
  nothing here.
* Frames, for SET_POSITION_TARGET_LOCAL_NED:
  LOCAL_NED (1) as is; LOCAL_OFFSET_NED (7) position = current position +
  offset, velocity NED; BODY_NED (8) and BODY_OFFSET_NED (9) -> the vehicle's
  BODY_NED setpoint (position an offset from where the vehicle is, rotated by
  its yaw; velocity rotated by its yaw), which is how PX4 and ArduPilot read
  body-frame offsets. Anything else is rejected.
  For SET_POSITION_TARGET_GLOBAL_INT: GLOBAL_INT (5) / GLOBAL (0) altitude
  AMSL, GLOBAL_RELATIVE_ALT_INT (6) / GLOBAL_RELATIVE_ALT (3) above home;
  latitude/longitude are projected to local NED around home (PX4's map projection).
  Terrain frames are rejected (no terrain model).

SET_ATTITUDE_TARGET, as PX4's mavlink receiver reads it: with the attitude used
(ATTITUDE_IGNORE clear), the quaternion and the thrust (0..1, unless
THROTTLE_IGNORE) and no body rates; otherwise the body rates whose IGNORE bits
are clear, and the thrust. THRUST_BODY_SET (a thrust vector) is not flown: the
collective thrust is. A mask that uses neither an attitude nor a rate is
rejected. Both kinds count as the offboard stream.

Rejected here (counted; a rate-limited STATUSTEXT says why; nothing is
submitted, so the vehicle keeps its last good setpoint): an all-ignored mask,
unsupported frames. Messages for another system are ignored and counted.
Values are the vehicle's rules, the same for MAVLink and zenoh: NaN/Inf in a
used field and out-of-limit values are refused by the vehicle (DENIED with a
reason, counted in its setpoints_rejected), and that refusal is forwarded
through the same rate limiter.
"""

from __future__ import annotations

from collections.abc import Hashable
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink.outbox import Outgoing, RateLimitedNotice, StatusTextEncoder, VehicleAPI
from gcs_bridge.mavlink.telemetry import TelemetryContext, ned_from_lat_lon
from vehicle.interface import AttitudeSetpoint, Result, Setpoint, SetpointCommand, SetpointFrame, Severity

IGNORE_X = mavlink2.POSITION_TARGET_TYPEMASK_X_IGNORE
IGNORE_Y = mavlink2.POSITION_TARGET_TYPEMASK_Y_IGNORE
IGNORE_Z = mavlink2.POSITION_TARGET_TYPEMASK_Z_IGNORE
IGNORE_VX = mavlink2.POSITION_TARGET_TYPEMASK_VX_IGNORE
IGNORE_VY = mavlink2.POSITION_TARGET_TYPEMASK_VY_IGNORE
IGNORE_VZ = mavlink2.POSITION_TARGET_TYPEMASK_VZ_IGNORE
IGNORE_YAW = mavlink2.POSITION_TARGET_TYPEMASK_YAW_IGNORE
IGNORE_YAW_RATE = mavlink2.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE

# Everything we honour; a mask with all of these set commands nothing.
HONOURED_BITS = IGNORE_X | IGNORE_Y | IGNORE_Z | IGNORE_VX | IGNORE_VY | IGNORE_VZ | IGNORE_YAW | IGNORE_YAW_RATE

LOCAL_FRAMES = {
    mavlink2.MAV_FRAME_LOCAL_NED,
    mavlink2.MAV_FRAME_LOCAL_OFFSET_NED,
    mavlink2.MAV_FRAME_BODY_NED,
    mavlink2.MAV_FRAME_BODY_OFFSET_NED,
}
GLOBAL_AMSL_FRAMES = {mavlink2.MAV_FRAME_GLOBAL_INT, mavlink2.MAV_FRAME_GLOBAL}
GLOBAL_RELATIVE_FRAMES = {mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT}


class SetpointRejected(ValueError):
    """A setpoint message the peer got wrong; the text is what the operator reads."""


@dataclass(slots=True)
class OffboardCounters:
    accepted: int = 0
    rejected: int = 0        # by us (mask, frame) or by the vehicle (NaN/Inf, limits)
    wrong_target: int = 0


def _used(mask: int, bit: int) -> bool:
    return not mask & bit


# Used fields pass through as they are: NaN/Inf and limits are the vehicle's
# rules (vehicle.modes), one code path for MAVLink and zenoh, counted there.


def _pick(mask: int, values: tuple[float, float, float], bits: tuple[int, int, int]):
    return tuple(float(value) if _used(mask, bit) else None for value, bit in zip(values, bits))


def _yaw_fields(msg) -> tuple[float | None, float | None]:
    mask = msg.type_mask
    yaw = float(msg.yaw) if _used(mask, IGNORE_YAW) else None
    yaw_rate = float(msg.yaw_rate) if _used(mask, IGNORE_YAW_RATE) else None
    return yaw, yaw_rate


def _check_mask(mask: int) -> None:
    if mask & HONOURED_BITS == HONOURED_BITS:
        raise SetpointRejected(f"type_mask {mask:#06x} uses no position, velocity or yaw field")


def setpoint_from_local_ned(msg, current_position_ned_m: tuple[float, float, float] | None = None) -> Setpoint:
    """SET_POSITION_TARGET_LOCAL_NED -> Setpoint; raises SetpointRejected.

    ``current_position_ned_m`` is needed for LOCAL_OFFSET_NED only.
    """
    frame = msg.coordinate_frame
    if frame not in LOCAL_FRAMES:
        raise SetpointRejected(f"frame {frame} not supported (use 1 LOCAL_NED or 8 BODY_NED)")
    mask = msg.type_mask
    _check_mask(mask)
    position = _pick(mask, (msg.x, msg.y, msg.z), (IGNORE_X, IGNORE_Y, IGNORE_Z))
    velocity = _pick(mask, (msg.vx, msg.vy, msg.vz), (IGNORE_VX, IGNORE_VY, IGNORE_VZ))
    yaw, yaw_rate = _yaw_fields(msg)
    if frame == mavlink2.MAV_FRAME_LOCAL_OFFSET_NED:
        if current_position_ned_m is None:
            raise SetpointRejected("LOCAL_OFFSET_NED needs the current position")
        position = tuple(None if p is None else c + p for p, c in zip(position, current_position_ned_m))
        sp_frame = SetpointFrame.LOCAL_NED
    elif frame == mavlink2.MAV_FRAME_LOCAL_NED:
        sp_frame = SetpointFrame.LOCAL_NED
    else:
        sp_frame = SetpointFrame.BODY_NED
    return Setpoint(sp_frame, position, velocity, yaw, yaw_rate)


def setpoint_from_global_int(msg, ctx: TelemetryContext) -> Setpoint:
    """SET_POSITION_TARGET_GLOBAL_INT -> a LOCAL_NED Setpoint; raises SetpointRejected."""
    frame = msg.coordinate_frame
    if frame in GLOBAL_AMSL_FRAMES:
        alt_offset = ctx.home_alt_m
    elif frame in GLOBAL_RELATIVE_FRAMES:
        alt_offset = 0.0
    else:
        raise SetpointRejected(f"frame {frame} not supported (use 5 GLOBAL_INT or 6 GLOBAL_RELATIVE_ALT_INT)")
    mask = msg.type_mask
    _check_mask(mask)
    lat, lon, alt = _pick(mask, (msg.lat_int / 1e7, msg.lon_int / 1e7, msg.alt), (IGNORE_X, IGNORE_Y, IGNORE_Z))
    if (lat is None) != (lon is None):
        raise SetpointRejected("latitude and longitude must be used together")
    north = east = None
    if lat is not None:
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            raise SetpointRejected(f"({lat}, {lon}) is not a latitude/longitude")
        north, east = ned_from_lat_lon(ctx, lat, lon)
    down = None if alt is None else -(alt - alt_offset)
    velocity = _pick(mask, (msg.vx, msg.vy, msg.vz), (IGNORE_VX, IGNORE_VY, IGNORE_VZ))
    yaw, yaw_rate = _yaw_fields(msg)
    return Setpoint(SetpointFrame.LOCAL_NED, (north, east, down), velocity, yaw, yaw_rate)


ATTITUDE_IGNORE = mavlink2.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
THROTTLE_IGNORE = mavlink2.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
RATE_IGNORE_BITS = (mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE,
                    mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE,
                    mavlink2.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)


def setpoint_from_attitude_target(msg) -> AttitudeSetpoint:
    """SET_ATTITUDE_TARGET -> AttitudeSetpoint; raises SetpointRejected."""
    mask = msg.type_mask
    thrust = float(msg.thrust) if _used(mask, THROTTLE_IGNORE) else None
    if _used(mask, ATTITUDE_IGNORE):
        return AttitudeSetpoint(q_wxyz=tuple(float(v) for v in msg.q), thrust=thrust)
    rates = _pick(mask, (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate), RATE_IGNORE_BITS)
    if all(r is None for r in rates):
        raise SetpointRejected(f"type_mask {mask:#04x} uses neither the attitude nor a body rate")
    return AttitudeSetpoint(body_rates_frd_radps=rates, thrust=thrust)


class OffboardService:
    def __init__(self, vehicle: VehicleAPI, ctx: TelemetryContext, texts: StatusTextEncoder, *, notice_interval_s: float = 1.0) -> None:
        self._vehicle = vehicle
        self._ctx = ctx
        self.counters = OffboardCounters()
        self.notices = RateLimitedNotice(texts, interval_s=notice_interval_s, what="setpoints rejected")

    def handle(self, msg: mavlink2.MAVLink_message, now_s: float, sender: Hashable) -> list[Outgoing]:
        kind = msg.get_type()
        if kind not in ("SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT", "SET_ATTITUDE_TARGET"):
            return []
        # PX4 accepts setpoints for component 0 or any of its own; only the system id routes.
        if msg.target_system not in (0, self._ctx.sysid):
            self.counters.wrong_target += 1
            return []
        try:
            if kind == "SET_POSITION_TARGET_LOCAL_NED":
                current = None
                if msg.coordinate_frame == mavlink2.MAV_FRAME_LOCAL_OFFSET_NED:
                    current = self._vehicle.snapshot().position_ned_m
                setpoint = setpoint_from_local_ned(msg, current)
            elif kind == "SET_ATTITUDE_TARGET":
                setpoint = setpoint_from_attitude_target(msg)
            else:
                setpoint = setpoint_from_global_int(msg, self._ctx)
        except SetpointRejected as exc:
            return self._reject(f"Setpoint rejected: {exc}", now_s)
        result = self._vehicle.submit(SetpointCommand(setpoint))
        if not result.accepted:
            return self._reject(f"Setpoint rejected: {result.reason or Result(result.result).name.lower()}", now_s)
        self.counters.accepted += 1
        return []

    def _reject(self, text: str, now_s: float) -> list[Outgoing]:
        self.counters.rejected += 1
        return self.notices.offer(Severity.WARNING, text, now_s)

    def deadline(self) -> float | None:
        return self.notices.deadline()

    def on_timer(self, now_s: float) -> list[Outgoing]:
        return self.notices.on_timer(now_s)
