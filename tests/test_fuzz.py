"""Fuzz: any bytes at the sort, any field values at every service, never raise
and are always counted (hypothesis).

Two levels. Bytes: whatever a datagram holds, the intake's sort never raises,
what it keeps are whole frames of ours that pymavlink decodes, and a datagram
that yields nothing is counted under some reason. Messages: every message a
service takes (commands with every command we answer, SET_MESSAGE_INTERVAL,
parameters, mission, FTP, offboard, manual control, TIMESYNC, and any other
message of the dialect), built from any payload bytes -- so every float may be
NaN, an infinity or huge, every integer any value, every string any bytes --
reaches a real vehicle's node with a valid CRC. The node never raises, counts
it, answers with messages that frame, and its timers keep running.
"""

from __future__ import annotations

import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as M

from gcs_bridge.mavlink.framing import Framer
from gcs_bridge.mavlink.intake import DropReason, Intake, sort_frames
from gcs_bridge.mavlink.link import MavlinkBridge, default_link_plans
from gcs_bridge.mavlink.mission import HANDLED as MISSION_MESSAGES
from gcs_bridge.mavlink.node import MavlinkNode, Peer
from gcs_bridge.mavlink.routing import TARGET_SYSTEM_OFFSET
from gcs_bridge.mavlink.telemetry import GCS_RATES_HZ, ONBOARD_RATES_HZ, TelemetryContext
from vehicle.sim import Vehicle

SYSID = 1
FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                         HealthCheck.function_scoped_fixture])
CLIENT = Framer(255, 190)
ANY_CLASS = sorted(M.mavlink_map.values(), key=lambda c: c.id)


def payload_frame(cls, payload: bytes, seq: int = 0) -> bytes:
    """A frame of message ``cls`` with these payload bytes (padded or cut to its
    size) and a valid CRC: any bit pattern of its fields."""
    size = cls.unpacker.size
    payload = (payload + bytes(size))[:size]
    CLIENT.seq = seq
    return CLIENT.frame_payload(cls.id, bytes([cls.crc_extra]), payload)


def with_target(cls, payload: bytes, target: int) -> bytes:
    ofs = TARGET_SYSTEM_OFFSET.get(cls.id)
    if ofs is None or ofs >= len(payload):
        return payload
    return payload[:ofs] + bytes([target]) + payload[ofs + 1:]


# ---- bytes --------------------------------------------------------------------


@FUZZ
@given(st.binary(max_size=600))
def test_any_bytes_never_raise_and_what_is_kept_decodes(data):
    drops = [0] * len(DropReason)
    spans = sort_frames(data, len(data), SYSID, drops)
    end = 0
    parser = M.MAVLink(None, 0, 0)
    for start, stop in spans:
        assert end <= start < stop <= len(data)
        end = stop
        msg = parser.decode(bytearray(data[start:stop]))          # raises if the sort kept a bad frame
        assert msg.get_type() != "BAD_DATA"
    if data and not spans:
        assert sum(drops) >= 1


frames_of_any_message = st.builds(
    lambda cls, payload, target: payload_frame(cls, with_target(cls, payload, target)),
    st.sampled_from(ANY_CLASS), st.binary(max_size=255), st.sampled_from([0, SYSID, 7]))


@FUZZ
@given(st.lists(frames_of_any_message, min_size=1, max_size=6), st.integers(0, 5), st.binary(max_size=30))
def test_mutated_datagrams_of_valid_frames_are_sorted_and_counted(frames, cut, junk):
    """Valid frames, then junk or a cut tail: each frame is kept or counted, never both,
    and whatever follows is counted."""
    data = b"".join(frames)
    drops = [0] * len(DropReason)
    spans = sort_frames(data, len(data), SYSID, drops)
    assert len(spans) + drops[DropReason.FOREIGN] == len(frames) and sum(drops) == drops[DropReason.FOREIGN]
    foreign = drops[DropReason.FOREIGN]
    tail = data + junk if cut == 0 else data[:-cut]
    drops = [0] * len(DropReason)
    spans = sort_frames(tail, len(tail), SYSID, drops)
    if cut:                                      # the last frame is cut short: only it is lost, as bad length
        assert len(spans) + drops[DropReason.FOREIGN] == len(frames) - 1 and drops[DropReason.BAD_LENGTH] == 1
    else:                                        # junk after whole frames: they all pass, the junk is counted
        assert len(spans) + foreign == len(frames)
        assert (sum(drops) - foreign >= 1) == bool(junk)


