"""One MAVLink Port for many vehicles: several solo vehicles stepped by the
runtime, each with its own sysid, ports, streams and answers; the poll's input
budget shared across every socket; stream rates capped for a swarm.

The clients are real UDP sockets and pymavlink frames. They live in a Port of
their own (:class:`Clients`), so the runtime drives them in simulated time and
nothing waits on the wall clock; loopback queues a datagram on the receiving
socket before ``sendto`` returns, so what was sent is there to be read.
"""

from __future__ import annotations

import socket
import subprocess
import sys
from collections import defaultdict

import pytest
from pymavlink.dialects.v20 import common as M

from gcs_bridge.mavlink.layout import addressing
from gcs_bridge.mavlink.intake import PER_PEER_FRAMES, PERIOD_S, DropReason
from gcs_bridge.mavlink.link import MavlinkBridge, SwarmMember
from vehicle.runtime import Runtime
from vehicle.sim import Vehicle

from conftest import REPO

LOOPBACK = "127.0.0.1"


class Lockstep:
    """Solo vehicles stepped together: what the runtime needs of its vehicle
    (the part the swarm worker's batch plays)."""

    def __init__(self, vehicles: list[Vehicle]) -> None:
        self.vehicles = vehicles
        self.dt_s = vehicles[0].dt_s

    @property
    def time_s(self) -> float:
        return self.vehicles[0].time_s

    @property
    def steps(self) -> int:
        return self.vehicles[0].steps

    @property
    def steps_per_control(self) -> int:
        return self.vehicles[0].steps_per_control

    def step(self) -> None:
        for v in self.vehicles:
            v.step()


def udp(port: int = 0) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    s.bind((LOOPBACK, port))
    s.setblocking(False)
    return s


class Clients:
    """A Port playing the ground stations and scripts: named sockets, a script of
    (sim time, socket name, frame, destination port), and everything received,
    per socket: the datagrams as they came, and (source address, message) decoded."""

    def __init__(self, sockets: dict[str, socket.socket], script) -> None:
        self.sockets = sockets
        self.script = sorted(script, key=lambda item: item[0])
        self.next = 0
        self.received: dict[str, list[tuple[tuple[str, int], M.MAVLink_message]]] = defaultdict(list)
        self.datagrams: dict[str, list[bytes]] = defaultdict(list)
        self._parser = M.MAVLink(None, 0, 0)
        self._parser.robust_parsing = True

    def deadline(self):
        return self.script[self.next][0] if self.next < len(self.script) else None

    def on_timer(self, sim) -> None:
        while self.next < len(self.script) and self.script[self.next][0] <= sim.time_s + 1e-12:
            _, name, data, port = self.script[self.next]
            self.sockets[name].sendto(data, (LOOPBACK, port))
            self.next += 1

    def poll(self, sim, timeout_s) -> bool:
        self.drain()
        return False

    def drain(self) -> None:
        for name, s in self.sockets.items():
            for _ in range(100000):                      # bounded: far more than a run sends
                try:
                    data, source = s.recvfrom(65535)
                except BlockingIOError:
                    break
                self.datagrams[name].append(data)
                for m in self._parser.parse_buffer(data) or []:
                    self.received[name].append((source, m))

    def close(self) -> None:
        for s in self.sockets.values():
            s.close()

    def of(self, name: str, kind: str) -> list[tuple[tuple[str, int], M.MAVLink_message]]:
        return [(src, m) for src, m in self.received[name] if m.get_type() == kind]


_mav = M.MAVLink(None, 255, 190)


def pack(msg) -> bytes:
    return msg.pack(_mav)


def request_autopilot_version(sysid: int) -> bytes:
    return pack(M.MAVLink_command_long_message(sysid, 1, M.MAV_CMD_REQUEST_MESSAGE, 0,
                                               M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0))


def open_swarm(instances, **kwargs) -> tuple[MavlinkBridge, Lockstep]:
    vehicles = [Vehicle() for _ in instances]
    bridge = MavlinkBridge.open_swarm([SwarmMember.for_instance(v, i) for v, i in zip(vehicles, instances)], **kwargs)
    return bridge, Lockstep(vehicles)


# instance 39 (network 0, PX4's ports), 254 and 255 (network 1: sysids 1 and 2),
# 508 (network 2: sysid 1 again)
SWARM = (39, 254, 255, 508)


