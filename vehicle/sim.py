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

from vehicle.airframe import DEFAULT_AIRFRAME, Airframe
from vehicle.battery import battery_current_a, battery_voltage_v, remaining_fraction
from vehicle.control import Controller, ControlOutput, Gains
from vehicle.dynamics import PlantIndex, PlantInputs, PlantState, euler_from_quaternion, quaternion_from_euler
from vehicle.events import EVENT_LOG_LEN, ModeEvents  # noqa: F401  (EVENT_LOG_LEN: for readers)
from vehicle.interface import (Battery, Command, CommandResult, Counters, Event, FlightMode, InjectFailure, Severity,
                                Snapshot)
from vehicle.modes import FlightModes
from vehicle.params import ParameterStore, ParamValues
from vehicle.plan import PlanStore
from vehicle.plant import FullPlant, esc_inputs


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


class SteppedTime:
    """Simulated time as a count of fixed physics steps (``_steps``, ``dt_s``), with a
    control step every ``_ratio`` of them: what the runtime reads of a Vehicle or a Fleet."""

    _steps: int
    dt_s: float
    _ratio: int

    @property
    def time_s(self) -> float:
        return self._steps * self.dt_s

    @property
    def steps(self) -> int:
        return self._steps

    @property
    def steps_per_control(self) -> int:
        return self._ratio


class Vehicle(SteppedTime):
    """One quadrotor. Single-threaded: call everything from the loop that steps it.

    Each control step: modes -> controller -> ESC (given the battery's voltage and
    each motor's health, explicit inputs) -> battery; each physics step: the plant
    under those voltages and the wind. :class:`vehicle.fleet.Fleet` runs the same
    functions over arrays for many vehicles.
    """

    def __init__(self, airframe: Airframe = DEFAULT_AIRFRAME, params: ParameterStore | None = None, *,
                 physics_rate_hz: float = 1000.0, control_rate_hz: float = 250.0, seed: int = 0,
                 wind: Wind | None = None, body_drag: bool = True, initial_yaw_rad: float = 0.0) -> None:
        self.dt_s, self.control_dt_s, self._ratio = step_sizes(physics_rate_hz, control_rate_hz)
        self.airframe = airframe
        self.params = params or ParameterStore()
        self.plans = PlanStore()      # mission, geofence, rally: this vehicle's own
        self._steps = 0
        self._control_steps = 0
        self.seed = seed
        self.wind = wind or Wind(seed=seed)
        self._wind_now = (0.0, 0.0, 0.0)
        self.plant = FullPlant(airframe, initial_state(initial_yaw_rad), dt_s=self.dt_s, body_drag=body_drag)
        self.controller = Controller(airframe)
        self.modes = FlightModes(self.params, plans=self.plans)
        self._gains_for: ParamValues | None = None
        self._gains: Gains | None = None
        self._output: ControlOutput | None = None
        self._voltages = (0.0, 0.0, 0.0, 0.0)
        self._inputs: PlantInputs | None = None     # the plant's inputs until the next control step
        # feedback into the ESC, as explicit inputs of each control step
        self.motor_health = [1.0, 1.0, 1.0, 1.0]    # 0 = failed motor (no voltage reaches it)
        self.supply_voltage_v = airframe.voltage_max_v
        self._consumed_mah = 0.0
        self._current_a = 0.0
        self._snapshot: Snapshot | None = None
        self._snapshot_step = -1
        self._events = ModeEvents(self.modes)

    # ---- the small interface ----

    def submit(self, command: Command) -> CommandResult:
        """Decide a command now; its effect starts at the next control step."""
        result = self.modes.submit(command, self.time_s, self.plant.estimate())
        if isinstance(command, InjectFailure) and result.accepted:
            self.motor_health = list(self.modes.failures.motor_health)    # the plant's explicit input
        return result

    def events_since(self, cursor: int) -> tuple[list[Event], int]:
        """Events numbered ``cursor`` and later, and the cursor to pass next time.
        Start from 0. A reader more than EVENT_LOG_LEN events behind gets the
        newest EVENT_LOG_LEN only."""
        return self._events.since(cursor)

    def drain_events(self) -> list[Event]:
        """Events since the last drain_events (one reader's cursor, kept here)."""
        return self._events.drain()

    def fail_motor(self, index: int) -> None:
        """Failure injection: motor 1..4 stops receiving voltage."""
        check_motor_index(index)
        self.motor_health[index - 1] = 0.0
        self.modes.failures.motor_health[index - 1] = 0.0
        self.modes.notify(self.time_s, Severity.CRITICAL, f"Motor {index} failed")

    def step(self) -> None:
        """Advance one physics step (running the controller first when it is due)."""
        if self._steps % self._ratio == 0:
            self._control()
        wind = self.wind.update(self.dt_s)
        if wind is not self._wind_now or self._inputs is None:   # inputs change at the control rate
            v = self._voltages
            self._inputs = PlantInputs(v[0], v[1], v[2], v[3], *wind)
            self._wind_now = wind
        self.plant.step(self._inputs)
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
        ref = self.modes.update(self.time_s, est, self.control_dt_s, self._battery_remaining(pv))
        self._control_steps += 1
        af = self.airframe
        if not self.modes.armed:
            self._output = None
            cmds = (0.0, 0.0, 0.0, 0.0)
        elif ref is None:
            idle = af.speed_idle_radps
            self._output = None
            cmds = (idle, idle, idle, idle)
        else:
            assert self._gains is not None
            self._output = self.controller.step(est, ref, self._gains)
            cmds = self._output.rotor_speed_cmd_radps
        self._voltages = esc_inputs(af, cmds, supply_voltage_v=self.supply_voltage_v,
                                    motor_health=self.motor_health)[:4]
        self._inputs = None
        # the battery under this load; the ESC cannot give the motors more than it has
        v_batt = battery_voltage_v(self._consumed_mah, self._current_a, af.battery_pack)
        self._current_a = battery_current_a(self._voltages, self.plant.state[PlantIndex.MOTOR_SPEEDS],
                                            af.k_m_v_s_per_rad, af.resistance_ohm, v_batt,
                                            af.avionics_current_a)
        self._consumed_mah += self._current_a * self.control_dt_s / 3.6
        self.supply_voltage_v = min(af.voltage_max_v, self._battery_voltage())

    def _battery_remaining(self, pv: ParamValues) -> float:
        """What the battery reports: the model's charge, or an injected wrong reading."""
        return min(remaining_fraction(self._consumed_mah, self.airframe.capacity_mah),
                   self.modes.failures.battery_reading_max(pv))

    def _battery_voltage(self) -> float:
        af = self.airframe
        return battery_voltage_v(self._consumed_mah, self._current_a, af.battery_pack)

    def snapshot(self) -> Snapshot:
        if self._snapshot is not None and self._snapshot_step == self._steps:
            return self._snapshot
        out = self._output
        af = self.airframe
        battery = Battery(self._battery_voltage(), self._current_a, self._consumed_mah,
                          self._battery_remaining(self.params.values()))
        snap = build_snapshot(
            self.time_s, self.plant.state, self.plant.acceleration_ned(), self._voltages, af,
            thrust_n=0.0 if out is None else out.u1_n,
            torque_lu=(0.0, 0.0, 0.0) if out is None else (out.u2_n, out.u3_n, out.u4_nm),
            modes=self.modes, battery=battery, steps=self._steps, control_steps=self._control_steps,
        )
        self._snapshot, self._snapshot_step = snap, self._steps
        return snap


