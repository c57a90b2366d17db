"""The swarm's response option: the vehicles' limits and response before any companion starts."""

from __future__ import annotations

from pathlib import Path

import pytest

from fcs_companion.mission import load_mission, resolve, with_count
from sitl_harness.swarm.companions import write_companion_mission
from sitl_harness.swarm.run import SwarmOptions, SwarmRun

STRAIGHT = Path(__file__).resolve().parents[3] / "mission_files" / "exp1_straight.yaml"


@pytest.mark.parametrize("personality", ["px4", "ardupilot"])
def test_the_autopilot_response_keeps_the_firmware_limits(personality: str, tmp_path: Path) -> None:
    """With ``plant`` the vehicles' speed and acceleration parameters are the mission's Vmax and Amax
    (the batch engine's vehicles); with ``autopilot`` they stay at the firmware's defaults, as on a
    real vehicle the companion never reconfigures."""
    mission = with_count(load_mission(STRAIGHT), 2)
    resolved = resolve(mission, 3)
    seen = {}
    for response in ("plant", "autopilot"):
        options = SwarmOptions(personality=personality, response=response)
        out = tmp_path / response
        with SwarmRun(resolved, write_companion_mission(mission, out), options, out) as run:
            vehicle = run.host.vehicles[0]
            p = vehicle.personality
            seen[response] = (vehicle.params[p.speed_param], vehicle.params[p.accel_param],
                              vehicle.config.response)
    spec = sorted(resolved.vehicles, key=lambda v: v.sysid)[0]
    defaults = p.default_params()
    assert seen["plant"] == (pytest.approx(spec.vmax_mps), pytest.approx(spec.amax_mps2), "plant")
    assert seen["autopilot"] == (defaults[p.speed_param], defaults[p.accel_param], "autopilot")
