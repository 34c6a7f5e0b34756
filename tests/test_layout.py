"""The swarm's port and identity layout: PX4's for 0-39, collision-free beyond,
checked arithmetically for every instance and bound for real for 1000 vehicles."""

from __future__ import annotations

import resource
import socket

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink import layout
from gcs_bridge.mavlink.layout import (
    MAX_INSTANCES,
    PX4_PORT_RANGES,
    LayoutError,
    addressing,
    check_layout,
    ephemeral_port_range,
)
from gcs_bridge.mavlink.link import MavlinkBridge, SwarmMember, default_link_plans
from gcs_bridge.mavlink.node import MavlinkNode, Peer
from gcs_bridge.mavlink.telemetry import GCS_RATES_HZ, TelemetryContext
from vehicle.sim import Vehicle

LINUX_EPHEMERAL = (32768, 60999)


def test_instances_0_to_39_are_px4_sitl_exactly():
    for i in range(40):
        a = addressing(i)
        assert (a.gcs_bind, a.api_bind, a.api_dest, a.gcs_dest) == (18570 + i, 14580 + i, 14540 + i, 14550)
        assert (a.sysid, a.vehicle_id, a.network) == (1 + i, 1 + i, 0)


def test_beyond_40_three_consecutive_ports_per_vehicle_in_two_blocks():
    assert addressing(40).ports() == {"gcs_bind": 15000, "api_bind": 15001, "gcs_dest": 14550, "api_dest": 15002}
    assert addressing(1229).bound_ports == (18567, 18568) and addressing(1229).api_dest == 18569  # just below PX4's 18570
    assert addressing(1230).bound_ports == (19000, 19001) and addressing(1230).api_dest == 19002
    last = addressing(MAX_INSTANCES - 1)
    assert (last.gcs_bind, last.api_dest) == (19000 + 3 * (MAX_INSTANCES - 1 - 1230), 30549)


def test_networks_of_254_with_a_ground_station_port_each():
    assert (addressing(253).sysid, addressing(253).network, addressing(253).gcs_dest) == (254, 0, 14550)
    a = addressing(254)
    assert (a.sysid, a.vehicle_id, a.network, a.gcs_dest) == (1, 255, 1, 14701)
    assert (addressing(1500).network, addressing(1500).sysid) == (5, 1 + 1500 - 5 * 254)
    assert addressing(MAX_INSTANCES - 1).network == 19 and addressing(MAX_INSTANCES - 1).gcs_dest == 14719
    # 14550 + g would have been an API destination of instances 11-39
    assert {14550 + g for g in range(1, 30)} <= {addressing(i).api_dest for i in range(40)}


def test_out_of_range_instances_are_refused():
    for bad in (-1, MAX_INSTANCES, True, 1.0):
        with pytest.raises(LayoutError):
            addressing(bad)
    with pytest.raises(ValueError, match="instance"):
        default_link_plans(MAX_INSTANCES)


def test_the_whole_layout_of_5000_and_more_is_collision_free():
    assert MAX_INSTANCES >= 5000
    for count in (5000, MAX_INSTANCES):
        swarm = check_layout(count, ephemeral=LINUX_EPHEMERAL)
        assert len(swarm) == count
        # and the same properties recomputed here, not taken from check_layout
        bound = [p for a in swarm for p in a.bound_ports]
        dests = {p for a in swarm for p in a.destinations}
        assert len(set(bound)) == len(bound) == 2 * count
        assert not set(bound) & dests
        every = set(bound) | dests
        assert all(1024 <= p < LINUX_EPHEMERAL[0] for p in every)
        beyond_px4 = {p for a in swarm if a.instance >= 40 for p in a.ports().values()} - {14550}
        assert not any(lo <= p <= hi for p in beyond_px4 for lo, hi in PX4_PORT_RANGES)
        assert len({(a.network, a.sysid) for a in swarm}) == count


def test_a_layout_in_the_ephemeral_range_is_refused_with_the_reason():
    with pytest.raises(LayoutError, match=r"gcs_bind port 19000 is in the kernel's ephemeral port range 19000-60999"):
        addressing(1230, ephemeral=(19000, 60999))
    with pytest.raises(LayoutError, match="ephemeral"):
        check_layout(2000, ephemeral=(19000, 60999))
    check_layout(1230, ephemeral=(19000, 60999))     # all below 19000: fine


def test_ephemeral_range_is_read_from_the_kernel_file(tmp_path):
    f = tmp_path / "ip_local_port_range"
    f.write_text("20000\t65000\n")
    assert ephemeral_port_range(f) == (20000, 65000)
    assert ephemeral_port_range(tmp_path / "absent") == LINUX_EPHEMERAL


