"""``fcs-sitl campaign --quick``: the CI-sized fault campaign run as a real process; its JSON and page
hold the runs' own figures, and a row whose figures break a target is caught."""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from pathlib import Path

import pytest

from sitl_harness.swarm.campaign import KILLED_CLEAR, NO_COLLISION, QUICK_MISSIONS, check_targets, exit_status
from sitl_harness.swarm.faults import FAULT_KINDS

pytestmark = [pytest.mark.integration, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def quick(tmp_path_factory: pytest.TempPathFactory) -> tuple[int, Path, dict]:
    out = tmp_path_factory.mktemp("campaign")
    cmd = [sys.executable, "-m", "sitl_harness.cli", "campaign", "--quick", "--out", str(out), "--runs",
           str(out / "runs")]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=240, check=False)
    assert proc.returncode in (0, 1), proc.stderr[-3000:]
    assert "[4/4]" in proc.stderr  # a progress line per run
    return proc.returncode, out, json.loads((out / "campaign.json").read_text())


def _row(payload: dict, scenario: str) -> dict:
    (row,) = [r for r in payload["rows"] if r["scenario"] == scenario]
    return row


@pytest.mark.timeout(300)
def test_quick_campaign_writes_the_runs_figures(quick: tuple[int, Path, dict]) -> None:
    rc, out, payload = quick
    case = QUICK_MISSIONS[0]
    assert rc == exit_status(payload["rows"]) == 0
    assert payload["settings"]["versions"]["fcs_companion"]
    kill = _row(payload, "kill")
    assert kill["status"] == "ok" and kill["faults"] == [f"kill:{case.hit}@{case.fault_s:g}s"]
    # The kill row's figures are its run's: the observer's report in the run's result.json.
    run = json.loads((Path(kill["run_dir"]) / "result.json").read_text())
    (report,) = run["settings"]["faults"]
    f = kill["figures"]
    assert f["min_separation_of_hit_m"] == report["min_separation_of_hit_after_m"] > 0
    assert f["companion_exits"][0]["sysid"] == case.hit
    # A dead companion sends nothing to the end of the flight; the others never miss a tick.
    assert f["max_setpoint_gap_hit_s"] >= case.duration_s - case.fault_s - 0.2
    assert f["max_setpoint_gap_others_s"] <= 0.2
    # PX4 keeps flying the last setpoint for COM_OF_LOSS_T (1 s) before its failsafe brakes.
    assert 1.0 < f["time_to_hover_s"] == report["time_to_hover_s"][str(case.hit)] < 8.0
    assert 0 < f["cpu_s_per_flight_s_mean"] <= f["cpu_s_per_flight_s_max"] < 1.0
    assert 30 < f["peak_rss_mb"] < 1000
    assert all(c["meets"] for c in kill["checks"])
    # A row of a kind this fcs-sitl does not know is skipped with the reason, not flown.
    disarm = _row(payload, "disarm")
    if "disarm" not in FAULT_KINDS:
        assert disarm["status"] == "skipped" and "'disarm' not known" in disarm["reason"]
    page = (out / "reliability.md").read_text()
    assert f"| {f['min_separation_m']:.2f} / {f['min_separation_of_hit_m']:.2f} |" in page
    assert "fcs-sitl campaign --quick" in page and "## Fuzzing" in page
    assert (out / "campaign.png").stat().st_size > 10_000


@pytest.mark.timeout(300)
def test_an_unsafe_row_misses_its_target(quick: tuple[int, Path, dict]) -> None:
    _, _, payload = quick
    rows = copy.deepcopy(payload["rows"])
    kill, baseline = _row({"rows": rows}, "kill"), _row({"rows": rows}, "baseline")
    # The killed vehicle's measured figures, with its neighbour brought inside Re: caught.
    kill["figures"]["min_separation_of_hit_m"] = kill["re_m"] / 2
    kill["checks"] = check_targets(kill["figures"], (KILLED_CLEAR,), kill["re_m"])
    assert [c["meets"] for c in kill["checks"] if c["target"] == KILLED_CLEAR] == [False]
    baseline["figures"]["collisions"] = 1
    baseline["checks"] = check_targets(baseline["figures"], (NO_COLLISION,), baseline["re_m"])
    assert not baseline["checks"][0]["meets"]
    assert exit_status(rows) == 1
