"""What the health and arming checks find, structured as PX4's HealthAndArmingChecks reports it.

PX4's checks do not just print "Preflight Fail: ...": each failure is one
check (an identifier with a fixed message), the flight modes it blocks, the
health component it concerns and a log level; the vehicle's health is a set of
components that are present, in error or in warning. Ground stations show that
in their arming panels (the bridge sends it as PX4's events).

This module is the one definition of our checks: :class:`Check` lists every
check the vehicle can fail (with PX4's event name, so the bridge derives PX4's
event id from it), the checks of :mod:`vehicle.prearm` return
:class:`CheckFailure` s of them (the snapshot's ``checks``), and the
bridge generates the ground station's metadata from this enum.
Nothing here knows of MAVLink.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from vehicle.interface import FlightMode, Health, Severity


class HealthComponent(enum.Enum):
    """PX4's health components we have (events' health_component_t): value = PX4's bit index."""

    NONE = 0           # not assigned to a component
    GPS = 3
    MOTORS_ESCS = 8
    BATTERY = 11
    SYSTEM = 20

    @property
    def px4_name(self) -> str:
        return self.name.lower()

    @property
    def label(self) -> str:
        return _LABELS[self]


_LABELS = {HealthComponent.NONE: "None", HealthComponent.GPS: "GPS", HealthComponent.MOTORS_ESCS: "Motors/ESCs",
           HealthComponent.BATTERY: "Battery", HealthComponent.SYSTEM: "System"}


class CheckKind(enum.Enum):
    """PX4's reporter.healthFailure (the component is unhealthy) or armingCheckFailure."""

    HEALTH = "health"
    ARMING_CHECK = "arming_check"


@dataclass(frozen=True, slots=True)
class CheckDef:
    event_name: str            # PX4's events::ID("...") name
    message: str               # PX4's message for it
    component: HealthComponent
    kind: CheckKind
    level: Severity              # the event's log level: MAVLink's severities are the events' levels
    description: str = ""
    blocks_running: bool = False   # PX4's mode requirements: the blocked modes cannot run either (clearCanRunBits)


class Check(enum.Enum):
    """Every check the vehicle can fail, as PX4 names and words it."""

    BATTERY_UNHEALTHY = CheckDef("check_battery_unhealthy", "Battery unhealthy", HealthComponent.BATTERY,
                                 CheckKind.HEALTH, Severity.ERROR,
                                 "Make sure all batteries are connected and operational.")
    BATTERY_LOW = CheckDef("check_battery_low", "Low battery", HealthComponent.BATTERY,
                           CheckKind.ARMING_CHECK, Severity.CRITICAL,
                           "The battery state of charge is below the critical threshold (BAT_CRIT_THR).")
    GPS_FIX = CheckDef("check_estimator_gps_fix_too_low", "GPS fix too low", HealthComponent.GPS,
                       CheckKind.ARMING_CHECK, Severity.ERROR,
                       "No GPS: arming requires it while COM_ARM_WO_GPS is 0.")
    GLOBAL_POSITION = CheckDef("check_modes_global_pos", "No valid global position estimate", HealthComponent.SYSTEM,
                               CheckKind.ARMING_CHECK, Severity.ERROR,
                               "Position modes need a position estimate, which needs GPS.",
                               blocks_running=True)
    MISSION = CheckDef("check_mission_failure", "Mission cannot be completed", HealthComponent.SYSTEM,
                       CheckKind.ARMING_CHECK, Severity.ERROR,
                       "The uploaded mission is not feasible; the STATUSTEXT names the reason.")
    # PX4 words it so (navigator's geofence); the event name is ours, in PX4's check_gf_ family
    GEOFENCE_HOME = CheckDef("check_gf_home_outside", "Geofence invalid, doesn't contain Home position",
                             HealthComponent.SYSTEM, CheckKind.ARMING_CHECK, Severity.ERROR,
                             "Home must lie inside the geofence in use.")

    @property
    def spec(self) -> CheckDef:
        return self.value


ALL_MODES = frozenset(FlightMode)


@dataclass(frozen=True, slots=True)
class CheckFailure:
    """One failing check: which, the modes it keeps from arming, and the STATUSTEXT reason."""

    check: Check
    modes: frozenset[FlightMode]   # the modes it blocks (PX4's required_modes); all, for most
    reason: str                    # said after "Preflight Fail: " (may carry details the event has not)

    def __post_init__(self) -> None:
        if not self.modes:
            raise ValueError(f"{self.check.name}: a failure blocks at least one mode")


PRESENT = frozenset({HealthComponent.GPS, HealthComponent.MOTORS_ESCS, HealthComponent.BATTERY,
                     HealthComponent.SYSTEM})   # what this airframe has


def unhealthy_components(health: Health) -> frozenset[HealthComponent]:
    """The components in health error (PX4's health_report error flags): the injected failures."""
    bad = set()
    if not health.gps_ok:
        bad.add(HealthComponent.GPS)
    if not health.battery_ok:
        bad.add(HealthComponent.BATTERY)
    if not health.motors_ok:
        bad.add(HealthComponent.MOTORS_ESCS)
    return frozenset(bad)


def can_arm(failures: tuple[CheckFailure, ...], mode: FlightMode) -> bool:
    return not any(mode in f.modes for f in failures)


def can_run(failures: tuple[CheckFailure, ...], mode: FlightMode) -> bool:
    """Whether the mode may run (be switched to) while armed."""
    return not any(mode in f.modes for f in failures if f.check.spec.blocks_running)
