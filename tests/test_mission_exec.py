"""The mission executor (vehicle.mission_exec) and its feasibility checks, without sockets.

Missions are written in local metres and placed on the globe with the home
frame the MAVLink bridge gives the vehicle, so positions project exactly as the
telemetry projects them. Flights run on simulated time (a solo Vehicle, and a
Fleet for the swarm), bounded in steps.
"""

from __future__ import annotations

import math

import pytest

from gcs_bridge.mavlink.home_frame import HomeFrame
from gcs_bridge.mavlink.telemetry import TelemetryContext, lat_lon_from_ned
from vehicle.fleet import Fleet
from vehicle.interface import FlightMode, MissionState, Result, SetMode, StartMission
from vehicle.mission_exec import MissionPhase, mission_feasible
from vehicle.params import ParameterStore
from vehicle.plan import AltitudeReference, GeoPoint, Plan, PlanItem, PlanKind
from vehicle.sim import Vehicle

CTX = TelemetryContext()
FRAME = HomeFrame(CTX)
TAKEOFF, WAYPOINT, LOITER_UNLIM, LOITER_TIME, RTL, LAND = 22, 16, 17, 19, 20, 21
DELAY, CONDITION_YAW, DO_JUMP, DO_CHANGE_SPEED, CAM_TRIGG_DIST, LOITER_TO_ALT = 93, 115, 177, 178, 206, 31
NAN4 = (0.0, 0.0, 0.0, math.nan)


def at(cmd: int, n: float, e: float, alt: float, params=NAN4, ref=AltitudeReference.ABOVE_HOME) -> PlanItem:
    lat, lon = lat_lon_from_ned(CTX, n, e)
    return PlanItem(cmd, params, GeoPoint(lat, lon, alt, ref))


def do(cmd: int, *params: float) -> PlanItem:
    return PlanItem(cmd, tuple(params) + (0.0,) * (4 - len(params)))


def mission(*items: PlanItem) -> Plan:
    return Plan(PlanKind.MISSION, tuple(items))


def pv(**overrides):
    return ParameterStore(overrides).values()


def flying_vehicle(*items: PlanItem, **params) -> Vehicle:
    v = Vehicle(params=ParameterStore(params))
    v.modes.mission.set_local_frame(FRAME)
    v.plans.replace(mission(*items))
    return v


def run_until(v, done, limit_s: float, dt_s: float = 0.1):
    """Step until done(snapshot) (bounded); returns every snapshot seen."""
    seen = []
    for _ in range(int(limit_s / dt_s)):
        v.run_for(dt_s)
        s = v.snapshot()
        seen.append(s)
        if done(s):
            return seen
    raise AssertionError(f"not done after {limit_s} s: {seen[-1].mission}, {[e.text for e in v.drain_events()]}")


# ---- feasibility: PX4's reasons ------------------------------------------------------


@pytest.mark.parametrize("items, landed, params, reason", [
    ((), True, {}, "Mission rejected: no mission"),
    ((at(TAKEOFF, 0, 0, 5), at(LOITER_TO_ALT, 10, 0, 5)), True, {}, "Mission rejected: item 2: unsupported cmd: 31"),
    ((at(LAND, 5, 0, 0), at(WAYPOINT, 10, 0, 5)), True, {}, "Mission rejected: starts with landing"),
    ((at(TAKEOFF, 0, 0, 2.5), at(WAYPOINT, 10, 0, 5)), True, {}, "Mission rejected: Takeoff altitude too low! Minimum: 3.0 m"),
    ((at(WAYPOINT, 10, 0, 5), at(TAKEOFF, 0, 0, 5)), True, {}, "Mission rejected: takeoff not first waypoint item"),
    ((at(WAYPOINT, 1200, 0, 5),), True, {}, "First waypoint too far away: 1200m, 900 max"),
    ((at(TAKEOFF, 0, 0, 5), at(WAYPOINT, 10, 0, 5)), True, {"MIS_TKO_LAND_REQ": 3},
     "Mission rejected: Takeoff or Landing item missing."),
    ((at(TAKEOFF, 0, 0, 5), do(DO_JUMP, 7, 1)), True, {}, "Mission rejected: item 2: DO_JUMP to item 7 is not possible"),
    ((at(TAKEOFF, 0, 0, 5), do(DO_JUMP, 1, 1)), True, {}, "Mission rejected: item 2: DO_JUMP to item 1 is not possible"),
    ((at(TAKEOFF, 0, 0, 5), at(WAYPOINT, 10, 0, 600)), True, {}, "Mission rejected: item 2 at 600 m above home > MQ_ALT_MAX"),
])
def test_infeasible_missions_say_why(items, landed, params, reason):
    assert mission_feasible(mission(*items), landed=landed, pv=pv(**params), frame=FRAME) == reason


