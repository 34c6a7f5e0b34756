"""Failsafes as PX4's, on the vehicle (no sockets): crash detection (a flip and a
hard ground impact), injected failures behind SYS_FAILURE_EN (motor, battery,
GPS with PX4's mode fallback), the GCS link-loss action after COM_FAIL_ACT_T,
pre-arm checks, and the same per vehicle of a swarm. The bridge's link check,
with a made-up wall clock, is here too; the real-UDP flights are in
test_failsafe_e2e."""

from __future__ import annotations

import math

import pytest

from gcs_bridge.mavlink.gcs_link import GcsLinkMonitor, is_gcs_heartbeat
from pymavlink.dialects.v20 import common as mavlink2
from vehicle.fleet import Fleet
from vehicle.interface import (
    Arm,
    Disarm,
    FailureType,
    FailureUnit,
    FlightMode,
    GcsLink,
    InjectFailure,
    Land,
    ManualControl,
    Result,
    SetMode,
    Takeoff,
)
from vehicle.params import ParameterStore
from vehicle.sim import Vehicle

MOTOR_OFF = InjectFailure(FailureUnit.SYSTEM_MOTOR, FailureType.OFF, 1)
GPS_OFF = InjectFailure(FailureUnit.SENSOR_GPS, FailureType.OFF)
GPS_OK = InjectFailure(FailureUnit.SENSOR_GPS, FailureType.OK)


def _vehicle(**params) -> Vehicle:
    return Vehicle(params=ParameterStore({"SYS_FAILURE_EN": 1, **params}))


def _airborne(altitude_m: float = 10.0, **params) -> Vehicle:
    v = _vehicle(**params)
    assert v.submit(Arm()).accepted and v.submit(Takeoff(altitude_m=altitude_m)).accepted
    v.run_for(altitude_m + 3.0)
    assert v.snapshot().mode is FlightMode.HOLD and abs(v.snapshot().altitude_m - altitude_m) < 0.2
    v.drain_events()
    return v


def _texts(v) -> list[str]:
    return [e.text for e in v.drain_events()]


def _run_until(v, cond, limit_s: float, step_s: float = 0.05) -> float:
    """Step until cond(snapshot); the simulated time it took (fails at limit_s)."""
    for i in range(round(limit_s / step_s)):
        if cond(v.snapshot()):
            return i * step_s
        v.run_for(step_s)
    pytest.fail(f"condition not met within {limit_s} s of simulated time")


# ---- crash detection --------------------------------------------------------


def test_a_motor_off_in_flight_is_a_flip_reported_and_the_vehicle_disarms():
    v = _airborne()
    assert v.submit(MOTOR_OFF).accepted
    _run_until(v, lambda s: not s.armed, 3.0)
    texts = _texts(v)
    assert "Motor 1 failed" in texts
    assert any(t.startswith("Critical failure detected: lockdown") for t in texts), texts
    snap = v.snapshot()
    assert abs(snap.roll_rad) > math.radians(60) or abs(snap.pitch_rad) > math.radians(60)
    assert snap.health.crashed and not snap.health.motors_ok
    _run_until(v, lambda s: s.altitude_m < 0.01, 5.0)                 # and it falls: an impact after
    assert any(t.startswith("Crash detected: ground impact") for t in _texts(v))


def test_a_fall_from_ten_metres_is_a_crash_and_a_normal_landing_is_not():
    v = _airborne()
    assert v.submit(Land()).accepted
    _run_until(v, lambda s: s.landed_state == 1, 30.0)
    assert not any("Crash" in t for t in _texts(v)) and not v.snapshot().health.crashed
    v = _airborne()
    assert v.submit(Disarm(force=True)).accepted                      # motors off at 10 m
    _run_until(v, lambda s: s.altitude_m < 0.01, 5.0)
    v.run_for(0.1)
    crash = [t for t in _texts(v) if t.startswith("Crash detected: ground impact at")]
    assert len(crash) == 1
    speed = float(crash[0].split(" at ")[1].split()[0])
    assert 8.0 < speed < 14.0                   # sqrt(2 g 10 m) = 14.0 without drag; terminal ~10.8 m/s
    assert v.snapshot().health.crashed


