"""Zenoh commands while MAVLink 2 signing is on: refused.

Zenoh carries no MAVLink signature, so a command put on ``<prefix>/<id>/cmd/...``
cannot show that its sender holds the vehicle's key. While the vehicle's
signing has a key (given with ``--signing-key`` or set by SETUP_SIGNING, at any
time), :class:`SignedOnlyCommands` answers every zenoh command DENIED with the
reason; telemetry, status queries and liveliness are unaffected. Whoever needs
zenoh commands with signing on must protect the zenoh session itself (zenoh's
own access control and TLS/mTLS transports, configured on the router) and run
the vehicle without a signing key.
"""

from __future__ import annotations

from typing import Any

from vehicle.interface import Command, CommandResult, Result

REFUSED = "zenoh commands are off while MAVLink signing is on"


class SignedOnlyCommands:
    """A vehicle as the zenoh mirror sees it: the same vehicle, except that
    ``submit`` is refused while ``signing.active``."""

    __slots__ = ("_vehicle", "_signing", "refused")

    def __init__(self, vehicle: Any, signing: Any) -> None:
        self._vehicle = vehicle
        self._signing = signing
        self.refused = 0

    def submit(self, command: Command) -> CommandResult:
        if self._signing.active:
            self.refused += 1
            return CommandResult(Result.DENIED, REFUSED)
        return self._vehicle.submit(command)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._vehicle, name)
