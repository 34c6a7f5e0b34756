"""The UDP link's parsing and peer rules, on ephemeral loopback ports."""

from __future__ import annotations

import select
import socket

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink.link import LinkPlan, UdpLink, default_link_plans, parse_udp_url


def frame(msg) -> bytes:
    return msg.pack(mavlink2.MAVLink(None, 255, 190))


HB = frame(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
PING = frame(mavlink2.MAVLink_command_long_message(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0))


@pytest.fixture
def link():
    lk = UdpLink(LinkPlan("test", ("127.0.0.1", 0), ("127.0.0.1", 9)), sysid=1)
    yield lk
    lk.close()


def test_truncated_tail_is_counted_and_not_carried_into_the_next_datagram(link):
    addr = ("127.0.0.1", 5555)
    msgs, bad = link.parse_datagram(HB + PING[:10], addr)
    assert [m.get_type() for m in msgs] == ["HEARTBEAT"] and bad == 1
    msgs, bad = link.parse_datagram(PING, addr)
    assert [m.get_type() for m in msgs] == ["COMMAND_LONG"] and bad == 0


def test_bad_crc_and_random_bytes_never_raise(link):
    broken = bytearray(PING)
    broken[-2] ^= 0x55
    for data in (bytes(broken), b"\x00" * 40, b"\xfd\xff" + b"\x01" * 5, b"\xfe", bytes(range(256))):
        msgs, bad = link.parse_datagram(data, ("127.0.0.1", 5556))
        assert msgs == [] and bad >= 1


def test_peers_are_added_beside_the_destination_and_answered_from_the_bound_port(link):
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.bind(("127.0.0.1", 0))
    client.settimeout(2.0)
    try:
        client.sendto(HB, link.bound)
        for _ in range(200):                       # bounded wait for the datagram to land
            messages, _ = link.receive()
            if messages:
                break
            select.select([link.fileno()], [], [], 0.01)
        assert link.destinations() == [("127.0.0.1", 9), client.getsockname()]
        link.send(mavlink2.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3), [client.getsockname()])
        data, source = client.recvfrom(2048)
        assert source == link.bound
        assert data[0] == 0xFD and data[5] == 1      # MAVLink 2 from sysid 1
    finally:
        client.close()


def test_reserved_client_ports_are_never_bound():
    for port in (14550, 14540):
        with pytest.raises(ValueError, match=str(port)):
            UdpLink(LinkPlan("bad", ("127.0.0.1", port), None), sysid=1)


def test_instance_layout_matches_px4_sitl():
    gcs, api, out = default_link_plans(3, outs=(("127.0.0.1", 14560),))
    assert (gcs.bind, gcs.destination) == (("127.0.0.1", 18573), ("127.0.0.1", 14550))
    assert (api.bind, api.destination) == (("127.0.0.1", 14583), ("127.0.0.1", 14543))
    assert out.destination == ("127.0.0.1", 14560) and out.bind == ("127.0.0.1", 0)
    assert parse_udp_url("udp:127.0.0.1:14601") == ("127.0.0.1", 14601)
    with pytest.raises(ValueError):
        parse_udp_url("tcp:127.0.0.1:1")


# ---- bundling: the frames of one instant leave in one datagram per address ----------------------


def client_socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s


def datagrams(sock: socket.socket, expected: int) -> list[bytes]:
    """The datagrams waiting on ``sock``: at least ``expected`` (bounded wait), then
    whatever else is already there."""
    got: list[bytes] = []
    for _ in range(200):
        if len(got) >= expected:
            break
        select.select([sock], [], [], 0.01)
        for _ in range(1000):
            try:
                got.append(sock.recv(65535))
            except BlockingIOError:
                break
    for _ in range(1000):          # nothing more than what came: no stray datagram per frame
        try:
            got.append(sock.recv(65535))
        except BlockingIOError:
            break
    return got


def decode_all(data: bytes) -> list[mavlink2.MAVLink_message]:
    parser = mavlink2.MAVLink(None, 255, 190)
    parser.robust_parsing = True
    return parser.parse_buffer(data) or []


STREAM_SAMPLE = [
    mavlink2.MAVLink_heartbeat_message(2, 12, 157, 6 << 16, 4, 3),
    mavlink2.MAVLink_attitude_message(1234, 0.1, -0.2, 1.5, 0.01, 0.02, -0.03),
    mavlink2.MAVLink_global_position_int_message(1234, 473977420, 85455940, 498000, 10000, 100, -200, 5, 9000),
    mavlink2.MAVLink_statustext_message(6, b"Takeoff detected", 0, 0),
    mavlink2.MAVLink_vfr_hud_message(1.0, 1.0, 90, 50, 498.0, 0.5),
]


