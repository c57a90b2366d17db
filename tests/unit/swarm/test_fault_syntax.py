"""``fcs-sitl swarm --fault``: the syntax, its error messages, the checks against the mission."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from sitl_harness.emulator import personality_by_name
from sitl_harness.swarm.faults import Fault, FaultError, FaultInjector, check_faults, parse_fault

ROOT = Path(__file__).resolve().parents[3]
PX4_MODES = personality_by_name("px4").modes
ARDUPILOT_MODES = personality_by_name("ardupilot").modes


def test_every_kind_parses() -> None:
    assert parse_fault("kill:3@20s") == Fault("kill:3@20s", "kill", 20.0, None, (3,))
    assert parse_fault("restart:1-3,7@2.5").sysids == (1, 2, 3, 7)
    block = parse_fault("link-block:3@20s+5s")
    assert (block.start_s, block.duration_s, block.end_s) == (20.0, 5.0, 25.0)
    assert parse_fault("gps-loss:2@1s+.5s").duration_s == 0.5
    assert parse_fault("mode-override:3=loiter@20s").mode == "LOITER"
    split = parse_fault("partition:1-5/6-10@30s+20s")
    assert split.sysids == (1, 2, 3, 4, 5) and split.others == (6, 7, 8, 9, 10)
    assert parse_fault("disarm:3@20s") == Fault("disarm:3@20s", "disarm", 20.0, None, (3,))


def test_attack_and_gps_faults_read_their_figures() -> None:
    flood = parse_fault("flood:3@20s+10s")
    assert (flood.rate_hz, flood.size_b, flood.end_s) == (1000.0, (10_000, 65_507), 30.0)
    assert parse_fault("flood:3=500x800@1s+1s").size_b == (800, 800)
    ranged = parse_fault("flood:3=2000X10k-65k@1s+1s")
    assert (ranged.rate_hz, ranged.size_b) == (2000.0, (10_000, 65_000))
    junk = parse_fault("flood:1-2=2000xjunk@1s+1s")
    assert junk.size_b is None and junk.sysids == (1, 2)
    assert parse_fault("flood:3=250@1s+1s").size_b == (10_000, 65_507)  # the rate alone
    assert parse_fault("forge:3@20s+10s").rate_hz == 100.0
    assert parse_fault("forge:3=40@20s+10s").rate_hz == 40.0
    assert parse_fault("gps-jump:3=1000@20s+5s").amount == 1000.0
    assert parse_fault("gps-drift:3=0.5@20s+30s").amount == 0.5
    assert parse_fault("gps-jump:3=1000@20s+5s").describe() == "gps-jump 3 by 1000 m north at 20 s for 5 s"
    assert junk.describe() == "flood 1-2 (2000/s, junk frames) at 1 s for 1 s"


@pytest.mark.parametrize(("text", "says"), [
    ("kill3@20s", "expected KIND:VEHICLES@START[+DURATION]"),
    ("kil:3@20s", "unknown fault kind 'kil' (kinds: kill, restart"),
    ("kill:3", "no start time: add @START, e.g. kill:3@20s"),
    ("kill:3@soon", "start time 'soon' is not a time in seconds"),
    ("kill:3@20s+5s", "kill takes no duration"),
    ("link-block:3@20s", "link-block needs a duration: add +DURATION, e.g. link-block:3@20s+5s"),
    ("gps-loss:3@20s+0", "duration '0' must be more than 0 s"),
    ("kill:x@20s", "vehicles: 'x' is not a sysid or a range like 1-5"),
    ("kill:5-2@20s", "range '5-2' runs backwards (write 2-5)"),
    ("kill:2,2@20s", "a vehicle is listed twice"),
    ("kill:@20s", "vehicles is empty"),
    ("mode-override:3@20s", "mode-override needs the mode: VEHICLES=MODE"),
    ("partition:1-5@20s+5s", "partition needs two groups A/B"),
    ("partition:1-5/5-9@20s+5s", "vehicles 5 are in both groups"),
    ("disarm:3@20s+5s", "disarm takes no duration"),
    ("flood:3@20s", "flood needs a duration: add +DURATION, e.g. flood:3=1000x10k-65k@20s+10s"),
    ("flood:3=@20s+1s", "nothing after '='"),
    ("flood:3=fast@20s+1s", "flood rate 'fast' is not a number"),
    ("flood:3=0@20s+1s", "flood rate 0 must be more than 0 and at most 20000 a second"),
    ("flood:3=50000@20s+1s", "at most 20000 a second"),
    ("flood:3=100x@20s+1s", "nothing after 'x'"),
    ("flood:3=100x70k@20s+1s", "datagram size 70k must be 1 to 65507 bytes"),
    ("flood:3=100x0@20s+1s", "datagram size 0 must be 1 to 65507 bytes"),
    ("flood:3=100x9k-2k@20s+1s", "datagram sizes '9k-2k' run backwards"),
    ("flood:3=100xbig@20s+1s", "datagram size 'big' is not a number of bytes"),
    ("forge:3=-5@20s+1s", "forge rate '-5' is not a number"),
    ("forge:3@20s", "forge needs a duration"),
    ("gps-jump:3@20s+5s", "gps-jump needs how far: VEHICLES=METRES, e.g. gps-jump:3=1000@20s+5s"),
    ("gps-drift:3=0@20s+5s", "gps-drift M/S must be more than 0"),
    ("gps-drift:3=north@20s+5s", "gps-drift M/S 'north' is not a number"),
])
def test_parse_errors_say_what_is_wrong(text: str, says: str) -> None:
    with pytest.raises(FaultError) as err:
        parse_fault(text)
    assert says in str(err.value)


@pytest.mark.parametrize(("text", "says"), [
    ("kill:42@20s", "--fault kill:42@20s: no vehicle with sysid 42 in the mission (its sysids: 1-10)"),
    ("partition:1-4/6-10@5s+5s", "vehicles 5 are in neither group"),
    ("kill:3@60s", "starts at 60 s, not before the end of the run (60 s)"),
    ("mode-override:3=WARP@5s", "no flight mode 'WARP' on this autopilot (modes: MANUAL, ALTCTL, POSCTL"),
    ("mode-override:3=OFFBOARD@5s", "OFFBOARD is the mode the companion flies in, not an override"),
    ("disarm:11@5s", "no vehicle with sysid 11 in the mission"),
])
def test_checks_against_the_mission_and_the_autopilot(text: str, says: str) -> None:
    with pytest.raises(FaultError) as err:
        check_faults([parse_fault(text)], range(1, 11), 60.0, PX4_MODES, "OFFBOARD")
    assert says in str(err.value)


def test_checked_faults_come_in_time_order_with_the_autopilots_mode_names() -> None:
    faults = check_faults([parse_fault("mode-override:2=loiter@9s"), parse_fault("kill:1@3s")], [1, 2], 20.0,
                          PX4_MODES, "OFFBOARD")
    assert [f.kind for f in faults] == ["kill", "mode-override"]
    assert faults[1].mode == "AUTO.LOITER"  # PX4's short name
    (brake,) = check_faults([parse_fault("mode-override:2=BRAKE@1s")], [1, 2], 20.0, ARDUPILOT_MODES,
                            "GUIDED")
    assert brake.mode == "BRAKE"


def test_the_cli_refuses_a_bad_fault_before_starting_anything(tmp_path: Path) -> None:
    mission = ROOT / "mission_files" / "exp1_straight.yaml"
    cmd = [sys.executable, "-m", "sitl_harness.cli", "swarm", str(mission), "--n", "3",
           "--out", str(tmp_path / "run")]
    bad_syntax = subprocess.run([*cmd, "--fault", "link-block:2@5s"], capture_output=True, text=True,
                                timeout=60)
    assert bad_syntax.returncode == 2
    assert "argument --fault: 'link-block:2@5s': link-block needs a duration" in bad_syntax.stderr
    unknown = subprocess.run([*cmd, "--fault", "kill:7@5s"], capture_output=True, text=True, timeout=60)
    assert unknown.returncode == 2
    assert "no vehicle with sysid 7 in the mission (its sysids: 1-3)" in unknown.stderr
    assert not (tmp_path / "run").exists()


def test_the_injector_refuses_an_unchecked_fault_for_an_unknown_vehicle() -> None:
    with pytest.raises(FaultError, match="no vehicle with sysid 9 in the mission"):
        FaultInjector([parse_fault("kill:9@1s")], [1, 2], None, None, None, None)  # type: ignore[arg-type]


def test_a_forge_needs_a_peer_to_claim() -> None:
    with pytest.raises(FaultError, match="forge needs a mission of 2 to 199 vehicles"):
        check_faults([parse_fault("forge:1@1s+1s")], [1], 20.0, PX4_MODES, "OFFBOARD")
    (forge,) = check_faults([parse_fault("forge:1@1s+1s")], [1, 2], 20.0, PX4_MODES, "OFFBOARD")
    assert forge.rate_hz == 100.0
