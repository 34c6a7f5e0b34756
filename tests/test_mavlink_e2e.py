"""End to end: `mavquad run` in a subprocess, a real pymavlink client over loopback.

The vehicle runs faster than real time; everything is counted in simulated
time (time_boot_ms of the telemetry), never with sleeps. Every loop is bounded
in iterations and in wall time. Instances 10-19 belong to this module.
"""

from __future__ import annotations

import math
import os
import random
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink2

from vehicle.interface import FlightMode

WALL_LIMIT_S = 60.0
MAX_MESSAGES = 400_000

VEL_MASK = 0x7 | 0x1C0 | 0x800          # velocity + yaw (MAVSDK's set_velocity_ned)


class Client:
    """A pymavlink connection to one of the vehicle's ports, pumped by hand.

    ``sim_ms`` follows the vehicle's time_boot_ms; if ``velocity`` is set, a
    SET_POSITION_TARGET_LOCAL_NED is sent every ``period_ms`` of simulated time
    while pumping, as an offboard script would stream it.
    """

    def __init__(self, url: str, sysid: int) -> None:
        self.conn = mavutil.mavlink_connection(url, source_system=255, source_component=190, dialect="common")
        self.sysid = sysid
        self.sim_ms = 0
        self.texts: list[str] = []
        self.velocity: tuple[float, float, float] | None = None
        self.period_ms = 40
        self._last_sp_ms = -10**9
        self.setpoints_sent = 0
        self._text_id = 0

    def close(self) -> None:
        self.conn.close()

    def send_heartbeat(self) -> None:
        self.conn.mav.heartbeat_send(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def pump(self, timeout_s: float = 1.0):
        m = self.conn.recv_match(blocking=True, timeout=timeout_s)
        if m is None:
            return None
        t = getattr(m, "time_boot_ms", None)
        if t is not None and m.get_srcSystem() == self.sysid:
            self.sim_ms = max(self.sim_ms, t)
        if m.get_type() == "STATUSTEXT":       # long texts come in chunks sharing a non-zero id
            if m.id != 0 and m.id == self._text_id and self.texts:
                self.texts[-1] += m.text
            else:
                self.texts.append(m.text)
            self._text_id = m.id
        if self.velocity is not None and self.sim_ms - self._last_sp_ms >= self.period_ms:
            self._last_sp_ms = self.sim_ms
            self.conn.mav.set_position_target_local_ned_send(
                self.sim_ms, self.sysid, 1, mavlink2.MAV_FRAME_LOCAL_NED, VEL_MASK,
                0, 0, 0, *self.velocity, 0, 0, 0, 0.0, 0)
            self.setpoints_sent += 1
        return m

    def wait(self, predicate, *, wall_s: float = WALL_LIMIT_S, what: str = "message"):
        """Pump until predicate(msg) is true; fail after wall_s or MAX_MESSAGES."""
        end = time.monotonic() + wall_s
        for _ in range(MAX_MESSAGES):
            if time.monotonic() > end:
                break
            m = self.pump(timeout_s=min(1.0, max(0.01, end - time.monotonic())))
            if m is not None and predicate(m):
                return m
        pytest.fail(f"timed out waiting for {what} (sim {self.sim_ms} ms, texts {self.texts[-5:]})")

    def wait_type(self, kind: str, cond=lambda m: True, **kw):
        return self.wait(lambda m: m.get_type() == kind and cond(m), what=kind, **kw)

    def until_sim(self, sim_ms: int, on_message=None) -> None:
        """Pump until the vehicle's clock reaches sim_ms."""
        self.wait(lambda m: (on_message(m) if on_message else None) or self.sim_ms >= sim_ms, what=f"sim time {sim_ms} ms")

    def command(self, cmd: int, *params: float, expect: int | None = mavlink2.MAV_RESULT_ACCEPTED):
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(self.sysid, 1, cmd, 0, *p)
        ack = self.wait_type("COMMAND_ACK", lambda m: m.command == cmd)
        if expect is not None:
            assert ack.result == expect, f"command {cmd}: result {ack.result}, texts {self.texts[-3:]}"
        return ack

    def mode(self) -> FlightMode | None:
        hb = self.wait_type("HEARTBEAT", lambda m: m.get_srcSystem() == self.sysid)
        return FlightMode.from_custom_mode(hb.custom_mode)


def connect(vehicle, port: str = "api") -> Client:
    url = vehicle.api_udpout if port == "api" else vehicle.gcs_udpout
    client = Client(url, vehicle.sysid)
    client.send_heartbeat()            # makes us a peer of the link: telemetry starts flowing to us
    client.wait_type("HEARTBEAT", lambda m: m.get_srcSystem() == vehicle.sysid)
    return client


def take_off(client: Client, altitude_m: float = 2.5) -> None:
    client.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    client.command(mavlink2.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7))
    client.wait_type("LOCAL_POSITION_NED", lambda m: -m.z > altitude_m - 0.2)
    client.wait_type("EXTENDED_SYS_STATE", lambda m: m.landed_state == mavlink2.MAV_LANDED_STATE_IN_AIR)


