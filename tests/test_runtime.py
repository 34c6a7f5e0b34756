"""Pacing: simulated time is the master clock; the wall clock only paces it."""

import hashlib
import struct

import pytest

from vehicle.interface import Arm, FlightMode, SetMode, Setpoint, SetpointCommand, Takeoff
from vehicle.runtime import MAX_CATCH_UP_S, Runtime, describe_stall
from vehicle.sim import Vehicle, Wind


class ScriptedInputs:
    """A Port that delivers commands at given simulated times (timed inputs)."""

    def __init__(self, script):
        self.script = sorted(script, key=lambda x: x[0])
        self.i = 0
        self.results = []

    def deadline(self):
        return self.script[self.i][0] if self.i < len(self.script) else None

    def on_timer(self, vehicle):
        while self.i < len(self.script) and self.script[self.i][0] <= vehicle.time_s + 1e-12:
            self.results.append((vehicle.time_s, vehicle.submit(self.script[self.i][1])))
            self.i += 1

    def poll(self, vehicle, timeout_s):
        return False

    def close(self):
        pass


def script():
    s = [(0.1, Arm()), (0.2, Takeoff(altitude_m=2.0))]
    for k in range(20):                                   # 20 Hz offboard stream from t = 1.0
        s.append((1.0 + 0.05 * k, SetpointCommand(Setpoint(velocity_mps=(1.0, 0.5, 0.0), yaw_rate_radps=0.3))))
    s.append((1.3, SetMode(FlightMode.OFFBOARD)))
    return s


def fingerprint(v):
    return hashlib.sha256(struct.pack(f"{len(v.plant.state)}d", *v.plant.state)).hexdigest()


def run(speed, seconds=2.0):
    v = Vehicle(wind=Wind(mean_ned_mps=(0.5, -0.3, 0.0), gust_std_mps=0.8, seed=42))
    port = ScriptedInputs(script())
    stats = Runtime(v, [port], speed=speed, duration_s=seconds).run()
    return v, port, stats


def test_bit_identical_at_1x_10x_and_free_running():
    runs = {speed: run(speed) for speed in (1.0, 10.0, None)}
    prints = {speed: fingerprint(v) for speed, (v, _, _) in runs.items()}
    assert len(set(prints.values())) == 1, prints
    for v, port, stats in runs.values():
        assert stats.sim_time_s == pytest.approx(2.0)
        assert [r.accepted for _, r in port.results] == [True] * len(port.results)
        assert v.snapshot().mode is FlightMode.OFFBOARD


def test_commands_land_at_their_simulated_instant():
    _, port, _ = run(None)
    for (t, _), (t_script, _) in zip(port.results, sorted(script(), key=lambda x: x[0])):
        assert t == pytest.approx(t_script, abs=1e-9)


def test_realtime_pacing_tracks_the_wall_clock():
    _, _, stats = run(1.0, seconds=1.0)
    assert stats.sim_time_s == pytest.approx(1.0)
    assert stats.wall_time_s >= 1.0 - 0.01               # never ahead of the wall clock


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


class AdvancingPort:
    """Moves a fake wall clock in poll(), as real waiting would, with one long stall."""

    def __init__(self, clock, stall_at_s, stall_s):
        self.clock, self.stall_at, self.stall = clock, stall_at_s, stall_s
        self.stalled = False

    def deadline(self):
        return None

    def on_timer(self, vehicle):
        pass

    def poll(self, vehicle, timeout_s):
        self.clock.t += timeout_s
        if not self.stalled and vehicle.time_s >= self.stall_at:
            self.stalled = True
            self.clock.t += self.stall
        return False

    def close(self):
        pass


def test_short_stall_is_caught_up_with_fixed_steps():
    clock = FakeClock()
    v = Vehicle()
    stats = Runtime(v, [AdvancingPort(clock, 0.5, 0.3)], speed=1.0, duration_s=2.0, clock=clock).run()
    assert stats.stalls == 0
    assert stats.steps == 2000                            # all steps taken, none longer
    assert clock.t - 100.0 == pytest.approx(2.0, abs=0.005)   # back on the wall-clock schedule


