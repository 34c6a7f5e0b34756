"""The MAVLink services without sockets: commands, parameters, offboard,
mission, FTP and the node that routes them. A fake vehicle records what it is
asked and answers as told; messages go through a real pack/parse round trip so
the tests see what a client would send."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink.node import MavlinkNode, OnLink, Peer
from gcs_bridge.mavlink.outbox import EVERYONE, RateLimitedNotice, StatusTextEncoder
from gcs_bridge.mavlink.telemetry import GCS_RATES_HZ, ONBOARD_RATES_HZ, TelemetryContext
from vehicle.interface import (
    Arm,
    CommandResult,
    Disarm,
    FlightMode,
    Land,
    Result,
    ReturnToLaunch,
    SetMode,
    SetpointCommand,
    SetpointFrame,
    Takeoff,
)
from vehicle.params import ParameterStore

SYSID = 3
CTX = TelemetryContext(sysid=SYSID, home_alt_m=488.0)
GCS = Peer("gcs", ("127.0.0.1", 14550))
API = Peer("api", ("127.0.0.1", 40000))
NAN = math.nan


class FakeVehicle:
    def __init__(self, snapshot) -> None:
        self.params = ParameterStore()
        self.submitted: list = []
        self.answer = CommandResult(Result.ACCEPTED)
        self._snapshot = snapshot

    def submit(self, command):
        self.submitted.append(command)
        return self.answer

    def snapshot(self):
        return self._snapshot


@pytest.fixture
def vehicle(make_snapshot):
    return FakeVehicle(make_snapshot(position_ned_m=(1.0, 2.0, -3.0)))


@pytest.fixture
def node(vehicle):
    return MavlinkNode(vehicle, CTX, {"gcs": GCS_RATES_HZ, "api": ONBOARD_RATES_HZ})


_client = mavlink2.MAVLink(None, 255, 190)


def wire(msg):
    """What the vehicle receives: the message packed by a client and parsed back."""
    frame = msg.pack(_client)
    parser = mavlink2.MAVLink(None, 0, 0)
    parser.robust_parsing = True
    out = parser.parse_char(frame)
    assert out is not None and out.get_type() == msg.get_type()
    return out


def command_long(cmd, *params, target=(SYSID, 1)):
    p = list(params) + [0.0] * (7 - len(params))
    return wire(mavlink2.MAVLink_command_long_message(target[0], target[1], cmd, 0, *p))


def kinds(out):
    return [o.message.get_type() for o in out]


def acks(out):
    return [o.message for o in out if o.message.get_type() == "COMMAND_ACK"]


def texts(out):
    """STATUSTEXT strings, chunked ones (same non-zero id) joined back together."""
    result, last_id = [], None
    for o in out:
        m = o.message
        if m.get_type() != "STATUSTEXT":
            continue
        if m.id != 0 and m.id == last_id:
            result[-1] += m.text
        else:
            result.append(m.text)
        last_id = m.id
    return result


# ---- commands ------------------------------------------------------------------


@pytest.mark.parametrize(
    "cmd, params, expected",
    [
        (400, (1,), Arm(force=False)),
        (400, (1, 21196), Arm(force=True)),
        (400, (0,), Disarm(force=False)),
        (400, (0, 21196), Disarm(force=True)),
        (22, (NAN,) * 7, Takeoff(None)),
        (22, (0, 0, 0, NAN, NAN, NAN, 498.0), Takeoff(10.0)),     # param7 AMSL, home at 488 m
        (21, (), Land()),
        (20, (), ReturnToLaunch()),
        (176, (1, 6, 0), SetMode(FlightMode.OFFBOARD)),
        (176, (mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | 128, 4, 3), SetMode(FlightMode.HOLD)),
        (176, (1, 4, 6), SetMode(FlightMode.LAND)),
        (176, (1, 3, 0), SetMode(FlightMode.POSCTL)),
    ],
)
def test_each_command_becomes_one_vehicle_command_and_one_ack(node, vehicle, cmd, params, expected):
    out = node.handle(command_long(cmd, *params), 1.0, GCS)
    assert vehicle.submitted == [expected]
    (ack,) = acks(out)
    assert (ack.command, ack.result) == (cmd, mavlink2.MAV_RESULT_ACCEPTED)
    assert (ack.target_system, ack.target_component) == (255, 190)    # addressed to the sender
    assert [o.to for o in out if o.message.get_type() == "COMMAND_ACK"] == [GCS]


def test_command_int_takeoff_relative_frame(node, vehicle):
    msg = wire(mavlink2.MAVLink_command_int_message(SYSID, 1, mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 22, 0, 0,
                                                    0, 0, 0, NAN, 0, 0, 7.5))
    out = node.handle(msg, 1.0, API)
    assert vehicle.submitted == [Takeoff(7.5)]
    assert [(a.command, a.result) for a in acks(out)] == [(22, 0)]


def test_vehicle_refusal_is_acked_with_its_result_and_reason(node, vehicle):
    vehicle.answer = CommandResult(Result.DENIED, "Arming denied: not landed")
    out = node.handle(command_long(400, 1), 1.0, GCS)
    assert [a.result for a in acks(out)] == [mavlink2.MAV_RESULT_DENIED]
    assert texts(out) == ["Arming denied: not landed"]
    assert [o.to for o in out if o.message.get_type() == "STATUSTEXT"] == [EVERYONE]


def test_unknown_command_is_unsupported(node, vehicle):
    out = node.handle(command_long(mavlink2.MAV_CMD_DO_FLIGHTTERMINATION, 1, 0, 0, NAN, 0, 0, 0), 1.0, GCS)
    assert [(a.command, a.result) for a in acks(out)] == [(mavlink2.MAV_CMD_DO_FLIGHTTERMINATION,
                                                            mavlink2.MAV_RESULT_UNSUPPORTED)]
    assert vehicle.submitted == []


def test_mode_we_do_not_fly_is_unsupported_with_a_reason(node, vehicle):
    out = node.handle(command_long(176, 1, 1, 0), 1.0, GCS)   # PX4 MANUAL
    assert [a.result for a in acks(out)] == [mavlink2.MAV_RESULT_UNSUPPORTED]
    assert texts(out) and vehicle.submitted == []


def test_commands_for_others_are_ignored_and_counted(node, vehicle):
    assert node.handle(command_long(400, 1, target=(SYSID + 1, 1)), 1.0, GCS) == []
    assert node.handle(command_long(400, 1, target=(SYSID, 100)), 1.0, GCS) == []
    assert node.commands.counters.wrong_target == 2 and vehicle.submitted == []
    out = node.handle(command_long(400, 1, target=(0, 0)), 1.0, GCS)     # broadcast: ours
    assert len(acks(out)) == 1


def test_set_mode_message_is_acked_as_do_set_mode(node, vehicle):
    msg = wire(mavlink2.MAVLink_set_mode_message(SYSID, mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                                 FlightMode.RTL.px4_custom_mode))
    out = node.handle(msg, 1.0, GCS)
    assert vehicle.submitted == [SetMode(FlightMode.RTL)]
    assert [(a.command, a.result) for a in acks(out)] == [(176, 0)]


def test_request_autopilot_version_message_then_ack(node):
    out = node.handle(command_long(512, 148), 1.0, API)
    assert kinds(out) == ["AUTOPILOT_VERSION", "COMMAND_ACK"]
    assert all(o.to == API for o in out)
    av = out[0].message
    for cap in ("MAVLINK2", "COMMAND_INT", "PARAM_FLOAT", "SET_POSITION_TARGET_LOCAL_NED", "MISSION_INT",
                "SET_ATTITUDE_TARGET", "FTP"):
        assert av.capabilities & getattr(mavlink2, f"MAV_PROTOCOL_CAPABILITY_{cap}")
    for cap in ("FLIGHT_TERMINATION",):
        assert not av.capabilities & getattr(mavlink2, f"MAV_PROTOCOL_CAPABILITY_{cap}")
    assert av.uid != 0
    out = node.handle(command_long(520, 1), 1.0, API)                    # legacy request
    assert kinds(out) == ["AUTOPILOT_VERSION", "COMMAND_ACK"]


def test_request_home_position_and_a_message_we_lack(node):
    out = node.handle(command_long(512, mavlink2.MAVLINK_MSG_ID_HOME_POSITION), 1.0, GCS)
    assert kinds(out) == ["HOME_POSITION", "COMMAND_ACK"] and out[0].message.altitude == 488000
    for lacking in (mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU, 396):   # 396 COMPONENT_INFORMATION_BASIC: not even in our dialect
        out = node.handle(command_long(512, lacking), 1.0, GCS)
        assert [(a.command, a.result) for a in acks(out)] == [(512, mavlink2.MAV_RESULT_UNSUPPORTED)] and len(out) == 1


def test_set_and_get_message_interval_apply_to_the_link_they_came_on(node):
    att = mavlink2.MAVLINK_MSG_ID_ATTITUDE
    out = node.handle(command_long(511, att, 10000), 2.0, GCS)             # 100 Hz
    assert [a.result for a in acks(out)] == [0]
    assert node.links["gcs"].streams.rate_hz("ATTITUDE") == 100.0
    assert node.links["api"].streams.rate_hz("ATTITUDE") == ONBOARD_RATES_HZ["ATTITUDE"]
    out = node.handle(command_long(510, att), 2.0, GCS)
    assert kinds(out) == ["MESSAGE_INTERVAL", "COMMAND_ACK"] and out[0].message.interval_us == 10000
    node.handle(command_long(511, att, -1), 2.0, GCS)
    assert node.links["gcs"].streams.rate_hz("ATTITUDE") == 0.0
    node.handle(command_long(511, att, 0), 2.0, GCS)
    assert node.links["gcs"].streams.rate_hz("ATTITUDE") == GCS_RATES_HZ["ATTITUDE"]
    out = node.handle(command_long(511, mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU, 10000), 2.0, GCS)
    assert [a.result for a in acks(out)] == [mavlink2.MAV_RESULT_UNSUPPORTED]


# ---- parameters ----------------------------------------------------------------


def run_timers(node, start_s, end_s, snapshot):
    out, t = [], start_s
    for _ in range(10000):
        d = node.deadline()
        if d is None or d > end_s:
            break
        t = max(t, d)
        out.extend(node.on_timer(t, snapshot))
    return out


def test_param_list_is_complete_consistent_and_paced(node, vehicle):
    for link in node.links.values():          # streams off: only parameters on the timer
        for name in list(link.streams.rates()):
            link.streams.set_interval(name, -1)
    first = node.handle(wire(mavlink2.MAVLink_param_request_list_message(SYSID, 1)), 1.0, GCS)
    assert 0 < len(first) <= 5                                           # one burst now
    rest = [o for o in run_timers(node, 1.0, 2.0, vehicle.snapshot())
            if o.message.get_type() == "PARAM_VALUE"]                  # (the events' 1 Hz sequence goes on)
    values = [o.message for o in first + rest]
    names = vehicle.params.names()
    assert [v.param_index for v in values] == list(range(len(names)))
    assert {v.param_count for v in values} == {len(names)}
    assert [v.param_id for v in values] == names
    assert {v.param_type for v in values} == {mavlink2.MAV_PARAM_TYPE_REAL32}
    assert all(o.to == GCS for o in first + rest)
    assert node.params.deadline() is None                                # done


def test_param_read_by_name_and_index(node, vehicle):
    names = vehicle.params.names()
    (out,) = node.handle(wire(mavlink2.MAVLink_param_request_read_message(SYSID, 1, b"COM_OF_LOSS_T", -1)), 1.0, GCS)
    assert out.message.param_id == "COM_OF_LOSS_T" and out.message.param_index == names.index("COM_OF_LOSS_T")
    (out,) = node.handle(wire(mavlink2.MAVLink_param_request_read_message(SYSID, 1, b"", 2)), 1.0, GCS)
    assert out.message.param_id == names[2] and out.message.param_count == len(names)
    out = node.handle(wire(mavlink2.MAVLink_param_request_read_message(SYSID, 1, b"NO_SUCH", -1)), 1.0, GCS)
    assert kinds(out) == ["STATUSTEXT"]


def test_param_set_accepted_goes_to_everyone(node, vehicle):
    (out,) = node.handle(wire(mavlink2.MAVLink_param_set_message(SYSID, 1, b"MIS_TAKEOFF_ALT", 5.0, 9)), 1.0, GCS)
    assert vehicle.params.get("MIS_TAKEOFF_ALT") == 5.0
    assert out.message.param_value == 5.0 and out.to is EVERYONE


def test_param_set_refused_answers_current_value_and_says_why(node, vehicle):
    out = node.handle(wire(mavlink2.MAVLink_param_set_message(SYSID, 1, b"MIS_TAKEOFF_ALT", 1000.0, 9)), 1.0, GCS)
    assert kinds(out)[0] == "PARAM_VALUE" and set(kinds(out)[1:]) == {"STATUSTEXT"}
    assert out[0].message.param_value == pytest.approx(2.5) and out[0].to == GCS
    (why,) = texts(out)
    assert "MIS_TAKEOFF_ALT" in why and "outside" in why
    assert vehicle.params.get("MIS_TAKEOFF_ALT") == 2.5
    out = node.handle(wire(mavlink2.MAVLink_param_set_message(SYSID, 1, b"MIS_TAKEOFF_ALT", NAN, 9)), 1.0, GCS)
    assert kinds(out)[0] == "PARAM_VALUE" and "finite" in texts(out)[0]


def test_param_set_of_a_float32_range_bound_is_accepted(node, vehicle):
    node.handle(wire(mavlink2.MAVLink_param_set_message(SYSID, 1, b"MQ_RP_POLE1", -0.01, 9)), 1.0, GCS)
    assert vehicle.params.get("MQ_RP_POLE1") == -0.01


# ---- offboard ------------------------------------------------------------------

IGNORE_POS, IGNORE_VEL, IGNORE_ACCEL, IGNORE_YAW, IGNORE_YAW_RATE = 0x7, 0x38, 0x1C0, 0x400, 0x800
VEL_ONLY = IGNORE_POS | IGNORE_ACCEL | IGNORE_YAW_RATE      # MAVSDK's set_velocity_ned: velocity + yaw
POS_ONLY = IGNORE_VEL | IGNORE_ACCEL | IGNORE_YAW_RATE      # MAVSDK's set_position_ned: position + yaw


def local_ned(mask, frame=mavlink2.MAV_FRAME_LOCAL_NED, pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), yaw=0.0,
              yaw_rate=0.0, target=SYSID):
    return wire(mavlink2.MAVLink_set_position_target_local_ned_message(
        0, target, 1, frame, mask, *pos, *vel, 0.0, 0.0, 0.0, yaw, yaw_rate))


def test_velocity_setpoint_honours_type_mask(node, vehicle):
    assert node.handle(local_ned(VEL_ONLY, vel=(1.0, 0.0, 0.0), yaw=0.5), 1.0, API) == []
    (cmd,) = vehicle.submitted
    sp = cmd.setpoint
    assert isinstance(cmd, SetpointCommand) and sp.frame is SetpointFrame.LOCAL_NED
    assert sp.position_m == (None, None, None) and sp.velocity_mps == (1.0, 0.0, 0.0)
    assert sp.yaw_rad == 0.5 and sp.yaw_rate_radps is None


def test_position_setpoint_and_partial_axes(node, vehicle):
    node.handle(local_ned(POS_ONLY, pos=(5.0, -2.0, -10.0), yaw=1.0), 1.0, API)
    node.handle(local_ned(0b1111_1111_1011, pos=(0.0, 0.0, -4.0)), 1.0, API)   # z only
    a, b = (c.setpoint for c in vehicle.submitted)
    assert a.position_m == (5.0, -2.0, -10.0) and a.velocity_mps == (None, None, None) and a.yaw_rad == 1.0
    assert b.position_m == (None, None, -4.0) and b.yaw_rad is None and b.yaw_rate_radps is None


def test_body_and_offset_frames(node, vehicle):
    node.handle(local_ned(VEL_ONLY | 0x400, frame=mavlink2.MAV_FRAME_BODY_NED, vel=(1.0, 0.0, 0.0)), 1.0, API)
    node.handle(local_ned(POS_ONLY | 0x400, frame=mavlink2.MAV_FRAME_BODY_OFFSET_NED, pos=(2.0, 0.0, 0.0)), 1.0, API)
    node.handle(local_ned(POS_ONLY | 0x400, frame=mavlink2.MAV_FRAME_LOCAL_OFFSET_NED, pos=(1.0, 1.0, -1.0)), 1.0, API)
    a, b, c = (cmd.setpoint for cmd in vehicle.submitted)
    assert a.frame is SetpointFrame.BODY_NED and a.velocity_mps == (1.0, 0.0, 0.0)
    assert b.frame is SetpointFrame.BODY_NED and b.position_m == (2.0, 0.0, 0.0)
    assert c.frame is SetpointFrame.LOCAL_NED and c.position_m == (2.0, 3.0, -4.0)   # current (1, 2, -3) + offset


def test_acceleration_fields_are_ignored(node, vehicle):
    node.handle(local_ned(VEL_ONLY & ~0b1_1100_0000, vel=(0.5, 0.0, 0.0)), 1.0, API)   # accel bits "used"
    (cmd,) = vehicle.submitted
    assert cmd.setpoint.velocity_mps == (0.5, 0.0, 0.0)


@pytest.mark.parametrize(
    "msg_kwargs, why",
    [
        (dict(mask=0b1111_1111_1111), "type_mask"),                                   # everything ignored
        (dict(mask=IGNORE_POS | IGNORE_VEL | IGNORE_YAW | IGNORE_YAW_RATE), "type_mask"),  # acceleration only
        (dict(mask=VEL_ONLY, frame=mavlink2.MAV_FRAME_LOCAL_ENU), "frame 4"),
        (dict(mask=VEL_ONLY, frame=mavlink2.MAV_FRAME_BODY_FRD), "frame 12"),
    ],
)
def test_bad_setpoints_are_rejected_with_a_reason(node, vehicle, msg_kwargs, why):
    out = node.handle(local_ned(**msg_kwargs), 1.0, API)
    assert vehicle.submitted == []
    assert node.offboard.counters.rejected == 1
    (text,) = texts(out)
    assert why in text


@pytest.mark.parametrize(
    "msg_kwargs, why",
    [
        (dict(mask=VEL_ONLY, vel=(NAN, 0.0, 0.0)), "vx is not a finite number (nan)"),
        (dict(mask=POS_ONLY, pos=(0.0, math.inf, -2.0)), "y is not a finite number (inf)"),
        (dict(mask=VEL_ONLY, yaw=NAN), "yaw is not a finite number (nan)"),
    ],
)
def test_nan_and_inf_are_refused_by_the_vehicle_counted_and_reported(msg_kwargs, why):
    """One rule for every bridge: the vehicle refuses non-finite values and counts them."""
    from vehicle.sim import Vehicle

    real = Vehicle()
    node = MavlinkNode(real, CTX, {"gcs": GCS_RATES_HZ, "api": ONBOARD_RATES_HZ})
    out = node.handle(local_ned(**msg_kwargs), 1.0, API)
    assert node.offboard.counters.rejected == 1 and node.offboard.counters.accepted == 0
    assert real.snapshot().counters.setpoints_rejected == 1
    assert real.modes.active_setpoint is None
    (text,) = texts(out)
    assert why in text


def test_nan_in_an_ignored_field_is_fine(node, vehicle):
    node.handle(local_ned(VEL_ONLY, pos=(NAN, NAN, NAN), vel=(1.0, 0.0, 0.0)), 1.0, API)
    assert len(vehicle.submitted) == 1


def test_vehicle_limit_refusal_is_forwarded(node, vehicle):
    vehicle.answer = CommandResult(Result.DENIED, "vx 30 m/s above MPC_XY_VEL_MAX 12")
    out = node.handle(local_ned(VEL_ONLY, vel=(30.0, 0.0, 0.0)), 1.0, API)
    assert texts(out) == ["Setpoint rejected: vx 30 m/s above MPC_XY_VEL_MAX 12"]


def test_setpoints_for_another_system_are_ignored(node, vehicle):
    assert node.handle(local_ned(VEL_ONLY, target=SYSID + 1), 1.0, API) == []
    assert vehicle.submitted == [] and node.offboard.counters.wrong_target == 1


def test_a_flood_of_bad_setpoints_gives_one_text_per_second_with_a_count(node, vehicle, make_snapshot):
    vehicle.answer = CommandResult(Result.DENIED, "setpoint rejected: vx is not a finite number (nan)")
    sent = []
    for i in range(1000):                       # 1000 bad setpoints within 0.5 s, each refused by the vehicle
        sent += texts(node.handle(local_ned(VEL_ONLY, vel=(NAN, 0, 0)), 1.0 + i * 0.0005, API))
    assert len(sent) == 1
    assert node.offboard.counters.rejected == 1000
    for link in node.links.values():
        for name in list(link.streams.rates()):
            link.streams.set_interval(name, -1)
    summary = texts(run_timers(node, 1.5, 3.0, make_snapshot()))
    assert len(summary) == 1 and summary[0].startswith("999 more setpoints rejected")


def test_global_int_setpoint_projects_around_home(node, vehicle):
    lat = 473986413            # 100 m north of PX4 SITL's home on PX4's projection (test_geodesy's point)
    msg = wire(mavlink2.MAVLink_set_position_target_global_int_message(
        0, SYSID, 1, mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, POS_ONLY | 0x400,
        lat, int(round(CTX.home_lon_deg * 1e7)), 15.0, 0, 0, 0, 0, 0, 0, 0, 0))
    node.handle(msg, 1.0, API)
    (cmd,) = vehicle.submitted
    north, east, down = cmd.setpoint.position_m
    assert north == pytest.approx(100.0, abs=0.02) and east == pytest.approx(0.0, abs=0.02) and down == -15.0


# ---- mission and FTP -----------------------------------------------------------


@pytest.mark.parametrize("mission_type", [0, 1, 2])
def test_mission_list_is_empty_for_each_type(node, mission_type):
    (out,) = node.handle(wire(mavlink2.MAVLink_mission_request_list_message(SYSID, 1, mission_type)), 1.0, GCS)
    m = out.message
    assert m.get_type() == "MISSION_COUNT" and m.count == 0 and m.mission_type == mission_type
    assert (m.target_system, m.target_component) == (255, 190) and out.to == GCS


def test_ftp_open_gets_a_nak_file_not_found(node):
    payload = bytearray(251)
    payload[0:2] = (7).to_bytes(2, "little")        # seq
    payload[3] = 4                                  # OpenFileRO
    path = b"@PARAM/param.pck"
    payload[4] = len(path)
    payload[12:12 + len(path)] = path
    (out,) = node.handle(wire(mavlink2.MAVLink_file_transfer_protocol_message(0, SYSID, 1, list(payload))), 1.0, GCS)
    reply = bytes(out.message.payload)
    assert int.from_bytes(reply[0:2], "little") == 8      # seq + 1
    assert reply[3] == 129 and reply[5] == 4 and reply[4] == 1 and reply[12] == 10   # NAK, req opcode, FileNotFound


# ---- node routing, streams, bad input ------------------------------------------


def test_streams_go_to_their_link_from_one_snapshot(node, make_snapshot):
    out = [o for o in node.on_timer(0.0, make_snapshot(time_s=0.0)) if o.to is not EVERYONE]   # (events: all links)
    links = {o.to for o in out}
    assert links == {OnLink("gcs"), OnLink("api")}
    per_link = {name: [o.message.get_type() for o in out if o.to == OnLink(name)] for name in ("gcs", "api")}
    assert per_link["gcs"][0] == "HEARTBEAT" and "ATTITUDE" in per_link["api"]


def test_bad_and_unknown_frames_are_counted_and_reported_in_sys_status(node, make_snapshot):
    bad = mavlink2.MAVLink_bad_data(b"\xfd\x01", "invalid MAVLink CRC")
    unknown = mavlink2.MAVLink_unknown(4242, b"\xfd")
    assert node.handle(bad, 1.0, GCS) == [] and node.handle(unknown, 1.0, GCS) == []
    node.note_bad_frames(2)
    node.handle(wire(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)), 1.0, GCS)
    assert node.counters.errors == 4 and node.counters.received == 1
    st = node.links["gcs"].encode_now("SYS_STATUS")
    assert st.errors_comm == 4 and st.drop_rate_comm == 8000


def test_timesync_is_answered_in_simulated_time(node):
    (out,) = node.handle(wire(mavlink2.MAVLink_timesync_message(0, 123456)), 2.5, API)
    assert out.message.tc1 == 2_500_000_000 and out.message.ts1 == 123456 and out.to == API


def test_statustext_chunks_long_texts():
    enc = StatusTextEncoder()
    (short,) = enc.encode(6, "hello")
    assert short.id == 0
    chunks = enc.encode(6, "x" * 120)
    assert [c.chunk_seq for c in chunks] == [0, 1, 2] and len({c.id for c in chunks}) == 1 and chunks[0].id != 0


def test_statustext_of_a_multiple_of_50_bytes_ends_with_a_nul_chunk():
    """A receiver (MAVSDK) emits a chunked text at the first chunk holding a NUL;
    100 bytes in two full chunks would never be shown."""
    enc = StatusTextEncoder()
    chunks = [wire(c) for c in enc.encode(6, "y" * 100)]
    assert [c.chunk_seq for c in chunks] == [0, 1, 2] and len({c.id for c in chunks}) == 1
    assert [len(c.text) for c in chunks] == [50, 50, 0]
    assert "".join(c.text for c in chunks) == "y" * 100
    (single,) = enc.encode(6, "z" * 50)             # exactly one chunk: id 0 needs no terminator
    assert single.id == 0


def test_rate_limited_notice_summarises_on_its_timer():
    n = RateLimitedNotice(StatusTextEncoder(), interval_s=1.0, what="things rejected")
    assert len(n.offer(4, "bad 1", 0.0)) == 1
    assert n.offer(4, "bad 2", 0.1) == [] and n.offer(4, "bad 3", 0.2) == []
    assert n.deadline() == 1.0 and n.on_timer(0.9) == []
    (summary,) = n.on_timer(1.0)
    assert summary.message.text.startswith("2 more things rejected; last: bad 3")
    assert n.deadline() is None
