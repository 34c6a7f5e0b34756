"""A ground station for the two-host test: run on host A, fly the vehicle on host B.

    python tests/two_host_gcs.py --url udpin:10.213.0.1:14550 --sysid 1 --wall-s 90

Listens where QGroundControl would (or sends to the vehicle's port with
``udpout:``), arms, takes off in TAKEOFF mode, then flies north in OFFBOARD with
velocity setpoints streamed every 100 ms of the vehicle's simulated time, and
prints one JSON line per phase and a last line ``{"ok": true|false, ...}``.
Every wait is bounded in messages and in wall time; nothing here is timed.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")   # before pymavlink: the vehicle speaks MAVLink 2
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

MAX_MESSAGES = 200_000
VEL_MASK = 0x7 | 0x1C0 | 0x800          # velocity + yaw, as MAVSDK's set_velocity_ned
SETPOINT_PERIOD_MS = 100
OFFBOARD_CUSTOM_MODE = 6                # PX4 main mode OFFBOARD


class Failed(Exception):
    pass


class Gcs:
    def __init__(self, url: str, sysid: int, wall_s: float) -> None:
        self.conn = mavutil.mavlink_connection(url, source_system=255, source_component=190, dialect="common")
        self.sysid = sysid
        self.end = time.monotonic() + wall_s
        self.sim_ms = 0
        self.velocity: tuple[float, float, float] | None = None
        self.last_setpoint_ms = -10**9
        self.setpoints = 0
        self.position = None        # last LOCAL_POSITION_NED as (x, y, z)
        self.peers: list = []       # where the vehicle's frames came from (udpin) or go to (udpout)

    def pump(self):
        m = self.conn.recv_match(blocking=True, timeout=min(1.0, max(0.01, self.end - time.monotonic())))
        if m is None or m.get_srcSystem() != self.sysid:
            return None
        clients = getattr(self.conn, "clients", None)
        self.peers = sorted(clients) if clients else [getattr(self.conn, "destination_addr", None)]
        t = getattr(m, "time_boot_ms", None)
        if t is not None:
            self.sim_ms = max(self.sim_ms, t)
        if m.get_type() == "LOCAL_POSITION_NED":
            self.position = (m.x, m.y, m.z)
        if self.velocity is not None and self.sim_ms - self.last_setpoint_ms >= SETPOINT_PERIOD_MS:
            self.last_setpoint_ms = self.sim_ms
            self.conn.mav.set_position_target_local_ned_send(
                self.sim_ms, self.sysid, 1, mavlink2.MAV_FRAME_LOCAL_NED, VEL_MASK,
                0, 0, 0, *self.velocity, 0, 0, 0, 0.0, 0)
            self.setpoints += 1
        return m

    def wait(self, what: str, predicate):
        for _ in range(MAX_MESSAGES):
            if time.monotonic() > self.end:
                break
            m = self.pump()
            if m is not None and predicate(m):
                return m
        raise Failed(f"no {what} (sim {self.sim_ms} ms, position {self.position})")

    def command(self, cmd: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(self.sysid, 1, cmd, 0, *p)
        ack = self.wait(f"COMMAND_ACK for {cmd}", lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd)
        if ack.result != mavlink2.MAV_RESULT_ACCEPTED:
            raise Failed(f"command {cmd} answered with result {ack.result}")


def say(**fields) -> None:
    print(json.dumps(fields), flush=True)


def fly(gcs: Gcs, altitude_m: float, north_m: float) -> dict:
    hb = gcs.wait("HEARTBEAT", lambda m: m.get_type() == "HEARTBEAT")
    gcs.conn.mav.heartbeat_send(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    start = gcs.wait("LOCAL_POSITION_NED", lambda m: m.get_type() == "LOCAL_POSITION_NED")
    say(phase="connected", vehicle=gcs.peers, autopilot=hb.autopilot,
        start=[start.x, start.y, start.z])
    gcs.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    gcs.command(mavlink2.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7))
    up = gcs.wait(f"altitude {altitude_m} m", lambda m: m.get_type() == "LOCAL_POSITION_NED" and -m.z > altitude_m)
    say(phase="took_off", position=[up.x, up.y, up.z], sim_ms=gcs.sim_ms)
    gcs.velocity = (0.0, 0.0, 0.0)
    first = gcs.sim_ms
    gcs.wait("setpoints streaming", lambda m: gcs.sim_ms - first >= 500)     # stream first, as PX4 requires
    gcs.command(mavlink2.MAV_CMD_DO_SET_MODE, mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, OFFBOARD_CUSTOM_MODE, 0)
    gcs.velocity = (1.0, 0.0, 0.0)
    north = gcs.wait(f"{north_m} m north", lambda m: m.get_type() == "LOCAL_POSITION_NED" and m.x - up.x > north_m)
    say(phase="flew_north", position=[north.x, north.y, north.z], sim_ms=gcs.sim_ms, setpoints=gcs.setpoints)
    return {"start": [start.x, start.y, start.z], "took_off": [up.x, up.y, up.z],
            "north": [north.x, north.y, north.z], "vehicle": gcs.peers}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", required=True, help="pymavlink connection string, e.g. udpin:HOST:14550")
    ap.add_argument("--sysid", type=int, default=1)
    ap.add_argument("--altitude", type=float, default=2.0, help="metres above home to reach")
    ap.add_argument("--north", type=float, default=2.0, help="metres to fly north in OFFBOARD")
    ap.add_argument("--wall-s", type=float, default=90.0, help="give up after this many wall seconds")
    args = ap.parse_args()
    gcs = Gcs(args.url, args.sysid, args.wall_s)
    try:
        say(ok=True, **fly(gcs, args.altitude, args.north))
        return 0
    except Failed as exc:
        say(ok=False, error=str(exc))
        return 1
    finally:
        gcs.conn.close()


if __name__ == "__main__":
    sys.exit(main())
