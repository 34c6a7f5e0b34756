"""QGroundControl's Fly-view commands, read as PX4 reads them. Sans-I/O.

* DO_REPOSITION (192), by COMMAND_INT or COMMAND_LONG: "Go to location" and
  Pause. param1 ground speed (m/s; -1 or NaN: the cruise speed), param2 the
  MAV_DO_REPOSITION_FLAGS (CHANGE_MODE: switch to HOLD first), param4 yaw (NaN:
  keep), x/y latitude/longitude (COMMAND_INT degE7, INT32_MAX keeps the axis;
  COMMAND_LONG degrees, NaN keeps it), z altitude (NaN keeps it): AMSL for
  GLOBAL frames and COMMAND_LONG, above home for GLOBAL_RELATIVE_ALT. Pause is
  a reposition that keeps every axis.
* DO_CHANGE_SPEED (178): param2 the speed (m/s) of repositions and RTL's
  return; -2 goes back to MPC_XY_CRUISE, -1 changes nothing. param1 (air or
  ground speed) is read as ground speed: there is no airspeed here.
* DO_ORBIT (34), by COMMAND_INT or COMMAND_LONG, as PX4's FlightTaskOrbit reads
  it: param1 radius (m; its sign the direction, + clockwise), param2 tangential
  speed (m/s), param3 ORBIT_YAW_BEHAVIOUR, centre x/y and altitude z as for
  DO_REPOSITION (NaN / INT32_MAX keep the current centre or altitude). The
  vehicle flies PX4's nav state ORBIT (POSCTL sub mode POSCTL_ORBIT) and
  :class:`OrbitStatusStream` sends ORBIT_EXECUTION_STATUS while it does.
* DO_SET_HOME (179): param1 1 home at the current position, else at x/y/z
  (AMSL altitude, or above the old home in a _RELATIVE_ALT frame). HOME_POSITION
  goes out to every client at once, as PX4 publishes a changed home.

Each registers with the command service, which answers with exactly one
COMMAND_ACK; the vehicle's reasons for refusing go out as STATUSTEXT.
"""

from __future__ import annotations

import math
from collections.abc import Hashable

from pymavlink.dialects.v20 import common as mavlink2

from dataclasses import replace

from gcs_bridge.mavlink.commands import CommandArgs, CommandService, LinkStreams
from gcs_bridge.mavlink.outbox import EVERYONE, Outgoing, VehicleAPI
from gcs_bridge.mavlink.telemetry import ENCODERS, TelemetryContext, lat_lon_from_ned, ned_from_lat_lon
from vehicle.interface import ChangeSpeed, CommandResult, OrbitCommand, Reposition, Result, SetHome, Snapshot

INT32_MAX = 2**31 - 1
_RELATIVE = {mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}
_AMSL = {mavlink2.MAV_FRAME_GLOBAL, mavlink2.MAV_FRAME_GLOBAL_INT}


def global_point_from(args: CommandArgs, ctx: TelemetryContext) -> tuple[float | None, float | None, float | None] | str:
    """(north, east, down) local NED of a command's x/y/z position (None: that axis kept),
    or why it cannot be read."""
    if args.frame is not None and args.frame not in _RELATIVE | _AMSL:
        return f"frame {args.frame} not supported (use GLOBAL or GLOBAL_RELATIVE_ALT)"
    if args.frame is None:                                  # COMMAND_LONG: degrees, NaN keeps
        lat, lon = args.p(5), args.p(6)
        keep_xy = math.isnan(lat) or math.isnan(lon)
    else:                                                   # COMMAND_INT: degE7, INT32_MAX keeps
        keep_xy = args.p(5) == INT32_MAX or args.p(6) == INT32_MAX
        lat, lon = args.p(5) / 1e7, args.p(6) / 1e7
    north = east = None
    if not keep_xy:
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            return f"({lat}, {lon}) is not a latitude/longitude"
        north, east = ned_from_lat_lon(ctx, lat, lon)
    alt = args.p(7)
    down = None
    if not math.isnan(alt):
        down = -(alt if args.frame in _RELATIVE else alt - ctx.home_alt_m)
    return north, east, down


def reposition_from(args: CommandArgs, ctx: TelemetryContext) -> Reposition | str:
    """The Reposition a DO_REPOSITION asks for, or why it cannot be read."""
    point = global_point_from(args, ctx)
    if isinstance(point, str):
        return point
    north, east, down = point
    speed = args.p(1)
    yaw = args.p(4)
    flags = int(args.p(2)) if math.isfinite(args.p(2)) else 0
    return Reposition(north, east, down, None if math.isnan(speed) or speed <= 0.0 else speed,
                      None if math.isnan(yaw) else math.radians(yaw),
                      change_mode=bool(flags & mavlink2.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE))


