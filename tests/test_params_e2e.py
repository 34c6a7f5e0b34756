"""Parameters that survive, end to end: `mavquad run --params-file` and `mavquad swarm
--params-dir` in subprocesses, a real pymavlink client over loopback UDP.

Instances 620-639 belong to this module (the swarm layout's ports: they are read
from the ready line and the manifest, never computed here). Every loop is bounded
in messages and wall time; nothing sleeps.
"""

from __future__ import annotations

import os
import signal
import socket
import time
from pathlib import Path

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from conftest import RunningProcess, spawn_mavquad, start_swarm
from vehicle.params import PARAMS
from vehicle.params_file import ParamsFile, read_params_file

WALL_LIMIT_S = 60.0
MAX_MESSAGES = 200_000
START_TIMEOUT_S = 30.0
DEFAULTS = {p.name: p.default for p in PARAMS}
STORAGE = mavlink2.MAV_CMD_PREFLIGHT_STORAGE


def _f32(x: float) -> float:
    import struct

    return struct.unpack("<f", struct.pack("<f", x))[0]


class Vehicle:
    """`mavquad run` with its ports and sysid as its ready line states them."""

    def __init__(self, instance: int, extra: list[str]) -> None:
        self.proc = RunningProcess(process=spawn_mavquad(
            ["run", "--instance", str(instance), "--speed", "10", "--no-zenoh", *extra]))
        self.proc.start_reading()
        if not self.proc.wait_ready(START_TIMEOUT_S):
            code, _ = self.proc.stop()
            raise RuntimeError(f"mavquad run did not become ready (exit {code}):\n" + "\n".join(self.proc.lines))
        fields = dict(f.split("=", 1) for f in self.proc.banner[-1].split()[2:])
        self.sysid, self.api_port = int(fields["sysid"]), int(fields["api"])

    def stop(self) -> str:
        code, out = self.proc.stop()
        assert code == 0, out
        return out


class Client:
    def __init__(self, port: int, sysid: int) -> None:
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255,
                                               source_component=190, dialect="common")
        self.sysid = sysid
        self.texts: list[str] = []
        self.conn.mav.heartbeat_send(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        self.wait(lambda m: m.get_type() == "HEARTBEAT", "HEARTBEAT")

    def close(self) -> None:
        self.conn.close()

    def wait(self, predicate, what: str):
        end = time.monotonic() + WALL_LIMIT_S
        for _ in range(MAX_MESSAGES):
            if time.monotonic() > end:
                break
            m = self.conn.recv_match(blocking=True, timeout=1.0)
            if m is None or m.get_srcSystem() != self.sysid:
                continue
            if m.get_type() == "STATUSTEXT":
                self.texts.append(m.text)
            if predicate(m):
                return m
        pytest.fail(f"timed out waiting for {what} (texts {self.texts[-5:]})")

    def read(self, name: str) -> float:
        self.conn.mav.param_request_read_send(self.sysid, 1, name.encode(), -1)
        return self.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, f"PARAM_VALUE {name}").param_value

    def set(self, name: str, value: float) -> float:
        self.conn.mav.param_set_send(self.sysid, 1, name.encode(), value, mavlink2.MAV_PARAM_TYPE_REAL32)
        return self.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, f"PARAM_VALUE {name}").param_value

    def command(self, cmd: int, *params: float) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(self.sysid, 1, cmd, 0, *p)
        return self.wait(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd, f"ACK {cmd}").result

    def until(self, condition, what: str) -> None:
        """Pump telemetry until ``condition()`` holds (a file the saver writes off the loop)."""
        self.wait(lambda m: condition(), what)


def _stored(path: Path, name: str) -> float | None:
    try:
        return read_params_file(path).values.get(name)
    except ValueError:
        return None


@pytest.fixture
def vehicles():
    started: list[Vehicle] = []

    def start(instance: int, *extra: str) -> Vehicle:
        v = Vehicle(instance, list(extra))
        started.append(v)
        return v

    yield start
    for v in started:
        v.proc.stop()


