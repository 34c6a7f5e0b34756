"""End to end: a mission flown in AUTO.MISSION, QGroundControl's way, scripted with
pymavlink against `mavquad run` over loopback.

PlanManager uploads a 6-item mission (takeoff, four waypoints, land), MISSION_START
arms and starts it (PX4's commander), and the test watches what QGC watches:
MISSION_CURRENT advancing, a MISSION_ITEM_REACHED for every item, the vehicle's
position (LOCAL_POSITION_NED at 50 Hz, asked with SET_MESSAGE_INTERVAL) passing
within the acceptance radius of every waypoint, and the landing at the end.
HOLD pauses and AUTO.MISSION resumes at the current item. Every loop is bounded
in messages and wall time; no sleeps. Instances 640-642 and a swarm on 650-652
belong to this module.
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as M
from test_mission_e2e import Gcs, gcs_factory  # noqa: F401  (the fixture)

from gcs_bridge.mavlink.layout import addressing
from gcs_bridge.mavlink.telemetry import TelemetryContext, lat_lon_from_ned

CTX = TelemetryContext()                       # `mavquad run`'s default home
NAV_ACC_RAD_M = 2.0                            # the parameter's default
MISSION_MODE = (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 4)     # PX4 AUTO.MISSION
HOLD_MODE = (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3)


def item_at(target: int, seq: int, cmd: int, north_m: float, east_m: float, alt_m: float,
            p=(0.0, 0.0, 0.0, math.nan)) -> M.MAVLink_mission_item_int_message:
    lat, lon = lat_lon_from_ned(CTX, north_m, east_m)
    return M.MAVLink_mission_item_int_message(target, 1, seq, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, cmd, 0, 1, *p,
                                              int(round(lat * 1e7)), int(round(lon * 1e7)), alt_m, 0)


# takeoff, four waypoints (one with its own radius and a 1 s hold), land
WAYPOINTS_NED = [(15.0, 0.0, 8.0), (15.0, 15.0, 10.0), (0.0, 15.0, 8.0), (-10.0, 5.0, 8.0)]
LAND_NE = (-10.0, 0.0)


def six_items(target: int) -> list:
    items = [item_at(target, 0, M.MAV_CMD_NAV_TAKEOFF, 0.0, 0.0, 6.0)]
    for i, (n, e, alt) in enumerate(WAYPOINTS_NED, start=1):
        p = (1.0, 1.5, 0.0, math.nan) if i == 2 else (0.0, 0.0, 0.0, math.nan)     # param2 0: NAV_ACC_RAD
        items.append(item_at(target, i, M.MAV_CMD_NAV_WAYPOINT, n, e, alt, p))
    items.append(item_at(target, 5, M.MAV_CMD_NAV_LAND, *LAND_NE, 0.0))
    return items


def radius_of(it) -> float:
    return it.param2 if it.param2 > 0 else NAV_ACC_RAD_M


def ned_of(it) -> tuple[float, float]:
    from gcs_bridge.mavlink.telemetry import ned_from_lat_lon
    return ned_from_lat_lon(CTX, it.x * 1e-7, it.y * 1e-7)


def set_mode(g: Gcs, sid: int, mode) -> int:
    g.mav.command_long_send(sid, 1, M.MAV_CMD_DO_SET_MODE, 0, *mode, 0, 0, 0, 0)
    return g.recv({"COMMAND_ACK"}, predicate=lambda m: m.command == M.MAV_CMD_DO_SET_MODE).result


def test_qgc_flies_a_six_item_mission_to_the_landing(mavquad_vehicle, gcs_factory):  # noqa: F811
    v = mavquad_vehicle(640, speed=10)
    sid = addressing(v.instance).sysid
    g = gcs_factory(v.instance)
    items = six_items(sid)
    ack, _ = g.upload(items, M.MAV_MISSION_TYPE_MISSION)
    assert ack.type == M.MAV_MISSION_ACCEPTED
    g.mav.command_long_send(sid, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                            20_000, 0, 0, 0, 0, 0)
    assert g.recv({"COMMAND_ACK"}, predicate=lambda m: m.command == M.MAV_CMD_SET_MESSAGE_INTERVAL).result == 0
    g.mav.command_long_send(sid, 1, M.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0)   # as QGC: 0, 0
    start = g.recv({"COMMAND_ACK"}, predicate=lambda m: m.command == M.MAV_CMD_MISSION_START)
    assert start.result == M.MAV_RESULT_ACCEPTED, g.texts

    targets = {i: ned_of(it) for i, it in enumerate(items) if it.command == M.MAV_CMD_NAV_WAYPOINT}
    closest = {i: math.inf for i in targets}
    current_seen: list[int] = []
    reached: list[int] = []
    states: set[int] = set()
    landed_at = None
    for _ in range(200_000):
        m = g.recv({"MISSION_CURRENT", "MISSION_ITEM_REACHED", "LOCAL_POSITION_NED", "HEARTBEAT",
                    "EXTENDED_SYS_STATE"}, wall_s=60.0)
        assert m is not None, f"the mission stalled: current {current_seen}, reached {reached}, texts {g.texts}"
        kind = m.get_type()
        if kind == "MISSION_CURRENT":
            if not current_seen or current_seen[-1] != m.seq:
                current_seen.append(m.seq)
            assert m.total == 6
            states.add(m.mission_state)
        elif kind == "MISSION_ITEM_REACHED":
            if not reached or reached[-1] != m.seq:      # PX4 repeats the last one on its slow ticks
                reached.append(m.seq)
        elif kind == "LOCAL_POSITION_NED":
            for i, (n, e) in targets.items():
                closest[i] = min(closest[i], math.hypot(m.x - n, m.y - e))
            last_pos = (m.x, m.y, m.z)
        elif kind == "HEARTBEAT" and reached and reached[-1] == 5 and not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED:
            landed_at = last_pos
            break
    assert reached == [0, 1, 2, 3, 4, 5], g.texts
    assert current_seen == [0, 1, 2, 3, 4, 5]
    assert {M.MISSION_STATE_ACTIVE, M.MISSION_STATE_COMPLETE} <= states
    for i, d in closest.items():
        assert d < radius_of(items[i]), f"waypoint {i}: closest {d:.2f} m"
    assert landed_at is not None and math.hypot(landed_at[0] - LAND_NE[0], landed_at[1] - LAND_NE[1]) < 1.0
    assert abs(landed_at[2]) < 0.05
    assert "Mission finished, landed" in g.texts


def test_hold_pauses_and_mission_resumes_at_the_current_item(mavquad_vehicle, gcs_factory):  # noqa: F811
    v = mavquad_vehicle(641, speed=10)
    sid = addressing(v.instance).sysid
    g = gcs_factory(v.instance)
    items = six_items(sid)
    assert g.upload(items, M.MAV_MISSION_TYPE_MISSION)[0].type == M.MAV_MISSION_ACCEPTED
    g.mav.command_long_send(sid, 1, M.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0)
    assert g.recv({"COMMAND_ACK"}, predicate=lambda m: m.command == M.MAV_CMD_MISSION_START).result == 0
    assert g.recv({"MISSION_CURRENT"}, predicate=lambda m: m.seq == 2) is not None, g.texts
    assert set_mode(g, sid, HOLD_MODE) == M.MAV_RESULT_ACCEPTED
    paused = g.recv({"MISSION_CURRENT"}, predicate=lambda m: m.mission_state == M.MISSION_STATE_PAUSED)
    assert paused is not None and paused.seq == 2 and paused.mission_mode == 2
    # paused: two seconds of simulated time later the mission is still at item 2 and nothing is reached
    first = g.recv({"LOCAL_POSITION_NED"})
    later = g.recv({"LOCAL_POSITION_NED"}, predicate=lambda m: m.time_boot_ms > first.time_boot_ms + 2000)
    assert later is not None and math.hypot(later.vx, later.vy) < 1.0
    assert set_mode(g, sid, MISSION_MODE) == M.MAV_RESULT_ACCEPTED
    resumed = g.recv({"MISSION_CURRENT"}, predicate=lambda m: m.mission_state == M.MISSION_STATE_ACTIVE)
    assert resumed is not None and resumed.seq == 2 and resumed.mission_mode == 1
    reached = g.recv({"MISSION_ITEM_REACHED"})
    assert reached is not None and reached.seq == 2, g.texts


def test_infeasible_mission_is_reported_on_upload_and_start_is_denied(mavquad_vehicle, gcs_factory):  # noqa: F811
    v = mavquad_vehicle(642, speed=10)
    sid = addressing(v.instance).sysid
    g = gcs_factory(v.instance)
    far = [item_at(sid, 0, M.MAV_CMD_NAV_WAYPOINT, 950.0, 0.0, 10.0),      # MIS_DIST_1WP is 900 m
           item_at(sid, 1, M.MAV_CMD_NAV_WAYPOINT, 0.0, 0.0, 10.0)]
    ack, _ = g.upload(far, M.MAV_MISSION_TYPE_MISSION)
    assert ack.type == M.MAV_MISSION_ACCEPTED                   # PX4 stores it, and says why it cannot fly it
    assert g.recv({"STATUSTEXT"}, predicate=lambda m: m.text.startswith("First waypoint too far away: 950m")) \
        is not None, g.texts
    g.mav.command_long_send(sid, 1, M.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0)
    assert g.recv({"COMMAND_ACK"}, predicate=lambda m: m.command == M.MAV_CMD_MISSION_START).result == \
        M.MAV_RESULT_DENIED
    assert set_mode(g, sid, MISSION_MODE) == M.MAV_RESULT_DENIED
    hb = g.recv({"HEARTBEAT"})
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED


def test_each_vehicle_of_a_swarm_flies_its_own_mission(mavquad_swarm):
    """`mavquad swarm` (one worker, instances 650-652): two vehicles get different missions,
    the third none; each flies its own to the landing, the third stays on the ground."""
    swarm = mavquad_swarm(3, instance_base=650, workers=1, speed=5)
    gcs = {i: Gcs(addressing(i).gcs_bind, addressing(i).sysid) for i in (650, 651, 652)}
    try:
        lands = {650: (8.0, 0.0), 651: (0.0, 8.0)}
        for i, (n, e) in lands.items():
            sid = addressing(i).sysid
            items = [item_at(sid, 0, M.MAV_CMD_NAV_TAKEOFF, 0.0, 0.0, 4.0),
                     item_at(sid, 1, M.MAV_CMD_NAV_WAYPOINT, n, e, 4.0),
                     item_at(sid, 2, M.MAV_CMD_NAV_LAND, n, e, 0.0)]
            assert gcs[i].upload(items, M.MAV_MISSION_TYPE_MISSION)[0].type == M.MAV_MISSION_ACCEPTED
            gcs[i].mav.command_long_send(sid, 1, M.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0)
            ack = gcs[i].recv({"COMMAND_ACK"}, predicate=lambda m: m.command == M.MAV_CMD_MISSION_START)
            assert ack.result == M.MAV_RESULT_ACCEPTED, gcs[i].texts
        for i, (n, e) in lands.items():
            done = gcs[i].recv({"MISSION_ITEM_REACHED"}, wall_s=60.0, predicate=lambda m: m.seq == 2)
            assert done is not None, gcs[i].texts
            pos = gcs[i].recv({"LOCAL_POSITION_NED"}, predicate=lambda m: abs(m.vz) < 0.05 and m.z > -0.05)
            assert pos is not None and math.hypot(pos.x - n, pos.y - e) < 1.0
        idle = gcs[652].recv({"HEARTBEAT"})
        assert not idle.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        assert gcs[652].recv({"MISSION_CURRENT"}, wall_s=2.0) is None          # no mission, none sent
    finally:
        for g in gcs.values():
            g.close()
    assert swarm.process.poll() is None