@FUZZ
@given(st.lists(st.tuples(st.integers(0, 3), st.one_of(frames_of_any_message, st.binary(max_size=80))),
                max_size=60), st.integers(1, 8))
def test_the_intake_never_serves_more_than_its_budget_nor_loses_count(arrivals, budget):
    intake = Intake(SYSID, frames_per_period=budget, per_peer=5, max_peers=3)
    for peer, data in arrivals:
        intake.sort(data, len(data), ("127.0.0.1", 50000 + peer))
    queued = sum(s.queued for s in intake.peers.values())
    served = intake.serve(0.0)
    assert len(served) <= budget and len(served) + intake.waiting == queued
    assert sum(s.datagrams for s in intake.peers.values()) == len(arrivals)


# ---- every service, any field values ------------------------------------------


@pytest.fixture(scope="module")
def vehicle_node():
    vehicle = Vehicle()
    ctx = TelemetryContext(sysid=SYSID)
    return vehicle, MavlinkNode(vehicle, ctx, {"gcs": GCS_RATES_HZ, "api": ONBOARD_RATES_HZ})


SERVICE_MESSAGES = sorted(
    {"COMMAND_LONG", "COMMAND_INT", "SET_MODE", "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET",
     "FILE_TRANSFER_PROTOCOL", "SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT",
     "SET_ATTITUDE_TARGET", "MANUAL_CONTROL", "TIMESYNC", "HEARTBEAT", "REQUEST_DATA_STREAM", "SETUP_SIGNING"} | MISSION_MESSAGES)
SERVICE_CLASSES = [M.mavlink_map[getattr(M, f"MAVLINK_MSG_ID_{name}")] for name in SERVICE_MESSAGES]


def decode(frame: bytes):
    msg = M.MAVLink(None, 0, 0).decode(bytearray(frame))
    assert msg.get_type() != "BAD_DATA"
    return msg


def _check_handled(vehicle_node, msg, now_s: float) -> None:
    vehicle, node = vehicle_node
    before = node.counters.received
    out = node.handle(msg, now_s, Peer("gcs", ("127.0.0.1", 14550)))
    assert node.counters.received == before + 1                       # counted
    framer = Framer(SYSID, 1)
    for item in out:                                                   # every answer frames
        framer.frame(item.message)
    for item in node.on_timer(now_s + 0.01, vehicle.snapshot()):       # and the timers keep running
        framer.frame(item.message)


@FUZZ
@given(st.sampled_from(SERVICE_CLASSES), st.binary(max_size=255), st.sampled_from([0, SYSID]),
       st.floats(0.0, 1e5))
def test_every_service_takes_any_field_values(vehicle_node, cls, payload, target, now_s):
    _check_handled(vehicle_node, decode(payload_frame(cls, with_target(cls, payload, target))), now_s)


@FUZZ
@given(st.sampled_from(ANY_CLASS), st.binary(max_size=255), st.floats(0.0, 1e5))
def test_any_message_of_the_dialect_is_counted_and_never_raises(vehicle_node, cls, payload, now_s):
    _check_handled(vehicle_node, decode(payload_frame(cls, payload)), now_s)


def _known_commands(node: MavlinkNode) -> list[int]:
    return sorted(node.commands._handlers) + [M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_CMD_REQUEST_MESSAGE, 65535]


floats = st.floats(allow_nan=True, allow_infinity=True, width=32)


