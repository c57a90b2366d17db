"""``fcs-sitl experiment``: the definition model, cell expansion, seeding, resume, outputs and figures."""

from __future__ import annotations

import csv
import json
import math
import textwrap
from pathlib import Path

import numpy as np
import pytest

from fcs_companion.mission import load_mission, parse_mission
from sitl_harness.experiments import runner as ex

MISSIONS = Path(__file__).resolve().parents[3] / "mission_files"
PNG = b"\x89PNG\r\n\x1a\n"


def _tiny(tmp_path: Path, extra: str = "", name: str = "tiny.yaml") -> Path:
    """A seconds-long experiment on Experiment 1's straight mission: 2 sizes x 2 reps."""
    text = textwrap.dedent(f"""\
        name: tiny
        mission_dir: {MISSIONS}
        missions: [exp1_straight.yaml]
        axes:
          n: [3, 4]
        set:
          sim.warmup_s: 2
        duration_s: 25
        reps: 2
        seed: 7
        metrics: [AMD, AVIR, collisions, settle_AMD_s]
        figures: [trajectories, time_curves, phase_curves, escape_phases, size]
        trajectory_period_s: 2
        """) + textwrap.dedent(extra)
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def _cells(path: Path, quick: bool = False) -> list[ex.Cell]:
    d = ex.load_experiment(path)
    d = d.quick_version() if quick else d
    return ex.expand_cells(d, path.parent / d.mission_dir)


# -- the definition model ---------------------------------------------------------------------------

def test_defaults_and_every_shipped_definition_parses() -> None:
    d = ex.parse_experiment("name: x\nmissions: [a.yaml]\n")
    assert (d.reps, d.seed, d.quick.reps, d.mission_dir) == (30, 1, 2, "..")
    names = sorted(p.stem for p in ex.EXPERIMENTS_DIR.glob("*.yaml"))
    assert names == ["ablation", "exp1", "exp2", "exp3", "exp4", "exp5"]
    for p in ex.EXPERIMENTS_DIR.glob("*.yaml"):
        full = ex.load_experiment(p)
        assert full.reps == 30 and full.name == p.stem
        assert full.quick_version().reps == 2


@pytest.mark.parametrize(("body", "expected"), [
    ("name: x\nmissions: [a.yaml]\nrepz: 3\n", "x.yaml:3: repz: unknown field 'repz'; allowed here: version"),
    ("name: x\nmissions: [a.yaml]\nquick:\n  rep: 3\n", "x.yaml:4: quick.rep: unknown field 'rep'; allowed "
                                                       "here: missions, axes"),
    ("missions: [a.yaml]\n", "x.yaml:1: name: required field is missing"),
    ("name: x\nmissions: []\n", "x.yaml:2: missions:"),
    ("name: x\nmissions: [a.yaml]\naxes:\n  n: []\n", "axis 'n' has no values"),
    ("name: x\nmissions: [a.yaml]\naxes:\n  n: [10, 2.5]\n", "axis 'n' takes vehicle counts >= 1"),
    ("name: x\nmissions: [a.yaml]\naxes:\n  n: [10, 10]\n", "lists a value more than once"),
    ("name: x\nmissions: [a.yaml]\naxes:\n  'sim disturbance': [0]\n", "a mission field by dotted path"),
    ("name: x\nmissions: [a.yaml]\nset: {n: 3}\n", "override keys are mission fields"),
    ("name: x\nmissions: [a.yaml]\naxes: {n: [1]}\nquick: {axes: {m: [2]}}\n",
     "quick.axes: 'm' is not an axis"),
    ("name: x\nmissions: [a.yaml]\nvariants: [{name: A}, {name: A}]\n",
     "variant name(s) A given more than once"),
    ("name: x\nmissions: [a.yaml]\nvariants: [{name: A}]\nquick: {variants: [B]}\n", "unknown variant 'B'"),
    ("name: x\nmissions: [a.yaml]\naxes: {sim.seed: [1]}\nset: {sim.seed: 2}\n",
     "both an axis and an override"),
    ("name: x\nmissions: [a.yaml]\nset: {sim.duration_s: 2}\n", "give the run length as duration_s"),
    ("name: x\nmissions: [a.yaml]\nfigures: [movie]\n", "x.yaml:3: figures.0: Input should be"),
    ("name: x\nmissions: [a.yaml]\nreps: 0\n", "x.yaml:3: reps: Input should be greater than or equal to 1"),
    ("name: x\nmissions: [a.yaml]\nname: y\n", "duplicate key 'name'"),
    ("- a\n- b\n", "an experiment definition is a YAML mapping"),
])
def test_bad_definitions_give_one_clear_line_each(body: str, expected: str) -> None:
    with pytest.raises(ex.ExperimentError) as info:
        ex.parse_experiment(body, "x.yaml")
    assert any(expected in line for line in info.value.problems), info.value.problems


