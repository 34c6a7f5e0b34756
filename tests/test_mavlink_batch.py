"""The swarm's batch encoder sends what the per-vehicle path sends, byte for byte.

* Vectorized framing (truncation, header, CRC across rows) equals pymavlink's
  ``pack()`` for every message class of the dialect.
* For every stream and random fleet states (positions kilometres out, fast
  and still vehicles, rotors past their maximum, armed or not, every mode and
  landed state, several homes, link errors), the batch's frame of vehicle k
  is pymavlink's pack of the per-vehicle encoder's message from vehicle k's
  snapshot, with its sysid and sequence number.
* A link leaves a shared schedule for a valid rate change of its own only.
* A fleet on a real bridge, batch on and off, run on the same script (a
  command that arms and takes off, SET_MESSAGE_INTERVAL that takes one vehicle
  off the shared schedule, a request answered at once): every client socket
  receives the same bytes in the same datagrams from each vehicle.
"""

from __future__ import annotations

import math
import random
from collections import Counter

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M

from gcs_bridge.mavlink import batch
from gcs_bridge.mavlink.fields import ARRAY_FIELDS, FIELDS, MESSAGE_CLASSES, SCALAR_FIELDS
from gcs_bridge.mavlink.fleet_streams import CommColumns, ContextColumns, FleetColumns
from gcs_bridge.mavlink.framing import wire_format
from gcs_bridge.mavlink.layout import addressing
from gcs_bridge.mavlink.link import MavlinkBridge, SwarmMember
from gcs_bridge.mavlink.telemetry import ENCODERS, CommStats, TelemetryContext
from vehicle.dynamics import PlantIndex
from vehicle.fleet import Fleet
from vehicle.interface import FailureType, FlightMode, LandedState
from vehicle.params import ParameterStore
from vehicle.runtime import Runtime

from test_mavlink_framing import pymavlink_frames, random_message
from test_swarm_bridge import Clients, pack, udp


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


def random_fleet(rng: np.random.Generator, n: int) -> Fleet:
    """A fleet in random states its readout and snapshots are computed from."""
    fleet = Fleet(n)
    I = PlantIndex
    state = [np.zeros(n) for _ in range(I.SIZE)]
    still = rng.random(n) < 0.3                               # on the ground, at rest: zeros to truncate
    for i in range(3):
        state[i] = np.where(still, 0.0, rng.normal(0.0, 2000.0, n))
        state[3 + i] = np.where(still | (rng.random(n) < 0.2), 0.0, rng.normal(0.0, 8.0, n))
    state[2] = np.where(still, 0.0, -np.abs(state[2]))       # above ground
    slow = rng.random(n) < 0.15                              # under the COG threshold
    state[3] = np.where(slow, rng.uniform(-0.03, 0.03, n), state[3])
    state[4] = np.where(slow, rng.uniform(-0.03, 0.03, n), state[4])
    q = rng.normal(size=(4, n))
    q /= np.sqrt((q * q).sum(axis=0))
    q[:, still] = np.array([[1.0], [0.0], [0.0], [0.0]])
    for i in range(4):
        state[6 + i] = q[i]
    for i in range(3):
        state[10 + i] = np.where(still, 0.0, rng.normal(0.0, 1.5, n))
    w_max = fleet.vehicle(0).airframe.rotor_speed_max_radps * fleet.vehicle(0).airframe.gear_ratio
    for i in range(4):
        state[13 + i] = np.where(still, 0.0, rng.uniform(0.0, 1.2 * w_max, n))   # some past the maximum
    fleet.state = state
    fleet.voltages = [rng.uniform(0.0, 16.0, n) for _ in range(4)]
    fleet.consumed_mah = np.where(still, 0.0, rng.uniform(0.0, 6000.0, n))
    fleet.current_a = np.where(still, 0.0, rng.uniform(-0.5, 60.0, n))
    modes = list(FlightMode)
    for k in range(n):
        m = fleet.vehicle(k).modes
        m.armed = bool(rng.random() < 0.5)
        m.mode = modes[rng.integers(len(modes))]
        m.landed_state = LandedState(int(rng.integers(0, 5)))
        # health: failures, a failsafe, a crash, pre-arm (HEARTBEAT system_status, SYS_STATUS bits)
        m.failures.gps = FailureType.OFF if rng.random() < 0.3 else FailureType.OK
        m.failures.battery = FailureType.OFF if rng.random() < 0.3 else FailureType.OK
        m.failures.motor_health[int(rng.integers(0, 4))] = float(rng.random() < 0.7)
        m.prearm_ok = bool(rng.random() < 0.6)
        m._failsafe_flag = bool(rng.random() < 0.3)
        m.crash.crashed = bool(rng.random() < 0.2)
    return fleet


