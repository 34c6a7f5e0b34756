"""The telemetry keys of one mirrored vehicle: which MAVLink message feeds each,
at whose rate, and how its payload is built (a table, no session).

=======================  ======================================================
heartbeat                HEARTBEAT's fields + armed, mode, landed_state (1 Hz)
attitude                 ATTITUDE
attitude_quaternion      ATTITUDE_QUATERNION
local_position_ned       LOCAL_POSITION_NED
global_position_int      GLOBAL_POSITION_INT
battery                  BATTERY_STATUS
motors                   ACTUATOR_OUTPUT_STATUS, the 4 motor outputs 0..1
statustext               the vehicle's messages to the operator, one per event
=======================  ======================================================

The rates are those of the MAVLink API link (``telemetry.ONBOARD_RATES_HZ``),
on the same absolute time slots, so a zenoh sample and the MAVLink message with
the same ``time_boot_ms`` carry the same numbers.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from gcs_bridge.mavlink import telemetry
from gcs_bridge.zenoh.payloads import PayloadBuilder, heartbeat_payload, motors_payload, plain_payload


@dataclass(frozen=True, slots=True)
class Stream:
    """One telemetry key: which MAVLink encoder feeds it, and at whose rate."""

    message: str           # name in telemetry.ENCODERS
    rate_of: str           # the MAVLink stream whose API-link rate this key follows
    build: PayloadBuilder  # -> the payload to put (before the mirror adds sysid and network)


STREAMS: dict[str, Stream] = {
    "heartbeat": Stream("HEARTBEAT", "HEARTBEAT", heartbeat_payload),
    "attitude": Stream("ATTITUDE", "ATTITUDE", plain_payload),
    "attitude_quaternion": Stream("ATTITUDE_QUATERNION", "ATTITUDE_QUATERNION", plain_payload),
    "local_position_ned": Stream("LOCAL_POSITION_NED", "LOCAL_POSITION_NED", plain_payload),
    "global_position_int": Stream("GLOBAL_POSITION_INT", "GLOBAL_POSITION_INT", plain_payload),
    "battery": Stream("BATTERY_STATUS", "BATTERY_STATUS", plain_payload),
    # The API link streams motors as SERVO_OUTPUT_RAW (PWM); zenoh gives the 0..1
    # outputs of ACTUATOR_OUTPUT_STATUS, at the same rate.
    "motors": Stream("ACTUATOR_OUTPUT_STATUS", "SERVO_OUTPUT_RAW", motors_payload),
}

EVENT_KEY = "statustext"   # the vehicle's events (STATUSTEXT on MAVLink), as they happen

# Every per-vehicle key a subscriber can follow, in the order samples are built.
FOLLOWABLE: tuple[str, ...] = (*STREAMS, EVENT_KEY)


def zenoh_rates_hz(link_rates_hz: Mapping[str, float] = telemetry.ONBOARD_RATES_HZ) -> dict[str, float]:
    """Per zenoh key, the rate of the matching stream on the MAVLink API link."""
    return {key: link_rates_hz[s.rate_of] for key, s in STREAMS.items() if link_rates_hz.get(s.rate_of, 0.0) > 0.0}