def test_bad_overrides_are_reported_at_expansion(tmp_path: Path) -> None:
    with pytest.raises(ex.ExperimentError, match=r"sim.disturbnce: no field 'disturbnce' in sim \(fields: "):
        _cells(_tiny(tmp_path, "variants: [{name: A, set: {sim.disturbnce: 0.1}}]\n"))
    with pytest.raises(ex.ExperimentError, match=r"exp1_straight_n003_A: sim.disturbance: Input should be"):
        _cells(_tiny(tmp_path, "variants: [{name: A, set: {sim.disturbance: 2}}]\n"))
    with pytest.raises(ex.ExperimentError, match=r"guide_paths.5.name: guide_paths is a list of 1; '5' is"):
        _cells(_tiny(tmp_path, "variants: [{name: A, set: {guide_paths.5.name: z}}]\n"))
    with pytest.raises(ex.ExperimentError, match="no such file and no such experiment; experiments: abl"):
        ex.find_definition("exp9")


# -- cells ------------------------------------------------------------------------------------------

def test_cells_are_the_product_of_missions_axes_and_variants(tmp_path: Path) -> None:
    p = _tiny(tmp_path, textwrap.dedent("""\
        variants:
          - {name: PF, set: {sim.param_update_period_s: null}}
          - {name: PU, set: {sim.param_update_period_s: 30}}
        """))
    text = p.read_text().replace("n: [3, 4]", "n: [3, 4]\n  sim.disturbance: [0.0, 0.1]")
    p.write_text(text)
    cells = _cells(p)
    assert len(cells) == 2 * 2 * 2
    assert [c.index for c in cells] == list(range(8))
    assert cells[0].params == {"mission": "exp1_straight", "n": 3, "sim.disturbance": 0.0, "variant": "PF"}
    assert cells[3].id == "exp1_straight_n003_disturbance0.1_PU"
    c = cells[3]
    assert c.mission.formations[0].vehicles.count == 3
    assert c.mission.sim.disturbance == 0.1 and c.mission.sim.param_update_period_s == 30
    assert c.mission.sim.duration_s == 25 and c.mission.sim.warmup_s == 2
    assert cells[0].label == "exp1_straight, n=3, disturbance=0.0, variant=PF"
    assert [c.point for c in cells] == [0, 0, 1, 1, 2, 2, 3, 3]  # variants share a point


def test_variants_of_a_point_fly_the_same_draws(tmp_path: Path) -> None:
    d = ex.load_experiment(_tiny(tmp_path, textwrap.dedent("""\
        variants:
          - {name: full, set: {}}
          - {name: same, set: {fcs.escape_headings: 72}}
        """)))
    tasks = ex.build_tasks(d, ex.expand_cells(d, MISSIONS), 1)
    assert [t.seed for t in tasks[:2]] == [ex.task_seed(7, 0, 0)] * 2
    full, same = (ex.run_task(t) for t in tasks[:2])
    assert full["metrics"] == same["metrics"]  # a variant that changes nothing changes no result


def test_quick_version_replaces_only_what_it_names(tmp_path: Path) -> None:
    p = _tiny(tmp_path, "quick: {axes: {n: [5]}, reps: 1, duration_s: 10}\n")
    q = ex.load_experiment(p).quick_version()
    assert (q.axes, q.reps, q.duration_s, q.seed) == ({"n": [5]}, 1, 10, 7)
    assert q.missions == ["exp1_straight.yaml"]
    assert [c.id for c in _cells(p, quick=True)] == ["exp1_straight_n005"]


