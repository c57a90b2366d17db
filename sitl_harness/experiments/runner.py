"""Running an experiment: every (cell, repetition) as a batch run, resumable and parallel.

Each (cell, repetition) is one :class:`Task`, seeded from ``SeedSequence([experiment
seed, point index, rep])`` (:func:`task_seed`), so no result depends on the order
or place a task runs in; the variants of a point fly the same draws (common
random numbers), so their differences are the variants' alone.

A task flies the cell's mission once with the batch engine (:func:`run_task`,
the one task function used serially, on a local process pool and on a Dask
cluster, whose workers need this package installed at the same version) and
returns a compact JSON record. The parent writes each record
atomically to ``OUT/cells/<cell-id>/rep-<k>.json``; a rerun skips the tasks
whose record is on disk, so an interrupted sweep resumes where it stopped and a
finished one only re-makes its table and figures from the stored records.

Outputs in ``OUT``: ``table.md`` and ``table.csv`` (mean ± std over repetitions
per cell, :mod:`sitl_harness.experiments.tables`), ``results.json`` (settings,
seeds, versions, and per cell the mean, std and per-repetition values of every
metric) and ``figures/*.png`` (:mod:`sitl_harness.experiments.figures`).
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import ValidationError

from fcs_companion.errors import MissionError
from fcs_companion.mission import Mission
from sitl_harness.batch.engine import run_batch
from sitl_harness.experiments.definition import (
    Cell,
    ExperimentDef,
    ExperimentError,
    expand_cells,
    load_experiment,
)
from sitl_harness.experiments.tables import (
    SETTLE_TOLERANCE,
    SETTLE_WINDOW_S,
    format_csv,
    format_markdown_table,
    format_text_table,
    summarise_cell,
    table_rows,
)
from sitl_harness.metrics import SERIES_KEYS
from sitl_harness.records import json_safe, versions

__all__ = ["ExperimentRun", "Task", "build_tasks", "run_experiment", "run_task", "task_seed"]


def task_seed(experiment_seed: int, point: int, rep: int) -> int:
    """The seed of one (cell, repetition): independent of scheduling, and of the other tasks.

    ``point`` is the cell's missions x axes index (:attr:`Cell.point`), shared by its variants.
    """
    state = np.random.SeedSequence([experiment_seed, point, rep]).generate_state(1)
    return int(state[0]) >> 1  # a non-negative 31-bit int, as a mission's sim.seed


@dataclass(frozen=True)
class Task:
    """One (cell, repetition): everything a worker needs, and picklable."""

    cell_id: str
    cell_index: int
    rep: int
    seed: int
    mission: Mission
    series_period_s: float
    trajectory_period_s: float | None
    """Keep a subsampled trajectory (rep 0 of experiments with trajectory figures), else None."""


def build_tasks(defn: ExperimentDef, cells: Sequence[Cell], reps: int) -> list[Task]:
    """Every (cell, repetition) task, cell-major."""
    keep_traj = "trajectories" in defn.figures
    return [Task(c.id, c.index, k, task_seed(defn.seed, c.point, k), c.mission, defn.series_period_s,
                 defn.trajectory_period_s if keep_traj and k == 0 else None)
            for c in cells for k in range(reps)]


def _bin_series(series: dict[str, list[float]], period_s: float) -> dict[str, list[float]]:
    """Per-tick curves as means over ``period_s`` bins [t, t + period) (t = bin start), NaN ticks left out."""
    t = np.asarray(series.get("t_s", []), dtype=np.float64)
    if len(t) == 0:
        return {k: [] for k in SERIES_KEYS}
    b = np.floor(t / period_s + 1e-6).astype(np.int64)
    bins, inv = np.unique(b, return_inverse=True)
    out: dict[str, list[float]] = {"t_s": [round(float(x), 6) for x in bins * period_s]}
    for key in SERIES_KEYS[1:]:
        v = np.asarray(series[key], dtype=np.float64)
        ok = np.isfinite(v)
        s = np.bincount(inv[ok], v[ok], minlength=len(bins))
        c = np.bincount(inv[ok], minlength=len(bins))
        with np.errstate(invalid="ignore", divide="ignore"):
            out[key] = [float(x) for x in np.where(c > 0, s / np.maximum(c, 1), np.nan)]
    return out


def run_task(task: Task) -> dict[str, Any]:
    """Fly one (cell, repetition) with the batch engine; a JSON-able record (NaN as float nan)."""
    res = run_batch(task.mission, seed=task.seed, record=task.trajectory_period_s is not None)
    m = res.metrics
    dt = float(res.settings["dt_s"])
    sizes = dict(zip((f.name for f in task.mission.formations), map(len, task.mission.sysids_by_formation()),
                     strict=True))
    finish = [t for name, t in res.finish_time_s.items() if sizes[name]]  # not formations that start empty
    metrics = {**m.as_dict(), "run_time_s": max(finish) if finish and all(map(math.isfinite, finish))
               else math.nan}
    record: dict[str, Any] = {
        "cell": task.cell_id, "rep": task.rep, "seed": task.seed, "metrics": metrics,
        "series": _bin_series(m.series, task.series_period_s),
        "escape_times_s": [round(x, 6) for x in m.escape_times_s],
        "finish_time_s": res.finish_time_s, "sim_time_s": round(res.ticks * dt, 6), "ticks": res.ticks,
        "wall_s": res.wall_s, "n_vehicles": len(res.sysid),
    }
    if task.trajectory_period_s is not None and res.trajectory is not None:
        arr = res.trajectory.arrays()
        step = max(1, round(task.trajectory_period_s / dt))
        idx = np.arange(step - 1, len(arr["t_s"]), step)
        record["trajectory"] = {
            "t_s": [round(float(x), 6) for x in arr["t_s"][idx]],
            "pos_ne_m": np.round(arr["pos_ne_m"][idx].astype(np.float64), 1).tolist(),
            "active": arr["active"][idx].astype(np.int8).tolist(),
            "guide_path": arr["guide_path"][idx].tolist(),
            "formation": arr["formation"][idx].tolist(),
        }
    return record


# -- execution --------------------------------------------------------------------------------------

def _execute(tasks: Sequence[Task], workers: int, scheduler: str | None,
             done: Callable[[Task, dict[str, Any]], None]) -> None:
    """Run ``run_task`` on every task: serially, on a local process pool, or on a Dask cluster."""
    if not tasks:
        return
    if scheduler is not None:
        try:
            from dask.distributed import Client
            from dask.distributed import as_completed as dask_completed
        except ImportError:
            raise ExperimentError(["--scheduler needs dask.distributed: pip install 'fcs-companion[dask]'"]) \
                from None
        try:
            client = Client(scheduler, timeout=30)
        except (OSError, TimeoutError) as exc:
            raise ExperimentError([f"--scheduler {scheduler}: cannot connect: {exc}"]) from None
        with client:  # closes this client only; the cluster stays up
            futures = {client.submit(run_task, t, pure=False): t for t in tasks}
            for fut in dask_completed(futures):
                done(futures[fut], fut.result())
        return
    if workers <= 1 or len(tasks) == 1:
        for t in tasks:
            done(t, run_task(t))
        return
    # spawn: a fresh interpreter per worker, no fork of a threaded parent (tqdm, dask)
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(workers, len(tasks)), mp_context=ctx) as pool:
        pending = {pool.submit(run_task, t): t for t in tasks}
        try:
            for fut in as_completed(pending):
                done(pending[fut], fut.result())
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)
            raise


def _record_path(out: Path, cell_id: str, rep: int) -> Path:
    return out / "cells" / cell_id / f"rep-{rep}.json"


def _write_atomic(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def _nan(obj: Any) -> Any:
    """JSON null back to NaN for the metric values read from a record."""
    if obj is None:
        return math.nan
    if isinstance(obj, list):
        return [_nan(v) for v in obj]
    return obj


def _read_record(path: Path, task: Task) -> dict[str, Any] | None:
    """The stored record of ``task``, or None; refuses a record made by a different definition."""
    if not path.is_file():
        return None
    try:
        rec: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None  # a damaged file (never written by us: writes are atomic) is recomputed
    if rec.get("seed") != task.seed or rec.get("cell") != task.cell_id:
        raise ExperimentError([f"{path}: made with seed {rec.get('seed')} for cell {rec.get('cell')!r}, "
                               f"this definition gives seed {task.seed}; use another --out"])
    rec["metrics"] = {k: _nan(v) for k, v in rec["metrics"].items()}
    rec["series"] = {k: _nan(v) for k, v in rec["series"].items()}
    return rec


@dataclass
class ExperimentRun:
    """What :func:`run_experiment` did and wrote."""

    ran: int
    """Tasks computed by this call (the others were on disk)."""
    skipped: int
    table: str
    summaries: list[dict[str, Any]]
    written: list[Path]


def run_experiment(source: str | Path, out: str | Path, *, reps: int | None = None, workers: int = 1,
                   scheduler: str | None = None, quick: bool = False, command: str | None = None,
                   progress: bool | None = None, overrides: dict[str, Any] | None = None) -> ExperimentRun:
    """Run (or resume) an experiment and write its table, results file and figures.

    Args:
        source: the definition file.
        out: output directory; records already in it are kept and not recomputed.
        reps: repetitions per cell (default: the definition's, or its quick section's).
        workers: local processes (1: serial in this process); ignored with ``scheduler``.
        scheduler: address of a Dask distributed scheduler to run the tasks on.
        quick: the definition's CI-sized version.
        overrides: more mission fields by dotted path for every cell, over the definition's ``set``.
        command: the command line, written into the results and every figure.
        progress: force the progress bar on (True) or off (False); None: on a terminal only.
    """
    from sitl_harness.experiments.figures import CellData, make_figures
    from sitl_harness.progress import progress_bar

    source = Path(source)
    out = Path(out)
    defn = _definition(source, quick, overrides)
    reps = defn.reps if reps is None else reps
    if reps < 1:
        raise ExperimentError([f"--reps must be at least 1 (got {reps})"])
    cells = _cells(defn, source)
    tasks = build_tasks(defn, cells, reps)
    records, todo = _stored(out, tasks)
    command = command or f"fcs-sitl experiment {source}{' --quick' if quick else ''}"

    with progress_bar(total=len(todo), unit="runs", desc=defn.name,
                      **({} if progress is None else {"disable": not progress})) as bar:
        def done(task: Task, rec: dict[str, Any]) -> None:
            _write_atomic(_record_path(out, task.cell_id, task.rep),
                          json.dumps(json_safe(rec), allow_nan=False, separators=(",", ":")))
            records[task.cell_id, task.rep] = rec
            bar.update(1)

        wall0 = time.perf_counter()
        _execute(todo, workers, scheduler, done)
        wall = time.perf_counter() - wall0

    by_cell = {c.id: [records[c.id, k] for k in range(reps)] for c in cells}
    summaries = [summarise_cell(c, by_cell[c.id]) for c in cells]
    table, written = _write_tables(out, defn, quick, reps, command, summaries)
    settings = {"experiment": defn.name, "description": defn.description, "definition_file": str(source),
                "definition": defn.model_dump(mode="json"), "quick": quick, "command": command, "reps": reps,
                "seed": defn.seed,
                "task_seeds": "numpy SeedSequence([seed, point, rep]) >> 1; point = missions x axes index "
                              "(variants share it)",
                "settled": {"window_s": SETTLE_WINDOW_S, "tolerance_of_range": SETTLE_TOLERANCE},
                "execution": {"workers": workers, "scheduler": scheduler, "ran": len(todo),
                              "skipped": len(tasks) - len(todo), "wall_s": wall},
                "versions": versions()}
    p = out / "results.json"
    _write_atomic(p, json.dumps(json_safe({"settings": settings, "cells": summaries}), indent=1,
                                allow_nan=False) + "\n")
    written.append(p)
    data = [CellData(c.id, c.label, c.params, c.mission, by_cell[c.id]) for c in cells]
    written += make_figures(defn.figures, data, out / "figures", f"{command} (seed {defn.seed})",
                            trajectory_cells=defn.trajectory_cells)
    return ExperimentRun(ran=len(todo), skipped=len(tasks) - len(todo), table=table, summaries=summaries,
                         written=written)


def _definition(source: Path, quick: bool, overrides: dict[str, Any] | None) -> ExperimentDef:
    """The definition as run: with the command line's overrides, in its quick version if asked."""
    full = load_experiment(source)
    if overrides:
        try:
            full = full.with_overrides(overrides)
        except ValidationError as exc:
            raise ExperimentError([f"--set: {e['msg']}" for e in exc.errors()]) from None
    return full.quick_version() if quick else full


