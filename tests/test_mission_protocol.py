"""The mission service without sockets: PX4's transfer rules with made-up times.

Simulated time (``now``) and the wall clock (``Wall``) are separate inputs, so
the tests can run the vehicle 20x faster than the wall and check that the
retry and give-up timers count wall seconds.
"""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as M

from gcs_bridge.mavlink.mission import RETRY_S, TIMEOUT_S, MissionService
from gcs_bridge.mavlink.outbox import StatusTextEncoder
from gcs_bridge.mavlink.telemetry import TelemetryContext
from vehicle.plan import MAX_ITEMS, PlanKind, PlanStore

SYSID = 4
CTX = TelemetryContext(sysid=SYSID)
GCS_A = ("127.0.0.1", 14550)
GCS_B = ("127.0.0.1", 14551)


class Wall:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def wire(msg, src=(255, 190)):
    """Through a real MAVLink encoder and parser, as the link would deliver it."""
    mav = M.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    return mav.parse_char(msg.pack(mav))


@pytest.fixture
def svc():
    wall = Wall()
    s = MissionService(CTX, StatusTextEncoder(), PlanStore(), wall_clock=wall)
    s.wall = wall
    return s


def types(out):
    return [o.message.get_type() for o in out]


def texts(out):
    return [o.message.text for o in out if o.message.get_type() == "STATUSTEXT"]


def waypoint(seq, lat=47.3977, lon=8.5456, alt=20.0, kind=0, cmd=M.MAV_CMD_NAV_WAYPOINT,
             frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, p1=0.0):
    return M.MAVLink_mission_item_int_message(SYSID, 1, seq, frame, cmd, 0, 1, p1, 0.0, 0.0, math.nan,
                                              int(lat * 1e7), int(lon * 1e7), alt, kind)


def upload(svc, items, kind=0, now=1.0, peer=GCS_A, src=(255, 190)):
    out = svc.handle(wire(M.MAVLink_mission_count_message(SYSID, 1, len(items), kind), src), now, peer)
    for item in items:
        assert out[-1].message.get_type() == "MISSION_REQUEST_INT", types(out)
        assert out[-1].message.seq == item.seq
        out = svc.handle(wire(item, src), now, peer)
    return out


def test_upload_then_download_gives_the_same_items(svc):
    items = [waypoint(i, lat=47.39 + i * 1e-3) for i in range(5)]
    items.append(M.MAVLink_mission_item_int_message(SYSID, 1, 5, M.MAV_FRAME_MISSION, M.MAV_CMD_IMAGE_START_CAPTURE,
                                                    0, 1, 0.0, 2.0, 0.0, math.nan, 0, 0, 0.0, 0))
    out = upload(svc, items)
    assert out[0].message.get_type() == "MISSION_ACK" and out[0].message.type == M.MAV_MISSION_ACCEPTED
    assert len(svc.plans.get(PlanKind.MISSION).items) == 6
    (count,) = svc.handle(wire(M.MAVLink_mission_request_list_message(SYSID, 1, 0)), 2.0, GCS_A)
    assert count.message.count == 6 and count.to == GCS_A
    for i, sent in enumerate(items):
        (got,) = svc.handle(wire(M.MAVLink_mission_request_int_message(SYSID, 1, i, 0)), 2.0, GCS_A)
        got = got.message
        for f in ("seq", "frame", "command", "autocontinue", "x", "y", "z", "param1", "param2", "param3"):
            assert getattr(got, f) == getattr(sent, f), f
        assert math.isnan(got.param4)
    assert svc.handle(wire(M.MAVLink_mission_ack_message(SYSID, 1, 0, 0)), 2.0, GCS_A) == []
    assert svc.counters.downloads == 1


def test_legacy_float_request_gets_mission_item(svc):
    upload(svc, [waypoint(0)])
    svc.handle(wire(M.MAVLink_mission_request_list_message(SYSID, 1, 0)), 2.0, GCS_A)
    (got,) = svc.handle(wire(M.MAVLink_mission_request_message(SYSID, 1, 0, 0)), 2.0, GCS_A)
    assert got.message.get_type() == "MISSION_ITEM" and got.message.frame == M.MAV_FRAME_GLOBAL_RELATIVE_ALT
    assert got.message.x == pytest.approx(47.3977, abs=1e-5)


