"""``fcs-sitl experiment``: the paper's experiments as sweeps of batch runs, resumable and parallel.

An *experiment definition* (``experiments/<name>.yaml`` among the shipped mission files, validated
by :class:`ExperimentDef`) names mission files and the axes to sweep over them:
``n`` (vehicles per formation) and any mission field by dotted path
(``sim.disturbance``, ``fcs.escape``, ``guide_paths.0.points_ne_m``). The cells
are the cartesian product missions x axes x variants; each (cell, repetition)
is one :class:`Task`, seeded from ``SeedSequence([experiment seed, point index,
rep])``, so no result depends on the order or place a task runs in. The point
index counts missions x axes only: the variants of a point fly the same draws
(common random numbers), so their differences are the variants' alone.

A task flies the cell's mission once with the batch engine (:func:`run_task`,
the one task function used serially, on a local process pool and on a Dask
cluster, whose workers need this package installed at the same version) and
returns a compact JSON record. The parent writes each record
atomically to ``OUT/cells/<cell-id>/rep-<k>.json``; a rerun skips the tasks
whose record is on disk, so an interrupted sweep resumes where it stopped and a
finished one only re-makes its table and figures from the stored records.

Outputs in ``OUT``: ``table.md`` and ``table.csv`` (mean ± std over repetitions
per cell), ``results.json`` (settings, seeds, versions, and per cell the mean,
std and per-repetition values of every metric) and ``figures/*.png``
(:mod:`sitl_harness.experiments.figures`).

**Settled** (Experiment 2), defined once here: a metric's curve (1 s means) has
settled at the earliest time ``t*`` from which every rolling
:data:`SETTLE_WINDOW_S` window that fits in the analysed period has a spread
(max - min) of at most :data:`SETTLE_TOLERANCE` of the curve's whole range over
that period. The range, not the mean, is the scale because AVIR and AVCR settle
near zero, where a fraction of the mean would demand an exact constant. A
curve whose last window is still moving has not settled (NaN).
"""

from __future__ import annotations

import argparse
import csv
import io
import itertools
import json
import math
import multiprocessing
import os
import re
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, Self

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from fcs_companion.cli_args import Parser, add_out, out_dir, positive_int
from fcs_companion.errors import MissionError
from fcs_companion.mission import Mission, load_mission, with_count
from fcs_companion.mission.loader import compose_yaml, format_problem, line_of
from fcs_companion.shipped import experiments_dir
from sitl_harness.batch.engine import run_batch
from sitl_harness.metrics import GLOSSARY, SERIES_KEYS, format_value
from sitl_harness.records import json_safe, versions

__all__ = [
    "EXPERIMENTS_DIR",
    "SETTLE_TOLERANCE",
    "SETTLE_WINDOW_S",
    "Cell",
    "ExperimentDef",
    "ExperimentError",
    "ExperimentRun",
    "Task",
    "build_tasks",
    "expand_cells",
    "find_definition",
    "load_experiment",
    "main",
    "register",
    "run_experiment",
    "run_task",
    "settling_time_s",
    "task_seed",
    "with_formation_size",
]

EXPERIMENTS_DIR = experiments_dir()
"""Where ``fcs-sitl experiment NAME`` finds ``NAME.yaml``: the shipped definitions (package data)."""

SETTLE_WINDOW_S = 10.0
"""Rolling window of the settling criterion [s]."""
SETTLE_TOLERANCE = 0.02
"""Largest spread of a settled window, as a fraction of the curve's range."""

_RUN_METRICS = ("AMD", "AVIR", "AVCR", "AWR", "ACR", "AESR", "ART_s_per_km", "collisions", "escapes",
                "max_path_deviation_m", "samples")
_SETTLE_METRICS = ("settle_AMD_s", "settle_AVCR_s", "settle_AVIR_s", "settle_AWR_s")
MetricName = Literal["AMD", "AVIR", "AVCR", "AWR", "ACR", "AESR", "ART_s_per_km", "collisions", "escapes",
                     "max_path_deviation_m", "samples", "run_time_s",
                     "settle_AMD_s", "settle_AVCR_s", "settle_AVIR_s", "settle_AWR_s"]
