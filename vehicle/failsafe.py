"""PX4's failsafes: the actions, the failsafe delay, and the flight modes' reactions.

A failsafe condition (the GCS link lost, ...) selects an action from its
parameter (NAV_DLL_ACT for the link). PX4 holds for COM_FAIL_ACT_T before a
return or a land, so the operator can react ("Failsafe activated: entering
Hold for 5 seconds"); a mode change by the operator in that time takes over
and cancels the action. Hold, disarm and terminate do not wait; a delay of
0.1 s or less is none. The flight modes carry these out; this module holds
the action table and the pending delayed action, pure data over simulated
time (the modes' watch wakes at :attr:`DelayedAction.due_s`).

:class:`FailsafeModes` is the failsafe half of :class:`~vehicle.modes.FlightModes`
(which it is mixed into; kept here so the modes file stays the modes'): the
GCS link-loss action, injected failures and PX4's mode fallback without GPS,
crash reports (:mod:`vehicle.crash`), the pre-arm refusal
(:mod:`vehicle.prearm`) and the vehicle's :class:`~vehicle.interface.Health`.
It uses the modes' state and transitions (``armed``, ``landed``, ``mode``,
``_enter``, ``_disarm``, ``notify``) and never touches the plant.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from vehicle.control import Estimate
from vehicle.crash import CrashDetector
from vehicle.failures import FailureInjector
from vehicle.guidance import Guidance, YawLaw, ZLaw
from vehicle.health_checks import CheckFailure
from vehicle.interface import (
    Command,
    CommandResult,
    FailureType,
    FlightMode,
    GcsLink,
    Health,
    InjectFailure,
    Land,
    OrbitCommand,
    Result,
    ReturnToLaunch,
    Reposition,
    SetMode,
    Severity,
    StartMission,
    Takeoff,
)
from vehicle.params import ParamValues
from vehicle.prearm import BATTERY_CRITICAL, POSITION_MODES, prearm_failures

MIN_DELAY_S = 0.1      # PX4: COM_FAIL_ACT_T at or below this is no delay


class FailsafeAction(enum.IntEnum):
    """PX4's Action, in its order of severity (the values we fly)."""

    NONE = 0
    WARN = 1
    FALLBACK_ALTCTL = 3
    HOLD = 5
    RTL = 6
    LAND = 7
    DESCEND = 8
    DISARM = 9
    TERMINATE = 10

    @property
    def mode(self) -> FlightMode | None:
        """The flight mode the action flies (DESCEND: LAND without position)."""
        return {FailsafeAction.FALLBACK_ALTCTL: FlightMode.ALTCTL, FailsafeAction.HOLD: FlightMode.HOLD,
                FailsafeAction.RTL: FlightMode.RTL, FailsafeAction.LAND: FlightMode.LAND,
                FailsafeAction.DESCEND: FlightMode.LAND}.get(self)


def link_loss_action(nav_dll_act: float) -> FailsafeAction:
    """NAV_DLL_ACT as PX4's fromNavDllOrRclActParam reads it (other values: none)."""
    return {1: FailsafeAction.HOLD, 2: FailsafeAction.RTL, 3: FailsafeAction.LAND, 5: FailsafeAction.TERMINATE,
            6: FailsafeAction.DISARM}.get(int(nav_dll_act), FailsafeAction.NONE)


def action_delay_s(action: FailsafeAction, pv: ParamValues) -> float:
    """How long PX4 holds before the action (0: at once)."""
    delay = pv["COM_FAIL_ACT_T"]
    if action in (FailsafeAction.RTL, FailsafeAction.LAND, FailsafeAction.DESCEND) and delay > MIN_DELAY_S:
        return delay
    return 0.0


@dataclass(frozen=True, slots=True)
class DelayedAction:
    """An action waiting out COM_FAIL_ACT_T in HOLD."""

    action: FailsafeAction
    cause: str
    due_s: float


