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

Each registers with the command service, which answers with exactly one
COMMAND_ACK; the vehicle's reasons for refusing go out as STATUSTEXT.
"""

from __future__ import annotations

import math
from collections.abc import Hashable

from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink.commands import CommandArgs, CommandService, LinkStreams
from gcs_bridge.mavlink.telemetry import TelemetryContext, ned_from_lat_lon
from vehicle.interface import ChangeSpeed, CommandResult, Reposition, Result

INT32_MAX = 2**31 - 1
_RELATIVE = {mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}
_AMSL = {mavlink2.MAV_FRAME_GLOBAL, mavlink2.MAV_FRAME_GLOBAL_INT}


def reposition_from(args: CommandArgs, ctx: TelemetryContext) -> Reposition | str:
    """The Reposition a DO_REPOSITION asks for, or why it cannot be read."""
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
    speed = args.p(1)
    yaw = args.p(4)
    flags = int(args.p(2)) if math.isfinite(args.p(2)) else 0
    return Reposition(north, east, down, None if math.isnan(speed) or speed <= 0.0 else speed,
                      None if math.isnan(yaw) else math.radians(yaw),
                      change_mode=bool(flags & mavlink2.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE))


class FlyViewCommands:
    def __init__(self, commands: CommandService, ctx: TelemetryContext) -> None:
        self._commands = commands
        self._ctx = ctx
        commands.register(mavlink2.MAV_CMD_DO_REPOSITION, self._reposition)
        commands.register(mavlink2.MAV_CMD_DO_CHANGE_SPEED, self._change_speed)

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
