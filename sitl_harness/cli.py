"""``fcs-sitl``: the harness's command line.

Each subcommand lives in the module that implements it, which exposes
``register(subparsers)``; the parser built there sets ``func`` to a callable
taking the parsed arguments and returning the exit code.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from fcs_companion.cli_args import Parser, add_verbose, add_version
from sitl_harness.allocator import keep_freed_memory

__all__ = ["build_parser", "main"]

_DESCRIPTION = ("Simulate swarms without hardware: fly missions with the in-process batch engine or with "
                "one real fcs-companion per emulated autopilot, run the paper's experiments and the "
                "benchmarks, or serve emulated PX4/ArduPilot vehicles for your own MAVLink tools.")

# Subcommand modules, in the order `fcs-sitl --help` lists them.
_COMMAND_MODULES = (
    "sitl_harness.batch.cli",
    "sitl_harness.bench.engine",
    "sitl_harness.bench.daemon",
    "sitl_harness.bench.fuzz",
    "sitl_harness.experiments.cli",
    "sitl_harness.swarm.cli",
    "sitl_harness.swarm.campaign",
    "sitl_harness.emulator.cli",
    "sitl_harness.autopilots.cli",
)


def build_parser() -> argparse.ArgumentParser:
    """The full ``fcs-sitl`` parser with every available subcommand."""
    parser = Parser(prog="fcs-sitl", description=_DESCRIPTION)
    add_version(parser, "fcs-sitl")
    add_verbose(parser)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in _COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:  # a subcommand still being built
            if exc.name != name:
                raise
            continue
        module.register(sub)
    for command in sub.choices.values():  # -v also after the subcommand
        add_verbose(command, in_subcommand=True)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``fcs-sitl``; returns the process exit code."""
    args = build_parser().parse_args(argv)
    keep_freed_memory()  # the batch engine's per-tick temporaries stay in the heap
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args))
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
