"""`mavquad bench --runtime`: the real-time loop with MAVLink, measured.

- CPU: a `mavquad run` process at 1x (default rates, zenoh off: its cost is
  measured by tools/bench_zenoh.py) with a pymavlink client streaming
  setpoints at 20 Hz; its CPU time from the kernel over its wall time.
- Pacing drift: from the client, (wall - time_boot_ms) at the start of the run
  against the same at the end, each the minimum over a 2 s window (the
  minimum filters out queueing delays, leaving the pacing).
- Setpoint latency: in-process, a client thread sends setpoints; for each one,
  the control step that was next when it was sent against the control step that
  first ran with it. 1 means "applied by the next controller step".
Figures are printed; nothing here asserts a speed.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time

INSTANCE = 90           # the swarm layout's ports 15150-15152, away from the defaults and the tests
WINDOW_S = 2.0


def _client(api_port: int):
    from pymavlink import mavutil

    return mavutil.mavlink_connection(f"udpout:127.0.0.1:{api_port}", source_system=250, source_component=190,
                                      dialect="common")


def _send_setpoint(conn, vx: float) -> None:
    from pymavlink.dialects.v20 import common as m

    mask = (m.POSITION_TARGET_TYPEMASK_X_IGNORE | m.POSITION_TARGET_TYPEMASK_Y_IGNORE
            | m.POSITION_TARGET_TYPEMASK_Z_IGNORE | m.POSITION_TARGET_TYPEMASK_AX_IGNORE
            | m.POSITION_TARGET_TYPEMASK_AY_IGNORE | m.POSITION_TARGET_TYPEMASK_AZ_IGNORE
            | m.POSITION_TARGET_TYPEMASK_YAW_IGNORE | m.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)
    conn.mav.set_position_target_local_ned_send(0, 0, 0, m.MAV_FRAME_LOCAL_NED, mask,
                                                0, 0, 0, vx, 0, 0, 0, 0, 0, 0, 0)


def bench_cpu_and_drift(seconds: float) -> dict[str, float]:
    from gcs_bridge.mavlink.layout import addressing

    api_port = addressing(INSTANCE).api_bind
    cmd = [sys.executable, "-m", "gcs_bridge.cli", "run", "--instance", str(INSTANCE), "--no-zenoh",
           "--duration", f"{seconds + 3.0:g}"]
    proc = start_vehicle(cmd)
    try:
        conn = _client(api_port)
        offsets: list[tuple[float, float]] = []        # (wall, wall - sim)
        t0 = time.monotonic()
        next_sp = t0
        cpu0 = _cpu_of(proc.pid)
        while time.monotonic() - t0 < seconds:
            now = time.monotonic()
            if now >= next_sp:
                _send_setpoint(conn, 0.0)
                next_sp += 0.05
            msg = conn.recv_match(type=["ATTITUDE", "LOCAL_POSITION_NED"], blocking=True, timeout=0.05)
            if msg is not None:
                t = time.monotonic()
                offsets.append((t, t - msg.time_boot_ms / 1000.0))
        wall = time.monotonic() - t0
        cpu = _cpu_of(proc.pid) - cpu0
        conn.close()
    finally:
        stop_process(proc)
    start = [o for t, o in offsets if t - t0 < WINDOW_S]
    end = [o for t, o in offsets if t - t0 > wall - WINDOW_S]
    drift_ms = (min(end) - min(start)) * 1000.0 if start and end else float("nan")
    return {"runtime_seconds": wall, "runtime_cpu_percent": 100.0 * cpu / wall, "pacing_drift_ms": drift_ms,
            "telemetry_messages": float(len(offsets))}


def start_vehicle(cmd: list[str], cwd: str | None = None) -> subprocess.Popen:
    """Start `mavquad run` (cmd should bound it with --duration); return once it
    prints its ready line, or after 30 s."""
    from gcs_bridge.cli.run import READY_PREFIX

    proc = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    deadline = time.monotonic() + 30.0
    for line in proc.stdout:                       # bounded by the vehicle's own --duration
        if line.startswith(READY_PREFIX) or time.monotonic() > deadline:
            break
    return proc


def stop_process(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _cpu_of(pid: int) -> float:
    """User + system CPU seconds of a running process (Linux /proc)."""
    return _stat_cpu_s(f"/proc/{pid}/stat")


def cpu_by_thread(pid: int) -> dict[tuple[int, str], float]:
    """User + system CPU seconds of each thread of a running process, keyed by
    (thread id, thread name); threads that end between the reads are left out."""
    out: dict[tuple[int, str], float] = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{tid}/comm") as f:
                name = f.read().strip()
            out[(int(tid), name)] = _stat_cpu_s(f"/proc/{pid}/task/{tid}/stat")
        except OSError:
            continue
    return out


def _stat_cpu_s(path: str) -> float:
    with open(path) as f:
        fields = f.read().rsplit(")", 1)[1].split()   # the name in (...) may hold spaces
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def bench_setpoint_latency(seconds: float = 5.0) -> dict[str, float]:
    from gcs_bridge.mavlink.link import MavlinkBridge, default_link_plans
    from gcs_bridge.mavlink.telemetry import TelemetryContext
    from vehicle.runtime import Runtime
    from vehicle.sim import Vehicle

    vehicle = Vehicle()
    bridge = MavlinkBridge.open(vehicle, TelemetryContext(sysid=1 + INSTANCE, instance=INSTANCE), default_link_plans(INSTANCE))
    clock_log: list[tuple[float, int]] = []            # (wall, steps) at each poll
    applied: dict[float, int] = {}                     # vx -> first control step that ran with it
    k = vehicle.steps_per_control

    class Probe:
        """Wraps the bridge: notes the wall/sim mapping and which control step saw each setpoint."""

        def deadline(self):
            return bridge.deadline()

        def on_timer(self, v):
            bridge.on_timer(v)

        def poll(self, v, timeout_s):
            clock_log.append((time.monotonic(), v.steps))
            arrived = bridge.poll(v, timeout_s)
            sp = v.modes.active_setpoint
            if sp is not None and sp.velocity_mps[0] not in applied:
                applied[sp.velocity_mps[0]] = v.steps // k + 1      # the next control step uses it
            return arrived

        def close(self):
            bridge.close()

    sent: dict[float, float] = {}

    def client():
        conn = _client(bridge.links["api"].bound[1])
        t0 = time.monotonic()
        i = 0
        while time.monotonic() - t0 < seconds - 0.5:
            i += 1
            vx = (i % 160) * 0.0625 + 0.0625     # exact in float32, as it travels
            if vx in sent:
                break
            sent[vx] = time.monotonic()
            _send_setpoint(conn, vx)
            time.sleep(0.05)                        # the client's own 20 Hz, not the vehicle's clock
        conn.close()

    th = threading.Thread(target=client, daemon=True)
    th.start()
    try:
        Runtime(vehicle, [Probe()], speed=1.0, duration_s=seconds).run()
    finally:
        bridge.close()
        th.join(timeout=5)
    lags = []
    for vx, t_send in sent.items():
        if vx not in applied:
            continue
        before = [(t, s) for t, s in clock_log if t <= t_send]
        if not before:
            continue
        t_rec, steps_rec = before[-1]
        steps_at_send = steps_rec + (t_send - t_rec) / vehicle.dt_s
        next_control_at_send = int(steps_at_send // k) + 1
        lags.append(applied[vx] - next_control_at_send + 1)
    return {"setpoint_latency_control_steps": float(max(lags)) if lags else float("nan"),
            "setpoints_measured": float(len(lags)),
            "setpoints_applied_next_step_percent": 100.0 * sum(1 for x in lags if x <= 1) / len(lags) if lags else 0.0}


def bench_runtime(seconds: float = 20.0) -> dict[str, float]:
    out = bench_cpu_and_drift(seconds)
    out.update(bench_setpoint_latency())
    return out