FigureKind = Literal["trajectories", "time_curves", "phase_curves", "escape_phases", "size"]
_DEFAULT_METRICS: list[MetricName] = ["AMD", "AVIR", "AWR", "collisions"]
_DEFAULT_FIGURES: list[FigureKind] = ["trajectories"]

Name = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
_AXIS_KEY = re.compile(r"^(n|[A-Za-z_]\w*(\.([A-Za-z_]\w*|\d+))*)$")


class ExperimentError(MissionError):
    """An experiment definition, or an output directory, that cannot be used (``problems`` as lines)."""


# -- the definition file ----------------------------------------------------------------------------

class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _check_overrides(v: dict[str, Any]) -> dict[str, Any]:
    bad = [k for k in v if k == "n" or not _AXIS_KEY.match(k)]
    if bad:
        raise ValueError(f"override keys are mission fields by dotted path, e.g. 'sim.disturbance' or "
                         f"'guide_paths.0.points_ne_m' (got {', '.join(map(repr, bad))})")
    return v


def _check_axes(v: dict[str, list[Any]]) -> dict[str, list[Any]]:
    for key, values in v.items():
        if not _AXIS_KEY.match(key):
            raise ValueError(f"axis {key!r}: an axis is 'n' or a mission field by dotted path, "
                             f"e.g. 'sim.disturbance'")
        if not values:
            raise ValueError(f"axis {key!r} has no values; give at least one")
        if key == "n" and not all(isinstance(x, int) and not isinstance(x, bool) and x >= 1 for x in values):
            raise ValueError(f"axis 'n' takes vehicle counts >= 1 (got {values!r})")
        if len({json.dumps(x, sort_keys=True) for x in values}) != len(values):
            raise ValueError(f"axis {key!r} lists a value more than once")
    return v


class Variant(_Model):
    """A named set of mission overrides crossed with the axes (the ablation's systems, PF/PU)."""

    name: Name = Field(description="Label of the variant in tables, figures and cell ids")
    set: dict[str, Any] = Field(default_factory=dict,
                                description="Mission fields by dotted path and their values")

    _keys = field_validator("set")(_check_overrides)


class QuickSection(_Model):
    """The CI-sized version used by ``--quick``: what differs from the full experiment."""

    missions: list[str] | None = Field(None, min_length=1, description="Subset of the missions")
    axes: dict[str, list[Any]] = Field(default_factory=dict,
                                       description="Replacement values for some of the axes")
    variants: list[Name] | None = Field(None, min_length=1, description="Names of the variants to keep")
    reps: int = Field(2, ge=1, le=10000, description="Repetitions per cell")
    duration_s: Positive | None = Field(None, description="Simulated time per run [s]")

    _axes = field_validator("axes")(_check_axes)


