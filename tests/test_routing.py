"""Frames for other systems are dropped before any decode, by their target byte.

Golden frames are built by pymavlink (MAVLink 1 and 2, truncated, signed); the
offset table is checked against mavgen's own (what the C library's message
entries hold), computed by pymavlink's generator from the dialect's XML."""

from __future__ import annotations

import os
import socket

import pymavlink
import pytest
from pymavlink.dialects.v10 import common as mavlink1
from pymavlink.dialects.v20 import common as mavlink2
from pymavlink.generator import mavparse

from gcs_bridge.mavlink.intake import DropReason, sort_frames
from gcs_bridge.mavlink.layout import addressing
from gcs_bridge.mavlink.link import MavlinkBridge, default_link_plans
from gcs_bridge.mavlink.routing import TARGET_SYSTEM_OFFSET
from gcs_bridge.mavlink.telemetry import TelemetryContext
from vehicle.sim import Vehicle

M = mavlink2

# (message, payload offset of its target system) with target system 7
GOLDEN = [
    (M.MAVLink_command_long_message(7, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0), 30),
    (M.MAVLink_command_int_message(7, 1, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_DO_REPOSITION, 0, 0, -1, 0, 0, 0,
                                   473977420, 85455940, 500.0), 30),
    (M.MAVLink_set_position_target_local_ned_message(0, 7, 1, M.MAV_FRAME_LOCAL_NED, 0b110111111000,
                                                     1, 2, -3, 0, 0, 0, 0, 0, 0, 0, 0), 50),
    (M.MAVLink_param_set_message(7, 1, b"MPC_XY_VEL_MAX", 5.0, M.MAV_PARAM_TYPE_REAL32), 4),
    (M.MAVLink_mission_item_int_message(7, 1, 0, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT,
                                        0, 1, 0, 0, 0, 0, 473977420, 85455940, 10.0, 0), 32),
    (M.MAVLink_mission_count_message(7, 1, 3, 0), 2),
    (M.MAVLink_param_request_list_message(7, 1), 0),
    (M.MAVLink_set_mode_message(7, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0x40000), 4),
    (M.MAVLink_file_transfer_protocol_message(0, 7, 1, bytes(251)), 1),
    (M.MAVLink_manual_control_message(7, 0, 0, 500, 0, 0), 10),     # "target", not "target_system"
]


def sort_for(data: bytes, sysid: int) -> tuple[bytes, list[int]]:
    """What the intake's sort keeps of one datagram for ``sysid`` (the kept frames
    back to back) and its drop counts by DropReason."""
    drops = [0] * len(DropReason)
    spans = sort_frames(data, len(data), sysid, drops)
    return b"".join(data[a:b] for a, b in spans), drops


def only(reason: DropReason, n: int) -> list[int]:
    drops = [0] * len(DropReason)
    drops[reason] = n
    return drops


NONE = [0] * len(DropReason)


def frame(msg, sysid: int = 255, *, signed: bool = False, v1: bool = False) -> bytes:
    dialect = mavlink1 if v1 else mavlink2
    mav = dialect.MAVLink(None, sysid, 190)
    if signed:
        mav.signing.secret_key = bytes(range(32))
        mav.signing.link_id = 3
        mav.signing.sign_outgoing = True
    return msg.pack(mav)


def test_offsets_are_mavgens_target_system_offsets():
    xml = os.path.join(os.path.dirname(pymavlink.__file__), "dialects", "v20", "common.xml")
    parsed = mavparse.MAVXML(xml, mavparse.PROTOCOL_2_0)
    expected = {m.id: m.target_system_ofs for m in parsed.message
                if m.message_flags & mavparse.FLAG_HAVE_TARGET_SYSTEM}
    assert expected and {k: TARGET_SYSTEM_OFFSET[k] for k in expected} == expected
    assert set(TARGET_SYSTEM_OFFSET) - set(expected) <= set(M.mavlink_map) - {m.id for m in parsed.message}


@pytest.mark.parametrize("msg, offset", GOLDEN, ids=[m.get_type() for m, _ in GOLDEN])
def test_golden_frames_give_their_target(msg, offset):
    assert TARGET_SYSTEM_OFFSET[msg.id] == offset
    data = frame(msg)
    assert data[10 + offset] == 7                   # the byte the table points at
    signed = frame(msg, signed=True)
    assert len(signed) == len(data) + 13
    for d in (data, signed):                        # the intake's sort reads the same byte
        assert sort_for(d, 7) == (d, NONE) and sort_for(d, 1) == (b"", only(DropReason.FOREIGN, 1))


