"""The `mavquad` command: one entry point, one module per sub-command.

Each sub-command module has ``add_parser(sub)``, which adds its sub-parser and
sets ``func``; the list below is the whole registry. Heavy imports happen inside
the commands, so `mavquad paper` does not start zenoh and `mavquad run` does not
load matplotlib.
"""

from __future__ import annotations

import argparse

from gcs_bridge.cli import bench, paper, router, run, swarm

SUBCOMMANDS = (run, swarm, router, paper, bench)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mavquad", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in SUBCOMMANDS:
        module.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)
