"""When mission events and parameter updates fire, and for whom.

The task controller's updates of a vehicle's data in flight (docs/mavlink.md: a
split, a merge, new limits, new FCM parameters) come from the mission's
``events`` and from ``sim.param_update_period_s`` (Experiment 5 PU). This
module decides them once, as :class:`TaskUpdate` records; the batch engine
applies a record to its arrays, the swarm orchestrator sends it to the
vehicle's companion as PARAM_SET (and changes the emulated vehicle's limits).
Both therefore see the same updates at the same ticks for a seed.

Random choices are seeded per (vehicle, event, lap), so whether a vehicle
takes part never depends on which other vehicles exist.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from fcs_companion.core import GuidePathSet
from fcs_companion.mission.model import Mission, MissionEvent
from fcs_companion.mission.resolve import draw_limit, limit_rng

__all__ = ["Fleet", "MissionEvents", "TaskUpdate", "advance_tasks"]

_EVENT_STREAM, _UPDATE_STREAM = 3, 4

IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]
FloatArray = NDArray[np.float64]


class Fleet(Protocol):
    """The per-vehicle task data an engine keeps, by row (sysid order)."""

    formation: IntArray
    path: IntArray
    next_index: IntArray
    laps: IntArray


@dataclass(frozen=True, slots=True)
class TaskUpdate:
    """One vehicle's new data (None: unchanged)."""

    row: int
    """The vehicle's row (sysid order)."""
    formation: int | None = None
    guide_path: int | None = None
    """New guide path: its trigger state restarts."""
    vmax_mps: float | None = None
    amax_mps2: float | None = None
    params: dict[str, float] = field(default_factory=dict)
    """FCM parameter changes by FcsParams field name."""
    source: str = ""


class MissionEvents:
    """The mission's events and parameter updates for one run.

    Args:
        mission: the mission.
        seed: the run's seed.
        sysid: every vehicle's sysid, by row.
    """

    def __init__(self, mission: Mission, seed: int, sysid: IntArray) -> None:
        self.mission = mission
        self.seed = seed
        self.sysid = sysid
        self._fired: set[int] = set()
        self._updates = 0
        self.trigger_paths: Sequence[int] = sorted(
            {mission.path_index(e.when.guide_path) for e in mission.events if e.when is not None})
        """Guide paths that have trigger-driven events."""

    def _select(self, k: int, ev: MissionEvent, candidates: BoolArray, formation: IntArray,
                laps: IntArray) -> IntArray:
        sel = candidates.copy()
        if ev.select.formation is not None:
            sel &= formation == self.mission.formation_index(ev.select.formation)
        if ev.select.sysids is not None:
            sel &= np.isin(self.sysid, ev.select.sysids)
        rows = np.flatnonzero(sel)
        if ev.select.probability < 1.0:
            draws = np.array([limit_rng(self.seed, int(self.sysid[i]), _EVENT_STREAM, k,
                                        int(laps[i])).uniform() for i in rows])
            rows = rows[draws < ev.select.probability]
        return rows

    def _updates_for(self, k: int, ev: MissionEvent, rows: IntArray) -> list[TaskUpdate]:
        s = ev.set
        out = []
        for i in rows:  # at event time only, never per tick
            sysid = int(self.sysid[i])
            out.append(TaskUpdate(
                row=int(i),
                formation=None if s.formation is None else self.mission.formation_index(s.formation),
                guide_path=None if s.guide_path is None else self.mission.path_index(s.guide_path),
                vmax_mps=None if s.vmax_mps is None else draw_limit(
                    s.vmax_mps, limit_rng(self.seed, sysid, _EVENT_STREAM, k, 1)),
                amax_mps2=None if s.amax_mps2 is None else draw_limit(
                    s.amax_mps2, limit_rng(self.seed, sysid, _EVENT_STREAM, k, 2)),
                params={} if s.params is None else s.params.model_dump(exclude_none=True),
                source=ev.name or f"event {k}"))
        return out

    def due(self, t_s: float, active: BoolArray, formation: IntArray, laps: IntArray) -> list[TaskUpdate]:
        """Timed events whose time has come, and the periodic parameter update (Experiment 5 PU)."""
        out: list[TaskUpdate] = []
        for k, ev in enumerate(self.mission.events):
            if ev.at_s is not None and k not in self._fired and ev.at_s <= t_s + 1e-9:
                self._fired.add(k)
                out += self._updates_for(k, ev, self._select(k, ev, active, formation, laps))
        period = self.mission.sim.param_update_period_s
        if period is not None and t_s >= (self._updates + 1) * period - 1e-9:
            self._updates += 1
            for i in np.flatnonzero(active):
                veh = self.mission.formations[int(formation[i])].vehicles
                rng = limit_rng(self.seed, int(self.sysid[i]), _UPDATE_STREAM, self._updates)
                out.append(TaskUpdate(row=int(i), vmax_mps=draw_limit(veh.vmax_mps, rng),
                                      amax_mps2=draw_limit(veh.amax_mps2, rng),
                                      source=f"parameter update {self._updates}"))
        return out

    def triggered(self, path_index: int, rows: IntArray, old_k: IntArray, old_lap: IntArray, new_k: IntArray,
                  new_lap: IntArray, formation: IntArray, laps: IntArray) -> list[TaskUpdate]:
        """Trigger-driven events: ``rows`` on guide path ``path_index`` moved from
        (old_lap, old_k) to (new_lap, new_k) this tick."""
        out: list[TaskUpdate] = []
        for k, ev in enumerate(self.mission.events):
            if ev.when is None or self.mission.path_index(ev.when.guide_path) != path_index:
                continue
            ti = ev.when.trigger_index
            crossed = np.where(new_lap > old_lap, (ti >= old_k) | (ti < new_k), (old_k <= ti) & (ti < new_k))
            if crossed.any():
                cand = np.zeros(len(self.sysid), dtype=bool)
                cand[rows[crossed]] = True
                out += self._updates_for(k, ev, self._select(k, ev, cand, formation, laps))
        return out