@pytest.fixture(scope="module")
def flown():
    """The swarm flown for 3 s of simulated time with its clients; the clients'
    view and the bridge, closed."""
    where = {i: addressing(i) for i in SWARM}
    sockets = {"peer39": udp()}                # network 0's ground station port, 14550, is not ours to bind
    for i in SWARM:
        sockets[f"api{i}"] = udp(where[i].api_dest)
    for port in sorted({where[i].gcs_dest for i in SWARM[1:]}):
        sockets[f"gcs{port}"] = udp(port)
    sockets["script"] = udp()
    sockets["shout"] = udp()
    hb = pack(M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
    script = [(0.0, "peer39", hb, where[39].gcs_bind)]
    # QGC's way: the same command, for sysid 2 (of network 1), to every endpoint;
    # then a TIMESYNC that every vehicle answers, after whatever the command caused
    script += [(1.0, "shout", request_autopilot_version(2), where[i].gcs_bind) for i in SWARM]
    script += [(1.0, "shout", pack(M.MAVLink_timesync_message(0, 1000 + i)), where[i].gcs_bind) for i in SWARM]
    script += [(1.5, "script", request_autopilot_version(where[i].sysid), where[i].api_bind) for i in SWARM]
    clients = Clients(sockets, script)
    bridge, sim = open_swarm(SWARM)
    try:
        Runtime(sim, [bridge, clients], speed=None, duration_s=3.0).run()
        clients.drain()
        deadlines = [e.deadline() for e in bridge.endpoints]
        assert bridge.deadline() == min(d for d in deadlines if d is not None)
        yield where, clients, bridge
    finally:
        bridge.close()
        clients.close()


def sources(received) -> set[tuple[int, int]]:
    return {(src[1], m.get_srcSystem()) for src, m in received
            if not m.get_type().startswith("UNKNOWN_")}     # events (not in pymavlink's common): no header read


def test_each_api_stream_arrives_at_its_own_port_from_its_vehicle(flown):
    where, clients, _ = flown
    for i in SWARM:
        got = clients.received[f"api{i}"]
        assert sources(got) == {(where[i].api_bind, where[i].sysid)}
        kinds = {m.get_type() for _, m in got}
        assert {"HEARTBEAT", "ATTITUDE", "GLOBAL_POSITION_INT", "SYS_STATUS"} <= kinds
        assert len(clients.of(f"api{i}", "ATTITUDE")) >= 140        # 50 Hz for 3 s of simulated time


def test_each_network_gcs_port_hears_its_own_vehicles_only(flown):
    where, clients, _ = flown
    net1 = f"gcs{where[254].gcs_dest}"
    assert where[254].gcs_dest == where[255].gcs_dest == 14701 and where[508].gcs_dest == 14702
    assert sources(clients.of(net1, "HEARTBEAT")) == {(where[254].gcs_bind, 1), (where[255].gcs_bind, 2)}
    assert sources(clients.of("gcs14702", "HEARTBEAT")) == {(where[508].gcs_bind, 1)}
    # instance 39's GCS link streams to 14550 and to a client that spoke to it
    assert sources(clients.of("peer39", "HEARTBEAT")) == {(where[39].gcs_bind, 40)}


def test_a_command_sent_to_everyone_is_acked_by_its_target_only(flown):
    where, clients, bridge = flown
    # every vehicle answered the TIMESYNC sent after the command, so every answer to it is in
    assert {src[1] for src, _ in clients.of("shout", "TIMESYNC")} == {where[i].gcs_bind for i in SWARM}
    acks = clients.of("shout", "COMMAND_ACK")
    assert [(src[1], m.get_srcSystem(), m.command, m.result) for src, m in acks] == [
        (where[255].gcs_bind, 2, M.MAV_CMD_REQUEST_MESSAGE, M.MAV_RESULT_ACCEPTED)]
    assert sources(clients.of("shout", "AUTOPILOT_VERSION")) == {(where[255].gcs_bind, 2)}
    foreign = {i: e.links["gcs"].counters.foreign_in for i, e in zip(SWARM, bridge.endpoints)}
    assert foreign == {39: 1, 254: 1, 255: 0, 508: 1}
    assert "vehicles=4 " in bridge.summary() and "foreign=3 " in bridge.summary()


def test_sysids_repeat_across_networks_but_uids_do_not(flown):
    where, clients, _ = flown
    uids = {src[1]: m.uid for src, m in clients.of("script", "AUTOPILOT_VERSION")}
    by_instance = {i: uids[where[i].api_bind] for i in SWARM}
    assert where[254].sysid == where[508].sysid == 1
    assert by_instance[254] != by_instance[508]
    assert len(set(by_instance.values())) == len(SWARM)
    # stable: the uid is the instance's, whatever the process
    assert by_instance[254] == SwarmMember.for_instance(None, 254).ctx.uid


def test_one_poll_reads_every_socket_and_serves_a_bounded_share_of_each():
    """The cheap stage reads everything that arrived; the costly one serves each
    link's one peer its share of a control period, the rest in later periods."""
    bridge, sim = open_swarm(range(2000, 2004), work_clock=None)   # no bound in wall time: only counts decide
    client = udp()
    try:
        links = [link for e in bridge.endpoints for link in e.links.values()]
        hb = pack(M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
        for link in links:
            for _ in range(100):
                client.sendto(hb, link.bound)
        assert bridge.poll(sim, 0.0)
        assert [link.counters.datagrams_in for link in links] == [100] * len(links)
        # one peer may have PER_PEER_FRAMES waiting: the rest is shed and counted
        assert [link.intake.drops[DropReason.SHED] for link in links] == [100 - PER_PEER_FRAMES] * len(links)
        share = links[0].intake.per_peer_share
        assert [link.counters.frames_in for link in links] == [share] * len(links)
        assert bridge.deadline() <= PERIOD_S                     # the backlog's next share is a timer
        for _ in range(100):                                     # bounded: 8 periods serve the rest
            if bridge.deadline() is None or bridge.deadline() > sim.time_s + 1.0:
                break
            while sim.time_s + 1e-12 < bridge.deadline():
                sim.step()
            bridge.on_timer(sim)
            if all(link.counters.frames_in == PER_PEER_FRAMES for link in links):
                break
        assert [link.counters.frames_in for link in links] == [PER_PEER_FRAMES] * len(links)
        assert not any(link.intake.has_waiting() for link in links)
    finally:
        client.close()
        bridge.close()


def test_a_rate_capped_swarm_streams_no_faster_than_the_cap():
    instances = (2100, 2101)
    sockets = {f"api{i}": udp(addressing(i).api_dest) for i in instances}
    clients = Clients(sockets, [])
    bridge, sim = open_swarm(instances, rate_cap_hz=5.0)
    try:
        Runtime(sim, [bridge, clients], speed=None, duration_s=2.0).run()
        clients.drain()
    finally:
        bridge.close()
        clients.close()
    for i in instances:
        counts = defaultdict(int)
        for _, m in clients.received[f"api{i}"]:
            counts[m.get_type()] += 1
        assert 10 <= counts["ATTITUDE"] <= 11 and max(counts.values()) <= 11   # 5 Hz for 2 s, not 50 Hz


def test_mavquad_run_takes_any_layout_instance_and_a_rate_cap():
    instance = 2200
    a = addressing(instance)
    listener = udp(a.api_dest)
    try:
        res = subprocess.run([sys.executable, "-m", "gcs_bridge.cli", "run", "--instance", str(instance),
                              "--rate-cap", "5", "--speed", "max", "--duration", "2", "--no-zenoh"],
                             cwd=REPO, capture_output=True, text=True, timeout=60)
        assert res.returncode == 0, res.stderr
        assert (f"mavquad ready: sysid={a.sysid} gcs={a.gcs_bind} api={a.api_bind} api_dest={a.api_dest}"
                in res.stdout)
        assert f"port {a.gcs_dest} (MAVLink network {a.network})" in res.stdout
        clients = Clients({"api": listener}, [])
        clients.drain()
        attitude = clients.of("api", "ATTITUDE")
        assert 10 <= len(attitude) <= 11 and sources(attitude) == {(a.api_bind, a.sysid)}
    finally:
        listener.close()
    for bad in ("0", "300"):
        res = subprocess.run([sys.executable, "-m", "gcs_bridge.cli", "run", "--rate-cap", bad, "--no-zenoh"],
                             cwd=REPO, capture_output=True, text=True, timeout=60)
        assert res.returncode == 2 and "--rate-cap" in res.stderr