def test_the_impact_threshold_is_mq_impact_spd():
    v = _airborne(altitude_m=3.0, MQ_IMPACT_SPD=10.0)
    v.submit(Disarm(force=True))                                      # ~7 m/s at the ground: below 10
    _run_until(v, lambda s: s.altitude_m < 0.01, 3.0)
    v.run_for(0.1)
    assert not any("Crash" in t for t in _texts(v))


# ---- failure injection ------------------------------------------------------


def test_sys_failure_en_0_denies_every_injection():
    v = Vehicle()
    for cmd in (MOTOR_OFF, GPS_OFF, InjectFailure(FailureUnit.SYSTEM_BATTERY, FailureType.OFF)):
        r = v.submit(cmd)
        assert r.result == Result.DENIED and "SYS_FAILURE_EN" in r.reason
    assert v.motor_health == [1.0] * 4 and v.snapshot().health.gps_ok


def test_unsupported_failures_and_bad_motor_numbers_are_refused():
    v = _vehicle()
    assert v.submit(InjectFailure(FailureUnit.SENSOR_GPS, FailureType.GARBAGE)).result == Result.UNSUPPORTED
    assert v.submit(InjectFailure(FailureUnit.SYSTEM_MOTOR, FailureType.OFF, 5)).result == Result.DENIED
    assert v.motor_health == [1.0] * 4


def test_motor_off_and_ok_are_the_plants_motor_health_input():
    v = _vehicle()
    assert v.submit(InjectFailure(FailureUnit.SYSTEM_MOTOR, FailureType.OFF, 0)).accepted   # 0: all
    assert v.motor_health == [0.0] * 4 and not v.snapshot().health.motors_ok
    assert v.submit(InjectFailure(FailureUnit.SYSTEM_MOTOR, FailureType.OK, 3)).accepted
    assert v.motor_health == [0.0, 0.0, 1.0, 0.0]


def test_a_wrong_battery_reading_takes_the_critical_battery_failsafe():
    v = _airborne(COM_LOW_BAT_ACT=2)
    assert v.submit(InjectFailure(FailureUnit.SYSTEM_BATTERY, FailureType.WRONG)).accepted
    v.run_for(0.1)
    snap = v.snapshot()
    assert snap.mode is FlightMode.LAND and snap.battery.remaining < 0.07
    assert snap.health.failsafe
    assert any(t.startswith("Critical battery level!") for t in _texts(v))


# ---- GPS lost: PX4's fallback -----------------------------------------------


def test_gps_lost_in_hold_descends_without_position_and_gps_back_returns_to_hold():
    v = _airborne()
    assert v.submit(GPS_OFF).accepted
    v.run_for(0.1)
    snap = v.snapshot()
    assert snap.mode is FlightMode.LAND and not snap.health.gps_ok and snap.health.failsafe
    assert "Failsafe activated: Autopilot disengaged, switching to Descend" in _texts(v)
    g = v.modes.guidance
    assert g.roll_rad == 0.0 and g.pitch_rad == 0.0 and math.isnan(g.pos_n_m)     # level, no position
    r = v.submit(SetMode(FlightMode.HOLD))
    assert r.result == Result.TEMPORARILY_REJECTED and "GPS lost" in r.reason
    assert v.submit(Takeoff()).result == Result.TEMPORARILY_REJECTED
    v.run_for(2.0)
    assert v.snapshot().velocity_ned_mps[2] > 0.3                                    # descending
    assert v.submit(GPS_OK).accepted
    v.run_for(0.1)
    assert v.snapshot().mode is FlightMode.HOLD and "Position regained: back to HOLD" in _texts(v)


