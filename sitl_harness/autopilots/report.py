"""What ``fcs-sitl autopilots`` writes: results.json (settings, seed, versions, every figure), one
PNG per autopilot and vehicle count (tracks; speed and altitude against time, real beside emulated
and the batch engine) and the Markdown page with the figures side by side."""

from __future__ import annotations

import os
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from sitl_harness.autopilots.figures import BatchReference, Figure
from sitl_harness.autopilots.flight import FlightRecord, FlightSettings, record_payload
from sitl_harness.records import versions, write_json

__all__ = ["Outcome", "plot_pair", "write_page", "write_results"]

AUTOPILOTS = {"ardupilot": ("ArduCopter", "arducopter-sitl", "emulated-ardupilot"),
              "px4": ("PX4", "px4-sih", "emulated-px4")}


class Outcome:
    """One flight (or why it was not flown) with its figures and batch reference."""

    def __init__(self, target: str, n: int, record: FlightRecord | None = None,
                 figures: list[Figure] | None = None, ref: BatchReference | None = None,
                 skipped: str | None = None) -> None:
        self.target, self.n, self.record = target, n, record
        self.figures, self.ref, self.skipped = figures, ref, skipped

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"target": self.target, "n_vehicles": self.n}
        if self.skipped is not None:
            out["skipped"] = self.skipped
        if self.record is not None:
            out.update(record_payload(self.record))
        if self.figures is not None:
            out["figures"] = [f.as_dict() for f in self.figures]
        return out


def write_results(path: Path, outcomes: list[Outcome], settings: FlightSettings,
                  autopilots: dict[str, str]) -> None:
    write_json(path, {"command": "fcs-sitl autopilots", "settings": asdict(settings), "seed": settings.seed,
                      "versions": versions(), "autopilots": autopilots,
                      "flights": [o.as_dict() for o in outcomes]})


