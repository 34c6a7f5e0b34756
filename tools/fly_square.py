#!/usr/bin/env python3
"""Fly a square with plain pymavlink: arm, take off, OFFBOARD velocity setpoints, land.

The script does what an offboard companion computer does with a PX4 vehicle.
It finds the autopilot's HEARTBEAT, arms, and takes off with NAV_TAKEOFF
(param7 = home AMSL + --alt). Then it streams SET_POSITION_TARGET_LOCAL_NED
velocity setpoints at 20 Hz, switches to OFFBOARD (DO_SET_MODE 6/0) while the
stream runs, and flies to the four corners of a square north-east of where
the climb ended. Finally it lands (NAV_LAND) and waits for the auto-disarm.

It prints one progress line about every half second, one line per corner
("corner k/4 reached ..."), and every STATUSTEXT the vehicle sends. Each
wait has a wall-clock bound. On any failure it prints "FAILED: <reason>" to
stderr, asks an airborne vehicle to land, and exits 1.

Example (vehicle instance 0, API link):
    python tools/fly_square.py --connect udpin:127.0.0.1:14540 --side 5 --speed 1.5 --alt 3
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink is imported: speak MAVLink 2

from pymavlink import mavutil  # noqa: E402

M = mavutil.mavlink
SETPOINT_HZ = 20.0
# Velocity + yaw used; position, acceleration and yaw rate ignored (what MAVSDK sends).
VELOCITY_YAW_MASK = (
    M.POSITION_TARGET_TYPEMASK_X_IGNORE | M.POSITION_TARGET_TYPEMASK_Y_IGNORE | M.POSITION_TARGET_TYPEMASK_Z_IGNORE
    | M.POSITION_TARGET_TYPEMASK_AX_IGNORE | M.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | M.POSITION_TARGET_TYPEMASK_AZ_IGNORE | M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)
PX4_OFFBOARD = (6, 0)
RESULT_NAMES = {value: entry.name for value, entry in M.enums["MAV_RESULT"].items()}


class Failure(Exception):
    """A step did not complete; the message is what the user reads."""


class Vehicle:
    """The latest state of the one autopilot we talk to, fed by :meth:`pump`."""

    def __init__(self, conn, verbose: bool) -> None:
        self.conn = conn
        self.verbose = verbose
        self.sysid: int | None = None
        self.armed = False
        self.mode = "?"
        self.custom_mode: tuple[int, int] | None = None
        self.local: tuple[float, float, float] | None = None
        self.velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.yaw: float | None = None
        self.home_amsl_m: float | None = None
        self.landed_state: int | None = None
        self.acks: dict[int, int] = {}
        self.t0 = time.monotonic()
        self._last_gcs_heartbeat = 0.0

    # -- receiving -----------------------------------------------------------
    def pump(self, seconds: float) -> None:
        """Read and apply every message that arrives in the next ``seconds`` (wall clock)."""
        end = time.monotonic() + max(0.0, seconds)
        while True:
            self._gcs_heartbeat()
            remaining = end - time.monotonic()
            if remaining <= 0:
                return
            msg = self.conn.recv_match(blocking=True, timeout=min(remaining, 0.05))
            if msg is not None:
                self._apply(msg)

    def _apply(self, msg) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            return
        src = msg.get_srcSystem()
        if kind == "HEARTBEAT":
            if msg.get_srcComponent() != M.MAV_COMP_ID_AUTOPILOT1 or msg.autopilot == M.MAV_AUTOPILOT_INVALID:
                return
            if self.sysid is None:
                self.sysid = src
            if src != self.sysid:
                return
            self.armed = bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
            self.custom_mode = ((msg.custom_mode >> 16) & 0xFF, (msg.custom_mode >> 24) & 0xFF)
            self.mode = mavutil.mode_string_v10(msg)
            return
        if self.sysid is None or src != self.sysid:
            return
        if kind == "LOCAL_POSITION_NED":
            self.local = (msg.x, msg.y, msg.z)
            self.velocity = (msg.vx, msg.vy, msg.vz)
        elif kind == "ATTITUDE":
            self.yaw = msg.yaw
        elif kind == "GLOBAL_POSITION_INT":
            self.home_amsl_m = (msg.alt - msg.relative_alt) / 1000.0
        elif kind == "HOME_POSITION":
            self.home_amsl_m = msg.altitude / 1000.0
        elif kind == "EXTENDED_SYS_STATE":
            self.landed_state = msg.landed_state
        elif kind == "COMMAND_ACK":
            if msg.result != M.MAV_RESULT_IN_PROGRESS:
                self.acks[msg.command] = msg.result
        elif kind == "STATUSTEXT":
            self.say(f"vehicle says: {msg.text}")

    def _gcs_heartbeat(self) -> None:
        now = time.monotonic()
        if now - self._last_gcs_heartbeat >= 1.0:
            self._last_gcs_heartbeat = now
            self.conn.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE)

    # -- waiting -------------------------------------------------------------
    def wait_for(self, what: str, predicate, timeout_s: float, tick=None) -> None:
        """Pump until ``predicate()`` is true; ``tick()`` runs about every 50 ms (streaming)."""
        end = time.monotonic() + timeout_s
        while not predicate():
            if time.monotonic() >= end:
                raise Failure(f"timed out after {timeout_s:.0f} s waiting for {what} "
                              f"(mode {self.mode}, armed {self.armed}, position {self.fmt_pos()})")
            if tick is not None:
                tick()
            self.pump(1.0 / SETPOINT_HZ)

    def command(self, name: str, command: int, params: list[float], timeout_s: float = 3.0, tick=None) -> None:
        """COMMAND_LONG with MAVSDK's retry rule (4 sends, 0.5 s apart, then fail); demands ACCEPTED."""
        self.acks.pop(command, None)
        end = time.monotonic() + timeout_s
        for attempt in range(4):
            self.conn.mav.command_long_send(self.sysid, M.MAV_COMP_ID_AUTOPILOT1, command, 0, *params)
            retry_at = time.monotonic() + 0.5
            while command not in self.acks and time.monotonic() < min(retry_at, end):
                if tick is not None:
                    tick()
                self.pump(1.0 / SETPOINT_HZ)
            if command in self.acks or time.monotonic() >= end:
                break
        result = self.acks.get(command)
        if result is None:
            raise Failure(f"{name}: no COMMAND_ACK (command {command}) within {timeout_s:.1f} s")
        if result != M.MAV_RESULT_ACCEPTED:
            raise Failure(f"{name}: vehicle answered {RESULT_NAMES.get(result, result)}")

    # -- output --------------------------------------------------------------
    def fmt_pos(self) -> str:
        if self.local is None:
            return "unknown"
        n, e, d = self.local
        return f"N={n:6.2f} E={e:6.2f} alt={-d:5.2f}"

    def say(self, text: str) -> None:
        print(f"[{time.monotonic() - self.t0:6.1f}s] {text}", flush=True)


