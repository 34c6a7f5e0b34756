#!/usr/bin/env python3
"""Time mission uploads to a running vehicle, the way QGC's PlanManager does them.

Each run sends MISSION_COUNT, answers every MISSION_REQUEST_INT with its
MISSION_ITEM_INT and stops the clock at the MISSION_ACK. It prints every run's
wall time and the median, then clears the mission.

Example (vehicle instance 0, GCS port):
    python tools/bench_mission_upload.py --connect udpout:127.0.0.1:18570 --items 500 --runs 5
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink is imported: speak MAVLink 2

from pymavlink import mavutil  # noqa: E402

M = mavutil.mavlink
WAIT_S = 10.0
HOME = (47.397742, 8.545594)


def items(target: int, n: int) -> list:
    return [M.MAVLink_mission_item_int_message(
        target, 1, seq, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT, 0, 1, 0.0, 0.0, 0.0, math.nan,
        int(round((HOME[0] + 1e-5 * seq) * 1e7)), int(round(HOME[1] * 1e7)), 20.0, 0) for seq in range(n)]


def upload(conn, target: int, plan: list) -> float:
    start = time.perf_counter()
    conn.mav.mission_count_send(target, 1, len(plan), 0)
    deadline = time.monotonic() + WAIT_S
    for _ in range(20 * len(plan) + 100):
        m = conn.recv_match(type=["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"], blocking=True,
                            timeout=max(0.0, deadline - time.monotonic()))
        if m is None:
            raise RuntimeError("no answer from the vehicle")
        if m.get_srcSystem() != target:
            continue
        if m.get_type() == "MISSION_ACK":
            if m.type != M.MAV_MISSION_ACCEPTED:
                raise RuntimeError(f"upload refused: MISSION_ACK {m.type}")
            return time.perf_counter() - start
        conn.mav.send(plan[m.seq])
        deadline = time.monotonic() + WAIT_S
    raise RuntimeError("upload did not end")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connect", default="udpout:127.0.0.1:18570")
    ap.add_argument("--items", type=int, default=500)
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args()
    conn = mavutil.mavlink_connection(args.connect, source_system=255, source_component=190)
    conn.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=WAIT_S)
    if hb is None:
        print("FAILED: no HEARTBEAT", file=sys.stderr)
        return 1
    target = hb.get_srcSystem()
    plan = items(target, args.items)
    times = []
    try:
        for k in range(args.runs):
            times.append(upload(conn, target, plan))
            print(f"run {k + 1}: {args.items} items in {times[-1] * 1e3:.1f} ms", flush=True)
    except RuntimeError as exc:
        print(f"FAILED: {exc}", file=sys.stderr)
        return 1
    finally:
        conn.mav.mission_clear_all_send(target, 1, M.MAV_MISSION_TYPE_MISSION)
    print(f"median: {statistics.median(times) * 1e3:.1f} ms for {args.items} items "
          f"({statistics.median(times) / args.items * 1e6:.0f} us per item)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