def test_param_set_survives_a_restart_through_a_qgc_format_file(vehicles, tmp_path):
    path = tmp_path / "vehicle.params"
    v = vehicles(620, "--params-file", str(path))
    assert read_params_file(path).values == DEFAULTS          # created from the defaults
    c = Client(v.api_port, v.sysid)
    assert c.set("MIS_TAKEOFF_ALT", 7.25) == 7.25
    assert c.set("MPC_XY_P", 1.3) == _f32(1.3)
    c.close()
    out = v.stop()
    assert "params saves=" in out
    rows = [line.split("\t") for line in path.read_text().splitlines() if not line.startswith("#")]
    assert ["%d" % v.sysid, "1", "MIS_TAKEOFF_ALT", "7.25", "9"] in rows   # QGC's five columns
    v2 = vehicles(620, "--params-file", str(path))
    c2 = Client(v2.api_port, v2.sysid)
    assert c2.read("MIS_TAKEOFF_ALT") == 7.25
    assert c2.read("MPC_XY_P") == _f32(1.3)
    c2.close()


def test_a_param_flag_overrides_the_file_for_one_run_and_is_not_written_back(vehicles, tmp_path):
    path = tmp_path / "vehicle.params"
    ParamsFile(path, sysid=1).write(dict(DEFAULTS, MIS_TAKEOFF_ALT=4.0))
    v = vehicles(621, "--params-file", str(path), "--param", "MIS_TAKEOFF_ALT=9")
    c = Client(v.api_port, v.sysid)
    assert c.read("MIS_TAKEOFF_ALT") == 9.0
    assert c.set("MPC_LAND_SPEED", 1.25) == 1.25            # a save happens, the override stays out
    c.close()
    v.stop()
    values = read_params_file(path).values
    assert values["MIS_TAKEOFF_ALT"] == 4.0 and values["MPC_LAND_SPEED"] == 1.25


def test_preflight_storage_read_write_reset_and_refused_while_armed(vehicles, tmp_path):
    path = tmp_path / "vehicle.params"
    v = vehicles(622, "--params-file", str(path), "--param", "COM_DISARM_PRFLT=-1")
    file = ParamsFile(path, sysid=v.sysid)
    c = Client(v.api_port, v.sysid)

    file.write(dict(DEFAULTS, MIS_TAKEOFF_ALT=5.0))                       # edited behind its back
    assert c.command(STORAGE, 0) == mavlink2.MAV_RESULT_ACCEPTED          # read
    assert c.read("MIS_TAKEOFF_ALT") == 5.0

    path.write_text("1\t1\tMIS_TAKEOFF_ALT\t6\t9\n1\t1\tMPC_XY_P\n")
    assert c.command(STORAGE, 0) == mavlink2.MAV_RESULT_FAILED            # a bad file changes nothing
    assert any(t.startswith("Error loading settings") for t in c.texts)
    assert c.read("MIS_TAKEOFF_ALT") == 5.0

    assert c.command(STORAGE, 1) == mavlink2.MAV_RESULT_ACCEPTED          # write: the vehicle's values
    c.until(lambda: _stored(path, "MIS_TAKEOFF_ALT") == 5.0, "the file written")

    assert c.set("MPC_XY_P", 2.0) == 2.0
    assert c.command(STORAGE, 2) == mavlink2.MAV_RESULT_ACCEPTED          # reset to defaults
    assert c.read("MPC_XY_P") == _f32(DEFAULTS["MPC_XY_P"])
    assert c.read("MIS_TAKEOFF_ALT") == DEFAULTS["MIS_TAKEOFF_ALT"]
    c.until(lambda: _stored(path, "MIS_TAKEOFF_ALT") == DEFAULTS["MIS_TAKEOFF_ALT"]
            and _stored(path, "MPC_XY_P") == DEFAULTS["MPC_XY_P"], "the defaults saved")

    assert c.command(STORAGE, 3) == mavlink2.MAV_RESULT_UNSUPPORTED       # sensor factory reset: no sensors

    assert c.set("COM_DISARM_PRFLT", -1.0) == -1.0      # the reset ended the run's override: stay armed
    assert c.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink2.MAV_RESULT_ACCEPTED
    for action in (0, 1, 2):
        assert c.command(STORAGE, action) == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
    c.close()


