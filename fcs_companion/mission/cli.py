"""``fcs-mission``: check, describe, map and document mission files.

    fcs-mission validate FILE...          one line per problem, exit 1 if any
    fcs-mission show FILE [--n N]         formations, guide paths, events, sim
    fcs-mission plot FILE -o map.png      north-up map of paths, spawn discs, events
    fcs-mission schema [-o FILE]          the JSON Schema generated from the model
    fcs-mission export-plan FILE -o DIR   one QGroundControl plan per formation
    fcs-mission export-plan FILE --path NAME -o F.plan   one guide path as a plan
    fcs-mission examples [--out DIR [--force]]   list the shipped missions, or copy them into DIR

``-o`` is short for ``--out``; ``--output`` means the same.

The command functions (:func:`validate_files`, :func:`describe`, :func:`plot_map`,
:func:`schema_text`, :func:`export_plans`) are what the tests call; :func:`main` only parses arguments
and turns :class:`MissionError` into lines on stderr and exit code 1.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TextIO

from fcs_companion.cli_args import (
    STDOUT,
    Parser,
    add_out,
    add_version,
    int_in,
    json_target,
    out_dir,
    out_file,
    positive_float,
    seed,
)
from fcs_companion.core import CROWD_AUTHORITY, FcsParams
from fcs_companion.errors import MissionError
from fcs_companion.mission.limits import MAX_VEHICLES
from fcs_companion.mission.loader import load_mission
from fcs_companion.mission.model import Limit, Mission, MissionEvent, _id_ranges
from fcs_companion.mission.qgc import FIRMWARE_TYPES, export_plan, formation_plans, routes
from fcs_companion.mission.resolve import ResolvedMission, resolve, with_count
from fcs_companion.shipped import copy_shipped, shipped_dir, shipped_files

__all__ = ["FIRMWARE_TYPES", "describe", "examples", "export_plan", "export_plans", "main", "plot_map",
           "schema_text", "validate_files"]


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


def _envelope_line(vmax: list[float], amax: list[float], params: FcsParams) -> str:
    """How many of a formation's drawn vehicles are outside the escape system's envelope for crowds,
    whose guarantee needs each vehicle to reach its Vmax within the horizon: H >= Vmax / Amax."""
    horizon = params.escape_steps * params.dt_s
    need = [v / a for v, a in zip(vmax, amax, strict=True)]
    outside = sum(CROWD_AUTHORITY * n > horizon * (1.0 + 1e-9) for n in need)
    verdict = ("each reaches its Vmax within H" if outside == 0 else
               f"{_plural(outside, 'vehicle')} cannot reach Vmax within H: outside the escape system's "
               "envelope for crowds, no guarantee against contact (docs/algorithm.md)")
    return (f"    escape horizon H {horizon:g} s, Vmax / Amax {min(need):.2f}..{max(need):.2f} s: {verdict}")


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
            _envelope_line(vm, am, rm.params),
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


def _path_colours(mission: Mission) -> list[str]:
    """Each guide path in the colour of the formation that flies it (grey if none does).

    A path no formation starts on takes the colour of the formation an event sends onto
    it, so a split's branch is drawn in its destination formation's colour.
    """
    colours = ["0.4"] * len(mission.guide_paths)
    for fi, f in reversed(list(enumerate(mission.formations))):
        colours[mission.path_index(f.guide_path)] = f"C{fi % 10}"
    direct = {f.guide_path for f in mission.formations}
    for e in mission.events:
        gp, form = e.set.guide_path, e.set.formation or e.select.formation
        if gp is not None and gp not in direct and form is not None:
            colours[mission.path_index(gp)] = f"C{mission.formation_index(form) % 10}"
    return colours


def _event_label(e: MissionEvent, k: int) -> str:
    """A trigger-driven event as a map label: its name and, shortly, what it does to whom."""
    what = []
    if e.select.probability < 1:
        what.append(f"p {e.select.probability:.3g}")
    if e.select.formation:
        what.append(e.select.formation)
    target = e.set.formation or (f"path {e.set.guide_path}" if e.set.guide_path else "update")
    return f"{e.name or f'event {k}'}\n{' '.join(what)} \u2192 {target}".strip()


class _LabelPlacer:
    """Puts map labels where they cover the fewest paths, vehicles and other labels.

    For each label a few candidate boxes around its anchor are scored by their distance
    to everything already drawn; the clearest wins and becomes an obstacle itself. A
    crude estimate of the text size in metres is enough to keep labels apart.
    """

    def __init__(self, obstacles_ne_m: Any, span_m: float) -> None:
        import numpy as np

        self.np = np
        self.obstacles = np.asarray(obstacles_ne_m, dtype=float).reshape(-1, 2)
        self.span = span_m

    def place(self, anchor_ne_m: Any, text: str, radius_frac: float = 0.06) -> tuple[float, float, str, str]:
        """(north, east, ha, va) of the best spot for ``text`` near ``anchor_ne_m``."""
        np = self.np
        lines = text.split("\n")
        w = max(len(t) for t in lines) * 0.0085 * self.span  # metres, for fontsize ~9 on this figure
        h = len(lines) * 0.028 * self.span
        a = np.asarray(anchor_ne_m, dtype=float)
        corners = np.array([[dn, de] for dn in (-0.5, 0.0, 0.5) for de in (-0.5, 0.0, 0.5)]) * (h, w)
        best: tuple[float, Any, Any, Any] | None = None
        for r in (radius_frac, 1.8 * radius_frac):
            for ang in np.radians(np.arange(0, 360, 30)):
                d = np.array([np.sin(ang), np.cos(ang)])  # (north, east)
                spot = a + r * self.span * d
                # The text grows away from its anchor: by half its width sideways, half its height up or down.
                box_c = spot + np.array([h / 2 * np.sign(d[0]) if abs(d[0]) > 0.3 else 0.0,
                                         w / 2 * np.sign(d[1]) if abs(d[1]) > 0.3 else 0.0])
                samples = box_c + corners
                gap = float("inf")
                if len(self.obstacles):
                    diff = samples[:, None, :] - self.obstacles[None]
                    gap = float(np.sqrt(np.min(np.sum(diff * diff, axis=-1))))
                score = gap - 0.2 * r * self.span  # prefer near spots among equally clear ones
                if best is None or score > best[0]:
                    best = (score, spot, d, samples)
        assert best is not None
        _, spot, d, samples = best
        self.obstacles = np.vstack([self.obstacles, samples])
        ha = "left" if d[1] > 0.3 else "right" if d[1] < -0.3 else "center"
        va = "bottom" if d[0] > 0.3 else "top" if d[0] < -0.3 else "center"
        return float(spot[0]), float(spot[1]), ha, va


def plot_map(mission: Mission, out: str | Path, seed: int | None = None) -> None:
    """Write a north-up PNG map: east on x, north on y, equal aspect, metres.

    Guide paths are dashed in the colour of the formation that flies them, with arrows
    for the direction of travel; spawn discs show the drawn start positions; the trigger
    points of trigger-driven events (splits, merges, joins) are stars labelled with the
    event's name, probability and destination.
    """
    import numpy as np
    from matplotlib.figure import Figure  # no pyplot: no global state, Agg canvas
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle

    rm = resolve(mission, seed)
    fig = Figure(figsize=(9, 10), dpi=110, layout="constrained")
    ax = fig.add_subplot()
    colours = [f"C{k % 10}" for k in range(len(mission.formations))]
    path_colours = _path_colours(mission)
    every_tp = np.vstack([p.trigger_points_ne_m for p in rm.paths])
    extent = float(np.ptp(every_tp, axis=0).max()) or 1.0
    ends = 0
    for k, path in enumerate(rm.paths):
        c = path_colours[k]
        wp = path.waypoints_ne_m
        line = wp[[*range(len(wp)), 0]] if path.loop else wp
        ax.plot(line[:, 1], line[:, 0], "--", color=c, lw=1.4, label="guide path" if k == 0 else None)
        tp = path.trigger_points_ne_m
        ax.plot(tp[:, 1], tp[:, 0], ".", color=c, ms=2.5, alpha=0.6,
                label="trigger points" if k == 0 else None)
        # Direction of travel: an arrow about every sixth of the map's size, at least two per path.
        n_arrows = max(2, round(path.length_m / (extent / 6)))
        for j in np.linspace(0, path.n_points - 1, n_arrows + 2)[1:-1].astype(int):
            a, b = tp[j], tp[(j + 1) % path.n_points]
            ax.annotate("", xy=(b[1], b[0]), xytext=(a[1], a[0]),
                        arrowprops={"arrowstyle": "-|>", "color": c, "lw": 1.2, "mutation_scale": 16})
        ax.plot(wp[0, 1], wp[0, 0], "^", color="green", ms=10, mec="k", mew=0.4,
                label="path start" if k == 0 else None)
        if not path.loop:  # a closed track has no end
            ax.plot(wp[-1, 1], wp[-1, 0], "s", color="red", ms=8, mec="k", mew=0.4,
                    label="path end" if not ends else None)
            ends += 1
    arr = rm.arrays()
    handles = []
    for fi, f in enumerate(mission.formations):
        c = colours[fi]
        rows = arr["formation"] == fi
        n = int(rows.sum())
        sp = f.spawn
        if n == 0:  # the destination of splits: no start area
            handles.append(Line2D([], [], color=c, lw=2, label=f"{f.name}: empty at start, filled by events"))
            continue
        cn, ce = sp.center_ne_m
        ax.add_patch(Circle((ce, cn), sp.radius_m, color=c, alpha=0.15, lw=0))
        ax.add_patch(Circle((ce, cn), sp.radius_m, fill=False, ec=c, lw=1))
        pos = arr["pos_ne_m"][rows]
        ax.plot(pos[:, 1], pos[:, 0], "o", color=c, ms=3)
        joining = (f", one every {sp.join_interval_s:g} s from t = {sp.start_s:g} s" if sp.join_interval_s
                   else f", from t = {sp.start_s:g} s" if sp.start_s else "")
        handles.append(Line2D([], [], color=c, marker="o", ms=4, lw=2,
                              label=f"{f.name}: {_plural(n, 'vehicle')} at {f.altitude_m:g} m{joining}"))
        ax.annotate(f.name + (" (joining)" if sp.join_interval_s else ""), (ce, cn + sp.radius_m),
                    xytext=(0, 4), textcoords="offset points", ha="center", va="bottom", color=c, fontsize=11,
                    weight="bold")
    obstacles = [every_tp, arr["pos_ne_m"]]
    for f in mission.formations:
        if f.spawn.radius_m > 0:
            ring = np.radians(np.arange(0, 360, 30))
            obstacles.append(np.asarray(f.spawn.center_ne_m) + f.spawn.radius_m * np.stack(
                [np.sin(ring), np.cos(ring)], axis=1))
    placer = _LabelPlacer(np.vstack(obstacles), extent)
    first = True
    for k, e in enumerate(mission.events):
        if e.when is None:
            continue
        path = rm.paths[mission.path_index(e.when.guide_path)]
        n, east = path.trigger_points_ne_m[e.when.trigger_index]
        ax.plot(east, n, "*", color="darkorange", ms=16, mec="k", mew=0.6, zorder=5,
                label="event trigger point" if first else None)
        ln, le, ha, va = placer.place((n, east), _event_label(e, k))
        ax.update_datalim([(le, ln)])
        ax.annotate(_event_label(e, k), (east, n), xytext=(le, ln), textcoords="data", color="saddlebrown",
                    fontsize=8.5, zorder=6, ha=ha, va=va,
                    arrowprops={"arrowstyle": "-", "color": "darkorange", "lw": 0.8, "shrinkB": 6},
                    bbox={"boxstyle": "round,pad=0.2", "fc": "white", "ec": "darkorange", "alpha": 0.9})
        first = False
    for k, (spec, path) in enumerate(zip(mission.guide_paths, rm.paths, strict=True)):
        text = spec.name + (" (loop)" if path.loop else "")
        anchor = path.trigger_points_ne_m[int(0.3 * (path.n_points - 1))]
        ln, le, ha, va = placer.place(anchor, text, radius_frac=0.025)
        ax.update_datalim([(le, ln)])  # keep every label inside the axes
        ax.annotate(text, (le, ln), color=path_colours[k], fontsize=9, style="italic", ha=ha, va=va,
                    bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.7})
    timed = sum(e.at_s is not None for e in mission.events)
    ax.autoscale_view()
    ax.set_aspect("equal", adjustable="datalim")
    ax.margins(0.08)
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.grid(True, lw=0.4, alpha=0.5)
    n_veh = len(rm.vehicles)
    ax.set_title(f"{mission.name}: {_plural(len(mission.formations), 'formation')}, "
                 f"{_plural(n_veh, 'vehicle')}, {_plural(len(mission.guide_paths), 'guide path')}"
                 + (f", {_plural(timed, 'timed event')} (not shown)" if timed else "")
                 + f"\norigin {mission.origin.lat_deg:.5f}, {mission.origin.lon_deg:.5f}; north up; "
                 f"arrows: direction of travel; spawn drawn with seed {rm.seed}", fontsize=11)
    h, _ = ax.get_legend_handles_labels()
    # Below the map, so it never hides a path end or a spawn disc.
    fig.legend(handles=[*h, *handles], loc="outside lower center", ncols=3, fontsize=8, frameon=False)
    fig.savefig(out, format="png")


def _write_plan(plan: dict[str, Any], out_path: Path, paths: list[str], firmware: str, out: TextIO) -> None:
    out_path.write_text(json.dumps(plan, indent=4, allow_nan=False) + "\n", encoding="utf-8")
    items = plan["mission"]["items"]
    what = f"guide {'path' if len(paths) == 1 else 'paths'} {', '.join(repr(p) for p in paths)}"
    print(f"{out_path}: written (takeoff and {_plural(len(items) - 1, 'waypoint')} of {what} at "
          f"{items[0]['Altitude']:g} m, firmware {firmware})", file=out)


def export_plans(mission: Mission, output: str | Path, *, path: str | None = None, firmware: str = "px4",
                 alt_m: float | None = None, source: str = "", out: TextIO) -> None:
    """``export-plan``: with ``path``, that guide path as the plan file ``output``; without, one plan per
    formation, ``output/FORMATION.plan`` (the directory is made if needed). One line per file on ``out``,
    and one for each guide path that no plan holds because no formation flies it."""
    if path is not None:
        _write_plan(export_plan(mission, path, firmware=firmware, alt_m=alt_m, source=source), Path(output),
                    [path], firmware, out)
        return
    if alt_m is not None:
        raise MissionError(["--alt needs --path: a formation's plan flies at the formation's altitude"])
    plans = formation_plans(mission, firmware=firmware)
    folder = Path(output)
    folder.mkdir(parents=True, exist_ok=True)
    route = routes(mission)
    for name, plan in plans.items():
        _write_plan(plan, folder / f"{name}.plan", route[name], firmware, out)
    flown = {p for r in route.values() for p in r}
    for spec in mission.guide_paths:
        if spec.name not in flown:
            print(f"guide path {spec.name!r}: no formation flies it, so no plan holds it "
                  f"(export it alone with --path {spec.name} --alt M)", file=out)


def schema_text() -> str:
    """The mission file's JSON Schema, as committed in ``mission_files/mission.schema.json``."""
    schema = Mission.model_json_schema()
    head = {key: schema.pop(key) for key in ("$schema", "$id")}  # first, as JSON Schema files write them
    return json.dumps(head | schema, indent=2, ensure_ascii=False) + "\n"