class ExperimentDef(_Model):
    """An experiment definition file (the shipped ones: ``experiments/*.yaml``)."""

    version: Literal[1] = Field(1, description="Format version")
    name: Name = Field(description="Experiment name (exp1 ... exp5, ablation)")
    description: str = Field("", max_length=4000, description="Free text")
    mission_dir: str = Field("..", description="Directory of the mission files, relative to this file")
    missions: list[str] = Field(min_length=1, description="Mission files, relative to mission_dir")
    axes: dict[str, list[Any]] = Field(
        default_factory=dict,
        description="Swept values (cartesian product): 'n' = vehicles per formation, or a mission field "
                    "by dotted path")
    variants: list[Variant] = Field(default_factory=list, description="Named overrides crossed with the axes")
    set: dict[str, Any] = Field(default_factory=dict,
                                description="Overrides applied to every cell (mission fields by dotted path)")
    reps: int = Field(30, ge=1, le=10000, description="Repetitions per cell (the paper: 30)")
    seed: int = Field(1, ge=0, description="Experiment seed; task seeds are SeedSequence([seed, cell, rep])")
    duration_s: Positive | None = Field(None, description="Simulated time per run [s] (default: mission's)")
    quick: QuickSection = Field(default_factory=QuickSection, description="The --quick version")
    metrics: list[MetricName] = Field(
        default_factory=lambda: list(_DEFAULT_METRICS), min_length=1,
        description="Metrics in the table (results.json keeps every metric)")
    figures: list[FigureKind] = Field(default_factory=lambda: list(_DEFAULT_FIGURES),
                                      description="Figures to make")
    trajectory_cells: dict[str, list[Any]] = Field(
        default_factory=dict,
        description="Trajectory figures only for cells whose parameters take these values (default: all)")
    series_period_s: Positive = Field(1.0, description="Curves are stored as means over this period [s]")
    trajectory_period_s: Positive = Field(1.0, description="Sampling of the stored rep-0 trajectory [s]")

    _axes = field_validator("axes")(_check_axes)
    _set = field_validator("set")(_check_overrides)

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        names = [v.name for v in self.variants]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"variant name(s) {', '.join(dup)} given more than once")
        for key in self.quick.axes:
            if key not in self.axes:
                raise ValueError(f"quick.axes: {key!r} is not an axis of the experiment "
                                 f"(axes: {', '.join(self.axes) or 'none'})")
        for name in self.quick.variants or []:
            if name not in names:
                raise ValueError(f"quick.variants: unknown variant {name!r} (variants: {', '.join(names)})")
        for name in self.quick.missions or []:
            if name not in self.missions:
                raise ValueError(f"quick.missions: {name!r} is not one of missions")
        clash = sorted(set(self.axes) & (set(self.set) | {k for v in self.variants for k in v.set}))
        if clash:
            raise ValueError(f"{', '.join(clash)}: both an axis and an override; give each field once")
        if "duration_s" in self.set or "sim.duration_s" in self.set:
            raise ValueError("give the run length as duration_s, not as an override")
        return self

    def with_overrides(self, overrides: dict[str, Any]) -> ExperimentDef:
        """This experiment with more overrides for every cell (they win over the definition's)."""
        data = self.model_dump()
        data["set"] = {**self.set, **overrides}
        return ExperimentDef.model_validate(data)

    def quick_version(self) -> ExperimentDef:
        """The ``--quick`` experiment: the quick section applied over the full one."""
        q = self.quick
        data = self.model_dump()
        data["missions"] = q.missions or self.missions
        data["axes"] = {k: q.axes.get(k, v) for k, v in self.axes.items()}
        data["variants"] = [v.model_dump() for v in self.variants
                            if q.variants is None or v.name in q.variants]
        data["reps"] = q.reps
        data["duration_s"] = q.duration_s or self.duration_s
        return ExperimentDef.model_validate(data)


def _model_at(loc: tuple[int | str, ...]) -> type[BaseModel] | None:
    model: type[BaseModel] = ExperimentDef
    for key in loc:
        if isinstance(key, int):
            continue
        field = model.model_fields.get(key)
        if field is None:
            return None
        ann = field.annotation
        inner = [a for a in (ann, *getattr(ann, "__args__", ())) if isinstance(a, type)
                 and issubclass(a, BaseModel)]
        if not inner:
            return None
        model = inner[0]
    return model


