"""From a validated mission to the numbers a run flies with.

Every random draw is seeded per vehicle from ``(seed, purpose, sysid)``, so a
vehicle's limits are the same whether the batch engine draws all of them or a
companion daemon draws only its own, and adding a vehicle never changes the
others' draws.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import ValidationError

from fcs_companion.core import FcsParams, GuidePath
from fcs_companion.errors import MissionError, ParameterError
from fcs_companion.geodesy import LocalFrame
from fcs_companion.mission.limits import MAX_OFFSET_M, MAX_PATH_LENGTH_M, MAX_TRIGGER_POINTS
from fcs_companion.mission.model import GuidePathSpec, Limit, Mission, Spawn

__all__ = ["ResolvedMission", "VehicleSpec", "build_path", "draw_limit", "limit_rng", "resolve", "with_count"]

# Purposes of the per-vehicle random streams (the second seed word).
_LIMITS, _SPAWN, _EVENT, _UPDATE = 1, 2, 3, 4


def limit_rng(seed: int, sysid: int, purpose: int = _LIMITS, *extra: int) -> np.random.Generator:
    """The random stream of one vehicle for one purpose (limits, spawn, events, updates)."""
    return np.random.default_rng([seed, purpose, sysid, *extra])


def draw_limit(limit: Limit, rng: np.random.Generator) -> float:
    """A number is itself; a [low, high] range is drawn uniformly."""
    if isinstance(limit, tuple):
        return float(rng.uniform(limit[0], limit[1]))
    return float(limit)


@dataclass(frozen=True, slots=True)
class VehicleSpec:
    """One vehicle as a run starts it."""

    sysid: int
    formation: int
    """Index into ``mission.formations``."""
    guide_path: int
    """Index into ``mission.guide_paths``."""
    vmax_mps: float
    amax_mps2: float
    radius_m: float
    altitude_m: float
    spawn_pos_ne_m: tuple[float, float]
    spawn_vel_ne_mps: tuple[float, float]
    join_s: float
    """Mission time the vehicle appears (harness)."""


@dataclass(frozen=True, slots=True)
class ResolvedMission:
    """A mission with its geometry built and its vehicles drawn for one seed."""

    mission: Mission
    seed: int
    frame: LocalFrame
    params: FcsParams
    paths: tuple[GuidePath, ...]
    vehicles: tuple[VehicleSpec, ...]

    def vehicle(self, sysid: int) -> VehicleSpec:
        """The vehicle with this sysid (KeyError if none)."""
        for v in self.vehicles:
            if v.sysid == sysid:
                return v
        raise KeyError(sysid)

    def arrays(self) -> dict[str, NDArray[Any]]:
        """Column arrays of the vehicle table, in vehicle order."""
        vs = self.vehicles
        return {
            "sysid": np.array([v.sysid for v in vs], dtype=np.int64),
            "formation": np.array([v.formation for v in vs], dtype=np.int64),
            "guide_path": np.array([v.guide_path for v in vs], dtype=np.int64),
            "vmax_mps": np.array([v.vmax_mps for v in vs], dtype=np.float64),
            "amax_mps2": np.array([v.amax_mps2 for v in vs], dtype=np.float64),
            "radius_m": np.array([v.radius_m for v in vs], dtype=np.float64),
            "altitude_m": np.array([v.altitude_m for v in vs], dtype=np.float64),
            "pos_ne_m": np.array([v.spawn_pos_ne_m for v in vs], dtype=np.float64).reshape(-1, 2),
            "vel_ne_mps": np.array([v.spawn_vel_ne_mps for v in vs], dtype=np.float64).reshape(-1, 2),
            "join_s": np.array([v.join_s for v in vs], dtype=np.float64),
        }


def _check_size(spec: GuidePathSpec, pts: NDArray[np.float64]) -> int:
    """The path's trigger point count, ``ceil(length / spacing) + 1`` at most, computed before
    any point exists; ParameterError (named after the spec's field) past a limit."""
    if spec.points_latlon_deg is not None:
        far = np.max(np.abs(pts), axis=1)
        k = int(np.argmax(far))
        if not far[k] <= MAX_OFFSET_M:  # also NaN from a conversion
            raise ParameterError("points_latlon_deg", spec.points_latlon_deg[k],
                                 f"vertex {k} lies {far[k] / 1000:.0f} km north or east of the origin; "
                                 f"every vertex lies within {MAX_OFFSET_M / 1000:g} km of it")
    closed = np.vstack([pts, pts[:1]]) if spec.loop else pts
    length = float(np.hypot(*np.diff(closed, axis=0).T).sum())
    field = "points_latlon_deg" if spec.points_latlon_deg is not None else "points_ne_m"
    if length > MAX_PATH_LENGTH_M:
        raise ParameterError(field, f"{length:.0f} m", f"the path is {length:.0f} m long; a guide path "
                                                       f"is at most {MAX_PATH_LENGTH_M:.0f} m")
    count = math.ceil(length / spec.trigger_spacing_m) + 1
    if count > MAX_TRIGGER_POINTS:
        raise ParameterError("trigger_spacing_m", spec.trigger_spacing_m,
                             f"{length:.0f} m cut every {spec.trigger_spacing_m:g} m gives {count} trigger "
                             f"points, at most {MAX_TRIGGER_POINTS} per path: make trigger_spacing_m >= "
                             f"{_round_up(length / (MAX_TRIGGER_POINTS - 1))}")
    return count


def _round_up(x: float) -> str:
    """``x`` rounded up to 3 significant digits, as text."""
    scale = 10.0 ** (math.floor(math.log10(x)) - 2)
    return f"{math.ceil(x / scale) * scale:.3g}"


def _vertices_ne(spec: GuidePathSpec, frame: LocalFrame) -> NDArray[np.float64]:
    """The path's vertices in north/east metres, converting lat/lon ones about the origin."""
    if spec.points_ne_m is not None:
        return np.asarray(spec.points_ne_m, dtype=np.float64)
    ll = np.asarray(spec.points_latlon_deg, dtype=np.float64)
    return frame.to_ned(ll[:, 0], ll[:, 1], np.full(len(ll), frame.alt_m))[:, :2]


def build_path(spec: GuidePathSpec, frame: LocalFrame) -> GuidePath:
    """A guide path in north/east metres, converting lat/lon vertices about the origin.

    Raises:
        ParameterError: a lat/lon vertex too far from the origin, a path too long or one with
            too many trigger points (checked before they are made; ``name`` is the spec's field).
    """
    pts = _vertices_ne(spec, frame)
    _check_size(spec, pts)
    return GuidePath(pts, spec.trigger_spacing_m, spec.loop)


def _spawn(spawn: Spawn, n: int, rng: np.random.Generator) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Positions uniform in the spawn disc, at least ``min_spacing_m`` apart; random velocities.

    Rejection sampling, one vehicle at a time (start-up only, not a hot path).
    If the disc is too crowded for the spacing after many tries, the spacing
    requirement is dropped from that vehicle on: a full disc stays full, and
    trying again for each of thousands of vehicles would take minutes.
    """
    centre = np.asarray(spawn.center_ne_m, dtype=np.float64)
    pos = np.zeros((n, 2))
    full = False
    for k in range(n):
        for _ in range(1 if full else 200):
            r = spawn.radius_m * np.sqrt(rng.uniform())
            a = rng.uniform(0.0, 2.0 * np.pi)
            cand = centre + r * np.array([np.cos(a), np.sin(a)])
            if full or k == 0 or np.min(np.hypot(*(pos[:k] - cand).T)) >= spawn.min_spacing_m:
                break
        else:
            full = True
        pos[k] = cand
    speed = rng.uniform(spawn.speed_mps[0], spawn.speed_mps[1], n)
    heading = rng.uniform(0.0, 2.0 * np.pi, n)
    return pos, np.stack([speed * np.cos(heading), speed * np.sin(heading)], axis=1)


def resolve(mission: Mission, seed: int | None = None) -> ResolvedMission:
    """Build guide paths and draw every vehicle's limits and spawn state for ``seed``.

    ``seed`` defaults to the mission's ``sim.seed``.
    """
    seed = mission.sim.seed if seed is None else seed
    o = mission.origin
    frame = LocalFrame(o.lat_deg, o.lon_deg, o.alt_m)
    paths = tuple(build_path(p, frame) for p in mission.guide_paths)
    vehicles: list[VehicleSpec] = []
    for fi, (form, ids) in enumerate(zip(mission.formations, mission.sysids_by_formation(), strict=True)):
        pos, vel = _spawn(form.spawn, len(ids), np.random.default_rng([seed, _SPAWN, fi]))
        overrides = {o.sysid: o for o in form.vehicles.overrides}
        for k, sysid in enumerate(ids):
            rng = limit_rng(seed, sysid)
            vmax = draw_limit(form.vehicles.vmax_mps, rng)
            amax = draw_limit(form.vehicles.amax_mps2, rng)
            radius = form.vehicles.radius_m
            ov = overrides.get(sysid)
            if ov is not None:
                vmax = ov.vmax_mps or vmax
                amax = ov.amax_mps2 or amax
                radius = ov.radius_m or radius
            vehicles.append(VehicleSpec(
                sysid=sysid, formation=fi, guide_path=mission.path_index(form.guide_path),
                vmax_mps=vmax, amax_mps2=amax, radius_m=radius, altitude_m=form.altitude_m,
                spawn_pos_ne_m=(float(pos[k, 0]), float(pos[k, 1])),
                spawn_vel_ne_mps=(float(vel[k, 0]), float(vel[k, 1])),
                join_s=form.spawn.start_s + k * form.spawn.join_interval_s))
    return ResolvedMission(mission, seed, frame, mission.fcs.to_params(mission.rate_hz), paths,
                           tuple(vehicles))


def with_count(mission: Mission, n: int) -> Mission:
    """The mission with every formation's size set to ``n`` vehicles (``--n``).

    Formations that start empty (``count: 0``, the destinations of splits) stay
    empty: they are filled in flight by events, and growing them would put
    vehicles on the map that the scenario never meant to start. A mission that
    lists explicit sysids anywhere is refused, since its ids say who flies.
    """
    for form in mission.formations:
        if form.vehicles.sysids is not None:
            raise MissionError([f"--n cannot resize formation {form.name!r}: it lists explicit sysids"])
    if n < 1:
        raise MissionError([f"--n {n}: the formation size must be at least 1"])
    data = mission.model_dump(mode="python")
    for form in data["formations"]:
        if form["vehicles"]["count"] != 0:
            form["vehicles"]["count"] = n
    try:
        return Mission.model_validate(data)
    except ValidationError as exc:
        raise MissionError([_n_problem(n, e) for e in exc.errors(include_url=False)]) from None


def _n_problem(n: int, err: Any) -> str:
    """One pydantic error of a resized mission as a line: ``--n N: field.path: what is wrong``."""
    where = ".".join(map(str, err["loc"]))
    msg = str(err["msg"]).removeprefix("Value error, ")
    return f"--n {n}: {where}: {msg}" if where else f"--n {n}: {msg}"
