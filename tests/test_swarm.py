"""`mavquad swarm` end to end: real worker processes, real UDP, real clients.

Instances: the 200-vehicle swarm is 40-239 (network 0, the layout beyond
PX4's); the network test 250-257 spans networks 0 and 1; the bad-input tests
use 300 and up. Every wait is bounded in wall time and in messages.
"""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from conftest import REPO, spawn_mavquad
from test_mavlink_e2e import Client, take_off
from test_mavsdk import first

from gcs_bridge.mavlink.layout import addressing, network_gcs_port
from gcs_bridge.mavlink.telemetry import TelemetryContext

WALL_LIMIT_S = 60.0
MAX_MESSAGES = 200_000


def listen(port: int) -> mavutil.mavudp:
    """A ground station on 127.0.0.1:port, as QGroundControl listens on 14550."""
    return mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, dialect="common")


def heartbeats_from(conn, sysids_wanted: set[int], wall_s: float = 20.0) -> dict[int, object]:
    """HEARTBEATs by sysid until every wanted sysid was heard, or wall_s. (Other
    vehicles on this machine may send to the same port: they are heard too.)"""
    seen: dict[int, object] = {}
    end = time.monotonic() + wall_s
    for _ in range(MAX_MESSAGES):
        if sysids_wanted <= set(seen) or time.monotonic() > end:
            break
        m = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
        if m is not None:
            seen[m.get_srcSystem()] = m
    return seen


def pump_all(clients: list[Client], done, on_message=None, wall_s: float = WALL_LIMIT_S) -> None:
    """Pump every client in turn (each streams its setpoints) until done() or wall_s."""
    end = time.monotonic() + wall_s
    for _ in range(MAX_MESSAGES):
        if done():
            return
        if time.monotonic() > end:
            break
        for c in clients:
            m = c.pump(timeout_s=0.02)
            if m is not None and on_message is not None:
                on_message(c, m)
    pytest.fail(f"clients did not get there within {wall_s:.0f} s: {[c.texts[-3:] for c in clients]}")


def test_two_hundred_vehicles_one_ground_station_three_fly(mavquad_swarm):
    gcs = listen(14550)
    try:
        swarm = mavquad_swarm(200, instance_base=40, workers=2, speed=2)
        vehicles = swarm.vehicles
        assert [v["instance"] for v in vehicles] == list(range(40, 240))
        assert {v["worker"] for v in vehicles} == {0, 1}
        ours = {v["sysid"] for v in vehicles}
        seen = heartbeats_from(gcs, ours)
        assert ours <= set(seen), f"{len(ours & set(seen))} of 200 sysids seen on 14550"
        assert all(seen[s].autopilot == mavlink2.MAV_AUTOPILOT_PX4 for s in ours)
        # three vehicles, chosen from the manifest (both workers), fly north over their own API ports
        chosen = [vehicles[0], vehicles[117], vehicles[199]]
        clients = [Client(f"udpout:127.0.0.1:{v['api_port']}", v["sysid"]) for v in chosen]
        for c in clients:
            c.send_heartbeat()
            c.wait_type("HEARTBEAT", lambda m, c=c: m.get_srcSystem() == c.sysid)
            take_off(c)                          # the others hover in HOLD meanwhile
        # offboard, as a companion computer flies PX4: stream first, switch, then fly north; every
        # client streams while any waits, so no stream lapses (COM_OF_LOSS_T)
        for c in clients:
            c.velocity = (0.0, 0.0, 0.0)
        pump_all(clients, lambda: all(c.setpoints_sent >= 15 for c in clients))
        for c in clients:
            c.command(mavlink2.MAV_CMD_DO_SET_MODE, mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
            c.velocity = (2.0, 0.0, 0.0)
        north = {c.sysid: 0.0 for c in clients}

        def note(c, m):
            if m.get_type() == "LOCAL_POSITION_NED":
                north[c.sysid] = m.x

        pump_all(clients, lambda: all(x > 3.0 for x in north.values()), on_message=note)
        # the others stayed put: the ground station's positions of every other vehicle
        flying = {v["sysid"] for v in chosen}
        still: dict[int, float] = {}
        end = time.monotonic() + 20.0
        for _ in range(MAX_MESSAGES):
            if len(still) >= 150 or time.monotonic() > end:
                break
            m = gcs.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=0.5)
            if m is not None and m.get_srcSystem() in ours - flying:
                still[m.get_srcSystem()] = m.relative_alt
        assert len(still) >= 150 and all(alt == 0 for alt in still.values())
        for c in clients:
            c.close()
        code, out = swarm.stop(timeout_s=30.0)
        assert code == 0, out
        summary = [line for line in out.splitlines() if line.startswith("mavquad swarm: 200 vehicles on 2 workers")]
        assert summary and "stalls" in summary[0] and "mavlink in=" in summary[0], out
    finally:
        gcs.close()


