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
