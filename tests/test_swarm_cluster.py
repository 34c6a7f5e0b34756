"""`mavquad swarm` on Ray: two actors on a local Ray, and a Ray cluster over two hosts.

Real parts only: `mavquad swarm --ray ...` and `mavquad router` as processes,
real Ray (a local one the swarm starts, or `ray start` heads and nodes), real
pymavlink clients and a real zenoh client session in another process.

* Local Ray: 2 actors on 127.0.0.1; a client flies one vehicle of each over its
  own API port; a SIGTERM to the swarm's process group stops it cleanly and no
  process of its Ray outlives it.
* Two hosts (network namespaces on a private veth /30, see netns.py): a Ray head,
  `mavquad router` and the swarm's driver on host A, a Ray worker node on host B.
  Each node offers one CPU, so the two one-CPU actors must take one node each.
  A ground station on A flies a vehicle that lives on B, and a zenoh client on A
  receives that vehicle's telemetry through the router. Where the machine
  refuses namespaces the test is skipped and says why.

Instances 500-503 (local) and 520-523 (two hosts). Every wait is bounded in
wall time and in iterations; progress is measured in the vehicles' simulated
time and positions, never with sleeps.

Run as a script, this file is also the ground station and the zenoh listener
that the two-host test starts inside host A (each prints JSON lines, the last
one ``{"ok": ...}``)::

    python tests/test_swarm_cluster.py fly --url udpout:HOST:PORT --sysid N
    python tests/test_swarm_cluster.py listen --connect tcp/HOST:7446 --key K [--key K2]
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import secrets
import shutil
import signal
import sys
import tempfile
import time
from pathlib import Path

import pytest

from netns import two_hosts  # noqa: F401  (the fixture)
from test_two_hosts import json_lines, python

START_S = 30.0            # a router prints its ready line within this
SWARM_START_S = 120.0     # a swarm on Ray prints its ready line within this
RAY_START_S = 90.0        # `ray start` says "Ray runtime started" within this
RAY_PORT = 6379           # the head's GCS port, inside host A's namespace
ROUTER_PORT = 7446
FLIGHT_WALL_S = 90.0      # bound on a whole flight (and on the listener beside it)
LEFTOVER_WAIT_S = 15.0    # Ray's processes are gone within this of the swarm's exit
MAX_POLLS = 100_000
MAX_SAMPLES = 1_000_000
ATTITUDE_SAMPLES = 20
CLIMB_MM = 2000           # relative_alt (mm) that shows the take-off on zenoh


def ray_cli() -> Path:
    pytest.importorskip("ray", reason="the Ray tests need the cluster extra: pip install -e '.[cluster]'")
    cli = Path(sys.executable).with_name("ray")
    if not cli.exists():
        pytest.skip(f"no ray command beside {sys.executable}")
    return cli


def summary_line(out: str, count: int, workers: int) -> str | None:
    return next((line for line in out.splitlines()
                 if line.startswith(f"mavquad swarm: {count} vehicles on {workers} workers")), None)


# ---- the processes a local Ray leaves, if any ---------------------------------------------------


def _stat(pid: int) -> tuple[str, int] | None:
    """(state, session id) of a process, None if it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2:].split()       # after "pid (comm) "
    return fields[0], int(fields[3])


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode("utf-8", "replace")
    except OSError:
        return ""