@FUZZ
@given(st.data(), st.lists(floats, min_size=7, max_size=7), st.integers(0, 255), st.floats(0.0, 1e5))
def test_every_command_we_answer_takes_any_parameters_and_is_acked_once(vehicle_node, data, params, confirmation,
                                                                       now_s):
    vehicle, node = vehicle_node
    command = data.draw(st.sampled_from(_known_commands(node)))
    msg = decode(CLIENT.frame(M.MAVLink_command_long_message(SYSID, 1, command, confirmation, *params)))
    out = node.handle(msg, now_s, Peer("gcs", ("127.0.0.1", 14550)))
    acks = [o.message for o in out if o.message.get_type() == "COMMAND_ACK"]
    assert len(acks) == 1 and acks[0].command == command
    x, y = (int(v) if math.isfinite(v) and abs(v) < 2**31 else 0 for v in params[4:6])
    msg = decode(CLIENT.frame(M.MAVLink_command_int_message(SYSID, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                                            command, 0, 0, *params[:4], x, y, params[6])))
    out = node.handle(msg, now_s, Peer("api", ("127.0.0.1", 14540)))
    assert len([o for o in out if o.message.get_type() == "COMMAND_ACK"]) == 1


@FUZZ
@given(st.data(), floats, st.integers(0, 255), st.floats(0.0, 1e5))
def test_param_set_of_any_value_and_type_never_raises(vehicle_node, data, value, param_type, now_s):
    vehicle, node = vehicle_node
    names = sorted(vehicle.params.names()) if hasattr(vehicle.params, "names") else []
    name = data.draw(st.sampled_from(names) if names else st.text(max_size=16))
    raw = data.draw(st.one_of(st.just(name.encode()), st.binary(max_size=16)))
    msg = decode(CLIENT.frame(M.MAVLink_param_set_message(SYSID, 1, raw, value, param_type)))
    _check_handled(vehicle_node, msg, now_s)


@FUZZ
@given(st.lists(st.tuples(st.sampled_from(sorted(MISSION_MESSAGES)), st.integers(0, 4), st.binary(max_size=60)),
                min_size=1, max_size=12))
def test_a_random_mission_conversation_never_raises(vehicle_node, steps):
    """Mission messages with small counts and sequence numbers, so the protocol
    actually moves (upload, download, acks, clears) on random content."""
    for k, (name, seq, payload) in enumerate(steps):
        cls = M.mavlink_map[getattr(M, f"MAVLINK_MSG_ID_{name}")]
        msg = decode(payload_frame(cls, with_target(cls, payload, SYSID)))
        for field in ("seq", "count"):
            if hasattr(msg, field):
                setattr(msg, field, seq)
        if hasattr(msg, "target_component"):
            msg.target_component = 1
        _check_handled(vehicle_node, msg, 10.0 + 0.1 * k)


@FUZZ
@given(st.integers(0, 255), st.binary(max_size=251), st.floats(0.0, 1e5))
def test_ftp_takes_any_opcode_and_payload(vehicle_node, opcode, payload, now_s):
    body = bytearray((payload + bytes(251))[:251])
    body[3] = opcode                                     # FTP header: seq(2) session(1) opcode(1) ...
    msg = decode(CLIENT.frame(M.MAVLink_file_transfer_protocol_message(0, SYSID, 1, list(body))))
    _check_handled(vehicle_node, msg, now_s)


# ---- the same through real sockets -----------------------------------------


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.one_of(frames_of_any_message, st.binary(min_size=1, max_size=300)), min_size=1, max_size=20))
def test_any_datagrams_through_a_real_bridge_are_counted(datagrams):
    import socket

    vehicle = Vehicle()
    bridge = MavlinkBridge.open(vehicle, TelemetryContext(sysid=SYSID, instance=31), default_link_plans(31),
                                work_clock=None)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        gcs = bridge.links["gcs"]
        for d in datagrams:
            sender.sendto(d, gcs.bound)
        for _ in range(20):                               # bounded: loopback has delivered them already
            if gcs.counters.datagrams_in >= len(datagrams) or not bridge.poll(vehicle, 0.05):
                break
        for _ in range(20):                               # serve what waits, period after period
            if not gcs.intake.has_waiting():
                break
            while vehicle.time_s + 1e-12 < bridge.deadline():
                vehicle.step()
            bridge.on_timer(vehicle)
        assert gcs.counters.datagrams_in == len(datagrams)
        drops = gcs.intake.drops
        handled = gcs.counters.frames_in
        assert handled + sum(drops.counts) >= len(datagrams)   # every datagram left a count somewhere
        assert handled == bridge.node.counters.received
    finally:
        sender.close()
        bridge.close()
