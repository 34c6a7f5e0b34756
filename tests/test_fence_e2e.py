"""End to end with pymavlink against `mavquad run`: a fence polygon and two rally
points uploaded as QGC's PlanManager does, flights that breach the fence under
each GF_ACTION (hold, return, land, warning) with PX4's STATUSTEXT, RTL to the
nearer rally point, bad fences refused with MISSION_ACK errors, DO_ORBIT with
ORBIT_EXECUTION_STATUS, DO_SET_HOME with HOME_POSITION, PROTOCOL_VERSION.

Every wait is bounded in messages and wall time; no sleeps. Instances 15-17 (test_mavlink_e2e uses 10-14).
"""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as M
from test_mavlink_e2e import connect, take_off
from test_mission_e2e import HOME, Gcs, item

from gcs_bridge.mavlink.geodesy import MapReference, project, reproject
from gcs_bridge.mavlink.layout import addressing
from gcs_bridge.mavlink.protocol_version import decode_protocol_version
from vehicle.geofence import BreachKind
from vehicle.interface import FlightMode

REF = MapReference.at(*HOME)
ALT_AMSL = 488.0
FENCE_HALF_M = 40.0                        # a square 80 m across around home
RALLY_NE = ((30.0, 0.0), (-30.0, 0.0))     # one north, one south, both inside the fence


def _lat_lon(north_m: float, east_m: float) -> tuple[float, float]:
    return reproject(REF, north_m, east_m)


def fence_square(target) -> list:
    corners = [(FENCE_HALF_M, FENCE_HALF_M), (FENCE_HALF_M, -FENCE_HALF_M),
               (-FENCE_HALF_M, -FENCE_HALF_M), (-FENCE_HALF_M, FENCE_HALF_M)]
    return [item(target, i, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, kind=1, frame=M.MAV_FRAME_GLOBAL_INT,
                 p=(4.0, 0.0, 0.0, 0.0), lat=_lat_lon(n, e)[0], lon=_lat_lon(n, e)[1], alt=0.0)
            for i, (n, e) in enumerate(corners)]


def rally_points(target) -> list:
    return [item(target, i, M.MAV_CMD_NAV_RALLY_POINT, kind=2, p=(0.0,) * 4, lat=_lat_lon(n, e)[0],
                 lon=_lat_lon(n, e)[1], alt=10.0) for i, (n, e) in enumerate(RALLY_NE)]


def set_param(c, name: str, value: float) -> None:
    c.conn.mav.param_set_send(c.sysid, 1, name.encode(), value, M.MAV_PARAM_TYPE_REAL32)
    c.wait_type("PARAM_VALUE", lambda m: m.param_id == name and m.param_value == value)


def go_to(c, north_m: float, east_m: float, alt_m: float = 5.0, speed_mps: float = 5.0) -> None:
    lat, lon = _lat_lon(north_m, east_m)
    c.conn.mav.command_int_send(c.sysid, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_DO_REPOSITION, 0, 0,
                                speed_mps, M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0, math.nan,
                                round(lat * 1e7), round(lon * 1e7), alt_m)
    ack = c.wait_type("COMMAND_ACK", lambda m: m.command == M.MAV_CMD_DO_REPOSITION)
    assert ack.result == M.MAV_RESULT_ACCEPTED, c.texts[-3:]


def mode_is(c, mode: FlightMode):
    """A HEARTBEAT with PX4's custom mode of ``mode`` (ORBIT: main POSCTL, sub mode POSCTL_ORBIT)."""
    return c.wait_type("HEARTBEAT", lambda m: m.get_srcSystem() == c.sysid and m.custom_mode == mode.px4_custom_mode)


def breach(c, north_m: float, mode: FlightMode) -> None:
    """Fly north past the fence; the breach's text and the mode GF_ACTION asks for."""
    seen = len(c.texts)
    go_to(c, north_m, 0.0)
    c.wait(lambda m: BreachKind.FENCE.value in c.texts[seen:], what="the breach STATUSTEXT")
    mode_is(c, mode)


