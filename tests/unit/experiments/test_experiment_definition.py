"""Experiment definitions: the file format's checks and messages, and the cells a definition expands to."""

from __future__ import annotations

import json
import textwrap
from collections.abc import Callable
from pathlib import Path

import pytest

from fcs_companion.mission import load_mission, parse_mission
from sitl_harness.experiments import definition as ex

MISSIONS = Path(__file__).resolve().parents[3] / "mission_files"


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


def test_bad_overrides_are_reported_at_expansion(tiny: Callable[..., Path]) -> None:
    with pytest.raises(ex.ExperimentError, match=r"sim.disturbnce: no field 'disturbnce' in sim \(fields: "):
        _cells(tiny("variants: [{name: A, set: {sim.disturbnce: 0.1}}]\n"))
    with pytest.raises(ex.ExperimentError, match=r"exp1_straight_n003_A: sim.disturbance: Input should be"):
        _cells(tiny("variants: [{name: A, set: {sim.disturbance: 2}}]\n"))
    with pytest.raises(ex.ExperimentError, match=r"guide_paths.5.name: guide_paths is a list of 1; '5' is"):
        _cells(tiny("variants: [{name: A, set: {guide_paths.5.name: z}}]\n"))
    with pytest.raises(ex.ExperimentError, match="no such file and no such experiment; experiments: abl"):
        ex.find_definition("exp9")


# -- cells ------------------------------------------------------------------------------------------

def test_cells_are_the_product_of_missions_axes_and_variants(tiny: Callable[..., Path]) -> None:
    p = tiny(textwrap.dedent("""\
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


def test_quick_version_replaces_only_what_it_names(tiny: Callable[..., Path]) -> None:
    p = tiny("quick: {axes: {n: [5]}, reps: 1, duration_s: 10}\n")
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
