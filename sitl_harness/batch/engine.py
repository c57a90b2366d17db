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
import logging
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fcs_companion.core import (
    FcsParams,
    GuidePathSet,
    NeighbourList,
    compute_accelerations,
    plant_step,
    velocity_disturbance,
)
from fcs_companion.mission import ResolvedMission, resolve
from fcs_companion.mission.model import Mission, SimSection
from sitl_harness.batch.events import MissionEvents, TaskUpdate, advance_tasks
from sitl_harness.batch.observation import ExactObservation, Observation, WireObservation
from sitl_harness.batch.results import RunResult, Trajectory
from sitl_harness.metrics import MetricsAccumulator

__all__ = ["BatchEngine", "in_analysed_window", "path_deviation", "run_batch"]

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

_NOISE_STREAM = 5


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

    # -- the task controller's updates (sitl_harness.batch.events decides them) --------------------------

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
        accel = self.obs.command(accel, self.amax, self.vmax, obs_pos, obs_vel, self.vel, self.active,
                                 self.dt)
        noise = self._disturbance()
        prev_vel = self.vel
        new_pos, new_vel = plant_step(self.pos, self.vel, accel, self.vmax, self.dt, noise)
        act = self.active
        self.pos = np.where(act[:, None], new_pos, self.pos)
        self.vel = np.where(act[:, None], new_vel, self.vel)
        self.tick += 1
        self.t = self.tick * self.dt
        self._measure(prev_vel, escaped)

    def _measure(self, prev_vel: FloatArray, escaped: BoolArray) -> None:
        in_window = in_analysed_window(self.mission.sim, self.t, self.first_finish_s)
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


def in_analysed_window(sim: SimSection, t_s: float, first_finish_s: float) -> bool:
    """Whether the tick flown to ``t_s`` is scored: after the warm-up, and (unless ``sim.window`` is
    ``all``) before the first vehicle finished its guide path (at ``first_finish_s``, inf: none yet)."""
    return t_s >= sim.warmup_s - 1e-9 and (sim.window == "all" or not np.isfinite(first_finish_s))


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