def test_long_stall_re_anchors_and_is_counted():
    clock = FakeClock()
    v = Vehicle()
    told = []
    stats = Runtime(v, [AdvancingPort(clock, 0.5, MAX_CATCH_UP_S + 4.0)], speed=1.0, duration_s=2.0,
                    clock=clock, on_stall=lambda *stall: told.append(stall)).run()
    assert stats.stalls == 1
    assert stats.sim_time_s == pytest.approx(2.0)
    # told at once: when, how far behind, and that one blocked wait (not slow steps) caused it
    [(sim_s, behind_s, gap_s)] = told
    assert sim_s == pytest.approx(0.5, abs=0.01)
    assert behind_s == pytest.approx(MAX_CATCH_UP_S + 4.0, abs=0.05)
    assert gap_s == pytest.approx(MAX_CATCH_UP_S + 4.0, abs=0.05)
    assert stats.max_gap_s == pytest.approx(gap_s)
    assert describe_stall(0.5, 5.0, 5.0) == "5.00 s behind at 0.5 s simulated, re-anchored (longest gap 5000 ms)"


def test_speed_must_be_positive():
    with pytest.raises(ValueError):
        Runtime(Vehicle(), [], speed=0.0)


class RecordingPort:
    """Notes, in one shared log, each timer it runs and each poll's timeout; a
    poll moves the fake wall clock by its timeout, as real waiting would."""

    def __init__(self, name, log, period_s, clock):
        self.name, self.log, self.period_s, self.next_s, self.clock = name, log, period_s, 0.0, clock

    def deadline(self):
        return self.next_s

    def on_timer(self, vehicle):
        self.log.append((self.name, "timer", vehicle.steps))
        self.next_s += self.period_s

    def poll(self, vehicle, timeout_s):
        self.log.append((self.name, "poll", timeout_s))
        self.clock.t += timeout_s
        return False

    def close(self):
        pass


def test_timers_run_in_port_order_and_only_the_first_port_waits():
    clock = FakeClock()
    log = []
    ports = [RecordingPort("bridge", log, 0.02, clock), RecordingPort("mirror", log, 0.02, clock)]
    Runtime(Vehicle(), ports, speed=1.0, duration_s=0.5, clock=clock).run()
    timers = [(name, step) for name, kind, step in log if kind == "timer"]
    assert len(timers) == 2 * 26                                  # t = 0, 0.02, ..., 0.5
    for (first, step), (second, same_step) in zip(timers[::2], timers[1::2]):
        assert (first, second) == ("bridge", "mirror") and step == same_step   # same wake-up, bridge first
    waits = [(name, t) for name, kind, t in log if kind == "poll" and t > 0]
    assert waits and {name for name, _ in waits} == {"bridge"}
    # each wait is preceded by the mirror being drained without waiting
    for i, entry in enumerate(log):
        if entry[1] == "poll" and entry[2] > 0:
            assert log[i - 1] == ("mirror", "poll", 0.0)


class InputPort:
    """Input that moves the deadline: a request at ``arrives_s`` (simulated) asks
    for a timer ``then_s`` later, as SET_MESSAGE_INTERVAL or a setpoint would.
    Counts how often the runtime asks for the deadline."""

    def __init__(self, clock, arrives_s, then_s):
        self.clock, self.arrives_s, self.then_s = clock, arrives_s, then_s
        self.next_s, self.timers, self.asked = None, [], 0

    def deadline(self):
        self.asked += 1
        return self.next_s

    def on_timer(self, vehicle):
        self.timers.append(vehicle.steps)
        self.next_s = None

    def poll(self, vehicle, timeout_s):
        self.clock.t += timeout_s
        if self.arrives_s is not None and vehicle.time_s >= self.arrives_s:
            self.arrives_s, self.seen_s = None, vehicle.time_s
            self.next_s = self.seen_s + self.then_s
            return True
        return False

    def close(self):
        pass


def test_input_that_moves_a_deadline_is_seen_and_quiet_polls_ask_nothing():
    clock = FakeClock()
    v = Vehicle()
    port = InputPort(clock, arrives_s=0.3005, then_s=0.05)
    Runtime(v, [port], speed=1.0, duration_s=1.0, clock=clock).run()
    (step,) = port.timers
    assert 0.3005 <= port.seen_s < 0.3005 + v.dt_s * v.steps_per_control   # polled at each control step
    assert step * v.dt_s == pytest.approx(port.seen_s + 0.05)              # the new deadline, to the step
    # the runtime re-reads deadlines after timers and input, not after every poll:
    # a second wakes it 50 times (MAX_WAKE_S) and it polls at every control step
    assert port.asked <= 10
