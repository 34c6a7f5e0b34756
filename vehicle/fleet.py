"""Many vehicles on one clock, over arrays: the swarm's core.

A :class:`Fleet` holds N whole vehicles. The plant state is one numpy array per
state variable (structure of arrays, in :class:`~vehicle.dynamics.PlantState`'s
order), and each step runs the very functions a solo
:class:`~vehicle.sim.Vehicle` runs -- ``plant_derivative`` / ``rk4_step``,
``control_step`` (Eqs. 23-34, mixer), ``esc_voltage``, the battery -- with the
array math namespace. There is no second copy of any law: a vehicle of a fleet
follows the trajectory its solo twin follows under the same commands at the
same instants (the physics to the bit; the control laws to the last ulp of
libm's sin/cos).

Flight modes stay per-vehicle Python logic (one :class:`FlightModes` each),
but they decide only when something changed (a command, a setpoint, a
parameter) or when their watch fires (a timer, an altitude reached, home
reached, the ground touched or left). Between decisions the reference is
shaped for all vehicles at once over arrays (:mod:`vehicle.guidance`), and
the watches are evaluated the same way, so a swarm calls into per-vehicle
Python only for the few vehicles that woke. Each vehicle has its own
parameters, events and airframe (airframes may differ: their constants
become arrays).

:meth:`Fleet.vehicle` gives vehicle k's handle with the small interface the
bridges use (``submit``, ``snapshot``, ``events_since``, ``params``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from vehicle.airframe import DEFAULT_AIRFRAME, Airframe
from vehicle.battery import BatteryPack, battery_current_a, battery_voltage_v, remaining_fraction
from vehicle.control import ControlConstants, Estimate, Gains, control_step, esc_voltage
from vehicle.dynamics import (
    PlantIndex,
    PlantInputs,
    PlantParams,
    euler_from_quaternion,
    ground_contact,
    normalize_quaternion,
    plant_derivative,
    rk4_step,
)
from vehicle.events import ModeEvents
from vehicle.plant_kernel import fleet_kernel, param_matrix
from vehicle.guidance import Guidance, Watch, shape_reference, wake
from vehicle.interface import Battery, Command, CommandResult, Event, InjectFailure, Severity, Snapshot
from vehicle.mathns import ARRAY, stack
from vehicle.modes import FlightModes
from vehicle.params import ParameterStore, ParamValues
from vehicle.plan import PlanStore
from vehicle.sim import SteppedTime, Wind, build_snapshot, check_motor_index, initial_state, step_sizes

_GUIDANCE_FIELDS = tuple(f.name for f in dataclasses.fields(Guidance))
_WATCH_FIELDS = tuple(f.name for f in dataclasses.fields(Watch))
_GAIN_FIELDS = tuple(f.name for f in dataclasses.fields(Gains))


class Fleet(SteppedTime):
    """N vehicles stepped together. Single-threaded, like :class:`~vehicle.sim.Vehicle`."""

    def __init__(self, n: int, airframes: Airframe | Sequence[Airframe] = DEFAULT_AIRFRAME,
                 params: Sequence[ParameterStore] | None = None, *,
                 physics_rate_hz: float = 1000.0, control_rate_hz: float = 250.0,
                 seeds: Sequence[int] | None = None, winds: Sequence[Wind] | None = None,
                 body_drag: bool = True, initial_yaw_rad: Sequence[float] | None = None,
                 compiled: bool | None = None) -> None:
        """``compiled``: step the plant with the numba kernel (vehicle.plant_kernel);
        None uses it when numba is installed. The numbers are the same either way."""
        if n < 1:
            raise ValueError(f"a fleet needs at least one vehicle, got n={n}")
        afs = [airframes] * n if isinstance(airframes, Airframe) else list(airframes)
        stores = [ParameterStore() for _ in range(n)] if params is None else list(params)
        seeds = list(range(n)) if seeds is None else list(seeds)
        yaws = [0.0] * n if initial_yaw_rad is None else list(initial_yaw_rad)
        for name, seq in (("airframes", afs), ("params", stores), ("seeds", seeds), ("initial_yaw_rad", yaws)):
            if len(seq) != n:
                raise ValueError(f"{name} has {len(seq)} entries for n={n} vehicles")
        self.n = n
        self.dt_s, self.control_dt_s, self._ratio = step_sizes(physics_rate_hz, control_rate_hz)
        self._steps = 0
        self._control_steps = 0
        # -- plant: one array per state variable; constants as arrays where vehicles differ
        self.state: list[np.ndarray] = [np.array(col, dtype=float)
                                        for col in zip(*(initial_state(y) for y in yaws))]
        solo_params = [PlantParams.from_airframe(af, body_drag=body_drag) for af in afs]
        if any(p.body_drag for p in solo_params):   # one formula for all: zero drag where none
            solo_params = [p._replace(body_drag=True) for p in solo_params]
        self.plant_params = stack(solo_params)
        self._kernel = fleet_kernel() if compiled is None or compiled else None
        if compiled and self._kernel is None:
            raise ValueError("compiled=True needs numba: pip install -e '.[fast]'")
        if self._kernel is not None:
            self._param_matrix = param_matrix(self.plant_params, n)
            self._body_drag = bool(self.plant_params.body_drag)
            self._s_in = np.empty((PlantIndex.SIZE, n))
            self._s_out = np.empty((PlantIndex.SIZE, n))
            # compile (or load from the cache) now, not in the first step of a real-time run
            np.stack(self.state, out=self._s_in)
            self._kernel(self._s_in, np.zeros((4, n)), np.zeros((3, n)), self._param_matrix, self._body_drag,
                         self.dt_s, self._s_out)
        self.constants = stack([ControlConstants.from_airframe(af) for af in afs])
        motor = [af.motor_coefficients for af in afs]
        self._motor = tuple(np.array(c) if len(set(c)) > 1 else c[0] for c in zip(*motor))
        self._gear = _column([af.gear_ratio for af in afs])
        self._idle = _column([af.speed_idle_radps for af in afs])
        self._voltage_max = _column([af.voltage_max_v for af in afs])
        self._capacity = _column([af.capacity_mah for af in afs])
        self._km = _column([af.k_m_v_s_per_rad for af in afs])
        self._resistance = _column([af.resistance_ohm for af in afs])
        self._pack = BatteryPack(*(_column([getattr(af.battery_pack, f) for af in afs])
                                   for f in BatteryPack.__dataclass_fields__))
        # -- per control step, explicit inputs and outputs of the actuator stage
        zeros = lambda: np.zeros(n)  # noqa: E731
        self.voltages = [zeros() for _ in range(4)]
        self.motor_health = [np.ones(n) for _ in range(4)]
        self.supply_voltage_v = np.array([af.voltage_max_v for af in afs], dtype=float)
        self.consumed_mah = zeros()
        self.battery_reading_max = np.ones(n)        # below 1: an injected wrong battery reading
        self.current_a = zeros()
        self.flying = np.zeros(n, dtype=bool)      # the controller's output drives the rotors
        self.armed = np.zeros(n, dtype=bool)
        self.thrust_n = zeros()
        self.torque_lu = [zeros() for _ in range(3)]     # u2, u3 (at the arm), u4
        # -- each vehicle's guidance and watch (its modes' last decision), the reference
        #    shaper's state and the gains, one array per field
        self._guidance = _columns(Guidance(), n)
        self._watch = _columns(Watch(), n)
        self._z_ref = zeros()
        self._yaw_ref = zeros()
        self._dirty = np.ones(n, dtype=bool)         # a decision is due (a command, a parameter)
        self._gains = {f: np.zeros(n) for f in _GAIN_FIELDS}
        self._gains_for: list[ParamValues | None] = [None] * n
        self.decisions = 0                           # calls into per-vehicle mode logic, in all
        # -- wind: constant arrays unless some vehicle has gusts (then each draws its own, seeded)
        self.winds = [Wind(seed=s) for s in seeds] if winds is None else list(winds)
        self._gusty = any(w.gust_std > 0.0 for w in self.winds)
        self.wind_ned = [np.array([w.mean[i] for w in self.winds], dtype=float) for i in range(3)]
        self._vehicles = [FleetVehicle(self, k, afs[k], stores[k], solo_params[k]) for k in range(n)]
        self._matrix_step = -1
        self._matrix: np.ndarray | None = None

    def vehicle(self, k: int) -> FleetVehicle:
        return self._vehicles[k]

    @property
    def vehicles(self) -> list[FleetVehicle]:
        return list(self._vehicles)

    # ---- stepping ----

    def step(self) -> None:
        if self._steps % self._ratio == 0:
            self._control()
        if self._gusty:
            gusts = [w.update(self.dt_s) for w in self.winds]
            self.wind_ned = [np.array(c) for c in zip(*gusts)]
        v, w = self.voltages, self.wind_ned
        if self._kernel is not None:
            np.stack(self.state, out=self._s_in)
            self._kernel(self._s_in, np.array(v), np.array(w), self._param_matrix, self._body_drag, self.dt_s,
                         self._s_out)
            s = list(self._s_out)
        else:
            inputs = PlantInputs(v[0], v[1], v[2], v[3], w[0], w[1], w[2])
            s = rk4_step(plant_derivative, self.state, inputs, self.plant_params, self.dt_s)
        self.state = ground_contact(normalize_quaternion(s, ARRAY), ARRAY)
        self._steps += 1

    def run_for(self, duration_s: float) -> None:
        for _ in range(round(duration_s / self.dt_s)):
            self.step()

    def _estimate(self) -> Estimate:
        I, s = PlantIndex, self.state
        roll, pitch, yaw = euler_from_quaternion(*s[I.QUATERNION], ARRAY)
        return Estimate(*s[I.POSITION], *s[I.VELOCITY], roll, pitch, yaw, *s[I.BODY_RATES])

    def _control(self) -> None:
        now = self.time_s
        est = self._estimate()
        self._control_steps += 1
        guidance = Guidance(**self._guidance)
        remaining = np.minimum(remaining_fraction(self.consumed_mah, self._capacity, ARRAY), self.battery_reading_max)
        woke = self._dirty | wake(Watch(**self._watch), guidance, now, est.x, est.y, est.z, est.vx, est.vy, est.vz,
                                  self._z_ref, remaining, est.roll, est.pitch, ARRAY)
        if woke.any():
            self._decide(np.flatnonzero(woke), now, est, np.broadcast_to(remaining, (self.n,)))
        ref, self._z_ref, self._yaw_ref = shape_reference(guidance, self._z_ref, self._yaw_ref, est.z, est.yaw,
                                                          self.control_dt_s, ARRAY, est.x, est.y)
        armed = self.armed
        self.flying = flying = armed & guidance.flying
        out = control_step(est, ref, Gains(**self._gains), self.constants, True, ARRAY)
        where = np.where
        idle = where(armed, self._idle, 0.0)
        for i in range(4):
            cmd = where(flying, out.rotor_speed_cmd_radps[i], idle)
            self.voltages[i] = esc_voltage(cmd, self._motor, self._gear, self.supply_voltage_v,
                                           self.motor_health[i], ARRAY)
        self.thrust_n = where(flying, out.u1_n, 0.0)
        self.torque_lu = [where(flying, u, 0.0) for u in (out.u2_n, out.u3_n, out.u4_nm)]
        # the battery under this load; the ESC cannot give the motors more than it has
        v_batt = battery_voltage_v(self.consumed_mah, self.current_a, self._pack, ARRAY)
        self.current_a = battery_current_a(self.voltages, self.state[PlantIndex.MOTOR_SPEEDS], self._km,
                                           self._resistance, v_batt, self._pack.avionics_current_a, ARRAY)
        self.consumed_mah = self.consumed_mah + self.current_a * self.control_dt_s / 3.6
        self.supply_voltage_v = np.minimum(self._voltage_max, battery_voltage_v(
            self.consumed_mah, self.current_a, self._pack, ARRAY))

    def _decide(self, woke: np.ndarray, now: float, est: Estimate, remaining: np.ndarray) -> None:
        """The modes of the vehicles that woke decide; their decisions go into the arrays."""
        columns = np.array(dataclasses.astuple(est))[:, woke].T.tolist()
        g_cols, w_cols, gain_cols = self._guidance, self._watch, self._gains
        z_ref, yaw_ref = self._z_ref, self._yaw_ref
        for k, col in zip(woke.tolist(), columns):
            vehicle = self._vehicles[k]
            modes = vehicle.modes
            modes.decide(now, Estimate(*col), float(z_ref[k]), float(yaw_ref[k]), float(remaining[k]))
            z_ref[k], yaw_ref[k] = modes.z_ref, modes.yaw_ref
            self.armed[k] = modes.armed
            g, w = modes.guidance, modes.watch
            for f in _GUIDANCE_FIELDS:
                g_cols[f][k] = getattr(g, f)
            for f in _WATCH_FIELDS:
                w_cols[f][k] = getattr(w, f)
            pv = vehicle.params.values()
            if pv is not self._gains_for[k]:
                gains = Gains.from_params(pv)
                for f in _GAIN_FIELDS:
                    gain_cols[f][k] = getattr(gains, f)
                self._gains_for[k] = pv
        self._dirty[woke] = False
        self.decisions += len(columns)

    # ---- per-vehicle reads ----

    def state_matrix(self) -> np.ndarray:
        """The plant state as a (17, N) array (the first rows of the readout)."""
        return self.readout()[:PlantIndex.SIZE]

    def readout(self) -> np.ndarray:
        """What snapshots read, as one (rows, N) array built once per step for all
        vehicles (rows: :data:`READOUT`): telemetry of a thousand vehicles then costs
        one vectorized pass and a column each, not a thousand scalar derivatives."""
        if self._matrix_step != self._steps:
            s, v, w = self.state, self.voltages, self.wind_ned
            d = plant_derivative(s, PlantInputs(v[0], v[1], v[2], v[3], w[0], w[1], w[2]), self.plant_params)
            I = PlantIndex
            held = (s[I.Z] >= 0.0) & (s[I.VZ] >= 0.0) & (d[I.VZ] >= 0.0)     # in_ground_contact, elementwise
            accel = [np.where(held, 0.0, a) for a in d[I.VELOCITY]]
            battery_v = battery_voltage_v(self.consumed_mah, self.current_a, self._pack, ARRAY)
            remaining = np.minimum(remaining_fraction(self.consumed_mah, self._capacity, ARRAY),
                                   self.battery_reading_max)
            rows = [*s, *accel, *v, battery_v, self.current_a, self.consumed_mah, remaining, self.thrust_n,
                    *self.torque_lu]
            self._matrix = np.array(np.broadcast_arrays(*rows))
            self._matrix_step = self._steps
        assert self._matrix is not None
        return self._matrix

    def _mark_dirty(self, k: int) -> None:
        self._dirty[k] = True


class FleetVehicle:
    """Vehicle k of a fleet, with the interface of a solo Vehicle (what the MAVLink
    and zenoh bridges call). Its time is the fleet's."""

    def __init__(self, fleet: Fleet, index: int, airframe: Airframe, params: ParameterStore,
                 plant_params: PlantParams) -> None:
        self.fleet = fleet
        self.index = index
        self.airframe = airframe
        self.params = params
        self.plans = PlanStore()      # mission, geofence, rally: this vehicle's own
        self.modes = FlightModes(params, on_dirty=lambda: fleet._mark_dirty(index), plans=self.plans)
        self._plant_params = plant_params
        self._events = ModeEvents(self.modes)
        self._snapshot: Snapshot | None = None
        self._snapshot_step = -1

    @property
    def time_s(self) -> float:
        return self.fleet.time_s

    @property
    def steps(self) -> int:
        return self.fleet.steps

    @property
    def dt_s(self) -> float:
        return self.fleet.dt_s

    @property
    def steps_per_control(self) -> int:
        return self.fleet.steps_per_control

    def state(self) -> list[float]:
        """This vehicle's plant state, in PlantState's order."""
        return self.fleet.state_matrix()[:, self.index].tolist()

    def estimate(self) -> Estimate:
        s, I = self.state(), PlantIndex
        roll, pitch, yaw = euler_from_quaternion(*s[I.QUATERNION])
        return Estimate(*s[I.POSITION], *s[I.VELOCITY], roll, pitch, yaw, *s[I.BODY_RATES])

    def submit(self, command: Command) -> CommandResult:
        """Decide a command now; its effect starts at the next control step."""
        result = self.modes.submit(command, self.fleet.time_s, self.estimate())
        if isinstance(command, InjectFailure) and result.accepted:     # the plant's explicit inputs
            fleet, k, failures = self.fleet, self.index, self.modes.failures
            for i, health in enumerate(failures.motor_health):
                fleet.motor_health[i][k] = health
            fleet.battery_reading_max[k] = failures.battery_reading_max(self.params.values())
        return result

    def events_since(self, cursor: int) -> tuple[list[Event], int]:
        return self._events.since(cursor)

    def drain_events(self) -> list[Event]:
        return self._events.drain()

    def fail_motor(self, index: int) -> None:
        """Failure injection: motor 1..4 stops receiving voltage."""
        check_motor_index(index)
        self.fleet.motor_health[index - 1][self.index] = 0.0
        self.modes.failures.motor_health[index - 1] = 0.0
        self.modes.notify(self.fleet.time_s, Severity.CRITICAL, f"Motor {index} failed")

    def snapshot(self) -> Snapshot:
        fleet, k = self.fleet, self.index
        if self._snapshot is not None and self._snapshot_step == fleet.steps:
            return self._snapshot
        col = fleet.readout()[:, k].tolist()
        n = PlantIndex.SIZE
        s, accel, voltages = col[:n], col[n:n + 3], col[n + 3:n + 7]
        battery_v, current, consumed, remaining, thrust, u2, u3, u4 = col[n + 7:]
        snap = build_snapshot(
            fleet.time_s, s, accel, voltages, self.airframe, thrust_n=thrust, torque_lu=(u2, u3, u4),
            modes=self.modes, battery=Battery(battery_v, current, consumed, remaining),
            steps=fleet.steps, control_steps=fleet._control_steps,
        )
        self._snapshot, self._snapshot_step = snap, fleet.steps
        return snap


def _column(values: list[float]):
    """A per-vehicle constant: a plain value when every vehicle has the same."""
    return values[0] if all(v == values[0] for v in values) else np.array(values, dtype=float)


def _columns(record, n: int) -> dict[str, np.ndarray]:
    """One array of n per field of a record of scalars, each filled with its value."""
    return {f.name: np.full(n, getattr(record, f.name)) for f in dataclasses.fields(record)}