def test_frames_of_one_flush_arrive_in_one_datagram_and_pymavlink_decodes_each():
    client = client_socket()
    link = UdpLink(LinkPlan("test", ("127.0.0.1", 0), client.getsockname()), sysid=7)
    try:
        for msg in STREAM_SAMPLE:
            link.queue(msg)
        assert link.counters.datagrams_out == 0          # held until the flush
        link.flush()
        (data,) = datagrams(client, 1)
        decoded = decode_all(data)
        assert [m.get_type() for m in decoded] == [m.get_type() for m in STREAM_SAMPLE]
        assert [m.get_seq() for m in decoded] == [0, 1, 2, 3, 4]
        assert {m.get_srcSystem() for m in decoded} == {7}
        assert decoded[1].yaw == pytest.approx(1.5) and decoded[3].text == "Takeoff detected"
        assert link.counters.frames_out == 5 and link.counters.datagrams_out == 1
    finally:
        link.close()
        client.close()


def test_a_long_bundle_is_split_between_frames_at_the_safe_size():
    from gcs_bridge.mavlink.link import MAX_BUNDLE_BYTES

    client = client_socket()
    link = UdpLink(LinkPlan("test", ("127.0.0.1", 0), client.getsockname()), sysid=1)
    try:
        n = 100                                          # ~40 bytes each: about three datagrams
        for k in range(n):
            link.queue(mavlink2.MAVLink_attitude_message(k, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6))
        link.flush()
        got = datagrams(client, 3)
        assert len(got) >= 3 and all(len(d) <= MAX_BUNDLE_BYTES for d in got)
        decoded = [m for d in got for m in decode_all(d)]          # each datagram holds whole frames
        assert [m.time_boot_ms for m in decoded] == list(range(n))
        assert [m.get_seq() for m in decoded] == list(range(n))
        assert link.counters.frames_out == n and link.counters.datagrams_out == len(got)
    finally:
        link.close()
        client.close()


def test_a_reply_to_one_peer_keeps_every_addresses_frames_in_sequence():
    gcs, peer = client_socket(), client_socket()
    lk = UdpLink(LinkPlan("test", ("127.0.0.1", 0), gcs.getsockname()), sysid=1)
    try:
        lk._remember(peer.getsockname())
        lk.queue(STREAM_SAMPLE[0])                          # to everyone
        lk.queue(STREAM_SAMPLE[3], peer.getsockname())      # the peer's answer
        lk.queue(STREAM_SAMPLE[1])                          # to everyone
        lk.flush()
        (to_gcs,) = datagrams(gcs, 1)
        (to_peer,) = datagrams(peer, 1)
        assert [(m.get_type(), m.get_seq()) for m in decode_all(to_gcs)] == [("HEARTBEAT", 0), ("ATTITUDE", 2)]
        assert [(m.get_type(), m.get_seq()) for m in decode_all(to_peer)] == [
            ("HEARTBEAT", 0), ("STATUSTEXT", 1), ("ATTITUDE", 2)]
        assert lk.counters.frames_out == 3 and lk.counters.datagrams_out == 2
    finally:
        lk.close()
        gcs.close()
        peer.close()


def test_our_own_link_takes_every_frame_of_a_bundle():
    receiver = UdpLink(LinkPlan("rx", ("127.0.0.1", 0), None), sysid=7)
    sender = UdpLink(LinkPlan("tx", ("127.0.0.1", 0), receiver.bound), sysid=7)
    try:
        for msg in STREAM_SAMPLE:
            sender.queue(msg)
        sender.flush()
        got: list = []
        for _ in range(200):                                # bounded wait for the one datagram
            messages, bad = receiver.receive()
            got += messages
            if got:
                break
            select.select([receiver.fileno()], [], [], 0.01)
        assert [m.get_type() for _, m in got] == [m.get_type() for m in STREAM_SAMPLE] and bad == 0
        assert receiver.counters.datagrams_in == 1 and receiver.counters.frames_in == len(STREAM_SAMPLE)
    finally:
        sender.close()
        receiver.close()


