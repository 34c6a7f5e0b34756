"""The swarm's batch framing gives pymavlink's bytes.

* Vectorized framing (truncation, header, CRC across rows) equals pymavlink's
  ``pack()`` for every message class of the dialect.
* Payload rows packed from the field math equal the struct payload.
"""

from __future__ import annotations

import random

import numpy as np
from pymavlink.dialects.v20 import common as M

from gcs_bridge.mavlink import batch
from gcs_bridge.mavlink.fields import FIELDS, SCALAR_FIELDS
from gcs_bridge.mavlink.framing import wire_format
from gcs_bridge.mavlink.telemetry import ENCODERS, TelemetryContext
from vehicle.interface import FlightMode

from test_mavlink_framing import pymavlink_frames, random_message


def test_vectorized_frames_equal_pymavlink_for_every_message_class():
    rng = random.Random(7)
    for cls in sorted(M.mavlink_map.values(), key=lambda c: c.id):
        p = batch.packer(cls)
        messages = [random_message(rng, cls) for _ in range(24)]
        payloads = np.frombuffer(b"".join(wire_format(cls).payload(m) for m in messages), np.uint8)
        seq = (np.arange(24) + 240) & 0xFF                    # across the wrap
        frames, lengths = batch.frame_rows(p, payloads.reshape(24, p.size), seq, 77, 1)
        assert [frames[k, :lengths[k]].tobytes() for k in range(24)] == pymavlink_frames(messages, 77, 1, 240), \
            cls.msgname


def test_packed_rows_equal_the_struct_payload_for_every_stream(make_snapshot):
    ctx = TelemetryContext(sysid=5)
    snap = make_snapshot(armed=True, mode=FlightMode.OFFBOARD)
    for name, encode in ENCODERS.items():
        msg = encode(snap, ctx)
        row = batch.packer(type(msg)).pack(FIELDS[name](snap, ctx, SCALAR_FIELDS), 1)
        assert row.tobytes() == wire_format(type(msg)).payload(msg), name


def test_concatenated_rows_give_each_vehicle_its_frames_in_order():
    rng = random.Random(3)
    classes = [M.MAVLink_heartbeat_message, M.MAVLink_attitude_message, M.MAVLink_sys_status_message]
    per_class = []
    for cls in classes:
        messages = [random_message(rng, cls) for _ in range(5)]
        payloads = np.frombuffer(b"".join(wire_format(cls).payload(m) for m in messages), np.uint8).reshape(5, -1)
        per_class.append((messages, batch.frame_rows(batch.packer(cls), payloads, 9, 3, 1)))
    data, ends = batch.concatenate_rows([f for _, (f, _) in per_class], [n for _, (_, n) in per_class])
    start = 0
    for k, end in enumerate(ends.tolist()):
        mav = M.MAVLink(None, 3, 1)
        mav.seq = 9
        assert data[start:end] == b"".join(msgs[k].pack(mav) for msgs, _ in per_class)
        start = end
