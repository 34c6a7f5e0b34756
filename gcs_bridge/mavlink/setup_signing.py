"""SETUP_SIGNING, sans-I/O, as PX4 main answers it.

Accepted on any link, and only for this vehicle (target system and component
ours, or 0). Refused while armed. Once the vehicle has a key it must itself be
signed with that key: the link's screen drops an unsigned one before it gets
here, and the service checks again. An all-zero key and timestamp turn
signing off. SETUP_SIGNING has no ACK of its own, so the answer is a
STATUSTEXT to the sender ("Signing: key accepted", "... refused while armed");
it never contains the key.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink2

from gcs_bridge.mavlink.outbox import Outgoing, StatusTextEncoder
from gcs_bridge.mavlink.signing import SetupResult, Signing
from vehicle.interface import Severity


class SetupSigningService:
    """``handle(msg, now_s, peer, armed)`` -> STATUSTEXT replies to the sender;
    ``results`` counts the outcomes."""

    def __init__(self, signing: Signing, sysid: int, compid: int, texts: StatusTextEncoder) -> None:
        self.signing = signing
        self.sysid = sysid
        self.compid = compid
        self.texts = texts
        self.results: dict[SetupResult, int] = {}

    def handle(self, msg: mavlink2.MAVLink_setup_signing_message, now_s: float, peer, armed: bool) -> list[Outgoing]:
        if msg.target_system not in (0, self.sysid) or msg.target_component not in (0, self.compid):
            return []                                   # another system's key: not ours to apply
        if self.signing.active and not msg.get_signed():     # (the screen drops these first)
            return self._reply(Severity.WARNING, "Signing: SETUP_SIGNING must be signed with the current key", peer)
        if armed:
            result = SetupResult.REFUSED_ARMED
        else:
            result = self.signing.setup(bytes(msg.secret_key), int(msg.initial_timestamp))
        self.results[result] = self.results.get(result, 0) + 1
        severity = Severity.INFO if result in (SetupResult.KEY_ACCEPTED, SetupResult.SIGNING_DISABLED) else Severity.WARNING
        note = ""
        if result is SetupResult.KEY_ACCEPTED and self.signing.store is None:
            note = " (not stored: no key file)"
        return self._reply(severity, f"Signing: {result.value}{note}", peer)

    def _reply(self, severity: Severity, text: str, peer) -> list[Outgoing]:
        return [Outgoing(m, peer) for m in self.texts.encode(severity, text)]
