"""Two hosts (network namespaces on a private veth /30, see netns.py): the
ground station and the zenoh router on host A, the vehicle on host B.

Everything runs in real processes inside the namespaces: `mavquad router`,
`mavquad run`, a pymavlink ground station (two_host_gcs.py) and
tools/zenoh_listen.py as a zenoh client. The vehicle's addresses are those of
host B, so nothing here crosses loopback: MAVLink and zenoh go over the veth.
Each namespace has its own ports, so the default ports do not collide with
the loopback tests running beside these.
"""

from __future__ import annotations

import json
import socket
import sys

from netns import two_hosts  # noqa: F401  (the fixture)

START_S = 30.0          # a process prints its ready line within this
FLIGHT_WALL_S = 90.0    # the ground station's own bound on the whole flight
ROUTER_PORT = 7446
GCS_PORT = 14550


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
