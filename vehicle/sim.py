"""The simulated vehicle: plant, controller and flight modes on one fixed-step clock.

Simulated time is an integer count of physics steps, so it never drifts and a
run is reproducible to the bit: given the same seed and the same commands at
the same simulated instants, the same states come out, however fast the
runtime paces it. Data flows one way each step: command -> mode -> controller
-> mixer -> ESC/motors -> dynamics -> snapshot.
"""

from __future__ import annotations

import math
import random
from collections import deque

from vehicle.airframe import DEFAULT_AIRFRAME, Airframe
from vehicle.control import Controller, ControlOutput, Gains
from vehicle.dynamics import PlantState, euler_from_quaternion, quaternion_from_euler
from vehicle.interface import Battery, Command, CommandResult, Counters, Event, FlightMode, Severity, Snapshot
from vehicle.modes import FlightModes
from vehicle.params import ParameterStore, ParamValues
from vehicle.plant import FullPlant


EVENT_LOG_LEN = 256   # events kept for readers that lag (a STATUSTEXT burst is a few)


class Wind:
    """Mean wind plus first-order Gauss-Markov gusts (seeded: reproducible)."""

    def __init__(self, mean_ned_mps=(0.0, 0.0, 0.0), gust_std_mps: float = 0.0, gust_tau_s: float = 2.0,
                 seed: int = 0) -> None:
        self.mean = tuple(float(x) for x in mean_ned_mps)
        self.gust_std = float(gust_std_mps)
        self.tau = float(gust_tau_s)
        self._rng = random.Random(seed)
        self._gust = [0.0, 0.0, 0.0]

    def update(self, dt: float) -> tuple[float, float, float]:
        if self.gust_std > 0.0:
            a = math.exp(-dt / self.tau)
            b = self.gust_std * math.sqrt(1.0 - a * a)
            g = self._gust
            for i in range(3):
                g[i] = a * g[i] + b * self._rng.gauss(0.0, 1.0)
            return self.mean[0] + g[0], self.mean[1] + g[1], self.mean[2] + g[2]
        return self.mean  # type: ignore[return-value]


