"""What a run of the batch engine or the MAVLink swarm produced: its recorded trajectory, its
metrics and settings, and the metric table both commands print."""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sitl_harness.metrics import GLOSSARY, Metrics, format_value, glossary_lines

__all__ = ["RunResult", "Trajectory", "format_table", "summarise", "warn_if_unscored"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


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