def test_feasible_missions_and_a_landing_in_the_air():
    ok = mission(at(TAKEOFF, 0, 0, 5), at(WAYPOINT, 20, 0, 5), do(CAM_TRIGG_DIST, 25, 0, 1), do(DO_JUMP, 1, 2),
                 at(LAND, 20, 5, 0))
    assert mission_feasible(ok, landed=True, pv=pv(), frame=FRAME) is None
    assert mission_feasible(ok, landed=True, pv=pv(MIS_TKO_LAND_REQ=3), frame=FRAME) is None
    land_first = mission(at(LAND, 5, 0, 0))
    assert mission_feasible(land_first, landed=False, pv=pv(), frame=FRAME) is None   # PX4: only landed
    # AMSL altitudes count from home's altitude
    amsl = mission(at(TAKEOFF, 0, 0, CTX.home_alt_m + 2.5, ref=AltitudeReference.AMSL))
    assert "Takeoff altitude too low" in mission_feasible(amsl, landed=True, pv=pv(), frame=FRAME)
    assert mission_feasible(ok, landed=True, pv=pv(), frame=None) == "Mission rejected: no home position"


def test_start_is_refused_with_the_reason_and_nothing_arms():
    v = flying_vehicle(at(WAYPOINT, 1200, 0, 5))
    r = v.submit(StartMission())
    assert r.result is Result.DENIED and r.reason == "First waypoint too far away: 1200m, 900 max"
    assert v.submit(SetMode(FlightMode.MISSION)).result is Result.DENIED
    v.run_for(0.1)
    assert not v.snapshot().armed and v.snapshot().mode is FlightMode.HOLD
    ok = flying_vehicle(at(TAKEOFF, 0, 0, 5), at(WAYPOINT, 10, 0, 5))
    assert ok.submit(StartMission(first_seq=5)).result is Result.DENIED


def test_an_upload_is_checked_at_once_and_said():
    v = flying_vehicle(at(TAKEOFF, 0, 0, 5))
    v.run_for(0.1)
    v.drain_events()
    v.plans.replace(mission(at(TAKEOFF, 0, 0, 5), at(LOITER_TO_ALT, 10, 0, 5)))
    v.run_for(0.01)
    assert "Mission rejected: item 2: unsupported cmd: 31" in [e.text for e in v.drain_events()]
    assert v.snapshot().mission.state is MissionState.NOT_STARTED and v.snapshot().mission.total == 2


# ---- flying ------------------------------------------------------------------------


def test_do_jump_repeats_as_px4_counts_and_the_mission_ends_loitering_at_the_last_item():
    v = flying_vehicle(at(TAKEOFF, 0, 0, 5), at(WAYPOINT, 8, 0, 5), at(WAYPOINT, 8, 8, 5), do(DO_JUMP, 1, 2),
                       at(WAYPOINT, 0, 8, 6))
    assert v.submit(StartMission()).accepted
    run_until(v, lambda s: s.mission.state is MissionState.COMPLETE, 200.0)
    s = v.snapshot()
    assert s.mission.reached == (0, 1, 2, 3, 1, 2, 3, 1, 2, 3, 4)      # two jumps taken, then on
    assert s.mission.reached_count == 11
    v.run_for(5.0)
    s = v.snapshot()
    assert s.mode is FlightMode.MISSION and s.armed and v.modes.mission.phase is MissionPhase.DONE
    n, e, d = s.position_ned_m
    assert math.hypot(n - 0.0, e - 8.0) < 0.5 and abs(d + 6.0) < 0.3     # loitering at the last item
    assert "Mission finished, loitering" in [e.text for e in v.drain_events()]


def test_a_mission_without_takeoff_takes_off_first_and_an_rtl_item_returns_home():
    v = flying_vehicle(at(WAYPOINT, 10, 0, 4), do(RTL), RTL_RETURN_ALT=6.0)
    assert v.submit(StartMission()).accepted
    seen = run_until(v, lambda s: s.mode is FlightMode.RTL, 100.0)
    climb = [s for s in seen if s.mission.reached_count == 0]
    assert min(-s.position_ned_m[2] for s in climb) >= -0.05
    assert max(abs(s.position_ned_m[0]) for s in climb if -s.position_ned_m[2] < 2.0) < 0.3   # straight up first
    assert v.snapshot().mission.reached == (0, 1)
    run_until(v, lambda s: not s.armed, 200.0)
    n, e, _ = v.snapshot().position_ned_m
    assert math.hypot(n, e) < 0.5