def orbit_from(args: CommandArgs, ctx: TelemetryContext) -> OrbitCommand | str:
    """The OrbitCommand a DO_ORBIT asks for, or why it cannot be read (NaN keeps a value)."""
    point = global_point_from(args, ctx)
    if isinstance(point, str):
        return point
    north, east, down = point
    radius, speed, yaw = args.p(1), args.p(2), args.p(3)
    if math.isinf(radius) or math.isinf(speed) or math.isinf(yaw):
        return "parameters must not be infinite"
    return OrbitCommand(None if math.isnan(radius) else radius, None if math.isnan(speed) else speed,
                        None if math.isnan(yaw) else int(yaw), north, east, down)


class FlyViewCommands:
    def __init__(self, commands: CommandService, ctx: TelemetryContext, vehicle: VehicleAPI | None = None) -> None:
        self._commands = commands
        self._ctx = ctx
        self._vehicle = vehicle
        commands.register(mavlink2.MAV_CMD_DO_REPOSITION, self._reposition)
        commands.register(mavlink2.MAV_CMD_DO_CHANGE_SPEED, self._change_speed)
        if vehicle is not None:
            commands.register(mavlink2.MAV_CMD_DO_ORBIT, self._orbit)
            commands.register(mavlink2.MAV_CMD_DO_SET_HOME, self._set_home)

    def _reposition(self, args: CommandArgs, now_s: float, sender: Hashable, link: LinkStreams):
        rp = reposition_from(args, self._ctx)
        if isinstance(rp, str):
            return self._commands.submit_refusal(f"Reposition rejected: {rp}")
        return self._commands.submit(rp, "Reposition")

    def _change_speed(self, args: CommandArgs, now_s: float, sender: Hashable, link: LinkStreams):
        speed = args.p(2)
        if speed == -1.0:
            return [], CommandResult(Result.ACCEPTED)
        return self._commands.submit(ChangeSpeed(None if speed == -2.0 else speed), "Speed change")

    def _orbit(self, args: CommandArgs, now_s: float, sender: Hashable, link: LinkStreams):
        orbit = orbit_from(args, self._ctx)
        if isinstance(orbit, str):
            return self._commands.submit_refusal(f"Orbit rejected: {orbit}")
        return self._commands.submit(orbit, "Orbit")

    def _set_home(self, args: CommandArgs, now_s: float, sender: Hashable, link: LinkStreams):
        assert self._vehicle is not None
        snap = self._vehicle.snapshot()
        if args.p(1) == 1.0:
            home = snap.position_ned_m
        else:
            point = global_point_from(args, self._ctx)
            if isinstance(point, str):
                return self._commands.submit_refusal(f"Set home rejected: {point}")
            if any(v is None for v in point):
                return self._commands.submit_refusal("Set home rejected: latitude, longitude and altitude needed")
            north, east, down = point
            if args.frame in _RELATIVE:                   # above the old home
                down += snap.home_ned_m[2]
            home = (north, east, down)
        out, result = self._commands.submit(SetHome(home), "Set home")
        if result.accepted:
            # the snapshot of this step predates the command: HOME_POSITION from the new home
            moved = replace(snap, home_ned_m=tuple(home))
            out.append(Outgoing(ENCODERS["HOME_POSITION"](moved, self._ctx), EVERYONE))
        return out, result


ORBIT_STATUS_RATE_HZ = 2.0      # ORBIT_EXECUTION_STATUS while orbiting


class OrbitStatusStream:
    """ORBIT_EXECUTION_STATUS at ORBIT_STATUS_RATE_HZ while the vehicle orbits, to
    every client (PX4 streams it on its links while FlightTaskOrbit publishes
    orbit_status). Sans-I/O: ``on_timer(now_s, snapshot)`` and ``deadline``."""

    def __init__(self, ctx: TelemetryContext) -> None:
        self._ctx = ctx
        self._next_s = 0.0
        self._orbiting = False

    def deadline(self) -> float | None:
        """While orbiting, the next slot; otherwise none (the node's other timers, its
        streams, bring the first on_timer of an orbit)."""
        return self._next_s if self._orbiting else None

    def on_timer(self, now_s: float, snap: Snapshot) -> list[Outgoing]:
        self._orbiting = snap.orbit is not None
        if now_s < self._next_s or not self._orbiting:
            return []
        self._next_s = (math.floor(now_s * ORBIT_STATUS_RATE_HZ) + 1) / ORBIT_STATUS_RATE_HZ
        return [Outgoing(orbit_execution_status(snap, self._ctx), EVERYONE)]


def orbit_execution_status(snap: Snapshot, ctx: TelemetryContext) -> mavlink2.MAVLink_orbit_execution_status_message:
    """As PX4's FlightTaskOrbit fills orbit_status: frame GLOBAL, the centre in degE7,
    z the orbit's altitude AMSL, the radius signed (+ clockwise)."""
    o = snap.orbit
    assert o is not None
    lat, lon = lat_lon_from_ned(ctx, o.centre_n_m, o.centre_e_m)
    return mavlink2.MAVLink_orbit_execution_status_message(
        snap.time_usec, o.radius_m, mavlink2.MAV_FRAME_GLOBAL, int(round(lat * 1e7)), int(round(lon * 1e7)),
        ctx.home_alt_m - o.down_m)