@pytest.mark.parametrize("trial", range(8))
def test_batch_frames_equal_the_per_vehicle_encoders_for_random_fleet_states(trial):
    rng = np.random.default_rng(1000 + trial)
    n = 40
    fleet = random_fleet(rng, n)
    homes = [(47.397742, 8.545594, 488.0), (-33.86, 151.21, 20.0), (64.1, -21.9, 0.0)]
    ctxs = [TelemetryContext(sysid=1 + (k * 37 + trial) % 254, home_lat_deg=homes[k % 3][0],
                             home_lon_deg=homes[k % 3][1], home_alt_m=homes[k % 3][2],
                             comm=CommStats.from_counts(int(e), int(r)))
            for k, (e, r) in enumerate(zip(rng.integers(0, 70000, n), rng.integers(0, 10**6, n)))]
    vehicles = fleet.vehicles
    cols = FleetColumns(fleet.time_s, fleet.readout(), np.array([1.0 / v.airframe.gear_ratio for v in vehicles]),
                        np.array([v.airframe.rotor_speed_max_radps for v in vehicles]), [v.modes for v in vehicles])
    ctx_cols = ContextColumns(ctxs)
    ctx_cols.comm = CommColumns(np.array([c.comm.errors_comm for c in ctxs]),
                                np.array([c.comm.drop_rate_comm for c in ctxs]))
    sysid = np.array([c.sysid for c in ctxs])
    seq = rng.integers(0, 256, n)
    snapshots = [v.snapshot() for v in vehicles]
    for name in FIELDS:
        p = batch.packer(MESSAGE_CLASSES[name])
        rows = p.pack(FIELDS[name](cols, ctx_cols, ARRAY_FIELDS), n)
        frames, lengths = batch.frame_rows(p, rows, seq, sysid, 1)
        for k in range(n):
            mav = M.MAVLink(None, int(sysid[k]), 1)
            mav.seq = int(seq[k])
            expected = ENCODERS[name](snapshots[k], ctxs[k]).pack(mav)
            assert frames[k, :lengths[k]].tobytes() == expected, (name, k)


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


# ---- a fleet on a real bridge, batch on and off ------------------------------------------------


def command(sysid: int, cmd: int, *params: float) -> bytes:
    p = list(params) + [0.0] * (7 - len(params))
    return pack(M.MAVLink_command_long_message(sysid, 1, cmd, 0, *p))


def fly(batch_on: bool, n: int = 20, base: int = 3100) -> tuple[dict[str, list[bytes]], MavlinkBridge]:
    fleet = Fleet(n)
    where = [addressing(base + k) for k in range(n)]
    watched = (0, 7, n - 1)
    sockets = {f"api{k}": udp(where[k].api_dest) for k in watched}
    sockets["gcs"] = udp(where[0].gcs_dest)                  # network 1's ground station port
    sockets["script"] = udp()
    s7 = where[7].sysid
    script = [
        (0.5, "script", command(s7, M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0), where[7].api_bind),
        (0.6, "script", command(s7, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, 3.0),
         where[7].api_bind),
        # vehicle 7 asks for ATTITUDE at 20 Hz on its API link: it leaves the shared schedule there
        (1.0, "script", command(s7, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 50_000),
         where[7].api_bind),
        (1.5, "script", command(where[0].sysid, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION),
         where[0].gcs_bind),
    ]
    clients = Clients(sockets, script)
    bridge = MavlinkBridge.open_swarm([SwarmMember.for_instance(fleet.vehicle(k), base + k) for k in range(n)],
                                      batch=batch_on)
    try:
        Runtime(fleet, [bridge, clients], speed=None, duration_s=4.0).run()
        clients.drain()
        return clients.datagrams, bridge
    finally:
        bridge.close()
        clients.close()


