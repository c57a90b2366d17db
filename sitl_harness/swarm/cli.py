"""``fcs-sitl swarm``: fly a mission with one real ``fcs-companion`` process per vehicle.

Parses the options, flies :func:`sitl_harness.swarm.run.run_swarm` and writes
its table, JSON, trajectories and plots; SIGTERM stops the run as Ctrl-C
does, so every companion is stopped.
"""

from __future__ import annotations

import contextlib
import signal
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from fcs_companion.cli_args import (
    add_json,
    add_out,
    fraction,
    nonneg_float,
    out_dir,
    positive_float,
    report_stream,
    seed,
)
from fcs_companion.errors import FcsError, MissionError
from fcs_companion.mission import load_mission, with_count
from sitl_harness.batch.cli import add_run_options
from sitl_harness.batch.results import format_table, summarise, warn_if_unscored
from sitl_harness.metrics import glossary_lines
from sitl_harness.radio import NetemConfig
from sitl_harness.records import versions, write_json
from sitl_harness.swarm.companions import SwarmError
from sitl_harness.swarm.run import CONTROLLED_MODE, SwarmOptions, run_swarm

__all__ = ["EXIT_INVARIANTS", "register", "report_invariants"]

EXIT_INVARIANTS = 3
"""Exit code of a run that broke a safety invariant (its results are written all the same)."""


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """Treat SIGTERM like Ctrl-C so the ``finally`` clean-up runs."""
    def handler(_sig: int, _frame: object) -> None:
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _cmd_swarm(args: Any) -> int:
    from sitl_harness.batch.plots import save_run
    from sitl_harness.emulator.invariants import write_report_at_exit
    from sitl_harness.progress import progress_bar

    write_report_at_exit()

    try:
        mission = load_mission(args.mission)
        if args.n is not None:
            mission = with_count(mission, args.n)
        netem = NetemConfig(range_m=args.range, loss=args.loss, latency_s=args.latency, jitter_s=args.jitter)
    except MissionError as exc:
        for line in exc.problems:
            print(line, file=sys.stderr)
        return 1
    except FcsError as exc:
        print(f"fcs-sitl swarm: {exc}", file=sys.stderr)
        return 2
    options = SwarmOptions(personality=args.personality, realtime=args.realtime, speed=args.speed,
                           from_ground=args.from_ground, netem=netem)
    duration = mission.sim.duration_s if args.duration is None else args.duration
    warn_if_unscored("fcs-sitl swarm", duration, mission.sim.warmup_s)
    out = Path(args.out) if args.out else Path("runs") / f"swarm-{mission.name}"
    report = report_stream(args.json)
    try:
        with _sigterm_as_interrupt(), progress_bar(total=duration, unit="sim-s", desc=mission.name) as bar:
            done = [0.0]

            def tick(t: float) -> None:
                bar.update(t - done[0])
                done[0] = t

            result = run_swarm(mission, out, seed=args.seed, duration_s=duration, options=options,
                               progress=tick)
    except SwarmError as exc:
        print(f"fcs-sitl swarm: {exc}", file=sys.stderr)
        return 1
    summary = summarise([result])
    print(format_table(summary, 1), file=report)
    settings = {**result.settings, "mission_file": str(args.mission), "versions": versions()}
    payload = {"settings": settings, "metrics": summary}
    if args.json:
        write_json(args.json, payload)
    for path in save_run(out, result, mission, payload):
        print(f"wrote {path}", file=report)
    print(f"wrote {out / 'tlogs'} ({len(result.sysid)} telemetry logs), companion logs in {out / 'logs'}",
          file=report)
    return report_invariants(result.settings["invariants"], report)


def report_invariants(verdict: dict[str, Any], report: Any) -> int:
    """The safety invariants' line of the summary; exit code 3 if any was broken (docs/sitl.md)."""
    total = verdict["violations"]
    if verdict.get("checker_errors"):
        print(f"fcs-sitl swarm: the safety checker failed on {verdict['checker_errors']} messages "
              "(see the log)", file=sys.stderr)
    if not total:
        print(f"safety invariants: all held ({verdict['messages']} companion messages checked)", file=report)
        return 0
    rules = ", ".join(f"{rule} {n}" for rule, n in verdict["by_rule"].items() if n)
    print(f"fcs-sitl swarm: safety invariants broken {total} times ({rules}); the first:", file=sys.stderr)
    for v in verdict["first"][:10]:
        print(f"  sysid {v['sysid']} t={v['time_s']:.3f} s {v['rule']}: {v['detail']}", file=sys.stderr)
    return EXIT_INVARIANTS


def register(sub: Any) -> None:
    """Add ``fcs-sitl swarm``."""
    p = sub.add_parser("swarm", help="fly a mission with one real fcs-companion process per vehicle",
                       description="Fly a mission with one real fcs-companion process per vehicle, against "
                                   "emulated autopilots and an emulated swarm radio, and print the paper's "
                                   "metrics.",
                       epilog="metrics:\n  " + "\n  ".join(glossary_lines()))
    add_run_options(p)
    p.add_argument("--seed", type=seed, metavar="S", help="seed (default: the mission's sim.seed)")
    p.add_argument("--duration", type=positive_float, metavar="S",
                   help="simulated seconds after start-up (default: the mission's sim.duration_s)")
    p.add_argument("--personality", choices=sorted(CONTROLLED_MODE), default="px4",
                   help="emulated autopilot")
    p.add_argument("--realtime", action="store_true", help="wall-clock pacing instead of lock-step")
    p.add_argument("--speed", type=positive_float, default=1.0, metavar="X",
                   help="with --realtime: simulated seconds per wall-clock second")
    p.add_argument("--from-ground", action="store_true",
                   help="arm, take off and engage instead of starting airborne")
    p.add_argument("--range", type=positive_float, default=None, metavar="M",
                   help="swarm radio range [m] (default: unlimited)")
    p.add_argument("--loss", type=fraction, default=0.0, metavar="P", help="swarm radio loss probability")
    p.add_argument("--latency", type=nonneg_float, default=0.0, metavar="S", help="swarm radio latency [s]")
    p.add_argument("--jitter", type=nonneg_float, default=0.0, metavar="S", help="swarm radio jitter [s]")
    add_json(p, "the settings and metrics")
    add_out(p, "directory for trajectories, plots, tlogs and companion logs "
               "(default: runs/swarm-MISSION)", metavar="DIR", type=out_dir)
    p.set_defaults(func=_cmd_swarm)
