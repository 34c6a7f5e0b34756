"""The health and arming checks report as PX4 sends it: events, and their metadata.

PX4's Commander (HealthAndArmingChecks, Report::report in Common.cpp) sends a
report as a run of events, which QGroundControl's arming panel and MAVSDK's
Events plugin (libevents' HealthAndArmingChecks) read:

1. ``commander_arming_check_summary`` (group arming_check, type summary):
   chunk 0, the health components with arming-check errors and warnings, and
   the navigation mode groups that can arm and that can run;
2. one event per failing check (PX4's event id of its name), its arguments
   the modes it affects and the index of its health component;
3. ``commander_health_summary`` (group health, type summary): chunk 0 and the
   components present, in error and in warning.

It is sent when the report changes, at most every :data:`MIN_REPORT_INTERVAL_S`
(PX4's Report min_reporting_interval; a change inside it goes out when the
interval ends), and at once on request (MAV_CMD_RUN_PREARM_CHECKS, which
MAVSDK sends when it has the metadata but no report). A vehicle whose checks do
not change sends nothing: cheap per vehicle of a swarm.

A navigation mode group is PX4's nav_state (``1 << nav_state`` in the
bitfields; group == mode, as PX4's getModeGroup). Event ids are PX4's:
``1 << 24 | fnv1a_32(name) & 0xFFFFFF`` (component 1, the autopilot; PX4's
Tools/px4events). :func:`events_metadata` is the COMP_METADATA_TYPE_EVENTS
JSON that gives the ids their meaning, generated from
:class:`vehicle.health_checks.Check` (the one list of our checks), PX4's two
enums (only the entries we use) and the modes' custom_mode numbers.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from gcs_bridge.mavlink.events import EventSender
from vehicle.health_checks import (
    PRESENT,
    Check,
    CheckFailure,
    CheckKind,
    HealthComponent,
    can_arm,
    can_run,
    unhealthy_components,
)
from vehicle.interface import FlightMode, Health, Severity

MIN_REPORT_INTERVAL_S = 2.0
PROTOCOL_LOG_LEVELS = 0x88          # events::Log::Protocol, internal and external
AUTOPILOT_EVENTS_COMPONENT = 1      # the events' component id of PX4's own events (namespace px4)
ARMING_SUMMARY = "commander_arming_check_summary"
HEALTH_SUMMARY = "commander_health_summary"
SUPPORTED_PROTOCOLS = ("health_and_arming_check",)

# PX4's nav_state of each mode (vehicle_status NAVIGATION_STATE_*), and its navigation_mode_group_t entry.
NAV_STATE = {
    FlightMode.ALTCTL: (1, "altctl", "Altitude mode"),
    FlightMode.POSCTL: (2, "posctl", "Position mode"),
    FlightMode.MISSION: (3, "mission", "Mission mode"),
    FlightMode.HOLD: (4, "loiter", "Loiter"),
    FlightMode.RTL: (5, "rtl", "RTL"),
    FlightMode.OFFBOARD: (14, "offboard", "Offboard"),
    FlightMode.TAKEOFF: (17, "takeoff", "Takeoff"),
    FlightMode.LAND: (18, "land", "Land"),
    FlightMode.ORBIT: (21, "orbit", "Orbit"),
}


def fnv1a_32(text: str) -> int:
    """PX4's hash_32_fnv1a (Tools/px4events/srcparser.py, events::util)."""
    h = 0x811C9DC5
    for ch in text.encode("utf-8"):
        h = ((h ^ ch) * 0x01000193) & 0xFFFFFFFF
    return h


def event_id(name: str) -> int:
    """PX4's events::ID(name) for the autopilot's events."""
    return (AUTOPILOT_EVENTS_COMPONENT << 24) | (fnv1a_32(name) & 0xFFFFFF)


def mode_bits(modes) -> int:
    bits = 0
    for mode in modes:
        bits |= 1 << NAV_STATE[mode][0]
    return bits


def component_bits(components) -> int:
    bits = 0
    for c in components:
        bits |= 1 << c.value
    return bits


def log_levels(level: Severity) -> int:
    """EVENT.log_levels: internal (high nibble) as the external (low), as PX4's LogLevels(external)."""
    return (int(level) << 4) | int(level)


@dataclass(frozen=True, slots=True)
class EncodedEvent:
    """An event before it has a sequence: what EventSender.emit takes."""

    id: int
    log_levels: int
    arguments: bytes


def encode_report(failures: tuple[CheckFailure, ...], health: Health) -> list[EncodedEvent]:
    """The report's events, in PX4's order (arming summary, checks, health summary)."""
    arm_error = arm_warning = health_error = health_warning = 0
    checks: list[EncodedEvent] = []
    for f in failures:
        spec = f.check.spec
        bit = 1 << spec.component.value
        if spec.level <= Severity.ERROR:
            if spec.kind is CheckKind.HEALTH:
                health_error |= bit
            else:
                arm_error |= bit
        elif spec.level <= Severity.WARNING:
            if spec.kind is CheckKind.HEALTH:
                health_warning |= bit
            else:
                arm_warning |= bit
        checks.append(EncodedEvent(event_id(spec.event_name), log_levels(spec.level),
                                   struct.pack("<IB", mode_bits(f.modes), spec.component.value)))
    health_error |= component_bits(unhealthy_components(health))
    can_arm_bits = mode_bits(m for m in NAV_STATE if can_arm(failures, m))
    can_run_bits = mode_bits(m for m in NAV_STATE if can_run(failures, m))
    summary = EncodedEvent(event_id(ARMING_SUMMARY), PROTOCOL_LOG_LEVELS,
                           struct.pack("<BIIII", 0, arm_error, arm_warning, can_arm_bits, can_run_bits))
    health_summary = EncodedEvent(event_id(HEALTH_SUMMARY), PROTOCOL_LOG_LEVELS,
                                  struct.pack("<BIII", 0, component_bits(PRESENT), health_error, health_warning))
    return [summary, *checks, health_summary]


