"""Every committed experiment result is what the code computes today: one cell per results file
(its smallest), repetition 0, flown again from the recorded definition and seed, must give every
metric bit for bit. A change to the FCM, the plant, the batch engine or the metrics that moves any
committed figure fails here, until the results are run again and committed with it."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest

from fcs_companion.shipped import experiments_dir
from sitl_harness.experiments.definition import ExperimentDef, expand_cells
from sitl_harness.experiments.runner import build_tasks, run_task

ROOT = Path(__file__).resolve().parents[2]
RESULTS_DIR = ROOT / "docs" / "results"
RESULTS = sorted(RESULTS_DIR.glob("**/results.json"))


def _smallest_cell(results: dict[str, Any]) -> dict[str, Any]:
    return min(results["cells"], key=lambda c: (c["n_vehicles"], c["index"]))


def _same(committed: Any, now: Any) -> bool:
    if committed is None:  # NaN is written as null
        return isinstance(now, float) and math.isnan(now)
    return bool(committed == now)


def test_every_experiment_has_committed_results() -> None:
    names = {p.parent.relative_to(RESULTS_DIR).as_posix() for p in RESULTS}
    assert {"exp1", "exp2", "exp3", "exp4", "exp5", "ablation"} <= names


@pytest.mark.slow
@pytest.mark.parametrize("path", RESULTS, ids=lambda p: p.parent.relative_to(RESULTS_DIR).as_posix())
def test_a_committed_cell_is_reproduced_bit_for_bit(path: Path) -> None:
    results = json.loads(path.read_text(encoding="utf-8"))
    defn = ExperimentDef.model_validate(results["settings"]["definition"])
    cell = _smallest_cell(results)
    cells = {c.id: c for c in expand_cells(defn, experiments_dir() / defn.mission_dir)}
    task = next(t for t in build_tasks(defn, [cells[cell["id"]]], 1) if t.rep == 0)
    assert task.seed == cell["seeds"][0]
    now = run_task(task)["metrics"]
    # the settling times come from the binned series, the rest straight from the run's metrics
    compared = [k for k in cell["metrics"] if k in now]
    assert {"AMD", "AVIR", "AVCR", "AWR", "collisions", "escapes"} <= set(compared)
    differ = {k: (cell["metrics"][k]["per_rep"][0], now[k]) for k in compared
              if not _same(cell["metrics"][k]["per_rep"][0], now[k])}
    assert differ == {}, f"{cell['id']} rep 0 (seed {task.seed}): committed vs now {differ}"