def parse_experiment(text: str, source: str = "<string>") -> ExperimentDef:
    """Validate definition YAML text; raise :class:`ExperimentError` with ``file:line: field: message``."""
    try:
        root, data = compose_yaml(text, source)
    except MissionError as exc:
        raise ExperimentError(exc.problems) from None
    if not isinstance(data, dict):
        raise ExperimentError([format_problem(source, 1, (), "an experiment definition is a YAML mapping "
                                                      "(name, missions, axes, ...)")])
    try:
        return ExperimentDef.model_validate(data)
    except ValidationError as exc:
        problems = []
        for err in exc.errors(include_url=False):
            loc = tuple(err["loc"])
            msg = str(err["msg"]).removeprefix("Value error, ")
            if err["type"] == "extra_forbidden":
                model = _model_at(loc[:-1])
                allowed = f"; allowed here: {', '.join(model.model_fields)}" if model else ""
                msg = f"unknown field {str(loc[-1])!r}{allowed}"
            elif err["type"] == "missing":
                msg = "required field is missing"
            elif "got" not in msg and isinstance(err.get("input"), (str, int, float, bool)):
                msg = f"{msg} (got {err['input']!r})"
            problems.append(format_problem(source, line_of(root, loc), loc, msg))
        raise ExperimentError(problems) from None


def load_experiment(path: str | Path) -> ExperimentDef:
    """Read and validate an experiment definition file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ExperimentError([f"{p}: cannot read: {exc}"]) from None
    return parse_experiment(text, str(p))


def find_definition(name_or_file: str) -> Path:
    """A definition file given by path, or by experiment name (``exp1`` ... ``ablation``)."""
    p = Path(name_or_file)
    if p.is_file():
        return p
    named = EXPERIMENTS_DIR / f"{name_or_file}.yaml"
    if named.is_file():
        return named
    known = sorted(f.stem for f in EXPERIMENTS_DIR.glob("*.yaml"))
    raise ExperimentError([f"{name_or_file}: no such file and no such experiment; "
                           f"experiments: {', '.join(known) or 'none'}"])


# -- cells ------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Cell:
    """One point of the sweep: a mission with the axes' and variant's values applied."""

    index: int
    point: int
    """Index of the cell's missions x axes point; its variants share it, and with it their seeds."""
    id: str
    """Directory name of its records: mission stem, axis values, variant."""
    params: dict[str, Any]
    """``mission`` (file stem), each axis value, and ``variant`` if the experiment has variants."""
    mission: Mission

    @property
    def label(self) -> str:
        """Short human label of the cell's parameters."""
        return ", ".join(f"{k.rsplit('.', 1)[-1]}={v}" if k != "mission" else str(v)
                         for k, v in self.params.items())


def with_formation_size(mission: Mission, n: int) -> Mission:
    """The mission with every formation resized to ``n`` vehicles (the ``n`` axis): ``--n``'s rule,
    :func:`fcs_companion.mission.with_count` (``count: 0`` formations stay empty)."""
    try:
        return with_count(mission, n)
    except MissionError as exc:
        raise ExperimentError([f"n={n}: {p}" for p in exc.problems]) from None


def _set_path(data: dict[str, Any], path: str, value: Any) -> None:
    node: Any = data
    keys = path.split(".")
    for depth, key in enumerate(keys):
        where = ".".join(keys[:depth]) or "the mission"
        last = depth == len(keys) - 1
        if isinstance(node, list):
            if not key.isdigit() or int(key) >= len(node):
                raise ExperimentError([f"{path}: {where} is a list of {len(node)}; "
                                       f"{key!r} is no index in it"])
            if last:
                node[int(key)] = value
            node = node[int(key)]
        elif isinstance(node, dict):
            if key not in node:
                raise ExperimentError([f"{path}: no field {key!r} in {where} "
                                       f"(fields: {', '.join(map(str, node))})"])
            if last:
                node[key] = value
            node = node[key]
        else:
            raise ExperimentError([f"{path}: {where} is a value, not a section"])


def _validated(data: dict[str, Any], what: str) -> Mission:
    try:
        return Mission.model_validate(data)
    except ValidationError as exc:
        raise ExperimentError([f"{what}: {'.'.join(map(str, e['loc'])) or 'mission'}: "
                               f"{str(e['msg']).removeprefix('Value error, ')}"
                               for e in exc.errors(include_url=False)]) from None