def test_gps_lost_in_posctl_falls_back_to_altctl():
    v = _airborne()
    sticks = ManualControl(0.0, 0.0, 0.5, 0.0)
    v.submit(sticks)
    assert v.submit(SetMode(FlightMode.POSCTL)).accepted
    v.run_for(0.2)
    v.submit(sticks)
    v.submit(GPS_OFF)
    v.run_for(0.01)
    assert v.snapshot().mode is FlightMode.ALTCTL
    assert "Failsafe activated: Autopilot disengaged, switching to ALTCTL" in _texts(v)


def test_without_gps_a_failsafe_return_is_a_descend_at_once():
    v = _airborne(NAV_DLL_ACT=2)
    v.submit(ManualControl(0.0, 0.0, 0.5, 0.0))
    assert v.submit(SetMode(FlightMode.ALTCTL)).accepted
    v.submit(GPS_OFF)
    v.run_for(0.1)
    assert v.snapshot().mode is FlightMode.ALTCTL                    # ALTCTL needs no position
    v.submit(GcsLink(connected=False))
    v.run_for(0.01)
    assert v.snapshot().mode is FlightMode.LAND and v.modes._descend    # no RTL, no Hold delay
    assert "Failsafe activated: switching to Descend" in _texts(v)


# ---- GCS link loss: NAV_DLL_ACT after COM_FAIL_ACT_T ------------------------


def test_gcs_lost_with_return_holds_for_com_fail_act_t_then_returns():
    v = _airborne(NAV_DLL_ACT=2)
    v.run_for(1.0)
    lost_at = v.time_s
    v.submit(GcsLink(connected=False))
    v.run_for(0.05)
    texts = _texts(v)
    assert "Connection to ground station lost" in texts
    assert "Failsafe activated: entering Hold for 5 seconds" in texts
    assert v.snapshot().mode is FlightMode.HOLD and v.snapshot().health.failsafe
    waited = _run_until(v, lambda s: s.mode is FlightMode.RTL, 10.0, step_s=0.004)
    assert abs((v.time_s - lost_at) - 5.0) < 0.02, waited
    assert "Failsafe activated: switching to RTL" in _texts(v)
    v.submit(GcsLink(connected=True))
    assert "Data link regained" in _texts(v) and v.snapshot().mode is FlightMode.RTL   # PX4: the RTL goes on


def test_an_operator_mode_change_in_the_delay_takes_over():
    v = _airborne(NAV_DLL_ACT=3)
    v.submit(GcsLink(connected=False))
    v.run_for(1.0)
    assert v.submit(SetMode(FlightMode.HOLD)).accepted
    v.run_for(6.0)
    assert v.snapshot().mode is FlightMode.HOLD and not v.snapshot().health.failsafe


@pytest.mark.parametrize("action, mode", [(0, FlightMode.HOLD), (1, FlightMode.HOLD), (3, FlightMode.LAND)])
def test_nav_dll_act_values(action, mode):
    v = _airborne(NAV_DLL_ACT=action, COM_FAIL_ACT_T=0.0)
    v.submit(GcsLink(connected=False))
    v.run_for(0.1)
    assert v.snapshot().mode is mode and v.snapshot().armed


def test_nav_dll_act_disarm_is_lockdown_and_link_loss_is_ignored_on_the_ground():
    v = _airborne(NAV_DLL_ACT=6)
    v.submit(GcsLink(connected=False))
    v.run_for(0.01)
    assert not v.snapshot().armed and any("lockdown" in t for t in _texts(v))
    v = _vehicle(NAV_DLL_ACT=2)
    v.submit(Arm())
    v.submit(GcsLink(connected=False))
    v.run_for(0.1)
    assert v.snapshot().mode is FlightMode.HOLD and v.snapshot().armed


class _Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _gcs_heartbeat():
    return mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)


