"""The zenoh mirror end to end: `mavquad run` in its own process, zenoh sessions
in other processes (tools/zenoh_listen.py, tools/zenoh_fly.py, a small probe
script, `mavquad router`), pymavlink on the API link in this process. No zenoh
session ever opens in the pytest process itself (nothing to hang at exit, and
nothing forks after a session exists).

Instances 20-29 (zenoh peers on 7467-7476, router on 7479), and a swarm of
vehicles in one process (tools/zenoh_swarm.py, on 7478); multicast scouting
off everywhere, loopback only.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")   # before pymavlink: the vehicle speaks MAVLink 2
from pymavlink import mavutil  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
ROUTER_EP = "tcp/127.0.0.1:7479"
ATTITUDE_HZ = 50.0
LOCAL_POSITION_HZ = 30.0


def peer_ep(instance: int) -> str:
    return f"tcp/127.0.0.1:{7447 + instance}"


# ---- the vehicle under test -------------------------------------------------------



@pytest.fixture
def zenoh_vehicle(mavquad_vehicle):
    """``zenoh_vehicle(instance, speed=2, extra=[...])``: conftest's vehicle with its zenoh mirror on."""

    def factory(instance: int, *, speed: float = 2, extra: list[str] | None = None):
        return mavquad_vehicle(instance, speed=speed, extra=extra, zenoh=True)

    return factory


# ---- helpers: processes that hold the zenoh sessions -----------------------------


