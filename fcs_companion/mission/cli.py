"""``fcs-mission``: check, describe, map and document mission files.

    fcs-mission validate FILE...          one line per problem, exit 1 if any
    fcs-mission show FILE [--n N]         formations, guide paths, events, sim
    fcs-mission plot FILE -o map.png      north-up map of paths, spawn discs, events
    fcs-mission schema [-o FILE]          the JSON Schema generated from the model

The command functions (:func:`validate_files`, :func:`describe`, :func:`plot_map`,
:func:`schema_text`) are what the tests call; :func:`main` only parses arguments
and turns :class:`MissionError` into lines on stderr and exit code 1.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TextIO

from fcs_companion.errors import MissionError
from fcs_companion.mission.loader import load_mission
from fcs_companion.mission.model import Limit, Mission, MissionEvent, _id_ranges
from fcs_companion.mission.resolve import ResolvedMission, resolve, with_count

__all__ = ["describe", "main", "plot_map", "schema_text", "validate_files"]


def validate_files(paths: Sequence[str], out: TextIO, err: TextIO) -> int:
    """Validate each file: ``FILE: ok (...)`` on ``out`` or one line per problem on ``err``."""
    status = 0
    for path in paths:
        try:
            mission = load_mission(path)
        except MissionError as exc:
            for line in exc.problems:
                print(line, file=err)
            status = 1
            continue
        n = sum(len(ids) for ids in mission.sysids_by_formation())
        print(f"{path}: ok ({_plural(len(mission.formations), 'formation')}, {_plural(n, 'vehicle')})",
              file=out)
    return status


def _plural(n: int, word: str) -> str:
    return f"{n} {word}{'' if n == 1 else 's'}"


def _limit(limit: Limit | None, unit: str) -> str:
    if limit is None:
        return "-"
    if isinstance(limit, tuple):
        return f"{limit[0]:g}..{limit[1]:g} {unit}"
    return f"{limit:g} {unit}"


def _event_when(e: MissionEvent, rm: ResolvedMission) -> str:
    if e.at_s is not None:
        return f"t = {e.at_s:g} s"
    assert e.when is not None  # the model guarantees one of at_s / when
    path = rm.paths[rm.mission.path_index(e.when.guide_path)]
    n, eas = path.trigger_points_ne_m[e.when.trigger_index]
    return (f"on triggering point {e.when.trigger_index} of {e.when.guide_path!r} "
            f"(N {n:.0f} m, E {eas:.0f} m)")


def _event_what(e: MissionEvent) -> str:
    parts = []
    s = e.set
    if s.formation is not None:
        parts.append(f"join formation {s.formation!r}")
    if s.guide_path is not None:
        parts.append(f"follow guide path {s.guide_path!r}")
    if s.vmax_mps is not None:
        parts.append(f"Vmax {_limit(s.vmax_mps, 'm/s')}")
    if s.amax_mps2 is not None:
        parts.append(f"Amax {_limit(s.amax_mps2, 'm/s^2')}")
    if s.params is not None:
        parts.extend(f"{k} = {v:g}" for k, v in s.params.model_dump(exclude_none=True).items())
    return ", ".join(parts)


def _event_who(e: MissionEvent) -> str:
    sel = e.select
    who = f"formation {sel.formation!r}" if sel.formation else "every vehicle"
    if sel.sysids:
        who += f", sysids {_id_ranges(sorted(sel.sysids))}"
    if sel.probability < 1:
        who += f", each with probability {sel.probability:g}"
    return who


def describe(mission: Mission, seed: int | None = None) -> str:
    """The human summary printed by ``show``."""
    rm = resolve(mission, seed)
    lines = [f"mission {mission.name!r} (version {mission.version})"]
    if mission.description:
        lines.append(f"  {mission.description.strip()}")
    o = mission.origin
    lines += [f"origin: lat {o.lat_deg:.6f} deg, lon {o.lon_deg:.6f} deg, alt {o.alt_m:g} m AMSL",
              f"control rate: {mission.rate_hz:g} Hz (dt {1 / mission.rate_hz:g} s); "
              f"closed swarm: {'yes' if mission.closed_swarm else 'no'}",
              "", f"formations ({len(mission.formations)}):"]
    for fi, (f, ids) in enumerate(zip(mission.formations, mission.sysids_by_formation(), strict=True)):
        drawn = [v for v in rm.vehicles if v.formation == fi]
        vm = [v.vmax_mps for v in drawn]
        am = [v.amax_mps2 for v in drawn]
        sp = f.spawn
        if not ids:  # the destination of splits: filled in flight by events
            lines += [f"  {f.name}: no vehicles at start (filled in flight by events)",
                      f"    altitude {f.altitude_m:g} m, guide path {f.guide_path!r}, "
                      f"end action {f.end_action}"]
            continue
        lines += [
            f"  {f.name}: {_plural(len(ids), 'vehicle')}, sysids {_id_ranges(ids)}"
            + (" (above 250: batch engine only, not MAVLink)" if max(ids) > 250 else ""),
            f"    altitude {f.altitude_m:g} m, guide path {f.guide_path!r}, end action {f.end_action}",
            f"    Vmax {_limit(f.vehicles.vmax_mps, 'm/s')} (drawn {min(vm):.2f}..{max(vm):.2f}), "
            f"Amax {_limit(f.vehicles.amax_mps2, 'm/s^2')} (drawn {min(am):.2f}..{max(am):.2f}), "
            f"radius {f.vehicles.radius_m:g} m"
            + (f", {_plural(len(f.vehicles.overrides), 'override')}" if f.vehicles.overrides else ""),
            f"    spawn: disc r {sp.radius_m:g} m at N {sp.center_ne_m[0]:g} E {sp.center_ne_m[1]:g}, "
            f"spacing >= {sp.min_spacing_m:g} m, speed {sp.speed_mps[0]:g}..{sp.speed_mps[1]:g} m/s, "
            f"from t = {sp.start_s:g} s" + (f" every {sp.join_interval_s:g} s" if sp.join_interval_s else ""),
        ]
    lines += ["", f"guide paths ({len(mission.guide_paths)}):"]
    for spec, path in zip(mission.guide_paths, rm.paths, strict=True):
        start, end = path.waypoints_ne_m[0], path.waypoints_ne_m[-1]
        lines.append(
            f"  {spec.name}: {path.length_m:.1f} m, {len(path.waypoints_ne_m)} vertices, "
            f"{path.n_points} trigger points every {path.spacing_m:.2f} m "
            f"(asked {spec.trigger_spacing_m:g} m), {'loop' if path.loop else 'open'}; "
            f"start N {start[0]:.0f} E {start[1]:.0f}, end N {end[0]:.0f} E {end[1]:.0f}")
    lines += ["", f"events ({len(mission.events)}):"]
    for k, e in enumerate(mission.events):
        label = f" {e.name!r}" if e.name else ""
        lines.append(f"  {k}{label}: {_event_when(e, rm)}: {_event_what(e)}; for {_event_who(e)}")
    if not mission.events:
        lines.append("  (none)")
    s = mission.sim
    lines += ["", "sim:",
              f"  duration {s.duration_s:g} s, warmup {s.warmup_s:g} s, seed {s.seed}"
              + (f" (shown with seed {rm.seed})" if rm.seed != s.seed else ""),
              f"  metric window {s.window}, stop when finished: {'yes' if s.stop_when_finished else 'no'}",
              f"  disturbance {s.disturbance:g} x Vmax, parameter updates "
              + (f"every {s.param_update_period_s:g} s" if s.param_update_period_s else "off")]
    return "\n".join(lines) + "\n"


def plot_map(mission: Mission, out: str | Path, seed: int | None = None) -> None:
    """Write a north-up PNG map: east on x, north on y, equal aspect, metres."""
    from matplotlib.figure import Figure  # no pyplot: no global state, Agg canvas
    from matplotlib.patches import Circle

    rm = resolve(mission, seed)
    fig = Figure(figsize=(9, 9), dpi=110, layout="constrained")
    ax = fig.add_subplot()
    colours = [f"C{k % 10}" for k in range(len(mission.formations))]
    ends = 0
    for k, (spec, path) in enumerate(zip(mission.guide_paths, rm.paths, strict=True)):
        wp = path.waypoints_ne_m
        loop = wp[[*range(len(wp)), 0]] if path.loop else wp
        ax.plot(loop[:, 1], loop[:, 0], "--", color="0.35", lw=1.2,
                label="guide path" if k == 0 else None)
        tp = path.trigger_points_ne_m
        ax.plot(tp[:, 1], tp[:, 0], ".", color="tab:purple", ms=3, label="trigger points" if k == 0 else None)
        ax.plot(wp[0, 1], wp[0, 0], "^", color="green", ms=10, label="path start" if k == 0 else None)
        if not path.loop:  # a closed track has no end
            ax.plot(wp[-1, 1], wp[-1, 0], "s", color="red", ms=9, label="path end" if not ends else None)
            ends += 1
        mid = tp[len(tp) // 2]
        ax.annotate(spec.name + (" (loop)" if path.loop else ""), (mid[1], mid[0]), xytext=(6, 6),
                    textcoords="offset points", color="0.3", fontsize=9, style="italic")
    arr = rm.arrays()
    for fi, f in enumerate(mission.formations):
        c = colours[fi]
        cn, ce = f.spawn.center_ne_m
        ax.add_patch(Circle((ce, cn), f.spawn.radius_m, color=c, alpha=0.15, lw=0))
        ax.add_patch(Circle((ce, cn), f.spawn.radius_m, fill=False, ec=c, lw=1))
        rows = arr["formation"] == fi
        pos = arr["pos_ne_m"][rows]
        ax.plot(pos[:, 1], pos[:, 0], "o", color=c, ms=3,
                label=f"{f.name}: {int(rows.sum())} vehicles at {f.altitude_m:g} m")
        ax.annotate(f.name, (ce, cn + f.spawn.radius_m), xytext=(0, 4), textcoords="offset points",
                    ha="center", va="bottom", color=c, fontsize=11, weight="bold")
    first = True
    for k, e in enumerate(mission.events):
        if e.when is None:
            continue
        path = rm.paths[mission.path_index(e.when.guide_path)]
        n, east = path.trigger_points_ne_m[e.when.trigger_index]
        ax.plot(east, n, "*", color="darkorange", ms=15, mec="k", mew=0.5,
                label="event trigger point" if first else None)
        ax.annotate(e.name or f"event {k}", (east, n), xytext=(8, -10), textcoords="offset points",
                    color="darkorange", fontsize=9)
        first = False
    timed = sum(e.at_s is not None for e in mission.events)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.grid(True, lw=0.4, alpha=0.5)
    n_veh = len(rm.vehicles)
    ax.set_title(f"{mission.name}: {_plural(len(mission.formations), 'formation')}, "
                 f"{_plural(n_veh, 'vehicle')}, {_plural(len(mission.guide_paths), 'guide path')}"
                 + (f", {_plural(timed, 'timed event')} (not shown)" if timed else "")
                 + f"\norigin {mission.origin.lat_deg:.5f}, {mission.origin.lon_deg:.5f}; north up; "
                 f"spawn drawn with seed {rm.seed}", fontsize=11)
    ax.legend(loc="best", fontsize=8, framealpha=0.85)
    fig.savefig(out, format="png")


def schema_text() -> str:
    """The mission file's JSON Schema, as committed in ``mission_files/mission.schema.json``."""
    return json.dumps(Mission.model_json_schema(), indent=2, ensure_ascii=False) + "\n"


