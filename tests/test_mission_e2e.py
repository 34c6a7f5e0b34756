"""End to end: QGroundControl's PlanManager sequence, scripted with pymavlink,
against `mavquad run` over loopback. Mission, fence and rally go up and come
back equal; lost items are re-requested; a second ground station is turned
away while the first one's upload goes on; errors keep the previous plan; at
--speed 20 a ground station answering at wall pace is not timed out.

Every loop is bounded in messages and in wall time; no sleeps. Instances
600-619 belong to this module.
"""

from __future__ import annotations

import math
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as M

from gcs_bridge.mavlink.layout import addressing

WALL_LIMIT_S = 30.0
MAX_MESSAGES = 200_000
HOME = (47.397742, 8.545594)


class Gcs:
    """One ground station (its own socket, system id and component id)."""

    def __init__(self, port: int, vehicle_sysid: int, sysid: int = 255, compid: int = 190) -> None:
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=sysid,
                                               source_component=compid, dialect="common")
        self.target = vehicle_sysid
        self.texts: list[str] = []
        self.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        # the vehicle's MAVLink 2 heartbeat switches pymavlink to MAVLink 2
        assert self.recv({"HEARTBEAT"}) is not None, "no heartbeat from the vehicle"

    @property
    def mav(self):
        return self.conn.mav

    def close(self) -> None:
        self.conn.close()

    def recv(self, wanted: set[str], *, wall_s: float = WALL_LIMIT_S, predicate=None):
        """The next message of a wanted type from the vehicle, or None after wall_s."""
        end = time.monotonic() + wall_s
        for _ in range(MAX_MESSAGES):
            left = end - time.monotonic()
            if left <= 0:
                return None
            m = self.conn.recv_match(blocking=True, timeout=min(left, 0.5))
            if m is None or m.get_srcSystem() != self.target:
                continue
            kind = m.get_type()
            if kind == "STATUSTEXT":
                self.texts.append(m.text)
            if kind in wanted and (predicate is None or predicate(m)):
                return m
        return None

    # ---- PlanManager, as QGC drives it -------------------------------------------

    def upload(self, items: list, kind: int, *, drop_first: set[int] = frozenset(), hold: dict[int, float] | None = None):
        """COUNT, answer each request with its item, until MISSION_ACK. ``drop_first``:
        items whose first request is left unanswered (a lost message); ``hold``: seq ->
        wall seconds to wait before answering (a slow link). Returns (ack, requests seen)."""
        self.mav.mission_count_send(self.target, 1, len(items), kind)
        requests: list[int] = []
        for _ in range(10 * len(items) + 100):
            m = self.recv({"MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"},
                          predicate=lambda m: m.mission_type == kind)
            assert m is not None, f"no answer during upload; texts {self.texts}"
            if m.get_type() == "MISSION_ACK":
                return m, requests
            requests.append(m.seq)
            if m.seq in drop_first and requests.count(m.seq) == 1:
                continue
            if hold and m.seq in hold:
                self.recv(set(), wall_s=hold.pop(m.seq))       # keep reading, answer late
            self.mav.send(items[m.seq])
        raise AssertionError("upload did not end")

    def download(self, kind: int) -> list:
        self.mav.mission_request_list_send(self.target, 1, kind)
        count = self.recv({"MISSION_COUNT"}, predicate=lambda m: m.mission_type == kind)
        assert count is not None
        got = []
        for seq in range(count.count):
            for _attempt in range(5):                    # QGC retries a lost item
                self.mav.mission_request_int_send(self.target, 1, seq, kind)
                m = self.recv({"MISSION_ITEM_INT"}, wall_s=2.0, predicate=lambda m, s=seq: m.seq == s)
                if m is not None:
                    got.append(m)
                    break
            else:
                raise AssertionError(f"item {seq} never came")
        self.mav.mission_ack_send(self.target, 1, M.MAV_MISSION_ACCEPTED, kind)
        return got