def test_the_link_check_counts_wall_time_when_faster_than_real_time():
    """--speed 20 with a 1 Hz GCS heartbeat: 20 s of simulated time between beats
    (twice COM_DL_LOSS_T) is no loss; ten wall seconds of silence is."""
    v = _vehicle()
    wall = _Clock()
    mon = GcsLinkMonitor(v, wall_clock=wall)
    assert mon.deadline() is None                              # not armed before a GCS is seen
    sim = 0.0
    for _ in range(30):                                        # 30 beats, 1 s wall = 20 s simulated apart
        mon.handle(_gcs_heartbeat(), sim, "peer")
        for _ in range(20):
            sim += 1.0
            wall.t += 0.05
            if mon.deadline() <= sim:
                mon.on_timer(sim)
    assert not mon.lost and mon.counters.losses == 0
    for _ in range(400):                                       # silence: 20 s wall, 400 s simulated
        sim += 1.0
        wall.t += 0.05
        if mon.deadline() is not None and mon.deadline() <= sim:
            mon.on_timer(sim)
        if mon.lost:
            break
    assert mon.lost and 10.0 < wall.t - (1000.0 + 30 * 1.0 - 1.0) < 10.2
    assert v.modes.gcs_lost
    mon.handle(_gcs_heartbeat(), sim, "peer")
    assert not mon.lost and not v.modes.gcs_lost and mon.counters.regains == 1


def test_a_stalled_loop_does_not_lose_a_live_link_and_only_gcs_heartbeats_count():
    v = _vehicle()
    wall = _Clock()
    mon = GcsLinkMonitor(v, wall_clock=wall)
    mon.handle(_gcs_heartbeat(), 0.0, "peer")
    wall.t += 30.0                                             # the loop stood still for 30 s wall
    mon.on_timer(1.0)
    assert not mon.lost
    vehicle_hb = mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, 0, 0, 0, 3)
    assert not is_gcs_heartbeat(vehicle_hb) and is_gcs_heartbeat(_gcs_heartbeat())


# ---- pre-arm checks ---------------------------------------------------------


def test_arming_with_a_critical_battery_is_denied_with_the_reason():
    v = _vehicle()
    v._consumed_mah = 0.94 * v.airframe.capacity_mah
    v.run_for(0.1)
    assert not v.snapshot().health.prearm_ok
    r = v.submit(Arm())
    assert r.result == Result.DENIED and r.reason == "Arming denied: low battery"
    assert "Preflight Fail: low battery" in _texts(v)
    assert v.submit(Arm(force=True)).accepted                   # forced: PX4 skips the checks


def test_arming_with_the_battery_disconnected_or_gps_lost_in_hold_is_denied():
    v = _vehicle()
    v.submit(InjectFailure(FailureUnit.SYSTEM_BATTERY, FailureType.OFF))
    v.submit(GPS_OFF)
    r = v.submit(Arm())
    assert r.result == Result.DENIED and not v.snapshot().armed
    texts = _texts(v)
    assert "Preflight Fail: Battery unhealthy" in texts
    assert "Preflight Fail: GPS lost: HOLD needs a position estimate" in texts
    v.submit(InjectFailure(FailureUnit.SYSTEM_BATTERY, FailureType.OK))
    v.submit(GPS_OK)
    v.run_for(0.01)
    assert v.snapshot().health.prearm_ok and v.submit(Arm()).accepted


# ---- per vehicle in a swarm -------------------------------------------------


def test_swarm_vehicles_take_their_own_failures_and_crashes():
    fleet = Fleet(3, params=[ParameterStore({"SYS_FAILURE_EN": 1, "NAV_DLL_ACT": 2}) for _ in range(3)])
    for k in range(3):
        fleet.vehicle(k).submit(Arm())
        fleet.vehicle(k).submit(Takeoff(altitude_m=10.0))
    fleet.run_for(13.0)
    assert fleet.vehicle(1).submit(MOTOR_OFF).accepted
    assert fleet.vehicle(2).submit(GPS_OFF).accepted
    fleet.vehicle(0).submit(GcsLink(connected=False))
    decisions = fleet.decisions
    fleet.run_for(2.0)
    s0, s1, s2 = (fleet.vehicle(k).snapshot() for k in range(3))
    assert not s1.armed and s1.health.crashed and not s1.health.motors_ok
    assert s2.mode is FlightMode.LAND and not s2.health.gps_ok and s2.armed
    assert s0.mode is FlightMode.HOLD and s0.health.failsafe and s0.armed and abs(s0.altitude_m - 10.0) < 0.3
    assert any(e.text.startswith("Critical failure detected") for e in fleet.vehicle(1).drain_events())
    assert fleet.decisions - decisions < 200                  # rare decisions, not per step (3 x 500 steps)
    fleet.run_for(3.5)
    assert fleet.vehicle(0).snapshot().mode is FlightMode.RTL