def test_mavlink1_frames_give_their_target():
    for msg in (mavlink1.MAVLink_command_long_message(7, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0),
                mavlink1.MAVLink_param_set_message(7, 1, b"MPC_XY_VEL_MAX", 5.0, 9)):
        data = frame(msg, v1=True)
        assert data[0] == 0xFE
        assert sort_for(data, 7) == (data, NONE) and sort_for(data, 1) == (b"", only(DropReason.FOREIGN, 1))


def test_truncated_trailing_zeros_are_a_broadcast():
    data = frame(M.MAVLink_command_long_message(0, 0, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    assert data[1] == 30                            # payload cut before target_system (offset 30)
    assert sort_for(data, 1) == (data, NONE)


def test_messages_without_a_target_pass():
    hb = frame(M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
    assert sort_for(hb, 1) == (hb, NONE)


def test_several_frames_per_datagram_keep_ours_and_the_broadcasts_in_order():
    ours = frame(M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    theirs = frame(M.MAVLink_command_long_message(7, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0), signed=True)
    broadcast = frame(M.MAVLink_param_request_list_message(0, 0))
    hb = frame(M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
    other_param = frame(M.MAVLink_param_set_message(9, 1, b"X", 1.0, 9))
    kept, drops = sort_for(hb + theirs + ours + other_param + broadcast, 1)
    assert drops == only(DropReason.FOREIGN, 2) and kept == hb + ours + broadcast
    parser = M.MAVLink(None, 0, 0)
    assert [m.get_type() for m in parser.parse_buffer(kept)] == ["HEARTBEAT", "COMMAND_LONG", "PARAM_REQUEST_LIST"]


def test_junk_and_a_cut_tail_are_counted_apart_from_the_foreign_frames():
    theirs = frame(M.MAVLink_command_long_message(7, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    junk = b"\x00\x01garbage"
    both = only(DropReason.FOREIGN, 1)
    both[DropReason.BAD_MAGIC] = 1
    assert sort_for(junk + theirs, 1) == (b"", both)           # the sort resyncs onto the frame after junk
    assert sort_for(junk + theirs, 7) == (theirs, only(DropReason.BAD_MAGIC, 1))
    both = only(DropReason.FOREIGN, 1)
    both[DropReason.BAD_LENGTH] = 1
    assert sort_for(theirs + theirs[:12], 1) == (b"", both)     # a truncated tail is bad, not left for later
    assert sort_for(theirs, 7) == (theirs, NONE)
    assert sort_for(b"", 1) == (b"", NONE)


def test_a_frame_for_another_sysid_at_vehicle_0s_port_is_dropped_undecoded_and_counted():
    a = addressing(0)
    vehicle = Vehicle()
    bridge = MavlinkBridge.open(vehicle, TelemetryContext(sysid=a.sysid, instance=0), default_link_plans(0))
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.bind(("127.0.0.1", 0))
    client.settimeout(0.01)
    gcs = bridge.links["gcs"]
    try:
        def command(target: int, cmd: int) -> bytes:
            return frame(M.MAVLink_command_long_message(target, 1, cmd, 0, M.MAVLINK_MSG_ID_HOME_POSITION,
                                                        0, 0, 0, 0, 0, 0))

        client.sendto(command(7, M.MAV_CMD_REQUEST_MESSAGE), ("127.0.0.1", a.gcs_bind))
        for _ in range(200):                        # bounded wait for the datagram to land
            if bridge.poll(vehicle, 0.01):
                break
        assert gcs.counters.datagrams_in == 1 and gcs.counters.foreign_in == 1
        assert gcs.counters.datagrams_decoded == 0 and gcs.counters.frames_in == 0   # the parser never saw it
        assert bridge.node.counters.received == 0 and bridge.node.comm_stats().errors_comm == 0
        assert gcs.peers == {}                      # a sender of only foreign frames is no peer
        assert "foreign=1 " in bridge.summary()

        # ours and a broadcast pass; both are answered, in order, and nothing else is
        client.sendto(command(1, M.MAV_CMD_REQUEST_MESSAGE) + command(0, M.MAV_CMD_REQUEST_MESSAGE),
                      ("127.0.0.1", a.gcs_bind))
        acks = []
        parser = M.MAVLink(None, 0, 0)
        for _ in range(300):
            bridge.poll(vehicle, 0.0)
            try:
                data, _ = client.recvfrom(4096)
            except TimeoutError:
                continue
            acks += [m for m in parser.parse_buffer(data) or [] if m.get_type() == "COMMAND_ACK"]
            if len(acks) == 2:
                break
        assert [m.result for m in acks] == [M.MAV_RESULT_ACCEPTED] * 2
        assert gcs.counters.frames_in == 2 and gcs.counters.foreign_in == 1
    finally:
        client.close()
        bridge.close()