def item(target, seq, cmd, kind=0, frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, p=(0.0, 0.0, 0.0, math.nan),
         lat=None, lon=None, alt=20.0):
    lat = HOME[0] + 1e-4 * seq if lat is None else lat
    lon = HOME[1] + 1e-4 * seq if lon is None else lon
    x, y = (int(round(lat * 1e7)), int(round(lon * 1e7))) if frame != M.MAV_FRAME_MISSION else (0, 0)
    return M.MAVLink_mission_item_int_message(target, 1, seq, frame, cmd, 0, 1, *p, x, y,
                                              alt if frame != M.MAV_FRAME_MISSION else 0.0, kind)


def mission(target, n=6):
    cmds = [M.MAV_CMD_NAV_TAKEOFF] + [M.MAV_CMD_NAV_WAYPOINT] * (n - 2)
    items = [item(target, i, c) for i, c in enumerate(cmds)]
    # a camera trigger (stored, not flown here) and then RTL
    items[3] = item(target, 3, M.MAV_CMD_DO_SET_CAM_TRIGG_DIST, frame=M.MAV_FRAME_MISSION, p=(25.0, 0.0, 1.0, 0.0))
    items.append(item(target, n - 1, M.MAV_CMD_NAV_RETURN_TO_LAUNCH, frame=M.MAV_FRAME_MISSION, p=(0.0,) * 4))
    return items


def fence(target):
    corners = [(0.001, 0.001), (0.001, -0.001), (-0.001, -0.001), (-0.001, 0.001)]
    return [item(target, i, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, kind=1, frame=M.MAV_FRAME_GLOBAL_INT,
                 p=(4.0, 0.0, 0.0, 0.0), lat=HOME[0] + a, lon=HOME[1] + b, alt=0.0) for i, (a, b) in enumerate(corners)]


def rally(target):
    return [item(target, i, M.MAV_CMD_NAV_RALLY_POINT, kind=2, p=(0.0,) * 4, lat=HOME[0] + 0.0005 * (i + 1))
            for i in range(2)]


FIELDS = ("seq", "frame", "command", "autocontinue", "x", "y", "z", "mission_type")


def assert_same(sent, got):
    assert len(sent) == len(got)
    for s, g in zip(sent, got):
        for f in FIELDS:
            assert getattr(g, f) == getattr(s, f), (s.seq, f)
        for f in ("param1", "param2", "param3", "param4"):
            a, b = getattr(s, f), getattr(g, f)
            assert (math.isnan(a) and math.isnan(b)) or a == b, (s.seq, f)


@pytest.fixture
def gcs_factory():
    made: list[Gcs] = []

    def make(instance: int, **kwargs) -> Gcs:
        a = addressing(instance)          # instances of 40 and up have their own port layout
        g = Gcs(a.gcs_bind, a.sysid, **kwargs)
        made.append(g)
        return g

    yield make
    for g in made:
        g.close()


def test_plan_manager_uploads_and_downloads_mission_fence_and_rally(mavquad_vehicle, gcs_factory):
    v = mavquad_vehicle(600, speed=10)
    sid = addressing(v.instance).sysid
    g = gcs_factory(v.instance)
    g.mav.command_long_send(sid, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                            0, 0, 0, 0, 0, 0)
    version = g.recv({"AUTOPILOT_VERSION"})
    assert version.capabilities & M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    assert version.capabilities & M.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
    plans = {0: mission(sid), 1: fence(sid), 2: rally(sid)}
    for kind, items in plans.items():
        ack, requests = g.upload(items, kind)
        assert ack.type == M.MAV_MISSION_ACCEPTED and requests == list(range(len(items)))
    current = g.recv({"MISSION_CURRENT"})
    assert current.total == 6 and current.seq == 0
    for kind, items in plans.items():
        assert_same(items, g.download(kind))
    # DO_SET_MISSION_CURRENT (a command) and MISSION_SET_CURRENT (a message)
    g.mav.command_long_send(sid, 1, M.MAV_CMD_DO_SET_MISSION_CURRENT, 0, 2, 0, 0, 0, 0, 0, 0)
    ack = g.recv({"COMMAND_ACK"}, predicate=lambda m: m.command == M.MAV_CMD_DO_SET_MISSION_CURRENT)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    assert g.recv({"MISSION_CURRENT"}, predicate=lambda m: m.seq == 2) is not None
    g.mav.mission_set_current_send(sid, 1, 4)
    assert g.recv({"MISSION_CURRENT"}, predicate=lambda m: m.seq == 4) is not None
    # clear everything
    g.mav.mission_clear_all_send(sid, 1, M.MAV_MISSION_TYPE_ALL)
    ack = g.recv({"MISSION_ACK"})
    assert ack.type == M.MAV_MISSION_ACCEPTED and ack.mission_type == M.MAV_MISSION_TYPE_ALL
    for kind in plans:
        assert g.download(kind) == []