def test_without_gps_the_battery_failsafe_return_is_a_descend_too():
    v = _airborne(COM_LOW_BAT_ACT=3)
    v.submit(ManualControl(0.0, 0.0, 0.5, 0.0))
    v.submit(SetMode(FlightMode.ALTCTL))
    v.submit(GPS_OFF)
    v._consumed_mah = 0.94 * v.airframe.capacity_mah             # critical: COM_LOW_BAT_ACT 3 returns ...
    v.run_for(0.1)
    assert v.snapshot().mode is FlightMode.LAND and v.modes._descend   # ... and without GPS descends


def test_inject_failure_commands_with_bad_parameters_are_answered_never_raised():
    from gcs_bridge.mavlink.commands import CommandService
    from gcs_bridge.mavlink.outbox import StatusTextEncoder
    from gcs_bridge.mavlink.telemetry import TelemetryContext

    v = _vehicle()
    service = CommandService(v, TelemetryContext(sysid=1), StatusTextEncoder())
    results = []
    for p1, p2, p3 in [(math.nan, 1, 0), (101, 99, 1), (77, 1, 0), (101, 1, -1), (101, 1, math.inf), (4, 1, 0)]:
        msg = mavlink2.MAVLink_command_long_message(1, 1, mavlink2.MAV_CMD_INJECT_FAILURE, 0, p1, p2, p3, 0, 0, 0, 0)
        msg._header = mavlink2.MAVLink_header(msg.id, srcSystem=255, srcComponent=190)
        out = service.handle(msg, 0.0, "peer", None)
        acks = [o.message for o in out if o.message.get_type() == "COMMAND_ACK"]
        assert len(acks) == 1
        results.append(acks[0].result)
        assert len(out) == 1 or any(o.message.get_type() == "STATUSTEXT" for o in out)
    assert results == [Result.UNSUPPORTED, Result.UNSUPPORTED, Result.UNSUPPORTED, Result.DENIED, Result.DENIED,
                       Result.ACCEPTED]
    assert service.counters.unsupported == 3 and service.counters.rejected == 2


def test_with_signing_on_an_unsigned_gcs_heartbeat_is_no_ground_station():
    from gcs_bridge.mavlink.signing import Signing

    v = _vehicle()
    signing = Signing(bytes(range(32)), wall_clock=lambda: 1.7e9)
    mon = GcsLinkMonitor(v, wall_clock=_Clock(), vouches_for=signing.vouches_for)
    unsigned = _gcs_heartbeat()
    unsigned._signed = False
    mon.handle(unsigned, 0.0, "peer")
    assert not mon.gcs_seen and mon.deadline() is None              # not armed by an unsigned heartbeat
    signed = _gcs_heartbeat()
    signed._signed = True                                           # what the parser sets for a verified one
    mon.handle(signed, 0.0, "peer")
    assert mon.gcs_seen and mon.counters.gcs_heartbeats == 1


def test_arming_with_home_moved_outside_the_fence_is_denied():
    from vehicle.geofence import FenceCircle, Geofence
    from vehicle.interface import SetHome, UseGeofence

    v = _vehicle()
    assert v.submit(UseGeofence(Geofence(circles=(FenceCircle(True, 0.0, 0.0, 50.0),)))).accepted
    assert v.submit(SetHome((200.0, 0.0, 0.0))).accepted          # home now outside the inclusion circle
    r = v.submit(Arm())
    assert r.result == Result.DENIED and "doesn't contain Home position" in r.reason
    assert "Preflight Fail: Geofence invalid, doesn't contain Home position" in _texts(v)