def step_sizes(physics_rate_hz: float, control_rate_hz: float) -> tuple[float, float, int]:
    """(physics dt, control dt, physics steps per control step); the rates must nest."""
    ratio = physics_rate_hz / control_rate_hz
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise ValueError(f"physics rate {physics_rate_hz} Hz must be a whole multiple of the control rate {control_rate_hz} Hz")
    return 1.0 / physics_rate_hz, 1.0 / control_rate_hz, round(ratio)


def initial_state(yaw_rad: float = 0.0) -> PlantState:
    """At rest on the ground at home, level, facing yaw_rad, rotors stopped."""
    q = quaternion_from_euler(0.0, 0.0, yaw_rad)
    return PlantState(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, *q, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def check_motor_index(index: int) -> None:
    if index not in (1, 2, 3, 4):
        raise ValueError(f"motor index must be 1..4, got {index}")


def build_snapshot(time_s: float, state, acceleration_ned_mps2, voltages_v, af: Airframe, *,
                   thrust_n: float, torque_lu: tuple[float, float, float], modes: FlightModes,
                   battery: Battery, steps: int, control_steps: int) -> Snapshot:
    """The telemetry snapshot of one vehicle from its plant state (a sequence of
    floats in PlantState's order) and what its control step commanded."""
    I = PlantIndex
    roll, pitch, yaw = euler_from_quaternion(*state[I.QUATERNION])
    g = 1.0 / af.gear_ratio
    rotors = tuple(w * g for w in state[I.MOTOR_SPEEDS])
    w_max = af.rotor_speed_max_radps
    l_ = af.arm_length_m
    return Snapshot(
        time_s=time_s,
        position_ned_m=tuple(state[I.POSITION]),
        velocity_ned_mps=tuple(state[I.VELOCITY]),
        acceleration_ned_mps2=tuple(acceleration_ned_mps2),
        q_wxyz=tuple(state[I.QUATERNION]),
        roll_rad=roll, pitch_rad=pitch, yaw_rad=yaw,
        omega_frd_radps=tuple(state[I.BODY_RATES]),
        rotor_speed_radps=rotors,  # type: ignore[arg-type]
        motor_voltage_v=tuple(voltages_v),
        motor_output=tuple(min(1.0, w / w_max) for w in rotors),  # type: ignore[arg-type]
        thrust_n=thrust_n,
        torque_nm=(l_ * torque_lu[0], l_ * torque_lu[1], torque_lu[2]),
        armed=modes.armed,
        mode=modes.mode,
        landed_state=modes.landed_state,
        battery=battery,
        setpoint=modes.active_setpoint if modes.mode is FlightMode.OFFBOARD else None,
        counters=Counters(modes.commands_rejected, modes.setpoints_rejected, steps, control_steps),
        health=modes.health(),
        mission=modes.mission.progress,
        home_ned_m=modes.home_ned_m,
        orbit=modes.orbit_status,
        checks=modes.checks,
    )
