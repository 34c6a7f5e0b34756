"""What the zenoh mirror publishes: JSON built from the very MAVLink messages the
links send, and the full-snapshot status document (pure functions, no session).

Telemetry payloads are ``msg.to_dict()`` of the message that
``gcs_bridge.mavlink.telemetry`` encodes for the same instant, minus ``mavpackettype``,
plus ``time_boot_ms`` where the message has no such field. MAVLink carries
``float`` fields as float32, so the mirror rounds those fields to float32 too:
a zenoh subscriber then reads exactly the numbers a pymavlink receiver decodes,
not numbers that differ in the eighth digit. The streams published as they are
get that JSON written straight from a per-class template (``message_json``);
the heartbeat and the motors extend the dict first.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from operator import attrgetter, itemgetter
from struct import Struct
from typing import Any

from vehicle.interface import Event, Setpoint, Snapshot

Payload = dict[str, Any]


class _FieldPlan:
    """How to turn one MAVLink message class into what a pymavlink receiver decodes.

    Built once per class: the fields in definition order (as ``to_dict`` lists
    them), one C-level getter for all of them, and one struct that rounds every
    float32 (the scalars first, then the array elements) in a single round trip.
    ``array_lengths`` is in wire order (``ordered_fieldnames``), the types are in
    definition order. (pymavlink's constructors already hold char[] fields as str.)

    Two renderings share that rounding: ``values`` for a dict that builders can
    extend, and ``json`` for the streams published as they are, where one
    ``str.format`` over a template made here writes the JSON text directly. The
    loop publishes ~180 samples/s, each on a cache that is cold after the
    runtime's sleep; the template does in one C call what a dict and the JSON
    encoder do in a few hundred bytecodes.
    """

    __slots__ = ("names", "get", "f32_at", "pick_f32", "f32_arrays_at", "f32", "int_arrays_at", "template")

    def __init__(self, cls: type) -> None:
        lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
        self.names: tuple[str, ...] = tuple(cls.fieldnames)
        getter = attrgetter(*self.names)
        self.get: Callable[[Any], tuple] = getter if len(self.names) > 1 else (lambda msg: (getter(msg),))
        f32_at, f32_arrays_at, int_arrays_at = [], [], []
        has_text = False
        for i, (name, ftype) in enumerate(zip(cls.fieldnames, cls.fieldtypes)):
            if ftype == "float":
                (f32_arrays_at if lengths.get(name) else f32_at).append(i)
            elif ftype == "char":                           # a char[] field is one str
                has_text = True
            elif lengths.get(name):
                int_arrays_at.append(i)
        self.f32_at = tuple(f32_at)
        self.pick_f32 = _picker(self.f32_at)
        self.f32_arrays_at = tuple(f32_arrays_at)
        self.int_arrays_at = tuple(int_arrays_at)
        n_f32 = len(f32_at) + sum(lengths[self.names[i]] for i in f32_arrays_at)
        self.f32 = Struct(f"<{n_f32}f")
        self.template = None if has_text else _json_template(self, lengths, n_f32)

    def rounded_f32(self, values: tuple) -> tuple[float, ...]:
        """Every float32 of the message as a receiver decodes it (scalars, then arrays)."""
        flat = self.pick_f32(values)
        for i in self.f32_arrays_at:
            flat += tuple(values[i])
        return self.f32.unpack(self.f32.pack(*flat))

    def values(self, msg: Any) -> list[Any]:
        got = self.get(msg)
        rounded = self.rounded_f32(got)
        values = list(got)
        for i, v in zip(self.f32_at, rounded):
            values[i] = v
        k = len(self.f32_at)
        for i in self.f32_arrays_at:
            n = len(values[i])
            values[i] = list(rounded[k:k + n])
            k += n
        for i in self.int_arrays_at:      # JSON has no tuples; pymavlink decodes lists
            values[i] = list(values[i])
        return values

    def json(self, msg: Any, time_boot_ms: int) -> bytes | None:
        """``dumps(message_payload(msg, time_boot_ms))``, written straight from the
        template; None for a message with text, or a NaN/Inf (JSON has neither:
        the caller falls back to ``dumps``, which writes null)."""
        if self.template is None:
            return None
        got = self.get(msg)
        rounded = self.rounded_f32(got)
        if not math.isfinite(sum(rounded)):      # a NaN or an Inf anywhere makes the sum one
            return None
        return self.template.format(*rounded, *got, time_boot_ms).encode()


def _picker(indexes: tuple[int, ...]) -> Callable[[tuple], tuple]:
    """itemgetter that always gives a tuple (itemgetter(i) alone gives the item)."""
    if len(indexes) > 1:
        return itemgetter(*indexes)
    if indexes:
        (i,) = indexes
        return lambda values: (values[i],)
    return lambda values: ()


def _json_template(plan: _FieldPlan, lengths: dict[str, int], n_f32: int) -> str:
    """Compact JSON with one str.format field per number, in definition order.

    format's arguments are ``(*rounded_f32, *field_values, time_boot_ms)``: a
    float32 refers to its rounded slot, an integer to its own value (``{7[2]}``
    for element 2 of an integer array). Numbers format as ``repr``, exactly as
    the JSON encoder writes them; the tests hold the two renderings equal.
    """
    slot = {i: k for k, i in enumerate(plan.f32_at)}
    k = len(plan.f32_at)
    for i in plan.f32_arrays_at:
        slot[i] = k
        k += lengths[plan.names[i]]
    parts = []
    for i, name in enumerate(plan.names):
        n = lengths.get(name, 0)
        if i in slot:
            refs = [f"{{{slot[i] + j}}}" for j in range(max(n, 1))]
        else:
            refs = [f"{{{n_f32 + i}[{j}]}}" for j in range(n)] if n else [f"{{{n_f32 + i}}}"]
        parts.append(f'"{name}":' + (f"[{','.join(refs)}]" if n else refs[0]))
    if "time_boot_ms" not in plan.names:
        parts.append(f'"time_boot_ms":{{{n_f32 + len(plan.names)}}}')
    return "{{" + ",".join(parts) + "}}"


_PLANS: dict[type, _FieldPlan] = {}


def _plan(cls: type) -> _FieldPlan:
    plan = _PLANS.get(cls)
    if plan is None:
        plan = _PLANS[cls] = _FieldPlan(cls)
    return plan


def message_payload(msg: Any, time_boot_ms: int) -> Payload:
    """MAVLink message -> the dict a pymavlink receiver would decode (``to_dict``
    without ``mavpackettype``, float fields as float32), plus time_boot_ms."""
    plan = _plan(type(msg))
    d = dict(zip(plan.names, plan.values(msg)))
    d.setdefault("time_boot_ms", time_boot_ms)
    return d


def message_json(msg: Any, time_boot_ms: int) -> bytes:
    """``dumps(message_payload(msg, time_boot_ms))``, by the template when it can."""
    text = _plan(type(msg)).json(msg, time_boot_ms)
    return dumps(message_payload(msg, time_boot_ms)) if text is None else text


def heartbeat_payload(msg: Any, snap: Snapshot) -> Payload:
    """HEARTBEAT's fields plus what a human reads off it: armed, mode name, landed state."""
    d = message_payload(msg, snap.time_boot_ms)
    d["armed"] = snap.armed
    d["mode"] = snap.mode.name
    d["landed_state"] = snap.landed_state.name
    return d


def motors_payload(msg: Any, snap: Snapshot) -> Payload:
    """ACTUATOR_OUTPUT_STATUS with ``actuator`` cut to the active outputs (motors 1
    front, 2 right, 3 rear, 4 left, each 0..1 of the maximum rotor speed)."""
    d = message_payload(msg, snap.time_boot_ms)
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


def status_payload(snap: Snapshot, sysid: int, bridge_counters: dict[str, int]) -> Payload:
    """The full snapshot, for late joiners and ``get``: SI units, names say frame and unit."""
    b = snap.battery
    c = snap.counters
    return {
        "sysid": sysid,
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
            "zenoh": dict(bridge_counters),
        },
    }


