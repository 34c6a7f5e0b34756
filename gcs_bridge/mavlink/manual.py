"""MANUAL_CONTROL -> the vehicle's sticks. Sans-I/O.

A joystick in QGroundControl (or its virtual joystick), MAVSDK's ManualControl
plugin and scripts send MANUAL_CONTROL: x (pitch, forward +), y (roll,
right +) and r (yaw) in -1000..1000, z (throttle) in 0..1000 with 500 centred,
as PX4 reads them for a multicopter. They become the vehicle's ManualControl;
POSCTL and ALTCTL fly them, and refuse to start until sticks arrive. Out-of-range
values are refused by the vehicle and counted, with a rate-limited STATUSTEXT.
Messages for another system are ignored and counted.
"""

from __future__ import annotations

from collections.abc import Hashable
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink.outbox import Outgoing, RateLimitedNotice, StatusTextEncoder, VehicleAPI
from gcs_bridge.mavlink.telemetry import TelemetryContext
from vehicle.interface import ManualControl, Severity

STICK_FULL = 1000.0


@dataclass(slots=True)
class ManualCounters:
    accepted: int = 0
    rejected: int = 0
    wrong_target: int = 0


class ManualControlService:
    def __init__(self, vehicle: VehicleAPI, ctx: TelemetryContext, texts: StatusTextEncoder, *,
                 notice_interval_s: float = 1.0) -> None:
        self._vehicle = vehicle
        self._ctx = ctx
        self.counters = ManualCounters()
        self.notices = RateLimitedNotice(texts, interval_s=notice_interval_s, what="stick inputs rejected")

    def handle(self, msg: mavlink2.MAVLink_message, now_s: float, sender: Hashable) -> list[Outgoing]:
        if msg.get_type() != "MANUAL_CONTROL":
            return []
        if msg.target not in (0, self._ctx.sysid):
            self.counters.wrong_target += 1
            return []
        sticks = ManualControl(msg.x / STICK_FULL, msg.y / STICK_FULL, msg.z / STICK_FULL, msg.r / STICK_FULL)
        result = self._vehicle.submit(sticks)
        if not result.accepted:
            self.counters.rejected += 1
            return self.notices.offer(Severity.WARNING, result.reason, now_s)
        self.counters.accepted += 1
        return []

    def deadline(self) -> float | None:
        return self.notices.deadline()

    def on_timer(self, now_s: float) -> list[Outgoing]:
        return self.notices.on_timer(now_s)
