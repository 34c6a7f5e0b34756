"""JSON commands from zenoh -> vehicle Commands (sans-I/O: bytes in, a Command or
a rejection out; no session, no clock, no vehicle).

This module only checks that a payload is well-formed: valid UTF-8 JSON, an
object, the keys this command knows, values of the right type, finite numbers,
a mode we fly. Whether a well-formed value is *allowed* (speed limits, arming
checks, mode transitions) is the vehicle's rule, answered by
``vehicle.submit``; keeping the limits there means MAVLink and zenoh obey the
same ones.

Keys (under ``<prefix>/<sysid>/cmd/``) and payloads, all JSON objects; an empty
payload means ``{}``. Every command may carry ``"id"`` (a string or integer),
echoed in its ack so a client can match replies to requests.

``velocity``  ``{"vx": 1.0, "vy": 0.0, "vz": -0.5, "yaw": 1.57, "yaw_rate": 0.2,
              "frame": "local"|"body"}`` NED metres per second (vz positive
              *down*), yaw in radians (0 = north, positive clockwise seen from
              above), yaw_rate in rad/s. Every key is optional, but at least one
              of vx/vy/vz must be given; an axis left out is not commanded (the
              vehicle holds it), as a MAVLink type_mask would say. ``"frame":
              "body"`` rotates vx/vy by the vehicle's yaw (PX4's BODY_NED).
``arm``       ``{"arm": true, "force": false}``; ``"arm": false`` disarms.
``mode``      ``{"mode": "OFFBOARD"}``: one of the FlightMode names (any case).
``takeoff``   ``{"altitude": 5.0}`` metres above home; absent: MIS_TAKEOFF_ALT.
``land``      ``{}``
``rtl``       ``{}``
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

from vehicle.interface import (
    Arm,
    Command,
    Disarm,
    FlightMode,
    Land,
    ReturnToLaunch,
    Setpoint,
    SetpointCommand,
    SetpointFrame,
    SetMode,
    Takeoff,
)

MAX_PAYLOAD_BYTES = 4096     # a command is a few dozen bytes; anything larger is refused unread

COMMAND_NAMES = ("velocity", "arm", "mode", "takeoff", "land", "rtl")


@dataclass(frozen=True, slots=True)
class Rejection:
    """A payload that is not a command (the sender's fault): say why, count it, carry on."""

    reason: str


@dataclass(frozen=True, slots=True)
class ParsedCommand:
    """A well-formed command, ready for ``vehicle.submit``; ``request_id`` is echoed in the ack."""

    command: Command
    request_id: str | int | None = None


def parse_command(name: str, payload: bytes) -> ParsedCommand | Rejection:
    """Translate one zenoh command payload; never raises for anything a peer can send."""
    if name not in _PARSERS:
        return Rejection(f"unknown command {name!r}; known: {', '.join(COMMAND_NAMES)}")
    if len(payload) > MAX_PAYLOAD_BYTES:
        return Rejection(f"payload of {len(payload)} bytes is larger than {MAX_PAYLOAD_BYTES}")
    if payload.strip() == b"":
        body: object = {}
    else:
        try:
            body = json.loads(payload.decode("utf-8"), parse_constant=_reject_constant)
        except UnicodeDecodeError:
            return Rejection("payload is not UTF-8")
        except _NonFinite as exc:
            return Rejection(f"{exc} is not a finite number")
        except (ValueError, RecursionError) as exc:
            return Rejection(f"invalid JSON: {exc}")
    if not isinstance(body, dict):
        return Rejection(f"payload must be a JSON object, not {_json_type(body)}")
    request_id = body.pop("id", None)
    if request_id is not None and (isinstance(request_id, bool) or not isinstance(request_id, (str, int))):
        return Rejection(f"'id' must be a string or an integer, not {_json_type(request_id)}")
    try:
        command = _PARSERS[name](body)
    except _BadField as exc:
        return Rejection(str(exc))
    return ParsedCommand(command, request_id)


def request_id_of(payload: bytes) -> str | int | None:
    """Best-effort ``id`` of a payload that was rejected, so even a rejection can be matched."""
    try:
        body = json.loads(payload.decode("utf-8"))
    except (ValueError, UnicodeDecodeError, RecursionError):
        return None
    if isinstance(body, dict):
        rid = body.get("id")
        if isinstance(rid, (str, int)) and not isinstance(rid, bool):
            return rid
    return None


# ---- one parser per command ---------------------------------------------------


class _BadField(ValueError):
    pass


class _NonFinite(ValueError):
    pass


def _reject_constant(token: str) -> float:
    # json.loads accepts NaN, Infinity and -Infinity by default; a command never may.
    raise _NonFinite(token)


def _parse_velocity(body: dict) -> Command:
    _only_keys(body, {"vx", "vy", "vz", "yaw", "yaw_rate", "frame"})
    vx, vy, vz = (_optional_number(body, k) for k in ("vx", "vy", "vz"))
    if vx is None and vy is None and vz is None:
        raise _BadField("a velocity command needs at least one of 'vx', 'vy', 'vz' (m/s, NED)")
    frame_name = body.get("frame", "local")
    if not isinstance(frame_name, str) or frame_name.lower() not in _FRAMES:
        raise _BadField(f"'frame' must be one of {sorted(_FRAMES)}, not {frame_name!r}")
    setpoint = Setpoint(
        frame=_FRAMES[frame_name.lower()],
        velocity_mps=(vx, vy, vz),
        yaw_rad=_optional_number(body, "yaw"),
        yaw_rate_radps=_optional_number(body, "yaw_rate"),
    )
    return SetpointCommand(setpoint)


def _parse_arm(body: dict) -> Command:
    _only_keys(body, {"arm", "force"})
    if "arm" not in body:
        raise _BadField("an arm command needs 'arm': true (arm) or false (disarm)")
    arm = _bool(body, "arm")
    force = _bool(body, "force") if "force" in body else False
    return Arm(force=force) if arm else Disarm(force=force)


def _parse_mode(body: dict) -> Command:
    _only_keys(body, {"mode"})
    name = body.get("mode")
    if not isinstance(name, str):
        raise _BadField(f"'mode' must be a string, one of {', '.join(m.name for m in FlightMode)}")
    try:
        return SetMode(FlightMode[name.strip().upper()])
    except KeyError:
        raise _BadField(f"unknown mode {name!r}; known: {', '.join(m.name for m in FlightMode)}") from None


def _parse_takeoff(body: dict) -> Command:
    _only_keys(body, {"altitude"})
    return Takeoff(altitude_m=_optional_number(body, "altitude"))


def _parse_land(body: dict) -> Command:
    _only_keys(body, set())
    return Land()


def _parse_rtl(body: dict) -> Command:
    _only_keys(body, set())
    return ReturnToLaunch()


_PARSERS = {
    "velocity": _parse_velocity,
    "arm": _parse_arm,
    "mode": _parse_mode,
    "takeoff": _parse_takeoff,
    "land": _parse_land,
    "rtl": _parse_rtl,
}
assert tuple(_PARSERS) == COMMAND_NAMES

_FRAMES = {"local": SetpointFrame.LOCAL_NED, "body": SetpointFrame.BODY_NED}


def _only_keys(body: dict, allowed: set[str]) -> None:
    unknown = sorted(set(body) - allowed)
    if unknown:
        known = ", ".join(sorted(allowed)) or "none"
        raise _BadField(f"unknown key(s) {', '.join(map(repr, unknown))}; this command takes: {known}")


def _optional_number(body: dict, key: str) -> float | None:
    value = body.get(key)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _BadField(f"{key!r} must be a number, not {_json_type(value)}")
    try:
        value = float(value)
    except OverflowError:   # a JSON integer with hundreds of digits
        raise _BadField(f"{key!r} is out of any sensible range") from None
    if not math.isfinite(value):
        raise _BadField(f"{key!r} must be a finite number")
    return value


def _bool(body: dict, key: str) -> bool:
    value = body.get(key)
    if not isinstance(value, bool):
        raise _BadField(f"{key!r} must be true or false, not {_json_type(value)}")
    return value


def _json_type(value: object) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, (int, float)):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return "an array"
    if isinstance(value, dict):
        return "an object"
    return type(value).__name__
