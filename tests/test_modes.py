"""Flight modes with PX4 semantics, driven through the vehicle's small interface
in simulated time (no sockets)."""

import math

import pytest

from vehicle.interface import (
    Arm, Disarm, FlightMode, Land, LandedState, Result, ReturnToLaunch, SetMode, Setpoint, SetpointCommand,
    SetpointFrame, Takeoff,
)
from vehicle.params import ParameterStore
from vehicle.sim import EVENT_LOG_LEN, Vehicle


def stream(v, sp, seconds, rate_hz=20.0):
    n = round(seconds * rate_hz)
    per = round(1.0 / rate_hz / v.dt_s)
    results = []
    for _ in range(n):
        results.append(v.submit(SetpointCommand(sp)))
        for _ in range(per):
            v.step()
    return results


def airborne(alt=4.0, params=None):
    v = Vehicle(params=params)
    assert v.submit(Arm()).accepted
    assert v.submit(Takeoff(altitude_m=alt)).accepted
    v.run_for(10.0)
    assert v.snapshot().altitude_m == pytest.approx(alt, abs=0.1)
    assert v.snapshot().mode is FlightMode.HOLD
    return v


def test_boots_disarmed_on_the_ground_facing_north_in_hold():
    v = Vehicle()
    v.run_for(1.0)
    s = v.snapshot()
    assert not s.armed and s.mode is FlightMode.HOLD and s.landed_state is LandedState.ON_GROUND
    assert s.yaw_rad == 0.0 and s.position_ned_m == (0.0, 0.0, 0.0)


def test_takeoff_uses_the_parameter_when_no_altitude_is_given():
    v = Vehicle(params=ParameterStore({"MIS_TAKEOFF_ALT": 3.5}))
    v.submit(Arm())
    assert v.submit(Takeoff()).accepted
    v.run_for(1.0)
    assert v.snapshot().landed_state is LandedState.TAKEOFF
    v.run_for(9.0)
    assert v.snapshot().altitude_m == pytest.approx(3.5, abs=0.1)
    assert v.snapshot().landed_state is LandedState.IN_AIR


def test_takeoff_below_the_minimum_is_raised_to_mis_takeoff_alt_as_px4_does():
    v = Vehicle()
    v.submit(Arm())
    assert v.submit(Takeoff(altitude_m=-485.0)).accepted      # e.g. an AMSL altitude below home
    assert any("Using minimum takeoff altitude: 2.50 m" in e.text for e in v.drain_events())
    v.run_for(8.0)
    assert v.snapshot().altitude_m == pytest.approx(2.5, abs=0.1)
    r = v.submit(Takeoff(altitude_m=float("nan")))
    assert r.result is Result.DENIED and "not finite" in r.reason
    assert v.submit(Takeoff(altitude_m=1e6)).result is Result.DENIED


def test_takeoff_while_disarmed_switches_mode_and_climbs_once_armed_as_px4_does():
    v = Vehicle()
    assert v.submit(Takeoff(altitude_m=3.0)).accepted
    v.run_for(2.0)
    s = v.snapshot()
    assert s.mode is FlightMode.TAKEOFF and not s.armed and s.altitude_m == 0.0
    assert v.submit(Arm()).accepted
    v.run_for(8.0)
    assert v.snapshot().altitude_m == pytest.approx(3.0, abs=0.1)


def test_offboard_refused_before_any_setpoint_and_accepted_after_a_short_stream():
    v = Vehicle()
    r = v.submit(SetMode(FlightMode.OFFBOARD))
    assert r.result is Result.TEMPORARILY_REJECTED
    stream(v, Setpoint(velocity_mps=(0.0, 0.0, 0.0)), 0.3)
    assert v.submit(SetMode(FlightMode.OFFBOARD)).accepted      # disarmed on the ground: PX4 allows it
    assert v.snapshot().mode is FlightMode.OFFBOARD


def test_offboard_refused_when_the_stream_is_slower_than_2hz():
    v = Vehicle()
    stream(v, Setpoint(velocity_mps=(0.0, 0.0, 0.0)), 3.0, rate_hz=1.5)
    v.run_for(0.1)
    assert v.submit(SetMode(FlightMode.OFFBOARD)).result is Result.TEMPORARILY_REJECTED


def test_offboard_loss_falls_back_to_hold_and_says_so():
    v = airborne()
    stream(v, Setpoint(velocity_mps=(1.0, 0.0, 0.0)), 0.5)
    assert v.submit(SetMode(FlightMode.OFFBOARD)).accepted
    stream(v, Setpoint(velocity_mps=(1.0, 0.0, 0.0)), 2.0)
    v.drain_events()
    t_last = v.time_s - 0.05
    v.run_for(0.9)
    assert v.snapshot().mode is FlightMode.OFFBOARD              # within COM_OF_LOSS_T = 1 s
    v.run_for(0.3)
    assert v.snapshot().mode is FlightMode.HOLD
    ev = [e for e in v.drain_events() if "Failsafe" in e.text]
    assert len(ev) == 1 and 1.0 <= ev[0].time_s - t_last <= 1.0 + 2 * v.control_dt_s
    v.run_for(3.0)
    assert math.hypot(*v.snapshot().velocity_ned_mps[:2]) < 0.3   # holding, not drifting off


