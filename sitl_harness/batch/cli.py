"""``fcs-sitl batch``: fly a mission in-process with the batch engine and print its metrics."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from fcs_companion.cli_args import (
    add_json,
    add_out,
    int_in,
    out_dir,
    positive_float,
    positive_int,
    report_stream,
    seed,
)
from fcs_companion.mission import load_mission, with_count
from fcs_companion.mission.limits import MAX_VEHICLES
from sitl_harness.batch.engine import run_batch
from sitl_harness.batch.results import format_table, summarise, warn_if_unscored
from sitl_harness.metrics import glossary_lines
from sitl_harness.records import versions, write_json

__all__ = ["add_run_options", "register"]


def _cmd_batch(args: Any) -> int:
    from fcs_companion.errors import MissionError
    from sitl_harness.progress import progress_bar

    try:
        mission = load_mission(args.mission)
        if args.n is not None:
            mission = with_count(mission, args.n)
    except MissionError as exc:
        for line in exc.problems:
            print(line, file=sys.stderr)
        return 1
    seed0 = mission.sim.seed if args.seed is None else args.seed
    duration = mission.sim.duration_s if args.duration is None else args.duration
    warn_if_unscored("fcs-sitl batch", duration, mission.sim.warmup_s)
    report = report_stream(args.json)
    results = []
    with progress_bar(total=args.reps * duration, unit="sim-s", desc=mission.name) as bar:
        for rep in range(args.reps):
            done = [0.0]

            def tick(t: float, _done: list[float] = done) -> None:
                bar.update(t - _done[0])
                _done[0] = t

            res = run_batch(mission, seed=seed0 + rep, duration_s=duration,
                            record=args.out is not None and rep == 0, wire=args.wire, progress=tick)
            bar.update(duration - done[0])
            results.append(res)
    summary = summarise(results)
    print(format_table(summary, args.reps), file=report)
    settings = {**results[0].settings, "mission_file": str(args.mission), "seeds":
                [seed0 + k for k in range(args.reps)], "reps": args.reps, "versions": versions()}
    payload = {"settings": settings, "metrics": summary}
    if args.json:
        write_json(args.json, payload)
    if args.out:
        from sitl_harness.batch.plots import save_run

        written = save_run(Path(args.out), results[0], mission, payload)
        for p in written:
            print(f"wrote {p}", file=report)
    return 0


def add_run_options(p: Any) -> None:
    """The options ``fcs-sitl batch`` and ``fcs-sitl swarm`` share: mission and size."""
    p.add_argument("mission", help="mission YAML file")
    p.add_argument("--n", type=int_in(1, MAX_VEHICLES), metavar="N",
                   help="vehicles in every formation that gives a count (default: the mission's counts)")


def register(sub: Any) -> None:
    """Add ``fcs-sitl batch``."""
    p = sub.add_parser("batch", help="fly a mission in-process with the batch engine",
                       description="Fly a mission with the batch engine and print the paper's metrics.",
                       epilog="metrics:\n  " + "\n  ".join(glossary_lines()))
    add_run_options(p)
    p.add_argument("--seed", type=seed, metavar="S",
                   help="seed of the first repetition (default: the mission's sim.seed)")
    p.add_argument("--duration", type=positive_float, metavar="S",
                   help="simulated seconds (default: the mission's sim.duration_s)")
    p.add_argument("--reps", type=positive_int, default=1, metavar="R",
                   help="repetitions, with seeds S, S+1, ..., S+R-1")
    p.add_argument("--wire", action="store_true",
                   help="wire-faithful observation: GLOBAL_POSITION_INT quantisation, float32 setpoints")
    add_json(p, "the settings and metrics (means and per repetition)")
    add_out(p, "directory for the trajectory (npz) and plots of the first repetition (default: none)",
            metavar="DIR", type=out_dir)
    p.set_defaults(func=_cmd_batch)