def examples(out: str | None, force: bool = False) -> str:
    """``fcs-mission examples``: the shipped files (``out`` None), or copy them into ``out``."""
    if out is None:
        names = "".join(f"  {f.as_posix()}\n" for f in shipped_files())
        return (f"shipped mission files, experiment definitions and schema ({shipped_dir()}):\n{names}"
                f"copy them out for editing: fcs-mission examples --out DIR\n")
    written = copy_shipped(out, overwrite=force)
    return (f"{out}: copied {_plural(len(written), 'file')}\n"
            f"  fly one:                  fcs-sitl batch {Path(out) / 'example.yaml'}\n"
            f"  run an edited experiment: fcs-sitl experiment {Path(out) / 'experiments' / 'exp1.yaml'}\n")


def _load(path: str, n: int | None) -> Mission:
    mission = load_mission(path)
    return mission if n is None else with_count(mission, n)


def _parser() -> argparse.ArgumentParser:
    p = Parser(prog="fcs-mission", description="Check, describe and map mission files, print their JSON "
                                               "Schema, and export guide paths for QGroundControl.")
    add_version(p, "fcs-mission")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    v = sub.add_parser("validate", help="check mission files; one line per problem",
                       description="Check mission files: FILE: ok, or one line per problem (exit 1).")
    v.add_argument("files", nargs="+", metavar="FILE")
    for name, text in (("show", "describe a mission"), ("plot", "draw a north-up PNG map")):
        c = sub.add_parser(name, help=text, description=text[0].upper() + text[1:] + ".")
        c.add_argument("file", metavar="FILE")
        c.add_argument("--n", type=int_in(1, MAX_VEHICLES), default=None, metavar="N",
                       help="vehicles in every formation that gives a count (default: the mission's counts)")
        c.add_argument("--seed", type=seed, default=None, metavar="S",
                       help="seed of the draws (default: the mission's sim.seed)")
        if name == "plot":
            add_out(c, "output PNG file", metavar="PNG", type=out_file, required=True, aliases=["--output"])
    e = sub.add_parser("export-plan", help="write QGroundControl plan files: one per formation, or one path",
                       description="Write QGroundControl plan files (.plan): one per formation, flying its "
                                   "route, into the directory -o names; or, with --path, one guide path.")
    e.add_argument("file", metavar="FILE")
    e.add_argument("--path", metavar="NAME",
                   help="export this guide path only, to the file -o names (default: a plan per formation)")
    # a directory or a file, depending on --path: checked once both are known (_check_plan_out)
    add_out(e, "output directory, FORMATION.plan in it for each formation; with --path, the .plan file",
            metavar="OUT", type=str, required=True, aliases=["--output"])
    e.add_argument("--firmware", choices=sorted(FIRMWARE_TYPES), default="px4",
                   help="firmwareType of the plan")
    e.add_argument("--alt", type=positive_float, default=None, metavar="M",
                   help="waypoint altitude above home [m] (default: the altitude of a formation flying it)")
    s = sub.add_parser("schema", help="print or write the JSON Schema of mission files",
                       description="Print or write the JSON Schema of mission files.")
    add_out(s, "write to FILE (default: standard output)", metavar="FILE", type=json_target,
            aliases=["--output"])
    x = sub.add_parser("examples", help="list the shipped missions and experiment definitions, or copy them",
                       description="The example and experiment missions, the experiment definitions and "
                                   "the mission JSON Schema installed with the package. Without --out: "
                                   "list them. With --out DIR: copy them into DIR, keeping the layout "
                                   "(DIR/experiments/), so the copies can be edited and flown.")
    add_out(x, "copy the shipped files into DIR, created if missing (default: only list them)",
            metavar="DIR", type=str)
    x.add_argument("--force", action="store_true", help="overwrite files that already exist in DIR")
    return p


