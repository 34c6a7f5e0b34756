"""The airframe: every physical parameter of the vehicle, with its unit.

The values live in a TOML file (``vehicle/airframes/paper_table1.toml`` is the
default: the paper's Table 1 plus sourced values for what the paper leaves
out). This module turns such a file into a frozen, validated :class:`Airframe`.
A missing, negative, non-finite or non-numeric parameter is refused here, at
load time, with an error that names the parameter and the file, so a vehicle
never starts with it.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path

from vehicle.battery import BatteryPack
from vehicle.motor import steady_speed_radps, steady_voltage_v

DEFAULT_AIRFRAME_PATH = Path(__file__).with_name("airframes") / "paper_table1.toml"


class AirframeError(ValueError):
    """An airframe file is unusable; the message names the file and parameter."""


@dataclass(frozen=True, slots=True)
class Airframe:
    """Physical parameters, SI units in the names. See the TOML file for sources."""

    # [frame]
    arm_length_m: float
    mass_kg: float
    inertia_x_kgm2: float
    inertia_y_kgm2: float
    inertia_z_kgm2: float
    gravity_mps2: float
    # [rotor]
    k_thrust_n_per_radps2: float
    k_drag_nm_per_radps2: float
    rotor_inertia_kgm2: float
    # [motor]
    k_m_v_s_per_rad: float
    resistance_ohm: float
    gear_ratio: float
    gear_efficiency: float
    voltage_max_v: float
    speed_max_radps: float
    speed_idle_radps: float
    # [body_drag]
    c_x_n_per_mps2: float
    c_y_n_per_mps2: float
    c_z_n_per_mps2: float
    # [battery]
    capacity_mah: float
    cells: float
    cell_empty_v: float
    cell_full_v: float
    internal_resistance_ohm: float
    avionics_current_a: float

    # ---- derived quantities (one place, so no caller re-derives them) ----

    @property
    def battery_pack(self) -> BatteryPack:
        return BatteryPack(self.cells, self.capacity_mah, self.cell_empty_v, self.cell_full_v,
                           self.internal_resistance_ohm, self.avionics_current_a)

    @property
    def weight_n(self) -> float:
        return self.mass_kg * self.gravity_mps2

    @property
    def rotor_speed_max_radps(self) -> float:
        """Highest propeller speed: the ESC limit or what the battery can drive."""
        return min(self.speed_max_radps, self.voltage_limited_speed_radps)

    @property
    def voltage_limited_speed_radps(self) -> float:
        """Steady propeller speed at full voltage (Eq. 16 with omega_dot = 0)."""
        return steady_speed_radps(self.voltage_max_v, *self.motor_coefficients) / self.gear_ratio

    @property
    def motor_coefficients(self) -> tuple[float, float, float]:
        """(a, b, c) of Eq. 16, omega_m_dot = -a omega_m - b omega_m^2 + c V_a.

        J is the rotating inertia referred to the motor shaft; the propeller's
        drag torque K_D Omega^2 seen through the gearbox gives d = K_D.
        """
        j = self.rotor_inertia_kgm2
        k, r = self.k_m_v_s_per_rad, self.resistance_ohm
        a = k * k / (r * j)
        b = self.k_drag_nm_per_radps2 / (self.gear_efficiency * self.gear_ratio**3 * j)
        c = k / (r * j)
        return a, b, c

    @property
    def thrust_max_n(self) -> float:
        """Total thrust with all four rotors at their highest speed."""
        return 4.0 * self.k_thrust_n_per_radps2 * self.rotor_speed_max_radps**2

    @property
    def hover_speed_radps(self) -> float:
        """Trim propeller speed: four rotors carry the weight."""
        return math.sqrt(self.weight_n / (4.0 * self.k_thrust_n_per_radps2))

    @property
    def hover_thrust_fraction(self) -> float:
        return self.weight_n / self.thrust_max_n

    def motor_voltage_for_speed(self, rotor_speed_radps: float) -> float:
        """Steady-state armature voltage that holds a propeller speed (Eq. 16 = 0)."""
        return steady_voltage_v(rotor_speed_radps * self.gear_ratio, *self.motor_coefficients)


# TOML table -> field names; a TOML key that differs from the field is mapped.
_SECTIONS: dict[str, dict[str, str]] = {
    "frame": {
        "arm_length_m": "arm_length_m",
        "mass_kg": "mass_kg",
        "inertia_x_kgm2": "inertia_x_kgm2",
        "inertia_y_kgm2": "inertia_y_kgm2",
        "inertia_z_kgm2": "inertia_z_kgm2",
        "gravity_mps2": "gravity_mps2",
    },
    "rotor": {
        "k_thrust_n_per_radps2": "k_thrust_n_per_radps2",
        "k_drag_nm_per_radps2": "k_drag_nm_per_radps2",
        "inertia_kgm2": "rotor_inertia_kgm2",
    },
    "motor": {
        "k_m_v_s_per_rad": "k_m_v_s_per_rad",
        "resistance_ohm": "resistance_ohm",
        "gear_ratio": "gear_ratio",
        "gear_efficiency": "gear_efficiency",
        "voltage_max_v": "voltage_max_v",
        "speed_max_radps": "speed_max_radps",
        "speed_idle_radps": "speed_idle_radps",
    },
    "body_drag": {
        "c_x_n_per_mps2": "c_x_n_per_mps2",
        "c_y_n_per_mps2": "c_y_n_per_mps2",
        "c_z_n_per_mps2": "c_z_n_per_mps2",
    },
    "battery": {"capacity_mah": "capacity_mah", "cells": "cells", "cell_empty_v": "cell_empty_v",
                "cell_full_v": "cell_full_v", "internal_resistance_ohm": "internal_resistance_ohm",
                "avionics_current_a": "avionics_current_a"},
}
# Zero is a legal value only for these (no body drag is a valid airframe).
_MAY_BE_ZERO = {"c_x_n_per_mps2", "c_y_n_per_mps2", "c_z_n_per_mps2", "speed_idle_radps"}

assert {f for s in _SECTIONS.values() for f in s.values()} == {f.name for f in fields(Airframe)}


def load_airframe(path: str | Path = DEFAULT_AIRFRAME_PATH) -> Airframe:
    """Read and validate an airframe TOML file; raise AirframeError naming the problem."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise AirframeError(f"{path}: cannot read airframe file: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise AirframeError(f"{path}: not valid TOML: {exc}") from exc

    values: dict[str, float] = {}
    for section, keys in _SECTIONS.items():
        table = raw.get(section)
        if not isinstance(table, dict):
            raise AirframeError(f"{path}: missing table [{section}]")
        for key, field_name in keys.items():
            name = f"{section}.{key}"
            if key not in table:
                raise AirframeError(f"{path}: missing parameter {name}")
            value = table[key]
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise AirframeError(f"{path}: parameter {name} must be a number, got {value!r}")
            value = float(value)
            if not math.isfinite(value):
                raise AirframeError(f"{path}: parameter {name} must be finite, got {value}")
            if value < 0.0 or (value == 0.0 and field_name not in _MAY_BE_ZERO):
                raise AirframeError(f"{path}: parameter {name} must be positive, got {value}")
            values[field_name] = value
        unknown = set(table) - set(keys)
        if unknown:
            raise AirframeError(f"{path}: unknown parameter(s) {', '.join(sorted(f'{section}.{k}' for k in unknown))}")

    airframe = Airframe(**values)
    if airframe.gear_efficiency > 1.0:
        raise AirframeError(f"{path}: parameter motor.gear_efficiency must be <= 1, got {airframe.gear_efficiency}")
    if airframe.cell_full_v <= airframe.cell_empty_v:
        raise AirframeError(f"{path}: parameter battery.cell_full_v must be above battery.cell_empty_v")
    if airframe.speed_idle_radps >= airframe.rotor_speed_max_radps:
        raise AirframeError(f"{path}: parameter motor.speed_idle_radps must be below the maximum rotor speed")
    if airframe.thrust_max_n <= airframe.weight_n:
        raise AirframeError(
            f"{path}: the rotors cannot lift the vehicle (max thrust {airframe.thrust_max_n:.2f} N "
            f"<= weight {airframe.weight_n:.2f} N): check rotor.k_thrust_n_per_radps2 and the motor limits"
        )
    return airframe


DEFAULT_AIRFRAME = load_airframe()
