"""A flood cannot crowd out a good client: the input stages, deterministically.

The costly stage's bound is in frames per control period of simulated time, so
these tests assert counts and the fairness rule, never wall time: junk from
peer A and a few setpoints from peer B arrive in one control period; every one
of B's setpoints is applied in that period, and everything of A's is counted by
reason. The first tests drive the sans-I/O intake with bytes; the last one
sends real datagrams over loopback to a real vehicle's bridge.
"""

from __future__ import annotations

import random
import socket

import pytest
from pymavlink.dialects.v20 import common as M

from gcs_bridge.mavlink.intake import (
    FRAMES_PER_PERIOD,
    MAX_WAITING_PEERS,
    PER_PEER_FRAMES,
    PERIOD_S,
    DropReason,
    Intake,
    sort_frames,
)
from gcs_bridge.mavlink.link import MavlinkBridge, default_link_plans
from gcs_bridge.mavlink.telemetry import TelemetryContext
from vehicle.sim import Vehicle

A = ("127.0.0.1", 40001)      # the flooder
B = ("127.0.0.1", 40002)      # the good client
SENDER = M.MAVLink(None, 255, 190)


def frame(msg, mav: M.MAVLink = SENDER) -> bytes:
    return msg.pack(mav)


def setpoint(target: int = 1, vx: float = 1.0) -> bytes:
    mask = 0b0000_1111_1100_0111          # velocity only
    return frame(M.MAVLink_set_position_target_local_ned_message(
        0, target, 1, M.MAV_FRAME_LOCAL_NED, mask, 0, 0, 0, vx, 0, 0, 0, 0, 0, 0, 0))