def _apply(mission: Mission, overrides: dict[str, Any], what: str) -> Mission:
    if not overrides:
        return mission
    data = mission.model_dump(mode="python")
    for path, value in overrides.items():
        _set_path(data, path, value)
    return _validated(data, what)


def _id_part(key: str, value: Any) -> str:
    if key == "n":
        return f"n{value:03d}"
    text = json.dumps(value) if isinstance(value, (list, dict)) else str(value)
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", f"{key.rsplit('.', 1)[-1]}{text}").strip("-")[:48]


def expand_cells(defn: ExperimentDef, mission_dir: Path) -> list[Cell]:
    """Every cell of the sweep, in table order: missions x axes (in file order) x variants."""
    variants: list[Variant | None] = list(defn.variants) or [None]
    cells: list[Cell] = []
    point_index = -1
    for mission_file in defn.missions:
        base = load_mission(mission_dir / mission_file)
        stem = Path(mission_file).stem
        fixed = dict(defn.set)
        if defn.duration_s is not None:
            fixed["sim.duration_s"] = defn.duration_s
        for values in itertools.product(*defn.axes.values()):
            point = dict(zip(defn.axes, values, strict=True))
            point_index += 1
            for variant in variants:
                params: dict[str, Any] = {"mission": stem, **point}
                parts = [stem, *(_id_part(k, v) for k, v in point.items())]
                if variant is not None:
                    params["variant"] = variant.name
                    parts.append(variant.name)
                cell_id = "_".join(parts)
                m = base if "n" not in point else with_formation_size(base, point["n"])
                over = {**fixed, **{k: v for k, v in point.items() if k != "n"},
                        **(variant.set if variant else {})}
                cells.append(Cell(len(cells), point_index, cell_id, params, _apply(m, over, cell_id)))
    ids = [c.id for c in cells]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise ExperimentError([f"cell ids {', '.join(dup)} are not unique; make the axis values distinct"])
    return cells


# -- tasks ------------------------------------------------------------------------------------------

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


# -- statistics -------------------------------------------------------------------------------------

def settling_time_s(t_s: Sequence[float], values: Sequence[float], window_s: float = SETTLE_WINDOW_S,
                    tolerance: float = SETTLE_TOLERANCE) -> float:
    """When a curve has settled (see the module docstring); NaN if it has not by the end."""
    t = np.asarray(t_s, dtype=np.float64)
    y = np.asarray(values, dtype=np.float64)
    ok = np.isfinite(y)
    t, y = t[ok], y[ok]
    if len(t) < 2 or t[-1] - t[0] < window_s:
        return math.nan
    limit = tolerance * float(y.max() - y.min())
    ends = np.searchsorted(t, t + window_s + 1e-9, side="right")
    fits = np.flatnonzero(t + window_s <= t[-1] + 1e-9)
    bad = [i for i in fits if float(np.ptp(y[i:ends[i]])) > limit]
    if not bad:
        return float(t[0])
    if bad[-1] == fits[-1]:
        return math.nan
    return float(t[bad[-1] + 1])


def _rep_metrics(rec: dict[str, Any]) -> dict[str, float]:
    """A record's metrics plus those derived from its stored curves and timings."""
    out = {k: float(v) for k, v in rec["metrics"].items()}
    s = rec["series"]
    for key in _SETTLE_METRICS:
        out[key] = settling_time_s(s["t_s"], s[key.removeprefix("settle_").removesuffix("_s")])
    return out


def _stats(values: list[float]) -> dict[str, Any]:
    arr = np.asarray(values, dtype=np.float64)
    finite = np.isfinite(arr)
    return {"mean": float(np.mean(arr[finite])) if finite.any() else math.nan,
            "std": float(np.std(arr[finite])) if finite.any() else math.nan,
            "per_rep": [float(v) for v in arr]}