def test_hold_pauses_at_the_current_item_and_mission_resumes_it():
    v = flying_vehicle(at(TAKEOFF, 0, 0, 5), at(WAYPOINT, 30, 0, 5), at(LAND, 30, 10, 0))
    assert v.submit(StartMission()).accepted
    run_until(v, lambda s: s.mission.current_seq == 1 and s.position_ned_m[0] > 5.0, 60.0)
    assert v.submit(SetMode(FlightMode.HOLD)).accepted
    v.run_for(8.0)                                                          # braked and settled
    s = v.snapshot()
    assert s.mission.state is MissionState.PAUSED and s.mission.current_seq == 1 and not s.mission.in_mission_mode
    where = s.position_ned_m
    v.run_for(3.0)
    assert math.dist(v.snapshot().position_ned_m, where) < 0.3             # held
    assert v.submit(SetMode(FlightMode.MISSION)).accepted
    run_until(v, lambda s: s.mission.reached[-1:] == (1,), 60.0)
    assert v.snapshot().mission.state is MissionState.ACTIVE
    run_until(v, lambda s: s.mission.state is MissionState.COMPLETE, 120.0)
    n, e, d = v.snapshot().position_ned_m
    assert math.hypot(n - 30.0, e - 10.0) < 0.5 and d > -0.05


def test_waypoint_radius_hold_time_speed_and_yaw():
    v = flying_vehicle(at(TAKEOFF, 0, 0, 5), do(DO_CHANGE_SPEED, 1, 2.0, -1), at(WAYPOINT, 20, 0, 5, (3.0, 0.5, 0, 90.0)),
                       do(CONDITION_YAW, 180.0, 30.0, 0, 0), at(LOITER_TIME, 20, 5, 5, (2.0, 0, 0, math.nan)),
                       do(DELAY, 1.0))
    assert v.submit(StartMission()).accepted
    seen = run_until(v, lambda s: s.mission.state is MissionState.COMPLETE, 200.0)
    leg = [s for s in seen if s.mission.current_seq == 2]
    assert max(math.hypot(*s.velocity_ned_mps[:2]) for s in leg) < 2.2     # DO_CHANGE_SPEED's 2 m/s
    holding = [s for s in leg if math.hypot(s.position_ned_m[0] - 20.0, s.position_ned_m[1]) < 0.5]
    assert len(holding) * 0.1 >= 3.0 - 0.2                                 # the 3 s hold, inside 0.5 m
    assert abs(math.degrees(leg[-1].yaw_rad) - 90.0) < 5.0                 # param4's yaw
    turning = [s for s in seen if s.mission.current_seq == 4]
    assert abs(abs(math.degrees(turning[0].yaw_rad)) - 180.0) < 13.0      # CONDITION_YAW reached first
    assert v.snapshot().mission.reached == (0, 1, 2, 3, 4, 5)


def test_mission_start_from_a_first_to_a_last_item():
    v = flying_vehicle(at(TAKEOFF, 0, 0, 5), at(WAYPOINT, 10, 0, 5), at(WAYPOINT, 10, 10, 5), at(LAND, 0, 10, 0))
    assert v.submit(StartMission(first_seq=1, last_seq=2)).accepted
    run_until(v, lambda s: s.mission.state is MissionState.COMPLETE, 100.0)
    assert v.snapshot().mission.reached == (1, 2)                  # a takeoff first (PX4 inserts it), not item 0
    v.run_for(3.0)
    n, e, d = v.snapshot().position_ned_m
    assert math.hypot(n - 10.0, e - 10.0) < 0.5 and d < -4.0      # loitering at the last item asked for


def test_a_current_item_moved_by_the_operator_is_flown_to():
    v = flying_vehicle(at(TAKEOFF, 0, 0, 5), at(WAYPOINT, 30, 0, 5), at(WAYPOINT, 0, 15, 5), at(LAND, 0, 15, 0))
    assert v.submit(StartMission()).accepted
    run_until(v, lambda s: s.mission.current_seq == 1, 60.0)
    assert v.plans.set_current(2)                                          # MISSION_SET_CURRENT
    run_until(v, lambda s: s.mission.reached[-1:] == (2,), 60.0)
    assert 1 not in v.snapshot().mission.reached


def test_a_new_infeasible_mission_under_a_running_one_holds():
    v = flying_vehicle(at(TAKEOFF, 0, 0, 5), at(WAYPOINT, 30, 0, 5))
    assert v.submit(StartMission()).accepted
    run_until(v, lambda s: s.mission.current_seq == 1, 60.0)
    v.plans.replace(mission(at(WAYPOINT, 10, 0, 5), at(LOITER_TO_ALT, 10, 0, 5)))
    v.run_for(0.1)
    assert v.snapshot().mode is FlightMode.HOLD
    assert "Mission rejected: item 2: unsupported cmd: 31" in [e.text for e in v.drain_events()]


