"""Pacing simulated time against the wall clock, and driving the I/O ports.

Simulated time is the master clock (vehicle.sim counts physics steps). This
layer only decides *when* to take those steps: at real time, k times faster,
or as fast as possible. It paces to absolute deadlines -- step n is due at
wall time start + n dt / speed -- so a late wake-up is caught up with more
fixed steps, never with a longer step and never with ``sleep(dt)``. Between
steps it hands the remaining time to the ports' ``poll`` (which waits on their
sockets), so input is handled as it arrives.

The vehicle knows nothing of networks: a :class:`Port` (MAVLink bridge, zenoh
mirror) is anything with the four methods below. Ports run their timers in list
order, and the first port is the one that waits for input (the MAVLink bridge,
which selects on its sockets); the others are drained without waiting just
before it. Put the primary link first: what runs after it in the same wake-up
finds the shared code and data already in the caches (measured: the zenoh
mirror after the bridge costs about 0.5 % of a core less than before it).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from vehicle.sim import Vehicle

# After a stall longer than this (suspend, debugger), re-anchor instead of
# racing through the backlog; the skipped wall time is counted and reported.
MAX_CATCH_UP_S = 1.0
# In free-running mode, let the ports look at their sockets this often (sim time).
FREE_RUN_POLL_S = 0.004
# At real time (or k x), wake at least this often (wall) even when no port has a timer.
MAX_WAKE_S = 0.02


class Port(Protocol):
    def deadline(self) -> float | None:
        """Next simulated time (s) at which on_timer must run; None: no timer."""

    def on_timer(self, vehicle: Vehicle) -> None:
        """Called once vehicle.time_s >= deadline(): send what is due."""

    def poll(self, vehicle: Vehicle, timeout_s: float) -> bool:
        """Wait at most timeout_s of wall time for input; handle what arrived.
        True if anything did (only then may the port's deadline have moved)."""

    def close(self) -> None:
        """Release sockets and sessions."""


class Clock(Protocol):
    def __call__(self) -> float: ...


@dataclass(frozen=True, slots=True)
class RuntimeStats:
    sim_time_s: float
    wall_time_s: float
    cpu_time_s: float
    steps: int
    stalls: int              # times the loop fell more than MAX_CATCH_UP_S behind and re-anchored
    max_lag_s: float         # worst lateness of a physics step behind its deadline (wall)
    max_gap_s: float = 0.0   # longest wall time between two looks at the clock: one batch of steps, timers and input

    @property
    def realtime_factor(self) -> float:
        return self.sim_time_s / self.wall_time_s if self.wall_time_s > 0 else float("inf")

    @property
    def cpu_fraction(self) -> float:
        return self.cpu_time_s / self.wall_time_s if self.wall_time_s > 0 else 0.0


def describe_stall(sim_time_s: float, behind_s: float, gap_s: float) -> str:
    """One line for a user about a stall that ``on_stall`` reported."""
    return (f"{behind_s:.2f} s behind at {sim_time_s:.1f} s simulated, re-anchored "
            f"(longest gap {1e3 * gap_s:.0f} ms)")


class Runtime:
    """Runs a vehicle and its ports until stopped or until duration_s of sim time."""

    def __init__(self, vehicle: Vehicle, ports: list[Port], *, speed: float | None = 1.0,
                 duration_s: float | None = None, clock: Clock = time.monotonic,
                 on_stall: Callable[[float, float, float], None] | None = None) -> None:
        """``on_stall(sim_time_s, behind_s, gap_s)`` is told of each stall as it
        happens: how far behind the loop was, and the longest single gap between
        its looks at the clock since the last stall (one long gap: the process was
        blocked or not scheduled; many short ones: it could not keep up)."""
        if speed is not None and not speed > 0.0:
            raise ValueError(f"speed must be positive or None (as fast as possible), got {speed}")
        self.vehicle = vehicle
        self.ports = list(ports)
        self.speed = speed
        self.duration_s = duration_s
        self.clock = clock
        self.on_stall = on_stall
        self._stop = False

    def request_stop(self) -> None:
        """Safe from a signal handler: the loop ends after its current batch."""
        self._stop = True

    def _next_deadline(self) -> float:
        d = [p.deadline() for p in self.ports]
        return min((x for x in d if x is not None), default=float("inf"))

    def _run_timers(self) -> None:
        v = self.vehicle
        t = v.time_s + 1e-12
        for p in self.ports:
            dl = p.deadline()
            if dl is not None and dl <= t:
                p.on_timer(v)

    def run(self) -> RuntimeStats:
        v = self.vehicle
        dt = v.dt_s
        end_step = None if self.duration_s is None else v.steps + round(self.duration_s / dt)
        wall0 = self.clock()
        cpu0 = time.process_time()
        step0 = v.steps
        anchor_wall, anchor_step = wall0, v.steps
        stalls = 0
        max_lag = 0.0
        max_gap = gap_since_stall = 0.0
        last_look = wall0
        self._run_timers()
        # deadlines move only when timers run or input arrives: ask again only then
        next_deadline = self._next_deadline()
        while not self._stop and (end_step is None or v.steps < end_step):
            if self.speed is None:
                target = v.steps + max(1, round(FREE_RUN_POLL_S / dt))
            else:
                now = self.clock()
                gap = now - last_look
                last_look = now
                if gap > gap_since_stall:
                    gap_since_stall = gap
                    max_gap = max(max_gap, gap)
                # (+1e-6 step: wall times computed from step counts must map back to them)
                due = anchor_step + int((now - anchor_wall) * self.speed / dt + 1e-6)
                behind_s = (due - v.steps) * dt / self.speed
                if behind_s > MAX_CATCH_UP_S:
                    stalls += 1
                    if self.on_stall is not None:
                        self.on_stall(v.time_s, behind_s, gap_since_stall)
                    gap_since_stall = 0.0
                    anchor_wall, anchor_step = now, v.steps
                    due = v.steps
                elif due > v.steps:
                    max_lag = max(max_lag, behind_s - dt / self.speed)
                target = due
            if end_step is not None:
                target = min(target, end_step)
            k = v.steps_per_control
            while v.steps < target:
                v.step()
                if v.time_s + 1e-12 >= next_deadline:
                    self._run_timers()
                    next_deadline = self._next_deadline()
                if v.steps % k == 0 and v.steps < target:
                    # catching up: look at the sockets before each further
                    # control step, so input is not held back by the backlog
                    arrived = False
                    for p in self.ports:
                        arrived = p.poll(v, 0.0) or arrived
                    if arrived:
                        next_deadline = self._next_deadline()
            if self._stop or (end_step is not None and v.steps >= end_step):
                break
            if self.speed is None:
                timeout = 0.0
            else:
                # Sleep until a port has something due (telemetry), at most
                # MAX_WAKE_S. Input does not need a timer: the ports' poll
                # returns when a datagram arrives, the loop then steps up to the
                # present, and the next control step uses it. Fewer wake-ups
                # cost less CPU (each one runs on a cold cache).
                wake_step = v.steps + max(1, round(MAX_WAKE_S * self.speed / dt))
                if next_deadline != float("inf"):
                    wake_step = max(v.steps + 1, min(wake_step, math.ceil(next_deadline / dt - 1e-6)))
                next_wall = anchor_wall + (wake_step - anchor_step) * dt / self.speed
                timeout = max(0.0, next_wall - self.clock())
            # only the first port may block; the others are drained without waiting before it
            arrived = False
            for p in self.ports[1:]:
                arrived = p.poll(v, 0.0) or arrived
            if self.ports:
                arrived = self.ports[0].poll(v, timeout) or arrived
            elif timeout > 0.0:
                time.sleep(timeout)
            if arrived:
                next_deadline = self._next_deadline()
        wall = self.clock() - wall0
        return RuntimeStats(v.time_s - step0 * dt, wall, time.process_time() - cpu0, v.steps - step0, stalls, max_lag,
                            max_gap)
