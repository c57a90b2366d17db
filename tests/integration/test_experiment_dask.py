"""``fcs-sitl experiment`` gives identical results serially, on a local process pool and on Dask.

The cluster is a ``distributed.LocalCluster`` on loopback started by the test;
the experiment is a ``--quick``-style sweep of Experiment 1's straight mission
(2 sizes x 2 repetitions, short runs).
"""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import pytest

from sitl_harness.experiments.runner import run_experiment

pytestmark = [pytest.mark.integration]

MISSIONS = Path(__file__).resolve().parents[2] / "mission_files"


def _definition(tmp_path: Path) -> Path:
    p = tmp_path / "tiny.yaml"
    p.write_text(textwrap.dedent(f"""\
        name: tiny
        mission_dir: {MISSIONS}
        missions: [exp1_straight.yaml]
        axes:
          n: [4, 6]
        set:
          sim.warmup_s: 2
        duration_s: 30
        reps: 30
        seed: 11
        metrics: [AMD, AVIR, collisions]
        figures: [trajectories, size]
        quick:
          reps: 2
        """), encoding="utf-8")
    return p


def _results(out: Path) -> tuple[list[dict], dict[str, dict]]:
    cells = json.loads((out / "results.json").read_text())["cells"]
    records = {}
    for f in sorted((out / "cells").rglob("rep-*.json")):
        rec = json.loads(f.read_text())
        rec.pop("wall_s")
        records[str(f.relative_to(out))] = rec
    return cells, records


@pytest.mark.timeout(300)
def test_serial_pool_and_dask_cluster_give_identical_results(tmp_path: Path) -> None:
    from distributed import LocalCluster

    src = _definition(tmp_path)
    serial = run_experiment(src, tmp_path / "serial", workers=1, quick=True, progress=False)
    pool = run_experiment(src, tmp_path / "pool", workers=2, quick=True, progress=False)
    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address=None)
    try:
        dask = run_experiment(src, tmp_path / "dask", scheduler=cluster.scheduler_address, quick=True,
                                 progress=False)
    finally:
        cluster.close()
    assert serial.ran == pool.ran == dask.ran == 4
    base_cells, base_records = _results(tmp_path / "serial")
    assert len(base_records) == 4
    for name in ("pool", "dask"):
        cells, records = _results(tmp_path / name)
        assert cells == base_cells, name
        assert records == base_records, name
    assert serial.table == pool.table == dask.table
