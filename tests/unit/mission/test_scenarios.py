"""The scenario files of Experiments 3-5: geometry, events, resizing, and short batch runs."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from fcs_companion.errors import MissionError
from fcs_companion.mission import cli, load_mission, parse_mission, resolve, with_count
from sitl_harness.batch.engine import BatchEngine, run_batch

ROOT = Path(__file__).resolve().parents[3]
MISSIONS = ROOT / "mission_files"
ANGLES = (0, 60, 90, 120, 180)


def _heading_deg(v: np.ndarray) -> float:
    return float(np.degrees(np.arctan2(v[1], v[0])))  # from north, clockwise (towards east)


@pytest.mark.parametrize("angle", ANGLES)
def test_exp3_paths_meet_at_mid_route_at_the_angle(angle: int) -> None:
    m = load_mission(MISSIONS / f"exp3_angle{angle:03d}.yaml")
    a, b = resolve(m).paths
    assert a.length_m == pytest.approx(1000, abs=0.01) and b.length_m == pytest.approx(1000, abs=0.01)
    assert a.n_points == b.n_points == 101
    mid_a, mid_b = a.trigger_points_ne_m[50], b.trigger_points_ne_m[50]
    assert np.hypot(*(mid_a - mid_b)) <= 20.0 + 1e-6  # they meet at mid-route
    # the angle between the directions of travel after the meeting point
    da = a.trigger_points_ne_m[60] - a.trigger_points_ne_m[50]
    db = b.trigger_points_ne_m[60] - b.trigger_points_ne_m[50]
    assert (_heading_deg(db) - _heading_deg(da)) % 360 == pytest.approx(angle, abs=0.01)
    assert not np.allclose(a.trigger_points_ne_m, b.trigger_points_ne_m)  # never the same path
    alpha, bravo = m.formations
    assert alpha.altitude_m == bravo.altitude_m  # one plane: they really interact
    for f, p in ((alpha, a), (bravo, b)):
        assert np.allclose(f.spawn.center_ne_m, p.waypoints_ne_m[0])
    assert (m.sim.warmup_s, m.sim.window) == (20, "until_first_finish")


def test_exp3_zero_degrees_runs_side_by_side() -> None:
    a, b = resolve(load_mission(MISSIONS / "exp3_angle000.yaml")).paths
    second_half = np.hypot(*(a.trigger_points_ne_m[50:] - b.trigger_points_ne_m[50:]).T)
    assert np.allclose(second_half, 20.0)  # parallel lines 20 m apart, both heading north
    first = np.hypot(*(a.trigger_points_ne_m[0] - b.trigger_points_ne_m[0]))
    assert first > 250  # converging from two sides


def test_with_count_resizes_every_formation_but_the_empty_ones() -> None:
    m3 = with_count(load_mission(MISSIONS / "exp3_angle090.yaml"), 7)
    assert [f.vehicles.count for f in m3.formations] == [7, 7]
    assert m3.sysids_by_formation() == [list(range(1, 8)), list(range(8, 15))]
    m4 = with_count(load_mission(MISSIONS / "exp4_hexagon.yaml"), 5)
    assert [f.vehicles.count for f in m4.formations] == [5, 5, 5, 0, 0, 0]
    with pytest.raises(MissionError, match="at least 1"):
        with_count(m4, 0)


def test_exp4_hexagon_geometry_and_events() -> None:
    m = load_mission(MISSIONS / "exp4_hexagon.yaml")
    rm = resolve(m)
    verts = {name: np.array(p) for name, p in (
        ("W", (0, -200)), ("NW", (173.205, -100)), ("NE", (173.205, 100)), ("E", (0, 200)),
        ("SE", (-173.205, 100)), ("SW", (-173.205, -100)))}
    for v in verts.values():
        assert np.hypot(*v) == pytest.approx(200, abs=0.001)
    where = {"split_W": "W", "merge_NW": "NW", "merge_SW": "SW", "split_NE": "NE", "split_SE": "SE",
             "merge_E": "E"}
    probs = {"split_W": 0.5, "split_NE": 1 / 3, "split_SE": 1 / 3}
    assert [e.name for e in m.events] == list(where)
    for e in m.events:
        assert e.when is not None and e.at_s is None
        point = rm.paths[m.path_index(e.when.guide_path)].trigger_points_ne_m[e.when.trigger_index]
        assert np.hypot(*(point - verts[where[e.name or ""]])) < 0.01, e.name
        assert e.select.probability == pytest.approx(probs.get(e.name or "", 1.0))
        assert e.set.formation is not None and e.set.guide_path is not None  # a change of group and path
        # the new path passes the event's vertex, so the vehicle picks it up where it is
        new = rm.paths[m.path_index(e.set.guide_path)]
        assert np.min(np.hypot(*(new.trigger_points_ne_m - point).T)) < 0.01
    assert sum(e.select.probability < 1 for e in m.events) == 3  # three splits, three merges
    starts = [f for f in m.formations if f.vehicles.size > 0]
    assert len(starts) == 3 and len({f.spawn.center_ne_m for f in starts}) == 3
    assert {f.altitude_m for f in m.formations} == {30}
    # merging groups arrive together: S1-W-NW as long as S2-NW, S3-SW as long as S1-W-SW
    p = {s.name: path for s, path in zip(m.guide_paths, rm.paths, strict=True)}
    assert p["a_upper"].length_m == pytest.approx(350, abs=0.01)
    assert np.hypot(*(p["b_to_t1"].waypoints_ne_m[1] - p["b_to_t1"].waypoints_ne_m[0])) == pytest.approx(
        350, abs=0.01)


def test_exp4_batch_run_fires_every_split_and_merge() -> None:
    m = with_count(load_mission(MISSIONS / "exp4_hexagon.yaml"), 6)
    engine = BatchEngine(resolve(m, seed=3), record=True)
    result = engine.run()
    assert engine.finished.all()  # every vehicle reached a target
    gp = np.stack(result.trajectory.guide_path) if result.trajectory else np.zeros((0, 0))
    names = [p.name for p in m.guide_paths]
    used = {names[k] for k in np.unique(gp)}
    assert used == set(names)  # both halves of every split were flown
    final = {m.formations[int(f)].name for f in engine.formation}
    assert final <= {"bravo", "charlie", "delta"} and "delta" in final
    assert result.metrics.samples > 0 and math.isfinite(result.metrics.AMD)


def test_exp5_circle_is_clockwise_and_the_lead_in_joins_it() -> None:
    m = load_mission(MISSIONS / "exp5_circle.yaml")
    rm = resolve(m)
    lead, circle = rm.paths
    assert circle.loop and not lead.loop
    r = np.hypot(*(circle.waypoints_ne_m - (150, 150)).T)
    assert np.allclose(r, 100, atol=0.001)
    assert circle.length_m == pytest.approx(2 * math.pi * 100, rel=0.001)
    # clockwise seen from above, north up: the signed area (east as x, north as y) is negative
    x, y = circle.waypoints_ne_m[:, 1], circle.waypoints_ne_m[:, 0]
    assert 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) < 0
    assert np.allclose(lead.waypoints_ne_m[-1], circle.waypoints_ne_m[0])  # ends on the circle
    (join,) = m.events
    assert join.when is not None and join.when.guide_path == "lead_in"
    assert join.when.trigger_index == lead.n_points - 2 and join.set.guide_path == "circle"
    (f,) = m.formations
    assert np.hypot(*(np.asarray(f.spawn.center_ne_m) - (150, 150))) > 100 + f.spawn.radius_m  # outside
    assert f.spawn.join_interval_s > 0 and m.sim.window == "all"
    assert m.sim.disturbance == 0 and m.sim.param_update_period_s is None


def test_exp5_batch_run_keeps_every_vehicle_circling() -> None:
    m = with_count(load_mission(MISSIONS / "exp5_circle.yaml"), 4)
    engine = BatchEngine(resolve(m), duration_s=80)
    engine.run()
    assert (engine.path == m.path_index("circle")).all()  # all joined the circle
    assert not engine.finished.any() and engine.laps.max() >= 0


def test_a_formation_may_start_empty() -> None:
    text = """\
