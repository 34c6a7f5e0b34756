"""Failure injection as PX4 SITL does it (MAV_CMD_INJECT_FAILURE, SYS_FAILURE_EN).

What can be failed, and what each does here:

* ``SYSTEM_MOTOR`` OFF: motor ``instance`` (1..4; 0 all) gets no voltage -- the
  plant's motor-health input. OK restores it.
* ``SYSTEM_BATTERY`` OFF: the pack reads disconnected (PX4 suppresses its
  battery_status): battery unhealthy -- a pre-arm failure, a warning in flight.
  The motors still have power. WRONG: the pack reads just below BAT_CRIT_THR
  (PX4's SYS_FAIL_BAT_LVL default, critical), so the battery failsafe takes
  COM_LOW_BAT_ACT's critical action. OK restores the true reading.
* ``SENSOR_GPS`` OFF: no position estimate -- the position modes cannot run and
  the flight modes fall back as PX4's failsafe framework does. OK restores it.

The injector holds the injected state only; the flight modes react to it and
the vehicle (solo or a swarm's) copies :attr:`FailureInjector.motor_health`
and :meth:`FailureInjector.battery_reading_max` into the plant's inputs.
"""

from __future__ import annotations

from vehicle.interface import CommandResult, FailureType, FailureUnit, InjectFailure, Result
from vehicle.params import ParamValues

MOTORS = 4
# PX4's injector accepts these (FailureTable); the rest are UNSUPPORTED here.
_SUPPORTED = {
    FailureUnit.SYSTEM_MOTOR: {FailureType.OK, FailureType.OFF},
    FailureUnit.SYSTEM_BATTERY: {FailureType.OK, FailureType.OFF, FailureType.WRONG},
    FailureUnit.SENSOR_GPS: {FailureType.OK, FailureType.OFF},
}
# A WRONG battery reads this far below the critical threshold (PX4's trigger margin).
BATTERY_TRIGGER_MARGIN = 0.01


class FailureInjector:
    def __init__(self) -> None:
        self.motor_health = [1.0] * MOTORS      # 0: failed (the plant's input)
        self.battery = FailureType.OK
        self.gps = FailureType.OK

    @property
    def gps_ok(self) -> bool:
        return self.gps is FailureType.OK

    @property
    def battery_ok(self) -> bool:
        return self.battery is not FailureType.OFF

    @property
    def motors_ok(self) -> bool:
        return all(h > 0.0 for h in self.motor_health)

    def battery_reading_max(self, pv: ParamValues) -> float:
        """The most charge the battery may report (1: the truth)."""
        if self.battery is FailureType.WRONG:
            return max(0.0, pv["BAT_CRIT_THR"] - BATTERY_TRIGGER_MARGIN)
        return 1.0

    def refusal(self, cmd: InjectFailure, pv: ParamValues) -> CommandResult | None:
        """Why the command cannot be applied (DENIED / UNSUPPORTED), or None."""
        if pv["SYS_FAILURE_EN"] == 0:
            return CommandResult(Result.DENIED, "Failure injection disabled (set SYS_FAILURE_EN to 1)")
        if cmd.failure not in _SUPPORTED.get(cmd.unit, ()):
            return CommandResult(Result.UNSUPPORTED,
                                 f"Failure injection: {cmd.failure.name} of {cmd.unit.name} is not supported")
        if cmd.unit is FailureUnit.SYSTEM_MOTOR and not 0 <= cmd.instance <= MOTORS:
            return CommandResult(Result.DENIED, f"Failure injection: no motor {cmd.instance} (1..{MOTORS}, 0 all)")
        return None

    def apply(self, cmd: InjectFailure) -> list[str]:
        """Apply an accepted injection; return what changed, as operator messages."""
        failing = cmd.failure is not FailureType.OK
        if cmd.unit is FailureUnit.SYSTEM_MOTOR:
            motors = range(1, MOTORS + 1) if cmd.instance == 0 else (cmd.instance,)
            for m in motors:
                self.motor_health[m - 1] = 0.0 if failing else 1.0
            return [f"Motor {m} failed" if failing else f"Motor {m} restored" for m in motors]
        if cmd.unit is FailureUnit.SYSTEM_BATTERY:
            self.battery = cmd.failure
            return [{FailureType.OFF: "Battery disconnected (failure injected)",
                     FailureType.WRONG: "Battery reading wrong (failure injected)"}.get(cmd.failure,
                                                                                         "Battery restored")]
        self.gps = cmd.failure
        return ["GPS lost (failure injected)" if failing else "GPS restored"]