def spawn(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-u", *args], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)


def finish(proc: subprocess.Popen, timeout_s: float = 30.0) -> tuple[int, str, str]:
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate(timeout=10)
    return proc.returncode, out, err


def listen(connect: list[str], key: str, duration_s: float, *, mode: str = "peer") -> subprocess.Popen:
    args = ["tools/zenoh_listen.py", "--json", "--key", key, "--duration", str(duration_s), "--mode", mode]
    for ep in connect:
        args += ["--connect", ep]
    return spawn(args)


def json_lines(text: str) -> list[dict]:
    return [json.loads(line) for line in text.splitlines() if line.startswith("{")]


PROBE = r'''
import json, sys, time, zenoh
spec = json.loads(sys.argv[1])
conf = zenoh.Config()
conf.insert_json5("mode", json.dumps(spec.get("mode", "peer")))
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("listen/endpoints", "[]")
conf.insert_json5("connect/endpoints", json.dumps(spec["connect"]))
acks, texts = [], []
with zenoh.open(conf) as s:
    sub = s.declare_subscriber(spec["base"] + "/cmd/ack", lambda smp: acks.append(json.loads(smp.payload.to_bytes())))
    sub_texts = s.declare_subscriber(spec["base"] + "/statustext",
                                     lambda smp: texts.append(json.loads(smp.payload.to_bytes())))
    time.sleep(1.0)
    for op, key, payload in spec["ops"]:
        if op == "put":
            s.put(spec["base"] + "/" + key, payload.encode("latin-1"))
            time.sleep(0.05)
        else:
            kw = {} if payload is None else {"payload": payload.encode("latin-1")}
            replies = []
            for r in s.get(spec["base"] + "/" + key, timeout=3.0, **kw):
                if r.ok is not None:
                    replies.append(json.loads(r.ok.payload.to_bytes()))
                else:
                    replies.append({"error": r.err.payload.to_string()})
            print(json.dumps({"get": key, "replies": replies}), flush=True)
    time.sleep(1.0)
    sub.undeclare()
    sub_texts.undeclare()
for a in acks:
    print(json.dumps({"ack": a}), flush=True)
for t in texts:
    print(json.dumps({"statustext": t}), flush=True)
'''


def probe(connect: list[str], base: str, ops: list, timeout_s: float = 60.0) -> tuple[list[dict], list[dict], list[dict]]:
    """Run PROBE in its own process: (get replies, acks seen on cmd/ack, samples of statustext)."""
    proc = spawn(["-c", PROBE, json.dumps({"connect": connect, "base": base, "ops": ops})])
    code, out, err = finish(proc, timeout_s)
    assert code == 0, err
    lines = json_lines(out)
    return ([x for x in lines if "get" in x], [x["ack"] for x in lines if "ack" in x],
            [x["statustext"] for x in lines if "statustext" in x])


class MavlinkApi:
    """pymavlink on the vehicle's API destination port (where the API link sends)."""

    def __init__(self, vehicle) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{vehicle.api_destination}", dialect="common")

    def collect(self, seconds: float, types: tuple[str, ...]) -> list[tuple[float, object]]:
        out = []
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            msg = self.conn.recv_match(type=list(types), blocking=True, timeout=0.2)
            if msg is not None:
                out.append((time.monotonic(), msg))
        return out

    def close(self) -> None:
        self.conn.close()


@pytest.fixture
def mavlink_api():
    opened = []

    def factory(vehicle) -> MavlinkApi:
        m = MavlinkApi(vehicle)
        opened.append(m)
        return m

    yield factory
    for m in opened:
        m.close()


@pytest.fixture
def processes():
    """Processes a test starts (router, subscribers); killed if still running at the end."""
    started: list[subprocess.Popen] = []
    yield started
    for p in started:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.communicate(timeout=10)


def start_router(processes: list) -> subprocess.Popen:
    router = spawn(["-m", "gcs_bridge.cli", "router", "--listen", ROUTER_EP])
    processes.append(router)
    line = router.stdout.readline()
    assert "listening on " + ROUTER_EP in line, line + router.stderr.read()
    return router


def sim_rate_hz(times_ms: list[int]) -> float:
    times = sorted(set(times_ms))
    return (len(times) - 1) / ((times[-1] - times[0]) / 1000.0)


def fields(msg) -> dict:
    d = msg.to_dict()
    del d["mavpackettype"]
    return d


# ---- telemetry ---------------------------------------------------------------------


def test_attitude_and_position_at_the_api_rates_with_the_mavlink_values(zenoh_vehicle, mavlink_api):
    v = zenoh_vehicle(20, speed=5)
    api = mavlink_api(v)
    sub = listen([peer_ep(20)], "mavquad/21/*", duration_s=6.0)
    mav = api.collect(6.5, ("ATTITUDE", "LOCAL_POSITION_NED"))
    code, out, err = finish(sub)
    assert code == 0, err
    samples = [x for x in json_lines(out) if "payload" in x]

    zenoh_by = {"attitude": {}, "local_position_ned": {}}
    for s in samples:
        topic = s["key"].rsplit("/", 1)[-1]
        if topic in zenoh_by:
            zenoh_by[topic][s["payload"]["time_boot_ms"]] = s["payload"]
    # nominal rates, counted in simulated time
    assert sim_rate_hz(list(zenoh_by["attitude"])) == pytest.approx(ATTITUDE_HZ, rel=0.10)
    assert sim_rate_hz(list(zenoh_by["local_position_ned"])) == pytest.approx(LOCAL_POSITION_HZ, rel=0.10)
    assert len(zenoh_by["attitude"]) > 3 * ATTITUDE_HZ

    # same numbers as MAVLink for the same time_boot_ms
    matched = 0
    for _, msg in mav:
        topic = msg.get_type().lower()
        z = zenoh_by[topic].get(msg.time_boot_ms)
        if z is not None:
            mav_fields = fields(msg)
            assert {f: z[f] for f in mav_fields} == mav_fields, topic
            assert {f: z[f] for f in set(z) - set(mav_fields)} == {"sysid": 21, "network": 0}, topic
            matched += 1
    assert matched > 100, f"only {matched} samples in common"


def test_swarm_through_a_router_with_everyone_in_client_mode(zenoh_vehicle, processes):
    start_router(processes)
    client = ["--zenoh-mode", "client", "--zenoh-connect", ROUTER_EP]
    zenoh_vehicle(23, speed=2, extra=client)
    zenoh_vehicle(24, speed=2, extra=client)
    sub = listen([ROUTER_EP], "mavquad/*/attitude", duration_s=3.0, mode="client")
    code, out, err = finish(sub)
    assert code == 0, err
    keys = {s["key"] for s in json_lines(out) if "payload" in s}
    assert keys == {"mavquad/24/attitude", "mavquad/25/attitude"}


def test_liveliness_status_and_only_followed_keys_are_built(zenoh_vehicle, processes):
    sub = listen([peer_ep(21)], "mavquad/22/heartbeat", duration_s=12.0)
    processes.append(sub)
    time.sleep(1.0)
    v = zenoh_vehicle(21, speed=2)
    gets, _, _ = probe([peer_ep(21)], "mavquad/22", [["get", "status", None]])
    status = gets[0]["replies"][0]
    assert status["sysid"] == 22 and status["mode"] == "HOLD" and status["armed"] is False
    assert status["landed_state"] == "ON_GROUND" and status["time_boot_ms"] > 0
    assert set(status) >= {"position_ned_m", "velocity_ned_mps", "attitude", "battery", "setpoint", "counters"}
    zc = status["counters"]["zenoh"]
    assert zc["status_queries"] >= 1
    # only heartbeat has a subscriber (which may still be connecting): the 50 Hz
    # keys are not even built, at most one heartbeat per simulated second is
    assert zc["unsubscribed"] >= 50
    assert zc["published"] <= status["time_boot_ms"] / 1000 + 1, status
    time.sleep(1.0)
    code, _ = v.stop()
    assert code == 0
    code, out, err = finish(sub)
    alive = [x["alive"] for x in json_lines(out) if x.get("key") == "mavquad/22/alive"]
    assert alive == [True, False], out


# ---- commands ------------------------------------------------------------------------


def test_zenoh_velocity_commands_fly_the_vehicle_north(zenoh_vehicle, mavlink_api):
    v = zenoh_vehicle(22, speed=5)
    api = mavlink_api(v)
    fly = spawn(["tools/zenoh_fly.py", "--sysid", "23", "--connect", peer_ep(22),
                 "--altitude", "2", "--speed", "2", "--seconds", "3", "--timeout", "90"])
    positions = []
    deadline = time.monotonic() + 100
    while fly.poll() is None and time.monotonic() < deadline:
        positions += [m for _, m in api.collect(0.5, ("LOCAL_POSITION_NED",))]
    code, out, err = finish(fly)
    assert code == 0, out + err
    assert "OFFBOARD" in out and "landed" in out
    assert max(p.x for p in positions) > 3.0               # moved north, seen over MAVLink
    assert max(p.vx for p in positions) > 1.5
    assert max(-p.z for p in positions) > 1.5              # it did take off
    assert abs(max(abs(p.y) for p in positions)) < 0.5     # and went north, not east


def test_bad_commands_are_rejected_with_a_reason_and_warnings_arrive_as_statustext(zenoh_vehicle):
    zenoh_vehicle(25, speed=2)
    ops = [
        ["put", "cmd/velocity", "{not json"],
        ["put", "cmd/velocity", '{"vx": NaN, "id": 1}'],
        ["put", "cmd/velocity", '{"vx": 100, "id": 2}'],
        ["put", "cmd/mode", '{"mode": "ACRO", "id": 3}'],
        ["put", "cmd/arm", '{"arm": "yes"}'],
        ["put", "cmd/velocity", "\xff\xfe"],
        ["put", "cmd/selfdestruct", "{}"],
        ["get", "cmd/takeoff", '{"altitude": 1e6}'],       # above MQ_ALT_MAX: the vehicle denies it
        ["get", "status", None],
        ["get", "cmd/takeoff", '{"altitude": 1}'],         # accepted, raised to MIS_TAKEOFF_ALT with a warning
    ]
    gets, acks, texts = probe([peer_ep(25)], "mavquad/26", ops)
    assert len(acks) == 9 and [a["accepted"] for a in acks].count(True) == 1
    by_id = {a.get("id"): a for a in acks}
    assert "NaN is not a finite number" in by_id[1]["reason"]
    assert by_id[2]["result"] == "DENIED" and by_id[2]["reason"]          # the vehicle's speed limit
    assert "unknown mode 'ACRO'" in by_id[3]["reason"]
    reasons = " | ".join(a["reason"] for a in acks)
    assert "invalid JSON" in reasons and "true or false" in reasons and "not UTF-8" in reasons
    unknown = [a for a in acks if a["command"] == "selfdestruct"][0]
    assert unknown["result"] == "UNSUPPORTED"
    takeoff = gets[0]["replies"][0]
    assert takeoff["command"] == "takeoff" and takeoff["accepted"] is False and takeoff["reason"]
    counters = gets[1]["replies"][0]["counters"]["zenoh"]
    assert counters["commands"] == 8 and counters["commands_accepted"] == 0
    assert counters["commands_malformed"] + counters["commands_denied"] == 8
    assert gets[2]["replies"][0]["accepted"] is True
    # the vehicle's own words, whole, as STATUSTEXT carries them on MAVLink
    warning = [t for t in texts if "minimum takeoff altitude" in t["text"]]
    assert len(warning) == 1, texts
    assert warning[0]["severity"] == 4 and warning[0]["severity_name"] == "WARNING"
    assert warning[0]["time_boot_ms"] > 0


# ---- failure does not reach the flight ------------------------------------------------


def wall_rate_and_gap(samples: list[tuple[float, object]]) -> tuple[float, float]:
    times = [t for t, _ in samples]
    gaps = [b - a for a, b in zip(times, times[1:])]
    return (len(times) - 1) / (times[-1] - times[0]), max(gaps)


@pytest.mark.parametrize("victim", ["router", "subscriber"])
def test_killing_the_router_or_a_subscriber_does_not_disturb_mavlink(victim, zenoh_vehicle, mavlink_api, processes):
    instance = 26 if victim == "router" else 27
    sysid = instance + 1
    if victim == "router":
        start_router(processes)
        v = zenoh_vehicle(instance, speed=2, extra=["--zenoh-mode", "client", "--zenoh-connect", ROUTER_EP])
        sub = listen([ROUTER_EP], f"mavquad/{sysid}/*", duration_s=60.0, mode="client")
    else:
        v = zenoh_vehicle(instance, speed=2)
        sub = listen([peer_ep(instance)], f"mavquad/{sysid}/*", duration_s=60.0)
    processes.append(sub)
    api = mavlink_api(v)
    before = api.collect(3.0, ("ATTITUDE",))
    target = processes[0] if victim == "router" else sub
    os.killpg(target.pid, signal.SIGKILL)
    after = api.collect(4.0, ("ATTITUDE",))
    rate_before, _ = wall_rate_and_gap(before)
    rate_after, gap_after = wall_rate_and_gap(after)
    # "not disturbed" is relative to the same vehicle just before (an absolute wall
    # rate would measure the machine's load, not the vehicle)
    assert rate_after == pytest.approx(rate_before, rel=0.20)
    assert gap_after < 0.25, f"MAVLink paused {gap_after:.2f} s after the {victim} died"
    assert sim_rate_hz([m.time_boot_ms for _, m in after]) == pytest.approx(ATTITUDE_HZ, rel=0.10)
    t0 = time.monotonic()
    code, out = v.stop()
    assert code == 0, out
    assert time.monotonic() - t0 < 10.0          # no hang at exit
    if victim == "router":
        assert "lost the router" in out


def test_a_busy_zenoh_port_leaves_the_vehicle_flying_without_zenoh(zenoh_vehicle, mavlink_api, processes):
    # something else already listens on instance 28's zenoh port
    squatter = spawn(["-c", "import socket, time; s = socket.socket(); s.bind(('127.0.0.1', 7475)); s.listen(); "
                            "print('up', flush=True); time.sleep(60)"])
    processes.append(squatter)
    assert squatter.stdout.readline().strip() == "up"
    v = zenoh_vehicle(28, speed=2)
    assert any("zenoh: cannot start" in line and "flies on without zenoh" in line for line in v.banner), v.banner
    api = mavlink_api(v)
    assert len(api.collect(1.5, ("ATTITUDE",))) > 100
    code, _ = v.stop()
    assert code == 0


def test_a_client_whose_router_comes_later_joins_it(zenoh_vehicle, processes):
    v = zenoh_vehicle(29, speed=2, extra=["--zenoh-mode", "client", "--zenoh-connect", ROUTER_EP])
    assert any("no router reachable" in line for line in v.banner), v.banner
    start_router(processes)
    sub = listen([ROUTER_EP], "mavquad/30/attitude", duration_s=4.0, mode="client")
    code, out, err = finish(sub)
    assert code == 0, err
    assert len([s for s in json_lines(out) if "payload" in s]) > 50


# ---- a swarm worker: many vehicles on one session -------------------------------------

SWARM_EP = "tcp/127.0.0.1:7478"        # instance 31's peer port; no test runs instance 31 with zenoh
SWARM_INSTANCES = (253, 254, 255)      # ids 254, 255, 256: sysid 254 in network 0, then sysids 1, 2 in network 1
SWARM_IDS = tuple(1 + i for i in SWARM_INSTANCES)

SWARM_PROBE = r'''
import json, queue, sys, time, zenoh
spec = json.loads(sys.argv[1])
conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("listen/endpoints", "[]")
conf.insert_json5("connect/endpoints", json.dumps([spec["connect"]]))
conf.insert_json5("connect/timeout_ms", "-1")
conf.insert_json5("connect/exit_on_failure", "false")
got = queue.SimpleQueue()
out = {"attitude": {}, "swarm": [], "acks": [], "alive": []}
want = set(spec["ids"])

def take(timeout):
    try:
        kind, key, data = got.get(timeout=timeout)
    except queue.Empty:
        return
    if kind == "alive":
        out["alive"].append(key)
    elif key.endswith("/attitude"):
        out["attitude"][key] = json.loads(data)
    elif "/swarm/" in key:
        out["swarm"].append(json.loads(data))
    elif key.endswith("/cmd/ack"):
        out["acks"].append(json.loads(data))

def until(done, seconds):
    end = time.monotonic() + seconds
    while not done() and time.monotonic() < end:
        take(0.05)

with zenoh.open(conf) as s:
    put = lambda kind: (lambda smp: got.put((kind, str(smp.key_expr), smp.payload.to_bytes())))
    subs = [s.declare_subscriber(k, put("data")) for k in ("mavquad/*/attitude", "mavquad/swarm/*/state",
                                                             "mavquad/*/cmd/ack")]
    subs.append(s.liveliness().declare_subscriber("mavquad/*/alive", put("alive"), history=True))
    until(lambda: {int(k.split("/")[1]) for k in out["attitude"]} == want and out["swarm"]
          and len(out["alive"]) == len(want), 30.0)
    out["command"] = [json.loads(r.ok.payload.to_bytes()) for r in
                      s.get(spec["command_key"], payload=spec["command"], timeout=5.0) if r.ok is not None]
    acked_ms = out["command"][0]["time_boot_ms"] if out["command"] else 0
    until(lambda: out["swarm"][-1]["time_boot_ms"][0] > acked_ms and out["acks"], 10.0)
    out["status"] = [json.loads(r.ok.payload.to_bytes()) for r in s.get("mavquad/*/status", timeout=5.0)
                     if r.ok is not None]
    for sub in subs:
        sub.undeclare()
print(json.dumps(out), flush=True)
'''


def start_swarm(processes: list, *extra: str) -> subprocess.Popen:
    """tools/zenoh_swarm.py serving SWARM_INSTANCES; returns once it says it is ready (bounded)."""
    host = spawn(["tools/zenoh_swarm.py", "--vehicles", str(len(SWARM_INSTANCES)),
                  "--first-instance", str(SWARM_INSTANCES[0]), "--listen", SWARM_EP, "--worker", "w0",
                  "--duration", "300", *extra])
    processes.append(host)
    lines: list[str] = []
    ready = threading.Event()

    def read() -> None:
        for line in host.stdout:
            lines.append(line)
            if line.startswith("zenoh_swarm ready:"):
                ready.set()
        ready.set()

    threading.Thread(target=read, daemon=True).start()
    assert ready.wait(30.0) and host.poll() is None, "".join(lines) + host.stderr.read()
    return host


def test_one_session_mirrors_several_vehicles_and_a_command_reaches_one_only(processes):
    host = start_swarm(processes, "--speed", "2")
    spec = {"connect": SWARM_EP, "ids": list(SWARM_IDS), "command_key": "mavquad/255/cmd/mode",
            "command": json.dumps({"mode": "LAND", "id": "only-255"})}
    code, out, err = finish(spawn(["-c", SWARM_PROBE, json.dumps(spec)]), timeout_s=90)
    assert code == 0, err
    seen = json.loads(out.splitlines()[-1])

    # mavquad/*/attitude follows every vehicle, and each payload says which MAVLink system it is
    assert set(seen["attitude"]) == {f"mavquad/{i}/attitude" for i in SWARM_IDS}
    ident = {key.split("/")[1]: (a["sysid"], a["network"]) for key, a in seen["attitude"].items()}
    assert ident == {"254": (254, 0), "255": (1, 1), "256": (2, 1)}
    assert sorted(seen["alive"]) == [f"mavquad/{i}/alive" for i in SWARM_IDS]

    # one columnar sample carries them all, in equal-length arrays
    first, last = seen["swarm"][0], seen["swarm"][-1]
    assert {len(v) for v in first.values()} == {3}
    assert first["vehicle_id"] == list(SWARM_IDS) and first["sysid"] == [254, 1, 2] and first["network"] == [0, 1, 1]
    assert len(set(first["lon"])) == 3          # homes 5 m apart, east

    # the command on vehicle 255's key: acked by it, and it alone changed mode
    (ack,) = seen["command"]
    assert ack["accepted"] is True and ack["id"] == "only-255" and (ack["sysid"], ack["network"]) == (1, 1)
    assert [a["id"] for a in seen["acks"]] == ["only-255"]
    assert last["mode"] == ["HOLD", "LAND", "HOLD"]
    status = {s["vehicle_id"]: s for s in seen["status"]}
    assert set(status) == set(SWARM_IDS)
    assert {i: s["mode"] for i, s in status.items()} == {254: "HOLD", 255: "LAND", 256: "HOLD"}
    assert status[255]["counters"]["zenoh"]["commands_accepted"] == 1
    assert status[254]["counters"]["zenoh"]["commands"] == 0
    # only attitude has a follower: nothing else of any vehicle was built
    for s in status.values():
        zc = s["counters"]["zenoh"]
        assert zc["published"] <= ATTITUDE_HZ * s["time_boot_ms"] / 1000 + 1, zc
        assert zc["unsubscribed"] > zc["published"], zc

    host.send_signal(signal.SIGTERM)
    code, out, err = finish(host)
    assert code == 0, out + err
