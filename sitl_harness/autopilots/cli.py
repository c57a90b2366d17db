"""``fcs-sitl autopilots``: fly real companions against the real ArduCopter SITL and PX4 SIH and
against the emulated personalities, and write the figures side by side (results.json, PNG plots, a
Markdown page)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from fcs_companion.cli_args import positive_float, seed
from sitl_harness.autopilots.figures import batch_reference, flight_figures
from sitl_harness.autopilots.flight import FlightSettings, fly
from sitl_harness.autopilots.instances import (
    TARGETS,
    AutopilotNotFoundError,
    InstanceError,
    find_arducopter,
    find_px4,
)
from sitl_harness.autopilots.operator import OperatorError
from sitl_harness.autopilots.report import AUTOPILOTS, Outcome, plot_pair, write_page, write_results

__all__ = ["register", "run_autopilots"]

_ORDER = ("arducopter-sitl", "emulated-ardupilot", "px4-sih", "emulated-px4")


def _targets(text: str) -> list[str]:
    names = [t.strip() for t in text.split(",") if t.strip()]
    bad = [t for t in names if t not in TARGETS]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"{','.join(bad) or text!r}: choose from {', '.join(_ORDER)}")
    return names


def _counts(text: str) -> list[int]:
    try:
        counts = sorted({int(x) for x in text.split(",")})
    except ValueError:
        counts = []
    if not counts or not all(1 <= c <= 5 for c in counts):
        raise argparse.ArgumentTypeError(f"{text!r}: vehicle counts 1..5, comma-separated")
    return counts


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "autopilots", help="fly companions against real ArduCopter SITL / PX4 SIH and the emulator",
        description="Fly real fcs-companion processes against the real ArduCopter SITL and PX4 SIH at 1x and "
                    "against the emulated personalities (a straight guide path, with 1 and with 3 vehicles, "
                    "taken off by the operator while the companions run), and write the figures side by "
                    "side: "
                    "results.json, one PNG per autopilot and vehicle count, and a Markdown page.")
    p.add_argument("--arducopter", metavar="PATH", default=None,
                   help="the arducopter SITL binary (default: $ARDUCOPTER_SITL)")
    p.add_argument("--px4", metavar="PATH", default=None,
                   help="the px4_sitl_default build folder with bin/px4 and etc/ (default: $PX4_SITL)")
    p.add_argument("--targets", type=_targets, default=list(_ORDER), metavar="T[,T...]",
                   help=f"what to fly against (default: all of {', '.join(_ORDER)})")
    p.add_argument("--vehicles", type=_counts, default=[1, 3], metavar="N[,N...]",
                   help="vehicle counts, one flight each (default: 1,3)")
    p.add_argument("--path-length", type=positive_float, default=300.0, metavar="M",
                   help="length of the straight guide path [m] (default 300)")
    p.add_argument("--seed", type=seed, default=1, help="the mission's and the companions' seed")
    p.add_argument("-o", "--out", type=Path, default=Path("runs/autopilots"), metavar="DIR",
                   help="results.json and the plots (default: runs/autopilots)")
    p.add_argument("--logs", type=Path, default=None, metavar="DIR",
                   help="each flight's autopilot consoles and companion logs (default: OUT/flights)")
    p.add_argument("--doc", type=Path, default=None, metavar="FILE",
                   help="the Markdown page (default: DIR/real-autopilots.md)")
    p.set_defaults(func=run_autopilots)


def _binaries(args: argparse.Namespace, targets: list[str]) -> tuple[dict[str, Any], dict[str, str]]:
    """The real binaries the targets need (``skip`` reasons for those not found)."""
    found: dict[str, Any] = {}
    skip: dict[str, str] = {}
    if "arducopter-sitl" in targets:
        try:
            found["arducopter"] = find_arducopter(args.arducopter)
        except AutopilotNotFoundError as exc:
            skip["arducopter-sitl"] = str(exc)
    if "px4-sih" in targets:
        try:
            found["px4"] = find_px4(args.px4)
        except AutopilotNotFoundError as exc:
            skip["px4-sih"] = str(exc)
    return found, skip


def _say(label: str, start: float) -> Any:
    def say(text: str) -> None:
        print(f"[{time.monotonic() - start:6.0f} s] {label}: {text}", file=sys.stderr, flush=True)
    return say


def _fly_one(name: str, n: int, settings: FlightSettings, logs: Path, found: dict[str, Any],
             say: Any) -> Outcome:
    try:
        rec = fly(TARGETS[name], n, settings, logs / f"{name}-{n}",
                  arducopter=found.get("arducopter"), px4=found.get("px4"), say=say)
    except (InstanceError, OperatorError, OSError) as exc:
        say(f"could not be flown: {exc}")
        return Outcome(name, n, skipped=f"could not be flown: {exc}")
    ref = batch_reference(rec)
    figures = flight_figures(rec, ref)
    misses = [f.name for f in figures if f.ok is False]
    say("all targets met" if not misses else f"misses: {', '.join(misses)}")
    return Outcome(name, n, rec, figures, ref)


def run_autopilots(args: argparse.Namespace) -> int:
    settings = FlightSettings(path_length_m=args.path_length, seed=args.seed)
    targets = [t for t in _ORDER if t in args.targets]
    found, skip = _binaries(args, targets)
    out: Path = args.out
    doc: Path = args.doc or out / "real-autopilots.md"
    start = time.monotonic()
    flights = [(t, n) for n in args.vehicles for t in targets]
    outcomes: list[Outcome] = []
    for i, (name, n) in enumerate(flights, 1):
        say = _say(f"flight {i}/{len(flights)} {name} x{n}", start)
        if name in skip:
            say(f"skipped: {skip[name]}")
            outcomes.append(Outcome(name, n, skipped=skip[name]))
            continue
        outcomes.append(_fly_one(name, n, settings, args.logs or out / "flights", found, say))
    plots = {}
    for personality, (label, real_name, emu_name) in AUTOPILOTS.items():
        for n in args.vehicles:
            pair = [o for o in outcomes
                    if o.n == n and o.target in (real_name, emu_name) and o.record is not None]
            if pair:
                plots[(personality, n)] = out / f"{personality}-{n}.png"
                plot_pair(plots[(personality, n)],
                          f"{label}, {n} vehicle(s): real (solid), emulated (dashed)", pair, settings)
    # What the real autopilots say they are (their AUTOPILOT_VERSION), not where they were found.
    autopilots = {o.target: o.record.autopilot_version or "version not reported" for o in outcomes
                  if o.record is not None and o.record.real}
    write_results(out / "results.json", outcomes, settings, autopilots)
    write_page(doc, outcomes, settings, plots, autopilots,
               "fcs-sitl autopilots --arducopter PATH/arducopter --px4 PATH/build/px4_sitl_default "
               f"--seed {settings.seed} --out DIR")
    misses = sum(1 for o in outcomes for f in (o.figures or []) if f.ok is False)
    print(f"{len(outcomes)} flight(s), {misses} figure(s) missing their target; page {doc}, results "
          f"{out / 'results.json'}", file=sys.stderr)
    return 0
