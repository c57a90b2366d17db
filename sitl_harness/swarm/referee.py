"""What the swarm orchestrator judges each tick: the vehicles' tasks and the run's score.

:class:`Referee` keeps every companion's trigger state as the companion
computes it (from the same GLOBAL_POSITION_INT), so mission events fire at the
same ticks as in the batch engine, and carries out the task controller's
updates: PARAM_SET to the companion, new limits to the vehicle. It also turns
the companions' escape reports (NAMED_VALUE_INT ``FCS_ESC``, each one's count
since it started) into escape events per tick (:class:`EscapeTally`).

:class:`Scorecard` scores the true states with the batch engine's metrics, in
the batch engine's order: each tick with the task data the vehicles flew it
with, before the referee's updates of that tick.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from fcs_companion.core import GuidePathSet
from fcs_companion.mavlink.link import mavlink
from fcs_companion.mavlink.packets import COMPANION_COMPID
from fcs_companion.mavlink.params import FIELD_PARAMS
from fcs_companion.mission import ResolvedMission, VehicleSpec
from sitl_harness.batch.engine import in_analysed_window, path_deviation
from sitl_harness.batch.events import MissionEvents, TaskUpdate, advance_tasks
from sitl_harness.batch.observation import WireObservation
from sitl_harness.batch.results import Trajectory
from sitl_harness.emulator import VehicleHost
from sitl_harness.metrics import Metrics, MetricsAccumulator

__all__ = ["EscapeTally", "Referee", "Scorecard"]

log = logging.getLogger(__name__)


class EscapeTally:
    """Escape events per tick from the companions' FCS_ESC reports (each one's count since it started)."""

    def __init__(self, n: int) -> None:
        self._last = np.zeros(n, dtype=np.int64)

    def take(self, reports: Sequence[int | None]) -> NDArray[np.int64] | None:
        """Each companion's escape events since the last call; None while one of them has never
        reported (the run's escapes are then not measured)."""
        if any(r is None for r in reports):
            return None
        now = np.asarray(reports, dtype=np.int64)
        # A count below the last one: that companion restarted and counts from 0 again.
        new = np.where(now >= self._last, now - self._last, now)
        self._last = now
        return new


class Referee:
    """The companions' tasks, row by row in sysid order (a :class:`~sitl_harness.batch.events.Fleet`).

    Args:
        resolved: the run's mission, resolved for its seed.
        vehicles: its vehicles in sysid order.
        host: the emulated autopilots, which forward the updates to their companions.
        gcs: the ground station's MAVLink identity the updates are sent with.
        clock: the run's simulated clock (for the log).
    """

    def __init__(self, resolved: ResolvedMission, vehicles: Sequence[VehicleSpec], host: VehicleHost,
                 gcs: mavlink.MAVLink, clock: Callable[[], float]) -> None:
        self.sysid = np.array([v.sysid for v in vehicles], dtype=np.int64)
        self.events = MissionEvents(resolved.mission, resolved.seed, self.sysid)
        self.path_set = GuidePathSet(resolved.paths)
        self.obs = WireObservation(resolved.frame)
        self.formation = np.array([v.formation for v in vehicles], dtype=np.int64)
        self.path = np.array([v.guide_path for v in vehicles], dtype=np.int64)
        self.next_index = np.zeros(len(vehicles), dtype=np.int64)
        self.laps = np.zeros(len(vehicles), dtype=np.int64)
        self.vmax = np.array([v.vmax_mps for v in vehicles])
        self.amax = np.array([v.amax_mps2 for v in vehicles])
        self.altitude = np.array([v.altitude_m for v in vehicles])
        self.updates_sent = 0
        self.escapes = EscapeTally(len(vehicles))
        self._trigger_radius_m = resolved.params.trigger_radius_m
        self._host, self._gcs, self._clock = host, gcs, clock
        self._forms: set[int] = set()

    def judge(self, t_s: float, pos: np.ndarray, vel: np.ndarray,
              active: np.ndarray) -> tuple[np.ndarray, set[int]]:
        """Trigger state from what the companions see, events, updates.

        Returns:
            who finished this tick, and the rows sent a new membership (FCS_FORM), whose
            companions announce it on the swarm link before the next tick.
        """
        self._forms = set()
        obs_pos, _ = self.obs.observe(pos, vel, self.altitude)
        _, done = advance_tasks(self, self.events, self.path_set, obs_pos, active, t_s,
                                self._trigger_radius_m, self._deliver)
        self._host.flush()
        finished = np.zeros(len(self.sysid), dtype=bool)
        finished[done] = True
        return finished, self._forms

    def _deliver(self, u: TaskUpdate) -> None:
        """A task-controller update: PARAM_SET to the companion (from a ground station's
        identity, forwarded by the autopilot), and the vehicle's new limits."""
        i, veh = u.row, self._host.vehicles[u.row]
        sets: list[tuple[str, float]] = [(FIELD_PARAMS[k], v) for k, v in u.params.items()]
        if u.formation is not None:
            self.formation[i] = u.formation
            sets.append(("FCS_FORM", float(u.formation)))
            self._forms.add(i)
        if u.guide_path is not None:
            self.path[i] = u.guide_path
            self.next_index[i], self.laps[i] = 0, 0  # as the companion's FCS_PATH does
            sets.append(("FCS_PATH", float(u.guide_path)))
        if u.vmax_mps is not None:
            self.vmax[i] = u.vmax_mps
            sets.append(("FCS_VMAX", u.vmax_mps))
        if u.amax_mps2 is not None:
            self.amax[i] = u.amax_mps2
            sets.append(("FCS_AMAX", u.amax_mps2))
        if u.vmax_mps is not None or u.amax_mps2 is not None:
            veh.set_limits(float(self.vmax[i]), float(self.amax[i]))  # the vehicle itself changed
        for name, value in sets:
            msg = mavlink.MAVLink_param_set_message(veh.sysid, COMPANION_COMPID, name.encode(), value,
                                                    mavlink.MAV_PARAM_TYPE_REAL32)
            veh.forward(bytes(msg.pack(self._gcs)))
            self.updates_sent += 1
        log.info("t=%.1f %s: sysid %d gets %s", self._clock(), u.source, veh.sysid,
                 ", ".join(f"{k}={v:g}" for k, v in sets))

    def escape_reports(self) -> list[int | None]:
        """Each companion's escape count, from its last FCS_ESC (None: none heard)."""
        return [v.companion_escapes for v in self._host.vehicles]

    def flown_escapes(self, active: np.ndarray) -> NDArray[np.int64] | None:
        """The escapes the companions reported since the last call, of the vehicles that flew the tick
        (None: not measured). A vehicle waiting to join runs its companion, which reads the peers and
        may escape, but its row is not flown: the batch engine computes none for it."""
        new = self.escapes.take(self.escape_reports())
        return None if new is None else np.where(active, new, 0)

    def silent(self) -> list[int]:
        """The sysids whose companion never reported its escapes."""
        return [int(s) for s, c in zip(self.sysid, self.escape_reports(), strict=True) if c is None]


class Scorecard:
    """The run's metrics, finish times and (optionally) trajectory, tick by tick.

    Args:
        resolved: the run's mission, resolved for its seed.
        vehicles: its vehicles in sysid order.
        record: keep the trajectory.
    """

    def __init__(self, resolved: ResolvedMission, vehicles: Sequence[VehicleSpec], record: bool) -> None:
        p = resolved.params
        n = len(vehicles)
        self._resolved = resolved
        self._acc = MetricsAccumulator(n, p.escape_radius_m, p.dt_s)
        self.trajectory = Trajectory() if record else None
        self._radius = np.array([v.radius_m for v in vehicles])
        self.finish_t = np.full(n, np.nan)
        """When each vehicle finished its guide path (NaN: not yet)."""
        self._first_finish = np.inf
        self._max_dev = 0.0

    def running(self) -> np.ndarray:
        """The vehicles that have not finished: a finished one has left the formation flight."""
        return np.isnan(self.finish_t)

    def add_tick(self, t: float, pos: np.ndarray, vel: np.ndarray, prev_vel: np.ndarray, active: np.ndarray,
                 tasks: Referee, escapes: NDArray[np.int64] | None) -> None:
        """Score and record the tick flown to time ``t`` with the task data in ``tasks``."""
        in_window = in_analysed_window(self._resolved.mission.sim, t, self._first_finish)
        self._acc.add_tick(t, pos, vel, prev_vel, tasks.vmax, tasks.amax, self._radius, active, in_window,
                           escapes)
        if in_window:
            self._max_dev = max(self._max_dev, path_deviation(tasks.path_set, pos, tasks.path, active))
        if self.trajectory is not None:
            self.trajectory.add(t, pos, vel, active, tasks.path, tasks.formation)

    def finished(self, t: float, done: np.ndarray) -> None:
        """The vehicles in ``done`` (those not finished before) finished their guide path at ``t``."""
        done = done & self.running()
        self.finish_t[done] = t
        if done.any() and not np.isfinite(self._first_finish):
            self._first_finish = t

    def result(self, sysid: np.ndarray) -> tuple[Metrics, dict[str, float]]:
        """The run's metrics and each formation's finish time (NaN: not every vehicle finished)."""
        mission = self._resolved.mission
        finish = {}
        lengths = {}
        for f, ids in zip(mission.formations, mission.sysids_by_formation(), strict=True):
            ft = self.finish_t[np.isin(sysid, ids)]
            finish[f.name] = float(ft.max()) if len(ft) and np.all(np.isfinite(ft)) else float("nan")
            lengths[f.name] = self._resolved.paths[mission.path_index(f.guide_path)].length_m
        metrics = self._acc.result(run_time_s=finish, path_length_m=lengths,
                                   max_path_deviation_m=self._max_dev)
        return metrics, finish