version: 1
name: empty
origin: {lat_deg: 47.4, lon_deg: 8.5}
guide_paths:
  - {name: p, points_ne_m: [[0, 0], [200, 0]]}
  - {name: q, points_ne_m: [[100, 0], [100, 200]]}
formations:
  - {name: a, guide_path: p, vehicles: {count: 3}}
  - {name: b, guide_path: q, vehicles: {count: 0}}
events:
  - when: {guide_path: p, trigger_index: 10}
    select: {formation: a, probability: 0.5}
    set: {formation: b, guide_path: q}
sim: {duration_s: 60}
"""
    m = parse_mission(text)
    assert m.sysids_by_formation() == [[1, 2, 3], []]
    assert [v.formation for v in resolve(m).vehicles] == [0, 0, 0]
    assert "  b: no vehicles at start (filled in flight by events)" in cli.describe(m)
    res = run_batch(m, seed=2)
    assert np.isnan(res.finish_time_s["b"]) or res.finish_time_s["b"] > 0
    with pytest.raises(MissionError, match="the mission has no vehicles"):
        parse_mission(text.replace("count: 3", "count: 0"))


def test_every_experiment_map_plots(tmp_path: Path) -> None:
    for name in [*(f"exp3_angle{a:03d}" for a in ANGLES), "exp4_hexagon", "exp5_circle"]:
        out = tmp_path / f"{name}.png"
        cli.plot_map(load_mission(MISSIONS / f"{name}.yaml"), out)
        assert out.stat().st_size > 20_000
