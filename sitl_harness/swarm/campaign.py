"""``fcs-sitl campaign``: every fault of the scenario table flown against real companions, scored
against the safety targets, written as JSON, a plot and the Markdown page docs/reliability.md.

One swarm run (:func:`sitl_harness.swarm.run.run_swarm`) per mission and scenario, plus a clean
baseline per mission. Every figure of a row comes from its run: the referee's collision events,
the fault observer's separations, setpoint gaps and times to hover (``settings["faults"]``,
``settings["flight"]``), the companions' CPU and memory from /proc, and the safety invariants'
verdict. A scenario whose fault kind this ``fcs-sitl`` does not know is a skipped row, and a run
that fails is a failed row; neither stops the campaign. The exit status is 1 when a target is
missed or a run failed.
"""

from __future__ import annotations

import json
import logging
import sys
import time
import traceback
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from fcs_companion.cli_args import out_dir, seed
from fcs_companion.mission import load_mission, with_count
from sitl_harness.emulator import personality_by_name
from sitl_harness.radio import NetemConfig
from sitl_harness.records import versions, write_json
from sitl_harness.swarm.cli import sigterm_as_interrupt
from sitl_harness.swarm.faults import FAULT_KINDS, HOVER_MPS, check_faults, parse_fault
from sitl_harness.swarm.run import CONTROLLED_MODE, SwarmOptions, run_swarm

__all__ = ["MISSIONS", "QUICK_MISSIONS", "SCENARIOS", "MissionCase", "Scenario", "check_targets",
           "exit_status", "merge_rows", "register", "row_figures"]

ROOT = Path(__file__).resolve().parents[2]
MAX_GAP_S = 0.5
"""Target: no setpoint gap longer than this under a radio fault or a flood."""

# Target names, checked per row by check_targets.
NO_COLLISION = "no collision"
NO_GAP = f"no setpoint gap over {MAX_GAP_S:g} s"
KILLED_CLEAR = "killed companion's vehicle never closer than Re"
NO_VIOLATION = "no invariant violation"


@dataclass(frozen=True, slots=True)
class Scenario:
    """One row of the table.

    Attributes:
        name: short name (``--only``).
        faults: ``--fault`` texts with ``{v}`` (the hit vehicle), ``{t}`` (the fault time [s]),
            ``{t0}`` (5 s before it), ``{t2}`` (2 s after it), ``{a}`` / ``{b}`` (the two halves of
            the swarm).
        expect: what a PX4 / ArduPilot user expects of it.
        netem: the swarm radio for the whole run (loss, latency, jitter).
        targets: the targets checked besides :data:`NO_VIOLATION` (every row's).
        hover: the hit vehicle is expected to come to a hover (its time to hover is reported).
    """

    name: str
    faults: tuple[str, ...]
    expect: str
    netem: dict[str, float] = field(default_factory=dict)
    targets: tuple[str, ...] = ()
    hover: bool = False


