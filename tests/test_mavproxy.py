"""The real MAVProxy 1.8.75 ground station, driven over its stdin, flies the vehicle.

MAVProxy connects with ``udpout`` to the vehicle's bound GCS port (18570+N),
which answers any sender. The test therefore never binds 14550, where a
user's QGroundControl or another vehicle may be. Its logs and state go into
pytest's tmp_path: cwd, HOME and --state-basedir all point there.

Two MAVProxy 1.8.75 quirks shape the commands:

* ``--non-interactive`` and ``--daemon`` do not read stdin, so MAVProxy runs
  interactively with stdin as a pipe (EOF ends it).
* ``mode OFFBOARD`` (any PX4 mode by name) fails in MAVProxy 1.8.75 with
  pymavlink 2.4.50: pymavlink's px4_map values are tuples, which MAVProxy
  passes to set_mode, and it prints "required argument is not a float". The
  test sends the same DO_SET_MODE itself: ``long MAV_CMD_DO_SET_MODE 1 6 0``.
  ``takeoff ALT`` sends ALT as param7, which PX4 reads as AMSL, so the test
  uses ``long MAV_CMD_NAV_TAKEOFF`` with NaN (= MIS_TAKEOFF_ALT).

``velocity x y z`` sends one BODY_NED setpoint (type_mask 0x0FC7), so it is
repeated at 10 Hz wall. At SPEED 2 that is 5 Hz of simulated time, above
the offboard-loss rule. Instances 35-36.
"""

from __future__ import annotations

import os
import queue
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from vehicle.params import ParameterStore

REPO = Path(__file__).resolve().parents[1]
SPEED = 2.0
MAVPROXY = shutil.which("mavproxy.py", path=os.path.dirname(sys.executable)) or shutil.which("mavproxy.py")
pytestmark = pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy is not installed (pip install -e '.[test]')")

POSITION_RE = re.compile(r"LOCAL_POSITION_NED \{.*?\btime_boot_ms : (\d+),.*?\bx : (\S+), y : (\S+), z : (\S+?)[,}]")


class MavproxySession:
    """One MAVProxy process: lines in through stdin, output lines through a queue, every wait bounded."""

    def __init__(self, gcs_port: int, target_sysid: int, state_dir: Path) -> None:
        self.state_dir = state_dir
        cmd = [MAVPROXY, f"--master=udpout:127.0.0.1:{gcs_port}", f"--state-basedir={state_dir}",
               "--default-modules=link,param,arm,mode,cmdlong,ftp,log", "--source-system=255",
               f"--target-system={target_sysid}", "--target-component=1"]
        env = dict(os.environ, PYTHONUNBUFFERED="1", HOME=str(state_dir))
        self.proc = subprocess.Popen(cmd, cwd=state_dir, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, bufsize=1, start_new_session=True)
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.transcript: list[str] = []
        self._write_lock = threading.Lock()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))
        self.lines.put(None)

    def send(self, command: str) -> None:
        with self._write_lock:
            self.transcript.append(f"> {command}")
            self.proc.stdin.write(command + "\n")
            self.proc.stdin.flush()

    def expect(self, pattern: str | re.Pattern, timeout_s: float) -> re.Match | str:
        """Wait for an output line containing ``pattern`` (substring or regex); fail with the transcript."""
        end = time.monotonic() + timeout_s
        while True:
            remaining = end - time.monotonic()
            if remaining <= 0:
                break
            try:
                line = self.lines.get(timeout=remaining)
            except queue.Empty:
                break
            if line is None:
                pytest.fail(f"MAVProxy exited (code {self.proc.poll()}) while waiting for {pattern!r}\n"
                            + self.tail())
            self.transcript.append(line)
            if isinstance(pattern, re.Pattern):
                match = pattern.search(line)
                if match:
                    return match
            elif pattern in line:
                return line
        pytest.fail(f"MAVProxy printed no {pattern!r} within {timeout_s:.1f} s\n" + self.tail())

    def tail(self, n: int = 40) -> str:
        return "--- MAVProxy transcript (last lines) ---\n" + "\n".join(self.transcript[-n:])

    def close(self) -> None:
        try:
            self.proc.stdin.close()   # EOF: MAVProxy's input loop sets its stop event
        except OSError:
            pass
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)


class Streamer:
    """Repeat a MAVProxy command at a fixed wall-clock rate from a thread (offboard setpoint stream)."""

    def __init__(self, session: MavproxySession, command: str, hz: float = 10.0) -> None:
        self.session, self.command, self.period = session, command, 1.0 / hz
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        next_t = time.monotonic()
        for _ in range(10_000):   # bounded: 1000 s at 10 Hz
            if self._stop.is_set():
                return
            self.session.send(self.command)
            next_t += self.period
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=2)


