"""Tunable parameters: controller gains and poles, limits, timeouts.

Names follow PX4 where PX4 has the same quantity (so QGroundControl users find
MIS_TAKEOFF_ALT, COM_OF_LOSS_T, MPC_TILTMAX_AIR where they expect them); the
paper's own gains and poles carry the prefix MQ_. Units are PX4's where PX4 has
the parameter (degrees for angles, as in PX4), SI otherwise. Values are
checked against their range when set; the controller reads them through
:meth:`ParameterStore.values`, a frozen copy rebuilt only when something changes.

Persistence (as PX4's param module owns its storage): a store may be given a
:class:`ParamStorage` (a params file, see :mod:`vehicle.params_file`), and then
answers MAV_CMD_PREFLIGHT_STORAGE's read, write and reset. Values given for one
run only (``--param``) are *run overrides*: live, but the storage keeps what
it held for those names until a later accepted set replaces them.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol


class ParameterError(ValueError):
    """A parameter name is unknown or a value is out of its range."""


@dataclass(frozen=True, slots=True)
class ParamDef:
    name: str            # at most 16 characters (MAVLink param_id)
    default: float
    minimum: float
    maximum: float
    unit: str
    description: str
    integer: bool = False
    values: tuple[tuple[float, str], ...] = ()   # named values of an enum parameter (ground stations list them)


PARAMS: tuple[ParamDef, ...] = (
    # -- the paper's altitude law (Eqs. 23-24) --
    ParamDef("MQ_ALT_KP", 3.98, 0.01, 100.0, "N/m", "altitude PD proportional gain Kp (paper: 3.98)"),
    ParamDef("MQ_ALT_KD", 1.96, 0.0, 100.0, "N/(m/s)", "altitude PD derivative gain Kd (paper: 1.96)"),
    # -- velocity error -> desired roll/pitch (Eqs. 25-28) --
    ParamDef("MQ_VEL_K1", 1.4, 0.01, 20.0, "1/s", "north velocity-error gain K1 (desired accel per m/s)"),
    ParamDef("MQ_VEL_K2", 1.4, 0.01, 20.0, "1/s", "east velocity-error gain K2 (desired accel per m/s)"),
    # -- attitude pole placement on the decoupled double integrators (Eq. 34) --
    ParamDef("MQ_RP_POLE1", -8.0, -100.0, -0.01, "1/s", "roll/pitch closed-loop pole 1 (real, negative)"),
    ParamDef("MQ_RP_POLE2", -8.0, -100.0, -0.01, "1/s", "roll/pitch closed-loop pole 2 (real, negative)"),
    ParamDef("MQ_YAW_POLE1", -2.5, -100.0, -0.01, "1/s", "yaw closed-loop pole 1 (real, negative)"),
    ParamDef("MQ_YAW_POLE2", -2.5, -100.0, -0.01, "1/s", "yaw closed-loop pole 2 (real, negative)"),
    # -- position hold outer loop --
    ParamDef("MPC_XY_P", 0.95, 0.0, 10.0, "1/s", "horizontal position error -> velocity gain"),
    ParamDef("MQ_Z_P", 1.0, 0.0, 10.0, "1/s", "vertical position error -> velocity gain (HOLD, OFFBOARD position)"),
    # -- limits --
    ParamDef("MPC_TILTMAX_AIR", 35.0, 5.0, 70.0, "deg", "maximum tilt in flight"),
    ParamDef("MPC_XY_VEL_MAX", 12.0, 0.1, 20.0, "m/s", "maximum horizontal speed; faster setpoints are rejected"),
    ParamDef("MPC_Z_VEL_MAX_UP", 3.0, 0.1, 8.0, "m/s", "maximum climb rate; faster setpoints are rejected"),
    ParamDef("MPC_Z_VEL_MAX_DN", 1.5, 0.1, 4.0, "m/s", "maximum descent rate; faster setpoints are rejected"),
    ParamDef("MPC_XY_CRUISE", 5.0, 0.1, 20.0, "m/s", "horizontal speed of RTL and position moves"),
    ParamDef("MC_YAWRATE_MAX", 200.0, 5.0, 1800.0, "deg/s", "maximum yaw rate; faster setpoints are rejected"),
    ParamDef("MC_ROLLRATE_MAX", 220.0, 5.0, 1800.0, "deg/s", "maximum roll rate of a body-rate setpoint"),
    ParamDef("MC_PITCHRATE_MAX", 220.0, 5.0, 1800.0, "deg/s", "maximum pitch rate of a body-rate setpoint"),
    ParamDef("MPC_YAWRAUTO_MAX", 45.0, 5.0, 360.0, "deg/s", "yaw rate used to turn to a yaw setpoint"),
    ParamDef("MQ_POS_MAX", 1000.0, 1.0, 100000.0, "m", "largest horizontal distance from home a setpoint may ask"),
    ParamDef("MQ_ALT_MAX", 500.0, 1.0, 10000.0, "m", "highest altitude above home a setpoint may ask"),
    # -- modes and failsafes --
    ParamDef("MIS_TAKEOFF_ALT", 2.5, 0.5, 100.0, "m", "default takeoff altitude above home"),
    ParamDef("MPC_TKO_SPEED", 1.5, 0.1, 5.0, "m/s", "takeoff climb rate"),
    ParamDef("MPC_LAND_SPEED", 0.7, 0.1, 3.0, "m/s", "landing descent rate"),
    ParamDef("RTL_RETURN_ALT", 30.0, 0.5, 500.0, "m", "return altitude above home"),
    ParamDef("COM_OF_LOSS_T", 1.0, 0.1, 60.0, "s", "offboard setpoint loss timeout -> HOLD"),
    ParamDef("BAT_LOW_THR", 0.15, 0.12, 0.5, "", "battery remaining below this: low (warning)"),
    ParamDef("BAT_CRIT_THR", 0.07, 0.05, 0.25, "", "battery remaining below this: critical (COM_LOW_BAT_ACT)"),
    ParamDef("BAT_EMERGEN_THR", 0.05, 0.03, 0.1, "", "battery remaining below this: emergency (COM_LOW_BAT_ACT)"),
    ParamDef("COM_LOW_BAT_ACT", 0.0, 0.0, 3.0, "", "battery failsafe: 0 warning, 2 land at critical, 3 return at critical and land at emergency (1 is 0)", integer=True,
             values=((0, "Warning"), (2, "Land mode"), (3, "Return at critical level, land at emergency level"))),
    ParamDef("COM_RC_IN_MODE", 3.0, 0.0, 4.0, "", "stick input: 0 RC only (none in simulation), 1-4 MANUAL_CONTROL too", integer=True),
    ParamDef("COM_RC_LOSS_T", 0.5, 0.0, 35.0, "s", "manual control (stick) loss timeout -> NAV_RCL_ACT"),
    ParamDef("NAV_RCL_ACT", 2.0, 0.0, 3.0, "", "on stick loss in a stick mode: 0 none, 1 hold, 2 return, 3 land", integer=True,
             values=((0, "Disabled"), (1, "Hold mode"), (2, "Return mode"), (3, "Land mode"))),
    ParamDef("MPC_VEL_MANUAL", 10.0, 1.0, 20.0, "m/s", "horizontal speed at full stick (POSCTL)"),
    ParamDef("MPC_MAN_TILT_MAX", 35.0, 1.0, 70.0, "deg", "tilt at full stick (ALTCTL)"),
    ParamDef("MPC_MAN_Y_MAX", 150.0, 1.0, 400.0, "deg/s", "yaw rate at full stick"),
    ParamDef("MPC_HOLD_DZ", 0.1, 0.0, 1.0, "", "stick deadzone: inside it a stick is centred"),
    ParamDef("COM_DISARM_LAND", 2.0, -1.0, 20.0, "s", "disarm this long after landing (-1: never)"),
    ParamDef("COM_DISARM_PRFLT", 10.0, -1.0, 60.0, "s", "disarm if armed on the ground without takeoff (-1: never)"),
    # -- GCS link loss, failure injection, failure detection, pre-arm (PX4's names, defaults, units) --
    ParamDef("NAV_DLL_ACT", 0.0, 0.0, 6.0, "", "on GCS link loss: 0 disabled, 1 hold, 2 return, 3 land, 5 terminate, 6 disarm", integer=True),
    ParamDef("COM_DL_LOSS_T", 10.0, 5.0, 300.0, "s", "no GCS heartbeat this long (wall time when faster than real time): link lost"),
    ParamDef("COM_FAIL_ACT_T", 5.0, 0.0, 25.0, "s", "hold this long before a failsafe's return or land (0: at once)"),
    ParamDef("SYS_FAILURE_EN", 0.0, 0.0, 1.0, "", "allow MAV_CMD_INJECT_FAILURE (failure injection)", integer=True),
    ParamDef("FD_FAIL_R", 60.0, 60.0, 180.0, "deg", "roll beyond this is an attitude failure (crash: disarm)", integer=True),
    ParamDef("FD_FAIL_P", 60.0, 60.0, 180.0, "deg", "pitch beyond this is an attitude failure (crash: disarm)", integer=True),
    ParamDef("FD_FAIL_R_TTRI", 0.3, 0.02, 5.0, "s", "roll beyond FD_FAIL_R this long triggers the failure"),
    ParamDef("FD_FAIL_P_TTRI", 0.3, 0.02, 5.0, "s", "pitch beyond FD_FAIL_P this long triggers the failure"),
    ParamDef("MQ_IMPACT_SPD", 3.0, 0.5, 50.0, "m/s", "hitting the ground faster than this is a crash (disarm)"),
    ParamDef("COM_ARM_WO_GPS", 1.0, 0.0, 2.0, "", "arming without GPS: 0 denied, 1 allowed with a warning, 2 allowed", integer=True),
    # -- missions (PX4's navigator; NAV_ACC_RAD as PX4's multicopter defaults set it) --
    ParamDef("NAV_ACC_RAD", 2.0, 0.05, 200.0, "m", "waypoint acceptance radius (an item's param2 of 0 uses this)"),
    ParamDef("NAV_MC_ALT_RAD", 0.8, 0.05, 200.0, "m", "waypoint acceptance altitude, multicopter"),
    ParamDef("MIS_DIST_1WP", 900.0, 0.0, 10000.0, "m", "the first waypoint must be nearer home than this (0: no check)"),
    ParamDef("MIS_TKO_LAND_REQ", 0.0, 0.0, 4.0, "", "mission requires 0 nothing, 1 takeoff, 2 landing, 3 both, 4 both or neither", integer=True),
    # -- geofence, rally points and orbit (PX4's names, defaults and units) --
    ParamDef("GF_ACTION", 2.0, 0.0, 5.0, "", "geofence breach: 0 none, 1 warning, 2 hold, 3 return, 4 terminate, 5 land", integer=True),
    ParamDef("GF_MAX_HOR_DIST", 0.0, 0.0, 10000.0, "m", "largest horizontal distance from home (0: no limit)"),
    ParamDef("GF_MAX_VER_DIST", 0.0, 0.0, 10000.0, "m", "highest altitude above home (0: no limit)"),
    ParamDef("RTL_TYPE", 0.0, 0.0, 1.0, "", "RTL destination: 0 closest of home and rally points, 1 closest rally point (home if none)", integer=True),
    ParamDef("MC_ORBIT_RAD_MAX", 1000.0, 1.0, 10000.0, "m", "largest DO_ORBIT radius"),
)

_BY_NAME = {p.name: p for p in PARAMS}
assert all(len(p.name) <= 16 for p in PARAMS)


@dataclass(frozen=True, slots=True)
class ParamValues:
    """A frozen view of every parameter: attribute per parameter, SI-converted helpers."""

    raw: dict[str, float]

    def __getitem__(self, name: str) -> float:
        return self.raw[name]

    @property
    def tilt_max_rad(self) -> float:
        return math.radians(self.raw["MPC_TILTMAX_AIR"])

    @property
    def yaw_rate_max_radps(self) -> float:
        return math.radians(self.raw["MC_YAWRATE_MAX"])

    @property
    def yaw_rate_auto_radps(self) -> float:
        return math.radians(self.raw["MPC_YAWRAUTO_MAX"])


class ParamStorage(Protocol):
    """Where a store's values survive a restart (a params file)."""

    def read(self) -> dict[str, float]:
        """The stored values by name (a subset of the store's names). Raises on a bad file."""
        ...

    def request_save(self, *, now: bool = False) -> None:
        """Save the store's :meth:`ParameterStore.persisted` values soon (``now``: without
        waiting for more changes to coalesce). Never blocks the caller on I/O."""
        ...