def test_lost_items_are_re_requested_and_a_slow_gcs_is_not_timed_out_at_speed_20(mavquad_vehicle, gcs_factory):
    v = mavquad_vehicle(601, speed=20)
    sid = addressing(v.instance).sysid
    g = gcs_factory(v.instance)
    items = mission(sid, 8)
    # item 1 answered after 1.5 s of wall time: 30 s simulated at x20, far beyond a
    # 5 s timeout counted in simulated time
    ack, requests = g.upload(items, 0, drop_first={2, 5}, hold={1: 1.5})
    assert ack.type == M.MAV_MISSION_ACCEPTED, g.texts
    assert requests.count(2) >= 2 and requests.count(5) >= 2
    assert "Operation timeout" not in g.texts
    assert_same(items, g.download(0))


def test_a_second_gcs_is_turned_away_and_the_first_upload_goes_on(mavquad_vehicle, gcs_factory):
    v = mavquad_vehicle(602, speed=10)
    sid = addressing(v.instance).sysid
    a = gcs_factory(v.instance)
    b = gcs_factory(v.instance, sysid=254)
    items = mission(sid)
    a.mav.mission_count_send(sid, 1, len(items), 0)
    req = a.recv({"MISSION_REQUEST_INT"})
    assert req.seq == 0
    a.mav.send(items[0])
    assert a.recv({"MISSION_REQUEST_INT"}, predicate=lambda m: m.seq == 1) is not None
    b.mav.mission_count_send(sid, 1, 2, 0)
    nack = b.recv({"MISSION_ACK"}, predicate=lambda m: m.target_system == 254)
    assert nack.type == M.MAV_MISSION_ERROR
    assert b.recv({"STATUSTEXT"}, predicate=lambda m: "Busy" in m.text) is not None
    # A goes on from item 1
    for seq in range(1, len(items)):
        a.mav.send(items[seq])
        m = a.recv({"MISSION_REQUEST_INT", "MISSION_ACK"}, predicate=lambda m: m.get_type() == "MISSION_ACK"
                   or m.seq == seq + 1)
        assert m is not None
    assert m.get_type() == "MISSION_ACK" and m.type == M.MAV_MISSION_ACCEPTED
    assert_same(items, a.download(0))


def test_errors_keep_the_previous_plan(mavquad_vehicle, gcs_factory):
    v = mavquad_vehicle(603, speed=10)
    sid = addressing(v.instance).sysid
    g = gcs_factory(v.instance)
    good = mission(sid)
    assert g.upload(good, 0)[0].type == M.MAV_MISSION_ACCEPTED
    # too many
    g.mav.mission_count_send(sid, 1, 501, 0)
    assert g.recv({"MISSION_ACK"}).type == M.MAV_MISSION_NO_SPACE
    g.mav.mission_count_send(sid, 1, 33, 2)
    assert g.recv({"MISSION_ACK"}).type == M.MAV_MISSION_NO_SPACE
    # an unsupported frame in the middle of an upload
    bad = mission(sid)
    bad[2] = item(sid, 2, M.MAV_CMD_NAV_WAYPOINT, frame=M.MAV_FRAME_LOCAL_NED)
    assert g.upload(bad, 0)[0].type == M.MAV_MISSION_UNSUPPORTED_FRAME
    # a command PX4 does not store
    bad[2] = item(sid, 2, M.MAV_CMD_DO_FLIGHTTERMINATION, frame=M.MAV_FRAME_MISSION, p=(1.0, 0, 0, 0))
    assert g.upload(bad, 0)[0].type == M.MAV_MISSION_UNSUPPORTED
    # a latitude out of range
    bad[2] = item(sid, 2, M.MAV_CMD_NAV_WAYPOINT, lat=95.0)
    assert g.upload(bad, 0)[0].type == M.MAV_MISSION_INVALID_PARAM5_X
    assert_same(good, g.download(0))