_RADIO = (NO_COLLISION, NO_GAP)
SCENARIOS: tuple[Scenario, ...] = (
    Scenario("baseline", (), "the formations fly their paths without contact, a setpoint every tick", {},
             _RADIO),
    Scenario("kill", ("kill:{v}@{t}",),
             "setpoints stop; PX4 leaves OFFBOARD for POSCTL after COM_OF_LOSS_T (1 s), ArduPilot brakes "
             "after GUID_TIMEOUT (3 s); the vehicle hovers; its neighbours hold while it is silent and "
             "keep clear of it",
             targets=(KILLED_CLEAR,), hover=True),
    Scenario("restart", ("kill:{v}@{t}", "restart:{v}@{t2}"),
             "a crash and systemd's restart 2 s later (RestartSec=2): PX4 has left OFFBOARD, so the new "
             "process waits for the operator and the vehicle hovers in POSCTL; ArduPilot is still in "
             "GUIDED, where the new process holds it and waits for the operator too", hover=True),
    Scenario("mode-override", ("mode-override:{v}=LOITER@{t}",),
             "a ground station's Hold (PX4 AUTO.LOITER) / LOITER wins: the companion stops its setpoints "
             "and never asks for the mode back; the vehicle stops", hover=True),
    Scenario("link-block", ("link-block:{v}@{t}+5s",),
             "5 s without the autopilot link: the autopilot's setpoint-loss failsafe holds the vehicle",
             hover=True),
    Scenario("gps-loss", ("gps-loss:{v}@{t}+5s",),
             "own position invalid for 5 s: the companion brakes to hover on its stale position and "
             "relays nothing", hover=True),
    Scenario("disarm", ("disarm:{v}@{t}",),
             "a forced disarm in flight stops the motors; the companion stops commanding that vehicle "
             "and never re-arms it"),
    Scenario("radio-loss", (), "30 % loss, 200 ms latency, 50 ms jitter on the swarm radio: the "
             "formation flies on, without contact (each report aged by its time on the radio)",
             {"loss": 0.3, "latency_s": 0.2, "jitter_s": 0.05},
             _RADIO),
    Scenario("partition", ("partition:{a}/{b}@{t0}+20s",),
             "the radio split into two halves for 20 s: a vehicle that loses a neighbour brakes and "
             "holds, clear of all it still hears, and flies on once it hears it again", targets=_RADIO),
    Scenario("flood", ("flood:{v}@{t}+10s",),
             "1000 large datagrams/s at one companion's swarm link: it keeps its 10 Hz setpoints",
             targets=_RADIO),
    Scenario("flood-junk", ("flood:{v}=1000xjunk@{t}+10s",),
             "1000 broken frames/s (fd ff, cut headers, bad CRCs) at one companion: counted and dropped, "
             "10 Hz setpoints kept",
             targets=_RADIO),
    Scenario("forge", ("forge:{v}@{t}+10s",),
             "forged and wrong-key frames at one companion: all rejected, genuine peers still heard",
             targets=_RADIO),
    Scenario("gps-jump", ("gps-jump:{v}=1000@{t}+5s",),
             "a peer's reported position jumps 1 km: the others reject the implausible jump",
             targets=(NO_COLLISION,)),
    Scenario("gps-drift", ("gps-drift:{v}=0.5@{t}+20s",),
             "a peer's position drifts at 0.5 m/s: peers cannot tell it from a true move; recorded"),
)
"""The scenario table; the fault kinds this ``fcs-sitl`` does not know make skipped rows."""


@dataclass(frozen=True, slots=True)
class MissionCase:
    """A mission as the campaign flies it.

    Attributes:
        name: short name in the tables.
        title: its heading on the page.
        file: the mission file, relative to the repository.
        count: vehicles per formation (:func:`~fcs_companion.mission.with_count`).
        duration_s: simulated seconds flown after start-up.
        fault_s: when the faults hit [s], where the vehicles are close.
        hit: the sysid the single-vehicle faults hit.
        personality: the emulated autopilot.
        scenarios: names of the scenarios flown (None: all).
    """

    name: str
    title: str
    file: str
    count: int
    duration_s: float
    fault_s: float
    hit: int
    personality: str
    scenarios: tuple[str, ...] | None = None


MISSIONS = (
    MissionCase("exp1", "Experiment 1: straight path, 20 vehicles, PX4", "mission_files/exp1_straight.yaml",
                20, 60.0, 30.0, 10, "px4"),
    MissionCase("exp3", "Experiment 3: paths crossing at 90 degrees, 10 + 10 vehicles, ArduPilot",
                "mission_files/exp3_angle090.yaml", 10, 85.0, 55.0, 3, "ardupilot"),
)
"""The full campaign: faults in Experiment 1 once the formation has formed, in Experiment 3 at
the crossing (the formations meet about 60 s in)."""
QUICK_MISSIONS = (
    MissionCase("exp1-quick", "Experiment 1, CI-sized: 6 vehicles, 16 s, PX4",
                "mission_files/exp1_straight.yaml", 6, 16.0, 6.0, 2, "px4",
                ("baseline", "kill", "radio-loss", "disarm")),
)
"""``--quick``: one short mission and a handful of scenarios (one of a kind maybe unknown)."""


# ---------------------------------------------------------------------------- one row


