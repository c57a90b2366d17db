"""The batch engine: whole runs, events, disturbance, parameter updates, wire mode, CLI."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fcs_companion.mission import Mission, load_mission, resolve, with_count
from sitl_harness.batch.engine import BatchEngine, run_batch
from sitl_harness.batch.results import format_table, summarise
from sitl_harness.cli import main as sitl_main
from sitl_harness.metrics import compute_metrics, format_value

ROOT = Path(__file__).resolve().parents[3]
EXAMPLE = ROOT / "mission_files" / "example.yaml"


def mission(**overrides: Any) -> Mission:
    """A small two-formation mission on a 400 m path; fields overridable."""
    data: dict[str, Any] = {
        "name": "t",
        "origin": {"lat_deg": 47.0, "lon_deg": 8.0, "alt_m": 400.0},
        "guide_paths": [{"name": "p", "points_ne_m": [[0, 0], [400, 0]]},
                        {"name": "q", "points_ne_m": [[0, 300], [400, 300]]}],
        "formations": [
            {"name": "A", "guide_path": "p", "vehicles": {"count": 6}, "spawn": {"radius_m": 25}},
            {"name": "B", "guide_path": "q", "vehicles": {"count": 4},
             "spawn": {"center_ne_m": [0, 300], "radius_m": 20}},
        ],
        "sim": {"duration_s": 120, "warmup_s": 5, "seed": 3},
    }
    data.update(overrides)
    return Mission.model_validate(data)


def test_a_run_finishes_and_reports_every_metric() -> None:
    res = run_batch(mission())
    m = res.metrics.as_dict()
    for key in ("AMD", "AVIR", "AVCR", "AWR", "ACR", "AESR", "ART_s_per_km", "collisions", "escapes",
                "max_path_deviation_m"):
        assert key in m
    assert 0 < m["AMD"] < 100
    assert 0 <= m["AVIR"] <= 1
    assert m["collisions"] == 0
    # Everyone finished a 400 m path well before the 120 s limit, and the run stopped there.
    assert all(np.isfinite(t) and t < 100 for t in res.finish_time_s.values())
    assert res.ticks < 1200
    assert 100 < m["ART_s_per_km"] < 200  # 7..10 m/s vehicles: about 100..145 s per km


def test_the_neighbour_list_changes_nothing_in_a_flown_mission() -> None:
    """Kept between ticks, the Verlet list skips tree searches but not a single bit."""
    m = with_count(load_mission(ROOT / "mission_files" / "exp1_folded.yaml"), 40)
    fast, plain = BatchEngine(resolve(m), duration_s=60.0), BatchEngine(resolve(m), duration_s=60.0)
    plain.neighbours = None
    a, b = fast.run(), plain.run()
    np.testing.assert_array_equal(fast.pos, plain.pos)
    np.testing.assert_array_equal(fast.next_index, plain.next_index)
    assert a.metrics.as_dict() == b.metrics.as_dict()
    assert fast.neighbours is not None and 1 < fast.neighbours.builds < fast.tick // 2


def test_runs_are_reproducible_from_the_seed() -> None:
    a = run_batch(mission()).metrics.as_dict()
    b = run_batch(mission()).metrics.as_dict()
    c = run_batch(mission(), seed=4).metrics.as_dict()
    assert a == b
    assert a["AMD"] != c["AMD"]


def test_vehicles_are_ordered_by_sysid_and_never_exceed_vmax_without_disturbance() -> None:
    eng = BatchEngine(resolve(mission()))
    assert np.all(np.diff(eng.sysid) > 0)
    for _ in range(200):
        eng.step()
        speed = np.hypot(eng.vel[:, 0], eng.vel[:, 1])
        assert np.all(speed <= eng.vmax + 1e-9)


def test_disturbance_perturbs_the_flown_velocity_up_to_its_fraction_of_vmax() -> None:
    m = mission(sim={"duration_s": 60, "warmup_s": 0, "seed": 3, "disturbance": 0.15})
    eng = BatchEngine(resolve(m))
    over = 0
    for _ in range(300):
        eng.step()
        speed = np.hypot(eng.vel[:, 0], eng.vel[:, 1])
        assert np.all(speed[eng.active] <= 1.15 * eng.vmax[eng.active] + 1e-9)
        over += int(np.sum(speed[eng.active] > eng.vmax[eng.active] + 1e-6))
    assert over > 0  # the noise does push vehicles past their limit sometimes


def test_a_timed_event_changes_formation_and_path_of_the_selected_vehicles() -> None:
    ev = {"at_s": 10, "select": {"sysids": [1, 2]}, "set": {"formation": "B", "guide_path": "q"}}
    eng = BatchEngine(resolve(mission(events=[ev])))
    while eng.t < 9.95:
        eng.step()
    assert set(eng.formation[:2]) == {0}
    eng.step()
    assert list(eng.formation[:2]) == [1, 1] and list(eng.path[:2]) == [1, 1]
    assert list(eng.formation[2:6]) == [0] * 4


def test_the_trajectory_records_each_ticks_formation_and_path() -> None:
    ev = {"at_s": 10, "select": {"sysids": [1, 2]}, "set": {"formation": "B", "guide_path": "q"}}
    res = BatchEngine(resolve(mission(events=[ev])), duration_s=15.0, record=True).run()
    assert res.trajectory is not None
    arr = res.trajectory.arrays()
    assert arr["formation"].shape == arr["guide_path"].shape == (150, 10)
    # The event at t = 10 s applies to the step from 10.0 to 10.1 s: the tick at 10.1 s is the first
    # flown in the new formation.
    switch = int(np.flatnonzero(np.isclose(arr["t_s"], 10.1))[0])
    assert (arr["formation"][:switch, :2] == 0).all() and (arr["formation"][switch:, :2] == 1).all()
    assert (arr["guide_path"][switch:, :2] == 1).all() and (arr["formation"][:, 2:6] == 0).all()


def test_avir_uses_the_vmax_in_force_at_each_tick() -> None:
    ev = {"at_s": 10, "select": {"formation": "A"}, "set": {"vmax_mps": 5.0}}
    eng = BatchEngine(resolve(mission(events=[ev])), duration_s=20.0, record=True)
    res = eng.run()
    assert res.trajectory is not None
    arr = res.trajectory.arrays()
    vehicles = sorted(eng.r.vehicles, key=lambda v: v.sysid)
    vmax0 = np.array([v.vmax_mps for v in vehicles])
    # The same trajectory scored with Vmax per tick: the old limits up to 10.0 s, A's 5 m/s from the
    # tick flown with it (10.1 s) on.
    vmax_t = np.tile(vmax0, (len(arr["t_s"]), 1))
    vmax_t[arr["t_s"] > 10.05, :6] = 5.0
    ref = compute_metrics(arr["t_s"], arr["pos_ne_m"], arr["vel_ne_mps"], vmax_t, eng.amax, eng.radius,
                          eng.params.escape_radius_m, eng.dt, arr["t_s"] >= 5.0 - 1e-9, active=arr["active"],
                          v0=np.array([v.spawn_vel_ne_mps for v in vehicles]))
    avir = res.metrics.AVIR
    assert avir == pytest.approx(ref.AVIR, rel=1e-5)  # the reference is scored from float32 states
    assert res.metrics.series["AVIR"] == pytest.approx(ref.series["AVIR"], rel=1e-4, abs=1e-6)
    assert np.abs(arr["vel_ne_mps"][arr["t_s"] > 10.05, :6]).max() <= 5.0 + 1e-4


def test_a_count_never_measured_prints_not_measured() -> None:
    import dataclasses

    res = run_batch(mission(), duration_s=5.0)
    assert res.metrics.escapes is not None  # the batch engine measures every tick
    blind = dataclasses.replace(res, metrics=dataclasses.replace(res.metrics, escapes=None))
    summary = summarise([res, blind])
    assert summary["escapes"] is None and summary["std"]["escapes"] is None
    assert summary["collisions"] == res.metrics.collisions
    line = next(x for x in format_table(summary, 2).splitlines() if x.startswith("escapes"))
    assert line.split() == ["escapes", "per", "run", "not", "measured"]
    line = next(x for x in format_table(summarise([res]), 1).splitlines() if x.startswith("escapes"))
    assert line.split()[3] == format_value(float(res.metrics.escapes), 1)


def test_trigger_events_fire_per_vehicle_with_seeded_probability() -> None:
    ev = {"when": {"guide_path": "p", "trigger_index": 10}, "select": {"formation": "A", "probability": 0.5},
          "set": {"formation": "B"}}
    moved = []
    for seed in range(6):
        eng = BatchEngine(resolve(mission(events=[ev]), seed))
        eng.run()
        moved.append(int(np.sum(eng.formation[:6] == 1)))
    assert 0 < sum(moved) < 36  # some, not all, of 6 x 6 draws
    # Same seed, same choice.
    eng = BatchEngine(resolve(mission(events=[ev]), 0))
    eng.run()
    assert int(np.sum(eng.formation[:6] == 1)) == moved[0]


def test_a_parameter_event_gives_the_selected_vehicles_their_own_parameter_set() -> None:
    ev = {"at_s": 1, "select": {"formation": "B"}, "set": {"params": {"w_separation": 2.0}}}
    eng = BatchEngine(resolve(mission(events=[ev])))
    for _ in range(15):
        eng.step()
    assert len(eng.param_sets) == 2
    assert eng.param_sets[1].w_separation == 2.0
    assert list(eng.param_group) == [0] * 6 + [1] * 4


def test_parameter_updates_redraw_limits_within_their_range() -> None:
    m = mission(sim={"duration_s": 30, "warmup_s": 0, "seed": 3, "param_update_period_s": 5})
    eng = BatchEngine(resolve(m))
    first = eng.vmax.copy()
    for _ in range(60):
        eng.step()
    assert not np.array_equal(first, eng.vmax)
    assert np.all((eng.vmax >= 7) & (eng.vmax <= 10)) and np.all((eng.amax >= 7) & (eng.amax <= 10))


def test_vehicles_join_over_time() -> None:
    forms = [{"name": "A", "guide_path": "p", "vehicles": {"count": 5},
              "spawn": {"radius_m": 20, "join_interval_s": 2.0}}]
    eng = BatchEngine(resolve(mission(formations=forms)))
    eng.step()
    assert eng.active.sum() == 1
    while eng.t < 8.05:
        eng.step()
    assert eng.active.sum() == 5


def test_wire_mode_stays_close_to_exact_observation() -> None:
    exact = run_batch(mission(), duration_s=40).metrics
    wire = run_batch(mission(), duration_s=40, wire=True).metrics
    assert abs(wire.AMD - exact.AMD) <= 0.02 * exact.AMD
    assert wire.AMD != exact.AMD  # the quantisation is really applied


def test_n_override_resizes_a_single_formation_mission() -> None:
    m = with_count(load_mission(EXAMPLE), 7)
    assert len(resolve(m).vehicles) == 7


def test_cli_writes_json_with_settings_metrics_and_per_rep_values(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    js = tmp_path / "r.json"
    rc = sitl_main(["batch", str(EXAMPLE), "--n", "6", "--duration", "30", "--reps", "2", "--seed", "5",
                    "--json", str(js), "--out", str(out)])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "AMD" in printed and "(over 2 reps)" in printed
    data = json.loads(js.read_text())
    assert data["settings"]["seeds"] == [5, 6] and data["settings"]["n_vehicles"] == 6
    assert "fcs_companion" in data["settings"]["versions"]
    metrics = data["metrics"]
    for key in ("AMD", "AVIR", "AVCR", "AWR", "ACR", "AESR", "ART_s_per_km", "collisions", "escapes",
                "max_path_deviation_m"):
        assert key in metrics
    assert len(metrics["per_rep"]) == 2
    assert metrics["AMD"] == pytest.approx(np.mean([r["AMD"] for r in metrics["per_rep"]]))
    png = out / "trajectories.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    traj = np.load(out / "trajectory.npz")
    assert traj["pos_ne_m"].shape[1:] == (6, 2)


def test_cli_reports_a_bad_mission_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\norigin: {lat_deg: 95, lon_deg: 8}\n")
    assert sitl_main(["batch", str(bad)]) == 1
    err = capsys.readouterr().err
    assert "bad.yaml:2: origin.lat_deg" in err and "Traceback" not in err


def test_n_sets_every_counted_formation_of_a_multi_formation_mission(tmp_path: Path) -> None:
    import yaml

    path = tmp_path / "two.yaml"
    path.write_text(yaml.safe_dump(mission().model_dump(mode="json")))
    js = tmp_path / "r.json"
    assert sitl_main(["batch", str(path), "--n", "5", "--duration", "10", "--json", str(js)]) == 0
    assert json.loads(js.read_text())["settings"]["n_vehicles"] == 10  # two formations of 5


def test_cli_refuses_n_for_explicit_sysids(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import yaml

    forms = [{"name": "A", "guide_path": "p", "vehicles": {"sysids": [3, 4, 5]}}]
    path = tmp_path / "ids.yaml"
    path.write_text(yaml.safe_dump(mission(formations=forms).model_dump(mode="json")))
    assert sitl_main(["batch", str(path), "--n", "5"]) == 1
    assert "sysids" in capsys.readouterr().err


def test_cli_warns_when_the_run_ends_inside_the_warm_up(capsys: pytest.CaptureFixture[str]) -> None:
    warmup = load_mission(EXAMPLE).sim.warmup_s
    assert sitl_main(["batch", str(EXAMPLE), "--n", "4", "--duration", str(warmup / 2)]) == 0
    out, err = capsys.readouterr()
    assert f"warning: --duration {warmup / 2:g} s is not longer than the mission's warm-up" in err
    assert "The means are nan because no tick was scored" in out
    assert "average minimum distance" in out  # the glossary under the table


def test_cli_table_explains_art_nan_and_prints_small_values_readably(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    js = tmp_path / "r.json"
    # 60 s of a 1 km path: nobody finishes, so ART is nan
    assert sitl_main(["batch", str(EXAMPLE), "--n", "6", "--duration", "60", "--json", str(js)]) == 0
    out = capsys.readouterr().out
    metrics = json.loads(js.read_text())["metrics"]
    assert metrics["ART_s_per_km"] is None
    assert "ART is nan because no formation reached the end of its guide path" in out
    rows = {line.split()[0]: line.split() for line in out.splitlines()[1:11]}
    assert rows["AMD"][1:3] == ["m", f"{metrics['AMD']:.2f}"]
    assert rows["ART"][2] == "nan"


def test_table_prints_small_values_in_scientific_notation() -> None:
    from sitl_harness.batch.results import format_table
    from sitl_harness.metrics import GLOSSARY

    values = {d.key: 1.0 for d in GLOSSARY} | {"ACR": 0.00012, "AWR": 0.0, "samples": 100}
    summary = {**values, "std": {d.key: 0.0 for d in GLOSSARY} | {"ACR": 0.00003}}
    rows = {line.split()[0]: line.split() for line in format_table(summary, 2).splitlines()[1:11]}
    assert rows["ACR"][2:4] == ["1.20e-04", "3.00e-05"]
    assert rows["AWR"][2:4] == ["0.00000", "0.00000"]
    assert rows["AMD"][2] == "1.00"
