"""``fcs-sitl swarm --fault``: every fault kind against real companion processes, lock-step, and one
run on the wall clock; each test asserts the fault's observed effect."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from fcs_companion.mission import load_mission, resolve, with_count
from sitl_harness.batch.results import RunResult
from sitl_harness.emulator import personality_by_name
from sitl_harness.swarm.companions import write_companion_mission
from sitl_harness.swarm.faults import check_faults, parse_fault
from sitl_harness.swarm.run import CONTROLLED_MODE, SwarmOptions, SwarmRun

pytestmark = [pytest.mark.integration]

ROOT = Path(__file__).resolve().parents[2]
STRAIGHT = ROOT / "mission_files" / "exp1_straight.yaml"


def _fly(out: Path, n: int, duration_s: float, faults: list[str], personality: str,
         realtime: bool = False, speed: float = 1.0) -> tuple[RunResult, SwarmRun]:
    """Fly ``n`` vehicles of the straight mission with ``faults``; the run is returned closed, for its
    vehicles' and radio's final state."""
    mission = with_count(load_mission(STRAIGHT), n)
    checked = check_faults([parse_fault(f) for f in faults], range(1, n + 1), duration_s,
                           personality_by_name(personality).modes, CONTROLLED_MODE[personality])
    options = SwarmOptions(personality=personality, realtime=realtime, speed=speed, faults=tuple(checked))
    resolved = resolve(mission, 3)
    with SwarmRun(resolved, write_companion_mission(mission, out), options, out) as run:
        result = run.fly(duration_s)
    return result, run


def _fault(result: RunResult, text: str) -> dict[str, Any]:
    (entry,) = [f for f in result.settings["faults"] if f["fault"] == text]
    return entry


def _phases_of(entry: dict[str, Any], sysid: int) -> list[str]:
    return [c["to"] for c in entry["phase_changes"] if c["sysid"] == sysid]


@pytest.mark.timeout(300)
def test_kill_restart_and_mode_override_in_lock_step(tmp_path: Path) -> None:
    result, run = _fly(tmp_path, 3, 14.0, ["kill:1@3s", "restart:1@6s", "mode-override:2=LOITER@3s"], "px4")
    assert result.ticks == 140  # the run went on to its end
    # The death is recorded with its time, vehicle and exit status.
    assert result.settings["companion_exits"] == [
        {"t_s": 3.0, "sysid": 1, "status": "killed by SIGKILL", "killed": True}]
    kill = _fault(result, "kill:1@3s")
    assert _phases_of(kill, 1)[0] == "none"
    assert kill["max_setpoint_gap_s"]["1"] >= 2.9  # no setpoints from a dead companion until the restart
    # The restart rejoins the swarm (the radio relays it from its new port) and, the vehicle being in
    # the air, waits for the operator: it never navigates again, and PX4 stays in its POSCTL failsafe.
    restart = _fault(result, "restart:1@6s")
    assert restart["heard_from_hit"]["after"] > 100
    phases = _phases_of(restart, 1)
    assert phases[-1] == "ENGAGE" and "NAVIGATE" not in phases and "LOST" not in phases
    assert run.host.vehicles[0].mode == "POSCTL"
    # The ground station's Hold (AUTO.LOITER; PX4 without RC refuses POSCTL in the air): OVERRIDDEN
    # within a tick, no setpoint and no mode request after it.
    override = _fault(result, "mode-override:2=LOITER@3s")
    assert override["phase_changes"] == [{"t_s": 3.1, "sysid": 2, "from": "NAVIGATE", "to": "OVERRIDDEN"}]
    assert override["max_setpoint_gap_s"]["2"] >= 9.8  # to the end of the fault's window (13 s)
    assert run.host.vehicles[1].mode == "AUTO.LOITER"
    # The others flew on, in step: the barrier never waited for the faulted rows.
    assert result.settings["missed_relays"] == 0 and result.settings["missed_setpoints"] == 0
    assert result.metrics.collisions == 0
    assert (tmp_path / "logs" / "companion_001.log").read_bytes().count(b"restarted by the harness") == 1


@pytest.mark.timeout(300)
def test_link_block_gps_loss_and_partition_in_lock_step(tmp_path: Path) -> None:
    faults = ["link-block:1@3s+2s", "gps-loss:2@3s+3s", "partition:1/2-3@7s+2s"]
    result, run = _fly(tmp_path, 3, 12.0, faults, "ardupilot")
    assert result.ticks == 120 and result.settings["companion_exits"] == []
    # The cut link: no setpoint reached vehicle 1 for the 2 s, then they flowed again; ArduPilot's
    # GUIDED and the companion's NAVIGATE both outlast a 2 s cut.
    block = _fault(result, "link-block:1@3s+2s")
    assert 1.9 <= block["max_setpoint_gap_s"]["1"] <= 2.1
    assert _phases_of(block, 1) == []
    assert run.host.blocked_datagrams(0) > 40
    # Without its own position the companion brakes to hover with hold setpoints, every tick.
    gps = _fault(result, "gps-loss:2@3s+3s")
    assert gps["speed_at_end_mps"][0] < 0.3 * gps["speed_at_start_mps"][0]
    assert gps["max_setpoint_gap_s"]["2"] <= 0.11
    # The split: each half heard nothing from the other while it lasted, and again after it.
    heard = _fault(result, "partition:1/2-3@7s+2s")["heard"]
    assert heard["across_during"] == 0 and heard["within_during"] > 30 and heard["across_after"] > 30
    assert result.settings["netem_stats"]["dropped_partition"] > 30


@pytest.mark.timeout(300)
def test_faults_on_the_wall_clock(tmp_path: Path) -> None:
    result, _ = _fly(tmp_path, 3, 7.0, ["partition:1/2-3@2s+2s", "kill:3@5s"], "px4", realtime=True,
                     speed=2.0)
    assert result.settings["lockstep"] is False and result.ticks == 70
    (death,) = result.settings["companion_exits"]
    assert death["sysid"] == 3 and death["status"] == "killed by SIGKILL" and 5.0 <= death["t_s"] <= 5.2
    heard = _fault(result, "partition:1/2-3@2s+2s")["heard"]
    assert heard["across_during"] == 0 and heard["within_during"] > 20 and heard["across_after"] > 20
    # Silent once dead: only what was already on its way (a tick's relay, some 40 deliveries in 2 s alive).
    assert _fault(result, "kill:3@5s")["heard_from_hit"]["after"] <= 6