def _cells(defn: ExperimentDef, source: Path) -> list[Cell]:
    """The definition's cells, a bad mission file among them as an :class:`ExperimentError`."""
    try:
        return expand_cells(defn, source.parent / defn.mission_dir)
    except ExperimentError:
        raise
    except MissionError as exc:
        raise ExperimentError(exc.problems) from None


def _stored(out: Path, tasks: Sequence[Task]) -> tuple[dict[tuple[str, int], dict[str, Any]], list[Task]]:
    """The records already in ``out`` by (cell id, rep), and the tasks still to run."""
    records: dict[tuple[str, int], dict[str, Any]] = {}
    todo = []
    for t in tasks:
        rec = _read_record(_record_path(out, t.cell_id, t.rep), t)
        if rec is None:
            todo.append(t)
        else:
            records[t.cell_id, t.rep] = rec
    return records, todo


def _write_tables(out: Path, defn: ExperimentDef, quick: bool, reps: int, command: str,
                  summaries: list[dict[str, Any]]) -> tuple[str, list[Path]]:
    """``table.md`` and ``table.csv``; returns the terminal table and the files written."""
    header, rows = table_rows(summaries, defn.metrics)
    md = out / "table.md"
    _write_atomic(md, f"# {defn.name}{' (quick)' if quick else ''}\n\n{defn.description.strip()}\n\n"
                      f"Mean ± std over {reps} repetitions; made by `{command}`.\n\n"
                      + format_markdown_table(header, rows))
    csv_path = out / "table.csv"
    _write_atomic(csv_path, format_csv(summaries, defn.metrics))
    return format_text_table(header, rows), [md, csv_path]
