"""PNG figures of runs: trajectory projections like the paper's Fig. 8.

matplotlib with the Agg backend (no display needed). North is up: east on the
x axis, north on the y axis, equal aspect, metres about the mission origin.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from fcs_companion.geodesy import LocalFrame
from fcs_companion.mission.model import Mission
from fcs_companion.mission.resolve import build_path

if TYPE_CHECKING:
    from sitl_harness.batch import RunResult

__all__ = ["plot_trajectories", "save_run"]


def plot_trajectories(path: Path, mission: Mission, t_s: np.ndarray, pos: np.ndarray, active: np.ndarray,
                      guide_path: np.ndarray, formation: np.ndarray, title: str) -> Path:
    """Trajectory projection: guide paths dashed, each vehicle's track, and the
    samples farther than 0.8 Rtp from the guide path it was following highlighted."""
    o = mission.origin
    frame = LocalFrame(o.lat_deg, o.lon_deg, o.alt_m)
    paths = [build_path(p, frame) for p in mission.guide_paths]
    limit = 0.8 * mission.fcs.trigger_radius_m
    fig, ax = plt.subplots(figsize=(9, 7), dpi=120)
    cmap = plt.get_cmap("tab10")
    n = pos.shape[1]
    far_e, far_n = [], []
    for i in range(n):  # plotting, not a hot path
        on = active[:, i]
        if not on.any():
            continue
        ax.plot(pos[on, i, 1], pos[on, i, 0], lw=0.5, alpha=0.6, color=cmap(int(formation[i]) % 10))
    for p_idx, gp in enumerate(paths):
        sel = active & (guide_path == p_idx)
        pts = pos[sel].reshape(-1, 2)
        if len(pts):
            d = gp.distance_to_path(pts)
            far_e.append(pts[d > limit, 1])
            far_n.append(pts[d > limit, 0])
        closed = np.vstack([gp.waypoints_ne_m, gp.waypoints_ne_m[:1]]) if gp.loop else gp.waypoints_ne_m
        ax.plot(closed[:, 1], closed[:, 0], "k--", lw=1.2, label="guide path" if p_idx == 0 else None)
    if far_e and sum(len(a) for a in far_e):
        ax.scatter(np.concatenate(far_e), np.concatenate(far_n), s=4, c="red", zorder=3,
                   label=f"> 0.8·Rtp = {limit:.0f} m from guide path")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def save_run(out: Path, result: RunResult, mission: Mission, payload: dict[str, Any]) -> list[Path]:
    """Write a run's trajectory (npz), its metrics and settings (json) and its plot (png)."""
    from sitl_harness.batch import write_json

    out.mkdir(parents=True, exist_ok=True)
    written = []
    if result.trajectory is not None:
        arr = result.trajectory.arrays()
        npz = out / "trajectory.npz"
        columns: dict[str, Any] = {"sysid": result.sysid, "formation": result.formation, **arr}
        np.savez_compressed(npz, **columns)
        written.append(npz)
        title = (f"{mission.name}: {len(result.sysid)} vehicles, seed {result.settings['seed']} "
                 f"(fcs-companion {payload['settings']['versions']['fcs_companion']})")
        written.append(plot_trajectories(out / "trajectories.png", mission, arr["t_s"], arr["pos_ne_m"],
                                         arr["active"], arr["guide_path"], result.formation, title))
    js = out / "result.json"
    write_json(js, payload)
    written.append(js)
    return written