def advance_tasks(fleet: Fleet, events: MissionEvents, paths: GuidePathSet, obs_pos_ne_m: FloatArray,
                  active: BoolArray, t_s: float, trigger_radius_m: float,
                  apply: Callable[[TaskUpdate], None]) -> tuple[FloatArray, IntArray]:
    """One tick of the vehicles' tasks, the same for the batch engine and the swarm referee.

    Timed events and parameter updates first, then the trigger points of every
    active vehicle (Eq. 6-7, from what the vehicles observe), then the events
    those triggers fire. ``apply`` carries out an update (and, for a new
    ``guide_path``, sets the row's path and resets its trigger state); a vehicle
    moved to another path by a trigger event consumes the new path's nearby
    points at once, as every tick does.

    Returns:
        ``(target, finished)``: each vehicle's trigger point Ptp (NaN where it
        has none) and the rows that finished their guide path this tick.
    """
    n = len(fleet.path)
    for u in events.due(t_s, active, fleet.formation, fleet.laps):
        apply(u)
    target = np.full((n, 2), np.nan)
    live = np.flatnonzero(active)
    if len(live) == 0:
        return target, live
    path = fleet.path[live]
    old_k, old_lap = fleet.next_index[live], fleet.laps[live]
    new_k, new_lap, target[live] = paths.update(path, obs_pos_ne_m[live], old_k, old_lap, trigger_radius_m)
    fleet.next_index[live], fleet.laps[live] = new_k, new_lap
    finished = paths.finished(path, new_k)
    rerouted = np.zeros(n, dtype=bool)
    for p_idx in events.trigger_paths:
        on = path == p_idx
        for u in events.triggered(p_idx, live[on], old_k[on], old_lap[on], new_k[on], new_lap[on],
                                  fleet.formation, fleet.laps):
            apply(u)
            rerouted[u.row] |= u.guide_path is not None
    moved = np.flatnonzero(rerouted)
    if len(moved):
        zero = np.zeros(len(moved), dtype=np.int64)
        k, lap, target[moved] = paths.update(fleet.path[moved], obs_pos_ne_m[moved], zero, zero,
                                             trigger_radius_m)
        fleet.next_index[moved], fleet.laps[moved] = k, lap
    return target, np.setdiff1d(live[finished], moved)