def test_networks_beyond_254_vehicles_and_mavsdk_flies_one(mavquad_swarm):
    mavsdk_asyncio = pytest.importorskip("mavsdk.asyncio")
    swarm = mavquad_swarm(8, instance_base=250, workers=2, speed=2)
    by_instance = {v["instance"]: v for v in swarm.vehicles}
    v254 = by_instance[254]
    assert v254["sysid"] == 1 and v254["network"] == 1 and v254["gcs_dest"] == network_gcs_port(1) != 14550
    assert by_instance[253]["sysid"] == 254 and by_instance[253]["gcs_dest"] == 14550
    # network 1's ground station hears vehicles 254.. as sysids 1.., with uids unlike network 0's
    gcs1 = listen(network_gcs_port(1))
    try:
        conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{v254['gcs_port']}", source_system=255, dialect="common")
        conn.mav.heartbeat_send(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        conn.mav.command_long_send(1, 1, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0,
                                   mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
        av = conn.recv_match(type="AUTOPILOT_VERSION", blocking=True, timeout=10)
        assert av is not None and av.get_srcSystem() == 1
        # vehicle 0 (sysid 1 too, in network 0) has uid 0x6d71...0001; 254 has its own
        assert av.uid == TelemetryContext(sysid=1, instance=254).uid != TelemetryContext(sysid=1, instance=0).uid
        seen = heartbeats_from(gcs1, {1, 2, 3, 4})
        assert {1, 2, 3, 4} <= set(seen)
        conn.close()
    finally:
        gcs1.close()
    # MAVSDK discovers one vehicle of the swarm where its API link sends, and flies it
    v = by_instance[251]
    asyncio.run(asyncio.wait_for(_mavsdk_takeoff(mavsdk_asyncio, v), 120))


async def _mavsdk_takeoff(mavsdk_asyncio, v: dict) -> None:
    from mavsdk import ComponentType
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    cfg = mavsdk_asyncio.Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with mavsdk_asyncio.Mavsdk(cfg) as m:
        await m.add_any_connection(f"udpin://127.0.0.1:{v['api_dest']}")
        system = await m.first_autopilot(timeout_s=10.0)
        assert system is not None and await system.get_system_id() == v["sysid"]
        action, telemetry = ActionAsync(system), TelemetryAsync(system)
        await action.arm()
        await action.takeoff()
        await first(telemetry.subscribe_position(), lambda p: p.relative_altitude_m > 2.0, 30.0, "a climb above 2 m")
        await action.land()


def test_a_frame_for_another_sysid_is_dropped_before_decoding_and_counted(mavquad_swarm):
    swarm = mavquad_swarm(2, instance_base=300, workers=1, speed=2)
    v = swarm.vehicles[0]
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{v['api_port']}", source_system=255, dialect="common")
    try:
        for _ in range(50):                      # arm another system (sysid 7): QGC sends it everywhere
            conn.mav.command_long_send(7, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        conn.mav.heartbeat_send(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        assert conn.recv_match(type="HEARTBEAT", blocking=True, timeout=10) is not None
        assert conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.0) is None    # nobody answered
        hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=10)
        assert not hb.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    finally:
        conn.close()
    code, out = swarm.stop(timeout_s=30.0)
    assert code == 0
    assert "foreign=50" in out, out


def test_count_zero_is_refused_before_anything_starts():
    res = subprocess.run([sys.executable, "-m", "gcs_bridge.cli", "swarm", "--count", "0", "--no-zenoh"],
                         cwd=REPO, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert "--count must be at least 1" in res.stderr


def test_a_busy_port_in_a_worker_stops_the_swarm_with_its_reason(tmp_path):
    busy = addressing(331).api_bind
    squatter = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    squatter.bind(("127.0.0.1", busy))
    try:
        proc = spawn_mavquad(["swarm", "--count", "40", "--instance-base", "310", "--workers", "2", "--no-zenoh"])
        out, _ = proc.communicate(timeout=90)
    finally:
        squatter.close()
    assert proc.returncode == 1, out
    assert "worker 1" in out and "cannot bind" in out and "Address already in use" in out, out
    assert "mavquad ready:" not in out


def _children(pid: int) -> list[int]:
    kids: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        text = (task / "children").read_text().split()
        kids += [int(k) for k in text]
    return kids


def _python_workers(pid: int) -> list[int]:
    """The swarm's worker processes (spawn also starts a resource tracker)."""
    workers = []
    for kid in _children(pid):
        cmdline = Path(f"/proc/{kid}/cmdline").read_bytes().replace(b"\0", b" ")
        if b"resource_tracker" not in cmdline:
            workers.append(kid)
    return sorted(workers)


def test_a_worker_that_dies_stops_the_swarm_with_a_clear_message(mavquad_swarm):
    swarm = mavquad_swarm(20, instance_base=350, workers=2, speed=1)
    workers = _python_workers(swarm.process.pid)
    assert len(workers) == 2, workers
    os.kill(workers[1], signal.SIGKILL)
    code = swarm.process.wait(timeout=60)
    if swarm.reader is not None:
        swarm.reader.join(10)
    out = "\n".join(swarm.lines)
    assert code == 1, out
    assert "worker 1" in out and "died" in out and "the swarm stopped" in out, out
    assert "mavquad swarm: 20 vehicles on 2 workers" in out            # the summary, from the survivor


def _zenoh_listen(connect: list[str], key: str, duration_s: float) -> subprocess.Popen:
    """tools/zenoh_listen.py in another process: every sample as a JSON line."""
    args = [sys.executable, "-u", "tools/zenoh_listen.py", "--json", "--key", key, "--duration", str(duration_s)]
    for ep in connect:
        args += ["--connect", ep]
    return subprocess.Popen(args, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def _samples(proc: subprocess.Popen, timeout_s: float = 60.0) -> list[dict]:
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    import json

    return [json.loads(line) for line in out.splitlines() if line.startswith("{")]


def test_zenoh_wildcard_and_the_columnar_sample_carry_every_vehicle(mavquad_swarm):
    swarm = mavquad_swarm(30, instance_base=420, workers=2, speed=1, zenoh=True)
    endpoints = [ep for w in swarm.manifest["workers"] for ep in w["zenoh_listen"]]
    assert len(endpoints) == 2                                   # one session per worker
    ids = {int(v["zenoh_key"].rsplit("/", 1)[1]) for v in swarm.vehicles}
    assert ids == set(range(421, 451))                           # the key chunk is 1 + instance
    wildcard = _zenoh_listen(endpoints, "mavquad/*/attitude", 4.0)
    columns = _zenoh_listen(endpoints, "mavquad/swarm/*/state", 4.0)
    attitude = _samples(wildcard)
    state = _samples(columns)
    assert {int(s["key"].split("/")[1]) for s in attitude if "payload" in s} == ids
    assert all(s["payload"]["network"] == 1 for s in attitude if "payload" in s)   # instances 420.. are network 1
    per_worker = {}
    for s in state:
        if "payload" in s:
            per_worker[s["key"]] = s["payload"]
    assert set(per_worker) == {"mavquad/swarm/w0/state", "mavquad/swarm/w1/state"}
    carried = sorted(i for p in per_worker.values() for i in p["vehicle_id"])
    assert carried == sorted(ids)
    for p in per_worker.values():
        n = len(p["vehicle_id"])
        assert all(len(column) == n for column in p.values() if isinstance(column, list))
        assert p["sysid"] == [i - 254 for i in p["vehicle_id"]]      # sysid 1 + instance % 254, in network 1
