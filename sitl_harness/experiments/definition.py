"""Experiment definitions: the validated file format, and the sweep's cells.

An *experiment definition* (``experiments/<name>.yaml`` among the shipped mission files, validated
by :class:`ExperimentDef`) names mission files and the axes to sweep over them:
``n`` (vehicles per formation) and any mission field by dotted path
(``sim.disturbance``, ``fcs.escape``, ``guide_paths.0.points_ne_m``). The cells
(:func:`expand_cells`) are the cartesian product missions x axes x variants, each
a mission with the values applied. A cell's *point* counts missions x axes only:
the variants of a point share it, and with it their seeds
(:func:`sitl_harness.experiments.runner.task_seed`).
"""

from __future__ import annotations

import itertools
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, Self

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from fcs_companion.errors import MissionError
from fcs_companion.mission import Mission, load_mission, with_count
from fcs_companion.mission.loader import compose_yaml, format_problem, line_of
from fcs_companion.shipped import experiments_dir

__all__ = [
    "EXPERIMENTS_DIR",
    "Cell",
    "ExperimentDef",
    "ExperimentError",
    "FigureKind",
    "MetricName",
    "QuickSection",
    "Variant",
    "expand_cells",
    "find_definition",
    "load_experiment",
    "parse_experiment",
    "with_formation_size",
]

EXPERIMENTS_DIR = experiments_dir()
"""Where ``fcs-sitl experiment NAME`` finds ``NAME.yaml``: the shipped definitions (package data)."""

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