def _load(path: str, n: int | None) -> Mission:
    mission = load_mission(path)
    return mission if n is None else with_count(mission, n)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fcs-mission", description="Check, describe and map mission files.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    v = sub.add_parser("validate", help="check mission files; one line per problem")
    v.add_argument("files", nargs="+", metavar="FILE")
    for name, text in (("show", "describe a mission"), ("plot", "draw a north-up PNG map")):
        c = sub.add_parser(name, help=text)
        c.add_argument("file", metavar="FILE")
        c.add_argument("--n", type=int, default=None, help="resize the single formation to N vehicles")
        c.add_argument("--seed", type=int, default=None, help="seed of the draws (default: sim.seed)")
        if name == "plot":
            c.add_argument("-o", "--output", required=True, metavar="PNG", help="output PNG file")
    s = sub.add_parser("schema", help="print or write the JSON Schema of mission files")
    s.add_argument("-o", "--output", metavar="FILE", help="write to FILE instead of stdout")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``fcs-mission``; returns the exit code (0 ok, 1 bad input, 2 usage)."""
    try:
        args = _parser().parse_args(argv)
    except SystemExit as exc:  # argparse has printed usage or help
        return exc.code if isinstance(exc.code, int) else 2
    try:
        if args.command == "validate":
            return validate_files(args.files, sys.stdout, sys.stderr)
        if args.command == "show":
            sys.stdout.write(describe(_load(args.file, args.n), args.seed))
        elif args.command == "plot":
            plot_map(_load(args.file, args.n), args.output, args.seed)
            print(f"{args.output}: written")
        elif args.command == "schema":
            if args.output:
                Path(args.output).write_text(schema_text(), encoding="utf-8")
            else:
                sys.stdout.write(schema_text())
    except MissionError as exc:
        for line in exc.problems:
            print(line, file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"fcs-mission: {exc.filename or ''}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
