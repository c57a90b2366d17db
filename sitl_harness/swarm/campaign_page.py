"""The fault campaign's summary plot and its generated Markdown page (docs/reliability.md), both
from campaign.json, with the load and fuzzing results committed next to it
(docs/results/campaign/load.json, docs/results/fuzz/*.json) when they are there."""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["save_plot", "write_page"]

_VERDICT_COLOUR = {"meets": "tab:green", "misses": "tab:red", "failed": "black", "skipped": "lightgrey"}


def _verdict(row: dict[str, Any]) -> str:
    if row["status"] != "ok":
        return str(row["status"])
    return "meets" if all(c["meets"] for c in row["checks"]) else "misses"


def _missions(payload: dict[str, Any]) -> list[tuple[dict[str, Any], list[dict[str, Any]]]]:
    return [(case, [r for r in payload["rows"] if r["mission"] == case["name"]])
            for case in payload["settings"]["missions"]]


def _heights(values: list[float | None]) -> list[float]:
    return [0.0 if v is None else v for v in values]


def save_plot(payload: dict[str, Any], png: Path) -> Path:
    """Per mission, the minimum separation (all and hit vehicles, Re marked) and the longest
    setpoint gap of the hit and the other vehicles (0.5 s marked), one bar group per run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    missions = _missions(payload)
    fig, axes = plt.subplots(len(missions), 2, figsize=(13, 3.6 * len(missions)), squeeze=False)
    for (case, rows), (ax_sep, ax_gap) in zip(missions, axes, strict=True):
        flown = [r for r in rows if r["status"] == "ok"]
        names = [r["scenario"] for r in flown]
        x = range(len(flown))
        colours = [_VERDICT_COLOUR[_verdict(r)] for r in flown]
        sep = [r["figures"]["min_separation_m"] for r in flown]
        sep_hit = [r["figures"]["min_separation_of_hit_m"] for r in flown]
        bars = [ax_sep.bar([i - 0.2 for i in x], _heights(sep), 0.4, color=colours, label="any two vehicles"),
                ax_sep.bar([i + 0.2 for i in x], _heights(sep_hit), 0.4, color=colours, alpha=0.45,
                           hatch="//", label="hit vehicle, after the fault")]
        re_m = next((r["re_m"] for r in flown), None)
        if re_m is not None:
            ax_sep.axhline(re_m, color="crimson", ls="--", lw=1, label=f"Re = {re_m:g} m")
        ax_sep.set_ylabel("minimum separation [m]")
        gap_hit = [r["figures"]["max_setpoint_gap_hit_s"] for r in flown]
        gap_other = [r["figures"]["max_setpoint_gap_others_s"] for r in flown]
        bars += [ax_gap.bar([i - 0.2 for i in x], _heights(gap_hit), 0.4, color=colours, alpha=0.45,
                            hatch="//", label="hit vehicles"),
                 ax_gap.bar([i + 0.2 for i in x], _heights(gap_other), 0.4, color=colours,
                            label="the others")]
        for ax, b, values in zip((ax_sep, ax_sep, ax_gap, ax_gap), bars, (sep, sep_hit, gap_hit, gap_other),
                                 strict=True):
            # The figures themselves (a zero gap has no bar to see); none where there is no such figure.
            ax.bar_label(b, labels=["" if v is None else f"{v:.1f}" for v in values], fontsize=6)
        ax_gap.axhline(payload["settings"]["max_setpoint_gap_s"], color="crimson", ls="--", lw=1,
                       label=f"{payload['settings']['max_setpoint_gap_s']:g} s")
        ax_gap.set_yscale("symlog", linthresh=1.0)
        ax_gap.set_ylabel("longest setpoint gap [s]")
        for ax in (ax_sep, ax_gap):
            ax.set_xticks(list(x), names, rotation=30, ha="right", fontsize=8)
            ax.set_title(case["title"], fontsize=9)
            ax.legend(fontsize=7)
    fig.suptitle("green: the run meets its targets, red: it misses one", fontsize=9)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    try:
        fig.savefig(png, dpi=110)
    finally:
        plt.close(fig)
    return png


# ---------------------------------------------------------------------------- the page


def _num(x: Any, fmt: str = "{:.2f}") -> str:
    return "–" if x is None else fmt.format(x)


def _hover(f: dict[str, Any]) -> str:
    if not f["hover_applies"]:
        return "n/a"
    return "still moving" if f["time_to_hover_s"] is None else f"{f['time_to_hover_s']:.1f}"


def _row_line(r: dict[str, Any]) -> str:
    faults = "<br>".join(f"`{t}`" for t in r["faults"])
    if r["netem"]:
        faults += "netem " + ", ".join(f"{k} {v:g}" for k, v in r["netem"].items())
    head = f"| **{r['scenario']}** {faults or '(no fault)'} | {r['expect']} "
    if r["status"] == "skipped":
        return head + f"| skipped: {r['reason']} ||||||| skipped |"
    if r["status"] == "failed":
        return head + f"| run failed: {r['error']} ||||||| **failed** |"
    f = r["figures"]
    missed = [c["target"] for c in r["checks"] if not c["meets"]]
    verdict = "meets" if not missed else "**misses**: " + ", ".join(missed)
    sep = f"{_num(f['min_separation_m'])} / {_num(f['min_separation_of_hit_m'])}"
    gap = f"{_num(f['max_setpoint_gap_hit_s'], '{:.1f}')} / {_num(f['max_setpoint_gap_others_s'], '{:.1f}')}"
    return (head + f"| {f['collisions']} | {sep} | {gap} "
            f"| {_hover(f)} | {f['cpu_s_per_flight_s_mean']:.3f} / {f['cpu_s_per_flight_s_max']:.3f} "
            f"| {f['peak_rss_mb']:.0f} | {f['invariant_violations']} | {verdict} |")


_TABLE_HEAD = ("| Fault | What a PX4 / ArduPilot user expects | Collisions | Min separation all / hit [m] "
               "| Longest setpoint gap hit / others [s] | Time to hover [s] | Companion CPU mean / max "
               "[s per flight s] | Peak RSS [MB] | Invariant violations | Targets |\n"
               "|---|---|---|---|---|---|---|---|---|---|")


def _mission_section(case: dict[str, Any], rows: list[dict[str, Any]]) -> list[str]:
    return [f"## {case['title']}", "",
            f"`{case['file']}`, {case['count']} vehicles per formation, {case['duration_s']:g} s flown "
            f"after start-up (lock-step, emulated {case['personality']}), faults at {case['fault_s']:g} s, "
            f"single-vehicle faults on sysid {case['hit']}.", "", _TABLE_HEAD,
            *(_row_line(r) for r in rows), ""]


def _sent(r: dict[str, Any]) -> str:
    """The junk the fake swarm says it sent (a run written before it said so: not known)."""
    if "junk_sent" not in r:
        return "how many were sent not recorded"
    return f"{r['junk_sent']:,} sent ({r['junk_sent_hz']:,.0f}/s)"


def _load_section(load: Path, rel: Callable[[Path], str]) -> list[str]:
    data = json.loads(load.read_text(encoding="utf-8")) if load.is_file() else None
    # bench-daemon runs unsigned unless --signed (a run written before that option was unsigned)
    signed = bool(data and data["settings"].get("signed", False))
    kind, flag = ("signed", " --signed") if signed else ("unsigned (`--unsigned`, the fast path)", "")
    out = ["## Load", "",
           f"One companion with 250 peers at 10 Hz, {kind}, and 10,000 junk datagrams a second on its "
           "swarm link, on the wall clock for 10 minutes:", "",
           "```sh", f"fcs-sitl bench-daemon --peers 250 --duration 600 --junk 10000{flag} --json {rel(load)}",
           "```", ""]
    if data is None:
        return [*out, f"Not measured yet: {rel(load)} is missing.", ""]
    v = data["settings"]["versions"]
    out += [f"Measured on {v['platform']} ({data['settings']['cpu_count']} CPUs), fcs-companion "
            f"{v['fcs_companion']}, Python {v['python']}.", ""]
    for r in data["results"]:
        growth = r["rss_end_mb"] - r["rss_start_mb"]
        out += ["| Figure | Value |", "|---|---|",
                f"| window | {r['duration_s']:.0f} s, {r['peers']} peers, "
                f"{r['junk_hz']:,.0f} junk datagrams/s asked, {_sent(r)} "
                f"({r['swarm_bad_data']:,} counted as bad data) |",
                f"| tick lateness p50 / p99 / max | {r['tick_lateness_p50_ms']:g} / "
                f"{r['tick_lateness_p99_ms']:g} / "
                f"{r['tick_lateness_max_ms']:g} ms |",
                f"| setpoint rate | {r['setpoint_rate_hz']:.2f} Hz ({r['setpoints']:,} setpoints) |",
                f"| companion CPU | {r['cpu_s']:.1f} s, {r['cpu_pct_one_core']:.1f} % of one core |",
                f"| resident memory start → end | {r['rss_start_mb']:.1f} → {r['rss_end_mb']:.1f} MB "
                f"({growth:+.1f} MB) |",
                f"| peers accepted / rejected, tick errors | {r['peers_accepted']:,} / "
                f"{r['peers_rejected']:,}, "
                f"{r['tick_errors']} |",
                f"| machine busy (all CPUs) | {r['machine_busy_pct']:.0f} % |", ""]
    return out


def _fuzz_section(fuzz: Path, rel: Callable[[Path], str]) -> list[str]:
    out = ["## Fuzzing", "", "Random and hostile MAVLink into one live companion (docs/mavlink.md, "
           "\"Fuzzing\"):", "", "```sh"]
    found = sorted(fuzz.glob("*.json")) if fuzz.is_dir() else []
    runs = [(p, json.loads(p.read_text(encoding="utf-8"))) for p in found]
    for p, d in runs:
        s = d["settings"]
        unsigned = "" if s["signed"] else " --unsigned"
        out.append(f"fcs-sitl fuzz --inputs {s['inputs']}{unsigned} --seed {s['seed']} "
                   f"--json {rel(p)}")
    out += ["```", ""]
    if not runs:
        return [*out, f"Not measured yet: no JSON in {rel(fuzz)}.", ""]
    out += ["| Run | Inputs (swarm + line noise) | Crashes, caught errors, hangs | Non-finite FCM calls "
            "| Genuine peers fresh | RSS start → end [MB] | Service p99 / max [ms] |",
            "|---|---|---|---|---|---|---|"]
    for p, d in runs:
        r, s = d["results"], d["settings"]
        out.append(f"| {p.stem} (seed {s['seed']}) | {r['inputs']:,} + {r['line_noise']:,} "
                   f"| {len(r['crashes'])}, "
                   f"{r['caught_errors']}, {len(r['hangs'])} | {len(r['nonfinite'])} of {r['fcm_calls']:,} "
                   f"| {r['genuine_fresh_pct']:g} % | {r['rss_start_mb']:.0f} → {r['rss_end_mb']:.0f} "
                   f"| {r['service_p99_ms']:.1f} / {r['service_max_ms']:.0f} |")
    return [*out, ""]


def write_page(payload: dict[str, Any], doc: Path, json_path: Path, plot: Path, root: Path) -> None:
    """The Markdown page: one table per mission, the targets, the load and fuzzing results, how to
    rerun; paths relative to the repository."""
    def rel(p: Path) -> str:
        try:
            return str(Path(os.path.abspath(p)).relative_to(root))
        except ValueError:
            return str(p)

    s = payload["settings"]
    rows = payload["rows"]
    verdicts = [_verdict(r) for r in rows]
    counts = ", ".join(f"{verdicts.count(v)} {v}" for v in ("meets", "misses", "failed", "skipped"))
    command = " ".join(["fcs-sitl campaign", *(["--quick"] if s["quick"] else []),
                        f"--out {rel(json_path.parent)}",
                        *([f"--seed {s['seed']}"] if s["seed"] is not None else []),
                        *([f"--only {s['only']}"] if s["only"] else [])])
    seed_text = s["seed"] if s["seed"] is not None else "each mission's own (sim.seed)"
    lines = [
        "# Reliability: the fault campaign", "",
        "<!-- Generated by `fcs-sitl campaign` from the JSON named below; edit the generator "
        "(sitl_harness/swarm/campaign_page.py), not this page. -->", "",
        "Each row below is one swarm run: one real `fcs-companion` process per emulated vehicle, "
        "real MAVLink over loopback UDP, the fault carried out at its time as `fcs-sitl swarm --fault` "
        "does (docs/sitl.md, \"Faults\"). Every figure is measured in that run:", "",
        "- **collisions**: the referee's collision events (a pair of vehicles entering contact);",
        "- **min separation**: the smallest distance between any two vehicles over the flight, and "
        "between a hit vehicle and its nearest neighbour from the fault's start to the end of the run;",
        "- **longest setpoint gap**: the longest time, in simulated seconds, any vehicle went "
        "without a setpoint from its companion, for the hit vehicles and for the others (a radio "
        "fault hits every vehicle); 0 means a setpoint every tick (10 Hz). Setpoints travel on the "
        "autopilot link, so a radio fault shows here only if it upsets the companion's own tick;",
        "- **time to hover**: from the fault until the hit vehicle's speed stays below "
        f"{s['hover_mps']:g} m/s "
        "(while a lasting fault lasts; \"still moving\": it did not);",
        "- **companion CPU**: CPU seconds (user + system, /proc) per simulated flight second, start-up "
        "excluded, mean and maximum over the companions; on the wall clock one flight second is one "
        "second, so this is the share of one core a companion needs;",
        "- **peak RSS**: the largest peak resident memory (VmHWM) of any companion;",
        "- **invariant violations**: what the emulated autopilots saw the companions do against the "
        "safety rules (docs/sitl.md, \"Safety invariants\").", "",
        f"Targets, checked per row: no collision and no setpoint gap over {s['max_setpoint_gap_s']:g} s in "
        "the clean baseline and under every radio fault, flood and forgery; a killed companion's vehicle "
        "never closer than Re (the escape radius) to anyone; no invariant violation in any row. A row "
        "whose fault kind this version does not know is skipped.", "",
        f"Result: {counts}. Seed: {seed_text}; "
        f"fcs-companion {s['versions']['fcs_companion']}, Python {s['versions']['python']}, "
        f"{s['versions']['platform']}; {s['wall_s'] / 60:.0f} min of wall time.", "",
        "```sh", command,
        *(f"{command} --only {r['only']}  # these rows flown again later" for r in s.get("reflown", [])),
        "```", "",
        f"writes `{rel(json_path)}` (every figure, each fault's observer report, settings, versions), "
        f"`{rel(plot)}` and this page. `--only NAME,...` flies some rows; `--page-only` rewrites the page "
        "from the JSON; exit status 1 when a target is missed or a run failed.", "",
        f"![the campaign: separations and setpoint gaps per run]({os.path.relpath(plot, doc.parent)})", "",
    ]
    for case, case_rows in _missions(payload):
        lines += _mission_section(case, case_rows)
    lines += _load_section(root / "docs" / "results" / "campaign" / "load.json", rel)
    lines += _fuzz_section(root / "docs" / "results" / "fuzz", rel)
    doc.parent.mkdir(parents=True, exist_ok=True)
    doc.write_text("\n".join(lines).rstrip() + "\n", encoding="utf-8")
