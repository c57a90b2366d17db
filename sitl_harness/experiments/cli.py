"""``fcs-sitl experiment``: run one of the paper's experiments from the command line.

Finds the definition (by name among the shipped ones, or by file), reads the
``--set FIELD=VALUE`` overrides as YAML, runs
:func:`sitl_harness.experiments.runner.run_experiment` and prints its table.
``python -m sitl_harness.experiments.cli`` runs the command alone.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import yaml

from fcs_companion.cli_args import Parser, add_out, out_dir, positive_int
from fcs_companion.errors import MissionError
from sitl_harness.experiments.definition import EXPERIMENTS_DIR, find_definition, load_experiment
from sitl_harness.experiments.runner import run_experiment

__all__ = ["main", "register"]


def _default_workers() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _cmd_experiment(args: Any) -> int:
    try:
        source = find_definition(args.experiment)
        defn = load_experiment(source)
        name = defn.name + ("-quick" if args.quick else "")
        out = Path(args.out) if args.out else Path("runs") / "experiments" / name
        parts = ["fcs-sitl experiment", args.experiment]
        if args.reps is not None:
            parts.append(f"--reps {args.reps}")
        if args.quick:
            parts.append("--quick")
        overrides = dict(args.set or [])
        parts += [f"--set {k}={_yaml_scalar(v)}" for k, v in overrides.items()]
        result = run_experiment(source, out, reps=args.reps, workers=args.workers or _default_workers(),
                                scheduler=args.scheduler, quick=args.quick, command=" ".join(parts),
                                overrides=overrides)
    except MissionError as exc:
        for line in exc.problems:
            print(line, file=sys.stderr)
        return 1
    print(result.table)
    print(f"{result.ran} runs computed, {result.skipped} already on disk; wrote {len(result.written)} files "
          f"in {out}")
    return 0


def register(sub: Any) -> None:
    """Add ``fcs-sitl experiment``."""
    names = ", ".join(sorted(f.stem for f in EXPERIMENTS_DIR.glob("*.yaml")))
    p = sub.add_parser("experiment", help="run one of the paper's experiments (a sweep of batch runs)",
                       description="Run every (cell, repetition) of an experiment with the batch engine, "
                                   "resumably, and write its table, results.json and figures.")
    p.add_argument("experiment", help=f"experiment name ({names}) or definition file")
    p.add_argument("--reps", type=positive_int, metavar="R",
                   help="repetitions per cell (default: the definition's)")
    p.add_argument("--workers", type=positive_int, metavar="W",
                   help="local worker processes; 1 runs them one after another (default: all cores)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run on an existing Dask distributed cluster, e.g. tcp://10.0.0.5:8786 "
                        "(default: local workers)")
    add_out(p, "output directory; run again with the same one to resume "
               "(default: runs/experiments/NAME, or NAME-quick with --quick)", metavar="DIR", type=out_dir)
    p.add_argument("--quick", action="store_true", help="the CI-sized version: few sizes, 2 repetitions")
    p.add_argument("--set", action="append", type=_override, metavar="FIELD=VALUE",
                   help="override a mission field in every cell, by dotted path (repeatable), "
                        "e.g. --set fcs.escape_horizon_s=0.1 (default: the definition's missions as "
                        "they are)")
    p.set_defaults(func=_cmd_experiment)


def _yaml_scalar(value: Any) -> str:
    """``value`` as YAML on one line, as ``--set`` reads it back."""
    return str(yaml.safe_dump(value, default_flow_style=True)).strip().removesuffix("...").strip()


def _override(text: str) -> tuple[str, Any]:
    """``FIELD=VALUE`` of ``--set``: the value read as YAML (numbers, true/false, null, lists)."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"expected FIELD=VALUE, got {text!r}")
    try:
        return key.strip(), yaml.safe_load(value)
    except yaml.YAMLError:
        raise argparse.ArgumentTypeError(f"{key.strip()}: {value!r} is not a YAML value") from None


def main(argv: Iterable[str] | None = None) -> int:
    """``fcs-sitl experiment ...`` without the rest of ``fcs-sitl`` (tests, ``python -m``)."""
    parser = Parser(prog="fcs-sitl")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["experiment", *(argv if argv is not None else sys.argv[1:])])
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
