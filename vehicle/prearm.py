"""Pre-arm checks as PX4's HealthAndArmingChecks report them.

Each check is a function of the flight modes (and through them what the
vehicle knows: battery level, injected failures, mode, and whatever a later
check needs) and the parameters; it returns what fails, a
:class:`~vehicle.health_checks.CheckFailure` (which check of
:class:`~vehicle.health_checks.Check`, the modes it blocks, and the reason as
PX4 words it after "Preflight Fail: "), or None. :data:`PREARM_CHECKS` is the list Arm
runs (unless forced); a new check is one more function and one line there.
The flight modes say each failure as STATUSTEXT "Preflight Fail: ..." and
deny the arming with the first; SYS_STATUS's PREARM_CHECK health bit shows
whether all pass (what QGroundControl's and MAVSDK's "armable" read), and
the snapshot's ``checks`` carries the failures themselves (which the
bridge reports as PX4's health and arming check events).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

from vehicle.geofence import home_inside_fence
from vehicle.health_checks import ALL_MODES, Check, CheckFailure
from vehicle.interface import FlightMode
from vehicle.params import ParamValues

if TYPE_CHECKING:
    from vehicle.modes import FlightModes

PrearmCheck = Callable[["FlightModes", ParamValues], "CheckFailure | None"]

# Modes that need a position estimate (PX4's mode requirements).
POSITION_MODES = frozenset({FlightMode.POSCTL, FlightMode.OFFBOARD, FlightMode.TAKEOFF, FlightMode.HOLD,
                            FlightMode.RTL, FlightMode.LAND, FlightMode.MISSION,
                            FlightMode.ORBIT})
BATTERY_CRITICAL = 2      # vehicle.modes.BatteryLevel.CRITICAL (PX4: arming fails at critical or worse)


def battery_check(modes: FlightModes, pv: ParamValues) -> CheckFailure | None:
    """PX4's batteryCheck: a disconnected pack, or one at the critical level or below."""
    if not modes.failures.battery_ok:
        return CheckFailure(Check.BATTERY_UNHEALTHY, ALL_MODES, "Battery unhealthy")
    if modes.battery_level >= BATTERY_CRITICAL:
        return CheckFailure(Check.BATTERY_LOW, ALL_MODES, "low battery")
    return None


def gps_check(modes: FlightModes, pv: ParamValues) -> CheckFailure | None:
    """PX4's estimator GNSS check: no GPS denies arming in every mode with COM_ARM_WO_GPS 0."""
    if modes.failures.gps_ok or pv["COM_ARM_WO_GPS"] != 0:
        return None
    return CheckFailure(Check.GPS_FIX, ALL_MODES, "GPS lost (COM_ARM_WO_GPS requires GPS)")


def position_check(modes: FlightModes, pv: ParamValues) -> CheckFailure | None:
    """PX4's mode requirements: without GPS the modes that need a position can neither arm nor run."""
    if modes.failures.gps_ok:
        return None
    needs = modes.mode.name if modes.mode in POSITION_MODES else "position modes"
    return CheckFailure(Check.GLOBAL_POSITION, POSITION_MODES, f"GPS lost: {needs} needs a position estimate")


def mission_check(modes: FlightModes, pv: ParamValues) -> CheckFailure | None:
    """PX4's missionCheck: arming in AUTO.MISSION needs a feasible mission."""
    if modes.mode is not FlightMode.MISSION:
        return None
    reason = modes.mission.feasible(modes.landed, pv)
    return None if reason is None else CheckFailure(Check.MISSION, frozenset({FlightMode.MISSION}),
                                                    f"Mission: {reason}")


def geofence_check(modes: FlightModes, pv: ParamValues) -> CheckFailure | None:
    """PX4's geofenceCheck: home must satisfy the fence in use (it may have moved
    out of it since the upload, by DO_SET_HOME)."""
    home_n, home_e, _ = modes.home_ned_m
    if home_inside_fence(modes.fence.fence, home_n, home_e):
        return None
    return CheckFailure(Check.GEOFENCE_HOME, ALL_MODES, "Geofence invalid, doesn't contain Home position")


PREARM_CHECKS: tuple[PrearmCheck, ...] = (
    battery_check,
    gps_check,
    position_check,
    mission_check,
    geofence_check,
)


def prearm_checks(modes: FlightModes, pv: ParamValues,
                  checks: tuple[PrearmCheck, ...] = PREARM_CHECKS) -> tuple[CheckFailure, ...]:
    """What fails now, in the checks' order (empty: the vehicle may arm)."""
    return tuple(failure for check in checks if (failure := check(modes, pv)) is not None)


def prearm_failures(modes: FlightModes, pv: ParamValues,
                    checks: tuple[PrearmCheck, ...] = PREARM_CHECKS) -> list[str]:
    """The reasons of what keeps the vehicle from arming in its mode now, in the
    checks' order (empty: the vehicle may arm)."""
    return [f.reason for f in prearm_checks(modes, pv, checks) if modes.mode in f.modes]