class Vehicle:
    """One quadrotor. Single-threaded: call everything from the loop that steps it."""

    def __init__(self, airframe: Airframe = DEFAULT_AIRFRAME, params: ParameterStore | None = None, *,
                 physics_rate_hz: float = 1000.0, control_rate_hz: float = 250.0, seed: int = 0,
                 wind: Wind | None = None, body_drag: bool = True, initial_yaw_rad: float = 0.0) -> None:
        ratio = physics_rate_hz / control_rate_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(f"physics rate {physics_rate_hz} Hz must be a whole multiple of the control rate {control_rate_hz} Hz")
        self.airframe = airframe
        self.params = params or ParameterStore()
        self.dt_s = 1.0 / physics_rate_hz
        self.control_dt_s = 1.0 / control_rate_hz
        self._ratio = round(ratio)
        self._steps = 0
        self._control_steps = 0
        self.seed = seed
        self.wind = wind or Wind(seed=seed)
        self._wind_now = (0.0, 0.0, 0.0)
        q = quaternion_from_euler(0.0, 0.0, initial_yaw_rad)
        state = PlantState(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, *q, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self.plant = FullPlant(airframe, state, dt_s=self.dt_s, body_drag=body_drag)
        self.controller = Controller(airframe)
        self.modes = FlightModes(self.params)
        self._gains_for: ParamValues | None = None
        self._gains: Gains | None = None
        self._output: ControlOutput | None = None
        self._consumed_mah = 0.0
        self._current_a = 0.0
        self._snapshot: Snapshot | None = None
        self._snapshot_step = -1
        # Events for several readers (the MAVLink bridge, the zenoh mirror): the
        # last EVENT_LOG_LEN, numbered from 0; each reader keeps its own cursor.
        self._event_log: deque[Event] = deque(maxlen=EVENT_LOG_LEN)
        self._events_logged = 0
        self._drained_upto = 0

    # ---- time ----

    @property
    def time_s(self) -> float:
        return self._steps * self.dt_s

    @property
    def steps(self) -> int:
        return self._steps

    @property
    def steps_per_control(self) -> int:
        return self._ratio

    # ---- the small interface ----

    def submit(self, command: Command) -> CommandResult:
        """Decide a command now; its effect starts at the next control step."""
        return self.modes.submit(command, self.time_s, self.plant.estimate())

    def events_since(self, cursor: int) -> tuple[list[Event], int]:
        """Events numbered ``cursor`` and later, and the cursor to pass next time.
        Start from 0. A reader more than EVENT_LOG_LEN events behind gets the
        newest EVENT_LOG_LEN only."""
        if self.modes.events:
            self._event_log.extend(self.modes.events)
            self._events_logged += len(self.modes.events)
            self.modes.events = []
        first = self._events_logged - len(self._event_log)
        if cursor >= self._events_logged:
            return [], self._events_logged
        return list(self._event_log)[max(0, cursor - first):], self._events_logged

    def drain_events(self) -> list[Event]:
        """Events since the last drain_events (one reader's cursor, kept here)."""
        events, self._drained_upto = self.events_since(self._drained_upto)
        return events

    def fail_motor(self, index: int) -> None:
        """Failure injection: motor 1..4 stops receiving voltage."""
        if index not in (1, 2, 3, 4):
            raise ValueError(f"motor index must be 1..4, got {index}")
        self.plant.motor_health[index - 1] = 0.0
        self.modes.notify(self.time_s, Severity.CRITICAL, f"Motor {index} failed")

    def step(self) -> None:
        """Advance one physics step (running the controller first when it is due)."""
        if self._steps % self._ratio == 0:
            self._control()
        self._wind_now = self.wind.update(self.dt_s)
        self.plant.step(self._wind_now)
        self._steps += 1

    def run_for(self, duration_s: float) -> None:
        for _ in range(round(duration_s / self.dt_s)):
            self.step()

    def _control(self) -> None:
        pv = self.params.values()
        if pv is not self._gains_for:
            self._gains = Gains.from_params(pv)
            self._gains_for = pv
        est = self.plant.estimate()
        ref = self.modes.update(self.time_s, est, self.control_dt_s)
        self._control_steps += 1
        af = self.airframe
        if not self.modes.armed:
            self._output = None
            self.plant.set_rotor_speed_commands((0.0, 0.0, 0.0, 0.0), armed=False)
        elif ref is None:
            idle = af.speed_idle_radps
            self._output = None
            self.plant.set_rotor_speed_commands((idle, idle, idle, idle))
        else:
            assert self._gains is not None
            self._output = self.controller.step(est, ref, self._gains)
            self.plant.set_rotor_speed_commands(self._output.rotor_speed_cmd_radps)
        self._update_battery()
        # the ESC cannot give the motors more than the battery has (sag under load, discharge)
        self.plant.supply_voltage_v = min(self.airframe.voltage_max_v, self._battery_voltage())

    def _update_battery(self) -> None:
        """Battery current from the motors' electrical power (Eq. 13 with L = 0)."""
        af = self.airframe
        km, r = af.k_m_v_s_per_rad, af.resistance_ohm
        v_batt = self._battery_voltage()
        power = 0.0
        for v, w in zip(self.plant.voltages, self.plant.state[13:17]):
            i = (v - km * w) / r
            if i > 0.0:
                power += v * i
        self._current_a = power / v_batt + 0.3        # + avionics
        self._consumed_mah += self._current_a * self.control_dt_s / 3.6

    def _battery_voltage(self) -> float:
        remaining = self._remaining()
        cells = self.airframe.cells
        return cells * (3.5 + 0.7 * remaining) - 0.01 * self._current_a

    def _remaining(self) -> float:
        return max(0.0, 1.0 - self._consumed_mah / self.airframe.capacity_mah)

    def snapshot(self) -> Snapshot:
        if self._snapshot is not None and self._snapshot_step == self._steps:
            return self._snapshot
        s = self.plant.state
        af = self.airframe
        roll, pitch, yaw = euler_from_quaternion(s[6], s[7], s[8], s[9])
        rotors = self.plant.rotor_speeds_radps
        w_max = af.rotor_speed_max_radps
        out = self._output
        if out is None:
            thrust, torque = 0.0, (0.0, 0.0, 0.0)
        else:
            thrust = out.u1_n
            torque = (af.arm_length_m * out.u2_n, af.arm_length_m * out.u3_n, out.u4_nm)
        m = self.modes
        snap = Snapshot(
            time_s=self.time_s,
            position_ned_m=(s[0], s[1], s[2]),
            velocity_ned_mps=(s[3], s[4], s[5]),
            acceleration_ned_mps2=self.plant.acceleration_ned(self._wind_now),
            q_wxyz=(s[6], s[7], s[8], s[9]),
            roll_rad=roll, pitch_rad=pitch, yaw_rad=yaw,
            omega_frd_radps=(s[10], s[11], s[12]),
            rotor_speed_radps=rotors,
            motor_voltage_v=self.plant.voltages,
            motor_output=tuple(min(1.0, w / w_max) for w in rotors),  # type: ignore[arg-type]
            thrust_n=thrust,
            torque_nm=torque,
            armed=m.armed,
            mode=m.mode,
            landed_state=m.landed_state,
            battery=Battery(self._battery_voltage(), self._current_a, self._consumed_mah, self._remaining()),
            setpoint=m.active_setpoint if m.mode is FlightMode.OFFBOARD else None,
            counters=Counters(m.commands_rejected, m.setpoints_rejected, self._steps, self._control_steps),
        )
        self._snapshot, self._snapshot_step = snap, self._steps
        return snap
