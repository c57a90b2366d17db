"""Trajectory plots and the experiments' count axes: what a reader needs to find on them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.collections import LineCollection, PathCollection

from fcs_companion.mission import Mission, load_mission, resolve, with_count
from sitl_harness.batch.engine import BatchEngine
from sitl_harness.batch.plots import engine_label, formation_colour, trajectory_figure
from sitl_harness.experiments import figures

ROOT = Path(__file__).resolve().parents[3]


@pytest.fixture(scope="module")
def hexagon() -> tuple[Mission, dict[str, np.ndarray]]:
    """Experiment 4 for 60 s: alpha splits at W (into alpha_low) and the halves merge at NW and SW."""
    m = with_count(load_mission(ROOT / "mission_files" / "exp4_hexagon.yaml"), 4)
    res = BatchEngine(resolve(m, 1), duration_s=60.0, record=True).run()
    assert res.trajectory is not None
    return m, res.trajectory.arrays()


def _figure(m: Mission, arr: dict[str, np.ndarray], engine: str) -> Any:
    return trajectory_figure(m, arr["t_s"], arr["pos_ne_m"], arr["active"], arr["guide_path"],
                             arr["formation"], "exp4", engine)


def test_the_legend_names_the_formations_flown_and_the_title_the_engine(hexagon: Any) -> None:
    m, arr = hexagon
    fig = _figure(m, arr, engine_label({"engine": "swarm", "lockstep": True, "personality": "px4"}))
    try:
        ax = fig.axes[0]
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        flown = sorted({int(f) for f in np.unique(arr["formation"][arr["active"]])})
        names = [m.formations[f].name for f in flown]
        assert {"alpha", "alpha_low", "bravo", "charlie"} <= set(names)  # the split has happened
        assert labels[:len(names)] == names
        assert {"start", "end", "guide path"} <= set(labels)
        assert ax.get_title().startswith("swarm (lock-step, px4): exp4")
    finally:
        plt.close(fig)


def test_tracks_change_colour_where_a_vehicle_changes_formation(hexagon: Any) -> None:
    m, arr = hexagon
    fig = _figure(m, arr, "batch")
    try:
        ax = fig.axes[0]
        pieces = {tuple(np.round(c.get_colors()[0][:3], 6)): c.get_segments()
                  for c in ax.collections if isinstance(c, LineCollection)}

        def drawn(name: str) -> list[np.ndarray]:
            f = next(k for k, spec in enumerate(m.formations) if spec.name == name)
            return pieces[tuple(np.round(formation_colour(f)[:3], 6))]

        low = next(k for k, spec in enumerate(m.formations) if spec.name == "alpha_low")
        movers = np.flatnonzero((arr["formation"] == low).any(axis=0))
        assert len(movers) > 0
        for i in movers:  # drawn in alpha up to the split, then in alpha_low from the same point on
            k = int(np.flatnonzero(arr["formation"][:, i] == low)[0])
            split_en = arr["pos_ne_m"][k, i, ::-1]
            assert any(np.allclose(seg[-1], split_en) for seg in drawn("alpha"))
            assert any(np.allclose(seg[0], split_en) for seg in drawn("alpha_low"))
        assert ax.get_title().startswith("batch: exp4")
    finally:
        plt.close(fig)


def test_every_vehicle_has_a_start_and_an_end_marker(hexagon: Any) -> None:
    m, arr = hexagon
    fig = _figure(m, arr, "batch")
    try:
        markers = [c for c in fig.axes[0].collections if isinstance(c, PathCollection)]
        n = arr["pos_ne_m"].shape[1]
        start, end = markers[0].get_offsets(), markers[1].get_offsets()
        assert len(start) == len(end) == n
        first = arr["pos_ne_m"][0]
        np.testing.assert_allclose(np.asarray(start), first[:, ::-1], atol=1e-4)  # (east, north)
        last = np.array([arr["pos_ne_m"][np.flatnonzero(arr["active"][:, i])[-1], i] for i in range(n)])
        np.testing.assert_allclose(np.asarray(end), last[:, ::-1], atol=1e-4)
    finally:
        plt.close(fig)


def test_an_all_zero_count_axis_runs_from_0_to_1(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                                  hexagon: Any) -> None:
    m, _ = hexagon
    records = [{"metrics": {"run_time_s": 100.0 + k, "collisions": 0}, "escape_times_s": [],
                "sim_time_s": 120.0} for k in range(2)]
    cells = [figures.CellData(id=f"n{n}", label=f"N={n}", params={"mission": "exp4_hexagon", "n": n},
                              mission=m, records=records) for n in (3, 4)]
    limits: dict[str, list[tuple[float, float]]] = {}

    def keep(fig: Any, path: Path, caption: str) -> Path:
        limits[path.stem] = [ax.get_ylim() for ax in fig.axes]
        plt.close(fig)
        return path

    monkeypatch.setattr(figures, "_save", keep)
    figures.make_figures(["size", "escape_phases"], cells, tmp_path, "caption")
    assert limits["size"][1] == (0.0, 1.0)  # collisions per run
    assert limits["size"][0][0] > 50  # run time: left to matplotlib
    escape_axes = [v for k, v in limits.items() if k.startswith("escape_phases")]
    assert escape_axes and all(axes[0] == (0.0, 1.0) for axes in escape_axes)


def test_engine_labels() -> None:
    assert engine_label({"engine": "batch", "wire": False}) == "batch"
    assert engine_label({"engine": "batch", "wire": True}) == "batch --wire"
    assert engine_label({"engine": "swarm", "lockstep": False, "personality": "ardupilot"}) == \
        "swarm (real time, ardupilot)"
