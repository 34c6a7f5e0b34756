"""Plants the controller can fly: the full plant with motors, the full plant with
ideal actuators, and the paper's reduced model. Each owns its state and steps
it with fixed-step RK4; the equations themselves are in vehicle.dynamics."""

from __future__ import annotations

import enum
import math

from vehicle.airframe import Airframe
from vehicle.control import Estimate, esc_voltage
from vehicle.dynamics import (
    PlantInputs,
    PlantParams,
    PlantState,
    ReducedInputs,
    ReducedState,
    body_rates_from_euler_rates,
    euler_from_quaternion,
    ground_contact,
    in_ground_contact,
    normalize_quaternion,
    plant_derivative,
    quaternion_from_euler,
    reduced_derivative,
    rk4_step,
)


class PlantModel(enum.Enum):
    FULL = "full"                   # Newton-Euler rigid body + DC motors (Eq. 16)
    IDEAL_ACTUATORS = "ideal"       # same rigid body, rotors reach the commanded speed at once
    REDUCED = "reduced"             # the paper's Eqs. 17-22, u1..u4 applied directly


class FullPlant:
    """Rigid body + rotors + motors. ``step`` takes commanded propeller speeds."""

    def __init__(self, af: Airframe, state: PlantState, *, dt_s: float, ideal_actuators: bool = False,
                 body_drag: bool = True, ground: bool = True) -> None:
        self.af = af
        self.params = PlantParams.from_airframe(af, body_drag=body_drag)
        self.state: list[float] = list(state)
        self.dt_s = dt_s
        self.ideal_actuators = ideal_actuators
        self.ground = ground
        self.voltages: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
        self._motor = af.motor_coefficients
        self.motor_health = [1.0, 1.0, 1.0, 1.0]    # 0 = failed motor (no voltage reaches it)
        self.supply_voltage_v = af.voltage_max_v     # what the ESC can apply (the battery's voltage)
        self._inputs_key: tuple | None = None
        self._inputs = PlantInputs(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    @classmethod
    def from_euler(cls, af: Airframe, *, position_ned=(0.0, 0.0, 0.0), velocity_ned=(0.0, 0.0, 0.0),
                   euler=(0.0, 0.0, 0.0), euler_rates=(0.0, 0.0, 0.0), rotor_speed_radps: float | None = None,
                   **kw) -> FullPlant:
        roll, pitch, yaw = euler
        q = quaternion_from_euler(roll, pitch, yaw)
        w = body_rates_from_euler_rates(roll, pitch, *euler_rates)
        omega = (af.hover_speed_radps if rotor_speed_radps is None else rotor_speed_radps) * af.gear_ratio
        st = PlantState(*position_ned, *velocity_ned, *q, *w, omega, omega, omega, omega)
        return cls(af, st, **kw)

    def set_rotor_speed_commands(self, speeds_radps: tuple[float, float, float, float], armed: bool = True) -> None:
        """The ESC stage: commanded propeller speed -> saturated armature voltage."""
        af = self.af
        if not armed:
            self.voltages = (0.0, 0.0, 0.0, 0.0)
            return
        if self.ideal_actuators:
            # the rotor is at its commanded speed; hold it there over the step
            for i, w in enumerate(speeds_radps):
                self.state[13 + i] = w * af.gear_ratio * (1.0 if self.motor_health[i] > 0.0 else 0.0)
            a, b, c = self._motor
            self.voltages = tuple((a * x + b * x * x) / c for x in self.state[13:17])  # type: ignore[assignment]
            return
        h = self.motor_health
        self.voltages = tuple(  # type: ignore[assignment]
            esc_voltage(w, self._motor, af.gear_ratio, self.supply_voltage_v) * h[i] for i, w in enumerate(speeds_radps)
        )

    def step(self, wind_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        key = (self.voltages, wind_ned)
        if key != self._inputs_key:           # inputs change at the control rate, not every step
            v = self.voltages
            self._inputs = PlantInputs(v[0], v[1], v[2], v[3], wind_ned[0], wind_ned[1], wind_ned[2])
            self._inputs_key = key
        s = rk4_step(plant_derivative, self.state, self._inputs, self.params, self.dt_s)
        s = normalize_quaternion(s)
        if self.ground:
            s = ground_contact(s)
        self.state = s

    def acceleration_ned(self, wind_ned=(0.0, 0.0, 0.0)) -> tuple[float, float, float]:
        v = self.voltages
        d = plant_derivative(self.state, PlantInputs(v[0], v[1], v[2], v[3], *wind_ned), self.params)
        if self.ground and in_ground_contact(self.state[2], self.state[5]) and d[5] >= 0.0:
            return (0.0, 0.0, 0.0)
        return d[3], d[4], d[5]

    def estimate(self) -> Estimate:
        s = self.state
        roll, pitch, yaw = euler_from_quaternion(s[6], s[7], s[8], s[9])
        return Estimate(s[0], s[1], s[2], s[3], s[4], s[5], roll, pitch, yaw, s[10], s[11], s[12])

    @property
    def rotor_speeds_radps(self) -> tuple[float, float, float, float]:
        g = 1.0 / self.af.gear_ratio
        return tuple(w * g for w in self.state[13:17])  # type: ignore[return-value]

    def thrust_and_torques(self) -> tuple[float, float, float, float]:
        """Actual (u1, l u2, l u3, u4) from the rotor speeds."""
        af = self.af
        s1, s2, s3, s4 = (w * w for w in self.rotor_speeds_radps)
        kt, kd, l_ = af.k_thrust_n_per_radps2, af.k_drag_nm_per_radps2, af.arm_length_m
        return kt * (s1 + s2 + s3 + s4), l_ * kt * (s4 - s2), l_ * kt * (s1 - s3), kd * (s2 + s4 - s1 - s3)


class ReducedPlant:
    """The paper's Eqs. 17-22 with ideal actuators: u1..u4 act directly."""

    def __init__(self, af: Airframe, state: ReducedState, *, dt_s: float, ground: bool = False) -> None:
        self.af = af
        self.params = PlantParams.from_airframe(af, body_drag=False)
        self.state: list[float] = list(state)
        self.dt_s = dt_s
        self.ground = ground
        self.inputs = ReducedInputs(af.weight_n, 0.0, 0.0, 0.0)

    @classmethod
    def from_euler(cls, af: Airframe, *, position_ned=(0.0, 0.0, 0.0), velocity_ned=(0.0, 0.0, 0.0),
                   euler=(0.0, 0.0, 0.0), euler_rates=(0.0, 0.0, 0.0), **kw) -> ReducedPlant:
        st = ReducedState(*position_ned, *velocity_ned, euler[0], euler_rates[0], euler[1], euler_rates[1],
                          euler[2], euler_rates[2])
        return cls(af, st, **kw)

    def set_inputs(self, u1: float, u2: float, u3: float, u4: float) -> None:
        self.inputs = ReducedInputs(u1, u2, u3, u4)

    def step(self, wind_ned=(0.0, 0.0, 0.0)) -> None:
        s = rk4_step(reduced_derivative, self.state, self.inputs, self.params, self.dt_s)
        if self.ground and s[2] > 0.0:
            s[2] = 0.0
            s[5] = min(s[5], 0.0)
        self.state = s

    def estimate(self) -> Estimate:
        s = self.state
        return Estimate(s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[8], s[10], s[7], s[9], s[11])

