"""A cell of each experiment flown by the real MAVLink swarm.

Each cell is flown once through ``fcs-sitl swarm`` (lock-step, one companion
process per vehicle) and its metrics must lie within the spread of the batch
engine's repetitions of the same cell, flown as the companions fly it
(``--wire``): the experiments exercise the real daemon, not only the batch
engine.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fcs_companion.mission import Mission, load_mission, with_count
from sitl_harness.batch.engine import run_batch
from sitl_harness.swarm.run import SwarmOptions, run_swarm

pytestmark = [pytest.mark.integration]

MISSIONS = Path(__file__).resolve().parents[2] / "mission_files"
BATCH_SEEDS = range(1, 7)


def _cell(file: str, n: int, duration_s: float, fcs: dict[str, Any] | None = None,
          path: list[list[float]] | None = None, **sim: Any) -> Mission:
    data = with_count(load_mission(MISSIONS / file), n).model_dump(mode="python")
    data["sim"].update(duration_s=duration_s, **sim)
    data["fcs"].update(fcs or {})
    if path is not None:
        data["guide_paths"][0]["points_ne_m"] = path
    return Mission.model_validate(data)


CELLS = {
    # Experiment 1's straight path is flown by the swarm in test_swarm.py (bit-identical to --wire).
    "exp2 convergence, 10 vehicles": _cell("exp1_straight.yaml", 10, 40.0, path=[[0, 0], [2500, 0]],
                                           warmup_s=0.0, window="all", stop_when_finished=False),
    "exp3 at 90°, 5 + 5 vehicles": _cell("exp3_angle090.yaml", 5, 100.0),
    "exp4 hexagon, 3 x 5 vehicles": _cell("exp4_hexagon.yaml", 5, 70.0),  # the splits at W, NW, SW, NE, SE
    "exp5 circle, noise 0.10, 10 vehicles": _cell("exp5_circle.yaml", 10, 40.0, disturbance=0.10),
    "ablation without linear separation, 10 vehicles": _cell(
        "exp5_circle.yaml", 10, 40.0, fcs={"linear_separation": False}, disturbance=0.10),
}


@pytest.mark.timeout(600)
@pytest.mark.parametrize("name", list(CELLS))
def test_a_swarm_run_lies_within_the_batch_engines_spread(name: str, tmp_path: Path) -> None:
    mission = CELLS[name]
    # The batch engine as the companions fly: GLOBAL_POSITION_INT's resolution, V_ref setpoints and the
    # autopilot's velocity loop, which rejects a disturbance the exact engine lets the velocity keep.
    batch = [run_batch(mission, seed=s, wire=True).metrics.as_dict() for s in BATCH_SEEDS]
    swarm = run_swarm(mission, tmp_path, seed=1, options=SwarmOptions(personality="ardupilot"),
                      record=False).metrics.as_dict()
    for key in ("AMD", "AVIR", "AWR", "AVCR"):
        values = np.array([b[key] for b in batch])
        mean, std = float(values.mean()), float(values.std())
        allowed = 3.0 * std + 0.05 * abs(mean) + 1e-3
        assert abs(swarm[key] - mean) <= allowed, (
            f"{name}: {key} swarm {swarm[key]:.4f}, batch {mean:.4f} ± {std:.4f} over {len(values)} seeds")
    assert swarm["collisions"] <= max(b["collisions"] for b in batch) + 2
