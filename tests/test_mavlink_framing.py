"""Our MAVLink 2 framing is pymavlink's, byte for byte.

For every message the vehicle sends, and for every other message class of the
dialect, random field values (zeros often, so truncation is exercised down to
an all-zero payload, plus NaN and infinities in floats) are framed by
:class:`~gcs_bridge.mavlink.framing.Framer` and by pymavlink's ``pack`` with
the same ids and consecutive sequence numbers, across the wrap at 255.
"""

from __future__ import annotations

import math
import random

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink.framing import Framer, truncate, wire_format
from gcs_bridge.mavlink.link import LinkPlan, UdpLink
from gcs_bridge.mavlink.signing import Signing

INT_RANGES = {
    "int8_t": (-(2**7), 2**7 - 1), "uint8_t": (0, 2**8 - 1),
    "int16_t": (-(2**15), 2**15 - 1), "uint16_t": (0, 2**16 - 1),
    "int32_t": (-(2**31), 2**31 - 1), "uint32_t": (0, 2**32 - 1),
    "int64_t": (-(2**63), 2**63 - 1), "uint64_t": (0, 2**64 - 1),
}

# What the vehicle sends (streams, answers, services); the test covers every class besides.
SENT_BY_THE_VEHICLE = (
    "HEARTBEAT", "SYS_STATUS", "ATTITUDE", "ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT",
    "GPS_RAW_INT", "BATTERY_STATUS", "EXTENDED_SYS_STATE", "HOME_POSITION", "VFR_HUD", "SERVO_OUTPUT_RAW",
    "ACTUATOR_OUTPUT_STATUS", "COMMAND_ACK", "STATUSTEXT", "PARAM_VALUE", "AUTOPILOT_VERSION", "MESSAGE_INTERVAL",
    "TIMESYNC", "MISSION_COUNT", "MISSION_ACK", "FILE_TRANSFER_PROTOCOL",
)


def random_value(rng: random.Random, kind: str, zero_often: bool):
    if zero_often and rng.random() < 0.4:
        return 0.0 if kind in ("float", "double") else 0
    if kind in ("float", "double"):
        roll = rng.random()
        if roll < 0.03:
            return rng.choice((math.nan, math.inf, -math.inf))
        return rng.choice((rng.gauss(0.0, 1.0), rng.gauss(0.0, 1e6), rng.uniform(-1e-30, 1e-30)))
    lo, hi = INT_RANGES[kind]
    return rng.choice((rng.randint(lo, hi), rng.randint(max(lo, -3), min(hi, 3))))


def random_message(rng: random.Random, cls: type[mavlink2.MAVLink_message]) -> mavlink2.MAVLink_message:
    """cls with random arguments (its constructor takes fieldnames, in that order)."""
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    zero_often = rng.random() < 0.5
    all_zero = rng.random() < 0.05
    args = []
    for name, kind in zip(cls.fieldnames, cls.fieldtypes):
        length = lengths[name]
        if kind == "char":
            n = rng.randint(0, length)
            text = bytes(rng.randint(1, 255) for _ in range(n))
            args.append(b"" if all_zero else text)
        elif length:
            args.append([0 if all_zero else random_value(rng, kind, zero_often) for _ in range(length)])
        else:
            args.append(0 if all_zero else random_value(rng, kind, zero_often))
    return cls(*args)


def pymavlink_frames(messages, sysid: int, compid: int, first_seq: int) -> list[bytes]:
    mav = mavlink2.MAVLink(None, sysid, compid)
    out = []
    for k, msg in enumerate(messages):
        mav.seq = (first_seq + k) % 256
        out.append(msg.pack(mav))
    return out


@pytest.mark.parametrize("name", SENT_BY_THE_VEHICLE)
def test_every_message_the_vehicle_sends_frames_as_pymavlink_packs_it(name):
    cls = mavlink2.mavlink_map[getattr(mavlink2, f"MAVLINK_MSG_ID_{name}")]
    rng = random.Random(name)
    messages = [random_message(rng, cls) for _ in range(300)]       # past a sequence wrap
    framer = Framer(sysid=42, compid=1, seq=200)
    ours = [framer.frame(m) for m in messages]
    assert ours == pymavlink_frames(messages, 42, 1, 200)
    assert framer.seq == (200 + 300) % 256
    assert any(len(f) < 12 + wire_format(cls).size for f in ours)   # truncation was exercised


def test_every_message_class_of_the_dialect_frames_as_pymavlink_packs_it():
    rng = random.Random(2024)
    framer = Framer(sysid=255, compid=190, seq=0)
    classes = sorted(mavlink2.mavlink_map.values(), key=lambda c: c.id)
    assert len(classes) > 200
    for cls in classes:
        messages = [random_message(rng, cls) for _ in range(12)]
        first = framer.seq
        assert [framer.frame(m) for m in messages] == pymavlink_frames(messages, 255, 190, first), cls.msgname


def test_an_all_zero_payload_keeps_one_byte_and_frames_decode():
    msg = mavlink2.MAVLink_attitude_message(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    frame = Framer(1, 1).frame(msg)
    assert frame[1] == 1 and len(frame) == 10 + 1 + 2
    assert frame == msg.pack(mavlink2.MAVLink(None, 1, 1))
    assert truncate(b"\x01\x00\x02\x00\x00") == b"\x01\x00\x02" and truncate(b"\x00\x00") == b"\x00"
    parser = mavlink2.MAVLink(None, 255, 190)
    (back,) = parser.parse_buffer(frame)
    assert back.get_type() == "ATTITUDE" and back.roll == 0.0


def test_a_link_frames_with_its_framer_and_signs_once_its_vehicle_has_a_key():
    signing = Signing(wall_clock=lambda: 1.7e9)
    link = UdpLink(LinkPlan("test", ("127.0.0.1", 0), None), sysid=9, signing=signing, link_id=1)
    try:
        hb = mavlink2.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)
        assert [link.pack(hb) for _ in range(3)] == pymavlink_frames([hb] * 3, 9, 1, 0)
        signing.setup(bytes(range(32)), 0)
        signed = link.pack(hb)
        assert signed[2] & mavlink2.MAVLINK_IFLAG_SIGNED and signed[4] == 3 and len(signed) == 21 + 13
        assert signed[-13] == 1                                        # the link's id
        assert link.framer.seq == 4 and link.pack(hb)[4] == 4          # one sequence, signed or not
    finally:
        link.close()
