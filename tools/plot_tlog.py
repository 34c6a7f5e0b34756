#!/usr/bin/env python3
"""Plot a telemetry log (.tlog): attitude, velocity and position against time, as one PNG.

Reads the log with pymavlink (mavutil). The x axis is the vehicle's own clock,
time_boot_ms of ATTITUDE and LOCAL_POSITION_NED (simulated time for mavquad),
unless --wall-clock is given. Flight-mode changes from HEARTBEAT are drawn
as labelled vertical lines. With several vehicles in one log, --sysid picks
one (the default is the first autopilot seen).

    python tools/plot_tlog.py flight.tlog              # writes flight.png
    python tools/plot_tlog.py flight.tlog -o out.png --sysid 2

Needs matplotlib: pip install -e '.[plot]'
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from dataclasses import dataclass, field

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402


@dataclass
class Series:
    """Columns of one flight, all lists of equal length per group."""

    att_t: list[float] = field(default_factory=list)
    roll: list[float] = field(default_factory=list)
    pitch: list[float] = field(default_factory=list)
    yaw: list[float] = field(default_factory=list)
    pos_t: list[float] = field(default_factory=list)
    north: list[float] = field(default_factory=list)
    east: list[float] = field(default_factory=list)
    down: list[float] = field(default_factory=list)
    vn: list[float] = field(default_factory=list)
    ve: list[float] = field(default_factory=list)
    vd: list[float] = field(default_factory=list)
    modes: list[tuple[float, str]] = field(default_factory=list)   # (time, new mode)
    sysid: int | None = None


def read_tlog(path: str, sysid: int | None = None, wall_clock: bool = False, max_messages: int = 5_000_000) -> Series:
    """Read ATTITUDE, LOCAL_POSITION_NED and HEARTBEAT from one autopilot in a tlog."""
    log = mavutil.mavlink_connection(path, dialect="common", notimestamps=False)
    s = Series(sysid=sysid)
    t_first_wall = None
    last_boot_s = 0.0
    last_mode = None
    for _ in range(max_messages):
        msg = log.recv_match(type=["ATTITUDE", "LOCAL_POSITION_NED", "HEARTBEAT"], blocking=False)
        if msg is None:
            break
        kind = msg.get_type()
        src = msg.get_srcSystem()
        if kind == "HEARTBEAT":
            if msg.get_srcComponent() != 1 or msg.autopilot == mavutil.mavlink.MAV_AUTOPILOT_INVALID:
                continue  # a ground station's heartbeat
            if s.sysid is None:
                s.sysid = src
        if s.sysid is None or src != s.sysid:
            continue
        wall = getattr(msg, "_timestamp", 0.0)
        if t_first_wall is None:
            t_first_wall = wall
        if kind == "HEARTBEAT":
            mode = mavutil.mode_string_v10(msg)
            if mode != last_mode:
                t = (wall - t_first_wall) if wall_clock else last_boot_s
                s.modes.append((t, mode))
                last_mode = mode
            continue
        t = (wall - t_first_wall) if wall_clock else msg.time_boot_ms / 1000.0
        last_boot_s = msg.time_boot_ms / 1000.0
        if kind == "ATTITUDE":
            s.att_t.append(t)
            s.roll.append(math.degrees(msg.roll))
            s.pitch.append(math.degrees(msg.pitch))
            s.yaw.append(math.degrees(msg.yaw))
        else:
            s.pos_t.append(t)
            s.north.append(msg.x)
            s.east.append(msg.y)
            s.down.append(msg.z)
            s.vn.append(msg.vx)
            s.ve.append(msg.vy)
            s.vd.append(msg.vz)
    return s


def plot(s: Series, out_path: str, title: str, wall_clock: bool) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(11, 9), constrained_layout=True)
    ax_att, ax_vel, ax_pos = axes
    ax_att.plot(s.att_t, s.roll, label="roll")
    ax_att.plot(s.att_t, s.pitch, label="pitch")
    ax_att.plot(s.att_t, s.yaw, label="yaw")
    ax_att.set_ylabel("attitude [deg]")
    ax_vel.plot(s.pos_t, s.vn, label="v north")
    ax_vel.plot(s.pos_t, s.ve, label="v east")
    ax_vel.plot(s.pos_t, s.vd, label="v down")
    ax_vel.set_ylabel("velocity NED [m/s]")
    ax_pos.plot(s.pos_t, s.north, label="north")
    ax_pos.plot(s.pos_t, s.east, label="east")
    ax_pos.plot(s.pos_t, [-d for d in s.down], label="altitude (-down)")
    ax_pos.set_ylabel("position [m]")
    ax_pos.set_xlabel("wall-clock time since log start [s]" if wall_clock else "vehicle time (time_boot_ms) [s]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize="small")
        for t, mode in s.modes:
            ax.axvline(t, color="0.6", linestyle="--", linewidth=0.8)
    for t, mode in s.modes:
        ax_att.annotate(mode, (t, 1.0), xycoords=("data", "axes fraction"), rotation=90, va="top",
                        ha="right", fontsize="x-small", color="0.35")
    ax_att.set_title(title)
    fig.savefig(out_path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("tlog", help="telemetry log written by MAVProxy, QGroundControl or mavquad")
    ap.add_argument("-o", "--out", help="PNG to write (default: the tlog's name with .png)")
    ap.add_argument("--sysid", type=int, help="vehicle to plot (default: the first autopilot in the log)")
    ap.add_argument("--wall-clock", action="store_true", help="x axis from the log's receive times")
    args = ap.parse_args(argv)
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        print("matplotlib is not installed: pip install -e '.[plot]'", file=sys.stderr)
        return 2
    if not os.path.isfile(args.tlog):
        print(f"no such file: {args.tlog}", file=sys.stderr)
        return 1
    s = read_tlog(args.tlog, args.sysid, args.wall_clock)
    if not s.att_t and not s.pos_t:
        who = f"system {args.sysid}" if args.sysid is not None else "any autopilot"
        print(f"{args.tlog}: no ATTITUDE or LOCAL_POSITION_NED from {who}", file=sys.stderr)
        return 1
    out = args.out or os.path.splitext(args.tlog)[0] + ".png"
    plot(s, out, f"{os.path.basename(args.tlog)}, system {s.sysid}", args.wall_clock)
    span = (s.pos_t or s.att_t)
    print(f"{out}: system {s.sysid}, {len(s.att_t)} ATTITUDE, {len(s.pos_t)} LOCAL_POSITION_NED, "
          f"{span[-1] - span[0]:.1f} s, modes: {' -> '.join(m for _, m in s.modes) or 'none'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
