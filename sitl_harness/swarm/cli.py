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
from sitl_harness.emulator.response import RESPONSES
from sitl_harness.metrics import glossary_lines
from sitl_harness.radio import NetemConfig
from sitl_harness.records import versions, write_json
from sitl_harness.swarm.companions import SwarmError
from sitl_harness.swarm.run import CONTROLLED_MODE, SwarmOptions, run_swarm

__all__ = ["register"]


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
    from sitl_harness.progress import progress_bar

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
                           from_ground=args.from_ground, netem=netem, response=args.response)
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
    return 0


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
    p.add_argument("--response", choices=RESPONSES, default="plant",
                   help="how the emulated vehicles follow setpoints: plant = Eq. 2-3 exactly, as the batch "
                        "engine; autopilot = the firmware's velocity loop as measured on PX4 SIH / "
                        "ArduCopter SITL, with the firmware's default speed limits (default: plant)")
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