def test_a_malformed_file_is_refused_with_its_line_before_any_port_is_bound(tmp_path):
    path = tmp_path / "vehicle.params"
    ParamsFile(path, sysid=1).write(DEFAULTS)
    lines = path.read_text().splitlines()
    lines[9] = "1\t1\tMPC_XY_P\tfast\t9"               # line 10
    path.write_text("\n".join(lines) + "\n")
    # hold the vehicle's GCS port: had it got as far as binding, it would say "cannot bind"
    probe = RunningProcess(process=spawn_mavquad(["run", "--instance", "623", "--no-zenoh", "--duration", "0.1"]))
    probe.start_reading()
    assert probe.wait_ready(START_TIMEOUT_S)
    gcs_port = int(dict(f.split("=", 1) for f in probe.banner[-1].split()[2:])["gcs"])
    assert probe.stop()[0] == 0
    holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        holder.bind(("127.0.0.1", gcs_port))
        proc = RunningProcess(process=spawn_mavquad(["run", "--instance", "623", "--no-zenoh",
                                                     "--params-file", str(path)]))
        proc.start_reading()
        assert proc.process.wait(timeout=START_TIMEOUT_S) == 2
        proc.reader.join(START_TIMEOUT_S)
    finally:
        holder.close()
    out = "\n".join(proc.lines)
    assert f"{path}:10: MPC_XY_P: value is not a number" in out
    assert "cannot bind" not in out and "mavquad ready:" not in out


def test_a_swarm_keeps_each_vehicles_parameters_in_its_own_file(tmp_path):
    directory = tmp_path / "params"
    extra = ["--params-dir", str(directory)]
    swarm = start_swarm(3, instance_base=630, manifest=tmp_path / "m1.json", workers=2, speed=1, extra=extra)
    try:
        for k, entry in enumerate(swarm.vehicles):
            c = Client(entry["api_port"], entry["sysid"])
            assert c.set("MIS_TAKEOFF_ALT", 3.0 + k) == 3.0 + k
            c.close()
    finally:
        code, out = swarm.stop(timeout_s=30.0)
    assert code == 0, out
    assert sorted(p.name for p in directory.iterdir()) == ["vehicle-631.params", "vehicle-632.params",
                                                           "vehicle-633.params"]
    swarm = start_swarm(3, instance_base=630, manifest=tmp_path / "m2.json", workers=2, speed=1, extra=extra)
    try:
        for k, entry in enumerate(swarm.vehicles):
            c = Client(entry["api_port"], entry["sysid"])
            assert c.read("MIS_TAKEOFF_ALT") == 3.0 + k
            c.close()
    finally:
        swarm.stop(timeout_s=30.0)


def test_a_swarm_refuses_a_malformed_vehicle_file_before_starting(tmp_path):
    directory = tmp_path / "params"
    directory.mkdir()
    (directory / "vehicle-636.params").write_text("# ok\n1\t1\tMPC_XY_P\t1\n")
    proc = RunningProcess(process=spawn_mavquad(["swarm", "--count", "2", "--instance-base", "635", "--no-zenoh",
                                                 "--params-dir", str(directory)]))
    proc.start_reading()
    assert proc.process.wait(timeout=START_TIMEOUT_S) == 2
    proc.reader.join(START_TIMEOUT_S)
    assert "vehicle-636.params:2: expected 5 tab-separated fields" in "\n".join(proc.lines)


def test_a_vehicle_killed_with_sigkill_while_parameters_change_restarts_with_old_or_new_values(vehicles, tmp_path):
    """The kill lands within the coalescing interval of a burst of sets (or in its
    save): the restart must read a whole file, with each value from before or after."""
    path = tmp_path / "vehicle.params"
    v = vehicles(624, "--params-file", str(path))
    c = Client(v.api_port, v.sysid)
    assert c.set("MIS_TAKEOFF_ALT", 3.0) == 3.0
    c.until(lambda: _stored(path, "MIS_TAKEOFF_ALT") == 3.0, "the first value saved")
    for k in range(200):                                   # a burst: the saver is busy or pending
        c.conn.mav.param_set_send(v.sysid, 1, b"MIS_TAKEOFF_ALT", 4.0 + k % 2, mavlink2.MAV_PARAM_TYPE_REAL32)
    c.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "MIS_TAKEOFF_ALT" and m.param_value == 5.0,
           "the burst under way")
    c.close()
    os.killpg(v.proc.process.pid, signal.SIGKILL)
    v.proc.process.wait(timeout=START_TIMEOUT_S)
    assert set(read_params_file(path).values) == set(DEFAULTS)      # whole, never empty or torn
    v2 = vehicles(624, "--params-file", str(path))
    c2 = Client(v2.api_port, v2.sysid)
    assert c2.read("MIS_TAKEOFF_ALT") in (3.0, 4.0, 5.0)
    c2.close()
