"""The MAVLink command protocol: COMMAND_LONG / COMMAND_INT / SET_MODE -> vehicle Commands.

Sans-I/O. ``CommandService.handle(msg, now_s, sender, link)`` returns what to
send; every COMMAND_LONG and COMMAND_INT addressed to us gets exactly one
COMMAND_ACK back to its sender (UNSUPPORTED for a command we do not do), and
a requested message goes out before its ACK, as PX4 does it. Commands for
another system or component are ignored (and counted): the MAVLink routing
rule, and what lets several vehicles share a ground station.

The vehicle decides: a refused command comes back as the vehicle's
CommandResult, whose reason we forward as STATUSTEXT. Parameters that
MAVLink fixes by convention are interpreted here:

* 400 ARM_DISARM: param1 1 arm / 0 disarm, param2 21196 = force.
* 22 NAV_TAKEOFF: param7 altitude, AMSL for COMMAND_LONG and the global
  frames of COMMAND_INT, above home for the *_RELATIVE_ALT frames; NaN means
  "the MIS_TAKEOFF_ALT parameter". Latitude/longitude/yaw are ignored (the
  vehicle takes off where it stands).
* 176 DO_SET_MODE: param1 base mode with CUSTOM_MODE_ENABLED, param2 PX4 main
  mode, param3 sub mode.
* 245 PREFLIGHT_STORAGE: param1 0 reload the parameters from the params
  file, 1 save them now, 2 reset them to their defaults (and save), as PX4's
  commander; TEMPORARILY_REJECTED while armed, as PX4. Read applies the file
  at once (FAILED with the reason if it cannot be used; nothing changes then);
  write is ACCEPTED and done off the loop, as PX4 does it on its worker thread.
* 420 INJECT_FAILURE: param1 failure unit, param2 failure type, param3
  instance, as PX4 SITL reads them; the vehicle decides (DENIED unless
  SYS_FAILURE_EN is 1, UNSUPPORTED for a unit or type it cannot fail).
* 519 REQUEST_PROTOCOL_VERSION and REQUEST_MESSAGE 300: PROTOCOL_VERSION as PX4
  sends it (gcs_bridge.mavlink.protocol_version).
* 512 REQUEST_MESSAGE, 520 REQUEST_AUTOPILOT_CAPABILITIES, 511
  SET_MESSAGE_INTERVAL, 510 GET_MESSAGE_INTERVAL: answered from the link's
  stream table and the telemetry encoders.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from typing import Protocol

from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink.protocol_version import MAVLINK_MSG_ID_PROTOCOL_VERSION, protocol_version
from gcs_bridge.mavlink.outbox import EVERYONE, Outgoing, StatusTextEncoder, VehicleAPI, addressed_to_us
from gcs_bridge.mavlink.telemetry import ENCODERS, NAME_BY_MSGID, StreamScheduler, TelemetryContext
from vehicle.interface import (
    Arm,
    Command,
    CommandResult,
    Disarm,
    FailureType,
    FailureUnit,
    FlightMode,
    InjectFailure,
    Land,
    Result,
    ReturnToLaunch,
    SetMode,
    Severity,
    Takeoff,
)

FORCE_MAGIC = 21196   # MAV_CMD_COMPONENT_ARM_DISARM param2: skip checks
# MAV_CMD_PREFLIGHT_STORAGE param1 as PX4's commander reads it (common.xml's
# PARAM_READ_PERSISTENT, PARAM_WRITE_PERSISTENT, PARAM_RESET_CONFIG_DEFAULT;
# the pymavlink pinned here predates the last name)
STORAGE_READ, STORAGE_WRITE, STORAGE_RESET = 0, 1, 2

# What AUTOPILOT_VERSION claims, and only what is true of this bridge.
CAPABILITIES = (
    mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT            # every parameter is a REAL32
    | mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_INT            # the mission protocol, int variant
    | mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE          # fence and rally plans (QGC hides them otherwise)
    | mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
    | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | mavlink2.MAV_PROTOCOL_CAPABILITY_FTP                    # read-only MAVLink FTP (component metadata)
)
# Not claimed: TERRAIN, FLIGHT_TERMINATION.

# PX4 version encoding: major << 24 | minor << 16 | patch << 8 | type (0xFF release).
# We report the PX4 behaviour we emulate, so clients pick their PX4 code paths;
# flight_custom_version says what we really are.
PX4_COMPAT_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 0xFF
CUSTOM_VERSION = b"mavquad\x00"

_GLOBAL_AMSL_FRAMES = {mavlink2.MAV_FRAME_GLOBAL, mavlink2.MAV_FRAME_GLOBAL_INT}
_GLOBAL_RELATIVE_FRAMES = {mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}


class LinkStreams(Protocol):
    """What a command needs from the link it arrived on."""

    @property
    def streams(self) -> StreamScheduler:
        """The link's stream schedule, to read."""
        ...

    def set_interval(self, name_or_msgid: str | int, hz: float, now_s: float) -> bool:
        """Change one stream's rate on this link only (StreamScheduler.set_interval)."""
        ...

    def encode_now(self, name: str) -> mavlink2.MAVLink_message:
        """The named stream message from the current snapshot, with this link's context."""
        ...


