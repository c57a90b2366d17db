"""The figures of a companion-in-the-loop flight, each against its target.

The vehicle's figures are what it did: they are measured on the simulator's true track (ArduCopter
SITL's SIM_STATE, PX4 SIH's HIL_STATE_QUATERNION, the emulator's plant) wherever every vehicle of the
flight has one, with the same figure on the autopilot's estimate (GLOBAL_POSITION_INT, what the
companion flies on) beside it in the note; without a true track, on the estimate, and the note says so.

Windows, per vehicle, from the companion's own log: *navigating* is from its first NAVIGATE to its
FINISHED; *engaged* is from its first NAVIGATE to the end of the recording (hold included).

- cruise speed (<= 1.05 Vmax): 95th percentile of the ground speed while navigating, the fastest
  vehicle's;
- mean speed (>= 0.90 of the batch engine's): mean ground speed while navigating, over the vehicles,
  against the batch engine's for the same mission, each vehicle joining at rest when and where its
  companion engaged (each from its join to its finish);
- cross-track (<= 2 m): one vehicle: largest lateral distance from the guide path while navigating;
  a formation: the companions' own largest offset across V_ref from the track V_ref commanded, while
  navigating (logged as each finished), with the batch engine's track beside it in the note (the
  formation's weave is chaotic, so that distance has no target);
- altitude (<= 1 m): largest deviation from the formation's altitude, from the time the engaged
  vehicle first came within 1 m of it to the end (the companion may engage up to its engage
  tolerance below it and finish the climb);
- stop after finishing (<= 5 s): from FINISHED until the speed stays below 0.3 m/s to the end of
  the recording, the slowest vehicle's;
- separation (>= Re): smallest horizontal distance between two vehicles over the whole recording;
- take-offs aborted (0): vehicles whose take-off, commanded by the operator, never reached 90 % of
  the formation altitude.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from fcs_companion.mission import resolve
from sitl_harness.autopilots.flight import FlightRecord, VehicleRecord
from sitl_harness.batch.engine import BatchEngine

__all__ = ["BatchReference", "Figure", "altitude_deviation_m", "batch_reference", "flight_figures",
           "min_separation_m", "takeoffs_aborted"]

STOP_SPEED_MPS = 0.3
STOP_WITHIN_S = 5.0


@dataclass(frozen=True, slots=True)
class Figure:
    """One measured figure and its target."""

    name: str
    value: float | None
    unit: str
    target: str
    ok: bool | None
    """None: not measurable in this flight (the reason is in ``note``)."""
    note: str = ""

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass
class BatchReference:
    """The batch engine's flight of the same mission from the vehicles' homes."""

    t_s: np.ndarray
    pos_ne_m: np.ndarray
    """(T, N, 2), vehicles in sysid order."""
    active: np.ndarray
    mean_speed_mps: float


def _engagements(rec: FlightRecord) -> dict[int, tuple[float, tuple[float, float]]]:
    """Per sysid: (seconds after the first vehicle's NAVIGATE, position then) of each vehicle's own
    first NAVIGATE; a vehicle that never navigated starts with the first at its home."""
    times = {v.sysid: v.phase_time("NAVIGATE") for v in rec.vehicles}
    first = min((t for t in times.values() if t is not None), default=0.0)
    out: dict[int, tuple[float, tuple[float, float]]] = {}
    for v in rec.vehicles:
        t = times[v.sysid]
        if t is None or len(v.t_s) == 0:
            out[v.sysid] = (0.0, v.home_ne_m)
        else:
            out[v.sysid] = (t - first, (float(np.interp(t, v.t_s, v.pos_ne_m[:, 0])),
                                        float(np.interp(t, v.t_s, v.pos_ne_m[:, 1]))))
    return out


def batch_reference(rec: FlightRecord) -> BatchReference:
    """Fly the flight's mission with the batch engine, each vehicle joining at rest when and where its
    companion engaged (relative to the first): companions engage seconds apart, and a formation whose
    vehicles start together flies another weave, metres across, than one whose middle vehicle starts
    late behind its neighbours."""
    resolved = resolve(rec.mission, rec.settings.seed)
    start = _engagements(rec)
    vehicles = tuple(dataclasses.replace(v, spawn_pos_ne_m=start[v.sysid][1], spawn_vel_ne_mps=(0.0, 0.0),
                                         join_s=start[v.sysid][0]) if v.sysid in start else v
                     for v in resolved.vehicles)
    engine = BatchEngine(dataclasses.replace(resolved, vehicles=vehicles), record=True, metrics=False)
    result = engine.run()
    assert result.trajectory is not None
    arr = result.trajectory.arrays()
    speed = np.hypot(arr["vel_ne_mps"][..., 0], arr["vel_ne_mps"][..., 1])
    means = [float(speed[arr["active"][:, k], k].mean()) for k in range(speed.shape[1])
             if arr["active"][:, k].any()]
    return BatchReference(arr["t_s"], arr["pos_ne_m"].astype(np.float64), arr["active"],
                          float(np.mean(means)) if means else math.nan)


def _window(v: VehicleRecord, start: str, end: str | None) -> np.ndarray:
    t0 = v.phase_time(start)
    if t0 is None or len(v.t_s) == 0:
        return np.zeros(len(v.t_s), dtype=bool)
    t1 = v.phase_time(end) if end is not None else None
    return (v.t_s >= t0) & (v.t_s <= (t1 if t1 is not None else math.inf))


def _speed(v: VehicleRecord) -> np.ndarray:
    return np.hypot(v.vel_ne_mps[:, 0], v.vel_ne_mps[:, 1]) if len(v.t_s) else np.zeros(0)


def _fig(name: str, value: float | None, unit: str, target: str, ok: bool | None, note: str = "") -> Figure:
    if value is not None and not math.isfinite(value):
        value, ok = None, None
    return Figure(name, None if value is None else round(float(value), 3), unit, target, ok, note)


def _cruise(rec: FlightRecord) -> Figure:
    vmax = rec.settings.vmax_mps
    values = [float(np.percentile(_speed(v)[w], 95)) for v in rec.vehicles
              if (w := _window(v, "NAVIGATE", "FINISHED")).any()]
    value = max(values) if values else None
    return _fig("cruise speed", value, "m/s", f"<= {1.05 * vmax:.2f} (Vmax {vmax:g} + 5 %)",
                None if value is None else value <= 1.05 * vmax, "" if values else "no vehicle navigated")


def _mean_speed(rec: FlightRecord, ref: BatchReference) -> Figure:
    values = [float(_speed(v)[w].mean()) for v in rec.vehicles
              if (w := _window(v, "NAVIGATE", "FINISHED")).any()]
    if not values or not math.isfinite(ref.mean_speed_mps):
        return _fig("mean speed / batch", None, "", ">= 0.90", None, "no vehicle navigated")
    ratio = float(np.mean(values)) / ref.mean_speed_mps
    return _fig("mean speed / batch", ratio, "", ">= 0.90", ratio >= 0.90,
                f"{np.mean(values):.2f} m/s against the batch engine's {ref.mean_speed_mps:.2f} m/s")


def _batch_spread_m(rec: FlightRecord, ref: BatchReference) -> float | None:
    """Largest lateral distance while navigating from the batch engine's track of the same vehicle,
    at the same distance along the path."""
    worst: float | None = None
    for k, v in enumerate(sorted(rec.vehicles, key=lambda x: x.sysid)):
        w = _window(v, "NAVIGATE", "FINISHED")
        act = ref.active[:, k]
        if not w.any() or not act.any():
            continue
        north, east = ref.pos_ne_m[act, k, 0], ref.pos_ne_m[act, k, 1]
        order = np.argsort(north, kind="stable")
        lateral = np.abs(v.pos_ne_m[w, 1] - np.interp(v.pos_ne_m[w, 0], north[order], east[order]))
        worst = max(worst or 0.0, float(lateral.max()))
    return worst


def _cross_track(rec: FlightRecord, ref: BatchReference) -> Figure:
    if len(rec.vehicles) == 1:
        # Alone, the FCM flies the guide path itself, north along east = 0.
        v = rec.vehicles[0]
        w = _window(v, "NAVIGATE", "FINISHED")
        worst = float(np.abs(v.pos_ne_m[w, 1]).max()) if w.any() else None
        return _fig("cross-track", worst, "m", "<= 2", None if worst is None else worst <= 2.0,
                    "from the guide path")
    # In a formation the FCM weaves by design, and the weave is chaotic: a tracking lag of a metre
    # moves it by metres further on, so the batch engine's track is no reference to fly. The figure
    # is the companions' own: how far each vehicle strayed across its V_ref from the track V_ref
    # commanded, from the same GLOBAL_POSITION_INT the operator records.
    own = [v.cross_track_m for v in rec.vehicles if v.cross_track_m is not None]
    worst = max(own) if own else None
    spread = _batch_spread_m(rec, ref)
    note = ("from the track each companion's V_ref commanded"
            + ("" if spread is None else f"; {spread:.1f} m from the batch engine's track, no target"))
    if len(own) < len(rec.vehicles):
        return Figure("cross-track", None if worst is None else round(worst, 3), "m", "<= 2", False,
                      f"{len(rec.vehicles) - len(own)} vehicle(s) never finished; {note}")
    return _fig("cross-track", worst, "m", "<= 2", None if worst is None else worst <= 2.0, note)


def altitude_deviation_m(v: VehicleRecord, alt_m: float) -> tuple[float | None, float | None]:
    """(largest distance from ``alt_m`` once the engaged vehicle first came within 1 m of it, distance
    when the companion engaged) [m]; None where the vehicle never got there."""
    engaged = _window(v, "NAVIGATE", None)
    if not engaged.any():
        return None, None
    dz = np.abs(v.alt_m - alt_m)
    at_engage = float(dz[engaged][0])
    inside = np.flatnonzero(engaged & (dz <= 1.0))
    return (float(dz[inside[0]:].max()) if len(inside) else None), at_engage


def _altitude(rec: FlightRecord) -> Figure:
    alt = rec.settings.altitude_m
    pairs = [altitude_deviation_m(v, alt) for v in rec.vehicles]
    engaged = [a for _, a in pairs if a is not None]
    if not engaged:
        return _fig("altitude deviation", None, "m", "<= 1", None, "no vehicle engaged")
    never = [d for d, a in pairs if a is not None and d is None]
    value = max((d for d, _ in pairs if d is not None), default=None)
    note = f"from {alt:g} m once there; engaged up to {max(engaged):.2f} m off it"
    if never:
        return Figure("altitude deviation", None, "m", "<= 1", False,
                      f"{len(never)} vehicle(s) never within 1 m of {alt:g} m; {note}")
    return _fig("altitude deviation", value, "m", "<= 1", None if value is None else value <= 1.0, note)


def _stop_time(v: VehicleRecord) -> float:
    t_fin = v.phase_time("FINISHED")
    if t_fin is None:
        return math.nan
    after = v.t_s >= t_fin
    fast = np.flatnonzero(after & (_speed(v) >= STOP_SPEED_MPS))
    if len(fast) == 0:
        return 0.0
    if fast[-1] == len(v.t_s) - 1:
        return math.inf  # still moving at the end of the recording
    return float(v.t_s[fast[-1] + 1] - t_fin)


def _stop(rec: FlightRecord) -> Figure:
    values = [_stop_time(v) for v in rec.vehicles]
    finished = [x for x in values if not math.isnan(x)]
    if not finished:
        return _fig("stop after finishing", None, "s", f"<= {STOP_WITHIN_S:g}", None, "no vehicle finished")
    value = max(finished)
    note = f"speed < {STOP_SPEED_MPS:g} m/s for the rest of the {rec.settings.hold_s:g} s hold"
    if math.isinf(value):
        return Figure("stop after finishing", None, "s", f"<= {STOP_WITHIN_S:g}", False,
                      f"still >= {STOP_SPEED_MPS:g} m/s at the end of the hold")
    return _fig("stop after finishing", value, "s", f"<= {STOP_WITHIN_S:g}", value <= STOP_WITHIN_S
                and len(finished) == len(values), note)


def min_separation_m(vehicles: list[VehicleRecord], rate_hz: float = 10.0) -> float | None:
    """Smallest horizontal distance between two vehicles, tracks interpolated on a common grid."""
    tracks = [v for v in vehicles if len(v.t_s) > 1]
    if len(tracks) < 2:
        return None
    t0 = max(v.t_s[0] for v in tracks)
    t1 = min(v.t_s[-1] for v in tracks)
    if t1 <= t0:
        return None
    grid = np.arange(t0, t1, 1.0 / rate_hz)
    pos = np.stack([np.column_stack([np.interp(grid, v.t_s, v.pos_ne_m[:, 0]),
                                     np.interp(grid, v.t_s, v.pos_ne_m[:, 1])]) for v in tracks])
    best = math.inf
    for a in range(len(tracks)):
        for b in range(a + 1, len(tracks)):
            best = min(best, float(np.hypot(*(pos[a] - pos[b]).T).min()))
    return best


def _separation(rec: FlightRecord) -> Figure:
    re_m = rec.mission.fcs.escape_radius_m
    value = min_separation_m(rec.vehicles)
    return _fig("separation", value, "m", f">= {re_m:g} (Re)", None if value is None else value >= re_m,
                "" if value is not None else "one vehicle")


def takeoffs_aborted(rec: FlightRecord) -> int:
    """Vehicles never at 90 % of the formation altitude after the operator's take-off."""
    alt = rec.settings.altitude_m
    aborted = 0
    for v in rec.vehicles:
        if v.takeoff_s is None:
            aborted += 1
            continue
        after = v.t_s >= v.takeoff_s
        if not (after.any() and v.alt_m[after].max() >= 0.9 * alt):
            aborted += 1
    return aborted


def flight_figures(rec: FlightRecord, ref: BatchReference) -> list[Figure]:
    """Every figure of one flight: on the true tracks, the estimate's value in each note (module
    docstring)."""
    estimated = _figures(rec, ref)
    true = [v.true_track() for v in rec.vehicles]
    if not rec.vehicles or any(v is None for v in true):
        return [dataclasses.replace(f, note=_joined(f.note, "on the autopilot's estimate: no true track"))
                for f in estimated]
    on_truth = _figures(dataclasses.replace(rec, vehicles=[v for v in true if v is not None]), ref)
    return [_beside(t, e) for t, e in zip(on_truth, estimated, strict=True)]


def _joined(note: str, more: str) -> str:
    return f"{note}; {more}" if note else more


def _beside(true: Figure, estimated: Figure) -> Figure:
    """The true figure, with the estimate's where it differs."""
    if estimated.value == true.value:
        return true
    if estimated.value is None:  # not measurable, or never (the stop): its note says which
        return dataclasses.replace(true, note=_joined(true.note, f"estimate: {estimated.note}"))
    unit = f" {estimated.unit}" if estimated.unit else ""
    return dataclasses.replace(true, note=_joined(true.note, f"estimate {estimated.value:g}{unit}"))


def _figures(rec: FlightRecord, ref: BatchReference) -> list[Figure]:
    aborted = takeoffs_aborted(rec)
    figures = [_cruise(rec), _mean_speed(rec, ref), _cross_track(rec, ref), _altitude(rec), _stop(rec)]
    if len(rec.vehicles) > 1:
        figures.append(_separation(rec))
    figures.append(_fig("take-offs aborted", aborted, "", "0", aborted == 0, f"of {len(rec.vehicles)}"))
    return figures
