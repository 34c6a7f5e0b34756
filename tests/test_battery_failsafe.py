"""PX4's battery failsafe on the battery model: BAT_LOW_THR, BAT_CRIT_THR and
BAT_EMERGEN_THR, and COM_LOW_BAT_ACT (0 warning; 2 land at critical; 3 return at
critical and land at emergency), for a solo vehicle and for a swarm."""

from __future__ import annotations

import pytest

from vehicle.fleet import Fleet
from vehicle.interface import Arm, FlightMode, Takeoff
from vehicle.params import ParameterStore
from vehicle.sim import Vehicle


def _airborne(action: int) -> Vehicle:
    v = Vehicle(params=ParameterStore({"COM_LOW_BAT_ACT": action}))
    v.submit(Arm())
    v.submit(Takeoff(altitude_m=5.0))
    v.run_for(8.0)
    return v


def _drain_to(v, remaining: float) -> None:
    """Empty the pack to a level (a test hook into the battery model's state)."""
    v._consumed_mah = (1.0 - remaining) * v.airframe.capacity_mah
    v.run_for(0.1)


def _texts(v) -> list[str]:
    return [e.text for e in v.drain_events()]


@pytest.mark.parametrize("action, at_critical, at_emergency", [
    (0, FlightMode.HOLD, FlightMode.HOLD),
    (1, FlightMode.HOLD, FlightMode.HOLD),            # not among PX4's COM_LOW_BAT_ACT values: as 0
    (2, FlightMode.LAND, FlightMode.LAND),
    (3, FlightMode.RTL, FlightMode.LAND),
])
def test_each_com_low_bat_act_at_the_low_critical_and_emergency_thresholds(action, at_critical, at_emergency):
    v = _airborne(action)
    _texts(v)
    _drain_to(v, 0.14)
    assert "Low battery level! Return advised" in _texts(v) and v.snapshot().mode is FlightMode.HOLD
    _drain_to(v, 0.06)
    texts = _texts(v)
    assert any(t.startswith("Critical battery level!") for t in texts), texts
    assert v.snapshot().mode is at_critical
    _drain_to(v, 0.04)
    texts = _texts(v)
    assert any(t.startswith("Emergency battery level!") for t in texts), texts
    assert v.snapshot().mode is at_emergency
    assert v.modes.battery_level == 3


def test_a_swarm_vehicle_takes_its_own_battery_failsafe():
    fleet = Fleet(2, params=[ParameterStore({"COM_LOW_BAT_ACT": 3}) for _ in range(2)])
    for k in range(2):
        fleet.vehicle(k).submit(Arm())
        fleet.vehicle(k).submit(Takeoff(altitude_m=5.0))
    fleet.run_for(8.0)
    fleet.consumed_mah[1] = 0.94 * fleet.vehicle(1).airframe.capacity_mah      # vehicle 1's pack only
    fleet.run_for(0.1)
    assert fleet.vehicle(1).snapshot().mode is FlightMode.RTL
    assert fleet.vehicle(0).snapshot().mode is FlightMode.HOLD
