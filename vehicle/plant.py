"""Plants the controller can fly: the full plant with motors, the full plant with
ideal actuators, and the paper's reduced model. Each owns its state and steps
it with fixed-step RK4; the equations themselves are in vehicle.dynamics."""

from __future__ import annotations

import enum

import numpy as np

from vehicle.airframe import Airframe
from vehicle.control import Estimate, esc_voltage
from vehicle.dynamics import (
    PlantIndex,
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
    rotor_wrench,
)
from vehicle.motor import steady_speed_radps
from vehicle.plant_kernel import param_matrix, solo_kernel


class PlantModel(enum.Enum):
    FULL = "full"                   # Newton-Euler rigid body + DC motors (Eq. 16)
    IDEAL_ACTUATORS = "ideal"       # same rigid body, rotors reach the commanded speed at once
    REDUCED = "reduced"             # the paper's Eqs. 17-22, u1..u4 applied directly


class FullPlant:
    """Rigid body + rotors + motors. ``step(inputs)`` takes the armature voltages
    (what the ESC applied, from the battery it had) and the wind: every input is
    explicit, nothing reaches the plant by writing its attributes."""

    def __init__(self, af: Airframe, state: PlantState, *, dt_s: float, ideal_actuators: bool = False,
                 body_drag: bool = True, ground: bool = True, compiled: bool | None = None) -> None:
        """``compiled``: integrate with the numba kernel; None uses it when numba is
        installed. The numbers are the same either way."""
        self.af = af
        self.params = PlantParams.from_airframe(af, body_drag=body_drag)
        self.state: list[float] = list(state)
        self.dt_s = dt_s
        self.ideal_actuators = ideal_actuators
        self.ground = ground
        self.inputs = PlantInputs(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)   # the last applied, for outputs
        self._motor = af.motor_coefficients
        # numba, where installed, runs the same RK4 of the same equations (vehicle.plant_kernel)
        self._kernel = solo_kernel() if compiled is None or compiled else None
        if compiled and self._kernel is None:
            raise ValueError("compiled=True needs numba: pip install -e '.[fast]'")
        if self._kernel is not None:
            self._param_row = param_matrix(self.params)
            self._s_in = np.empty(PlantIndex.SIZE)
            self._s_out = np.empty(PlantIndex.SIZE)
            self._u_for: PlantInputs | None = None
            self._u = np.empty(len(PlantInputs._fields))
            self._s_in[:] = self.state          # compile (or load from the cache) now, not mid-run
            self._kernel(self._s_in, np.zeros(len(PlantInputs._fields)), self._param_row, self.params.body_drag,
                         dt_s, self._s_out)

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

    def step(self, inputs: PlantInputs) -> None:
        """One RK4 step with the inputs held. With ideal actuators the rotors sit at
        the speed their voltage holds (Eq. 16's steady state) instead of lagging."""
        s = self.state
        if self.ideal_actuators:
            s = list(s)
            s[PlantIndex.MOTOR_SPEEDS] = (steady_speed_radps(v, *self._motor) for v in inputs[:4])
        if self._kernel is not None:
            if inputs is not self._u_for:
                self._u[:] = inputs
                self._u_for = inputs
            self._s_in[:] = s
            self._kernel(self._s_in, self._u, self._param_row, self.params.body_drag, self.dt_s, self._s_out)
            s = self._s_out.tolist()
        else:
            s = rk4_step(plant_derivative, s, inputs, self.params, self.dt_s)
        s = normalize_quaternion(s)
        if self.ground:
            s = ground_contact(s)
        self.state = s
        self.inputs = inputs

    def acceleration_ned(self) -> tuple[float, float, float]:
        """The acceleration under the last applied inputs (zero while the ground holds it)."""
        s, I = self.state, PlantIndex
        d = plant_derivative(s, self.inputs, self.params)
        if self.ground and in_ground_contact(s[I.Z], s[I.VZ]) and d[I.VZ] >= 0.0:
            return (0.0, 0.0, 0.0)
        return d[I.VELOCITY]

    def estimate(self) -> Estimate:
        return estimate_from_state(self.state)

    @property
    def voltages(self) -> tuple[float, float, float, float]:
        return tuple(self.inputs[:4])  # type: ignore[return-value]

    @property
    def rotor_speeds_radps(self) -> tuple[float, float, float, float]:
        g = 1.0 / self.af.gear_ratio
        return tuple(w * g for w in self.state[PlantIndex.MOTOR_SPEEDS])  # type: ignore[return-value]

    def thrust_and_torques(self) -> tuple[float, float, float, float]:
        """Actual (u1, l u2, l u3, u4) from the rotor speeds."""
        P = self.params
        return rotor_wrench(*(w * w for w in self.rotor_speeds_radps), P.k_thrust, P.arm_k_thrust, P.k_drag)