def test_an_endpoints_streams_at_one_instant_are_one_datagram_with_a_tlog_entry_per_frame(tmp_path):
    from pymavlink import mavutil

    from gcs_bridge.mavlink.link import VehicleEndpoint
    from gcs_bridge.mavlink.telemetry import GCS_RATES_HZ, ONBOARD_RATES_HZ, TelemetryContext
    from gcs_bridge.mavlink.tlog import TlogWriter
    from vehicle.sim import Vehicle

    gcs, api = client_socket(), client_socket()
    plans = [LinkPlan("gcs", ("127.0.0.1", 0), gcs.getsockname(), GCS_RATES_HZ),
             LinkPlan("api", ("127.0.0.1", 0), api.getsockname(), ONBOARD_RATES_HZ)]
    tlog = TlogWriter(tmp_path / "t.tlog")
    endpoint = VehicleEndpoint.open(Vehicle(), TelemetryContext(sysid=3), plans, tlog=tlog)
    try:
        endpoint.run_timers(0.0)                             # every stream's first slot
        events = ["UNKNOWN_410", "UNKNOWN_410", "UNKNOWN_411"]   # the first health report, the event sequence
        for sock, rates in ((gcs, GCS_RATES_HZ), (api, ONBOARD_RATES_HZ)):
            (data,) = datagrams(sock, 1)
            assert [m.get_type() for m in decode_all(data)] == events + list(rates)
        counters = [link.counters for link in endpoint.links.values()]
        assert [c.datagrams_out for c in counters] == [1, 1]
        assert sum(c.frames_out for c in counters) == len(GCS_RATES_HZ) + len(ONBOARD_RATES_HZ) + 2 * len(events)
    finally:
        endpoint.close()                                     # closes the tlog too
        gcs.close()
        api.close()
    log = mavutil.mavlink_connection(str(tmp_path / "t.tlog"))
    kinds = []
    for _ in range(100):                                     # bounded: 24 stream entries and 6 events
        m = log.recv_match()
        if m is None:
            break
        kinds.append(m.get_type())
    assert [k for k in kinds if not k.startswith("UNKNOWN_")] == list(GCS_RATES_HZ) + list(ONBOARD_RATES_HZ)


def test_frames_built_elsewhere_take_the_links_sequence_counters_and_bundles(tmp_path):
    """What the swarm's batch encoder hands a link: frames numbered from framer.seq."""
    from pymavlink import mavutil

    from gcs_bridge.mavlink.framing import Framer
    from gcs_bridge.mavlink.link import MAX_BUNDLE_BYTES
    from gcs_bridge.mavlink.tlog import TlogWriter

    client = client_socket()
    lk = UdpLink(LinkPlan("test", ("127.0.0.1", 0), client.getsockname()), sysid=4)
    try:
        def built(n: int) -> bytes:                     # n frames as the batch builds them: the next seqs
            twin = Framer(4, 1, lk.framer.seq)
            return b"".join(twin.frame(mavlink2.MAVLink_attitude_message(k, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6))
                            for k in range(n))

        assert lk.send_built(built(3), 3) is False       # nothing queued: it left at once
        (data,) = datagrams(client, 1)
        assert [m.get_seq() for m in decode_all(data)] == [0, 1, 2] and lk.framer.seq == 3
        lk.queue(STREAM_SAMPLE[3])                        # a reply of this instant, queued first
        assert lk.send_built(built(2), 2) is True        # joins it: flush
        lk.flush()
        (data,) = datagrams(client, 1)
        assert [(m.get_type(), m.get_seq()) for m in decode_all(data)] == [
            ("STATUSTEXT", 3), ("ATTITUDE", 4), ("ATTITUDE", 5)]
        assert lk.send_built(built(60), 60) is True      # longer than a bundle: split between frames
        lk.flush()
        got = datagrams(client, 2)
        assert len(got) >= 2 and all(len(d) <= MAX_BUNDLE_BYTES for d in got)
        assert [m.get_seq() for d in got for m in decode_all(d)] == [(6 + k) % 256 for k in range(60)]
        assert lk.counters.frames_out == 66 and lk.counters.datagrams_out == 2 + len(got)
    finally:
        lk.close()
    logged = UdpLink(LinkPlan("log", ("127.0.0.1", 0), client.getsockname()), sysid=4,
                     tlog=TlogWriter(tmp_path / "b.tlog"))
    try:
        assert logged.send_built(b"".join(Framer(4, 1, k).frame(STREAM_SAMPLE[0]) for k in range(3)), 3)
        logged.flush()
        (data,) = datagrams(client, 1)
        assert len(decode_all(data)) == 3
    finally:
        logged.close()
        logged._tlog.close()
        client.close()
    log = mavutil.mavlink_connection(str(tmp_path / "b.tlog"))
    assert [log.recv_match().get_seq() for _ in range(3)] == [0, 1, 2] and log.recv_match() is None
