"""The swarm's batch framing gives pymavlink's bytes.

* Vectorized framing (truncation, header, CRC across rows) equals pymavlink's
  ``pack()`` for every message class of the dialect.
* Payload rows packed from the field math equal the struct payload.
* A link leaves a shared schedule for a valid rate change of its own only.
"""

from __future__ import annotations

import math
import random

import numpy as np
from pymavlink.dialects.v20 import common as M

from gcs_bridge.mavlink import batch
from gcs_bridge.mavlink.fields import FIELDS, SCALAR_FIELDS
from gcs_bridge.mavlink.framing import wire_format
from gcs_bridge.mavlink.telemetry import ENCODERS, TelemetryContext
from vehicle.interface import FlightMode
from vehicle.params import ParameterStore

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


# ---- the shared schedule, sans I/O --------------------------------------------------------------


class _Still:
    params = ParameterStore()

    def __init__(self, snap) -> None:
        self._snap = snap

    def snapshot(self):
        return self._snap


def test_a_link_on_a_shared_schedule_leaves_it_only_for_a_valid_change_of_its_own(make_snapshot):
    from gcs_bridge.mavlink.node import MavlinkNode
    from gcs_bridge.mavlink.telemetry import GCS_RATES_HZ, ONBOARD_RATES_HZ, SharedSchedule

    api = SharedSchedule("api", ONBOARD_RATES_HZ, rate_cap_hz=10.0)
    nodes = [MavlinkNode(_Still(make_snapshot()), TelemetryContext(sysid=1 + k),
                         {"gcs": GCS_RATES_HZ, "api": ONBOARD_RATES_HZ}, shared={"api": api}) for k in range(2)]
    a, b = nodes
    assert a.links["api"].streams is api.streams and a.links["gcs"].shared is None
    assert a.deadline() == 0.0 and {o.to.link for o in a.on_timer(0.0, make_snapshot())} == {"gcs"}
    api.streams.due(0.0)                                    # the batch sends the shared slots
    a.cap_stream_rates(10.0)                                # the cap it already has: still shared
    assert a.links["api"].shared is api and api.version == 0
    assert not a.links["api"].set_interval("NO_SUCH_MESSAGE", 5.0, 0.5)   # refused: nothing changes
    assert not a.links["api"].set_interval("ATTITUDE", math.nan, 0.5) and a.links["api"].shared is api
    assert a.links["api"].set_interval("ATTITUDE", 2.0, 0.5)
    own = a.links["api"].streams
    assert a.links["api"].shared is None and api.version == 1 and own is not api.streams
    assert own.rate_hz("ATTITUDE") == 2.0 and api.streams.rate_hz("ATTITUDE") == 10.0
    assert own.rate_hz("VFR_HUD") == 10.0 and own.deadline() == api.streams.deadline() == 0.1   # same grid
    assert b.links["api"].shared is api and b.links["api"].streams.rate_hz("ATTITUDE") == 10.0
    assert {o.to.link for o in a.on_timer(0.1, make_snapshot())} == {"gcs", "api"}     # its own from now on