def esc_inputs(af: Airframe, speed_cmds_radps, *, supply_voltage_v: float | None = None,
               motor_health=(1.0, 1.0, 1.0, 1.0), wind_ned_mps=(0.0, 0.0, 0.0)) -> PlantInputs:
    """The plant's inputs when the ESC drives the commanded propeller speeds from a
    supply (default: the full battery) into motors of the given health."""
    supply = af.voltage_max_v if supply_voltage_v is None else supply_voltage_v
    motor, gear = af.motor_coefficients, af.gear_ratio
    v = [esc_voltage(w, motor, gear, supply, h) for w, h in zip(speed_cmds_radps, motor_health)]
    return PlantInputs(v[0], v[1], v[2], v[3], *wind_ned_mps)


def estimate_from_state(s) -> Estimate:
    """What the controller sees of a full-plant state (perfect knowledge)."""
    I = PlantIndex
    x, y, z = s[I.POSITION]
    vx, vy, vz = s[I.VELOCITY]
    roll, pitch, yaw = euler_from_quaternion(*s[I.QUATERNION])
    p, q, r = s[I.BODY_RATES]
    return Estimate(x, y, z, vx, vy, vz, roll, pitch, yaw, p, q, r)


_REDUCED_Z = ReducedState._fields.index("z_d_m")
_REDUCED_VZ = ReducedState._fields.index("vz_d_mps")


class ReducedPlant:
    """The paper's Eqs. 17-22 with ideal actuators: u1..u4 act directly."""

    def __init__(self, af: Airframe, state: ReducedState, *, dt_s: float, ground: bool = False) -> None:
        self.af = af
        self.params = PlantParams.from_airframe(af, body_drag=False)
        self.state: list[float] = list(state)
        self.dt_s = dt_s
        self.ground = ground

    @classmethod
    def from_euler(cls, af: Airframe, *, position_ned=(0.0, 0.0, 0.0), velocity_ned=(0.0, 0.0, 0.0),
                   euler=(0.0, 0.0, 0.0), euler_rates=(0.0, 0.0, 0.0), **kw) -> ReducedPlant:
        st = ReducedState(*position_ned, *velocity_ned, euler[0], euler_rates[0], euler[1], euler_rates[1],
                          euler[2], euler_rates[2])
        return cls(af, st, **kw)

    def step(self, inputs: ReducedInputs) -> None:
        """One RK4 step with u1..u4 held."""
        s = rk4_step(reduced_derivative, self.state, inputs, self.params, self.dt_s)
        z, vz = _REDUCED_Z, _REDUCED_VZ
        if self.ground and s[z] > 0.0:
            s[z] = 0.0
            s[vz] = min(s[vz], 0.0)
        self.state = s

    def estimate(self) -> Estimate:
        s = ReducedState(*self.state)
        return Estimate(s.x_n_m, s.y_e_m, s.z_d_m, s.vx_n_mps, s.vy_e_mps, s.vz_d_mps,
                        s.phi_rad, s.theta_rad, s.psi_rad, s.phi_dot_radps, s.theta_dot_radps, s.psi_dot_radps)

