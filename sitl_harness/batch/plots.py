"""PNG figures of runs: trajectory projections like the paper's Fig. 8.

matplotlib with the Agg backend (no display needed). North is up: east on the
x axis, north on the y axis, equal aspect, metres about the mission origin.
Tracks are coloured by the formation each vehicle is in at each moment, so a
split or a merge shows as a change of colour along a track.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from fcs_companion.geodesy import LocalFrame
from fcs_companion.mission.model import Mission
from fcs_companion.mission.resolve import build_path

if TYPE_CHECKING:
    from sitl_harness.batch.results import RunResult

__all__ = ["engine_label", "formation_colour", "plot_trajectories", "save_run", "trajectory_figure"]


def formation_colour(index: int) -> Any:
    """The colour of formation ``index`` in every trajectory plot."""
    return plt.get_cmap("tab10")(index % 10)


def engine_label(settings: dict[str, Any]) -> str:
    """Which engine flew a run, as the plots' titles name it (from its settings)."""
    if settings.get("engine") == "swarm":
        pacing = "lock-step" if settings.get("lockstep", True) else "real time"
        return f"swarm ({pacing}, {settings.get('personality', 'px4')})"
    return "batch --wire" if settings.get("wire") else "batch"


def _tracks(pos: np.ndarray, active: np.ndarray, formation: np.ndarray) -> dict[int, list[np.ndarray]]:
    """Every vehicle's track cut where its formation changes, by formation: (k, 2) east/north polylines.

    A piece runs on to the next piece's first sample, so a track stays joined where its colour changes.
    """
    n_ticks, n = active.shape
    key = np.where(active, formation, -1)
    out: dict[int, list[np.ndarray]] = {}
    for i in range(n):  # plotting, not a hot path
        cuts = np.flatnonzero(np.diff(key[:, i])) + 1
        for a, b in zip(np.r_[0, cuts], np.r_[cuts, n_ticks], strict=True):
            f = int(key[a, i])
            if f < 0:
                continue
            end = b + 1 if b < n_ticks and key[b, i] >= 0 else b
            out.setdefault(f, []).append(pos[a:end, i, ::-1])
    return out


def _ends(ax: Axes, pos: np.ndarray, active: np.ndarray, formation: np.ndarray) -> None:
    """A start marker (open circle) and an end marker (filled square) on every vehicle's track."""
    rows = np.flatnonzero(active.any(axis=0))
    if len(rows) == 0:
        return
    first = active[:, rows].argmax(axis=0)
    last = len(active) - 1 - active[::-1, rows].argmax(axis=0)
    start, end = pos[first, rows], pos[last, rows]
    ax.scatter(start[:, 1], start[:, 0], marker="o", s=22, linewidths=1.0, zorder=4, facecolors="white",
               edgecolors=[formation_colour(int(f)) for f in formation[first, rows]])
    ax.scatter(end[:, 1], end[:, 0], marker="s", s=14, linewidths=0.4, zorder=4, edgecolors="black",
               facecolors=[formation_colour(int(f)) for f in formation[last, rows]])


def _guide_paths(ax: Axes, mission: Mission, pos: np.ndarray, active: np.ndarray,
                 guide_path: np.ndarray) -> list[Any]:
    """The guide paths dashed, and the samples farther than 0.8 Rtp from the path being followed in
    red; returns the legend entries."""
    o = mission.origin
    frame = LocalFrame(o.lat_deg, o.lon_deg, o.alt_m)
    limit = 0.8 * mission.fcs.trigger_radius_m
    far: list[np.ndarray] = []
    for p_idx, spec in enumerate(mission.guide_paths):
        gp = build_path(spec, frame)
        pts = pos[active & (guide_path == p_idx)].reshape(-1, 2)
        if len(pts):
            far.append(pts[gp.distance_to_path(pts) > limit])
        closed = np.vstack([gp.waypoints_ne_m, gp.waypoints_ne_m[:1]]) if gp.loop else gp.waypoints_ne_m
        ax.plot(closed[:, 1], closed[:, 0], "k--", lw=1.0, zorder=2)
    handles: list[Any] = [Line2D([], [], color="black", ls="--", lw=1.0, label="guide path")]
    far_pts = np.concatenate(far) if far else np.zeros((0, 2))
    if len(far_pts):
        handles.append(ax.scatter(far_pts[:, 1], far_pts[:, 0], s=4, c="red", zorder=3,
                                  label=f"> 0.8·Rtp = {limit:.0f} m from guide path"))
    return handles