class HealthReporter:
    """Sends a vehicle's report when it changes (rate limited as PX4) or on request. Sans-I/O."""

    def __init__(self, sender: EventSender, min_interval_s: float = MIN_REPORT_INTERVAL_S) -> None:
        self.sender = sender
        self.min_interval_s = min_interval_s
        self._reported: tuple | None = None
        self._last_report_s: float | None = None
        self._force = False
        self._pending = False              # a change waits out the interval
        self.reports = 0

    def request(self) -> None:
        """MAV_CMD_RUN_PREARM_CHECKS: report with the next snapshot, whatever changed."""
        self._force = True

    def deadline(self) -> float | None:
        """When a requested or held-back report is due (None: only a change makes one)."""
        if self._force:
            return 0.0
        if self._pending and self._last_report_s is not None:
            return self._last_report_s + self.min_interval_s
        return None

    def update(self, checks: tuple[CheckFailure, ...], health: Health, now_s: float) -> list:
        """The EVENT messages of a report, if one is due now; else nothing."""
        key = (checks, health.gps_ok, health.battery_ok, health.motors_ok)
        if not self._force:
            if key == self._reported:
                return []
            if self._last_report_s is not None and now_s - self._last_report_s < self.min_interval_s:
                self._pending = True           # reported when the interval ends
                return []
        self._force = self._pending = False
        self._reported = key
        self._last_report_s = now_s
        self.reports += 1
        return [self.sender.emit(e.id, e.log_levels, e.arguments, now_s)
                for e in encode_report(checks, health)]


# ---- metadata (COMP_METADATA_TYPE_EVENTS) -----------------------------------


def _nav_mode_group_enum() -> dict:
    entries = {str(1 << state): {"name": name, "description": text} for state, name, text in NAV_STATE.values()}
    return {"type": "uint32_t", "is_bitfield": True, "entries": entries,
            "description": "Navigation/flight mode group bits. All modes within a group share the same arming "
                           "checks. For now we directly map group == mode."}


def _health_component_enum() -> dict:
    entries = {str(1 << c.value): {"name": c.px4_name, "description": c.label} for c in HealthComponent}
    return {"type": "uint32_t", "is_bitfield": True, "entries": entries,
            "description": "Bitfield for subsystems & components"}


def _check_event(check: Check) -> dict:
    spec = check.spec
    event = {"name": spec.event_name, "message": spec.message,
             "arguments": [{"type": "navigation_mode_group_t", "name": "modes"},
                           {"type": "uint8_t", "name": "health_component_index"}]}
    if spec.description:
        event["description"] = spec.description
    return event


def events_metadata() -> dict:
    """The events metadata JSON (libevents' format, version 2) of our checks."""
    groups: dict[str, dict] = {CheckKind.ARMING_CHECK.value: {"events": {}}, CheckKind.HEALTH.value: {"events": {}}}
    sub_id = lambda name: str(event_id(name) & 0xFFFFFF)   # noqa: E731
    groups["arming_check"]["events"][sub_id(ARMING_SUMMARY)] = {
        "name": ARMING_SUMMARY, "message": "Arming check summary event", "type": "summary",
        "arguments": [{"type": "uint8_t", "name": "chunk_idx"},
                      {"type": "health_component_t", "name": "error"},
                      {"type": "health_component_t", "name": "warning"},
                      {"type": "navigation_mode_group_t", "name": "can_arm"},
                      {"type": "navigation_mode_group_t", "name": "can_run"}]}
    groups["health"]["events"][sub_id(HEALTH_SUMMARY)] = {
        "name": HEALTH_SUMMARY, "message": "Health report summary event", "type": "summary",
        "arguments": [{"type": "uint8_t", "name": "chunk_idx"},
                      {"type": "health_component_t", "name": "is_present"},
                      {"type": "health_component_t", "name": "error"},
                      {"type": "health_component_t", "name": "warning"}]}
    for check in Check:
        events = groups[check.spec.kind.value]["events"]
        key = sub_id(check.spec.event_name)
        if key in events:
            raise ValueError(f"event id of {check.spec.event_name} collides with {events[key]['name']}")
        events[key] = _check_event(check)
    mode_groups = {str(state): [mode.px4_custom_mode] for mode, (state, _, _) in NAV_STATE.items()}
    return {
        "version": 2,
        "components": {
            str(AUTOPILOT_EVENTS_COMPONENT): {
                "namespace": "px4",
                "enums": {"navigation_mode_group_t": _nav_mode_group_enum(),
                          "health_component_t": _health_component_enum()},
                "event_groups": groups,
                "supported_protocols": list(SUPPORTED_PROTOCOLS),
                "navigation_mode_groups": {"groups": mode_groups},
            },
        },
    }