def position(session: MavproxySession) -> tuple[int, float, float, float]:
    """The latest LOCAL_POSITION_NED MAVProxy holds: (time_boot_ms, x, y, z)."""
    session.send("status LOCAL_POSITION_NED")
    match = session.expect(POSITION_RE, 5)
    t_ms, x, y, z = match.groups()
    return int(t_ms), float(x), float(y), float(z)


def wait_sim(session: MavproxySession, until_ms: int, wall_s: float = 30.0) -> tuple[int, float, float, float]:
    """Poll LOCAL_POSITION_NED until the vehicle's own clock reaches until_ms (simulated
    time, not a wall-clock sleep); bounded in queries and in wall time."""
    end = time.monotonic() + wall_s
    for _ in range(int(wall_s / 0.1)):
        sample = position(session)
        if sample[0] >= until_ms or time.monotonic() > end:
            break
        time.sleep(0.1)                            # pace the queries only
    assert sample[0] >= until_ms, f"vehicle clock at {sample[0]} ms, wanted {until_ms} ms\n" + session.tail()
    return sample


@pytest.fixture
def mavproxy(tmp_path):
    sessions: list[MavproxySession] = []

    def start(vehicle) -> MavproxySession:
        s = MavproxySession(vehicle.gcs_port, vehicle.sysid, tmp_path)
        sessions.append(s)
        return s

    yield start
    for s in sessions:
        s.close()


def test_mavproxy_params_arm_mode_and_velocity(mavquad_vehicle, mavproxy, tmp_path):
    repo_logs_before = set(REPO.glob("*.tlog")) | set(REPO.glob("*.parm"))
    v = mavquad_vehicle(35, speed=SPEED)
    mp = mavproxy(v)

    mp.expect(f"Detected vehicle {v.sysid}:1", 15)
    count = len(ParameterStore().names())
    mp.expect(f"Received {count} parameters", 20)   # FTP is NAKed, then PARAM_REQUEST_LIST
    mp.send("param show MIS_TAKEOFF_ALT")
    line = mp.expect("MIS_TAKEOFF_ALT", 5)
    assert float(line.split()[-1]) == pytest.approx(ParameterStore().get("MIS_TAKEOFF_ALT"))

    mp.send("arm throttle")
    mp.expect("COMPONENT_ARM_DISARM: ACCEPTED", 5)
    mp.expect("ARMED", 5)

    mp.send("long MAV_CMD_NAV_TAKEOFF 0 0 0 nan nan nan nan")
    mp.expect("NAV_TAKEOFF: ACCEPTED", 5)
    mp.expect("Mode TAKEOFF", 5)
    mp.expect("Mode LOITER", 20 / SPEED + 10)   # climb done: PX4 shows HOLD as AUTO.LOITER
    start_ms, start_n, start_e, start_d = position(mp)
    assert -start_d > 2.0, "the takeoff climbed to MIS_TAKEOFF_ALT"

    with Streamer(mp, "velocity 0 0 0"):
        wait_sim(mp, start_ms + 1000)              # the stream must exist before OFFBOARD
        mp.send("long MAV_CMD_DO_SET_MODE 1 6 0")  # what `mode OFFBOARD` should send
        mp.expect("DO_SET_MODE: ACCEPTED", 5)
        mp.expect("Mode OFFBOARD", 5)
    with Streamer(mp, "velocity 1 0 0"):           # BODY_NED forward; the vehicle faces north
        offboard_ms = position(mp)[0]
        _, n, e, d = wait_sim(mp, offboard_ms + 6000)   # 6 s of simulated time at 1 m/s
    assert n - start_n > 2.0, f"moved north {n - start_n:.2f} m in OFFBOARD (from {start_n:.2f} to {n:.2f})"
    assert abs(e - start_e) < 1.0
    assert abs(d - start_d) < 1.0

    mp.send("long MAV_CMD_NAV_LAND nan nan nan nan nan nan nan")
    mp.expect("NAV_LAND: ACCEPTED", 5)
    mp.expect("DISARMED", 40 / SPEED + 10)

    mp.close()
    assert mp.proc.returncode is not None
    assert (tmp_path / "mav.tlog").stat().st_size > 0, "MAVProxy's telemetry log went to the temp dir"
    repo_logs_after = set(REPO.glob("*.tlog")) | set(REPO.glob("*.parm"))
    assert repo_logs_after == repo_logs_before, "MAVProxy wrote logs into the repository"