def _fault_texts(scenario: Scenario, case: MissionCase, sysids: Sequence[int]) -> list[str]:
    half = len(sysids) // 2
    a, b = sysids[:half], sysids[half:]
    fields = {"v": case.hit, "t": f"{case.fault_s:g}s", "t0": f"{case.fault_s - 5:g}s",
              "t2": f"{case.fault_s + 2:g}s",
              "a": f"{a[0]}-{a[-1]}", "b": f"{b[0]}-{b[-1]}"}
    return [f.format(**fields) for f in scenario.faults]


def _unknown_kind(texts: Sequence[str]) -> str | None:
    """Why a scenario is skipped: a fault kind this ``fcs-sitl`` does not know (None: all known)."""
    for text in texts:
        kind = text.partition(":")[0]
        if kind not in FAULT_KINDS:
            return f"fault kind {kind!r} not known to this fcs-sitl (kinds: {', '.join(FAULT_KINDS)})"
    return None


def row_figures(settings: dict[str, Any], collisions: int, hit: Sequence[int], hover: bool) -> dict[str, Any]:
    """A row's measured figures from its run's settings (``faults``, ``flight``, ``invariants``).

    ``hit``: the sysids the faults hit (every vehicle for a radio fault).
    """
    flight = settings["flight"]
    faults = settings["faults"]
    gaps = {int(s): g for s, g in flight["max_setpoint_gap_s"].items()}
    others = [g for s, g in gaps.items() if s not in hit]
    hit_seps = [f["min_separation_of_hit_after_m"] for f in faults
                if f["min_separation_of_hit_after_m"] is not None]
    # From the first fault (a restart's crash), over its hit vehicles.
    hovers = list(faults[0]["time_to_hover_s"].values()) if hover and faults else []
    cpu = list(flight["companion_cpu_s"].values())
    flown = flight["flown_s"]
    return {
        "collisions": collisions,
        "min_separation_m": flight["min_separation_m"],
        "min_separation_of_hit_m": min(hit_seps) if hit_seps else None,
        "max_setpoint_gap_hit_s": max((gaps[s] for s in hit), default=None),
        "max_setpoint_gap_others_s": max(others, default=None),
        "max_setpoint_gap_s": max(gaps.values()),
        # None among them: a hit vehicle that was still moving when its fault ended.
        "time_to_hover_s": (None if None in hovers else max(hovers)) if hovers else None,
        "hover_applies": hover,
        "cpu_s_per_flight_s_mean": round(sum(cpu) / len(cpu) / flown, 4),
        "cpu_s_per_flight_s_max": round(max(cpu) / flown, 4),
        "peak_rss_mb": max(flight["companion_peak_rss_mb"].values()),
        "invariant_violations": settings["invariants"]["violations"],
        "invariant_rules": {r: n for r, n in settings["invariants"]["by_rule"].items() if n},
        "companion_exits": settings["companion_exits"],
        "missed_setpoints": settings["missed_setpoints"],
    }


def check_targets(figures: dict[str, Any], targets: Sequence[str], re_m: float) -> list[dict[str, Any]]:
    """Each target of a row against its figures: target, figure, meets (a missing figure misses)."""
    def check(name: str) -> tuple[Any, bool]:
        if name == NO_COLLISION:
            return figures["collisions"], figures["collisions"] == 0
        if name == NO_GAP:
            gap = figures["max_setpoint_gap_s"]
            return gap, gap is not None and gap <= MAX_GAP_S
        if name == KILLED_CLEAR:
            sep = figures["min_separation_of_hit_m"]
            return sep, sep is not None and sep >= re_m
        if name == NO_VIOLATION:
            return figures["invariant_violations"], figures["invariant_violations"] == 0
        raise ValueError(f"unknown target {name!r}")

    out = []
    for name in (*targets, NO_VIOLATION):
        value, meets = check(name)
        out.append({"target": name, "value": value, "meets": bool(meets)})
    return out