def fly(args) -> None:
    conn = mavutil.mavlink_connection(args.connect, source_system=args.source_system, source_component=190,
                                      dialect="common", autoreconnect=True)
    v = Vehicle(conn, verbose=True)
    v.say(f"waiting for an autopilot heartbeat on {args.connect}")
    v.wait_for("a HEARTBEAT from an autopilot", lambda: v.sysid is not None, args.connect_timeout)
    v.say(f"connected to system {v.sysid}, mode {v.mode}, {'armed' if v.armed else 'disarmed'}")
    v.wait_for("LOCAL_POSITION_NED and GLOBAL_POSITION_INT",
               lambda: v.local is not None and v.home_amsl_m is not None, 10.0)
    if v.armed:
        raise Failure("vehicle is already armed; land and disarm it first")

    v.command("arm", M.MAV_CMD_COMPONENT_ARM_DISARM, [1, 0, 0, 0, 0, 0, 0])
    try:
        _fly_armed(v, args)
    except Failure:
        if v.armed:  # leave nothing hovering: one best-effort land request
            nan = float("nan")
            conn.mav.command_long_send(v.sysid, M.MAV_COMP_ID_AUTOPILOT1, M.MAV_CMD_NAV_LAND, 0, *[nan] * 7)
            v.say("sent NAV_LAND after the failure")
        raise