def summarise_cell(cell: Cell, records: list[dict[str, Any]]) -> dict[str, Any]:
    """A cell's parameters, seeds and per-metric mean, std (over finite values) and per-rep values."""
    per_rep = [_rep_metrics(r) for r in records]
    keys = list(per_rep[0]) if per_rep else []
    return {"id": cell.id, "index": cell.index, "point": cell.point, "params": cell.params,
            "mission": cell.mission.name,
            "n_vehicles": records[0]["n_vehicles"] if records else None,
            "seeds": [r["seed"] for r in records],
            "metrics": {k: _stats([p[k] for p in per_rep]) for k in keys}}


# Table decimals: the metrics' own (sitl_harness.metrics.GLOSSARY), run times and settling times 0.1 s.
_DECIMALS = {d.key: d.decimals for d in GLOSSARY} | {"run_time_s": 1}


def _fmt(key: str, value: float) -> str:
    if not math.isfinite(value):
        return "–"
    if key in _DECIMALS or key.startswith("settle_"):
        return format_value(value, _DECIMALS.get(key, 1))
    return f"{value:.4g}"


def table_rows(summaries: list[dict[str, Any]], metrics: Sequence[str]) -> tuple[list[str], list[list[str]]]:
    """Header and rows of the experiment's table: parameters, then ``mean ± std`` per metric."""
    params = list(summaries[0]["params"]) if summaries else []
    header = [*params, *metrics]
    rows = []
    for s in summaries:
        row = [str(s["params"][p]) for p in params]
        for k in metrics:
            st = s["metrics"][k]
            row.append(f"{_fmt(k, st['mean'])} ± {_fmt(k, st['std'])}")
        rows.append(row)
    return header, rows


def format_text_table(header: list[str], rows: list[list[str]]) -> str:
    """Aligned columns for the terminal."""
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    return "\n".join(lines)


