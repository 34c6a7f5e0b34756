"""PX4's failsafe actions and the failsafe delay (commander/failsafe/framework).

A failsafe condition (the GCS link lost, ...) selects an action from its
parameter (NAV_DLL_ACT for the link). PX4 holds for COM_FAIL_ACT_T before a
return or a land, so the operator can react ("Failsafe activated: entering
Hold for 5 seconds"); a mode change by the operator in that time takes over
and cancels the action. Hold, disarm and terminate do not wait; a delay of
0.1 s or less is none. The flight modes carry these out; this module holds
the action table and the pending delayed action, pure data over simulated
time (the modes' watch wakes at :attr:`DelayedAction.due_s`).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from vehicle.interface import FlightMode
from vehicle.params import ParamValues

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
