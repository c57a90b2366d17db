"""``fcs-sitl swarm``: fly a mission with one real ``fcs-companion`` process per vehicle.

Parses the options (``--fault`` among them, :mod:`sitl_harness.swarm.faults`),
flies :func:`sitl_harness.swarm.run.run_swarm` and writes its table, JSON,
trajectories and plots (fault times marked); SIGTERM stops the run as Ctrl-C
does, so every companion is stopped.
"""

from __future__ import annotations

import argparse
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
from sitl_harness.emulator import personality_by_name
from sitl_harness.emulator.response import RESPONSES
from sitl_harness.metrics import glossary_lines
from sitl_harness.radio import NetemConfig
from sitl_harness.records import versions, write_json
from sitl_harness.swarm.companions import SwarmError
from sitl_harness.swarm.faults import Fault, FaultError, check_faults, parse_fault
from sitl_harness.swarm.run import CONTROLLED_MODE, SwarmOptions, run_swarm

__all__ = ["EXIT_INVARIANTS", "register", "report_invariants", "sigterm_as_interrupt"]

EXIT_INVARIANTS = 3
"""Exit code of a run that broke a safety invariant (its results are written all the same)."""


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Treat SIGTERM like Ctrl-C so the ``finally`` clean-up runs."""
    def handler(_sig: int, _frame: object) -> None:
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _fault(text: str) -> Fault:
    """argparse type of ``--fault``: the parse error as argparse's own message."""
    try:
        return parse_fault(text)
    except FaultError as exc:
        raise argparse.ArgumentTypeError(f"{text!r}: {exc}") from None


def fault_lines(settings: dict[str, Any]) -> list[str]:
    """The summary's lines on the faults and the companions that ended (none: no lines)."""
    lines = []
    for f in settings.get("faults", []):
        gaps = ", ".join(f"{s}: {g:g} s" for s, g in f["max_setpoint_gap_s"].items())
        phases = ", ".join(f"{c['sysid']} {c['to']} at {c['t_s']:g} s" for c in f["phase_changes"])
        sep = f["min_separation_m"]
        lines.append(f"fault {f['fault']}: min separation {'-' if sep is None else f'{sep:g} m'}"
                     + (f", longest setpoint gap {gaps}" if gaps else "")
                     + (f", phases {phases}" if phases else ""))
        if "heard" in f:
            h = f["heard"]
            lines.append(f"  radio during the split: {h['within_during']} deliveries within the groups, "
                         f"{h['across_during']} across; after it {h['across_after']} across")
    for e in settings.get("companion_exits", []):
        lines.append(f"companion of sysid {e['sysid']} ended at {e['t_s']:g} s: {e['status']}"
                     + (" (fault)" if e["killed"] else ""))
    return lines


def save_swarm_run(out: Path, result: Any, mission: Any, payload: dict[str, Any]) -> list[Path]:
    """:func:`~sitl_harness.batch.plots.save_run`, with the fault times marked on the trajectory plot."""
    from sitl_harness.batch.plots import save_run

    written = save_run(out, result, mission, payload)
    faults = result.settings.get("faults", [])
    if faults and result.trajectory is not None:
        _mark_faults(out / "trajectories.png", result, mission, faults)
    return written


def _mark_faults(png: Path, result: Any, mission: Any, faults: list[dict[str, Any]]) -> None:
    """Redraw the trajectory plot with a star where each fault hit each of its vehicles, labelled, and
    the list of faults in a corner."""
    import matplotlib.pyplot as plt
    import numpy as np

    from sitl_harness.batch.plots import engine_label, trajectory_figure

    arr = result.trajectory.arrays()
    title = f"{mission.name}: {len(result.sysid)} vehicles, seed {result.settings['seed']}, faults marked"
    fig = trajectory_figure(mission, arr["t_s"], arr["pos_ne_m"], arr["active"], arr["guide_path"],
                            arr["formation"], title, engine_label(result.settings))
    ax = fig.axes[0]
    rows = {int(s): k for k, s in enumerate(result.sysid)}
    for f in faults:
        tick = min(int(np.searchsorted(arr["t_s"], f["start_s"] - 1e-9)), len(arr["t_s"]) - 1)
        for s in f["sysids"] if f["kind"] != "partition" else []:
            north, east = arr["pos_ne_m"][tick, rows[s]]
            ax.plot(east, north, marker="*", ms=11, color="crimson", mec="black", zorder=5)
            ax.annotate(f"{f['kind']} @{f['start_s']:g}s", (east, north), fontsize=7, color="crimson",
                        xytext=(4, 4), textcoords="offset points")
    # Every fault with its times, also those that hit no single vehicle (a partition).
    ax.text(0.01, 0.01, "\n".join(f"{f['fault']}" for f in faults), transform=ax.transAxes, fontsize=7,
            color="crimson", va="bottom", ha="left", bbox={"facecolor": "white", "alpha": 0.7, "lw": 0})
    try:
        fig.savefig(png)
    finally:
        plt.close(fig)


