"""The DC motor's steady state (the paper's Eq. 16 with omega_dot = 0), in one place.

Eq. 16 on the motor shaft: omega_m_dot = -a omega_m - b omega_m^2 + c V_a. The
airframe's limits, the ESC and the ideal-actuator plant all need the voltage
that holds a speed, or the speed a voltage holds; they call these.
"""

from __future__ import annotations

import math


def steady_voltage_v(w_motor_radps, a: float, b: float, c: float):
    """Armature voltage that holds a motor-shaft speed (Eq. 16 = 0). Floats or arrays."""
    return (a * w_motor_radps + b * w_motor_radps * w_motor_radps) / c


def steady_speed_radps(voltage_v: float, a: float, b: float, c: float) -> float:
    """Motor-shaft speed a voltage holds: the positive root of 0 = -a w - b w^2 + c V."""
    return (-a + math.sqrt(a * a + 4.0 * b * c * voltage_v)) / (2.0 * b)
