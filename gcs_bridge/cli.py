"""The `mavquad` command: one entry point, one sub-command per job.

Sub-commands register themselves from the module that owns them, so this file
only parses and dispatches.
"""

from __future__ import annotations

import argparse
import sys


def build_parser() -> argparse.ArgumentParser:
    from gcs_bridge import commands_cli

    parser = argparse.ArgumentParser(prog="mavquad", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for register in commands_cli.REGISTRY:
        register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
