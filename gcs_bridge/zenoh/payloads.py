"""What the zenoh mirror publishes: JSON built from the very MAVLink messages the
links send, the full-snapshot status document and the operator's messages
(pure functions, no session).

Telemetry payloads are ``msg.to_dict()`` of the message that
``gcs_bridge.mavlink.telemetry`` encodes for the same instant, minus ``mavpackettype``,
plus ``time_boot_ms`` where the message has no such field (the mirror then adds
the vehicle's ``sysid`` and ``network``). MAVLink carries ``float`` fields as
float32, so the mirror rounds those fields to float32 too: a zenoh subscriber
then reads exactly the numbers a pymavlink receiver decodes, not numbers that
differ in the eighth digit.

JSON is written by orjson (``dumps``): NaN and Inf, which JSON cannot carry,
become null, numpy arrays are written without a detour through lists, and it
is faster than the per-class ``str.format`` templates it replaced (measured in
tools/bench_zenoh_json.py).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from operator import attrgetter, itemgetter
from struct import Struct
from typing import Any

import orjson

from gcs_bridge.zenoh.keys import VehicleIdentity
from vehicle.interface import AttitudeSetpoint, Event, Setpoint, Snapshot

Payload = dict[str, Any]

_OPTIONS = orjson.OPT_SERIALIZE_NUMPY


def dumps(payload: Any) -> bytes:
    """Compact JSON; a NaN or Inf (which JSON cannot carry) becomes null."""
    return orjson.dumps(payload, option=_OPTIONS)


class _FieldPlan:
    """How to turn one MAVLink message class into what a pymavlink receiver decodes.

    Built once per class: the fields in definition order (as ``to_dict`` lists
    them), one C-level getter for all of them, and one struct that rounds every
    float32 (the scalars first, then the array elements) in a single round trip.
    ``array_lengths`` is in wire order (``ordered_fieldnames``), the types are in
    definition order. (pymavlink's constructors already hold char[] fields as str.)
    """

    __slots__ = ("names", "get", "f32_names", "pick_f32", "f32_arrays", "int_arrays", "f32", "adds_time")

    def __init__(self, cls: type) -> None:
        lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
        self.names: tuple[str, ...] = tuple(cls.fieldnames)
        getter = attrgetter(*self.names)
        self.get: Callable[[Any], tuple] = getter if len(self.names) > 1 else (lambda msg: (getter(msg),))
        f32_at: list[int] = []
        f32_arrays: list[tuple[str, int]] = []
        int_arrays: list[str] = []
        for i, (name, ftype) in enumerate(zip(cls.fieldnames, cls.fieldtypes)):
            n = lengths.get(name, 0)
            if ftype == "float":
                if n:
                    f32_arrays.append((name, n))
                else:
                    f32_at.append(i)
            elif n and ftype != "char":                     # a char[] field is one str
                int_arrays.append(name)
        self.f32_names = tuple(self.names[i] for i in f32_at)
        self.pick_f32 = _picker(tuple(f32_at))
        self.f32_arrays = tuple(f32_arrays)
        self.int_arrays = tuple(int_arrays)
        n_f32 = len(f32_at) + sum(n for _, n in f32_arrays)
        self.f32 = Struct(f"<{n_f32}f") if n_f32 else None
        self.adds_time = "time_boot_ms" not in self.names

    def payload(self, msg: Any, time_boot_ms: int) -> Payload:
        got = self.get(msg)
        d = dict(zip(self.names, got))
        if self.f32 is not None:
            flat = self.pick_f32(got)
            for name, _ in self.f32_arrays:
                flat += tuple(d[name])
            rounded = self.f32.unpack(self.f32.pack(*flat))
            k = len(self.f32_names)
            if k:
                d.update(zip(self.f32_names, rounded))
            for name, n in self.f32_arrays:
                d[name] = list(rounded[k:k + n])
                k += n
        for name in self.int_arrays:      # JSON has no tuples; pymavlink decodes lists
            d[name] = list(d[name])
        if self.adds_time:
            d["time_boot_ms"] = time_boot_ms
        return d


def _picker(indexes: tuple[int, ...]) -> Callable[[tuple], tuple]:
    """itemgetter that always gives a tuple (itemgetter(i) alone gives the item)."""
    if len(indexes) > 1:
        return itemgetter(*indexes)
    if indexes:
        (i,) = indexes
        return lambda values: (values[i],)
    return lambda values: ()


_PLANS: dict[type, _FieldPlan] = {}


def _plan(cls: type) -> _FieldPlan:
    plan = _PLANS.get(cls)
    if plan is None:
        plan = _PLANS[cls] = _FieldPlan(cls)
    return plan


def message_payload(msg: Any, time_boot_ms: int) -> Payload:
    """MAVLink message -> the dict a pymavlink receiver would decode (``to_dict``
    without ``mavpackettype``, float fields as float32), plus time_boot_ms."""
    return _plan(type(msg)).payload(msg, time_boot_ms)


def message_json(msg: Any, time_boot_ms: int) -> bytes:
    """``dumps(message_payload(msg, time_boot_ms))``."""
    return dumps(_plan(type(msg)).payload(msg, time_boot_ms))


PayloadBuilder = Callable[[Any, Snapshot], Payload]   # MAVLink message + its snapshot -> the payload


def plain_payload(msg: Any, snap: Snapshot) -> Payload:
    return _plan(type(msg)).payload(msg, snap.time_boot_ms)


def heartbeat_payload(msg: Any, snap: Snapshot) -> Payload:
    """HEARTBEAT's fields plus what a human reads off it: armed, mode name, landed state."""
    d = _plan(type(msg)).payload(msg, snap.time_boot_ms)
    d["armed"] = snap.armed
    d["mode"] = snap.mode.name
    d["landed_state"] = snap.landed_state.name
    return d


def motors_payload(msg: Any, snap: Snapshot) -> Payload:
    """ACTUATOR_OUTPUT_STATUS with ``actuator`` cut to the active outputs (motors 1
    front, 2 right, 3 rear, 4 left, each 0..1 of the maximum rotor speed)."""
    d = _plan(type(msg)).payload(msg, snap.time_boot_ms)
    active = int(d["active"])
    d["actuator"] = d["actuator"][: active.bit_length()]
    return d


def event_payload(event: Event) -> Payload:
    """A vehicle event as STATUSTEXT's fields: severity (MAV_SEVERITY) and the
    whole text (MAVLink cuts it into 50-byte chunks), plus its name and time."""
    return {
        "severity": int(event.severity),
        "severity_name": event.severity.name,
        "text": event.text,
        "time_boot_ms": event.time_boot_ms,
    }


def status_payload(snap: Snapshot, identity: VehicleIdentity, counters: Mapping[str, int]) -> Payload:
    """The full snapshot, for late joiners and ``get``: SI units, names say frame and unit."""
    b = snap.battery
    c = snap.counters
    return {
        "sysid": identity.sysid,
        "network": identity.network,
        "vehicle_id": identity.vehicle_id,
        "time_boot_ms": snap.time_boot_ms,
        "time_s": snap.time_s,
        "mode": snap.mode.name,
        "armed": snap.armed,
        "landed_state": snap.landed_state.name,
        "position_ned_m": list(snap.position_ned_m),
        "velocity_ned_mps": list(snap.velocity_ned_mps),
        "acceleration_ned_mps2": list(snap.acceleration_ned_mps2),
        "altitude_m": snap.altitude_m,
        "attitude": {
            "roll_rad": snap.roll_rad,
            "pitch_rad": snap.pitch_rad,
            "yaw_rad": snap.yaw_rad,
            "q_wxyz": list(snap.q_wxyz),
            "omega_frd_radps": list(snap.omega_frd_radps),
        },
        "motors": {
            "output": list(snap.motor_output),
            "rotor_speed_radps": list(snap.rotor_speed_radps),
            "voltage_v": list(snap.motor_voltage_v),
            "thrust_n": snap.thrust_n,
            "torque_nm": list(snap.torque_nm),
        },
        "battery": {
            "voltage_v": b.voltage_v,
            "current_a": b.current_a,
            "consumed_mah": b.consumed_mah,
            "remaining": b.remaining,
        },
        "setpoint": setpoint_payload(snap.setpoint),
        "counters": {
            "commands_rejected": c.commands_rejected,
            "setpoints_rejected": c.setpoints_rejected,
            "physics_steps": c.physics_steps,
            "control_steps": c.control_steps,
            "zenoh": dict(counters),
        },
    }


def setpoint_payload(sp: Setpoint | AttitudeSetpoint | None) -> Payload | None:
    if sp is None:
        return None
    if isinstance(sp, AttitudeSetpoint):
        return {
            "q_wxyz": None if sp.q_wxyz is None else list(sp.q_wxyz),
            "body_rates_frd_radps": list(sp.body_rates_frd_radps),
            "thrust": sp.thrust,
        }
    return {
        "frame": sp.frame.value,
        "position_m": list(sp.position_m),
        "velocity_mps": list(sp.velocity_mps),
        "yaw_rad": sp.yaw_rad,
        "yaw_rate_radps": sp.yaw_rate_radps,
    }
