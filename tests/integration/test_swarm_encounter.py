"""Crossing formations over real MAVLink: the escape system keeps them apart.

Experiment 3 at 90 degrees with 10 + 10 vehicles, the mission's seed, flown by
one real companion process per vehicle: in lock-step, over a lossy and late
radio, and on the wall clock. Both formations start 220 m from the crossing
instead of the mission's 500 m, so that the encounter (the formations within
10 m of each other from about 22 s to 35 s) comes within a 38 s flight; the
one-tick reading of the escape system collides there, the default horizon
does not.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fcs_companion.mission import Mission, load_mission, with_count
from sitl_harness.batch.engine import run_batch
from sitl_harness.radio import NetemConfig
from sitl_harness.swarm.run import SwarmOptions, run_swarm

pytestmark = [pytest.mark.integration]

ROOT = Path(__file__).resolve().parents[2]
DURATION_S = 38.0
SEED = 1
START_M = 220.0
"""How far from the crossing both formations start [m] (the mission's 500 m, less about its first 38 s)."""


def _encounter(horizon_s: float | None = None) -> Mission:
    mission = with_count(load_mission(ROOT / "mission_files" / "exp3_angle090.yaml"), 10)
    data = mission.model_dump(mode="python")
    for path, formation, start in zip(data["guide_paths"], data["formations"],
                                      ([-START_M, 0.0], [0.0, -START_M]), strict=True):
        path["points_ne_m"][0] = start
        formation["spawn"]["center_ne_m"] = start
    if horizon_s is not None:
        data["fcs"]["escape_horizon_s"] = horizon_s
    return Mission.model_validate(data)


def _closest_pair_m(pos: np.ndarray) -> tuple[float, float]:
    """(closest approach of any two vehicles, closest approach across the two formations) [m]."""
    diff = pos[:, :, None, :] - pos[:, None, :, :]
    d = np.hypot(diff[..., 0], diff[..., 1])
    n = pos.shape[1]
    d[:, np.arange(n), np.arange(n)] = np.inf
    return float(d.min()), float(d[:, : n // 2, n // 2:].min())


def test_the_encounter_collides_with_the_one_tick_reading_and_not_with_the_horizon() -> None:
    # The scenario is a real test of the escape system: with one tick of look-ahead
    # (the paper's literal reading) these formations collide; with the default horizon not.
    one_tick = run_batch(_encounter(0.1), seed=SEED, duration_s=DURATION_S)
    horizon = run_batch(_encounter(), seed=SEED, duration_s=DURATION_S)
    assert one_tick.metrics.collisions >= 1
    assert horizon.metrics.collisions == 0 and horizon.metrics.escapes > 0


@pytest.mark.slow
@pytest.mark.timeout(400)
@pytest.mark.parametrize("case", ["lockstep", "lossy", "realtime"])
def test_crossing_formations_never_collide_over_mavlink(case: str, tmp_path: Path) -> None:
    options = {
        "lockstep": SwarmOptions(personality="ardupilot"),
        "lossy": SwarmOptions(personality="ardupilot",
                              netem=NetemConfig(loss=0.3, latency_s=0.1, jitter_s=0.05)),
        "realtime": SwarmOptions(personality="ardupilot", realtime=True),
    }[case]
    res = run_swarm(_encounter(), tmp_path, seed=SEED, duration_s=DURATION_S, options=options)
    assert res.trajectory is not None
    pos = res.trajectory.arrays()["pos_ne_m"].astype(float)
    closest, across = _closest_pair_m(pos)
    assert res.metrics.collisions == 0
    assert res.metrics.escapes is not None and res.metrics.escapes > 0  # measured on the companions
    assert closest > 2.0, f"two vehicles came within {closest:.2f} m (contact: 2 m)"
    assert across < 10.0, f"the formations never met (closest {across:.1f} m): no encounter was flown"