def format_markdown_table(header: list[str], rows: list[list[str]]) -> str:
    """A GitHub Markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def format_csv(summaries: list[dict[str, Any]], metrics: Sequence[str]) -> str:
    """One row per cell: parameters, reps, then ``<metric>_mean`` and ``<metric>_std`` columns."""
    params = list(summaries[0]["params"]) if summaries else []
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["cell", *params, "reps", *(f"{k}_{s}" for k in metrics for s in ("mean", "std"))])
    for s in summaries:
        vals = [s["metrics"][k][stat] for k in metrics for stat in ("mean", "std")]
        w.writerow([s["id"], *(s["params"][p] for p in params), len(s["seeds"]),
                    *("" if not math.isfinite(v) else repr(v) for v in vals)])
    return buf.getvalue()


# -- the run ----------------------------------------------------------------------------------------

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
    full = load_experiment(source)
    if overrides:
        try:
            full = full.with_overrides(overrides)
        except ValidationError as exc:
            raise ExperimentError([f"--set: {e['msg']}" for e in exc.errors()]) from None
    defn = full.quick_version() if quick else full
    reps = defn.reps if reps is None else reps
    if reps < 1:
        raise ExperimentError([f"--reps must be at least 1 (got {reps})"])
    try:
        cells = expand_cells(defn, source.parent / defn.mission_dir)
    except ExperimentError:
        raise
    except MissionError as exc:
        raise ExperimentError(exc.problems) from None
    tasks = build_tasks(defn, cells, reps)
    records: dict[tuple[str, int], dict[str, Any]] = {}
    todo = []
    for t in tasks:
        rec = _read_record(_record_path(out, t.cell_id, t.rep), t)
        if rec is None:
            todo.append(t)
        else:
            records[t.cell_id, t.rep] = rec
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
    header, rows = table_rows(summaries, defn.metrics)
    table = format_text_table(header, rows)
    written = []
    caption = f"{command} (seed {defn.seed})"
    p = out / "table.md"
    _write_atomic(p, f"# {defn.name}{' (quick)' if quick else ''}\n\n{defn.description.strip()}\n\n"
                     f"Mean ± std over {reps} repetitions; made by `{command}`.\n\n"
                     + format_markdown_table(header, rows))
    written.append(p)
    p = out / "table.csv"
    _write_atomic(p, format_csv(summaries, defn.metrics))
    written.append(p)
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
    written += make_figures(defn.figures, data, out / "figures", caption,
                            trajectory_cells=defn.trajectory_cells)
    return ExperimentRun(ran=len(todo), skipped=len(tasks) - len(todo), table=table, summaries=summaries,
                         written=written)


# -- command line -----------------------------------------------------------------------------------

def _default_workers() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _cmd_experiment(args: Any) -> int:
    try:
        source = find_definition(args.experiment)
        defn = load_experiment(source)
        name = defn.name + ("-quick" if args.quick else "")
        out = Path(args.out) if args.out else Path("runs") / "experiments" / name
        parts = ["fcs-sitl experiment", args.experiment]
        if args.reps is not None:
            parts.append(f"--reps {args.reps}")
        if args.quick:
            parts.append("--quick")
        overrides = dict(args.set or [])
        parts += [f"--set {k}={_yaml_scalar(v)}" for k, v in overrides.items()]
        result = run_experiment(source, out, reps=args.reps, workers=args.workers or _default_workers(),
                                scheduler=args.scheduler, quick=args.quick, command=" ".join(parts),
                                overrides=overrides)
    except MissionError as exc:
        for line in exc.problems:
            print(line, file=sys.stderr)
        return 1
    print(result.table)
    print(f"{result.ran} runs computed, {result.skipped} already on disk; wrote {len(result.written)} files "
          f"in {out}")
    return 0


def register(sub: Any) -> None:
    """Add ``fcs-sitl experiment``."""
    names = ", ".join(sorted(f.stem for f in EXPERIMENTS_DIR.glob("*.yaml")))
    p = sub.add_parser("experiment", help="run one of the paper's experiments (a sweep of batch runs)",
                       description="Run every (cell, repetition) of an experiment with the batch engine, "
                                   "resumably, and write its table, results.json and figures.")
    p.add_argument("experiment", help=f"experiment name ({names}) or definition file")
    p.add_argument("--reps", type=positive_int, metavar="R",
                   help="repetitions per cell (default: the definition's)")
    p.add_argument("--workers", type=positive_int, metavar="W",
                   help="local worker processes; 1 runs them one after another (default: all cores)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run on an existing Dask distributed cluster, e.g. tcp://10.0.0.5:8786 "
                        "(default: local workers)")
    add_out(p, "output directory; run again with the same one to resume "
               "(default: runs/experiments/NAME, or NAME-quick with --quick)", metavar="DIR", type=out_dir)
    p.add_argument("--quick", action="store_true", help="the CI-sized version: few sizes, 2 repetitions")
    p.add_argument("--set", action="append", type=_override, metavar="FIELD=VALUE",
                   help="override a mission field in every cell, by dotted path (repeatable), "
                        "e.g. --set fcs.escape_horizon_s=0.1 (default: the definition's missions as "
                        "they are)")
    p.set_defaults(func=_cmd_experiment)


def _yaml_scalar(value: Any) -> str:
    """``value`` as YAML on one line, as ``--set`` reads it back."""
    return str(yaml.safe_dump(value, default_flow_style=True)).strip().removesuffix("...").strip()


def _override(text: str) -> tuple[str, Any]:
    """``FIELD=VALUE`` of ``--set``: the value read as YAML (numbers, true/false, null, lists)."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"expected FIELD=VALUE, got {text!r}")
    try:
        return key.strip(), yaml.safe_load(value)
    except yaml.YAMLError:
        raise argparse.ArgumentTypeError(f"{key.strip()}: {value!r} is not a YAML value") from None


def main(argv: Iterable[str] | None = None) -> int:
    """``fcs-sitl experiment ...`` without the rest of ``fcs-sitl`` (tests, ``python -m``)."""
    parser = Parser(prog="fcs-sitl")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["experiment", *(argv if argv is not None else sys.argv[1:])])
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