def _cmd_swarm(args: Any) -> int:
    from sitl_harness.emulator.invariants import write_report_at_exit
    from sitl_harness.progress import progress_bar

    write_report_at_exit()

    try:
        mission = load_mission(args.mission)
        if args.n is not None:
            mission = with_count(mission, args.n)
        netem = NetemConfig(range_m=args.range, loss=args.loss, latency_s=args.latency, jitter_s=args.jitter)
        duration = mission.sim.duration_s if args.duration is None else args.duration
        personality = personality_by_name(args.personality)
        sysids = [s for ids in mission.sysids_by_formation() for s in ids]
        faults = check_faults(args.fault or [], sysids, duration, personality.modes,
                              CONTROLLED_MODE[args.personality])
    except MissionError as exc:
        for line in exc.problems:
            print(line, file=sys.stderr)
        return 1
    except FcsError as exc:
        print(f"fcs-sitl swarm: {exc}", file=sys.stderr)
        return 2
    options = SwarmOptions(personality=args.personality, realtime=args.realtime, speed=args.speed,
                           from_ground=args.from_ground, netem=netem, faults=tuple(faults),
                           response=args.response)
    warn_if_unscored("fcs-sitl swarm", duration, mission.sim.warmup_s)
    out = Path(args.out) if args.out else Path("runs") / f"swarm-{mission.name}"
    report = report_stream(args.json)
    try:
        with sigterm_as_interrupt(), progress_bar(total=duration, unit="sim-s", desc=mission.name) as bar:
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
    for line in fault_lines(result.settings):
        print(line, file=report)
    settings = {**result.settings, "mission_file": str(args.mission), "versions": versions()}
    payload = {"settings": settings, "metrics": summary}
    if args.json:
        write_json(args.json, payload)
    for path in save_swarm_run(out, result, mission, payload):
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


_FAULT_HELP = """faults: --fault KIND:VEHICLES@START[+DURATION], VEHICLES as sysids and ranges (1-3,7):
  kill:3@20s                  SIGKILL vehicle 3's companion; the run goes on and records the death
  restart:3@30s               start it again (killed first if it runs); in flight it waits for the \
operator unless the mission has companion.reengage_after_restart
  link-block:3@20s+5s         vehicle 3's autopilot link cut for 5 s
  mode-override:3=LOITER@20s  a ground station switches vehicle 3 to LOITER (any mode of the \
personality but its controlled one; PX4's AUTO.X also as X)
  gps-loss:3@20s+5s           vehicle 3 loses its own position for 5 s (no position messages)
  partition:1-5/6-10@30s+20s  the swarm radio split in two groups, which hold every vehicle, for 20 s
  disarm:3@20s                a ground station force-disarms vehicle 3 in flight (ARM_DISARM 0, 21196)
  flood:3=RATExSIZE@20s+5s    junk datagrams to vehicle 3's companion over the radio for 5 s: RATE \
a second (default 1000; =RATExSIZE optional, xSIZE too), SIZE bytes N or LO-HI (k = 1000; \
default 10k-65507) or junk (small broken frames)
  forge:3[=RATE]@20s+10s      an attacker without the swarm key sends vehicle 3's companion forged peer \
positions, PARAM_SET and COMMAND_LONG, RATE a second (default 100)
  gps-jump:3=1000@20s+5s      vehicle 3 reports its position 1000 m north of the truth for 5 s
  gps-drift:3=0.5@20s+30s     vehicle 3's reported position drifts north at 0.5 m/s for 30 s
  Each fault's effect (phase changes, minimum separation, setpoint gaps, what an attack sent) goes \
to result.json ("faults"), with every companion exit ("companion_exits"); the plot marks the fault times.

"""


def register(sub: Any) -> None:
    """Add ``fcs-sitl swarm``."""
    p = sub.add_parser("swarm", help="fly a mission with one real fcs-companion process per vehicle",
                       description="Fly a mission with one real fcs-companion process per vehicle, against "
                                   "emulated autopilots and an emulated swarm radio, and print the paper's "
                                   "metrics.",
                       epilog=_FAULT_HELP + "metrics:\n  " + "\n  ".join(glossary_lines()))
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
    p.add_argument("--fault", type=_fault, action="append", metavar="KIND:VEHICLES@START[+DURATION]",
                   help="schedule a fault (repeatable), times in simulated s after start-up; "
                        "see 'faults' below (default: none)")
    add_json(p, "the settings and metrics")
    add_out(p, "directory for trajectories, plots, tlogs and companion logs "
               "(default: runs/swarm-MISSION)", metavar="DIR", type=out_dir)
    p.set_defaults(func=_cmd_swarm)