def _check_plan_out(parser: argparse.ArgumentParser, out: str, path: str | None) -> None:
    """export-plan's -o: a file with --path, else a directory (a usage error otherwise)."""
    try:
        (out_file if path is not None else out_dir)(out)
    except argparse.ArgumentTypeError as exc:
        parser.error(f"export-plan -o: {exc}")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``fcs-mission``; returns the exit code (0 ok, 1 bad input, 2 usage)."""
    parser = _parser()
    try:
        args = parser.parse_args(argv)
        if args.command == "export-plan":
            _check_plan_out(parser, args.out, args.path)
    except SystemExit as exc:  # argparse has printed usage or help
        return exc.code if isinstance(exc.code, int) else 2
    try:
        if args.command == "validate":
            return validate_files(args.files, sys.stdout, sys.stderr)
        if args.command == "show":
            sys.stdout.write(describe(_load(args.file, args.n), args.seed))
        elif args.command == "plot":
            plot_map(_load(args.file, args.n), args.out, args.seed)
            print(f"{args.out}: written")
        elif args.command == "export-plan":
            export_plans(load_mission(args.file), args.out, path=args.path, firmware=args.firmware,
                         alt_m=args.alt, source=args.file, out=sys.stdout)
        elif args.command == "examples":
            sys.stdout.write(examples(args.out, args.force))
        elif args.command == "schema":
            if args.out and args.out != STDOUT:
                Path(args.out).write_text(schema_text(), encoding="utf-8")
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