def test_fence_and_rally_upload_then_each_gf_action(mavquad_vehicle):
    v = mavquad_vehicle(15, speed=8)
    a = addressing(v.instance)
    gcs = Gcs(a.gcs_bind, a.sysid)
    c = connect(v)
    try:
        ack, _ = gcs.upload(fence_square(a.sysid), M.MAV_MISSION_TYPE_FENCE)
        assert ack.type == M.MAV_MISSION_ACCEPTED
        ack, _ = gcs.upload(rally_points(a.sysid), M.MAV_MISSION_TYPE_RALLY)
        assert ack.type == M.MAV_MISSION_ACCEPTED
        set_param(c, "RTL_RETURN_ALT", 6.0)
        set_param(c, "GF_ACTION", 2.0)                              # hold
        take_off(c)
        breach(c, 70.0, FlightMode.HOLD)
        stopped = c.wait_type("LOCAL_POSITION_NED", lambda m: math.hypot(m.vx, m.vy) < 0.3)
        assert FENCE_HALF_M < stopped.x < FENCE_HALF_M + 8.0       # held just past the fence, not at 70 m
        assert "Failsafe activated: switching to HOLD" in c.texts

        go_to(c, 0.0, 0.0)                                          # back inside: the breach is over
        c.wait_type("LOCAL_POSITION_NED", lambda m: abs(m.x) < 1.0 and math.hypot(m.vx, m.vy) < 0.3)
        set_param(c, "GF_ACTION", 3.0)                              # return
        breach(c, 70.0, FlightMode.RTL)
        # the north rally point (30 m) is nearer than home (about 42 m): RTL lands there
        landed = c.wait_type("EXTENDED_SYS_STATE", lambda m: m.landed_state == M.MAV_LANDED_STATE_ON_GROUND)
        assert landed is not None and "RTL: landing at rally point" in c.texts
        at = c.wait_type("LOCAL_POSITION_NED")
        assert math.hypot(at.x - RALLY_NE[0][0], at.y - RALLY_NE[0][1]) < 1.0

        c.wait_type("HEARTBEAT", lambda m: m.get_srcSystem() == c.sysid
                    and not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)         # auto disarm after landing
        c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3)   # back to HOLD to arm
        set_param(c, "GF_ACTION", 5.0)                              # land
        take_off(c)
        breach(c, 70.0, FlightMode.LAND)
        c.wait_type("EXTENDED_SYS_STATE", lambda m: m.landed_state == M.MAV_LANDED_STATE_ON_GROUND)
        down = c.wait_type("LOCAL_POSITION_NED")
        # landed where the breach was seen: at the fence or past it (the landing holds
        # the position where LAND began, within the position loop's settling)
        assert FENCE_HALF_M - 0.5 < down.x < FENCE_HALF_M + 10.0

        c.wait_type("HEARTBEAT", lambda m: m.get_srcSystem() == c.sysid
                    and not m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
        c.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3)
        set_param(c, "GF_ACTION", 1.0)                              # warning only
        take_off(c)
        seen = len(c.texts)
        go_to(c, 0.0, 0.0)                                          # from outside back in, then out again
        c.wait_type("LOCAL_POSITION_NED", lambda m: abs(m.x) < 2.0)
        breach(c, 60.0, FlightMode.HOLD)
        c.wait_type("LOCAL_POSITION_NED", lambda m: abs(m.x - 60.0) < 1.0)      # the reposition went on
        assert not any(t.startswith("Failsafe activated") for t in c.texts[seen:])
    finally:
        c.close()
        gcs.close()


def test_bad_fences_are_refused_and_the_old_fence_stays(mavquad_vehicle):
    v = mavquad_vehicle(16, speed=5)
    a = addressing(v.instance)
    gcs = Gcs(a.gcs_bind, a.sysid)
    try:
        good = fence_square(a.sysid)
        assert gcs.upload(good, M.MAV_MISSION_TYPE_FENCE)[0].type == M.MAV_MISSION_ACCEPTED
        # a polygon that says 4 vertices but has 3
        short = fence_square(a.sysid)[:3]
        ack, _ = gcs.upload(short, M.MAV_MISSION_TYPE_FENCE)
        assert ack.type == M.MAV_MISSION_INVALID_PARAM1
        assert any("Fence rejected" in t for t in gcs.texts) or \
            gcs.recv({"STATUSTEXT"}, wall_s=5.0, predicate=lambda m: "Fence rejected" in m.text) is not None
        # a vertex count below 3, and a circle without a radius
        few = [item(a.sysid, i, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION, kind=1, frame=M.MAV_FRAME_GLOBAL_INT,
                    p=(2.0, 0.0, 0.0, 0.0)) for i in range(2)]
        assert gcs.upload(few, M.MAV_MISSION_TYPE_FENCE)[0].type == M.MAV_MISSION_ERROR
        circle = [item(a.sysid, 0, M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, kind=1, frame=M.MAV_FRAME_GLOBAL_INT,
                       p=(0.0, 0.0, 0.0, 0.0))]
        assert gcs.upload(circle, M.MAV_MISSION_TYPE_FENCE)[0].type == M.MAV_MISSION_INVALID_PARAM1
        back = gcs.download(M.MAV_MISSION_TYPE_FENCE)
        assert [(m.x, m.y) for m in back] == [(m.x, m.y) for m in good]
    finally:
        gcs.close()


