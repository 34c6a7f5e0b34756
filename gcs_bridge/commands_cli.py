"""Registry of `mavquad` sub-commands. Each entry adds one sub-parser and sets
``func``; the heavy imports happen inside the command, so `mavquad paper` does not
load zenoh and `mavquad run` does not load matplotlib."""

from __future__ import annotations

import argparse
from collections.abc import Callable

Register = Callable[[argparse._SubParsersAction], None]
REGISTRY: list[Register] = []


def register(fn: Register) -> Register:
    REGISTRY.append(fn)
    return fn


# Modules that define sub-commands; importing them fills REGISTRY.
from gcs_bridge import cli_offline  # noqa: E402,F401  (paper, bench)

try:  # `mavquad run` (the vehicle with MAVLink)
    import gcs_bridge.cli_run  # noqa: E402,F401
except ModuleNotFoundError as exc:  # pragma: no cover - only while the module is absent
    if exc.name != "gcs_bridge.cli_run":
        raise

try:  # `mavquad router` (zenoh). `import a.b` (not `from a import b`) so that a
    # missing module reports name "gcs_bridge.cli_router", not "gcs_bridge"
    import gcs_bridge.cli_router  # noqa: E402,F401
except ModuleNotFoundError as exc:  # pragma: no cover - only while the module is absent
    if exc.name != "gcs_bridge.cli_router":
        raise
