"""Pre-arm checks as PX4's HealthAndArmingChecks report them.

Each check is a function of the flight modes (and through them what the
vehicle knows: battery level, injected failures, mode, and whatever a later
check needs) and the parameters; it returns what fails, as PX4 words it
after "Preflight Fail: ", or None. :data:`PREARM_CHECKS` is the list Arm
runs (unless forced); a new check is one more function and one line there.
The flight modes say each failure as STATUSTEXT "Preflight Fail: ..." and
deny the arming with the first; SYS_STATUS's PREARM_CHECK health bit shows
whether all pass (what QGroundControl's and MAVSDK's "armable" read).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

from vehicle.geofence import home_inside_fence
from vehicle.interface import FlightMode
from vehicle.params import ParamValues

if TYPE_CHECKING:
    from vehicle.modes import FlightModes

PrearmCheck = Callable[["FlightModes", ParamValues], "str | None"]

# Modes that need a position estimate (PX4's mode requirements).
POSITION_MODES = frozenset({FlightMode.POSCTL, FlightMode.OFFBOARD, FlightMode.TAKEOFF, FlightMode.HOLD,
                            FlightMode.RTL, FlightMode.LAND, FlightMode.MISSION,
                            FlightMode.ORBIT})
BATTERY_CRITICAL = 2      # vehicle.modes.BatteryLevel.CRITICAL (PX4: arming fails at critical or worse)


def battery_check(modes: FlightModes, pv: ParamValues) -> str | None:
    """PX4's batteryCheck: a disconnected pack, or one at the critical level or below."""
    if not modes.failures.battery_ok:
        return "Battery unhealthy"
    if modes.battery_level >= BATTERY_CRITICAL:
        return "low battery"
    return None


def gps_check(modes: FlightModes, pv: ParamValues) -> str | None:
    """No GPS: arming is denied with COM_ARM_WO_GPS 0, and in a mode that needs a position."""
    if modes.failures.gps_ok:
        return None
    if pv["COM_ARM_WO_GPS"] == 0:
        return "GPS lost (COM_ARM_WO_GPS requires GPS)"
    if modes.mode in POSITION_MODES:
        return f"GPS lost: {modes.mode.name} needs a position estimate"
    return None


def mission_check(modes: FlightModes, pv: ParamValues) -> str | None:
    """PX4's missionCheck: arming in AUTO.MISSION needs a feasible mission."""
    if modes.mode is not FlightMode.MISSION:
        return None
    reason = modes.mission.feasible(modes.landed, pv)
    return None if reason is None else f"Mission: {reason}"


def geofence_check(modes: FlightModes, pv: ParamValues) -> str | None:
    """PX4's geofenceCheck: home must satisfy the fence in use (it may have moved
    out of it since the upload, by DO_SET_HOME)."""
    home_n, home_e, _ = modes.home_ned_m
    if home_inside_fence(modes.fence.fence, home_n, home_e):
        return None
    return "Geofence invalid, doesn't contain Home position"


PREARM_CHECKS: tuple[PrearmCheck, ...] = (
    battery_check,
    gps_check,
    mission_check,
    geofence_check,
)


def prearm_failures(modes: FlightModes, pv: ParamValues,
                    checks: tuple[PrearmCheck, ...] = PREARM_CHECKS) -> list[str]:
    """What fails now, in the checks' order (empty: the vehicle may arm)."""
    return [reason for check in checks if (reason := check(modes, pv)) is not None]