# ---- a swarm ------------------------------------------------------------------------


def test_a_fleet_flies_missions_per_vehicle_deciding_rarely():
    fleet = Fleet(3, compiled=False)
    plans = [mission(at(TAKEOFF, 0, 0, 4), at(WAYPOINT, 10.0 * (k + 1), 0, 4), at(LAND, 10.0 * (k + 1), 5, 0))
             for k in range(3)]
    for k, fv in enumerate(fleet.vehicles):
        fv.modes.mission.set_local_frame(FRAME)
        fv.plans.replace(plans[k])
        assert fv.submit(StartMission()).accepted
    solo = flying_vehicle(*plans[1].items)
    assert solo.submit(StartMission()).accepted
    before = fleet.decisions
    for _ in range(1200):
        fleet.run_for(0.1)
        solo.run_for(0.1)
        if all(fv.snapshot().mission.state is MissionState.COMPLETE for fv in fleet.vehicles):
            break
    snaps = [fv.snapshot() for fv in fleet.vehicles]
    assert all(s.mission.reached == (0, 1, 2) for s in snaps)
    for k, s in enumerate(snaps):
        assert math.hypot(s.position_ned_m[0] - 10.0 * (k + 1), s.position_ned_m[1] - 5.0) < 0.5
    # the same decisions as its solo twin, at the same instants
    assert solo.snapshot().mission == snaps[1].mission
    # per vehicle a few hundred decisions over ~30 s of flight (7500 control steps each)
    control_steps = fleet.time_s * 250.0
    assert (fleet.decisions - before) / 3 < 0.1 * control_steps


# ---- the bridge only translates ------------------------------------------------------


def test_progress_becomes_mission_current_and_one_item_reached_each():
    from pymavlink.dialects.v20 import common as M

    from gcs_bridge.mavlink.mission import REACHED_REPEATS, MissionService
    from gcs_bridge.mavlink.outbox import StatusTextEncoder
    from vehicle.interface import MissionProgress

    v = flying_vehicle(at(TAKEOFF, 0, 0, 5), do(CAM_TRIGG_DIST, 25, 0, 1), do(DO_CHANGE_SPEED, 1, 3, -1),
                       at(WAYPOINT, 10, 0, 5))
    svc = MissionService(CTX, StatusTextEncoder(), v.plans, wall_clock=lambda: 0.0)
    assert svc.track(v.snapshot().mission) == []                 # the first look: a baseline
    assert v.submit(StartMission()).accepted
    sent = []
    for _ in range(400):
        v.run_for(0.05)
        sent += [o.message for o in svc.track(v.snapshot().mission)]
        if v.snapshot().mission.state is MissionState.COMPLETE:
            break
    reached = [m.seq for m in sent if m.get_type() == "MISSION_ITEM_REACHED"]
    assert reached == [0, 1, 2, 3]                               # the DO items too, in order, once each
    currents = [(m.seq, m.mission_state, m.mission_mode) for m in sent if m.get_type() == "MISSION_CURRENT"]
    assert (0, M.MISSION_STATE_ACTIVE, 1) in currents and currents[-1] == (3, M.MISSION_STATE_COMPLETE, 1)
    assert all(m.total == 4 for m in sent if m.get_type() == "MISSION_CURRENT")
    # the slow ticks repeat the last reached item, REACHED_REPEATS times
    repeats = [o.message for t in range(1, 6) for o in svc.on_timer(100.0 + t)]
    assert [m.seq for m in repeats if m.get_type() == "MISSION_ITEM_REACHED"] == [3] * REACHED_REPEATS
    paused = MissionProgress(3, 4, MissionState.PAUSED, False, (0, 1, 2, 3), 4)
    (out,) = svc.track(paused)
    assert (out.message.mission_state, out.message.mission_mode) == (M.MISSION_STATE_PAUSED, 2)


def test_mission_start_reads_px4s_params():
    from gcs_bridge.mavlink.commands import CommandArgs
    from gcs_bridge.mavlink.mission_start import start_mission_from

    def args(p1, p2):
        return CommandArgs(300, (p1, p2, 0.0, 0.0, 0.0, 0.0, 0.0), None)
    assert start_mission_from(args(0, 0)) == StartMission(0, None)          # QGC's 0/0: the whole mission
    assert start_mission_from(args(-1, 0)) == StartMission(None, None)
    assert start_mission_from(args(math.nan, math.nan)) == StartMission(None, None)
    assert start_mission_from(args(2, 4)) == StartMission(2, 4)
    assert "not an item number" in start_mission_from(args(1.5, 0))