HB = frame(M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
PARAM_READ = frame(M.MAVLink_param_request_read_message(1, 1, b"MPC_XY_VEL_MAX", -1))


def junk_mix(rng: random.Random, count: int, sysid: int = 1) -> tuple[list[bytes], dict[DropReason, int]]:
    """``count`` hostile datagrams for a vehicle of ``sysid``, one of each kind in
    turn, and how many of each reason the sort must count."""
    kinds = []
    expect = dict.fromkeys(DropReason, 0)
    ours = setpoint(target=sysid)
    param_read = frame(M.MAVLink_param_request_read_message(sysid, 1, b"MPC_XY_VEL_MAX", -1))
    for i in range(count):
        k = i % 5
        if k == 0:                                     # random bytes that start no frame
            d = bytes([rng.randrange(0, 0xFD)]) + bytes(rng.randrange(256) for _ in range(rng.randrange(0, 40)))
            d = d.replace(b"\xfd", b"\x00").replace(b"\xfe", b"\x00")
            expect[DropReason.BAD_MAGIC] += 1
        elif k == 1:                                   # truncated
            d = ours[: rng.randrange(1, 40)]
            expect[DropReason.BAD_LENGTH] += 1
        elif k == 2:                                   # a flipped CRC byte
            b = bytearray(ours)
            b[-1] ^= 0x5A
            d = bytes(b)
            expect[DropReason.BAD_CRC] += 1
        elif k == 3:                                   # well-formed, for another system
            d = setpoint(target=sysid % 250 + 3)
            expect[DropReason.FOREIGN] += 1
        else:                                          # well-formed and ours: valid-CRC junk, the costly kind
            d = param_read
        kinds.append(d)
    return kinds, expect


def test_the_sort_counts_each_kind_of_junk_by_its_reason():
    rng = random.Random(1)
    datagrams, expect = junk_mix(rng, 500)
    drops = [0] * len(DropReason)
    kept = 0
    for d in datagrams:
        kept += len(sort_frames(d, len(d), 1, drops))
    assert kept == 100
    for reason in (DropReason.BAD_MAGIC, DropReason.BAD_LENGTH, DropReason.BAD_CRC, DropReason.FOREIGN):
        assert drops[reason] == expect[reason], reason.name


def test_a_good_clients_setpoints_are_all_served_in_the_period_a_flood_arrives():
    intake = Intake(1)
    rng = random.Random(2)
    datagrams, expect = junk_mix(rng, 10_000)
    good = [setpoint(vx=0.1 * i) for i in range(5)]
    # B's setpoints arrive in the middle of A's flood, all in one control period
    for i, d in enumerate(datagrams):
        intake.sort(d, len(d), A)
        if i % 2000 == 1000:
            intake.sort(good[i // 2000], len(good[0]), B)
    served = intake.serve(0.5 * PERIOD_S)
    assert [f for addr, f in served if addr == B] == good
    # A gets its share of the period and no more: the rest of A's waits or is shed
    assert len([f for addr, f in served if addr == A]) == intake.per_peer_share == FRAMES_PER_PERIOD // 2
    assert intake.serve(0.9 * PERIOD_S) == []        # nothing more for A in the same period
    late = setpoint(vx=2.0)                          # but B's setpoint arriving late in the period is served
    intake.sort(late, len(late), B)
    assert intake.serve(0.95 * PERIOD_S) == [(B, late)]
    assert intake.drops[DropReason.SHED] == 2000 - PER_PEER_FRAMES
    for reason in (DropReason.BAD_MAGIC, DropReason.BAD_LENGTH, DropReason.BAD_CRC, DropReason.FOREIGN):
        assert intake.drops[reason] == expect[reason]
    stats = intake.peers[A]
    assert stats.datagrams == 10_000 and stats.queued == PER_PEER_FRAMES and stats.dropped == 8000 - PER_PEER_FRAMES
    assert intake.peers[B].dropped == 0
    # the next period serves A's queue, round-robin, and stops at the budget again
    nxt = intake.serve(intake.next_period_s(0.5 * PERIOD_S))
    assert len(nxt) == intake.per_peer_share and {addr for addr, _ in nxt} == {A}


def test_many_flooding_peers_together_get_no_more_than_the_periods_budget():
    intake = Intake(1)
    for i in range(FRAMES_PER_PERIOD + 4):          # more flooders than frames in a period
        for _ in range(10):
            intake.sort(PARAM_READ, len(PARAM_READ), ("127.0.0.1", 43000 + i))
    served = intake.serve(0.0)
    assert len(served) == FRAMES_PER_PERIOD and len({addr for addr, _ in served}) == FRAMES_PER_PERIOD


def test_round_robin_gives_each_peer_one_turn_before_anyone_a_second():
    intake = Intake(1, frames_per_period=6, per_peer_share=6)
    peers = [("127.0.0.1", 41000 + i) for i in range(3)]
    for i in range(10):
        intake.sort(HB, len(HB), peers[0])
    intake.sort(HB, len(HB), peers[1])
    for i in range(3):
        intake.sort(HB, len(HB), peers[2])
    order = [addr for addr, _ in intake.serve(0.0)]
    assert order == [peers[0], peers[1], peers[2], peers[0], peers[2], peers[0]]


def test_new_peers_beyond_the_bound_are_shed_while_the_others_wait():
    intake = Intake(1, max_peers=MAX_WAITING_PEERS)
    for i in range(MAX_WAITING_PEERS + 10):
        intake.sort(HB, len(HB), ("127.0.0.1", 42000 + i))
    assert intake.waiting == MAX_WAITING_PEERS and intake.drops[DropReason.SHED] == 10


def test_a_frame_filter_sees_every_well_formed_frame_once_and_its_verdict_is_counted():
    seen = []

    def no_setpoints(frame: bytes, addr):
        seen.append(frame)
        return DropReason.REJECTED if frame == setpoint() else None

    intake = Intake(1, frame_filter=no_setpoints)
    data = HB + setpoint() + b"\x00junk"
    intake.sort(data, len(data), A)
    assert seen == [HB, setpoint()]
    assert intake.drops[DropReason.REJECTED] == 1 and intake.drops[DropReason.BAD_MAGIC] == 1
    assert [f for _, f in intake.drain()] == [HB]


def _udp() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


def test_a_real_bridge_applies_every_setpoint_of_a_client_beside_a_flood_in_one_period():
    """Real sockets on loopback, a real vehicle; no bound in wall time, so only
    counts decide."""
    vehicle = Vehicle()
    bridge = MavlinkBridge.open(vehicle, TelemetryContext(sysid=1, instance=30), default_link_plans(30),
                                work_clock=None)
    flooder, client = _udp(), _udp()
    api = bridge.links["api"]
    try:
        rng = random.Random(3)
        datagrams, expect = junk_mix(rng, 250)       # within the socket's buffer: nothing for the kernel to drop
        for i, d in enumerate(datagrams):
            flooder.sendto(d, api.bound)
            if i % 50 == 25:
                client.sendto(setpoint(vx=0.5), api.bound)
        before = bridge.node.offboard.counters.accepted
        for _ in range(50):                          # bounded: loopback has delivered them all already
            if api.counters.datagrams_in >= 255 or not bridge.poll(vehicle, 0.05):
                break
        assert api.counters.datagrams_in == 255
        assert bridge.node.offboard.counters.accepted - before == 5      # all of B's, in this period
        drops = api.intake.drops
        for reason in (DropReason.BAD_MAGIC, DropReason.BAD_LENGTH, DropReason.BAD_CRC, DropReason.FOREIGN):
            assert drops[reason] == expect[reason]
        assert drops[DropReason.KERNEL] == 0
        assert api.intake.peers[client.getsockname()].dropped == 0
        # A's 50 PARAM_REQUEST_READs: its share of this period now, the others in later periods
        share = api.intake.per_peer_share
        assert api.counters.frames_in == 5 + share and api.intake.waiting == 50 - share
        totals = bridge.totals()
        assert totals["bad_crc"] == expect[DropReason.BAD_CRC] and totals["foreign"] == expect[DropReason.FOREIGN]
        st = bridge.node.links["api"].encode_now("SYS_STATUS")
        assert st.errors_count1 == expect[DropReason.BAD_CRC]
        corrupted = sum(expect[r] for r in (DropReason.BAD_MAGIC, DropReason.BAD_LENGTH, DropReason.BAD_CRC))
        assert st.errors_comm == corrupted and st.drop_rate_comm > 0
        assert "bad_crc=50 " in bridge.summary()
    finally:
        flooder.close()
        client.close()
        bridge.close()


@pytest.mark.parametrize("flip", [0, 3, 9])
def test_a_corrupted_header_byte_never_lets_a_frame_through(flip):
    """Flipping any header byte of a setpoint makes the CRC (or the length, or the
    target) reject it; it is never handled."""
    b = bytearray(setpoint())
    b[flip] ^= 0x01
    drops = [0] * len(DropReason)
    assert sort_frames(bytes(b), len(b), 1, drops) == [] and sum(drops) >= 1


def test_datagrams_the_kernel_drops_are_counted_and_reported():
    """More than the socket's buffer holds arrives before the vehicle reads: the
    kernel drops the rest, and its count (SO_RXQ_OVFL) reaches the intake, the
    summary line and SYS_STATUS errors_count3. Every datagram is either read
    or counted as dropped."""
    vehicle = Vehicle()
    bridge = MavlinkBridge.open(vehicle, TelemetryContext(sysid=1, instance=32), default_link_plans(32),
                                work_clock=None)
    flooder = _udp()
    api = bridge.links["api"]
    try:
        buffer_bytes = api._sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        junk = b"\x00" * 1000
        sent = 3 * buffer_bytes // len(junk)              # three buffers' worth, unread
        for _ in range(sent):
            flooder.sendto(junk, api.bound)
        for _ in range(100):                              # bounded: a poll reads MAX_DATAGRAMS_PER_POLL
            if not bridge.poll(vehicle, 0.0):
                break
        # the kernel stamps its count on each datagram it queues: the next one after the drops carries them
        flooder.sendto(junk, api.bound)
        sent += 1
        for _ in range(10):
            if bridge.poll(vehicle, 0.0):
                break
        kernel = api.intake.drops[DropReason.KERNEL]
        assert kernel > 0 and api.counters.datagrams_in + kernel == sent
        assert api.intake.drops[DropReason.BAD_MAGIC] == api.counters.datagrams_in
        assert f"kernel_drops={kernel}" in bridge.summary()
        assert bridge.node.links["api"].encode_now("SYS_STATUS").errors_count3 == min(kernel, 65535)
    finally:
        flooder.close()
        bridge.close()


def test_the_flood_benchmark_runs_and_reports_drops_by_reason():
    """tools/bench_flood.py end to end, briefly: a real vehicle, a real flooder
    process and the client. Only that it runs and counts; its figures are for
    people, never asserted."""
    import re
    import subprocess
    import sys

    from conftest import REPO

    out = subprocess.run([sys.executable, str(REPO / "tools" / "bench_flood.py"), "--seconds", "1", "--rate", "2000",
                          "--instance", "33"], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert out.returncode == 0, out.stderr
    assert "real-time factor" in out.stdout and "ATTITUDE" in out.stdout
    drops = dict(re.findall(r"(\w+)=(\d+)", out.stdout.split("drops by reason:")[1].splitlines()[0]))
    assert int(drops["bad_crc"]) > 0 and int(drops["bad_length"]) > 0 and int(drops["bad_magic"]) > 0


def test_a_pymavlink_client_gets_every_ack_from_a_real_vehicle_while_junk_floods_its_port(mavquad_vehicle):
    """``mavquad run`` in its own process; a pymavlink client asks for
    AUTOPILOT_VERSION ten times while another socket sends junk and valid-CRC
    frames to the same port between the requests. Every request is answered,
    and the vehicle's summary line counts the junk by reason."""
    from pymavlink import mavutil

    v = mavquad_vehicle(instance=34, speed=1)
    conn = mavutil.mavlink_connection(v.api_udpout, source_system=245, source_component=190, dialect="common")
    flooder = _udp()
    rng = random.Random(4)
    junk, expect = junk_mix(rng, 500, v.sysid)
    try:
        acks = 0
        for request in range(10):
            for d in junk[request * 50:(request + 1) * 50]:
                flooder.sendto(d, ("127.0.0.1", v.api_port))
            conn.mav.command_long_send(v.sysid, 1, M.MAV_CMD_REQUEST_MESSAGE, 0,
                                       M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
            ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=5.0)   # bounded
            while ack is not None and ack.command != M.MAV_CMD_REQUEST_MESSAGE:
                ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=5.0)
            acks += ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
        assert acks == 10
    finally:
        flooder.close()
        conn.close()
    code, out = v.stop()
    summary = [line for line in out.splitlines() if "real-time factor" in line][-1]
    counts = {k: int(n) for k, n in (item.split("=") for item in summary.split("; ")[1].split()[1:] if "=" in item)}
    for reason in (DropReason.BAD_MAGIC, DropReason.BAD_LENGTH, DropReason.BAD_CRC, DropReason.FOREIGN):
        assert counts[reason.name.lower()] == expect[reason], reason.name
