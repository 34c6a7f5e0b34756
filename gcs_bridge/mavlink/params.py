"""The MAVLink parameter protocol over the vehicle's ParameterStore. Sans-I/O.

* PARAM_REQUEST_LIST: every parameter as PARAM_VALUE to the requester, paced
  (``burst`` values every ``period_s`` of simulated time, through
  ``deadline``/``on_timer``) so a list request never floods a link. A second
  request from the same peer restarts its list.
* PARAM_REQUEST_READ: by index (param_index >= 0) or by name (param_index -1).
* PARAM_SET: the store range-checks. Accepted: the new value goes to every
  client (as PX4 does, so a second ground station stays in sync). Refused: the
  requester gets the current value back (the protocol's "no" answer) and
  everyone a STATUSTEXT that says why.

param_count is always the store's size and param_index its position, so a
client can tell when it has them all. Every value is MAV_PARAM_TYPE_REAL32 (the
store holds floats; integer-valued parameters are rounded by the store).
"""

from __future__ import annotations

import struct
from collections import OrderedDict
from collections.abc import Hashable
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink.outbox import EVERYONE, Outgoing, StatusTextEncoder, VehicleAPI, addressed_to_us
from gcs_bridge.mavlink.telemetry import TelemetryContext
from vehicle.interface import Severity
from vehicle.params import ParamDef, ParameterError

PARAM_TYPE = mavlink2.MAV_PARAM_TYPE_REAL32


@dataclass(slots=True)
class ParamCounters:
    lists: int = 0
    reads: int = 0
    sets: int = 0
    refused: int = 0
    unknown: int = 0
    wrong_target: int = 0


def _param_name(raw: object) -> str:
    """pymavlink gives char[16] as str (or bytes for odd input); strip padding."""
    if isinstance(raw, (bytes, bytearray)):
        raw = bytes(raw).decode("ascii", errors="replace")
    return str(raw).split("\x00", 1)[0]


def _float32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def _snap_to_bound(definition: ParamDef, value: float) -> float:
    """PARAM_SET carries a float32: a client setting a range bound such as -0.01
    sends the nearest float32, which lies just outside the float64 range. Read
    it as the bound it stands for."""
    try:
        v32 = _float32(value)
    except (OverflowError, struct.error):
        return value
    for bound in (definition.minimum, definition.maximum):
        if _float32(bound) == v32:
            return bound
    return value


class ParamService:
    def __init__(
        self,
        vehicle: VehicleAPI,
        ctx: TelemetryContext,
        texts: StatusTextEncoder,
        *,
        burst: int = 5,
        period_s: float = 0.002,
    ) -> None:
        if burst < 1 or not period_s > 0:
            raise ValueError("burst must be >= 1 and period_s > 0")
        self._vehicle = vehicle
        self._ctx = ctx
        self._texts = texts
        self._burst = burst
        self._period_s = period_s
        # peer -> (next index to send, time it may be sent)
        self._lists: OrderedDict[Hashable, list] = OrderedDict()
        self.counters = ParamCounters()

    # ---- helpers -----------------------------------------------------------

    def _value(self, index: int) -> mavlink2.MAVLink_param_value_message:
        store = self._vehicle.params
        names = store.names()
        name = names[index]
        return mavlink2.MAVLink_param_value_message(
            param_id=name.encode("ascii"),
            param_value=float(store.get(name)),
            param_type=PARAM_TYPE,
            param_count=len(names),
            param_index=index,
        )

    def _say(self, text: str) -> list[Outgoing]:
        return [Outgoing(m, EVERYONE) for m in self._texts.encode(Severity.WARNING, text)]

    # ---- sans-I/O interface -----------------------------------------------

    def handle(self, msg: mavlink2.MAVLink_message, now_s: float, sender: Hashable) -> list[Outgoing]:
        kind = msg.get_type()
        if kind not in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"):
            return []
        if not addressed_to_us(msg, self._ctx.sysid, self._ctx.compid):
            self.counters.wrong_target += 1
            return []
        if kind == "PARAM_REQUEST_LIST":
            self.counters.lists += 1
            self._lists.pop(sender, None)
            self._lists[sender] = [0, now_s]
            return self.on_timer(now_s)
        if kind == "PARAM_REQUEST_READ":
            return self._read(msg, sender)
        return self._set(msg, sender)

    def _read(self, msg, sender: Hashable) -> list[Outgoing]:
        self.counters.reads += 1
        names = self._vehicle.params.names()
        if msg.param_index >= 0:
            if msg.param_index >= len(names):
                self.counters.unknown += 1
                return self._say(f"Param index {msg.param_index} out of range (have {len(names)})")
            return [Outgoing(self._value(msg.param_index), sender)]
        name = _param_name(msg.param_id)
        if name not in names:
            self.counters.unknown += 1
            return self._say(f"Unknown parameter {name!r}")
        return [Outgoing(self._value(names.index(name)), sender)]

    def _set(self, msg, sender: Hashable) -> list[Outgoing]:
        self.counters.sets += 1
        store = self._vehicle.params
        name = _param_name(msg.param_id)
        names = store.names()
        if name not in names:
            self.counters.unknown += 1
            return self._say(f"Unknown parameter {name!r}")
        index = names.index(name)
        try:
            store.set(name, _snap_to_bound(store.definition(name), msg.param_value))
        except ParameterError as exc:
            self.counters.refused += 1
            return [Outgoing(self._value(index), sender)] + self._say(f"Param set refused: {exc}")
        return [Outgoing(self._value(index), EVERYONE)]

    def deadline(self) -> float | None:
        if not self._lists:
            return None
        return min(t for _, t in self._lists.values())

    def on_timer(self, now_s: float) -> list[Outgoing]:
        out: list[Outgoing] = []
        count = len(self._vehicle.params.names())
        for peer in list(self._lists):
            state = self._lists[peer]
            index, due_s = state
            if due_s > now_s:
                continue
            end = min(index + self._burst, count)
            out.extend(Outgoing(self._value(i), peer) for i in range(index, end))
            if end >= count:
                del self._lists[peer]
            else:
                # next burst one period later, on the request's own grid
                next_s = due_s + self._period_s
                state[0], state[1] = end, next_s if next_s > now_s else now_s + self._period_s
        return out