def enter_offboard(client: Client) -> None:
    client.velocity = (0.0, 0.0, 0.0)
    client.until_sim(client.sim_ms + 500)                 # stream first, as PX4 requires
    client.command(mavlink2.MAV_CMD_DO_SET_MODE, mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
    assert client.wait_type("HEARTBEAT", lambda m: m.get_srcSystem() == client.sysid
                            and FlightMode.from_custom_mode(m.custom_mode) is FlightMode.OFFBOARD)


def test_offboard_north_at_one_metre_per_second_and_nominal_rates(mavquad_vehicle):
    v = mavquad_vehicle(10, speed=10)
    c = connect(v)
    try:
        take_off(c)
        enter_offboard(c)
        c.velocity = (1.0, 0.0, 0.0)
        start = c.wait_type("LOCAL_POSITION_NED")
        counts = {"ATTITUDE": 0, "LOCAL_POSITION_NED": 0}
        window = (start.time_boot_ms, start.time_boot_ms + 5000)
        last = start

        def count(m):
            nonlocal last
            if m.get_type() in counts and window[0] <= m.time_boot_ms < window[1]:
                counts[m.get_type()] += 1
            if m.get_type() == "LOCAL_POSITION_NED":
                last = m

        c.until_sim(window[1] + 100, on_message=count)
        assert last.vx == pytest.approx(1.0, abs=0.1)
        assert abs(last.vy) < 0.1 and abs(last.vz) < 0.1
        assert last.x - start.x == pytest.approx(5.0, abs=0.8)     # includes the ~1 s acceleration
        assert -last.z == pytest.approx(2.5, abs=0.3)              # altitude held
        # 5 s of simulated time at 50 Hz and 30 Hz (the API link's defaults); loopback may drop a datagram or two
        assert 245 <= counts["ATTITUDE"] <= 251
        assert 147 <= counts["LOCAL_POSITION_NED"] <= 151
        assert c.setpoints_sent > 5 * 20
    finally:
        c.close()


def test_offboard_loss_falls_back_to_hold_and_says_so(mavquad_vehicle):
    v = mavquad_vehicle(11, speed=5, extra=["--param", "COM_OF_LOSS_T=0.8"])
    c = connect(v)
    try:
        take_off(c)
        enter_offboard(c)
        c.until_sim(c.sim_ms + 1000)
        c.velocity = None                                   # stop streaming
        stopped_ms = c.sim_ms
        hb = c.wait_type("HEARTBEAT", lambda m: m.get_srcSystem() == v.sysid
                         and FlightMode.from_custom_mode(m.custom_mode) is FlightMode.HOLD)
        assert c.sim_ms - stopped_ms >= 800
        c.wait(lambda m: any("offboard" in t.lower() and "hold" in t.lower() for t in c.texts), what="failsafe text",
               wall_s=10.0)
        assert hb.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    finally:
        c.close()


def test_qgroundcontrol_style_connect_leaves_no_request_unanswered(mavquad_vehicle):
    v = mavquad_vehicle(12, speed=5)
    c = connect(v, "gcs")
    mav = c.conn.mav
    try:
        mav.command_long_send(v.sysid, 1, mavlink2.MAV_CMD_REQUEST_MESSAGE, 0, mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
        av = c.wait_type("AUTOPILOT_VERSION")
        assert av.capabilities & mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        assert c.wait_type("COMMAND_ACK", lambda m: m.command == mavlink2.MAV_CMD_REQUEST_MESSAGE).result == 0

        mav.param_request_list_send(v.sysid, 1)
        seen: dict[int, str] = {}
        first = c.wait_type("PARAM_VALUE")
        seen[first.param_index] = first.param_id
        for _ in range(first.param_count * 4):
            if len(seen) == first.param_count:
                break
            m = c.wait_type("PARAM_VALUE")
            assert m.param_count == first.param_count
            seen[m.param_index] = m.param_id
        assert sorted(seen) == list(range(first.param_count))
        assert "COM_OF_LOSS_T" in seen.values()

        for mission_type in (mavlink2.MAV_MISSION_TYPE_MISSION, mavlink2.MAV_MISSION_TYPE_FENCE, mavlink2.MAV_MISSION_TYPE_RALLY):
            mav.mission_request_list_send(v.sysid, 1, mission_type)
            count = c.wait_type("MISSION_COUNT", lambda m, t=mission_type: m.mission_type == t)
            assert count.count == 0 and count.target_system == 255

        ack = c.command(mavlink2.MAV_CMD_REQUEST_MESSAGE, 395)   # COMPONENT_INFORMATION: the metadata URI (test_ftp_e2e)
        assert ack.target_system == 255 and ack.target_component == 190
        c.command(mavlink2.MAV_CMD_REQUEST_MESSAGE, mavlink2.MAVLINK_MSG_ID_HOME_POSITION)
        # "Go to location" on the ground: refused for now, with PX4's kind of answer and the reason
        c.command(mavlink2.MAV_CMD_DO_REPOSITION, -1, 1, 0, math.nan, 0, 0, 0,
                  expect=mavlink2.MAV_RESULT_TEMPORARILY_REJECTED)
        assert any("not in the air" in t for t in c.texts)

        payload = bytearray(251)
        payload[3] = 4                                     # FTP OpenFileRO
        path = b"@PARAM/param.pck"
        payload[4] = len(path)
        payload[12:12 + len(path)] = path
        mav.file_transfer_protocol_send(0, v.sysid, 1, list(payload))
        nak = c.wait_type("FILE_TRANSFER_PROTOCOL")
        assert nak.payload[3] == 129 and nak.payload[12] == 10
    finally:
        c.close()


def _frame(msg, seq=0) -> bytes:
    return msg.pack(mavlink2.MAVLink(None, 255, 190))


def test_garbage_at_both_ports_is_counted_and_telemetry_keeps_its_rate(mavquad_vehicle):
    v = mavquad_vehicle(13, speed=5)
    c = connect(v)
    rng = random.Random(1)
    good = _frame(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    unknown = bytearray(_frame(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)))
    unknown[7:10] = (60001).to_bytes(3, "little")        # a message id nobody defines (CRC then fails too)
    junk = [bytes(bad_crc), good[: len(good) // 2], bytes(unknown), b"\xfd", b"\xfe\x09", b""]
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        start = c.wait_type("ATTITUDE")
        count = 0
        sent = 0

        def flood(m):
            nonlocal count, sent
            if m.get_type() == "ATTITUDE" and start.time_boot_ms <= m.time_boot_ms < start.time_boot_ms + 4000:
                count += 1
            for port in (v.api_port, v.gcs_port):        # a few bad datagrams per received message
                data = rng.choice(junk) if rng.random() < 0.6 else bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
                attacker.sendto(data, ("127.0.0.1", port))
                sent += 1

        c.until_sim(start.time_boot_ms + 4100, on_message=flood)
        assert sent > 500
        assert 195 <= count <= 201                          # 50 Hz for 4 s of simulated time
        status = c.wait_type("SYS_STATUS", lambda m: m.errors_comm > 100)
        assert status.drop_rate_comm > 0
        c.command(mavlink2.MAV_CMD_REQUEST_MESSAGE, mavlink2.MAVLINK_MSG_ID_HOME_POSITION)   # still answering
    finally:
        attacker.close()
        c.close()


def test_tlog_is_readable_by_mavlogdump_and_sigterm_exits_cleanly(mavquad_vehicle, tmp_path):
    log = tmp_path / "flight.tlog"
    v = mavquad_vehicle(14, speed=10, extra=["--log", str(log)])
    c = connect(v)
    try:
        c.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        c.until_sim(c.sim_ms + 2000)
    finally:
        c.close()
    code, rest = v.stop()
    assert code == 0
    assert "real-time factor" in rest
    mavlogdump = Path(sys.executable).with_name("mavlogdump.py")
    if not mavlogdump.exists():
        pytest.skip("mavlogdump.py is not installed beside this interpreter")
    out = subprocess.run([sys.executable, str(mavlogdump), "--types", "HEARTBEAT,COMMAND_LONG,COMMAND_ACK", str(log)],
                         capture_output=True, text=True, timeout=60, env={**os.environ, "MAVLINK20": "1"})
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert any("COMMAND_LONG" in line for line in lines)           # received frames are logged
    assert any("COMMAND_ACK" in line for line in lines)            # and sent ones
    assert sum("HEARTBEAT" in line for line in lines) >= 2