def _fly_armed(v: Vehicle, args) -> None:
    conn = v.conn
    v.wait_for("the armed flag in HEARTBEAT", lambda: v.armed, 5.0)
    v.say(f"armed at {v.fmt_pos()}")

    nan = float("nan")
    v.command("takeoff", M.MAV_CMD_NAV_TAKEOFF, [nan, 0, 0, nan, nan, nan, v.home_amsl_m + args.alt])
    v.say(f"taking off to {args.alt:.1f} m above home ({v.home_amsl_m + args.alt:.1f} m AMSL)")
    last_print = [0.0]

    def progress(extra: str = "") -> None:
        if time.monotonic() - last_print[0] >= 0.5:
            last_print[0] = time.monotonic()
            v.say(f"mode {v.mode:9s} {v.fmt_pos()} {extra}")

    climb_budget = args.alt / 0.3 + 30.0
    v.wait_for(f"altitude {args.alt:.1f} m", lambda: v.local is not None and -v.local[2] >= args.alt - 0.3,
               climb_budget, tick=progress)
    v.say(f"reached takeoff altitude: {v.fmt_pos()}")

    # OFFBOARD: the setpoint stream must run before the mode switch and never stop during it.
    hold_yaw = v.yaw if v.yaw is not None else 0.0
    z_target = -args.alt
    velocity = [0.0, 0.0, 0.0]
    next_send = [time.monotonic()]

    def stream() -> None:
        now = time.monotonic()
        if now < next_send[0]:
            return
        next_send[0] = max(next_send[0] + 1.0 / SETPOINT_HZ, now)
        vz = 0.0
        if v.local is not None:  # hold altitude with a gentle P term on the vertical velocity
            vz = max(-0.5, min(0.5, 1.0 * (z_target - v.local[2])))
        vn, ve = velocity[0], velocity[1]
        boot_ms = int((now - v.t0) * 1000) & 0xFFFFFFFF
        conn.mav.set_position_target_local_ned_send(boot_ms, v.sysid, M.MAV_COMP_ID_AUTOPILOT1,
                                                    M.MAV_FRAME_LOCAL_NED, VELOCITY_YAW_MASK,
                                                    0, 0, 0, vn, ve, vz, 0, 0, 0, hold_yaw, 0)

    stream_until = time.monotonic() + 0.5
    while time.monotonic() < stream_until:  # 10 setpoints before asking for OFFBOARD
        stream()
        v.pump(1.0 / SETPOINT_HZ)
    main, sub = PX4_OFFBOARD
    v.command("switch to OFFBOARD", M.MAV_CMD_DO_SET_MODE,
              [M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_SAFETY_ARMED, main, sub, 0, 0, 0, 0], tick=stream)
    v.wait_for("OFFBOARD in HEARTBEAT", lambda: v.custom_mode == PX4_OFFBOARD, 5.0, tick=stream)
    v.say("OFFBOARD: flying the square")

    start_n, start_e, _ = v.local
    corners = [(start_n + args.side, start_e), (start_n + args.side, start_e + args.side),
               (start_n, start_e + args.side), (start_n, start_e)]
    leg_budget = args.side / args.speed * 3.0 + 20.0
    for k, (cn, ce) in enumerate(corners, start=1):
        def steer(cn=cn, ce=ce, k=k) -> None:
            if v.custom_mode != PX4_OFFBOARD:
                raise Failure(f"vehicle left OFFBOARD (now {v.mode}) on the way to corner {k}")
            n, e, _ = v.local
            dn, de = cn - n, ce - e
            dist = math.hypot(dn, de)
            speed = min(args.speed, 0.6 * dist + 0.1)  # slow down for the corner
            velocity[0], velocity[1] = (speed * dn / dist, speed * de / dist) if dist > 1e-6 else (0.0, 0.0)
            stream()
            progress(f"-> corner {k}/4 ({cn:.1f}, {ce:.1f}) {dist:5.2f} m to go")

        def arrived(cn=cn, ce=ce) -> bool:
            return math.hypot(cn - v.local[0], ce - v.local[1]) <= args.tolerance

        v.wait_for(f"corner {k}/4 at N={cn:.1f} E={ce:.1f}", arrived, leg_budget, tick=steer)
        v.say(f"corner {k}/4 reached: {v.fmt_pos()}")
        velocity[0] = velocity[1] = 0.0  # stop at the corner so the next leg starts from rest
        v.wait_for(f"a stop at corner {k}/4", lambda: math.hypot(*v.velocity[:2]) < 0.25, 15.0,
                   tick=lambda: (stream(), progress("stopping")))

    v.command("land", M.MAV_CMD_NAV_LAND, [nan, nan, nan, nan, nan, nan, nan], tick=stream)
    v.say("landing")
    land_budget = args.alt / 0.2 + 30.0
    v.wait_for("touchdown and disarm", lambda: not v.armed, land_budget, tick=progress)
    v.say(f"landed and disarmed at {v.fmt_pos()}; square done")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connect", default="udpin:127.0.0.1:14540",
                    help="pymavlink connection string (default: %(default)s, the vehicle's API link)")
    ap.add_argument("--side", type=float, default=5.0, help="side of the square, m (default %(default)s)")
    ap.add_argument("--speed", type=float, default=1.5, help="horizontal speed, m/s (default %(default)s)")
    ap.add_argument("--alt", type=float, default=3.0, help="flight altitude above home, m (default %(default)s)")
    ap.add_argument("--tolerance", type=float, default=0.3, help="corner reached within this distance, m")
    ap.add_argument("--connect-timeout", type=float, default=15.0, help="wait this long for a heartbeat, s")
    ap.add_argument("--source-system", type=int, default=255, help="our MAVLink system id (default %(default)s)")
    args = ap.parse_args(argv)
    if args.side <= 0 or args.speed <= 0 or args.alt <= 0 or args.tolerance <= 0:
        ap.error("--side, --speed, --alt and --tolerance must be positive")
    try:
        fly(args)
    except Failure as exc:
        print(f"FAILED: {exc}", file=sys.stderr, flush=True)
        return 1
    except KeyboardInterrupt:
        print("FAILED: interrupted", file=sys.stderr, flush=True)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