def _fly_row(case: MissionCase, scenario: Scenario, runs: Path, run_seed: int | None) -> dict[str, Any]:
    """One scenario of one mission, flown; a failure is the row's error, never raised."""
    mission = with_count(load_mission(ROOT / case.file), case.count)
    sysids = [s for ids in mission.sysids_by_formation() for s in ids]
    texts = _fault_texts(scenario, case, sysids)
    row: dict[str, Any] = {"mission": case.name, "scenario": scenario.name, "faults": texts,
                           "netem": scenario.netem, "expect": scenario.expect}
    skip = _unknown_kind(texts)
    if skip:
        return {**row, "status": "skipped", "reason": skip}
    folder = runs / case.name / scenario.name
    wall0 = time.monotonic()
    try:
        personality = personality_by_name(case.personality)
        faults = check_faults([parse_fault(t) for t in texts], sysids, case.duration_s, personality.modes,
                              CONTROLLED_MODE[case.personality])
        options = SwarmOptions(personality=case.personality, netem=NetemConfig(**scenario.netem),
                               faults=tuple(faults))
        result = run_swarm(mission, folder, seed=run_seed, duration_s=case.duration_s, options=options,
                           record=False)
        write_json(folder / "result.json", {"settings": result.settings, "metrics": result.metrics.as_dict()})
        radio = bool(scenario.netem) or any(f.kind == "partition" for f in faults)
        hit = sysids if radio else sorted({s for f in faults for s in f.sysids})
        figures = row_figures(result.settings, result.metrics.collisions, hit, scenario.hover)
    except Exception as exc:  # whatever broke one run, the campaign goes on to the next
        return {**row, "status": "failed", "error": f"{type(exc).__name__}: {exc}",
                "traceback": traceback.format_exc(limit=5), "wall_s": round(time.monotonic() - wall0, 1)}
    re_m = float(result.settings["params"]["escape_radius_m"])
    return {**row, "status": "ok", "seed": result.settings["seed"], "hit": hit, "figures": figures,
            "checks": check_targets(figures, scenario.targets, re_m), "re_m": re_m,
            "fault_reports": result.settings["faults"], "run_dir": str(folder),
            "wall_s": round(time.monotonic() - wall0, 1)}


def _verdict(row: dict[str, Any]) -> str:
    if row["status"] != "ok":
        return row["status"]
    return "meets" if all(c["meets"] for c in row["checks"]) else "misses"


def exit_status(rows: Sequence[dict[str, Any]]) -> int:
    """1 when a row missed a target or failed, else 0 (skipped rows count for neither)."""
    return 1 if any(_verdict(r) in ("misses", "failed") for r in rows) else 0


# ---------------------------------------------------------------------------- the campaign


def _selected(cases: Sequence[MissionCase], only: set[str] | None) -> list[tuple[MissionCase, Scenario]]:
    out = []
    for case in cases:
        for sc in SCENARIOS:
            if (case.scenarios is None or sc.name in case.scenarios) and (only is None or sc.name in only):
                out.append((case, sc))
    return out


def run_campaign(cases: Sequence[MissionCase], runs: Path, run_seed: int | None,
                 only: set[str] | None) -> list[dict[str, Any]]:
    """Every selected row, flown one after another, with a line per run on stderr."""
    plan = _selected(cases, only)
    rows = []
    for i, (case, sc) in enumerate(plan, 1):
        print(f"[{i}/{len(plan)}] {case.name} {sc.name}: flying {case.duration_s:g} s ...", file=sys.stderr,
              flush=True)
        row = _fly_row(case, sc, runs, run_seed)
        rows.append(row)
        detail = row.get("reason") or row.get("error") or ", ".join(
            f"{c['target']}: {c['value']} {'ok' if c['meets'] else 'MISSED'}" for c in row["checks"])
        print(f"[{i}/{len(plan)}] {case.name} {sc.name} {' '.join(row['faults'])}: {_verdict(row)} "
              f"({row.get('wall_s', 0):g} s wall) {detail}", file=sys.stderr, flush=True)
    return rows


def merge_rows(old: dict[str, Any], new: dict[str, Any]) -> dict[str, Any]:
    """An ``--only`` campaign's rows in place of the same rows of an earlier campaign of the same kind;
    the earlier settings stay (their command still makes every other row), the re-flown rows are
    listed in ``settings.reflown`` with their own settings."""
    kind = ("quick", "seed")
    if any(old["settings"][k] != new["settings"][k] for k in kind):
        return new
    fresh = {(r["mission"], r["scenario"]): r for r in new["rows"]}
    rows = [fresh.pop((r["mission"], r["scenario"]), r) for r in old["rows"]] + list(fresh.values())
    settings = {**old["settings"], "scenarios": new["settings"]["scenarios"],
                "reflown": [*old["settings"].get("reflown", []), new["settings"]]}
    return {"settings": settings, "rows": rows}


