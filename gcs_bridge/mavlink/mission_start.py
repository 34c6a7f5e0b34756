"""MAV_CMD_MISSION_START (300), read as PX4 reads it. Sans-I/O.

param1 the first item (-1 or NaN: the current one), param2 the last item.
PX4's commander ignores param2 and QGroundControl sends 0 for both, so the
last item counts only when it lies after the first (0/0 flies the whole
mission, as on PX4). The vehicle decides (vehicle.modes: feasibility, arming,
AUTO.MISSION); its reason for refusing goes out as STATUSTEXT, and the
command service answers with exactly one COMMAND_ACK.
"""

from __future__ import annotations

import math
from collections.abc import Hashable

from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink.commands import CommandArgs, CommandService, LinkStreams
from vehicle.interface import StartMission


def start_mission_from(args: CommandArgs) -> StartMission | str:
    """The StartMission a MISSION_START asks for, or why it cannot be read."""
    first, last = args.p(1), args.p(2)
    for name, v in (("first item", first), ("last item", last)):
        if math.isfinite(v) and v != math.floor(v):
            return f"Mission start denied: {name} {v:g} is not an item number"
    first_seq = int(first) if math.isfinite(first) and first >= 0 else None
    last_seq = int(last) if math.isfinite(last) and last >= 0 and last > (first_seq or 0) else None
    return StartMission(first_seq, last_seq)


class MissionStartCommand:
    def __init__(self, commands: CommandService) -> None:
        self._commands = commands
        commands.register(mavlink2.MAV_CMD_MISSION_START, self._start)

    def _start(self, args: CommandArgs, now_s: float, sender: Hashable, link: LinkStreams):
        command = start_mission_from(args)
        if isinstance(command, str):
            return self._commands.submit_refusal(command)
        return self._commands.submit(command, "Mission start")
