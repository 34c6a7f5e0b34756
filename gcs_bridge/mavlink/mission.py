"""The mission protocol, answered for a vehicle that flies no missions. Sans-I/O.

Ground stations download the mission, geofence and rally points on connect
and wait for an answer; an empty list is the honest one:

* MISSION_REQUEST_LIST -> MISSION_COUNT 0 with the requested mission_type.
* MISSION_CLEAR_ALL -> MISSION_ACK ACCEPTED (there is nothing to clear).
* MISSION_COUNT (an upload): 0 items -> MISSION_ACK ACCEPTED; more ->
  MISSION_ACK UNSUPPORTED (we cannot fly it; refusing beats storing a mission
  that will never run).
* MISSION_REQUEST / MISSION_REQUEST_INT for any item -> MISSION_ACK
  INVALID_SEQUENCE (the list is empty).
* MISSION_TYPE_ALL in MISSION_CLEAR_ALL is accepted like the others.

Answers go to the requester, addressed to its system and component.
"""

from __future__ import annotations

from collections.abc import Hashable
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink.outbox import Outgoing, addressed_to_us
from gcs_bridge.mavlink.telemetry import TelemetryContext

MISSION_TYPES = {
    mavlink2.MAV_MISSION_TYPE_MISSION,
    mavlink2.MAV_MISSION_TYPE_FENCE,
    mavlink2.MAV_MISSION_TYPE_RALLY,
    mavlink2.MAV_MISSION_TYPE_ALL,
}

HANDLED = ("MISSION_REQUEST_LIST", "MISSION_CLEAR_ALL", "MISSION_COUNT", "MISSION_REQUEST", "MISSION_REQUEST_INT")


@dataclass(slots=True)
class MissionCounters:
    requests: int = 0
    wrong_target: int = 0


class MissionService:
    def __init__(self, ctx: TelemetryContext) -> None:
        self._ctx = ctx
        self.counters = MissionCounters()

    def handle(self, msg: mavlink2.MAVLink_message, now_s: float, sender: Hashable) -> list[Outgoing]:
        kind = msg.get_type()
        if kind not in HANDLED:
            return []
        if not addressed_to_us(msg, self._ctx.sysid, self._ctx.compid):
            self.counters.wrong_target += 1
            return []
        self.counters.requests += 1
        mission_type = getattr(msg, "mission_type", mavlink2.MAV_MISSION_TYPE_MISSION)
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        if mission_type not in MISSION_TYPES:
            return [Outgoing(mavlink2.MAVLink_mission_ack_message(sysid, compid, mavlink2.MAV_MISSION_UNSUPPORTED, mission_type), sender)]
        if kind == "MISSION_REQUEST_LIST":
            reply = mavlink2.MAVLink_mission_count_message(sysid, compid, 0, mission_type)
        elif kind == "MISSION_CLEAR_ALL":
            reply = mavlink2.MAVLink_mission_ack_message(sysid, compid, mavlink2.MAV_MISSION_ACCEPTED, mission_type)
        elif kind == "MISSION_COUNT":
            result = mavlink2.MAV_MISSION_ACCEPTED if msg.count == 0 else mavlink2.MAV_MISSION_UNSUPPORTED
            reply = mavlink2.MAVLink_mission_ack_message(sysid, compid, result, mission_type)
        else:  # an item of an empty list
            reply = mavlink2.MAVLink_mission_ack_message(sysid, compid, mavlink2.MAV_MISSION_INVALID_SEQUENCE, mission_type)
        return [Outgoing(reply, sender)]