def trajectory_figure(mission: Mission, t_s: np.ndarray, pos: np.ndarray, active: np.ndarray,
                      guide_path: np.ndarray, formation: np.ndarray, title: str, engine: str) -> Figure:
    """Trajectory projection: guide paths dashed, each vehicle's track coloured by its formation at each
    moment, start (open circle) and end (filled square) markers, the samples farther than 0.8 Rtp from
    the guide path being followed highlighted, a legend of the formations, the engine in the title.

    Args:
        t_s, pos, active, guide_path, formation: the recorded trajectory, (T,), (T, N, 2), (T, N),
            (T, N), (T, N); a (N,) ``formation`` is taken as each vehicle's throughout.
        engine: which engine flew it (:func:`engine_label`).
    """
    form = np.broadcast_to(np.asarray(formation), active.shape)
    fig, ax = plt.subplots(figsize=(9, 7), dpi=120)
    tracks = _tracks(pos, active, form)
    for f, lines in sorted(tracks.items()):
        ax.add_collection(LineCollection(lines, colors=[formation_colour(f)], linewidths=0.8, alpha=0.7))
    _ends(ax, pos, active, form)
    handles: list[Any] = [Line2D([], [], color=formation_colour(f), lw=2.0, label=mission.formations[f].name)
                          for f in sorted(tracks)]
    handles += [Line2D([], [], ls="", marker="o", mfc="white", mec="black", label="start"),
                Line2D([], [], ls="", marker="s", mfc="0.5", mec="black", ms=5, label="end")]
    handles += _guide_paths(ax, mission, pos, active, guide_path)
    ax.autoscale_view()
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(handles=handles, loc="best", fontsize=8, title="colour: formation at each moment",
              title_fontsize=8)
    span = f", t = {t_s[0]:.1f}–{t_s[-1]:.1f} s" if len(t_s) else ""
    ax.set_title(f"{engine}: {title}{span}", fontsize=10)
    fig.tight_layout()
    return fig


def plot_trajectories(path: Path, mission: Mission, t_s: np.ndarray, pos: np.ndarray, active: np.ndarray,
                      guide_path: np.ndarray, formation: np.ndarray, title: str, engine: str) -> Path:
    """:func:`trajectory_figure` written to ``path`` (PNG)."""
    fig = trajectory_figure(mission, t_s, pos, active, guide_path, formation, title, engine)
    try:
        fig.savefig(path)
    finally:
        plt.close(fig)
    return path


def save_run(out: Path, result: RunResult, mission: Mission, payload: dict[str, Any]) -> list[Path]:
    """Write a run's trajectory (npz), its metrics and settings (json) and its plot (png)."""
    from sitl_harness.records import write_json

    out.mkdir(parents=True, exist_ok=True)
    written = []
    if result.trajectory is not None:
        arr = result.trajectory.arrays()
        npz = out / "trajectory.npz"
        columns: dict[str, Any] = {"sysid": result.sysid, **arr}
        np.savez_compressed(npz, **columns)
        written.append(npz)
        title = (f"{mission.name}: {len(result.sysid)} vehicles, seed {result.settings['seed']} "
                 f"(fcs-companion {payload['settings']['versions']['fcs_companion']})")
        written.append(plot_trajectories(out / "trajectories.png", mission, arr["t_s"], arr["pos_ne_m"],
                                         arr["active"], arr["guide_path"], arr["formation"], title,
                                         engine_label(result.settings)))
    js = out / "result.json"
    write_json(js, payload)
    written.append(js)
    return written
