"""Two hosts (network namespaces on a private veth /30, see netns.py): the
ground station and the zenoh router on host A, the vehicle on host B; and a
Ray cluster of two nodes, its head on A, on which swarm workers spread.

Everything runs in real processes inside the namespaces: `mavquad router`,
`mavquad run`, a pymavlink ground station (two_host_gcs.py) and
tools/zenoh_listen.py as a zenoh client. The vehicle's addresses are those of
host B, so nothing here crosses loopback: MAVLink and zenoh go over the veth.
Each namespace has its own ports, so the default ports do not collide with
the loopback tests running beside these.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import socket
import sys
import tempfile
from pathlib import Path

import pytest

import netns
from netns import two_hosts  # noqa: F401  (the fixture)

START_S = 30.0          # a process prints its ready line within this
FLIGHT_WALL_S = 90.0    # the ground station's own bound on the whole flight
ROUTER_PORT = 7446
GCS_PORT = 14550
RAY_PORT = 6379         # the head's GCS port, inside host A's namespace
RAY_START_S = 90.0      # `ray start` says "Ray runtime started" within this
RAY_OBJECT_STORE = 80 << 20


def python(*args: str) -> list[str]:
    return [sys.executable, "-u", *args]


def json_lines(text: str) -> list[dict]:
    out = []
    for line in text.splitlines():
        if line.startswith("{"):
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                pass
    return out


def test_the_hosts_reach_each_other_over_the_veth_only(two_hosts):
    a, b = two_hosts
    assert a.address != b.address
    listing = a.run(["ip", "-4", "-o", "address"], timeout_s=10).stdout
    assert f"inet {a.address}/30" in listing and "127.0.0.1/8" in listing
    assert len([line for line in listing.splitlines() if "inet " in line]) == 2, listing
    echo = b.spawn(python("-c", (
        "import socket,sys\n"
        "s=socket.socket(socket.AF_INET,socket.SOCK_DGRAM); s.bind((sys.argv[1],0)); s.settimeout(20)\n"
        "print('port', s.getsockname()[1], flush=True)\n"
        "d,p=s.recvfrom(100); s.sendto(d.upper()+b' '+p[0].encode(),p)\n"), b.address))
    line = echo.wait_for("port ", START_S)
    assert line is not None, echo.output()
    port = int(line.split()[1])
    probe = a.run(python("-c", (
        "import socket,sys\n"
        "s=socket.socket(socket.AF_INET,socket.SOCK_DGRAM); s.settimeout(10)\n"
        "s.sendto(b'hello',(sys.argv[1],int(sys.argv[2]))); print(s.recvfrom(100)[0].decode())\n"),
        b.address, str(port)), timeout_s=30)
    assert probe.stdout.strip() == f"HELLO {a.address}", probe.stderr
    assert echo.wait(10) == 0
    # the namespace is not the caller's: its ports are free even where loopback tests bind them
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))


def test_namespaces_left_by_a_run_that_is_gone_are_removed(two_hosts):
    dead_pid = int(Path("/proc/sys/kernel/pid_max").read_text()) + 1       # no process has it
    stale = f"{netns.PREFIX}{dead_pid}-0-a"
    netns._ip("netns", "add", stale)
    try:
        assert stale in netns.remove_stale_namespaces()
        listing = netns._ip("netns", "list").stdout
        assert stale not in listing
        assert all(host.name in listing for host in two_hosts)             # a live run's stay
    finally:
        netns._ip("netns", "delete", stale, check=False)


def test_ground_station_on_a_flies_the_vehicle_on_b_and_zenoh_crosses_the_router(two_hosts):
    a, b = two_hosts
    router_ep = f"tcp/{a.address}:{ROUTER_PORT}"
    router = a.spawn(python("-m", "gcs_bridge.cli", "router", "--listen", router_ep))
    assert router.wait_for("mavquad router: listening", START_S), router.output()

    listener = a.spawn(python("tools/zenoh_listen.py", "--json", "--mode", "client", "--connect", router_ep,
                              "--key", "mavquad/1/attitude", "--count", "20", "--duration", str(FLIGHT_WALL_S)))
    vehicle = b.spawn(python("-m", "gcs_bridge.cli", "run", "--bind", b.address, "--speed", "5",
                             "--out", f"udp:{a.address}:{GCS_PORT}",
                             "--zenoh-mode", "client", "--zenoh-connect", router_ep))
    ready = vehicle.wait_for("mavquad ready:", START_S)
    assert ready, vehicle.output()

    gcs = a.run(python("tests/two_host_gcs.py", "--url", f"udpin:{a.address}:{GCS_PORT}",
                       "--wall-s", str(FLIGHT_WALL_S)), timeout_s=FLIGHT_WALL_S + 30)
    report = json_lines(gcs.stdout)
    assert report and report[-1].get("ok") is True, gcs.stdout + gcs.stderr + vehicle.output()
    flight = report[-1]
    assert {host for host, _ in flight["vehicle"]} == {b.address}    # the frames came from host B
    assert -flight["took_off"][2] > 2.0                 # up (z is down)
    assert flight["north"][0] - flight["took_off"][0] > 2.0

    assert listener.wait(FLIGHT_WALL_S) == 0, listener.output()
    samples = [s for s in json_lines(listener.output()) if "payload" in s]
    assert len(samples) == 20, listener.output()
    assert {s["key"] for s in samples} == {"mavquad/1/attitude"}
    assert all({"roll", "pitch", "yaw", "time_boot_ms"} <= set(s["payload"]) for s in samples)
    assert router.wait_for(lambda line: "client" in line and "connected" in line, 5), router.output()

    assert vehicle.stop() == 0, vehicle.output()
    assert router.stop() == 0, router.output()


# ---- Ray across the two hosts -----------------------------------------------------------------


@pytest.fixture
def ray_two_nodes(two_hosts):
    """A Ray head on host A and a worker node on host B (``ray start --block`` in each
    namespace), 2 logical CPUs each, dashboard and usage stats off, token auth with
    a token made for this test; yields (a, b, head address, env)."""
    pytest.importorskip("ray", reason="the Ray tests need the cluster extra: pip install -e '.[cluster]'")
    ray_cli = Path(sys.executable).with_name("ray")
    if not ray_cli.exists():
        pytest.skip(f"no ray command beside {sys.executable}")
    a, b = two_hosts
    temp_dir = tempfile.mkdtemp(prefix="mqray-")      # short: Ray's socket paths live under it
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0", RAY_AUTH_MODE="token",
               RAY_AUTH_TOKEN=secrets.token_hex(32), PYTHONUNBUFFERED="1")
    common = ["--num-cpus", "2", "--object-store-memory", str(RAY_OBJECT_STORE), "--disable-usage-stats", "--block"]
    address = f"{a.address}:{RAY_PORT}"
    started = []
    try:
        head = a.spawn([str(ray_cli), "start", "--head", "--node-ip-address", a.address, "--port", str(RAY_PORT),
                        "--include-dashboard", "false", "--temp-dir", temp_dir, *common], env=env)
        started.insert(0, head)
        assert head.wait_for(lambda line: "Ray runtime started" in line, RAY_START_S), head.output()
        node = b.spawn([str(ray_cli), "start", "--address", address, "--node-ip-address", b.address, *common], env=env)
        started.insert(0, node)
        assert node.wait_for(lambda line: "Ray runtime started" in line, RAY_START_S), node.output()
        yield a, b, address, env
    finally:
        # the worker node first, then the head: SIGTERM to `ray start --block` alone lets
        # it drain and stop its own processes (a signal to its whole group at once
        # leaves the head draining towards a GCS that is already gone)
        for ray_start in started:
            ray_start.stop(group=False)
        for host in (b, a):
            host.stop_all()          # whatever is left
        shutil.rmtree(temp_dir, ignore_errors=True)


def test_ray_spreads_two_workers_over_the_two_hosts(ray_two_nodes):
    a, b, address, env = ray_two_nodes
    driver = a.run(python("tests/two_host_ray_driver.py", "--address", address, "--node-ip", a.address,
                          "--nodes", "2", "--workers", "2", "--strategy", "SPREAD"), timeout_s=180, env=env)
    lines = json_lines(driver.stdout)
    assert lines and lines[-1]["ok"] is True, driver.stdout + driver.stderr
    result = lines[-1]
    assert result["nodes"] == sorted([a.address, b.address])
    outcomes = result["outcomes"]
    assert [o["status"] for o in outcomes] == ["done", "done"]
    assert sorted(o["node_ip"] for o in outcomes) == sorted([a.address, b.address])   # one on each host
    for o, answer in zip(outcomes, result["answers"]):
        assert answer["worker"] == o["index"] and answer["node_ip"] == o["node_ip"] == answer["from"][0]
        assert answer["pid"] == o["pid"] and o["result"] == {"answered": 1, "stopped": True}