# ---------------------------------------------------------------------- plots
def plot_pair(path: Path, title: str, flights: list[Outcome], settings: FlightSettings) -> None:
    """Tracks, speed and altitude of the flights of one autopilot and vehicle count (real solid,
    emulated dashed, batch engine dotted); time from each vehicle's first NAVIGATE."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_track, ax_speed, ax_alt) = plt.subplots(1, 3, figsize=(15, 5))
    ax_track.plot([0, 0], [0, settings.path_length_m], color="0.7", lw=6, alpha=0.5, label="guide path")
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    batch_drawn = False
    for o in flights:
        if o.record is None:
            continue
        style = "-" if o.record.real else "--"
        for k, v in enumerate(sorted(o.record.vehicles, key=lambda x: x.sysid)):
            c = colours[k % len(colours)]
            label = f"{o.target} sysid {v.sysid}"
            if len(v.t_s):
                ax_track.plot(v.pos_ne_m[:, 1], v.pos_ne_m[:, 0], style, color=c, lw=1.2, label=label)
                t_nav = v.phase_time("NAVIGATE")
                t = v.t_s - (t_nav if t_nav is not None else 0.0)
                ax_speed.plot(t, np.hypot(*v.vel_ne_mps.T), style, color=c, lw=1.0, label=label)
                ax_alt.plot(t, v.alt_m, style, color=c, lw=1.0, label=label)
                t_fin = v.phase_time("FINISHED")
                if t_fin is not None and t_nav is not None:
                    ax_speed.axvline(t_fin - t_nav, color=c, ls=style, lw=0.5)
            if o.ref is not None and not batch_drawn:
                act = o.ref.active[:, k]
                ax_track.plot(o.ref.pos_ne_m[act, k, 1], o.ref.pos_ne_m[act, k, 0], ":", color="k", lw=1.0,
                              label="batch engine" if k == 0 else None)
        batch_drawn = batch_drawn or o.ref is not None
    ax_track.set(xlabel="east [m]", ylabel="north [m]", title="tracks")
    ax_speed.axhline(settings.vmax_mps * 1.05, color="r", lw=0.6, ls=":", label="Vmax + 5 %")
    ax_speed.set(xlabel="time since NAVIGATE [s]", ylabel="ground speed [m/s]", title="speed")
    for dz in (-1.0, 1.0):
        ax_alt.axhline(settings.altitude_m + dz, color="r", lw=0.6, ls=":")
    ax_alt.set(xlabel="time since NAVIGATE [s]", ylabel="altitude above origin [m]", title="altitude",
               ylim=(settings.altitude_m - 6, settings.altitude_m + 4))
    ax_track.legend(fontsize=7, loc="lower right")
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


# ---------------------------------------------------------------------- the page
def _cell(f: Figure | None) -> str:
    if f is None:
        return "–"
    value = "–" if f.value is None else f"{f.value:g}{' ' + f.unit if f.unit else ''}"
    mark = {True: "meets", False: "**misses**", None: "not measured"}[f.ok]
    return f"{value} ({mark})"


def _by_name(o: Outcome | None) -> dict[str, Figure]:
    return {f.name: f for f in (o.figures or [])} if o is not None else {}


def _table(real: Outcome | None, emulated: Outcome | None) -> list[str]:
    names: list[str] = []
    for o in (real, emulated):
        for fig in (o.figures or []) if o is not None else []:
            if fig.name not in names:
                names.append(fig.name)
    r, e = _by_name(real), _by_name(emulated)
    rows = ["| figure | target | real | emulated | note (real) |", "|---|---|---|---|---|"]
    for name in names:
        f = r.get(name) or e.get(name)
        assert f is not None
        note = r[name].note if name in r else ""
        rows.append(f"| {name} | {f.target} | {_cell(r.get(name))} | {_cell(e.get(name))} | {note} |")
    return rows


def _flown_with(o: Outcome | None) -> str:
    if o is None:
        return "not flown"
    if o.skipped is not None:
        return f"skipped: {o.skipped}"
    assert o.record is not None
    errors = "; ".join(o.record.errors)
    return f"flown in {o.record.wall_s:.0f} s" + (f"; problems: {errors}" if errors else "")


def write_page(path: Path, outcomes: list[Outcome], settings: FlightSettings,
               plots: dict[tuple[str, int], Path], autopilots: dict[str, str], rerun: str) -> None:
    """The Markdown page: per autopilot and vehicle count, the figures of the real autopilot beside
    the emulated personality's, the plot, and how to fly it all again."""
    lines = ["# Real autopilots: the companion against ArduCopter SITL and PX4 SIH", "",
             "Made by `fcs-sitl autopilots`: real `fcs-companion` processes fly a "
             f"{settings.path_length_m:g} m straight guide path north with 1 and with 3 vehicles, against "
             "the real autopilots at 1x and against the emulated personalities, from the ground: the "
             "operator's ground station arms and takes off every vehicle while the companions run "
             "(PX4: NAV_TAKEOFF to MIS_TAKEOFF_ALT; ArduCopter: GUIDED, arm, NAV_TAKEOFF), the companions "
             f"engage, fly the path, finish and {settings.end_action} for {settings.hold_s:g} s.", "",
             f"Mission: formation altitude {settings.altitude_m:g} m, Vmax {settings.vmax_mps:g} m/s, "
             f"Amax {settings.amax_mps2:g} m/s², control rate {settings.rate_hz:g} Hz, Rtp "
             f"{settings.trigger_radius_m:g} m, Re 3 m, escape horizon {settings.escape_horizon_s:g} s "
             f"(at least Vmax / Amax, the escape system's envelope for crowds); the vehicles' homes "
             f"{settings.spacing_m:g} m apart "
             f"east-west across the path's start; seed {settings.seed}. Every figure and setting is in "
             "`results.json` beside the plots.", "",
             "Real autopilots flown (as their AUTOPILOT_VERSION reports them): "
             + ("; ".join(f"{k} {v}" for k, v in autopilots.items()) or "none") + ".", "",
             "## How the figures are measured", "",
             "Times come from each companion's log (its phases), positions and velocities from the "
             "operator's own link to each autopilot at 10 Hz. The figures are the vehicle's: they are "
             "measured on the simulator's true state (ArduCopter SITL's SIM_STATE, PX4 SIH's "
             "HIL_STATE_QUATERNION from its ground-truth topics, the emulator's plant), and where the "
             "autopilot's estimate (GLOBAL_POSITION_INT, which the companion flies on) gives another "
             "value, the note says `estimate ...`. A vehicle hovering still can report a speed its "
             "estimate does not show, and the other way round. *Navigating* is a vehicle's time "
             "from its first NAVIGATE to FINISHED; *engaged* runs from its first NAVIGATE to the end of "
             "the hold. PX4 SIH flying a straight line by itself, with no companion "
             "(`tests/bench/px4_own_flight.py`), misses the altitude on its true state and the stop "
             "after arriving too: its estimated height is off the true one by up to 0.8 m, and its Hold "
             "wanders at 0.3-0.65 m/s (docs/mavlink.md, \"Hold\").", "",
             "| figure | definition |", "|---|---|",
             "| cruise speed | 95th percentile of the ground speed while navigating, the fastest vehicle's |",
             "| mean speed / batch | mean ground speed while navigating, over the vehicles, divided by the "
             "batch engine's for the same mission, each vehicle joining it at rest when and where its "
             "companion engaged |",
             "| cross-track | 1 vehicle: largest lateral distance from the guide path while navigating. 3 "
             "vehicles (the formation weaves by design): the companions' own largest offset across V_ref "
             "from the track V_ref commanded while navigating, logged as each finished; the note gives "
             "the largest lateral distance from the batch engine's track of the same vehicle, from the "
             "same engagement times and positions, which has no target |",
             "| altitude deviation | largest distance from the formation's altitude, from the moment the "
             "engaged vehicle first came within 1 m of it to the end of the hold (the companion may engage "
             "a little below it and finish the climb; the note says how far off it engaged) |",
             "| stop after finishing | from FINISHED until the ground speed stays below 0.3 m/s for the "
             "rest of the hold, the slowest vehicle's |",
             "| separation | smallest horizontal distance between two vehicles over the whole flight "
             "(ground, take-off, path, hold) |",
             "| take-offs aborted | vehicles that never reached 90 % of the formation altitude after the "
             "operator's take-off |", "",
             "Why a formation's cross-track is measured against the companions' own V_ref: with Rs 50 m "
             "three vehicles weave across the path by metres, and the weave is chaotic. A vehicle that "
             "lags its setpoints by a metre meets its neighbours' separation at another moment, and "
             "further on the whole formation weaves another way: the batch engine's track of the same "
             "mission, started at the very engagement times and positions, drifts away from the flown "
             "one by metres to tens of metres on the real autopilots and by about half a metre on the "
             "emulator. "
             "That distance tells how chaotic the formation is, not how well the autopilot flies. "
             "What an autopilot adds is its tracking error: how far the vehicle strays from the track "
             "its own V_ref commands, which the companion measures every tick (its track pull on PX4 "
             "acts on it).", ""]
    index = {(o.target, o.n): o for o in outcomes}
    for personality, (label, real_name, emu_name) in AUTOPILOTS.items():
        ns = sorted({o.n for o in outcomes if o.target in (real_name, emu_name)})
        for n in ns:
            real, emu = index.get((real_name, n)), index.get((emu_name, n))
            lines += [f"## {label}, {n} vehicle{'s' if n > 1 else ''}", "",
                      f"Real ({real_name}): {_flown_with(real)}. "
                      f"Emulated ({emu_name}): {_flown_with(emu)}.", ""]
            lines += _table(real, emu)
            plot = plots.get((personality, n))
            if plot is not None:
                rel = os.path.relpath(plot, path.parent)
                lines += ["", f"![{label}, {n} vehicles: tracks, speed, altitude]({rel})"]
            lines.append("")
    lines += ["## Running it again", "",
              "With ArduCopter SITL and PX4 SIH built as ArduPilot and PX4 document it "
              "(`./waf configure --board sitl && ./waf copter`; `make px4_sitl_default`):", "", "```sh",
              rerun, "```", "",
              "`--arducopter` (or `ARDUCOPTER_SITL`) is the `arducopter` binary, with ArduPilot's "
              "`Tools/autotest/default_params/copter.parm` beside it if it is to be the defaults; `--px4` "
              "(or `PX4_SITL`) is the build folder holding `bin/px4` and `etc/`. A real autopilot that is "
              "not found is skipped and the page says so. Every flight runs at 1x on the wall clock: the "
              "whole set takes about 15 minutes.", ""]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines), encoding="utf-8")