def test_check_layout_finds_collisions(monkeypatch):
    # PX4's own formula from 40 on collides: 14540 + 40 is instance 0's API port
    monkeypatch.setattr(layout, "SEGMENTS", ((40, 14530),))
    with pytest.raises(LayoutError, match="14540 is bound by instance 43 .* instance 0's API client"):
        check_layout(50, ephemeral=LINUX_EPHEMERAL)
    monkeypatch.setattr(layout, "SEGMENTS", ((40, 18500),))
    with pytest.raises(LayoutError, match="binds 18570 .*already bound by instance 0"):
        check_layout(100, ephemeral=LINUX_EPHEMERAL)


def test_instance_254_is_sysid_1_with_a_uid_of_its_own_and_network_1s_port():
    """Sysids repeat from network to network; AUTOPILOT_VERSION's uid comes from
    the instance, so it does not (and stays the same from run to run)."""
    client = mavlink2.MAVLink(None, 255, 190)
    uids = {}
    for i in (0, 254):
        a = addressing(i)
        node = MavlinkNode(Vehicle(), TelemetryContext(sysid=a.sysid, instance=i), {"gcs": GCS_RATES_HZ})
        frame = mavlink2.MAVLink_command_long_message(a.sysid, 1, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0,
                                                      mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                                      0, 0, 0, 0, 0, 0).pack(client)
        msg = mavlink2.MAVLink(None, 0, 0).parse_char(frame)
        out = node.handle(msg, 0.0, Peer("gcs", ("127.0.0.1", 5000)))
        (av,) = [o.message for o in out if o.message.get_type() == "AUTOPILOT_VERSION"]
        uids[i] = av.uid
    assert addressing(254).sysid == addressing(0).sysid == 1
    assert uids == {0: 0x6D71_0000_0000_0001, 254: 0x6D71_0000_0000_00FF}
    assert default_link_plans(254)[0].destination == ("127.0.0.1", 14701)


def test_a_thousand_vehicles_bind_their_ports_for_real():
    """Instances 1000-1999 (both blocks, networks 3-7): 2000 UDP sockets in one
    process; opening the swarm raises the open-file limit it needs."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard != resource.RLIM_INFINITY and hard < 2200:
        pytest.skip(f"the hard open-file limit ({hard}) is below what 2000 sockets need")
    instances = range(1000, 2000)
    resource.setrlimit(resource.RLIMIT_NOFILE, (min(soft, 1024), hard))   # the usual default: too few
    bridge = None
    try:
        bridge = MavlinkBridge.open_swarm(SwarmMember.for_instance(Vehicle(), i) for i in instances)
        assert resource.getrlimit(resource.RLIMIT_NOFILE)[0] > 2000
        for i, endpoint in zip(instances, bridge.endpoints):
            a = addressing(i)
            assert endpoint.links["gcs"].bound == ("127.0.0.1", a.gcs_bind)
            assert endpoint.links["api"].bound == ("127.0.0.1", a.api_bind)
            assert endpoint.node.ctx.sysid == a.sysid
        # the first and the last answer at their own ports with their own sysid
        client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        client.bind(("127.0.0.1", 0))
        client.settimeout(0.01)     # (fd numbers above 1024 here: no select.select)
        mav = mavlink2.MAVLink(None, 255, 190)
        clock = Vehicle()                                # what poll reads: time_s
        try:
            for i in (instances[0], instances[-1]):
                a = addressing(i)
                client.sendto(mavlink2.MAVLink_command_long_message(
                    a.sysid, 1, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0, mavlink2.MAVLINK_MSG_ID_HOME_POSITION,
                    0, 0, 0, 0, 0, 0).pack(mav), ("127.0.0.1", a.api_bind))
                ack = None
                parser = mavlink2.MAVLink(None, 0, 0)
                for _ in range(200):                     # bounded: each round waits at most 10 ms
                    bridge.poll(clock, 0.0)
                    try:
                        data, source = client.recvfrom(2048)
                    except TimeoutError:
                        continue
                    for m in parser.parse_buffer(data) or []:
                        if m.get_type() == "COMMAND_ACK":
                            ack = (m, source)
                    if ack:
                        break
                assert ack is not None, f"instance {i} did not answer"
                msg, source = ack
                assert source == ("127.0.0.1", a.api_bind) and msg.get_srcSystem() == a.sysid
        finally:
            client.close()
    finally:
        if bridge is not None:
            bridge.close()
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
