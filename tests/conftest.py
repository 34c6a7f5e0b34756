"""Shared test helpers: a simulated vehicle in a subprocess, and fake snapshots.

Fixtures
--------
``mavquad_vehicle``
    A factory that starts ``python -m gcs_bridge.cli run --instance N ...`` in a
    new process group, waits for its ``mavquad ready:`` line and returns a
    :class:`RunningVehicle` with the ports to talk to::

        def test_something(mavquad_vehicle):
            v = mavquad_vehicle(instance=12, speed=10, extra=["--param", "COM_OF_LOSS_T=0.5"])
            conn = mavutil.mavlink_connection(v.api_udpout)   # "udpout:127.0.0.1:<14580+N>"
            ...

    Every vehicle started through the factory is stopped (SIGTERM, then SIGKILL
    to the group) when the test ends. ``--no-zenoh`` is passed unless
    ``zenoh=True``. Use a distinct instance per test module (10 and up; the
    MAVLink tests use 10-19; the MAVSDK, MAVProxy and zenoh tests pick their own
    ranges above 20) so tests never share ports. The GCS link of
    every instance sends to 127.0.0.1:14550 (as PX4 SITL does); tests should
    talk to ``api_port`` / ``gcs_port`` (the vehicle's own bound ports, which
    answer any sender) or listen on ``api_destination`` (14540+N).

    RunningVehicle fields: instance, sysid, speed, gcs_port (18570+N),
    api_port (14580+N), api_destination (14540+N), process (Popen), banner
    (lines printed up to ready), lines (everything so far: a thread drains the
    output for the vehicle's whole life), plus ``api_udpout`` / ``gcs_udpout``
    pymavlink connection strings, ``stop() -> (returncode, output after ready)``.

``make_snapshot``
    ``make_snapshot(**overrides) -> Snapshot`` with plausible values (on the
    ground, disarmed, HOLD) for sans-I/O tests that need no simulator.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from vehicle.interface import Battery, FlightMode, LandedState, Snapshot

REPO = Path(__file__).resolve().parents[1]
READY_PREFIX = "mavquad ready:"
START_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 10.0


@dataclass
class RunningProcess:
    """A mavquad command in its own process group, its output drained by a thread."""

    process: subprocess.Popen
    banner: list[str] = field(default_factory=list)     # lines up to and including the ready line
    lines: list[str] = field(default_factory=list)      # every line so far
    ready: threading.Event = field(default_factory=threading.Event)
    reader: threading.Thread | None = None

    def _read(self) -> None:
        """Drain the output for the process's whole life: a pipe nobody reads would
        fill and stall its loop. Ends at EOF, when the process exits."""
        assert self.process.stdout is not None
        for raw in self.process.stdout:
            line = raw.rstrip("\n")
            self.lines.append(line)
            if not self.ready.is_set():
                self.banner.append(line)
                if line.startswith(READY_PREFIX):
                    self.ready.set()
        self.ready.set()

    def start_reading(self) -> None:
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def wait_ready(self, timeout_s: float) -> bool:
        return bool(self.ready.wait(timeout_s) and self.process.poll() is None and self.banner[-1:]
                    and self.banner[-1].startswith(READY_PREFIX))

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> tuple[int, str]:
        """SIGTERM the process (a clean stop), SIGKILL its group if it hangs;
        return (exit code, what it printed after the ready line)."""
        proc = self.process
        if proc.poll() is None:
            try:
                os.killpg(proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait(timeout=timeout_s)
        if self.reader is not None:
            self.reader.join(timeout_s)
        return proc.returncode, "\n".join(self.lines[len(self.banner):])


def spawn_mavquad(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-u", "-m", "gcs_bridge.cli", *args], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, errors="replace", start_new_session=True)


@dataclass(kw_only=True)
class RunningVehicle(RunningProcess):
    instance: int
    sysid: int
    speed: float | None

    @property
    def gcs_port(self) -> int:
        return 18570 + self.instance

    @property
    def api_port(self) -> int:
        return 14580 + self.instance

    @property
    def api_destination(self) -> int:
        return 14540 + self.instance

    @property
    def api_udpout(self) -> str:
        return f"udpout:127.0.0.1:{self.api_port}"

    @property
    def gcs_udpout(self) -> str:
        return f"udpout:127.0.0.1:{self.gcs_port}"


def start_vehicle(instance: int, *, speed: float | str | None = 10, sysid: int | None = None,
                  extra: list[str] | None = None, zenoh: bool = False) -> RunningVehicle:
    """Start `mavquad run` and wait (bounded) for its ready line."""
    cmd = ["run", "--instance", str(instance), "--speed", "max" if speed is None else str(speed)]
    if sysid is not None:
        cmd += ["--sysid", str(sysid)]
    if not zenoh:
        cmd.append("--no-zenoh")
    cmd += list(extra or [])
    vehicle = RunningVehicle(process=spawn_mavquad(cmd), instance=instance,
                             sysid=sysid if sysid is not None else 1 + instance,
                             speed=None if speed is None else float(speed))
    vehicle.start_reading()
    if vehicle.wait_ready(START_TIMEOUT_S):
        return vehicle
    code, _ = vehicle.stop()
    raise RuntimeError(f"mavquad run did not become ready (exit {code}):\n" + "\n".join(vehicle.lines))


@pytest.fixture
def mavquad_vehicle():
    """Factory fixture: ``mavquad_vehicle(instance, speed=10, sysid=None, extra=None, zenoh=False)``."""
    started: list[RunningVehicle] = []

    def factory(instance: int, **kwargs) -> RunningVehicle:
        v = start_vehicle(instance, **kwargs)
        started.append(v)
        return v

    yield factory
    for v in started:
        v.stop()


@dataclass(kw_only=True)
class RunningSwarm(RunningProcess):
    """`mavquad swarm` in its own process group; ``manifest`` is its manifest file, read."""

    manifest_path: Path
    manifest: dict = field(default_factory=dict)

    @property
    def vehicles(self) -> list[dict]:
        return self.manifest["vehicles"]


SWARM_START_TIMEOUT_S = 120.0


def start_swarm(count: int, *, instance_base: int, manifest: Path, workers: int = 2, speed: float | str | None = 1,
                extra: list[str] | None = None, zenoh: bool = False) -> RunningSwarm:
    """Start `mavquad swarm` and wait (bounded) for its ready line, then read its manifest."""
    cmd = ["swarm", "--count", str(count), "--instance-base", str(instance_base), "--workers", str(workers),
           "--speed", "max" if speed is None else str(speed), "--manifest", str(manifest)]
    if not zenoh:
        cmd.append("--no-zenoh")
    cmd += list(extra or [])
    swarm = RunningSwarm(process=spawn_mavquad(cmd), manifest_path=manifest)
    swarm.start_reading()
    if swarm.wait_ready(SWARM_START_TIMEOUT_S):
        import json

        swarm.manifest = json.loads(manifest.read_text())
        return swarm
    code, _ = swarm.stop()
    raise RuntimeError(f"mavquad swarm did not become ready (exit {code}):\n" + "\n".join(swarm.lines[-40:]))


@pytest.fixture
def mavquad_swarm(tmp_path):
    """Factory fixture: ``mavquad_swarm(count, instance_base=..., workers=2, speed=1, extra=None, zenoh=False)``;
    every swarm started is stopped at the end of the test."""
    started: list[RunningSwarm] = []

    def factory(count: int, **kwargs) -> RunningSwarm:
        s = start_swarm(count, manifest=tmp_path / f"manifest-{len(started)}.json", **kwargs)
        started.append(s)
        return s

    yield factory
    for s in started:
        s.stop(timeout_s=30.0)


def _snapshot(**overrides) -> Snapshot:
    base = dict(
        time_s=0.0,
        position_ned_m=(0.0, 0.0, 0.0),
        velocity_ned_mps=(0.0, 0.0, 0.0),
        acceleration_ned_mps2=(0.0, 0.0, 0.0),
        q_wxyz=(1.0, 0.0, 0.0, 0.0),
        roll_rad=0.0,
        pitch_rad=0.0,
        yaw_rad=0.0,
        omega_frd_radps=(0.0, 0.0, 0.0),
        rotor_speed_radps=(0.0, 0.0, 0.0, 0.0),
        motor_voltage_v=(0.0, 0.0, 0.0, 0.0),
        motor_output=(0.0, 0.0, 0.0, 0.0),
        thrust_n=0.0,
        torque_nm=(0.0, 0.0, 0.0),
        armed=False,
        mode=FlightMode.HOLD,
        landed_state=LandedState.ON_GROUND,
        battery=Battery(voltage_v=12.6, current_a=0.5, consumed_mah=0.0, remaining=1.0),
        setpoint=None,
    )
    base.update(overrides)
    return Snapshot(**base)


@pytest.fixture
def make_snapshot():
    """Factory for a :class:`Snapshot`; keyword arguments override fields."""
    return _snapshot
