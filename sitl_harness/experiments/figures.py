"""The experiments' figures, made from stored task records (``fcs-sitl experiment``).

The kinds the paper shows:

- ``trajectories``: trajectory projections of repetition 0 of a cell (Figs. 8, 12, 16, 19),
  through :func:`sitl_harness.batch.plots.plot_trajectories`;
- ``time_curves``: AMD(t), AVCR(t), AVIR(t), one line per cell (Fig. 10);
- ``phase_curves``: AMD and AWR against the time phase t / run time for 0.2-0.8 (Figs. 13, 14);
- ``escape_phases``: escape triggers per time phase, mean per run (Fig. 17);
- ``size``: run time and collision count against the vehicle count (Fig. 9).

Curves are means over repetitions. Cells are grouped into one figure per
combination of the parameters other than the line parameter (``n`` when the
experiment sweeps it). Every figure carries the command and seed that made it.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from fcs_companion.mission import Mission
from sitl_harness.batch.plots import plot_trajectories
from sitl_harness.metrics import escape_phase_histogram

__all__ = ["PHASE_BINS", "CellData", "make_figures"]

PHASE_BINS = np.round(np.arange(0.2, 0.8 + 1e-9, 0.05), 2)
"""Edges of the time-phase bins of the phase curves (Figs. 13, 14 span 0.2-0.8)."""
_ESCAPE_BINS = 10


@dataclass(frozen=True)
class CellData:
    """A cell as the figures see it: its parameters, mission and records (rep order)."""

    id: str
    label: str
    params: dict[str, Any]
    mission: Mission
    records: list[dict[str, Any]]


def _groups(cells: Sequence[CellData], line_key: str) -> list[tuple[str, list[CellData]]]:
    """Cells grouped by every parameter except ``line_key``, in table order."""
    out: dict[str, list[CellData]] = {}
    for c in cells:
        rest = {k: v for k, v in c.params.items() if k != line_key}
        key = ", ".join(f"{k.rsplit('.', 1)[-1]}={v}" if k != "mission" else str(v) for k, v in rest.items())
        out.setdefault(key, []).append(c)
    return list(out.items())


def _line_key(cells: Sequence[CellData]) -> str:
    keys = list(cells[0].params) if cells else []
    return "n" if "n" in keys else keys[-1] if keys else "mission"


def _line_label(cell: CellData, key: str) -> str:
    v = cell.params.get(key)
    return f"N={v}" if key == "n" else f"{key.rsplit('.', 1)[-1]}={v}"


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.-]+", "_", text.replace("=", "")).strip("_")[:80] or "all"


def _save(fig: Figure, path: Path, caption: str) -> Path:
    fig.text(0.5, 0.005, caption, ha="center", va="bottom", fontsize=7, color="0.3")
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(path)
    plt.close(fig)
    return path


def _count_axis(ax: Axes) -> None:
    """A count axis from 0; with nothing counted, up to 1 (not matplotlib's -0.05..0.05 about 0)."""
    ax.set_ylim(0.0, max(1.0, ax.get_ylim()[1]))


def _mean_curve(records: Sequence[dict[str, Any]], key: str) -> tuple[np.ndarray, np.ndarray]:
    """The mean over repetitions of a stored curve, aligned on the bin times."""
    sums: dict[float, list[float]] = {}
    for r in records:
        for t, v in zip(r["series"]["t_s"], r["series"][key], strict=True):
            if v is not None and math.isfinite(v):
                sums.setdefault(float(t), []).append(float(v))
    t = np.array(sorted(sums))
    return t, np.array([np.mean(sums[x]) for x in t])


def _phase_curve(records: Sequence[dict[str, Any]], key: str) -> np.ndarray:
    """Mean of ``key`` per time-phase bin (t / the run's simulated time), averaged over repetitions."""
    per_rep = []
    for r in records:
        t = np.asarray(r["series"]["t_s"], dtype=np.float64)
        v = np.asarray([math.nan if x is None else x for x in r["series"][key]], dtype=np.float64)
        phase = t / float(r["sim_time_s"])
        idx = np.digitize(phase, PHASE_BINS) - 1
        row = [np.nanmean(v[idx == b]) if np.isfinite(v[idx == b]).any() else math.nan
               for b in range(len(PHASE_BINS) - 1)]
        per_rep.append(row)
    arr = np.asarray(per_rep, dtype=np.float64)
    finite = np.isfinite(arr)
    return np.where(finite.any(axis=0), np.nansum(arr, axis=0) / np.maximum(finite.sum(axis=0), 1), np.nan)


def _trajectories(cells: Sequence[CellData], out: Path, caption: str,
                  select: dict[str, list[Any]]) -> list[Path]:
    written = []
    for c in cells:
        if any(c.params.get(k) not in v for k, v in select.items()):
            continue
        traj = c.records[0].get("trajectory") if c.records else None
        if not traj:
            continue
        pos = np.asarray(traj["pos_ne_m"], dtype=np.float64)
        if pos.size == 0:
            continue
        title = f"{c.label}: trajectories of repetition 0 (seed {c.records[0]['seed']})\n{caption}"
        active = np.asarray(traj["active"], dtype=bool)
        # Membership per stored sample (T, N); a record with one formation per vehicle is drawn with it.
        # Experiment tasks fly with the batch engine (run_task).
        written.append(plot_trajectories(out / f"trajectories_{c.id}.png", c.mission, np.asarray(traj["t_s"]),
                                         pos, active, np.asarray(traj["guide_path"]),
                                         np.asarray(traj["formation"]), title, "batch"))
    return written


def _time_curves(cells: Sequence[CellData], out: Path, caption: str) -> list[Path]:
    line = _line_key(cells)
    written = []
    for group, members in _groups(cells, line):
        fig, axes = plt.subplots(3, 1, figsize=(8, 9), dpi=110, sharex=True)
        for c in members:
            for ax, key in zip(axes, ("AMD", "AVCR", "AVIR"), strict=True):
                t, y = _mean_curve(c.records, key)
                ax.plot(t, y, lw=1.0, label=_line_label(c, line))
        for ax, key, unit in zip(axes, ("AMD", "AVCR", "AVIR"), (" [m]", "", ""), strict=True):
            ax.set_ylabel(key + unit)
            ax.grid(True, alpha=0.3)
        axes[0].legend(fontsize=7, ncol=5)
        axes[-1].set_xlabel("t [s]")
        axes[0].set_title(f"{group}: metrics over time (mean over repetitions)", fontsize=10)
        written.append(_save(fig, out / f"time_curves_{_slug(group)}.png", caption))
    return written


def _phase_curves(cells: Sequence[CellData], out: Path, caption: str) -> list[Path]:
    line = _line_key(cells)
    centres = (PHASE_BINS[:-1] + PHASE_BINS[1:]) / 2
    written = []
    for group, members in _groups(cells, line):
        fig, axes = plt.subplots(1, 2, figsize=(11, 4.5), dpi=110)
        for c in members:
            for ax, key in zip(axes, ("AMD", "AWR"), strict=True):
                ax.plot(centres, _phase_curve(c.records, key), marker="o", ms=3, lw=1.0,
                        label=_line_label(c, line))
        for ax, key, unit in zip(axes, ("AMD", "AWR"), (" [m]", ""), strict=True):
            ax.set_xlabel("time phase (t / run time)")
            ax.set_ylabel(key + unit)
            ax.set_xlim(0.2, 0.8)
            ax.grid(True, alpha=0.3)
        axes[0].legend(fontsize=7)
        fig.suptitle(f"{group}: AMD and AWR over the time phase", fontsize=10)
        written.append(_save(fig, out / f"phase_curves_{_slug(group)}.png", caption))
    return written


def _escape_phases(cells: Sequence[CellData], out: Path, caption: str) -> list[Path]:
    line = _line_key(cells)
    written = []
    for group, members in _groups(cells, line):
        fig, ax = plt.subplots(figsize=(9, 4.5), dpi=110)
        width = 0.1 / max(1, len(members))
        for k, c in enumerate(members):
            counts = np.zeros(_ESCAPE_BINS)
            edges = np.linspace(0, 1, _ESCAPE_BINS + 1)
            for r in c.records:
                h, edges = escape_phase_histogram(r["escape_times_s"], float(r["sim_time_s"]), _ESCAPE_BINS)
                counts += h
            ax.bar(edges[:-1] + (k + 0.5) * width, counts / max(1, len(c.records)), width=width,
                   label=_line_label(c, line))
        ax.set_xlabel("time phase (t / run time)")
        ax.set_ylabel("escape triggers per run")
        ax.set_xlim(0, 1)
        _count_axis(ax)
        ax.grid(True, axis="y", alpha=0.3)
        ax.legend(fontsize=7)
        ax.set_title(f"{group}: escape triggers per time phase (mean per repetition)", fontsize=10)
        written.append(_save(fig, out / f"escape_phases_{_slug(group)}.png", caption))
    return written


def _size(cells: Sequence[CellData], out: Path, caption: str) -> list[Path]:
    line = _line_key(cells)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5), dpi=110)
    for group, members in _groups(cells, line):
        xs = [c.params[line] if line == "n" else k for k, c in enumerate(members)]
        for ax, key in zip(axes, ("run_time_s", "collisions"), strict=True):
            vals = [[r["metrics"][key] for r in c.records] for c in members]
            mean = [np.nanmean(np.asarray(v, dtype=np.float64)) if np.isfinite(np.asarray(
                v, dtype=np.float64)).any() else np.nan for v in vals]
            std = [np.nanstd(np.asarray(v, dtype=np.float64)) if np.isfinite(np.asarray(
                v, dtype=np.float64)).any() else np.nan for v in vals]
            ax.errorbar(xs, mean, yerr=std, marker="o", ms=3, capsize=2, lw=1.0, label=group)
    axes[0].set_ylabel("run time [s] (last vehicle finished)")
    axes[1].set_ylabel("collisions per run")
    _count_axis(axes[1])
    for ax in axes:
        ax.set_xlabel("vehicles per formation N" if line == "n" else "cell")
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("run time and collisions by formation size (mean ± std over repetitions)", fontsize=10)
    return [_save(fig, out / "size.png", caption)]


def make_figures(kinds: Sequence[str], cells: Sequence[CellData], out: Path, caption: str, *,
                 trajectory_cells: dict[str, list[Any]] | None = None) -> list[Path]:
    """Write the PNG figures of ``kinds`` into ``out``; returns the files written."""
    if not cells:
        return []
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for kind in kinds:
        if kind == "trajectories":
            written += _trajectories(cells, out, caption, trajectory_cells or {})
        elif kind == "time_curves":
            written += _time_curves(cells, out, caption)
        elif kind == "phase_curves":
            written += _phase_curves(cells, out, caption)
        elif kind == "escape_phases":
            written += _escape_phases(cells, out, caption)
        elif kind == "size":
            written += _size(cells, out, caption)
        else:
            raise ValueError(f"unknown figure kind {kind!r}")
    return written
