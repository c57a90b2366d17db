"""Running an experiment: task seeds, task records, resuming, the output files."""

from __future__ import annotations

import csv
import json
import textwrap
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from sitl_harness.experiments import runner as ex
from sitl_harness.experiments.definition import ExperimentError, expand_cells, load_experiment

MISSIONS = Path(__file__).resolve().parents[3] / "mission_files"
PNG = b"\x89PNG\r\n\x1a\n"


# -- seeding ----------------------------------------------------------------------------------------

def test_variants_of_a_point_fly_the_same_draws(tiny: Callable[..., Path]) -> None:
    d = load_experiment(tiny(textwrap.dedent("""\
        variants:
          - {name: full, set: {}}
          - {name: same, set: {fcs.escape_headings: 72}}
        """)))
    tasks = ex.build_tasks(d, expand_cells(d, MISSIONS), 1)
    assert [t.seed for t in tasks[:2]] == [ex.task_seed(7, 0, 0)] * 2
    full, same = (ex.run_task(t) for t in tasks[:2])
    assert full["metrics"] == same["metrics"]  # a variant that changes nothing changes no result


def test_task_seeds_depend_only_on_experiment_cell_and_rep(tiny: Callable[..., Path]) -> None:
    seeds = {(c, k): ex.task_seed(7, c, k) for c in range(20) for k in range(30)}
    assert len(set(seeds.values())) == len(seeds)
    assert all(0 <= s < 2**31 for s in seeds.values())
    assert ex.task_seed(7, 3, 4) == seeds[3, 4] and ex.task_seed(8, 3, 4) != seeds[3, 4]
    d = load_experiment(tiny())
    cells = expand_cells(d, MISSIONS)
    forward = {(t.cell_id, t.rep): t.seed for t in ex.build_tasks(d, cells, 3)}
    backward = {(t.cell_id, t.rep): t.seed for t in ex.build_tasks(d, cells[::-1], 3)}
    assert forward == backward


def test_a_task_record_does_not_depend_on_what_ran_before(tiny: Callable[..., Path]) -> None:
    d = load_experiment(tiny())
    tasks = ex.build_tasks(d, expand_cells(d, MISSIONS), 2)
    a = [ex.run_task(t) for t in tasks]
    b = [ex.run_task(t) for t in tasks[::-1]][::-1]
    for x, y in zip(a, b, strict=True):
        x.pop("wall_s")
        y.pop("wall_s")
    assert json.dumps(a) == json.dumps(b)
    rec = a[0]
    assert rec["trajectory"]["t_s"][:2] == [2.0, 4.0]
    assert np.asarray(rec["trajectory"]["pos_ne_m"]).shape[1:] == (3, 2)
    assert rec["series"]["t_s"][:3] == [2.0, 3.0, 4.0]  # 1 s means from the end of the warm-up
    assert "trajectory" not in a[1]  # rep 1


# -- running, resuming, outputs ---------------------------------------------------------------------

def test_run_resume_and_outputs(tiny: Callable[..., Path], tmp_path: Path) -> None:
    src = tiny()
    out = tmp_path / "out"
    first = ex.run_experiment(src, out, progress=False)
    assert (first.ran, first.skipped) == (4, 0)
    results = json.loads((out / "results.json").read_text())
    again = ex.run_experiment(src, out, progress=False)
    assert (again.ran, again.skipped) == (0, 4)  # nothing recomputed: table and figures re-made

    victim = out / "cells" / "exp1_straight_n004" / "rep-1.json"
    victim.unlink()
    resumed = ex.run_experiment(src, out, progress=False)
    assert (resumed.ran, resumed.skipped) == (1, 3)
    assert victim.is_file()
    assert json.loads((out / "results.json").read_text())["cells"] == results["cells"]
    assert not list(out.rglob("*.tmp"))

    # results.json: settings, seeds, versions and every metric's mean, std, per-rep values
    s = results["settings"]
    assert (s["experiment"], s["reps"], s["seed"], s["quick"]) == ("tiny", 2, 7, False)
    assert {"fcs_companion", "numpy", "scipy", "python"} <= set(s["versions"])
    cell = results["cells"][1]
    assert cell["params"] == {"mission": "exp1_straight", "n": 4}
    assert cell["seeds"] == [ex.task_seed(7, 1, 0), ex.task_seed(7, 1, 1)]
    for key in ("AMD", "AVIR", "AWR", "collisions", "run_time_s", "settle_AMD_s"):
        m = cell["metrics"][key]
        assert set(m) == {"mean", "std", "per_rep"} and len(m["per_rep"]) == 2
    amd = cell["metrics"]["AMD"]
    assert amd["mean"] == pytest.approx(np.mean(amd["per_rep"]))
    assert amd["std"] == pytest.approx(np.std(amd["per_rep"]))

    # table: terminal, Markdown and CSV
    header = ["mission", "n", "AMD", "AVIR", "collisions", "settle_AMD_s"]
    assert first.table.splitlines()[0].split() == header
    assert f"{amd['mean']:.2f} ± {amd['std']:.2f}" in first.table
    md = (out / "table.md").read_text()
    assert "| mission | n | AMD | AVIR | collisions | settle_AMD_s |" in md and "made by `fcs-sitl" in md
    rows = list(csv.DictReader((out / "table.csv").read_text().splitlines()))
    assert [r["cell"] for r in rows] == ["exp1_straight_n003", "exp1_straight_n004"]
    assert float(rows[1]["AMD_mean"]) == amd["mean"] and rows[1]["reps"] == "2"

    # figures: every kind, PNG files
    figs = sorted(p.name for p in (out / "figures").glob("*.png"))
    assert figs == ["escape_phases_exp1_straight.png", "phase_curves_exp1_straight.png", "size.png",
                    "time_curves_exp1_straight.png", "trajectories_exp1_straight_n003.png",
                    "trajectories_exp1_straight_n004.png"]
    for f in figs:
        assert (out / "figures" / f).read_bytes()[:8] == PNG


def test_more_reps_later_only_runs_the_new_ones_and_foreign_records_are_refused(
        tiny: Callable[..., Path], tmp_path: Path) -> None:
    src = tiny()
    text = src.read_text()
    figures = next(line for line in text.splitlines() if line.startswith("figures:"))
    src.write_text(text.replace(figures, "figures: []"))
    out = tmp_path / "out"
    assert ex.run_experiment(src, out, reps=1, progress=False).ran == 2
    assert ex.run_experiment(src, out, reps=2, progress=False).ran == 2
    src.write_text(src.read_text().replace("seed: 7", "seed: 8"))
    with pytest.raises(ExperimentError, match=r"made with seed .* use another --out"):
        ex.run_experiment(src, out, progress=False)