def test_n_sets_every_populated_formation_of_a_multi_formation_mission() -> None:
    base = load_mission(MISSIONS / "exp1_straight.yaml").model_dump(mode="json")
    second = json.loads(json.dumps(base["formations"][0]))
    second["name"] = "bravo"
    second["vehicles"]["count"] = 7
    base["formations"].append(second)
    m = parse_mission(json.dumps(base))
    out = ex.with_formation_size(m, 12)
    assert [f.vehicles.count for f in out.formations] == [12, 12]
    assert out.sysids_by_formation()[1][0] == 13


# -- seeding ----------------------------------------------------------------------------------------

def test_task_seeds_depend_only_on_experiment_cell_and_rep(tmp_path: Path) -> None:
    seeds = {(c, k): ex.task_seed(7, c, k) for c in range(20) for k in range(30)}
    assert len(set(seeds.values())) == len(seeds)
    assert all(0 <= s < 2**31 for s in seeds.values())
    assert ex.task_seed(7, 3, 4) == seeds[3, 4] and ex.task_seed(8, 3, 4) != seeds[3, 4]
    d = ex.load_experiment(_tiny(tmp_path))
    cells = ex.expand_cells(d, MISSIONS)
    forward = {(t.cell_id, t.rep): t.seed for t in ex.build_tasks(d, cells, 3)}
    backward = {(t.cell_id, t.rep): t.seed for t in ex.build_tasks(d, cells[::-1], 3)}
    assert forward == backward


def test_a_task_record_does_not_depend_on_what_ran_before(tmp_path: Path) -> None:
    d = ex.load_experiment(_tiny(tmp_path))
    tasks = ex.build_tasks(d, ex.expand_cells(d, MISSIONS), 2)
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

def test_run_resume_and_outputs(tmp_path: Path) -> None:
    src = _tiny(tmp_path)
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


def test_more_reps_later_only_runs_the_new_ones_and_foreign_records_are_refused(tmp_path: Path) -> None:
    src = _tiny(tmp_path)
    text = src.read_text()
    figures = next(line for line in text.splitlines() if line.startswith("figures:"))
    src.write_text(text.replace(figures, "figures: []"))
    out = tmp_path / "out"
    assert ex.run_experiment(src, out, reps=1, progress=False).ran == 2
    assert ex.run_experiment(src, out, reps=2, progress=False).ran == 2
    src.write_text(src.read_text().replace("seed: 7", "seed: 8"))
    with pytest.raises(ex.ExperimentError, match=r"made with seed .* use another --out"):
        ex.run_experiment(src, out, progress=False)


def test_cli_main(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert ex.main(["exp9"]) == 1
    assert "no such experiment" in capsys.readouterr().err
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nmissions: [a.yaml]\nrepz: 1\n")
    assert ex.main([str(bad)]) == 1
    assert "bad.yaml:3: repz: unknown field" in capsys.readouterr().err
    src = _tiny(tmp_path)
    src.write_text(src.read_text().replace("n: [3, 4]", "n: [3]"))
    assert ex.main([str(src), "--reps", "1", "--workers", "1", "--out", str(tmp_path / "o")]) == 0
    stdout = capsys.readouterr().out
    assert "exp1_straight  3" in stdout and "1 runs computed, 0 already on disk" in stdout
    results = json.loads((tmp_path / "o" / "results.json").read_text())
    assert results["settings"]["command"] == f"fcs-sitl experiment {src} --reps 1"


# -- settling ---------------------------------------------------------------------------------------

def test_settling_time() -> None:
    t = np.arange(1.0, 201.0)
    y = 10.0 - 8.0 * np.exp(-t / 20.0)  # range ~7.6 m, 2 % ~ 0.15 m
    ts = ex.settling_time_s(t, y)
    # the first 10 s window starting at ts spreads <= 2 % of the range, the one before does not
    limit = 0.02 * (y.max() - y.min())
    k = int(ts) - 1
    assert np.ptp(y[k:k + 11]) <= limit < np.ptp(y[k - 1:k + 10])
    assert ex.settling_time_s(t, np.ones_like(t)) == 1.0
    moving = y.copy()
    moving[-3:] += 5.0  # still moving at the end
    assert math.isnan(ex.settling_time_s(t, moving))
    assert math.isnan(ex.settling_time_s(t[:5], y[:5]))  # shorter than one window
    with_nan = y.copy()
    with_nan[:5] = np.nan
    assert ex.settling_time_s(t, with_nan) == ex.settling_time_s(t[5:], y[5:])  # NaN ticks left out