def processes_of(session: int, marker: str) -> list[tuple[int, str]]:
    """Live processes (zombies excluded) in ``session``, or whose command line names
    ``marker`` (the Ray temp dir: every Ray process of that cluster names it)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        pid = int(entry.name)
        st = _stat(pid)
        if st is None or st[0] == "Z" or pid == os.getpid():
            continue
        cmd = _cmdline(pid)
        if st[1] == session or marker in cmd:
            found.append((pid, cmd[:160]))
    return found


def wait_until_gone(session: int, marker: str, wall_s: float) -> list[tuple[int, str]]:
    end = time.monotonic() + wall_s
    left = processes_of(session, marker)
    for _ in range(MAX_POLLS):
        if not left or time.monotonic() > end:
            break
        time.sleep(0.1)
        left = processes_of(session, marker)
    return left


# ---- 1. a local Ray, two actors -------------------------------------------------------------------


def test_swarm_on_a_local_ray_two_actors_fly_and_stop_cleanly(mavquad_swarm, monkeypatch):
    pytest.importorskip("ray", reason="the Ray tests need the cluster extra: pip install -e '.[cluster]'")
    from test_mavlink_e2e import Client, take_off

    temp_dir = tempfile.mkdtemp(prefix="mqray-")        # short: Ray's socket paths live under it
    monkeypatch.setenv("RAY_TMPDIR", temp_dir)          # the swarm's local Ray keeps its files there
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    swarm = None
    try:
        swarm = mavquad_swarm(4, instance_base=500, workers=2, speed=2, extra=["--ray", "local"])
        assert any("on 2 Ray actors" in line for line in swarm.banner), swarm.banner
        workers = swarm.manifest["workers"]
        assert [w["worker"] for w in workers] == [0, 1]
        assert [w["instances"] for w in workers] == [[500, 501], [502, 503]]
        assert {w["host"] for w in workers} == {"127.0.0.1"}
        vehicles = swarm.vehicles
        assert [v["instance"] for v in vehicles] == [500, 501, 502, 503]
        chosen = [next(v for v in vehicles if v["worker"] == w) for w in (0, 1)]
        for v in chosen:
            client = Client(f"udpout:127.0.0.1:{v['api_port']}", v["sysid"])
            try:
                client.send_heartbeat()
                client.wait_type("HEARTBEAT", lambda m, s=v["sysid"]: m.get_srcSystem() == s)
                start = client.wait_type("LOCAL_POSITION_NED")
                take_off(client)
                up = client.wait_type("LOCAL_POSITION_NED")
                assert -start.z < 0.5 and -up.z > 2.0, (v, start, up)        # z is down
            finally:
                client.close()
        code, out = swarm.stop(timeout_s=30.0)
        assert code == 0, out
        line = summary_line(out, 4, 2)
        assert line and "workers reporting 2/2" in line and "mavlink in=" in line, out
        assert list(Path(temp_dir).glob("ray/session_*")), "the local Ray did not use RAY_TMPDIR"
        left = wait_until_gone(swarm.process.pid, temp_dir, LEFTOVER_WAIT_S)
        assert not left, f"Ray processes left behind: {left}"
    finally:
        if swarm is not None:
            swarm.stop(timeout_s=30.0)
            for pid, _ in processes_of(swarm.process.pid, temp_dir):   # only this swarm's, never `ray stop`
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        shutil.rmtree(temp_dir, ignore_errors=True)


# ---- 2. two hosts, a Ray cluster of two nodes -----------------------------------------------------


class RayCluster:
    """A Ray head on host A and a worker node on host B, one logical CPU each."""

    def __init__(self, a, b, address: str, env: dict[str, str], temp_dir: str) -> None:
        self.a, self.b, self.address, self.env, self.temp_dir = a, b, address, env, temp_dir
        self.started: list = []          # the worker node first: the stop order

    def stop(self) -> None:
        # SIGTERM to `ray start --block` alone lets it drain and stop its own processes,
        # the worker node before the head (never `ray stop`: it ends every Ray on the machine)
        for ray_start in self.started:
            ray_start.stop(group=False)


@pytest.fixture
def ray_cluster(two_hosts):
    cli = ray_cli()
    a, b = two_hosts
    temp_dir = tempfile.mkdtemp(prefix="mqray-")
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0", RAY_AUTH_MODE="token",
               RAY_AUTH_TOKEN=secrets.token_hex(32), PYTHONUNBUFFERED="1", MAVLINK20="1")
    # one CPU per node: the swarm's two one-CPU actors fit only one on each
    common = ["--num-cpus", "1", "--object-store-memory", str(80 << 20), "--disable-usage-stats", "--block"]
    cluster = RayCluster(a, b, f"{a.address}:{RAY_PORT}", env, temp_dir)
    try:
        head = a.spawn([str(cli), "start", "--head", "--node-ip-address", a.address, "--port", str(RAY_PORT),
                        "--include-dashboard", "false", "--temp-dir", temp_dir, *common], env=env)
        cluster.started.insert(0, head)
        assert head.wait_for(lambda line: "Ray runtime started" in line, RAY_START_S), head.output()
        node = b.spawn([str(cli), "start", "--address", cluster.address, "--node-ip-address", b.address, *common],
                       env=env)
        cluster.started.insert(0, node)
        assert node.wait_for(lambda line: "Ray runtime started" in line, RAY_START_S), node.output()
        yield cluster
    finally:
        cluster.stop()
        for host in (b, a):
            host.stop_all()          # whatever is left
        shutil.rmtree(temp_dir, ignore_errors=True)


def test_two_hosts_ground_station_on_a_flies_a_vehicle_of_a_ray_worker_on_b(ray_cluster, tmp_path):
    c = ray_cluster
    a, b = c.a, c.b
    router_ep = f"tcp/{a.address}:{ROUTER_PORT}"
    router = a.spawn(python("-m", "gcs_bridge.cli", "router", "--listen", router_ep))
    assert router.wait_for("mavquad router: listening", START_S), router.output()

    manifest_path = tmp_path / "manifest.json"
    swarm = a.spawn(python("-m", "gcs_bridge.cli", "swarm", "--count", "4", "--workers", "2", "--ray", c.address,
                           "--instance-base", "520", "--gcs-host", a.address, "--zenoh-mode", "client",
                           "--zenoh-connect", router_ep, "--manifest", str(manifest_path), "--speed", "2"),
                    env=c.env)
    ready = swarm.wait_for("mavquad ready:", SWARM_START_S)
    assert ready, swarm.output()
    assert f"hosts={a.address},{b.address}" in ready, ready
    manifest = json.loads(manifest_path.read_text())
    hosts = {w["worker"]: w["host"] for w in manifest["workers"]}
    assert sorted(hosts.values()) == sorted([a.address, b.address]), manifest["workers"]   # one on each host
    remote = next(v for v in manifest["vehicles"] if v["host"] == b.address)
    assert remote["zenoh_key"] == f"mavquad/{remote['instance'] + 1}"

    # the zenoh client on A, through the router, follows the vehicle on B while it flies
    listener = a.spawn(python(__file__, "listen", "--connect", router_ep,
                              "--key", f"{remote['zenoh_key']}/attitude",
                              "--key", f"{remote['zenoh_key']}/global_position_int",
                              "--count", str(ATTITUDE_SAMPLES), "--climb-mm", str(CLIMB_MM),
                              "--wall-s", str(FLIGHT_WALL_S)), env=c.env)
    assert listener.wait_for(lambda line: line.startswith('{"subscribed"'), START_S), listener.output()
    gcs = a.run(python(__file__, "fly", "--url", f"udpout:{b.address}:{remote['api_port']}",
                       "--sysid", str(remote["sysid"]), "--wall-s", str(FLIGHT_WALL_S)),
                timeout_s=FLIGHT_WALL_S + 30, env=c.env)
    flight = json_lines(gcs.stdout)
    assert flight and flight[-1].get("ok") is True, gcs.stdout + gcs.stderr + swarm.output()
    flight = flight[-1]
    assert flight["start_alt_m"] < 0.5 and flight["alt_m"] > 2.0 and flight["armed"], flight

    assert listener.wait(FLIGHT_WALL_S) == 0, listener.output()
    heard = json_lines(listener.output())[-1]
    assert heard["ok"] is True, listener.output()
    attitude = f"{remote['zenoh_key']}/attitude"
    assert heard["counts"][attitude] >= ATTITUDE_SAMPLES, heard
    assert {"roll", "pitch", "yaw", "time_boot_ms"} <= set(heard["fields"][attitude]), heard
    assert heard["sysids"] == [remote["sysid"]], heard
    assert heard["max_relative_alt_mm"] > CLIMB_MM, heard          # the take-off, seen on zenoh
    assert router.wait_for(lambda line: "client" in line and "connected" in line, 5), router.output()

    assert swarm.stop(timeout_s=30.0) == 0, swarm.output()      # SIGTERM to its group: a clean stop
    line = summary_line(swarm.output(), 4, 2)
    assert line and "workers reporting 2/2" in line, swarm.output()
    assert router.stop() == 0, router.output()
    c.stop()
    for host in (a, b):             # the Ray nodes stopped their own processes: nothing is left
        left = host.pids()
        assert not left, f"left in {host.name}: {[(p, _cmdline(p)[:120]) for p in left]}"


# ---- script mode: the ground station and the zenoh listener for host A ---------------------------


def say(**fields) -> None:
    print(json.dumps(fields), flush=True)


def fly_main(args: argparse.Namespace) -> int:
    """Arm and take off the vehicle at ``--url``; print its altitude before and after."""
    from pymavlink.dialects.v20 import common as mavlink2

    from test_mavlink_e2e import Client, take_off

    end = time.monotonic() + args.wall_s       # each wait of Client is bounded on its own, too
    client = Client(args.url, args.sysid)
    try:
        client.send_heartbeat()
        client.wait_type("HEARTBEAT", lambda m: m.get_srcSystem() == args.sysid)
        start = client.wait_type("LOCAL_POSITION_NED")
        take_off(client)
        up = client.wait_type("LOCAL_POSITION_NED")
        hb = client.wait_type("HEARTBEAT", lambda m: m.get_srcSystem() == args.sysid)
        say(ok=time.monotonic() <= end, start_alt_m=-start.z, alt_m=-up.z, sim_ms=client.sim_ms,
            armed=bool(hb.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED))
        return 0
    except (Exception, pytest.fail.Exception) as exc:
        say(ok=False, error=f"{type(exc).__name__}: {exc}", texts=client.texts[-5:])
        return 1
    finally:
        client.close()


def listen_main(args: argparse.Namespace) -> int:
    """A zenoh client session: count the samples of ``--key``s until ``--count``
    attitude samples and a relative_alt above ``--climb-mm`` came, or ``--wall-s``."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    conf.insert_json5("listen/endpoints", "[]")
    samples: queue.SimpleQueue = queue.SimpleQueue()
    counts = {key: 0 for key in args.key}
    fields: dict[str, list[str]] = {}
    sysids: set[int] = set()
    max_alt = None
    end = time.monotonic() + args.wall_s

    def done() -> bool:
        attitude = sum(n for key, n in counts.items() if key.endswith("/attitude"))
        return attitude >= args.count and max_alt is not None and max_alt > args.climb_mm

    with zenoh.open(conf) as session:
        subs = [session.declare_subscriber(key, lambda s: samples.put((str(s.key_expr), s.payload.to_bytes())))
                for key in args.key]
        say(subscribed=args.key)
        try:
            for _ in range(MAX_SAMPLES):
                left = end - time.monotonic()
                if done() or left <= 0:
                    break
                try:
                    key, data = samples.get(timeout=min(0.5, left))
                except queue.Empty:
                    continue
                payload = json.loads(data)
                counts[key] = counts.get(key, 0) + 1
                fields.setdefault(key, sorted(payload))
                if "sysid" in payload:
                    sysids.add(payload["sysid"])
                if "relative_alt" in payload:
                    max_alt = payload["relative_alt"] if max_alt is None else max(max_alt, payload["relative_alt"])
        finally:
            for sub in subs:
                sub.undeclare()
    say(ok=done(), counts=counts, fields=fields, sysids=sorted(sysids), max_relative_alt_mm=max_alt)
    return 0 if done() else 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="the two-host test's ground station and zenoh listener")
    sub = ap.add_subparsers(dest="what", required=True)
    fly = sub.add_parser("fly", help="arm and take off one vehicle over pymavlink")
    fly.add_argument("--url", required=True, help="pymavlink connection string, e.g. udpout:HOST:PORT")
    fly.add_argument("--sysid", type=int, required=True)
    fly.add_argument("--wall-s", type=float, default=FLIGHT_WALL_S)
    listen = sub.add_parser("listen", help="follow keys as a zenoh client of a router")
    listen.add_argument("--connect", action="append", required=True, metavar="EP")
    listen.add_argument("--key", action="append", required=True)
    listen.add_argument("--count", type=int, default=ATTITUDE_SAMPLES, help="attitude samples to wait for")
    listen.add_argument("--climb-mm", type=int, default=CLIMB_MM, help="relative_alt to wait for")
    listen.add_argument("--wall-s", type=float, default=FLIGHT_WALL_S)
    args = ap.parse_args(argv)
    return fly_main(args) if args.what == "fly" else listen_main(args)


if __name__ == "__main__":
    sys.exit(main())