def setpoint_payload(sp: Setpoint | None) -> Payload | None:
    if sp is None:
        return None
    return {
        "frame": sp.frame.value,
        "position_m": list(sp.position_m),
        "velocity_mps": list(sp.velocity_mps),
        "yaw_rad": sp.yaw_rad,
        "yaw_rate_radps": sp.yaw_rate_radps,
    }


_JSON = json.JSONEncoder(separators=(",", ":"), allow_nan=False)   # built once: json.dumps with options builds one per call


def dumps(payload: Payload) -> bytes:
    """Compact JSON; a NaN or Inf (which JSON cannot carry) becomes null."""
    try:
        return _JSON.encode(payload).encode()
    except ValueError:
        return _JSON.encode(_finite_or_none(payload)).encode()


def _finite_or_none(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_or_none(v) for v in value]
    return value


PayloadBuilder = Callable[[Any, Snapshot], bytes]   # MAVLink message + its snapshot -> JSON


def plain_json(msg: Any, snap: Snapshot) -> bytes:
    return message_json(msg, snap.time_boot_ms)


def heartbeat_json(msg: Any, snap: Snapshot) -> bytes:
    return dumps(heartbeat_payload(msg, snap))


def motors_json(msg: Any, snap: Snapshot) -> bytes:
    return dumps(motors_payload(msg, snap))