def by_sender(datagrams: list[bytes]) -> dict[int, list[bytes]]:
    """Each sender's datagrams (by the sysid of their first frame), in order."""
    out: dict[int, list[bytes]] = {}
    for d in datagrams:
        out.setdefault(d[5], []).append(d)
    return out


def messages(datagrams: list[bytes]) -> list[M.MAVLink_message]:
    parser = M.MAVLink(None, 0, 0)
    parser.robust_parsing = True
    return [m for d in datagrams for m in parser.parse_buffer(d) or []]


def kinds(datagrams: list[bytes]) -> Counter:
    return Counter(m.get_type() for m in messages(datagrams))


def test_a_fleet_sends_the_same_datagrams_with_and_without_batch_encoding():
    batched, bridge = fly(True)
    assert bridge.fleet_streams is not None and bridge.fleet_streams.frames > 0
    api7 = bridge.endpoints[7].node.links["api"]
    assert api7.shared is None and api7.streams.rate_hz("ATTITUDE") == 20.0       # it left, alone
    assert all(e.node.links["api"].shared is not None for k, e in enumerate(bridge.endpoints) if k != 7)
    assert all(e.node.links["gcs"].shared is not None for e in bridge.endpoints)
    plain, plain_bridge = fly(False)
    assert plain_bridge.fleet_streams is None
    assert batched.keys() == plain.keys()
    for name in batched:        # per sender: a port several vehicles send to may hear them in another order
        assert by_sender(batched[name]) == by_sender(plain[name]), name
    assert bridge.totals() == plain_bridge.totals()
    got = kinds(batched["api7"])
    assert 108 <= got["ATTITUDE"] <= 113 and got["ATTITUDE_QUATERNION"] == 201    # 50 Hz, then 20 Hz from 1 s
    texts = [m.text for m in messages(batched["api7"]) if m.get_type() == "STATUSTEXT"]
    assert "Armed" in texts and "Takeoff detected" in texts     # from a command, and from the mode logic's watch
    answers = kinds(batched["script"])          # to the sender: the answers, and the streams of the links it spoke to
    assert answers["COMMAND_ACK"] == 4 and answers["AUTOPILOT_VERSION"] == 1
    assert kinds(batched["api0"])["ATTITUDE"] == 201


# ---- the shared schedule, sans I/O --------------------------------------------------------------


class _Still:
    params = ParameterStore()

    def __init__(self, snap) -> None:
        self._snap = snap

    def snapshot(self):
        return self._snap


def test_a_link_on_a_shared_schedule_leaves_it_only_for_a_valid_change_of_its_own(make_snapshot):
    from gcs_bridge.mavlink.node import MavlinkNode
    from gcs_bridge.mavlink.outbox import EVERYONE
    from gcs_bridge.mavlink.telemetry import GCS_RATES_HZ, ONBOARD_RATES_HZ, SharedSchedule

    api = SharedSchedule("api", ONBOARD_RATES_HZ, rate_cap_hz=10.0)
    nodes = [MavlinkNode(_Still(make_snapshot()), TelemetryContext(sysid=1 + k),
                         {"gcs": GCS_RATES_HZ, "api": ONBOARD_RATES_HZ}, shared={"api": api}) for k in range(2)]
    a, b = nodes
    assert a.links["api"].streams is api.streams and a.links["gcs"].shared is None
    assert a.deadline() == 0.0
    streams = [o for o in a.on_timer(0.0, make_snapshot()) if o.to is not EVERYONE]   # (the events go to all links)
    assert {o.to.link for o in streams} == {"gcs"}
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