def test_a_repeated_count_before_item_0_is_a_retry(svc):
    count = M.MAVLink_mission_count_message(SYSID, 1, 2, 0)
    first = svc.handle(wire(count), 1.0, GCS_A)
    again = svc.handle(wire(count), 1.0, GCS_A)
    assert types(first) == types(again) == ["MISSION_REQUEST_INT"] and again[0].message.seq == 0


def test_out_of_order_item_is_ignored_and_the_expected_one_requested(svc):
    svc.handle(wire(M.MAVLink_mission_count_message(SYSID, 1, 3, 0)), 1.0, GCS_A)
    svc.handle(wire(waypoint(0)), 1.0, GCS_A)
    out = svc.handle(wire(waypoint(2)), 1.0, GCS_A)
    assert types(out) == ["MISSION_REQUEST_INT"] and out[0].message.seq == 1


def test_a_second_gcs_gets_busy_and_the_transfer_goes_on(svc):
    svc.handle(wire(M.MAVLink_mission_count_message(SYSID, 1, 2, 0)), 1.0, GCS_A)
    svc.handle(wire(waypoint(0)), 1.0, GCS_A)
    out = svc.handle(wire(M.MAVLink_mission_count_message(SYSID, 1, 1, 0), (254, 190)), 1.0, GCS_B)
    ack = [o for o in out if o.message.get_type() == "MISSION_ACK"][0]
    assert ack.message.type == M.MAV_MISSION_ERROR and ack.to == GCS_B and ack.message.target_system == 254
    assert "WPM: IGN MISSION_COUNT: Busy" in texts(out)
    out = svc.handle(wire(waypoint(1)), 1.0, GCS_A)
    assert out[0].message.type == M.MAV_MISSION_ACCEPTED and len(svc.plans.get(PlanKind.MISSION).items) == 2


@pytest.mark.parametrize("kind", list(PlanKind))
def test_no_space_above_the_documented_limit(svc, kind):
    out = svc.handle(wire(M.MAVLink_mission_count_message(SYSID, 1, MAX_ITEMS[kind] + 1, int(kind))), 1.0, GCS_A)
    assert out[0].message.type == M.MAV_MISSION_NO_SPACE and out[0].message.mission_type == int(kind)


@pytest.mark.parametrize("item, result", [
    (waypoint(0, frame=M.MAV_FRAME_LOCAL_NED), M.MAV_MISSION_UNSUPPORTED_FRAME),
    (waypoint(0, cmd=M.MAV_CMD_DO_FLIGHTTERMINATION), M.MAV_MISSION_UNSUPPORTED),
    (waypoint(0, lat=91.0), M.MAV_MISSION_INVALID_PARAM5_X),
    (waypoint(0, lon=-181.0), M.MAV_MISSION_INVALID_PARAM6_Y),
    (waypoint(0, alt=math.nan), M.MAV_MISSION_INVALID_PARAM7),
    (waypoint(0, cmd=M.MAV_CMD_NAV_RALLY_POINT), M.MAV_MISSION_ERROR),
])
def test_rejected_item_keeps_the_previous_plan(svc, item, result):
    upload(svc, [waypoint(0, alt=33.0)])
    before = svc.plans.get(PlanKind.MISSION)
    out = upload(svc, [item])
    assert out[0].message.type == result
    assert svc.plans.get(PlanKind.MISSION) is before


def test_float_item_with_nan_latitude_is_invalid(svc):
    item = M.MAVLink_mission_item_message(SYSID, 1, 0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_CMD_NAV_WAYPOINT,
                                          0, 1, 0, 0, 0, 0, math.nan, 8.5, 10.0, 0)
    svc.handle(wire(M.MAVLink_mission_count_message(SYSID, 1, 1, 0)), 1.0, GCS_A)
    (ack, *_) = svc.handle(wire(item), 1.0, GCS_A)
    assert ack.message.type == M.MAV_MISSION_INVALID_PARAM5_X


def test_fence_polygon_needs_three_vertices_and_rally_takes_rally_points(svc):
    vertex = waypoint(0, kind=1, cmd=M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, p1=2.0)
    assert upload(svc, [vertex], kind=1)[0].message.type == M.MAV_MISSION_ERROR
    assert upload(svc, [waypoint(0, kind=2)], kind=2)[0].message.type == M.MAV_MISSION_UNSUPPORTED
    rally = waypoint(0, kind=2, cmd=M.MAV_CMD_NAV_RALLY_POINT)
    assert upload(svc, [rally], kind=2)[0].message.type == M.MAV_MISSION_ACCEPTED


