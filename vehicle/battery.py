"""The battery: a linear open-circuit voltage over the charge, an internal
resistance, and the current the motors draw (Eq. 13 with L = 0). Pure functions
of named values, for one vehicle (floats) and for a swarm (arrays)."""

from __future__ import annotations

from vehicle.mathns import SCALAR

CELL_EMPTY_V = 3.5          # open-circuit cell voltage at 0 % charge
CELL_SPAN_V = 0.7           # ... and this much more at 100 % (4.2 V)
INTERNAL_RESISTANCE_OHM = 0.01
AVIONICS_CURRENT_A = 0.3


def remaining_fraction(consumed_mah, capacity_mah, ns=SCALAR):
    return ns.maximum(0.0, 1.0 - consumed_mah / capacity_mah)


def battery_voltage_v(consumed_mah, current_a, cells, capacity_mah, ns=SCALAR):
    """Terminal voltage: open circuit at the remaining charge, less the sag under load."""
    return cells * (CELL_EMPTY_V + CELL_SPAN_V * remaining_fraction(consumed_mah, capacity_mah, ns)) \
        - INTERNAL_RESISTANCE_OHM * current_a


def battery_current_a(voltages_v, motor_speeds_radps, k_m_v_s_per_rad, resistance_ohm, battery_v, ns=SCALAR):
    """Current drawn from the battery: the motors' electrical power (armature current
    (V - k_m w) / R, motoring only) over the battery voltage, plus the avionics."""
    power_w = 0.0
    for v, w in zip(voltages_v, motor_speeds_radps):
        i = (v - k_m_v_s_per_rad * w) / resistance_ohm
        power_w = power_w + ns.where(i > 0.0, v * i, 0.0)
    return power_w / battery_v + AVIONICS_CURRENT_A