def test_orbit_set_home_and_protocol_version(mavquad_vehicle):
    v = mavquad_vehicle(17, speed=5)
    c = connect(v)
    try:
        # PROTOCOL_VERSION, both ways of asking (pymavlink's dialect lacks message 300)
        for cmd, params in ((M.MAV_CMD_REQUEST_PROTOCOL_VERSION, (1,)), (M.MAV_CMD_REQUEST_MESSAGE, (300,))):
            c.conn.mav.command_long_send(c.sysid, 1, cmd, 0, *params, *([0.0] * (7 - len(params))))
            answer = c.wait(lambda m: m.get_type() == "UNKNOWN_300", what="PROTOCOL_VERSION")
            frame = bytes(answer.data)                          # the whole frame: header, payload, CRC
            assert frame[0] == 0xFD                             # MAVLink 2, as PX4 sends it
            pv = decode_protocol_version(frame[10:10 + frame[1]])
            assert (pv.version, pv.min_version, pv.max_version) == (200, 100, 200)
            ack = c.wait_type("COMMAND_ACK", lambda m: m.command == cmd)
            assert ack.result == M.MAV_RESULT_ACCEPTED

        take_off(c, 2.5)
        # DO_SET_HOME at a given point: HOME_POSITION follows at once
        # (by COMMAND_INT, as QGC sends it: COMMAND_LONG's float32 params lose ~0.4 m of latitude)
        lat, lon = _lat_lon(20.0, -10.0)
        c.conn.mav.command_int_send(c.sysid, 1, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_DO_SET_HOME, 0, 0, 0, 0, 0, 0,
                                    round(lat * 1e7), round(lon * 1e7), ALT_AMSL)
        homes = []
        ack = c.wait(lambda m: homes.append(m) if m.get_type() == "HOME_POSITION" else
                     m.get_type() == "COMMAND_ACK" and m.command == M.MAV_CMD_DO_SET_HOME, what="the ACK")
        assert ack.result == M.MAV_RESULT_ACCEPTED
        home = homes[-1] if homes else c.wait_type("HOME_POSITION")    # sent before the ACK, as PX4 does
        assert home.latitude == round(lat * 1e7) and home.longitude == round(lon * 1e7)
        assert (home.x, home.y, home.z) == (pytest.approx(20.0, abs=0.05), pytest.approx(-10.0, abs=0.05),
                                            pytest.approx(0.0, abs=0.01))

        # DO_ORBIT by COMMAND_INT around a point 10 m east, radius 8 m, 2 m/s
        lat, lon = _lat_lon(0.0, 10.0)
        c.conn.mav.command_int_send(c.sysid, 1, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_DO_ORBIT, 0, 0, 8.0, 2.0,
                                    0, 0, round(lat * 1e7), round(lon * 1e7), ALT_AMSL + 4.0)
        ack = c.wait_type("COMMAND_ACK", lambda m: m.command == M.MAV_CMD_DO_ORBIT)
        assert ack.result == M.MAV_RESULT_ACCEPTED, c.texts[-3:]
        mode_is(c, FlightMode.ORBIT)
        status = c.wait_type("ORBIT_EXECUTION_STATUS")
        assert status.radius == 8.0 and (status.x, status.y) == (round(lat * 1e7), round(lon * 1e7))
        assert status.z == pytest.approx(ALT_AMSL + 4.0, abs=0.01)
        c.until_sim(c.sim_ms + 20_000)                          # approach and settle
        radii = []
        start_ms = c.sim_ms
        c.until_sim(start_ms + 10_000, on_message=lambda m: radii.append(math.hypot(m.x, m.y - 10.0))
                    if m.get_type() == "LOCAL_POSITION_NED" else None)
        assert len(radii) > 20 and max(abs(r - 8.0) for r in radii) < 1.0

        # DO_SET_HOME at the current position (param1 1)
        c.command(M.MAV_CMD_DO_SET_HOME, 1)
        here = c.wait_type("LOCAL_POSITION_NED")
        home = c.wait_type("HOME_POSITION", lambda m: abs(m.z + 4.0) < 0.5)
        assert math.hypot(home.x - here.x, home.y - here.y) < 3.0            # where it was (it keeps orbiting)
        bad = c.command(M.MAV_CMD_DO_SET_HOME, 0, 0, 0, 0, 95.0, 0.0, ALT_AMSL, expect=None)
        assert bad.result == M.MAV_RESULT_DENIED
    finally:
        c.close()
