"""The batch engine: a whole mission flown in-process with the core FCM.

Every vehicle is computed each tick from the previous tick's states, all rows
at once (one :func:`compute_accelerations` call per distinct parameter set),
then moved by the one plant model. Nothing here loops over vehicles in Python
on the hot path: trigger points are advanced per guide path, events are
applied with masks.

Used by ``fcs-sitl batch`` for single runs and repetitions, by the benchmark,
and by the experiment sweeps.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import platform
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fcs_companion import __version__
from fcs_companion.cli_args import (
    STDOUT,
    add_json,
    add_out,
    formation_size,
    out_dir,
    positive_float,
    positive_int,
    report_stream,
    seed,
)
from fcs_companion.core import (
    FcsParams,
    GuidePathSet,
    NeighbourList,
    compute_accelerations,
    plant_step,
    velocity_disturbance,
)
from fcs_companion.mission import ResolvedMission, load_mission, resolve, with_count
from fcs_companion.mission.model import Mission
from sitl_harness.events import MissionEvents, TaskUpdate, advance_tasks
from sitl_harness.metrics import GLOSSARY, Metrics, MetricsAccumulator, format_value, glossary_lines
from sitl_harness.observation import ExactObservation, Observation, WireObservation

__all__ = ["BatchEngine", "RunResult", "Trajectory", "add_run_options", "format_table", "json_safe",
           "path_deviation", "register", "run_batch", "summarise", "warn_if_unscored",
           "write_json"]

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

_NOISE_STREAM = 5


@dataclass
class Trajectory:
    """Recorded states, one row per tick (float32 to halve the memory)."""

    t_s: list[float] = field(default_factory=list)
    pos_ne_m: list[NDArray[np.float32]] = field(default_factory=list)
    vel_ne_mps: list[NDArray[np.float32]] = field(default_factory=list)
    active: list[BoolArray] = field(default_factory=list)
    guide_path: list[NDArray[np.int16]] = field(default_factory=list)
    formation: list[NDArray[np.int16]] = field(default_factory=list)
    """Each vehicle's formation index while it flew to this tick's state (splits and merges change it)."""

    def add(self, t_s: float, pos_ne_m: FloatArray, vel_ne_mps: FloatArray, active: BoolArray,
            guide_path: IntArray, formation: IntArray) -> None:
        """Record one tick (copies, so the engine may go on changing its arrays)."""
        self.t_s.append(t_s)
        self.pos_ne_m.append(pos_ne_m.astype(np.float32))
        self.vel_ne_mps.append(vel_ne_mps.astype(np.float32))
        self.active.append(active.copy())
        self.guide_path.append(guide_path.astype(np.int16))
        self.formation.append(formation.astype(np.int16))

    def arrays(self) -> dict[str, NDArray[Any]]:
        """Stacked arrays: t (T,), pos/vel (T, N, 2), active, guide_path and formation (T, N)."""
        return {"t_s": np.asarray(self.t_s), "pos_ne_m": np.stack(self.pos_ne_m),
                "vel_ne_mps": np.stack(self.vel_ne_mps), "active": np.stack(self.active),
                "guide_path": np.stack(self.guide_path), "formation": np.stack(self.formation)}


@dataclass
class RunResult:
    """What one run produced."""

    metrics: Metrics
    settings: dict[str, Any]
    finish_time_s: dict[str, float]
    """Per formation: time its last vehicle finished its guide path (NaN if it did not)."""
    ticks: int
    wall_s: float
    trajectory: Trajectory | None
    sysid: IntArray
    formation: IntArray


class BatchEngine:
    """State of one batch run; :meth:`run` flies it to the end.

    Args:
        resolved: the mission with its vehicles drawn for a seed.
        duration_s: simulated time (default: the mission's ``sim.duration_s``).
        record: keep the trajectory (for ``--out`` plots and files).
        wire: wire-faithful observation (GLOBAL_POSITION_INT quantisation,
            float32 setpoints), as the MAVLink swarm sees the world.
        metrics: accumulate the paper's metrics (off for pure speed runs).
    """

    def __init__(self, resolved: ResolvedMission, *, duration_s: float | None = None,
                 record: bool = False, wire: bool = False, metrics: bool = True) -> None:
        self.r = resolved
        m = resolved.mission
        self.mission: Mission = m
        self.params: FcsParams = resolved.params
        self.dt = self.params.dt_s
        self.duration_s = m.sim.duration_s if duration_s is None else duration_s
        cols = resolved.arrays()
        order = np.argsort(cols["sysid"], kind="stable")  # same neighbour order as a daemon's table
        self.sysid: IntArray = cols["sysid"][order]
        self.formation: IntArray = cols["formation"][order].copy()
        self.path: IntArray = cols["guide_path"][order].copy()
        self.vmax: FloatArray = cols["vmax_mps"][order].copy()
        self.amax: FloatArray = cols["amax_mps2"][order].copy()
        self.radius: FloatArray = cols["radius_m"][order]
        self.altitude: FloatArray = cols["altitude_m"][order].copy()
        self.pos: FloatArray = cols["pos_ne_m"][order].copy()
        self.vel: FloatArray = cols["vel_ne_mps"][order].copy()
        self.join_s: FloatArray = cols["join_s"][order]
        n = len(self.sysid)
        self.n = n
        self.next_index: IntArray = np.zeros(n, dtype=np.int64)
        self.laps: IntArray = np.zeros(n, dtype=np.int64)
        self.active: BoolArray = np.zeros(n, dtype=bool)
        self.finished: BoolArray = np.zeros(n, dtype=bool)
        self.finish_t: FloatArray = np.full(n, np.nan)
        self.param_sets: list[FcsParams] = [self.params]
        self.param_group: IntArray = np.zeros(n, dtype=np.int64)
        self.obs: Observation = WireObservation(resolved.frame) if wire else ExactObservation()
        self.wire = wire
        self.noise_rng = np.random.default_rng([resolved.seed, _NOISE_STREAM])
        self.record = Trajectory() if record else None
        self.acc = MetricsAccumulator(n, self.params.escape_radius_m, self.dt) if metrics else None
        self.max_dev = 0.0
        self.first_finish_s = np.inf
        self.t = 0.0
        self.tick = 0
        self.events = MissionEvents(m, resolved.seed, self.sysid)
        self.path_set = GuidePathSet(resolved.paths)
        # Kept between ticks: while one parameter set computes all rows at once, most
        # ticks reuse the neighbour pairs instead of searching the tree again.
        self.neighbours: NeighbourList | None = NeighbourList()

    # -- the task controller's updates (sitl_harness.events decides them) --------------------------

    def _apply(self, u: TaskUpdate) -> None:
        i = u.row
        if u.formation is not None:
            self.formation[i] = u.formation
        if u.guide_path is not None:
            self.path[i] = u.guide_path
            self.next_index[i] = 0
            self.laps[i] = 0
            self.finished[i] = False
        if u.vmax_mps is not None:
            self.vmax[i] = u.vmax_mps
        if u.amax_mps2 is not None:
            self.amax[i] = u.amax_mps2
        if u.params:
            new = dataclasses.replace(self.param_sets[self.param_group[i]], **u.params)
            if new not in self.param_sets:
                self.param_sets.append(new)
            self.param_group[i] = self.param_sets.index(new)
        log.debug("t=%.1f %s: sysid %d updated", self.t, u.source, int(self.sysid[i]))

    # -- one tick ----------------------------------------------------------------------------------

    def _accelerations(self, obs_pos: FloatArray, obs_vel: FloatArray,
                       target: FloatArray) -> tuple[FloatArray, BoolArray]:
        act = np.flatnonzero(self.active)
        accel = np.zeros((self.n, 2))
        escaped = np.zeros(self.n, dtype=bool)
        if len(act) == 0:
            return accel, escaped
        sub = (obs_pos[act], obs_vel[act], self.formation[act], self.vmax[act], self.amax[act], target[act])
        groups = self.param_group[act]
        for g in np.unique(groups):
            rows = None if len(self.param_sets) == 1 else np.flatnonzero(groups == g)
            a, e = compute_accelerations(*sub, self.param_sets[g], rows=rows, neighbours=self.neighbours)
            dest = act if rows is None else act[rows]
            accel[dest], escaped[dest] = a, e
        return accel, escaped

    def _disturbance(self) -> FloatArray | None:
        """Experiment 5's velocity noise (the core's one definition), or None when off."""
        frac = self.mission.sim.disturbance
        return velocity_disturbance(self.noise_rng, self.vmax, frac) if frac > 0 else None

    def step(self) -> None:
        """One control tick: events, triggers, FCM on previous states, plant step, metrics."""
        # A vehicle is in the airspace from its join time until it finishes its guide path:
        # its end action (hold, land, RTL, hand-off) takes it out of the formation flight.
        self.active = (self.join_s <= self.t + 1e-9) & ~self.finished
        obs_pos, obs_vel = self.obs.observe(self.pos, self.vel, self.altitude)
        target, done = advance_tasks(self, self.events, self.path_set, obs_pos, self.active, self.t,
                                     self.params.trigger_radius_m, self._apply)
        self.finished[done] = True
        self.finish_t[done] = self.t
        self.active &= ~self.finished
        if self.finished.any() and not np.isfinite(self.first_finish_s):
            self.first_finish_s = self.t
        accel, escaped = self._accelerations(obs_pos, obs_vel, target)
        accel = self.obs.command(accel, self.amax)
        noise = self._disturbance()
        prev_vel = self.vel
        new_pos, new_vel = plant_step(self.pos, self.vel, accel, self.vmax, self.dt, noise)
        act = self.active
        self.pos = np.where(act[:, None], new_pos, self.pos)
        self.vel = np.where(act[:, None], new_vel, self.vel)
        self.tick += 1
        self.t = self.tick * self.dt
        self._measure(prev_vel, escaped)

    def _in_window(self) -> bool:
        sim = self.mission.sim
        return self.t >= sim.warmup_s - 1e-9 and (sim.window == "all" or not np.isfinite(self.first_finish_s))

    def _measure(self, prev_vel: FloatArray, escaped: BoolArray) -> None:
        in_window = self._in_window()
        if self.acc is not None:
            self.acc.add_tick(self.t, self.pos, self.vel, prev_vel, self.vmax, self.amax, self.radius,
                              self.active, in_window, escaped)
            if in_window:
                self.max_dev = max(self.max_dev, path_deviation(self.path_set, self.pos, self.path,
                                                                self.active & ~self.finished))
        if self.record is not None:
            self.record.add(self.t, self.pos, self.vel, self.active, self.path, self.formation)

    def done(self) -> bool:
        """Duration reached, or every vehicle has joined and finished (``sim.stop_when_finished``)."""
        if self.t >= self.duration_s - 1e-9:
            return True
        return bool(self.mission.sim.stop_when_finished and self.finished.all())

    def run(self, progress: Callable[[float], None] | None = None) -> RunResult:
        """Fly to the end; ``progress`` is called with the simulated time every 10 s of it."""
        wall0 = time.perf_counter()
        every = max(1, round(10.0 / self.dt))
        while not self.done():
            self.step()
            if progress is not None and self.tick % every == 0:
                progress(self.t)
        wall = time.perf_counter() - wall0
        return self._result(wall)

    def _result(self, wall_s: float) -> RunResult:
        finish: dict[str, float] = {}
        lengths: dict[str, float] = {}
        for form, ids in zip(self.mission.formations, self.mission.sysids_by_formation(), strict=True):
            mine = np.isin(self.sysid, ids)
            ft = self.finish_t[mine]
            finish[form.name] = float(ft.max()) if len(ft) and np.all(np.isfinite(ft)) else float("nan")
            lengths[form.name] = self.r.paths[self.mission.path_index(form.guide_path)].length_m
        if self.acc is not None:
            metrics = self.acc.result(run_time_s=finish, path_length_m=lengths,
                                      max_path_deviation_m=self.max_dev)
        else:
            metrics = MetricsAccumulator(self.n, self.params.escape_radius_m, self.dt).result()
        return RunResult(metrics=metrics, settings=self.settings(), finish_time_s=finish, ticks=self.tick,
                         wall_s=wall_s, trajectory=self.record, sysid=self.sysid, formation=self.formation)

    def settings(self) -> dict[str, Any]:
        """Everything needed to reproduce this run."""
        return {"mission": self.mission.name, "seed": self.r.seed, "n_vehicles": self.n,
                "duration_s": self.duration_s, "dt_s": self.dt, "engine": "batch", "wire": self.wire,
                "params": dataclasses.asdict(self.params), "sim": self.mission.sim.model_dump()}


def path_deviation(paths: GuidePathSet, pos_ne_m: FloatArray, path: IntArray, mask: BoolArray) -> float:
    """Largest distance of any masked vehicle from the guide path it follows [m] (0 if none)."""
    rows = np.flatnonzero(mask)
    if len(rows) == 0:
        return 0.0
    return float(paths.distance_to_path(path[rows], pos_ne_m[rows]).max())


def run_batch(mission: Mission, *, seed: int | None = None, duration_s: float | None = None,
              record: bool = False, wire: bool = False,
              progress: Callable[[float], None] | None = None) -> RunResult:
    """Resolve ``mission`` for ``seed`` and fly it with the batch engine."""
    engine = BatchEngine(resolve(mission, seed), duration_s=duration_s, record=record, wire=wire)
    return engine.run(progress)


# -- command line ---------------------------------------------------------------------------------

def versions() -> dict[str, str]:
    """Versions of everything that shapes a result."""
    import scipy

    return {"fcs_companion": __version__, "python": sys.version.split()[0], "numpy": np.__version__,
            "scipy": scipy.__version__, "platform": platform.platform()}


_COUNTS = ("collisions", "escapes", "samples")


def _mean_std(values: list[Any], count: bool) -> tuple[float | None, float | None]:
    """Mean and spread over repetitions. None when a repetition did not measure the metric; a
    count's over every repetition, any other metric's over those where it is defined (nan if none)."""
    if any(v is None for v in values):
        return None, None
    arr = np.asarray(values, dtype=np.float64)
    if count:
        return float(arr.mean()), float(arr.std())
    if not np.isfinite(arr).any():
        return math.nan, math.nan
    return float(np.nanmean(arr)), float(np.nanstd(arr))


def summarise(results: list[RunResult]) -> dict[str, Any]:
    """Means over repetitions of every metric, their spread, and the per-repetition values."""
    per_rep = [r.metrics.as_dict() for r in results]
    both = {k: _mean_std([p[k] for p in per_rep], k in _COUNTS) for k in per_rep[0]}
    mean = {k: m for k, (m, _) in both.items()}
    std = {k: sd for k, (_, sd) in both.items()}
    return {**mean, "std": std, "per_rep": per_rep}


def format_table(summary: dict[str, Any], reps: int) -> str:
    """The metric table of ``fcs-sitl batch`` and ``swarm``: mean and spread of every metric, then
    what each one means, and why a value is nan when it is."""
    over = f"(over {reps} rep{'s' if reps != 1 else ''})"
    lines = [f"{'metric':<16}{'unit':<9}{'mean':>12}{'std':>12}   {over}"]
    for d in GLOSSARY:
        if summary[d.key] is None:  # never a number nobody measured
            lines.append(f"{d.name:<16}{d.unit:<9}{'not measured':>12}")
            continue
        mean, std = (format_value(v, d.decimals) for v in (summary[d.key], summary["std"][d.key]))
        lines.append(f"{d.name:<16}{d.unit:<9}{mean:>12}{std:>12}")
    lines += ["", *glossary_lines()]
    if not summary.get("samples"):
        lines.append("The means are nan because no tick was scored: the run ended before the mission's "
                     "warm-up (sim.warmup_s) was over.")
    elif not np.isfinite(summary["ART_s_per_km"]):
        lines.append("ART is nan because no formation reached the end of its guide path within the run "
                     "(a longer --duration lets them finish).")
    return "\n".join(lines)


def warn_if_unscored(prog: str, duration_s: float, warmup_s: float) -> None:
    """Say so before a run whose every tick falls in the warm-up, which no metric scores."""
    if duration_s <= warmup_s:
        print(f"{prog}: warning: --duration {duration_s:g} s is not longer than the mission's warm-up "
              f"({warmup_s:g} s, sim.warmup_s): no tick will be scored and every mean will be nan",
              file=sys.stderr)


def json_safe(obj: Any) -> Any:
    """The object with non-finite floats as None, so strict JSON writers and readers take it."""
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj


def write_json(path: Path | str, payload: dict[str, Any]) -> None:
    """Write a result file, or standard output for ``-`` (NaN as null, so any JSON reader takes it)."""
    text = json.dumps(json_safe(payload), indent=2) + "\n"
    if str(path) == STDOUT:
        sys.stdout.write(text)
        sys.stdout.flush()
        return
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(text, encoding="utf-8")



def _cmd_batch(args: Any) -> int:
    from fcs_companion.errors import MissionError
    from sitl_harness.progress import progress_bar

    try:
        mission = load_mission(args.mission)
        if args.n is not None:
            mission = with_count(mission, args.n)
    except MissionError as exc:
        for line in exc.problems:
            print(line, file=sys.stderr)
        return 1
    seed0 = mission.sim.seed if args.seed is None else args.seed
    duration = mission.sim.duration_s if args.duration is None else args.duration
    warn_if_unscored("fcs-sitl batch", duration, mission.sim.warmup_s)
    report = report_stream(args.json)
    results = []
    with progress_bar(total=args.reps * duration, unit="sim-s", desc=mission.name) as bar:
        for rep in range(args.reps):
            done = [0.0]

            def tick(t: float, _done: list[float] = done) -> None:
                bar.update(t - _done[0])
                _done[0] = t

            res = run_batch(mission, seed=seed0 + rep, duration_s=duration,
                            record=args.out is not None and rep == 0, wire=args.wire, progress=tick)
            bar.update(duration - done[0])
            results.append(res)
    summary = summarise(results)
    print(format_table(summary, args.reps), file=report)
    settings = {**results[0].settings, "mission_file": str(args.mission), "seeds":
                [seed0 + k for k in range(args.reps)], "reps": args.reps, "versions": versions()}
    payload = {"settings": settings, "metrics": summary}
    if args.json:
        write_json(args.json, payload)
    if args.out:
        from sitl_harness.plots import save_run

        written = save_run(Path(args.out), results[0], mission, payload)
        for p in written:
            print(f"wrote {p}", file=report)
    return 0


def add_run_options(p: Any) -> None:
    """The options ``fcs-sitl batch`` and ``fcs-sitl swarm`` share: mission and size."""
    p.add_argument("mission", help="mission YAML file")
    p.add_argument("--n", type=formation_size, metavar="N",
                   help="vehicles in every formation that gives a count (default: the mission's counts)")


def register(sub: Any) -> None:
    """Add ``fcs-sitl batch``."""
    p = sub.add_parser("batch", help="fly a mission in-process with the batch engine",
                       description="Fly a mission with the batch engine and print the paper's metrics.",
                       epilog="metrics:\n  " + "\n  ".join(glossary_lines()))
    add_run_options(p)
    p.add_argument("--seed", type=seed, metavar="S",
                   help="seed of the first repetition (default: the mission's sim.seed)")
    p.add_argument("--duration", type=positive_float, metavar="S",
                   help="simulated seconds (default: the mission's sim.duration_s)")
    p.add_argument("--reps", type=positive_int, default=1, metavar="R",
                   help="repetitions, with seeds S, S+1, ..., S+R-1")
    p.add_argument("--wire", action="store_true",
                   help="wire-faithful observation: GLOBAL_POSITION_INT quantisation, float32 setpoints")
    add_json(p, "the settings and metrics (means and per repetition)")
    add_out(p, "directory for the trajectory (npz) and plots of the first repetition (default: none)",
            metavar="DIR", type=out_dir)
    p.set_defaults(func=_cmd_batch)
