"""``fcs-sitl swarm --fault``: every fault kind against real companion processes, lock-step, and one
run on the wall clock; each test asserts the fault's observed effect."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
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


def _final_counters(out: Path, sysid: int) -> dict[str, int]:
    """A companion's counters from its log's last line (written as it stops): what its peer table
    and its swarm link made of what they heard."""
    log = (out / "logs" / f"companion_{sysid:03d}.log").read_text(encoding="utf-8")
    (final,) = [json.loads(line)["msg"] for line in log.splitlines() if '"msg": "final: ' in line]
    return {k: int(v) for k, _, v in (w.partition("=") for w in final.split()) if v.isdigit()}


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


@pytest.mark.timeout(300)
def test_the_other_vehicle_faults_on_the_wall_clock(tmp_path: Path) -> None:
    """Restart, link-block, mode-override, GPS loss, jump and drift paced by the wall clock, each with
    the effect it has in lock-step."""
    # The cut link stays under PX4's COM_OF_LOSS_T (1 s): longer, PX4 falls back to POSCTL, and the
    # companion's first tick after the cut may set a point before the heartbeat that says so arrives.
    faults = ["kill:1@2s", "restart:1@3s", "link-block:2@2s+0.8s", "mode-override:3=LOITER@5s",
              "gps-loss:4@2s+2s", "gps-jump:5=1000@2s+2s", "gps-drift:6=0.5@2s+4s"]
    result, run = _fly(tmp_path, 6, 7.0, faults, "px4", realtime=True, speed=2.0)
    assert result.settings["lockstep"] is False and result.ticks == 70
    restart = _fault(result, "restart:1@3s")
    assert restart["heard_from_hit"]["after"] > 20 and "NAVIGATE" not in _phases_of(restart, 1)
    block = _fault(result, "link-block:2@2s+0.8s")
    assert 0.7 <= block["max_setpoint_gap_s"]["2"] <= 1.2 and _phases_of(block, 2) == []
    override = _fault(result, "mode-override:3=LOITER@5s")
    assert _phases_of(override, 3) == ["OVERRIDDEN"] and run.host.vehicles[2].mode == "AUTO.LOITER"
    gps = _fault(result, "gps-loss:4@2s+2s")
    assert gps["speed_at_end_mps"][0] < 0.3 * gps["speed_at_start_mps"][0]
    assert _final_counters(tmp_path, 3)["rejected_jump"] >= 15  # the 1 km jump refused by a peer
    drift = _fault(result, "gps-drift:6=0.5@2s+4s")
    assert drift["drift_north_mps"] == 0.5 and drift["max_setpoint_gap_s"]["6"] <= 0.3
    assert result.metrics.collisions == 0


@pytest.mark.timeout(300)
def test_disarm_gps_jump_and_gps_drift_in_lock_step(tmp_path: Path) -> None:
    faults = ["disarm:3@3s", "gps-jump:1=1000@4s+3s", "gps-drift:2=0.5@2s+6s"]
    result, run = _fly(tmp_path, 3, 12.0, faults, "px4")
    assert result.ticks == 120 and result.metrics.collisions == 0
    # The forced disarm: the vehicle dropped, its companion let it go within a tick, said so, and neither
    # armed it nor asked for a mode after it (the safety checker's reengaged_after_override).
    disarm = _fault(result, "disarm:3@3s")
    assert disarm["phase_changes"] == [{"t_s": 3.1, "sysid": 3, "from": "NAVIGATE", "to": "OVERRIDDEN"}]
    assert disarm["max_setpoint_gap_s"]["3"] >= 8.9  # none to the end of the run
    victim = run.host.vehicles[2]
    assert not victim.armed and victim.on_ground
    assert victim.safety.messages > 50 and victim.safety.total == 0
    assert b"vehicle disarmed: not commanding it" in (tmp_path / "logs" / "companion_003.log").read_bytes()
    # The 1 km jump: every one of its 30 reports (3 s at 10 Hz) rejected by both other companions, also
    # once the held report went stale; the drift (3 m over 6 s, and back) none: peers cannot see it.
    for sysid in (2, 3):
        assert _final_counters(tmp_path, sysid)["rejected_jump"] == 30
    jump = _fault(result, "gps-jump:1=1000@4s+3s")
    assert jump["offset_north_m"] == 1000.0 and jump["min_separation_m"] > 5.0
    # Its own companion believes its autopilot: 1 km north is past the straight path's end, so it
    # finishes and holds (what an EKF would have gated is the autopilot's business).
    assert _phases_of(jump, 1) == ["FINISHED"]
    drift = _fault(result, "gps-drift:2=0.5@2s+6s")
    assert drift["drift_north_mps"] == 0.5 and drift["phase_changes"] == []
    assert drift["max_setpoint_gap_s"]["2"] <= 0.11


@pytest.mark.timeout(300)
def test_forge_and_floods_against_a_clean_run(tmp_path: Path) -> None:
    clean, _ = _fly(tmp_path / "clean", 3, 8.0, [], "px4")
    forged, _ = _fly(tmp_path / "forged", 3, 8.0, ["forge:2@2s+3s", "flood:3=2000xjunk@2s+2s"], "px4")
    flooded, _ = _fly(tmp_path / "flooded", 3, 8.0, ["flood:1@2s+2s"], "px4")
    assert clean.trajectory is not None and forged.trajectory is not None and flooded.trajectory is not None
    calm = clean.trajectory.arrays()
    # Forged frames and small junk change nothing: the flight is the clean run's, to the bit.
    forged_arrays = forged.trajectory.arrays()
    assert all(np.array_equal(calm[name], forged_arrays[name]) for name in calm)
    # 1000 datagrams of 10-65 KB a second overrun the victim's socket and its bounded read: a genuine
    # relay now and then comes a tick late, and the victim flies a few centimetres off the clean run.
    off_m = np.abs(flooded.trajectory.arrays()["pos_ne_m"] - calm["pos_ne_m"]).max()
    assert 0.0 < off_m < 1.0
    for run in (forged, flooded):
        assert run.settings["missed_relays"] == 0 and run.settings["missed_setpoints"] == 0
    flood = _fault(flooded, "flood:1@2s+2s")
    assert flood["sent"]["datagrams"] == 1900 and flood["sent"]["bytes"] > 1900 * 10_000
    junk = _fault(forged, "flood:3=2000xjunk@2s+2s")
    assert junk["sent"]["datagrams"] == 3800 and junk["size_b"] == "junk"
    forge = _fault(forged, "forge:2@2s+3s")
    assert forge["sent"]["datagrams"] == 290 and set(forge["sent"]["by_kind"].values()) == {29}
    for entry in (flood, junk, forge):
        assert entry["phase_changes"] == [] and max(entry["max_setpoint_gap_s"].values()) <= 0.11
        assert min(entry["heard_by_hit"].values()) > 30  # the radio delivered the genuine peers throughout
    # What the victims made of it: junk counted and dropped, every forged frame refused by signing (none
    # reached the peer table or the task controller: no rejection of its own there, and no parameter
    # taken but the harness's own FCS_ENGAGE at start-up, the operator's word to engage in flight).
    after = {s: _final_counters(tmp_path / "forged", s) for s in (1, 2, 3)}
    assert after[3]["swarm_bad_data"] > 1000
    flooded_counters = _final_counters(tmp_path / "flooded", 1)
    assert flooded_counters["swarm_bad_data"] > 1000
    # The large flood overfilled the socket: what the kernel dropped is counted too, the junk (small) is not.
    assert flooded_counters["swarm_kernel_drops"] > 0 and "swarm_kernel_drops" not in after[3]
    assert after[2]["swarm_unsigned_rejected"] + after[2]["swarm_bad_signature"] == 290
    for s in (1, 2, 3):
        assert after[s]["peers"] == 2 and after[s]["accepted"] > 150
        assert after[s]["tc_accepted"] == 1 and not [k for k in after[s] if k.startswith("rejected_")]


@pytest.mark.timeout(300)
def test_attacks_and_a_disarm_on_the_wall_clock(tmp_path: Path) -> None:
    faults = ["disarm:3@2s", "flood:1@2s+2s", "forge:2@2s+2s"]
    result, run = _fly(tmp_path, 3, 6.0, faults, "ardupilot", realtime=True, speed=2.0)
    assert result.settings["lockstep"] is False and result.ticks == 60 and result.metrics.collisions == 0
    disarm = _fault(result, "disarm:3@2s")
    assert _phases_of(disarm, 3) == ["OVERRIDDEN"] and disarm["phase_changes"][0]["t_s"] <= 2.5
    assert not run.host.vehicles[2].armed and run.host.vehicles[2].mode == "GUIDED"  # a disarm keeps the mode
    assert _fault(result, "flood:1@2s+2s")["sent"]["datagrams"] >= 1900
    forge = _fault(result, "forge:2@2s+2s")
    counters = _final_counters(tmp_path, 2)
    assert counters["swarm_unsigned_rejected"] + counters["swarm_bad_signature"] == forge["sent"]["datagrams"]
    assert counters["tc_accepted"] == 1  # the harness's FCS_ENGAGE at start-up; no forged one


@pytest.mark.timeout(300)
def test_a_formation_split_by_the_radio_holds_instead_of_flying_blind(tmp_path: Path) -> None:
    """Experiment 1's formation of 20 cut into two halves by the radio for 20 s: each vehicle loses
    neighbours and holds until it hears them again (the contact hold), so the halves, which cannot
    see each other, never come close. Flown blind, two pairs closed to 0.69 m here."""
    result, _ = _fly(tmp_path, 20, 60.0, ["partition:1-10/11-20@25s+20s"], "px4")
    split = _fault(result, "partition:1-10/11-20@25s+20s")
    assert split["heard"]["across_during"] == 0 and split["heard"]["across_after"] > 100
    assert result.metrics.collisions == 0
    assert split["min_separation_m"] > 3.0  # Re
    counters = [_final_counters(tmp_path, s) for s in range(1, 21)]
    assert sum(c.get("contact_holds", 0) > 0 for c in counters) >= 10  # most of the formation held ...
    assert all(c.get("silent", 0) == 0 for c in counters)  # ... and heard everyone again
