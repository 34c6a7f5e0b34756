"""The user-facing tools run as a user would run them: as scripts, against a live vehicle.

tools/fly_square.py flies a square over the API link, and the vehicle's own
--log tlog of that flight is then plotted by tools/plot_tlog.py. The
vehicle runs at SPEED (the script's 20 Hz wall-clock setpoint stream is then
20/SPEED Hz of simulated time, well above the offboard-loss rule).
Instances 37-38.
"""

from __future__ import annotations

import math
import os
import struct
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FLY_SQUARE = REPO / "tools" / "fly_square.py"
PLOT_TLOG = REPO / "tools" / "plot_tlog.py"
SPEED = 3.0
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def run_tool(args: list[str], timeout_s: float) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], cwd=REPO, capture_output=True, text=True, timeout=timeout_s,
                          env=dict(os.environ, PYTHONUNBUFFERED="1"))


def test_fly_square_flies_four_corners_and_lands_then_the_tlog_plots(mavquad_vehicle, tmp_path):
    pytest.importorskip("matplotlib")
    tlog = tmp_path / "flight.tlog"
    v = mavquad_vehicle(38, speed=SPEED, extra=["--log", str(tlog)])
    side = 4.0
    done = run_tool([str(FLY_SQUARE), "--connect", f"udpin:127.0.0.1:{v.api_destination}",
                     "--side", str(side), "--speed", "2", "--alt", "3"], timeout_s=180)
    out = done.stdout
    assert done.returncode == 0, f"fly_square failed ({done.returncode}):\n{out}\n{done.stderr}"
    for k in range(1, 5):
        assert f"corner {k}/4 reached" in out, out
    assert "OFFBOARD" in out and "landed and disarmed" in out
    # The corners it reports are where they should be (N/E within the tolerance plus a margin).
    reached = [line for line in out.splitlines() if "reached: N=" in line]
    expected = [(side, 0.0), (side, side), (0.0, side), (0.0, 0.0)]
    start_n = start_e = None
    for line, (en, ee) in zip(reached, expected):
        n = float(line.split("N=")[1].split()[0])
        e = float(line.split("E=")[1].split()[0])
        if start_n is None:   # the square starts where the climb ended
            start_n, start_e = n - side, e
        assert math.hypot(n - (start_n + en), e - (start_e + ee)) < 0.6, line

    v.stop()   # flush and close the tlog
    png = tmp_path / "flight.png"
    plotted = run_tool([str(PLOT_TLOG), str(tlog), "-o", str(png)], timeout_s=120)
    assert plotted.returncode == 0, plotted.stdout + plotted.stderr
    assert png.read_bytes()[:8] == PNG_MAGIC
    assert f"system {v.sysid}" in plotted.stdout and "OFFBOARD" in plotted.stdout, plotted.stdout


def test_fly_square_fails_clearly_without_a_vehicle():
    # Instance 37's API destination; no vehicle is started on it.
    done = run_tool([str(FLY_SQUARE), "--connect", "udpin:127.0.0.1:14577", "--connect-timeout", "1"], timeout_s=30)
    assert done.returncode == 1
    assert "FAILED: timed out" in done.stderr and "HEARTBEAT" in done.stderr, done.stderr


def _synthetic_tlog(path: Path) -> None:
    """A tlog as MAVProxy writes it: 8-byte big-endian microseconds, then the MAVLink frame."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink.dialects.v20 import common as mavlink2

    vehicle = mavlink2.MAVLink(None, srcSystem=7, srcComponent=1)
    gcs = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    frames = []
    for i in range(50):
        t_ms = i * 100
        custom = (6 << 16) if i >= 25 else (4 << 16) | (3 << 24)   # HOLD, then OFFBOARD
        if i % 10 == 0:
            frames.append((t_ms, vehicle.heartbeat_encode(2, 12, 1, custom, 4).pack(vehicle)))
            frames.append((t_ms, gcs.heartbeat_encode(6, 8, 0, 0, 4).pack(gcs)))
        frames.append((t_ms, vehicle.attitude_encode(t_ms, 0.01 * i, -0.02, 0.5, 0, 0, 0).pack(vehicle)))
        frames.append((t_ms, vehicle.local_position_ned_encode(t_ms, 0.1 * i, 0.0, -3.0, 1.0, 0.0, 0.0)
                       .pack(vehicle)))
    with open(path, "wb") as f:
        for t_ms, frame in frames:
            f.write(struct.pack(">Q", 1_700_000_000_000_000 + t_ms * 1000) + bytes(frame))


def test_plot_tlog_on_a_synthetic_log(tmp_path):
    pytest.importorskip("matplotlib")
    tlog = tmp_path / "synthetic.tlog"
    _synthetic_tlog(tlog)
    done = run_tool([str(PLOT_TLOG), str(tlog)], timeout_s=120)
    assert done.returncode == 0, done.stdout + done.stderr
    assert (tmp_path / "synthetic.png").read_bytes()[:8] == PNG_MAGIC
    assert "system 7, 50 ATTITUDE, 50 LOCAL_POSITION_NED, 4.9 s, modes: LOITER -> OFFBOARD" in done.stdout

    missing = run_tool([str(PLOT_TLOG), str(tlog), "--sysid", "99"], timeout_s=60)
    assert missing.returncode == 1 and "no ATTITUDE or LOCAL_POSITION_NED from system 99" in missing.stderr