@dataclass(frozen=True, slots=True)
class CommandArgs:
    """COMMAND_LONG and COMMAND_INT reduced to one shape. For COMMAND_INT,
    param5/6 are x/y as integers (degE7 for positions) and param7 is z; frame is
    None for COMMAND_LONG."""

    command: int
    params: tuple[float, float, float, float, float, float, float]
    frame: int | None

    @classmethod
    def from_message(cls, msg: mavlink2.MAVLink_message) -> CommandArgs:
        if msg.get_type() == "COMMAND_INT":
            params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
            return cls(msg.command, params, msg.frame)
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        return cls(msg.command, params, None)

    def p(self, n: int) -> float:
        return self.params[n - 1]


@dataclass(slots=True)
class CommandCounters:
    received: int = 0
    wrong_target: int = 0
    unsupported: int = 0
    rejected: int = 0


def _int_param(value: float) -> int | None:
    """A float parameter that must hold an integer (ids, modes); None if it does not."""
    if not math.isfinite(value) or value != math.floor(value):
        return None
    return int(value)


class CommandService:
    def __init__(self, vehicle: VehicleAPI, ctx: TelemetryContext, texts: StatusTextEncoder) -> None:
        self._vehicle = vehicle
        self._ctx = ctx
        self._texts = texts
        self.counters = CommandCounters()
        self._handlers: dict[int, Callable[[CommandArgs, float, Hashable, LinkStreams], tuple[list[Outgoing], CommandResult]]] = {
            mavlink2.MAV_CMD_COMPONENT_ARM_DISARM: self._arm_disarm,
            mavlink2.MAV_CMD_NAV_TAKEOFF: self._takeoff,
            mavlink2.MAV_CMD_NAV_LAND: lambda a, t, s, l: self._submit(Land(), "Land"),
            mavlink2.MAV_CMD_NAV_RETURN_TO_LAUNCH: lambda a, t, s, l: self._submit(ReturnToLaunch(), "RTL"),
            mavlink2.MAV_CMD_DO_SET_MODE: self._do_set_mode,
            mavlink2.MAV_CMD_REQUEST_MESSAGE: self._request_message,
            mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._request_autopilot_capabilities,
            mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL: self._set_message_interval,
            mavlink2.MAV_CMD_GET_MESSAGE_INTERVAL: self._get_message_interval,
            mavlink2.MAV_CMD_PREFLIGHT_STORAGE: self._preflight_storage,
            mavlink2.MAV_CMD_INJECT_FAILURE: self._inject_failure,
            mavlink2.MAV_CMD_REQUEST_PROTOCOL_VERSION: self._request_protocol_version,
        }
        # messages that REQUEST_MESSAGE may ask for and no stream encoder builds
        self._messages: dict[int, Callable[[float], mavlink2.MAVLink_message]] = {
            MAVLINK_MSG_ID_PROTOCOL_VERSION: lambda now_s: protocol_version(),
        }

    def register(self, command: int, handler: Callable[[CommandArgs, float, Hashable, LinkStreams],
                                                       tuple[list[Outgoing], CommandResult]]) -> None:
        """Let another service answer one MAV_CMD (e.g. the mission service's
        DO_SET_MISSION_CURRENT); the ACK is still sent here, exactly once."""
        if command in self._handlers:
            raise ValueError(f"command {command} already has a handler")
        self._handlers[command] = handler

    def register_message(self, msgid: int, build: Callable[[float], mavlink2.MAVLink_message]) -> None:
        """Let another service answer MAV_CMD_REQUEST_MESSAGE for one message id
        (``build(now_s)``; e.g. COMPONENT_METADATA, which no stream encoder has)."""
        if msgid in self._messages:
            raise ValueError(f"message {msgid} already has a builder")
        self._messages[msgid] = build

    # ---- entry points ------------------------------------------------------

    def handle(self, msg: mavlink2.MAVLink_message, now_s: float, sender: Hashable, link: LinkStreams) -> list[Outgoing]:
        kind = msg.get_type()
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            return self._command(msg, now_s, sender, link)
        if kind == "SET_MODE":
            return self._set_mode_message(msg, sender)
        return []

    def _command(self, msg, now_s: float, sender: Hashable, link: LinkStreams) -> list[Outgoing]:
        if not addressed_to_us(msg, self._ctx.sysid, self._ctx.compid):
            self.counters.wrong_target += 1
            return []
        self.counters.received += 1
        args = CommandArgs.from_message(msg)
        handler = self._handlers.get(args.command)
        if handler is None:
            self.counters.unsupported += 1
            out: list[Outgoing] = []
            result = CommandResult(Result.UNSUPPORTED)
        else:
            out, result = handler(args, now_s, sender, link)
        if result.result == Result.UNSUPPORTED and handler is not None:
            self.counters.unsupported += 1
        elif result.result not in (Result.ACCEPTED, Result.IN_PROGRESS, Result.UNSUPPORTED):
            self.counters.rejected += 1
        out.append(Outgoing(self._ack(msg, args.command, result.result), sender))
        return out

    def _ack(self, request, command: int, result: int) -> mavlink2.MAVLink_command_ack_message:
        return mavlink2.MAVLink_command_ack_message(
            command=command,
            result=int(result),
            progress=0,
            result_param2=0,
            target_system=request.get_srcSystem(),
            target_component=request.get_srcComponent(),
        )

    def _say(self, severity: Severity, text: str) -> list[Outgoing]:
        return [Outgoing(m, EVERYONE) for m in self._texts.encode(severity, text)]

    def submit_refusal(self, reason: str, result: Result = Result.DENIED) -> tuple[list[Outgoing], CommandResult]:
        """A registered handler's refusal of a command it could not read: said and answered."""
        return self._say(Severity.WARNING, reason), CommandResult(result, reason)

    def submit(self, command: Command, what: str) -> tuple[list[Outgoing], CommandResult]:
        """Submit to the vehicle; a refusal is also said in a STATUSTEXT (for registered handlers)."""
        return self._submit(command, what)

    def _submit(self, command: Command, what: str) -> tuple[list[Outgoing], CommandResult]:
        result = self._vehicle.submit(command)
        out: list[Outgoing] = []
        if not result.accepted and result.result != Result.IN_PROGRESS:
            # the vehicle's reasons are whole sentences ("Arming denied: not landed")
            text = result.reason or f"{what}: {Result(result.result).name.lower().replace('_', ' ')}"
            out = self._say(Severity.WARNING, text)
        return out, result

    # ---- vehicle commands --------------------------------------------------

    def _arm_disarm(self, args: CommandArgs, now_s: float, sender: Hashable, link: LinkStreams):
        force = args.p(2) == FORCE_MAGIC
        if args.p(1) == 1.0:
            return self._submit(Arm(force=force), "Arming")
        if args.p(1) == 0.0:
            return self._submit(Disarm(force=force), "Disarming")
        return self._say(Severity.WARNING, f"Arm/disarm: param1 must be 0 or 1, got {args.p(1)}"), CommandResult(
            Result.DENIED, "param1 must be 0 or 1"
        )

    def _takeoff(self, args: CommandArgs, now_s: float, sender: Hashable, link: LinkStreams):
        altitude = args.p(7)
        if math.isnan(altitude):
            return self._submit(Takeoff(None), "Takeoff")
        # +-Inf goes on to the vehicle, which denies a non-finite altitude with its reason
        if args.frame is None or args.frame in _GLOBAL_AMSL_FRAMES:
            above_home = altitude - self._ctx.home_alt_m
        elif args.frame in _GLOBAL_RELATIVE_FRAMES:
            above_home = altitude
        else:
            return self._say(Severity.WARNING, f"Takeoff rejected: frame {args.frame} not supported"), CommandResult(
                Result.DENIED
            )
        return self._submit(Takeoff(above_home), "Takeoff")

    def _do_set_mode(self, args: CommandArgs, now_s: float, sender: Hashable, link: LinkStreams):
        base = _int_param(args.p(1))
        if base is None or not base & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return self._say(Severity.WARNING, "Mode change needs PX4 custom modes (base mode flag 1)"), CommandResult(
                Result.UNSUPPORTED
            )
        main, sub = _int_param(args.p(2)), _int_param(args.p(3) if math.isfinite(args.p(3)) else 0.0)
        mode = FlightMode.from_px4(main, sub) if main is not None and sub is not None else None
        if mode is None:
            return self._say(Severity.WARNING, f"Mode {args.p(2):g}/{args.p(3):g} is not supported"), CommandResult(
                Result.UNSUPPORTED
            )
        return self._submit(SetMode(mode), f"Switch to {mode.name}")

    def _set_mode_message(self, msg, sender: Hashable) -> list[Outgoing]:
        """SET_MODE (message 11): PX4 acknowledges it as a DO_SET_MODE command."""
        if msg.target_system not in (0, self._ctx.sysid):
            self.counters.wrong_target += 1
            return []
        self.counters.received += 1
        mode = None
        if msg.base_mode & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            mode = FlightMode.from_custom_mode(msg.custom_mode)
        if mode is None:
            out = self._say(Severity.WARNING, f"Mode {msg.base_mode}/{msg.custom_mode:#x} is not supported")
            result = CommandResult(Result.UNSUPPORTED)
        else:
            out, result = self._submit(SetMode(mode), f"Switch to {mode.name}")
        out.append(Outgoing(self._ack(msg, mavlink2.MAV_CMD_DO_SET_MODE, result.result), sender))
        return out

    def _inject_failure(self, args: CommandArgs, now_s: float, sender: Hashable, link: LinkStreams):
        unit, kind, instance = (_int_param(args.p(n)) for n in (1, 2, 3))
        try:
            failure = InjectFailure(FailureUnit(unit), FailureType(kind), 0 if instance is None else instance)
        except ValueError:
            reason = f"Failure injection: unit {args.p(1):g} type {args.p(2):g} is not supported"
            return self.submit_refusal(reason, Result.UNSUPPORTED)
        if instance is None or instance < 0:
            return self.submit_refusal(f"Failure injection: instance {args.p(3):g} is not a number >= 0")
        return self._submit(failure, "Failure injection")

    def _preflight_storage(self, args: CommandArgs, now_s: float, sender: Hashable, link: LinkStreams):
        if self._vehicle.snapshot().armed:
            return [], CommandResult(Result.TEMPORARILY_REJECTED, "parameters are not stored while armed")
        action = _int_param(args.p(1))
        store = self._vehicle.params
        try:
            if action == STORAGE_READ:
                count = store.load_from_storage()
                return self._say(Severity.INFO, f"Settings loaded ({count} parameters)"), CommandResult(Result.ACCEPTED)
            if action == STORAGE_WRITE:
                store.save_to_storage()
                return [], CommandResult(Result.ACCEPTED)
            if action == STORAGE_RESET:
                store.reset_to_defaults()
                return self._say(Severity.WARNING, "Onboard parameters reset"), CommandResult(Result.ACCEPTED)
        except ValueError as exc:      # ParameterError, or the params file's error (file name and line)
            verb = "loading" if action == STORAGE_READ else "saving"
            return self._say(Severity.ERROR, f"Error {verb} settings: {exc}"), CommandResult(Result.FAILED, str(exc))
        return [], CommandResult(Result.UNSUPPORTED)

    # ---- message requests and intervals ------------------------------------

    def autopilot_version(self) -> mavlink2.MAVLink_autopilot_version_message:
        return mavlink2.MAVLink_autopilot_version_message(
            capabilities=CAPABILITIES,
            flight_sw_version=PX4_COMPAT_VERSION,
            middleware_sw_version=0,
            os_sw_version=0,
            board_version=0,
            flight_custom_version=list(CUSTOM_VERSION),
            middleware_custom_version=[0] * 8,
            os_custom_version=[0] * 8,
            vendor_id=0,
            product_id=0,
            uid=self._ctx.uid,   # "mq" + vehicle id: stable, distinct across a swarm (sysids repeat)
        )

    def _request_message(self, args: CommandArgs, now_s: float, sender: Hashable, link: LinkStreams):
        msgid = _int_param(args.p(1))
        if msgid is None:
            return [], CommandResult(Result.DENIED, "param1 is not a message id")
        if msgid == mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return [Outgoing(self.autopilot_version(), sender)], CommandResult(Result.ACCEPTED)
        build = self._messages.get(msgid)
        if build is not None:
            return [Outgoing(build(now_s), sender)], CommandResult(Result.ACCEPTED)
        name = NAME_BY_MSGID.get(msgid)
        if name is None or name not in ENCODERS:
            return [], CommandResult(Result.UNSUPPORTED)
        return [Outgoing(link.encode_now(name), sender)], CommandResult(Result.ACCEPTED)

    def _request_autopilot_capabilities(self, args: CommandArgs, now_s: float, sender: Hashable, link: LinkStreams):
        if args.p(1) != 1.0:
            return [], CommandResult(Result.ACCEPTED)   # param1 0: "do not send", nothing to do
        return [Outgoing(self.autopilot_version(), sender)], CommandResult(Result.ACCEPTED)

    def _request_protocol_version(self, args: CommandArgs, now_s: float, sender: Hashable, link: LinkStreams):
        """519 (deprecated for REQUEST_MESSAGE 300): PROTOCOL_VERSION, then ACCEPTED, as PX4."""
        return [Outgoing(protocol_version(), sender)], CommandResult(Result.ACCEPTED)

    def _set_message_interval(self, args: CommandArgs, now_s: float, sender: Hashable, link: LinkStreams):
        msgid = _int_param(args.p(1))
        interval_us = args.p(2)
        if msgid is None or not math.isfinite(interval_us):
            return [], CommandResult(Result.DENIED)
        if interval_us < 0:
            hz = -1.0
        elif interval_us == 0:
            hz = 0.0
        else:
            hz = 1e6 / interval_us
        if not link.set_interval(msgid, hz, now_s):
            return [], CommandResult(Result.UNSUPPORTED)
        return [], CommandResult(Result.ACCEPTED)

    def _get_message_interval(self, args: CommandArgs, now_s: float, sender: Hashable, link: LinkStreams):
        msgid = _int_param(args.p(1))
        if msgid is None:
            return [], CommandResult(Result.DENIED)
        if msgid not in NAME_BY_MSGID:
            return [], CommandResult(Result.UNSUPPORTED)
        reply = mavlink2.MAVLink_message_interval_message(msgid, link.streams.interval_us(msgid))
        return [Outgoing(reply, sender)], CommandResult(Result.ACCEPTED)