def test_rejected_setpoints_keep_the_last_good_one():
    v = airborne()
    stream(v, Setpoint(velocity_mps=(1.0, 0.0, 0.0)), 0.5)
    assert v.submit(SetMode(FlightMode.OFFBOARD)).accepted
    bad = [
        Setpoint(velocity_mps=(math.nan, 0.0, 0.0)),
        Setpoint(velocity_mps=(math.inf, 0.0, 0.0)),
        Setpoint(velocity_mps=(50.0, 0.0, 0.0)),               # > MPC_XY_VEL_MAX
        Setpoint(velocity_mps=(0.0, 0.0, -9.0)),               # climb > MPC_Z_VEL_MAX_UP
        Setpoint(velocity_mps=(0.0, 0.0, 9.0)),                # descent > MPC_Z_VEL_MAX_DN
        Setpoint(yaw_rate_radps=100.0),                        # > MC_YAWRATE_MAX
        Setpoint(position_m=(5000.0, 0.0, -5.0)),              # > MQ_POS_MAX
        Setpoint(position_m=(0.0, 0.0, 3.0)),                  # below the ground
        Setpoint(),                                            # commands nothing
        Setpoint(frame=SetpointFrame.BODY_NED, velocity_mps=("fast", 0.0, 0.0)),   # not a number, body frame
        Setpoint(frame=SetpointFrame.BODY_NED, position_m=(math.nan, 0.0, -1.0)),
    ]
    for sp in bad:
        r = v.submit(SetpointCommand(sp))
        assert r.result is Result.DENIED and r.reason.startswith("setpoint rejected"), (sp, r)
    assert v.snapshot().counters.setpoints_rejected == len(bad)
    stream(v, Setpoint(velocity_mps=(1.0, 0.0, 0.0)), 3.0)
    assert v.snapshot().velocity_ned_mps[0] == pytest.approx(1.0, abs=0.05)
    assert v.snapshot().setpoint == Setpoint(velocity_mps=(1.0, 0.0, 0.0))


def test_position_setpoint_is_reached_and_heading_kept_when_yaw_is_ignored():
    v = airborne()
    sp = Setpoint(position_m=(3.0, -2.0, -6.0))
    stream(v, sp, 0.5)
    assert v.submit(SetMode(FlightMode.OFFBOARD)).accepted
    stream(v, sp, 12.0)
    s = v.snapshot()
    assert s.position_ned_m == pytest.approx((3.0, -2.0, -6.0), abs=0.1)
    assert abs(s.yaw_rad) < 1e-3


def test_body_frame_velocity_follows_the_heading():
    v = airborne()
    stream(v, Setpoint(velocity_mps=(0.0, 0.0, 0.0), yaw_rad=math.pi / 2), 0.5)
    assert v.submit(SetMode(FlightMode.OFFBOARD)).accepted
    stream(v, Setpoint(velocity_mps=(0.0, 0.0, 0.0), yaw_rad=math.pi / 2), 8.0)
    stream(v, Setpoint(frame=SetpointFrame.BODY_NED, velocity_mps=(1.5, 0.0, 0.0)), 5.0)
    vn, ve, _ = v.snapshot().velocity_ned_mps
    assert ve == pytest.approx(1.5, abs=0.1) and abs(vn) < 0.1


def test_yaw_rate_setpoint_turns_at_that_rate():
    v = airborne()
    stream(v, Setpoint(velocity_mps=(0.0, 0.0, 0.0), yaw_rate_radps=0.5), 0.5)
    assert v.submit(SetMode(FlightMode.OFFBOARD)).accepted
    stream(v, Setpoint(velocity_mps=(0.0, 0.0, 0.0), yaw_rate_radps=0.5), 3.0)
    assert v.snapshot().omega_frd_radps[2] == pytest.approx(0.5, abs=0.05)


def test_land_from_4m_ends_on_the_ground_and_disarmed_within_15s():
    v = airborne(4.0)
    assert v.submit(Land()).accepted
    v.run_for(1.0)
    assert v.snapshot().landed_state is LandedState.LANDING
    t0 = v.time_s
    while v.snapshot().armed and v.time_s - t0 < 15.0:
        v.run_for(0.1)
    s = v.snapshot()
    assert not s.armed and s.landed_state is LandedState.ON_GROUND and s.altitude_m == 0.0
    assert v.time_s - t0 < 14.0


def test_disarm_in_flight_is_denied_unless_forced():
    v = airborne()
    r = v.submit(Disarm())
    assert r.result is Result.TEMPORARILY_REJECTED and "not landed" in r.reason   # PX4 Commander's answer
    assert v.snapshot().armed
    assert v.submit(Disarm(force=True)).accepted
    v.run_for(3.0)
    s = v.snapshot()
    assert not s.armed and s.altitude_m == 0.0          # it fell, and the ground stopped it