def _cmd_campaign(args: Any) -> int:
    from sitl_harness.emulator.invariants import write_report_at_exit

    write_report_at_exit()
    if not args.verbose:  # the per-run lines on stderr are the progress; the runs' own log is in DIR/runs
        logging.getLogger("sitl_harness").setLevel(logging.WARNING)
    cases = QUICK_MISSIONS if args.quick else MISSIONS
    scratch = Path("runs") / ("campaign-quick" if args.quick else "campaign")
    out = Path(args.out) if args.out else scratch
    json_path = out / "campaign.json"
    if args.page_only:
        payload = json.loads(json_path.read_text(encoding="utf-8"))
    else:
        only = set(args.only.split(",")) if args.only else None
        unknown = sorted((only or set()) - {s.name for s in SCENARIOS})
        if unknown:
            print(f"fcs-sitl campaign: no scenario {', '.join(unknown)} (scenarios: "
                  f"{', '.join(s.name for s in SCENARIOS)})", file=sys.stderr)
            return 2
        wall0 = time.monotonic()
        with sigterm_as_interrupt():  # a timeout's SIGTERM stops the running swarm's companions too
            rows = run_campaign(cases, Path(args.runs) if args.runs else scratch / "runs", args.seed, only)
        payload = {"settings": {"quick": args.quick, "seed": args.seed, "only": args.only,
                                "missions": [asdict(c) for c in cases],
                                "scenarios": [asdict(s) for s in SCENARIOS],
                                "max_setpoint_gap_s": MAX_GAP_S, "hover_mps": HOVER_MPS,
                                "wall_s": round(time.monotonic() - wall0, 1), "versions": versions()},
                   "rows": rows}
        if only is not None and json_path.is_file():
            payload = merge_rows(json.loads(json_path.read_text(encoding="utf-8")), payload)
        write_json(json_path, payload)
        print(f"wrote {json_path}", file=sys.stderr)
    from sitl_harness.swarm.campaign_page import save_plot, write_page

    plot = save_plot(payload, out / "campaign.png")
    print(f"wrote {plot}", file=sys.stderr)
    default_doc = out / "reliability.md" if args.quick else ROOT / "docs" / "reliability.md"
    doc = Path(args.doc) if args.doc else default_doc
    write_page(payload, doc, json_path, plot, ROOT)
    print(f"wrote {doc}", file=sys.stderr)
    return exit_status(payload["rows"])


def register(sub: Any) -> None:
    """Add ``fcs-sitl campaign``."""
    p = sub.add_parser("campaign", help="fly every fault scenario and check the safety targets",
                       description="Fly the fault campaign (one swarm run per mission and scenario, real "
                                   "companions), check the safety targets per run and write campaign.json, "
                                   "a plot and a Markdown page. Exit status 1 when a target is missed or a "
                                   "run failed.")
    p.add_argument("--quick", action="store_true", help="a CI-sized campaign: one short mission, 4 scenarios")
    p.add_argument("--out", type=out_dir, metavar="DIR",
                   help="campaign.json and campaign.png (default: runs/campaign or runs/campaign-quick)")
    p.add_argument("--runs", type=out_dir, metavar="DIR",
                   help="each run's logs, telemetry logs and result.json (default: runs/campaign/runs or "
                        "runs/campaign-quick/runs)")
    p.add_argument("--doc", metavar="FILE",
                   help="the Markdown page (default: docs/reliability.md; with --quick DIR/reliability.md)")
    p.add_argument("--seed", type=seed, metavar="S",
                   help="seed of every run (default: the missions' sim.seed)")
    p.add_argument("--only", metavar="NAME,...",
                   help=f"only these scenarios, of {', '.join(s.name for s in SCENARIOS)}; they replace "
                        "the same rows of an existing DIR/campaign.json of the same kind and seed "
                        "(default: all)")
    p.add_argument("--page-only", action="store_true",
                   help="fly nothing: rewrite the plot and the page from DIR/campaign.json")
    p.set_defaults(func=_cmd_campaign)
