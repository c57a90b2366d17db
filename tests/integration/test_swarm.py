"""``fcs-sitl swarm``: real companion processes, emulated vehicles and the network emulator.

The central check: a seeded lock-step swarm run matches the batch engine's
wire-faithful mode to within 1 cm at every tick, and scores the same metrics
(escapes included, as the companions report them).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fcs_companion.mission import Mission, load_mission, resolve, with_count
from sitl_harness.batch.engine import BatchEngine
from sitl_harness.batch.results import RunResult
from sitl_harness.swarm.run import SwarmOptions, run_swarm

pytestmark = [pytest.mark.integration]

ROOT = Path(__file__).resolve().parents[2]
STRAIGHT = ROOT / "mission_files" / "exp1_straight.yaml"


def _batch_wire_run(mission: Mission, seed: int, duration_s: float) -> RunResult:
    result = BatchEngine(resolve(mission, seed), duration_s=duration_s, record=True, wire=True).run()
    assert result.trajectory is not None
    return result


def _batch_wire(mission: Mission, seed: int, duration_s: float) -> dict[str, np.ndarray]:
    trajectory = _batch_wire_run(mission, seed, duration_s).trajectory
    assert trajectory is not None
    return trajectory.arrays()


def _companions_of(out: Path) -> list[int]:
    """PIDs of live companion processes started for the run in ``out``."""
    pids = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            cmd = (proc / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"fcs_companion.mavlink.cli" in cmd and any(str(out).encode() in c for c in cmd):
            state = (proc / "stat").read_text().split()[2]
            if state != "Z":
                pids.append(int(proc.name))
    return pids


@pytest.mark.timeout(300)
def test_lockstep_swarm_matches_batch_wire_mode_within_1_cm(tmp_path: Path) -> None:
    mission = with_count(load_mission(STRAIGHT), 10)
    res = run_swarm(mission, tmp_path, seed=7, duration_s=60.0, options=SwarmOptions(personality="ardupilot"))
    assert res.trajectory is not None
    swarm = res.trajectory.arrays()
    batch_run = _batch_wire_run(mission, 7, 60.0)
    assert batch_run.trajectory is not None
    batch = batch_run.trajectory.arrays()
    assert swarm["pos_ne_m"].shape == batch["pos_ne_m"].shape == (600, 10, 2)
    np.testing.assert_array_equal(swarm["t_s"], batch["t_s"])
    gap = np.abs(swarm["pos_ne_m"].astype(float) - batch["pos_ne_m"].astype(float)).max(axis=(1, 2))
    assert gap.max() < 0.01, f"tick {gap.argmax()}: {gap.max():.4f} m apart"
    # The swarm really flew: a formation moving north along the path, nobody lost on the way.
    assert swarm["pos_ne_m"][-1, :, 0].mean() > 300.0
    assert res.settings["missed_relays"] == 0 and res.settings["missed_setpoints"] == 0
    assert res.metrics.collisions == 0
    # Every metric the same, the escape count (from the companions' FCS_ESC) included.
    np.testing.assert_equal(res.metrics.as_dict(), batch_run.metrics.as_dict())
    np.testing.assert_array_equal(swarm["formation"], batch["formation"])


@pytest.mark.timeout(300)
def test_events_reach_the_companions_as_task_controller_updates(tmp_path: Path) -> None:
    mission = Mission.model_validate({
        "name": "events",
        "origin": {"lat_deg": 47.397742, "lon_deg": 8.545594, "alt_m": 488.0},
        "guide_paths": [{"name": "p", "points_ne_m": [[0, 0], [1500, 0]]},
                        {"name": "q", "points_ne_m": [[0, 200], [1500, 200]]}],
        "formations": [
            {"name": "A", "altitude_m": 30, "guide_path": "p", "vehicles": {"count": 5},
             "spawn": {"radius_m": 25}},
            # One altitude for both: batch --wire has no vertical model, and a climb to another
            # formation's altitude moves the horizontal decoding of GLOBAL_POSITION_INT by millimetres
            # (the tangent plane at another height), which the exact comparison below would see.
            {"name": "B", "altitude_m": 30, "guide_path": "q", "vehicles": {"count": 3},
             "spawn": {"center_ne_m": [0, 200], "radius_m": 20}}],
        "events": [
            {"at_s": 8, "select": {"sysids": [1, 2]}, "set": {"formation": "B", "guide_path": "q"}},
            {"when": {"guide_path": "q", "trigger_index": 12},
             "select": {"formation": "B", "probability": 0.5},
             "set": {"params": {"w_separation": 1.5}, "vmax_mps": 9.0}}],
        "sim": {"duration_s": 30, "warmup_s": 5, "seed": 5},
    })
    res = run_swarm(mission, tmp_path, options=SwarmOptions(personality="ardupilot"))
    # Two vehicles moved (FCS_FORM + FCS_PATH each); the trigger event picked some of B (FCS_WS, FCS_VMAX).
    assert res.settings["task_updates_sent"] >= 6
    assert res.trajectory is not None
    batch = _batch_wire_run(mission, 5, 30.0)
    assert batch.trajectory is not None
    swarm_arr, batch_arr = res.trajectory.arrays(), batch.trajectory.arrays()
    gap = np.abs(swarm_arr["pos_ne_m"].astype(float) - batch_arr["pos_ne_m"].astype(float)).max()
    assert gap < 0.01
    # Scored with the task data in force at each tick: after FCS_VMAX, AVIR uses the new Vmax from
    # the tick the vehicle flew with it, in both engines; membership and paths recorded alike.
    np.testing.assert_equal(res.metrics.as_dict(), batch.metrics.as_dict())
    assert res.metrics.series == batch.metrics.series
    for key in ("formation", "guide_path", "active"):
        np.testing.assert_array_equal(swarm_arr[key], batch_arr[key], err_msg=key)
    log = (tmp_path / "logs" / "companion_001.log").read_text()
    assert "FCS_FORM" in log and "FCS_PATH" in log


def _head_on() -> Mission:
    """Two formations of 3 meeting head-on about 12 s in: the escape system fires (seed 3)."""
    return Mission.model_validate({
        "name": "head-on",
        "origin": {"lat_deg": 47.397742, "lon_deg": 8.545594, "alt_m": 488.0},
        "guide_paths": [{"name": "north", "points_ne_m": [[0, 0], [600, 0]]},
                        {"name": "south", "points_ne_m": [[200, 0], [-400, 0]]}],
        "formations": [
            {"name": "A", "altitude_m": 30, "guide_path": "north", "vehicles": {"count": 3},
             "spawn": {"radius_m": 15}},
            {"name": "B", "altitude_m": 30, "guide_path": "south", "vehicles": {"count": 3},
             "spawn": {"center_ne_m": [200, 0], "radius_m": 15}}],
        "sim": {"duration_s": 25, "warmup_s": 5, "seed": 3},
    })


def _telemetry(tlog: Path) -> list[object]:
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(tlog), dialect="common")
    out = []
    while (msg := log.recv_match(type=["NAMED_VALUE_INT", "STATUSTEXT"])) is not None:
        out.append(msg)
    log.close()
    return out


@pytest.mark.timeout(300)
def test_the_swarm_measures_the_escapes_batch_wire_counts(tmp_path: Path) -> None:
    mission = _head_on()
    batch = _batch_wire_run(mission, 3, 25.0)
    assert batch.metrics.escapes is not None and batch.metrics.escapes > 0  # the encounter needs them
    res = run_swarm(mission, tmp_path, options=SwarmOptions(personality="ardupilot"))
    assert res.metrics.escapes == batch.metrics.escapes
    assert res.metrics.escape_times_s == batch.metrics.escape_times_s
    # The same flight; the float64 states may differ in their last bits (a full-Amax escape command
    # passes through float32 and the vehicle's own Amax limit), so float metrics agree to 1e-9.
    assert res.trajectory is not None and batch.trajectory is not None
    gap = np.abs(res.trajectory.arrays()["pos_ne_m"].astype(float)
                 - batch.trajectory.arrays()["pos_ne_m"].astype(float)).max()
    assert gap < 0.01
    got, want = res.metrics.as_dict(), batch.metrics.as_dict()
    for key in ("collisions", "escapes", "samples"):
        assert got[key] == want[key], key
    assert got == pytest.approx(want, rel=1e-9, nan_ok=True)
    # What the companions said on the wire, as a ground station behind the autopilot hears it.
    reported = 0
    for tlog in sorted((tmp_path / "tlogs").glob("*.tlog")):
        msgs = _telemetry(tlog)
        counts = [m.value for m in msgs if m.get_type() == "NAMED_VALUE_INT" and m.name == "FCS_ESC"]
        assert counts and counts == sorted(counts)  # reported from the start, never going back
        reported += counts[-1]
        texts = [m.text for m in msgs if m.get_type() == "STATUSTEXT" and "escape" in m.text]
        assert bool(texts) == (counts[-1] > 0)
    assert reported == batch.metrics.escapes


@pytest.mark.timeout(300)
def test_the_escapes_of_a_vehicle_waiting_to_join_are_not_scored(tmp_path: Path) -> None:
    # Formation C waits at (100, 0) to join later, off the swarm link, where A and B meet; its
    # companions run, read the peers and escape, but the batch engine flies no row for them.
    data = _head_on().model_dump(mode="python")
    data["guide_paths"].append({"name": "east", "points_ne_m": [[100, 0], [100, 600]]})
    data["formations"].append({"name": "C", "altitude_m": 30, "guide_path": "east", "vehicles": {"count": 5},
                               "spawn": {"center_ne_m": [100, 0], "radius_m": 8, "min_spacing_m": 3,
                                         "join_interval_s": 30}})
    mission = Mission.model_validate(data)
    waiting = [v.sysid for v in resolve(mission, 3).vehicles if v.join_s > 25.0]
    assert len(waiting) == 4
    batch = _batch_wire_run(mission, 3, 25.0)
    res = run_swarm(mission, tmp_path, options=SwarmOptions(personality="ardupilot"))
    assert res.metrics.escapes == batch.metrics.escapes
    assert res.metrics.escape_times_s == batch.metrics.escape_times_s
    unflown = 0
    for sysid in waiting:
        msgs = _telemetry(tmp_path / "tlogs" / f"vehicle_{sysid:03d}.tlog")
        unflown += [m.value for m in msgs if m.get_type() == "NAMED_VALUE_INT" and m.name == "FCS_ESC"][-1]
    assert unflown > 0  # the waiting companions did escape: the scenario tests what it says


@pytest.mark.timeout(300)
def test_tlogs_are_read_by_mavlogdump(tmp_path: Path) -> None:
    mission = with_count(load_mission(STRAIGHT), 3)
    run_swarm(mission, tmp_path, duration_s=5.0, options=SwarmOptions(personality="px4"))
    tlog = tmp_path / "tlogs" / "vehicle_002.tlog"
    tool = Path(sys.executable).parent / "mavlogdump.py"
    types = "GLOBAL_POSITION_INT,SET_POSITION_TARGET_LOCAL_NED"
    out = subprocess.run([sys.executable, str(tool), "--types", types, str(tlog)], capture_output=True,
                         text=True, timeout=120, check=True, env={**os.environ, "MAVLINK20": "1"}).stdout
    assert out.count("GLOBAL_POSITION_INT") >= 40
    assert out.count("SET_POSITION_TARGET_LOCAL_NED") >= 40


@pytest.mark.timeout(300)
def test_px4_swarm_flies_the_mission_close_to_the_batch_engine(tmp_path: Path) -> None:
    mission = with_count(load_mission(STRAIGHT), 5)
    res = run_swarm(mission, tmp_path, seed=3, duration_s=20.0, options=SwarmOptions(personality="px4"))
    assert res.trajectory is not None
    pos = res.trajectory.arrays()["pos_ne_m"].astype(float)
    # PX4 gets velocity + acceleration setpoints (float32 velocity): close to, not bitwise, the batch run.
    gap = np.abs(pos - _batch_wire(mission, 3, 20.0)["pos_ne_m"].astype(float)).max()
    assert gap < 0.5
    assert pos[-1, :, 0].mean() - pos[0, :, 0].mean() > 100.0


@pytest.mark.timeout(300)
def test_from_the_ground_the_vehicles_take_off_engage_and_navigate(tmp_path: Path) -> None:
    mission = with_count(load_mission(STRAIGHT), 3)
    options = SwarmOptions(personality="px4", from_ground=True)
    res = run_swarm(mission, tmp_path, duration_s=15.0, options=options)
    assert res.settings["startup_s"] > 5.0  # the climb to 30 m took time before everyone navigated
    assert res.trajectory is not None
    pos = res.trajectory.arrays()["pos_ne_m"].astype(float)
    assert pos[-1, :, 0].mean() - pos[0, :, 0].mean() > 50.0


def _start_cli(out: Path) -> subprocess.Popen[bytes]:
    cmd = [sys.executable, "-m", "sitl_harness.cli", "swarm", str(STRAIGHT), "--n", "3", "--duration", "600",
           "--out", str(out)]
    with (out / "stderr.txt").open("wb") as err:
        # Ctrl-C must reach the CLI even when the tests run as a background job, whose
        # children inherit an ignored SIGINT (Python then installs no KeyboardInterrupt).
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 60
    while len(_companions_of(out)) < 3:
        assert proc.poll() is None, (out / "stderr.txt").read_text()
        assert time.monotonic() < deadline, "companions did not start"
        time.sleep(0.2)
    time.sleep(2.0)  # let the run get going
    return proc


def _wait_gone(out: Path, timeout_s: float = 15.0) -> list[int]:
    deadline = time.monotonic() + timeout_s
    while (left := _companions_of(out)) and time.monotonic() < deadline:
        time.sleep(0.2)
    return left


@pytest.mark.timeout(120)
def test_ctrl_c_stops_every_companion(tmp_path: Path) -> None:
    proc = _start_cli(tmp_path)
    proc.send_signal(signal.SIGINT)
    rc = proc.wait(timeout=30)
    err = (tmp_path / "stderr.txt").read_text()
    assert rc == 130, err
    assert "Traceback" not in err
    assert _wait_gone(tmp_path) == []


@pytest.mark.timeout(120)
def test_a_crashed_orchestrator_leaves_no_orphans(tmp_path: Path) -> None:
    proc = _start_cli(tmp_path)
    proc.kill()  # SIGKILL: no clean-up code runs; the parent-death signal does the job
    proc.wait(timeout=10)
    assert _wait_gone(tmp_path) == []


def test_the_cli_writes_results_json(tmp_path: Path) -> None:
    js = tmp_path / "r.json"
    rc = subprocess.run([sys.executable, "-m", "sitl_harness.cli", "swarm", str(STRAIGHT), "--n", "3",
                         "--duration", "5", "--out", str(tmp_path / "run"), "--json", str(js)],
                        capture_output=True, timeout=120).returncode
    assert rc == 0
    data = json.loads(js.read_text())
    assert data["settings"]["engine"] == "swarm" and data["settings"]["lockstep"] is True
    assert "AMD" in data["metrics"] and (tmp_path / "run" / "trajectories.png").stat().st_size > 10_000
    # every vehicle judged what its companion sent: 3 vehicles x (start-up + 50 ticks) of setpoints at least
    verdict = data["settings"]["invariants"]
    assert verdict["violations"] == 0 and verdict["checker_errors"] == 0, verdict
    assert verdict["messages"] > 150, verdict


@pytest.mark.timeout(120)
def test_realtime_runs_on_the_wall_clock(tmp_path: Path) -> None:
    mission = with_count(load_mission(STRAIGHT), 3)
    t0 = time.monotonic()
    res = run_swarm(mission, tmp_path, duration_s=6.0, options=SwarmOptions(realtime=True, speed=2.0))
    flight_wall = time.monotonic() - t0
    assert res.settings["lockstep"] is False
    assert flight_wall >= 3.0  # 6 simulated s at 2x took at least 3 wall s
    assert res.trajectory is not None
    pos = res.trajectory.arrays()["pos_ne_m"].astype(float)
    assert pos[-1, :, 0].mean() - pos[0, :, 0].mean() > 20.0
