"""The battery: a linear open-circuit voltage over the charge, an internal
resistance, and the current the motors draw (Eq. 13 with L = 0). Pure functions
of named values, for one vehicle (floats) and for a swarm (arrays). The pack's
constants are the airframe's ([battery] in its file)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from vehicle.mathns import SCALAR


@dataclass(frozen=True, slots=True)
class BatteryPack:
    """A pack's constants: floats for one vehicle, or arrays (one per vehicle) for a swarm."""

    cells: Any
    capacity_mah: Any
    cell_empty_v: Any               # open-circuit cell voltage at 0 % charge
    cell_full_v: Any                # ... and at 100 %
    internal_resistance_ohm: Any
    avionics_current_a: Any         # drawn whatever the motors do


def remaining_fraction(consumed_mah, capacity_mah, ns=SCALAR):
    return ns.maximum(0.0, 1.0 - consumed_mah / capacity_mah)


def battery_voltage_v(consumed_mah, current_a, pack: BatteryPack, ns=SCALAR):
    """Terminal voltage: open circuit at the remaining charge, less the sag under load."""
    span_v = pack.cell_full_v - pack.cell_empty_v
    return pack.cells * (pack.cell_empty_v + span_v * remaining_fraction(consumed_mah, pack.capacity_mah, ns)) \
        - pack.internal_resistance_ohm * current_a


def battery_current_a(voltages_v, motor_speeds_radps, k_m_v_s_per_rad, resistance_ohm, battery_v,
                      avionics_current_a, ns=SCALAR):
    """Current drawn from the battery: the motors' electrical power (armature current
    (V - k_m w) / R, motoring only) over the battery voltage, plus the avionics."""
    power_w = 0.0
    for v, w in zip(voltages_v, motor_speeds_radps):
        i = (v - k_m_v_s_per_rad * w) / resistance_ohm
        power_w = power_w + ns.where(i > 0.0, v * i, 0.0)
    return power_w / battery_v + avionics_current_a
