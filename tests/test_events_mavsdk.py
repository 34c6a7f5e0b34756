"""PX4's health and arming checks report, read by the real MAVSDK 4.1 Events plugin.

MAVSDK downloads the events metadata (COMPONENT_METADATA -> general metadata
-> all_events.json.xz over MAVLink FTP), asks for the report with
MAV_CMD_RUN_PREARM_CHECKS, and its libevents reads the summary and check
events. With GPS failed (MAVSDK's Failure plugin: MAV_CMD_INJECT_FAILURE
behind SYS_FAILURE_EN) its report says the vehicle cannot arm in its mode and
names the problem and the GPS component; arming is denied; with GPS back it can
arm again and does. Every wait is bounded in wall time (MAVSDK keeps wall time;
the vehicle runs at SPEED).

Instances 20 and 21 (API link: MAVSDK listens on 14540+N, the vehicle sends from 14580+N).
"""

from __future__ import annotations

import asyncio

import pytest

mavsdk = pytest.importorskip("mavsdk")

from mavsdk.asyncio import Configuration, Mavsdk  # noqa: E402
from mavsdk import ComponentType  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.events import EventsAsync  # noqa: E402
from mavsdk.asyncio.plugins.failure import FailureAsync, FailureType, FailureUnit  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync  # noqa: E402

from test_mavsdk import discover, first  # noqa: E402

INSTANCE = 20
SPEED = 3.0


def _names(report) -> list[str]:
    return [p.message for p in report.current_mode_intention.problems]


def _component(report, name: str):
    return next(c for c in report.health_components if c.name == name)


def test_mavsdk_events_report_shows_gps_failure_blocks_arming_then_clears(mavquad_vehicle):
    v = mavquad_vehicle(INSTANCE, speed=SPEED, extra=["--param", "SYS_FAILURE_EN=1"])

    async def scenario():
        cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(cfg) as m:
            system = await discover(m, v.api_destination)
            events, action = EventsAsync(system), ActionAsync(system)
            failure, telemetry = FailureAsync(system), TelemetryAsync(system)
            healthy = await first(events.subscribe_health_and_arming_checks(),
                                  lambda r: r.current_mode_intention.can_arm_or_run, 30.0, "an armable report")
            assert healthy.current_mode_intention.problems == []
            assert _component(healthy, "gps").is_present and not _component(healthy, "gps").has_error
            assert healthy.current_mode_intention.mode_name           # the mode group of HEARTBEAT's custom_mode

            await failure.inject(FailureUnit.SENSOR_GPS, FailureType.OFF, 0)
            failed = await first(events.subscribe_health_and_arming_checks(),
                                 lambda r: not r.current_mode_intention.can_arm_or_run, 15.0,
                                 "a report that cannot arm")
            # HOLD needs a position estimate (COM_ARM_WO_GPS is PX4's 1: the GNSS check itself is optional)
            assert _names(failed) == ["No valid global position estimate"], _names(failed)
            (problem,) = failed.current_mode_intention.problems
            assert problem.health_component == "system" and problem.log_level.name == "ERROR"
            assert _component(failed, "gps").has_error and _component(failed, "gps").is_present
            with pytest.raises(Exception) as denied:
                await action.arm()
            assert "DENIED" in str(denied.value).upper() or "denied" in str(denied.value), denied.value

            await failure.inject(FailureUnit.SENSOR_GPS, FailureType.OK, 0)
            cleared = await first(events.subscribe_health_and_arming_checks(),
                                  lambda r: r.current_mode_intention.can_arm_or_run, 15.0, "an armable report again")
            assert cleared.current_mode_intention.problems == []
            assert not _component(cleared, "gps").has_error
            await action.arm()
            await first(telemetry.subscribe_armed(), bool, 10.0, "armed")
            await action.disarm()

    asyncio.run(asyncio.wait_for(scenario(), 120.0))


def test_mavsdk_events_report_names_a_low_battery_and_the_battery_component(mavquad_vehicle):
    v = mavquad_vehicle(INSTANCE + 1, speed=SPEED, extra=["--param", "SYS_FAILURE_EN=1"])

    async def scenario():
        cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(cfg) as m:
            system = await discover(m, v.api_destination)
            events, action, failure = EventsAsync(system), ActionAsync(system), FailureAsync(system)
            await first(events.subscribe_health_and_arming_checks(),
                        lambda r: r.current_mode_intention.can_arm_or_run, 30.0, "an armable report")
            await failure.inject(FailureUnit.SYSTEM_BATTERY, FailureType.WRONG, 0)   # reads below BAT_CRIT_THR
            low = await first(events.subscribe_health_and_arming_checks(),
                              lambda r: not r.current_mode_intention.can_arm_or_run, 15.0, "a low battery report")
            (problem,) = low.current_mode_intention.problems
            assert problem.message == "Low battery" and problem.health_component == "battery"
            assert problem.log_level.name == "CRITICAL"
            assert _component(low, "battery").has_error and not _component(low, "gps").has_error
            with pytest.raises(Exception):
                await action.arm()
            # (no recovery to test here: the vehicle's battery levels only rise, a sagging pack recovers a little)

    asyncio.run(asyncio.wait_for(scenario(), 120.0))