class ParameterStore:
    """Named, range-checked tunables in a fixed order (MAVLink param_index)."""

    def __init__(self, overrides: dict[str, float] | None = None, *, stored: dict[str, float] | None = None) -> None:
        """``stored``: values read from storage; ``overrides``: values for this run only,
        applied on top and never persisted (see :meth:`persisted`)."""
        self._values = {p.name: p.default for p in PARAMS}
        self._frozen: ParamValues | None = None
        self._listeners: list[Callable[[str], None]] = []
        self._kept: dict[str, float] = {}     # overridden name -> the value storage keeps for it
        self.storage: ParamStorage | None = None
        for name, value in (stored or {}).items():
            self.set(name, value)
        for name, value in (overrides or {}).items():
            kept = self.get(name)
            self.set(name, value)
            self._kept[name] = kept

    @staticmethod
    def definitions() -> tuple[ParamDef, ...]:
        return PARAMS

    @staticmethod
    def definition(name: str) -> ParamDef:
        try:
            return _BY_NAME[name]
        except KeyError:
            raise ParameterError(f"unknown parameter {name!r}") from None

    def names(self) -> list[str]:
        return [p.name for p in PARAMS]

    def index(self, name: str) -> int:
        self.definition(name)
        return self.names().index(name)

    def get(self, name: str) -> float:
        self.definition(name)
        return self._values[name]

    def set(self, name: str, value: float) -> float:
        """Set a parameter; return the stored value. Raises ParameterError if refused."""
        p = self.definition(name)
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise ParameterError(f"{name}: not a number: {value!r}") from None
        if not math.isfinite(value):
            raise ParameterError(f"{name}: must be finite, got {value}")
        if p.integer:
            value = float(round(value))
        if not p.minimum <= value <= p.maximum:
            raise ParameterError(f"{name}: {value:g} is outside [{p.minimum:g}, {p.maximum:g}] {p.unit}")
        self._values[name] = value
        self._kept.pop(name, None)     # an accepted set is kept, even of an overridden name
        self._frozen = None
        for listener in self._listeners:
            listener(name)
        return value

    def subscribe(self, listener: Callable[[str], None]) -> None:
        """Call listener(name) after every accepted set (the modes re-decide on it)."""
        self._listeners.append(listener)

    def values(self) -> ParamValues:
        if self._frozen is None:
            self._frozen = ParamValues(dict(self._values))
        return self._frozen

    def persisted(self) -> dict[str, float]:
        """What storage should hold: the live values, except that a run override
        shows the value it hid. Safe to call from another thread (a saver): it
        reads one value at a time and never iterates a dict that may change."""
        kept = self._kept
        values = self._values
        return {p.name: kept.get(p.name, values[p.name]) for p in PARAMS}

    def overridden(self) -> frozenset[str]:
        """Names whose live value is a run override."""
        return frozenset(self._kept)

    # ---- MAV_CMD_PREFLIGHT_STORAGE: read, write, reset ----------------------

    def load_from_storage(self) -> int:
        """Replace the values with the storage's (run overrides end: this is an explicit
        request for the stored values); return how many were read. Every value is checked
        before any is applied, so a bad file changes nothing. Raises ParameterError if
        there is no storage or a value is refused; the storage's own errors pass through."""
        if self.storage is None:
            raise ParameterError("no parameter storage (start with --params-file)")
        stored = self.storage.read()
        for name, value in stored.items():
            p = self.definition(name)
            value = float(value)
            if not (math.isfinite(value) and p.minimum <= value <= p.maximum):
                raise ParameterError(f"{name}: stored value {value!r} is outside [{p.minimum:g}, {p.maximum:g}]")
        for p in PARAMS:
            self._set_if_changed(p.name, stored.get(p.name, p.default))
        self._kept.clear()
        return len(stored)

    def save_to_storage(self) -> None:
        """Ask the storage to save now (it does so off the caller's thread)."""
        if self.storage is None:
            raise ParameterError("no parameter storage (start with --params-file)")
        self.storage.request_save(now=True)

    def reset_to_defaults(self) -> None:
        """Every parameter back to its default, run overrides too; saved if there is storage."""
        for p in PARAMS:
            self._set_if_changed(p.name, p.default)
        self._kept.clear()
        if self.storage is not None:
            self.storage.request_save(now=True)

    def _set_if_changed(self, name: str, value: float) -> None:
        if self._values[name] != value or name in self._kept:
            self.set(name, value)