def test_arming_denied_in_land_and_rtl():
    v = Vehicle()
    assert v.submit(SetMode(FlightMode.LAND)).accepted
    r = v.submit(Arm())
    assert r.result is Result.TEMPORARILY_REJECTED
    assert v.snapshot().counters.commands_rejected == 1
    assert v.submit(Arm(force=True)).accepted


def test_auto_disarm_when_armed_on_the_ground_without_takeoff():
    v = Vehicle()
    v.submit(Arm())
    v.run_for(9.0)
    assert v.snapshot().armed
    v.run_for(1.5)
    assert not v.snapshot().armed


def test_rtl_climbs_returns_and_lands_at_home():
    v = airborne(4.0, params=ParameterStore({"RTL_RETURN_ALT": 8.0}))
    stream(v, Setpoint(position_m=(10.0, 6.0, -4.0)), 0.5)
    assert v.submit(SetMode(FlightMode.OFFBOARD)).accepted
    stream(v, Setpoint(position_m=(10.0, 6.0, -4.0)), 10.0)
    assert v.submit(ReturnToLaunch()).accepted
    top = 0.0
    for _ in range(600):
        v.run_for(0.1)
        top = max(top, v.snapshot().altitude_m)
        if not v.snapshot().armed:
            break
    s = v.snapshot()
    assert top == pytest.approx(8.0, abs=0.3)
    assert not s.armed and math.hypot(*s.position_ned_m[:2]) < 0.5


def test_rtl_from_above_the_return_altitude_keeps_its_altitude():
    """PX4 returns at RTL_RETURN_ALT or higher: a vehicle above it does not descend first."""
    v = airborne(4.0, params=ParameterStore({"RTL_RETURN_ALT": 8.0}))
    sp = Setpoint(position_m=(15.0, 0.0, -14.0))
    stream(v, sp, 0.5)
    assert v.submit(SetMode(FlightMode.OFFBOARD)).accepted
    stream(v, sp, 14.0)
    assert v.snapshot().altitude_m == pytest.approx(14.0, abs=0.2)
    assert v.submit(ReturnToLaunch()).accepted
    lowest_on_the_way = 100.0
    for _ in range(400):
        v.run_for(0.1)
        s = v.snapshot()
        if math.hypot(*s.position_ned_m[:2]) > 0.5:
            lowest_on_the_way = min(lowest_on_the_way, s.altitude_m)
        if not s.armed:
            break
    assert lowest_on_the_way > 13.5
    assert not v.snapshot().armed


def test_motors_feel_the_battery_voltage():
    v = airborne(4.0)
    full = v.supply_voltage_v
    v._consumed_mah = 0.9 * v.airframe.capacity_mah    # a nearly empty pack (test hook into the model)
    v.run_for(0.1)
    assert v.supply_voltage_v < full
    assert max(v.plant.voltages) <= v.supply_voltage_v
    assert v.snapshot().battery.remaining == pytest.approx(0.1, abs=0.01)


def test_offboard_on_the_ground_takes_off_on_a_climb_setpoint():
    v = Vehicle()
    stream(v, Setpoint(velocity_mps=(0.0, 0.0, 0.0)), 0.5)
    assert v.submit(SetMode(FlightMode.OFFBOARD)).accepted
    assert v.submit(Arm()).accepted
    stream(v, Setpoint(velocity_mps=(0.0, 0.0, 0.0)), 1.0)
    assert v.snapshot().altitude_m == 0.0                    # idles on the ground
    stream(v, Setpoint(velocity_mps=(0.0, 0.0, -1.0)), 3.0)
    assert v.snapshot().altitude_m > 2.0


def test_events_have_a_cursor_per_reader_and_a_bounded_log():
    v = Vehicle()
    v.fail_motor(1)
    bridge, first = v.events_since(0)
    assert [e.text for e in bridge] == ["Motor 1 failed"] and first == 1
    v.fail_motor(2)
    mirror, cursor = v.events_since(0)                  # a second reader still sees both
    assert [e.text for e in mirror] == ["Motor 1 failed", "Motor 2 failed"] and cursor == 2
    assert [e.text for e in v.events_since(first)[0]] == ["Motor 2 failed"]
    assert v.events_since(cursor) == ([], 2)
    assert [e.text for e in v.drain_events()] == ["Motor 1 failed", "Motor 2 failed"]   # its own cursor
    assert v.drain_events() == []
    for _ in range(EVENT_LOG_LEN + 10):                  # a reader far behind gets the newest only
        v.fail_motor(3)
    late, cursor = v.events_since(2)
    assert len(late) == EVENT_LOG_LEN and cursor == EVENT_LOG_LEN + 12
    assert late[0].time_boot_ms == 0 and late[0].severity.name == "CRITICAL"