class FailsafeModes:
    """The failsafe half of FlightModes (see the module docstring)."""

    def _init_failsafes(self) -> None:
        self.failures = FailureInjector()
        self.crash = CrashDetector()
        self.gcs_lost = False
        self.prearm_ok = True
        self.checks: tuple[CheckFailure, ...] = ()   # the failing pre-arm checks (vehicle.prearm)
        self._failsafe_flag = False
        self._failsafe_pending: DelayedAction | None = None
        self._descend = False                           # LAND without a position estimate (PX4's Descend)
        self._gps_fallback_from: FlightMode | None = None

    def health(self) -> Health:
        return Health(gps_ok=self.failures.gps_ok, battery_ok=self.failures.battery_ok,
                      motors_ok=self.failures.motors_ok, prearm_ok=self.prearm_ok, failsafe=self.failsafe_active,
                      crashed=self.crash.crashed)

    @property
    def failsafe_active(self) -> bool:
        """A failsafe action is in effect (HEARTBEAT says CRITICAL)."""
        return self.armed and (self._failsafe_flag or self._gps_fallback_from is not None
                               or self.battery_level >= BATTERY_CRITICAL)

    def _prearm_refusal(self, now: float) -> CommandResult | None:
        failures = prearm_failures(self, self.params.values())
        if not failures:
            return None
        for reason in failures:
            self.notify(now, Severity.CRITICAL, f"Preflight Fail: {reason}")
        return CommandResult(Result.DENIED, f"Arming denied: {', '.join(failures)}")

    def _position_refusal(self, command: Command) -> CommandResult | None:
        """Without GPS the position modes cannot run (LAND becomes Descend)."""
        if self.failures.gps_ok:
            return None
        target = (command.mode if isinstance(command, SetMode) else FlightMode.TAKEOFF if isinstance(command, Takeoff)
                  else FlightMode.RTL if isinstance(command, ReturnToLaunch)
                  else FlightMode.HOLD if isinstance(command, Reposition)
                  else FlightMode.MISSION if isinstance(command, StartMission)
                  else FlightMode.ORBIT if isinstance(command, OrbitCommand) else None)
        if target is None or target is FlightMode.LAND or target not in POSITION_MODES:
            return None
        return CommandResult(Result.TEMPORARILY_REJECTED,
                             f"Switching to {target.name} is currently not possible: GPS lost")

    def _operator_mode_change(self, command: Command) -> None:
        """An accepted mode change by the operator takes over from a failsafe (PX4)."""
        if not isinstance(command, (SetMode, Land, ReturnToLaunch, Takeoff)):
            return
        self._failsafe_pending, self._failsafe_flag, self._gps_fallback_from = None, False, None
        if self.mode is FlightMode.LAND and not self.failures.gps_ok:
            self._descend = True

    def _descend_guidance(self, pv: ParamValues) -> Guidance:
        """PX4's Descend: level, down at MPC_LAND_SPEED, no position (none is known)."""
        return Guidance(True, ZLaw.DESCEND, vz_mps=pv["MPC_LAND_SPEED"], roll_rad=0.0, pitch_rad=0.0,
                        yaw_law=YawLaw.HOLD)

    def _detect_crash(self, now: float, est: Estimate, pv: ParamValues, touched_down: bool) -> None:
        crash = self.crash.detect(now, est, self.armed, touched_down, pv)
        if crash is None:
            return
        self.notify(now, Severity.EMERGENCY, crash.text)
        if self.armed:
            self._disarm(now, "Disarmed: crash detected")

    def _failsafe_input(self, command: GcsLink | InjectFailure, now: float, est: Estimate) -> CommandResult:
        pv = self.params.values()
        if isinstance(command, GcsLink):
            self._gcs_link(command.connected, now, est, pv)
            return CommandResult(Result.ACCEPTED)
        refusal = self.failures.refusal(command, pv)
        if refusal is not None:
            self.commands_rejected += 1
            return refusal
        gps_was_ok = self.failures.gps_ok
        severity = Severity.INFO if command.failure is FailureType.OK else Severity.CRITICAL
        for text in self.failures.apply(command):
            self.notify(now, severity, text)
        if self.failures.gps_ok != gps_was_ok:
            self._gps_changed(now, est)
        return CommandResult(Result.ACCEPTED)

    def _gcs_link(self, connected: bool, now: float, est: Estimate, pv: ParamValues) -> None:
        """PX4's data link check and NAV_DLL_ACT (ignored disarmed, landed and in LAND)."""
        if connected:
            if self.gcs_lost:
                self.notify(now, Severity.INFO, "Data link regained")
            self.gcs_lost = False
            return
        if self.gcs_lost:
            return
        self.gcs_lost = True
        self.notify(now, Severity.WARNING, "Connection to ground station lost")
        if self.armed and not self.landed and self.mode is not FlightMode.LAND:
            self._failsafe(link_loss_action(pv["NAV_DLL_ACT"]), "GCS connection lost", now, est, pv)

    def _failsafe(self, action: FailsafeAction, cause: str, now: float, est: Estimate, pv: ParamValues) -> None:
        if action is FailsafeAction.NONE:
            return
        if action in (FailsafeAction.DISARM, FailsafeAction.TERMINATE):
            what = "lockdown" if action is FailsafeAction.DISARM else "flight termination"
            self.notify(now, Severity.EMERGENCY, f"Failsafe activated: {cause}, {what}")
            self._disarm(now, "Disarmed by failsafe")
            return
        if not self.failures.gps_ok:                      # no position: HOLD, RTL and LAND cannot run
            action = FailsafeAction.DESCEND
        if self.mode is action.mode and not (action is FailsafeAction.DESCEND and not self._descend):
            self.notify(now, Severity.WARNING, f"{cause}: already in {self.mode.name}")
            return
        self._failsafe_flag = True
        delay = action_delay_s(action, pv) if self.failures.gps_ok else 0.0
        if delay > 0.0:
            self.notify(now, Severity.CRITICAL, f"Failsafe activated: entering Hold for {delay:.0f} seconds")
            if self.mode is not FlightMode.HOLD:
                self._enter(FlightMode.HOLD, now, est)
            self._failsafe_pending = DelayedAction(action, cause, now + delay)
            return
        self._take_failsafe_action(action, now, est)

    def _take_failsafe_action(self, action: FailsafeAction, now: float, est: Estimate) -> None:
        target = action.mode
        assert target is not None
        name = "Descend" if action is FailsafeAction.DESCEND else target.name
        self.notify(now, Severity.CRITICAL, f"Failsafe activated: switching to {name}")
        self._enter(target, now, est)
        self._descend = action is FailsafeAction.DESCEND

    def _run_pending_failsafe(self, now: float, est: Estimate) -> None:
        pending = self._failsafe_pending
        if pending is None or now < pending.due_s:
            return
        self._failsafe_pending = None
        if self.armed and not self.landed:
            self._take_failsafe_action(pending.action, now, est)

    def _gps_changed(self, now: float, est: Estimate) -> None:
        """PX4's mode fallback without a position: POSCTL -> ALTCTL, the rest -> Descend;
        back to the mode the operator chose when the position returns."""
        flying = self.armed and not self.landed
        if not self.failures.gps_ok:
            if not flying or self.mode is FlightMode.ALTCTL:
                return
            self._gps_fallback_from = self.mode
            self._failsafe_pending = None
            if self.mode is FlightMode.POSCTL and self._sticks_ok(now, self.params.values()):
                self.notify(now, Severity.CRITICAL, "Failsafe activated: Autopilot disengaged, switching to ALTCTL")
                self._enter(FlightMode.ALTCTL, now, est)
            else:
                self.notify(now, Severity.CRITICAL, "Failsafe activated: Autopilot disengaged, switching to Descend")
                self._enter(FlightMode.LAND, now, est)
                self._descend = True
            return
        previous, self._gps_fallback_from = self._gps_fallback_from, None
        if previous is None or not flying:
            return
        pv = self.params.values()
        if previous is FlightMode.OFFBOARD and not self._stream_ok(now, pv):
            previous = FlightMode.HOLD
        if previous is FlightMode.MISSION and self.mission.start(now, est, pv, self.landed):
            previous = FlightMode.HOLD                   # the mission cannot resume: hold instead
        self.notify(now, Severity.INFO, f"Position regained: back to {previous.name}")
        self._enter(previous, now, est)