def test_clear_all_types(svc):
    upload(svc, [waypoint(0)])
    upload(svc, [waypoint(0, kind=2, cmd=M.MAV_CMD_NAV_RALLY_POINT)], kind=2)
    out = svc.handle(wire(M.MAVLink_mission_clear_all_message(SYSID, 1, M.MAV_MISSION_TYPE_ALL)), 1.0, GCS_A)
    assert out[0].message.type == M.MAV_MISSION_ACCEPTED and out[0].message.mission_type == M.MAV_MISSION_TYPE_ALL
    assert all(not svc.plans.get(k).items for k in PlanKind)


def test_set_current_message_and_command(svc):
    upload(svc, [waypoint(i) for i in range(3)])
    out = svc.handle(wire(M.MAVLink_mission_set_current_message(SYSID, 1, 2)), 1.0, GCS_A)
    assert types(out) == ["MISSION_CURRENT"] and out[0].message.seq == 2 and out[0].message.total == 3
    out, result = svc.set_current_command(1.0)
    assert result.accepted and svc.plans.get(PlanKind.MISSION).current_seq == 1
    out, result = svc.set_current_command(7.0)
    assert not result.accepted and svc.plans.get(PlanKind.MISSION).current_seq == 1


def run(svc, sim_start, sim_end, sim_per_wall):
    """Drive on_timer as the runtime would, the wall advancing 1/sim_per_wall per simulated second."""
    out, now = [], sim_start
    wall0 = svc.wall.t
    for _ in range(100000):
        d = svc.deadline()
        if d is None or d > sim_end:
            break
        now = max(now, d)
        svc.wall.t = wall0 + (now - sim_start) / sim_per_wall
        out.extend(svc.on_timer(now))
    return out


def test_retries_count_wall_time_at_speed_20(svc):
    svc.handle(wire(M.MAVLink_mission_count_message(SYSID, 1, 2, 0)), 0.0, GCS_A)
    # 20 s of simulated time is 1 s of wall at x20: four re-requests of item 0, no timeout
    out = run(svc, 0.0, 20.0, 20.0)
    requests = [o for o in out if o.message.get_type() == "MISSION_REQUEST_INT"]
    assert 3 <= len(requests) <= 4 and all(r.message.seq == 0 for r in requests)
    assert "Operation timeout" not in texts(out)
    assert svc.handle(wire(waypoint(0)), 20.0, GCS_A)[0].message.seq == 1   # the GCS, late by wall standards, is served


def test_gives_up_after_the_protocol_timeout(svc):
    upload(svc, [waypoint(0, alt=5.0)])
    before = svc.plans.get(PlanKind.MISSION)
    svc.handle(wire(M.MAVLink_mission_count_message(SYSID, 1, 2, 0)), 0.0, GCS_A)
    out = run(svc, 0.0, 200.0, 20.0)
    assert "Operation timeout" in texts(out)
    acks = [o.message for o in out if o.message.get_type() == "MISSION_ACK"]
    assert [a.type for a in acks] == [M.MAV_MISSION_OPERATION_CANCELLED]
    retries = [o for o in out if o.message.get_type() == "MISSION_REQUEST_INT"]
    assert len(retries) == pytest.approx(TIMEOUT_S / RETRY_S, abs=1)
    assert svc.plans.get(PlanKind.MISSION) is before
    # and a new upload is possible
    assert types(svc.handle(wire(M.MAVLink_mission_count_message(SYSID, 1, 1, 0)), 201.0, GCS_A)) == [
        "MISSION_REQUEST_INT"]


def test_mission_current_streams_only_with_a_mission(svc):
    assert svc.deadline() is None
    upload(svc, [waypoint(0)])
    out = run(svc, 1.0, 3.5, 1.0)
    assert types(out).count("MISSION_CURRENT") in (2, 3)


def test_each_vehicle_keeps_its_own_plans():
    a = MissionService(CTX, StatusTextEncoder(), PlanStore(), wall_clock=Wall())
    b = MissionService(CTX, StatusTextEncoder(), PlanStore(), wall_clock=Wall())
    upload(a, [waypoint(0)])
    assert len(a.plans.get(PlanKind.MISSION).items) == 1 and not b.plans.get(PlanKind.MISSION).items
