"""Shared test helpers for the MAVLink bridge (and the other client tests).

Fixtures
--------
``make_snapshot``
    A factory: ``make_snapshot(**overrides) -> Snapshot`` with plausible values
    (on the ground, disarmed, HOLD) so sans-I/O tests need no simulator.
"""

from __future__ import annotations

import dataclasses

import pytest

from vehicle.interface import Battery, FlightMode, LandedState, Snapshot


def _snapshot(**overrides) -> Snapshot:
    base = dict(
        time_s=0.0,
        position_ned_m=(0.0, 0.0, 0.0),
        velocity_ned_mps=(0.0, 0.0, 0.0),
        acceleration_ned_mps2=(0.0, 0.0, 0.0),
        q_wxyz=(1.0, 0.0, 0.0, 0.0),
        roll_rad=0.0,
        pitch_rad=0.0,
        yaw_rad=0.0,
        omega_frd_radps=(0.0, 0.0, 0.0),
        rotor_speed_radps=(0.0, 0.0, 0.0, 0.0),
        motor_voltage_v=(0.0, 0.0, 0.0, 0.0),
        motor_output=(0.0, 0.0, 0.0, 0.0),
        thrust_n=0.0,
        torque_nm=(0.0, 0.0, 0.0),
        armed=False,
        mode=FlightMode.HOLD,
        landed_state=LandedState.ON_GROUND,
        battery=Battery(voltage_v=12.6, current_a=0.5, consumed_mah=0.0, remaining=1.0),
        setpoint=None,
    )
    base.update(overrides)
    return Snapshot(**base)


@pytest.fixture
def make_snapshot():
    """Factory for a :class:`Snapshot`; keyword arguments override fields."""
    return _snapshot
