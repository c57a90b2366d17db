"""``fcs-mission`` commands, the shipped mission files, the schema and per-vehicle seeding."""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import numpy as np
import pytest

from fcs_companion.core import FcsParams
from fcs_companion.errors import MissionError
from fcs_companion.mission import cli, load_mission, parse_mission, resolve, with_count
from fcs_companion.mission.model import Mission

ROOT = Path(__file__).resolve().parents[3]
MISSIONS = sorted((ROOT / "mission_files").glob("*.yaml"))
SCHEMA = ROOT / "mission_files" / "mission.schema.json"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

SPLIT = """\
version: 1
name: split
origin: {lat_deg: 47.4, lon_deg: 8.5, alt_m: 488}
guide_paths:
  - name: p1
    points_ne_m: [[0, 0], [500, 0]]
  - name: p2
    points_ne_m: [[0, 100], [500, 100], [500, 300]]
    trigger_spacing_m: 15
    loop: true
formations:
  - name: a
    guide_path: p1
    end_action: land
    vehicles:
      sysids: [1, 2, 3, 10]
      vmax_mps: 8
  - name: b
    altitude_m: 40
    guide_path: p2
    vehicles:
      count: 4
    spawn: {center_ne_m: [0, 100], radius_m: 20}
events:
  - name: split-off
    at_s: 30
    select: {formation: a, probability: 0.5}
    set: {formation: b, guide_path: p2}
  - when: {guide_path: p1, trigger_index: 10}
    select: {sysids: [1]}
    set: {vmax_mps: [5, 6], params: {w_cohesion: 0.3}}
sim: {duration_s: 120, seed: 7}
"""


@pytest.fixture
def split_file(tmp_path: Path) -> Path:
    path = tmp_path / "split.yaml"
    path.write_text(SPLIT, encoding="utf-8")
    return path


def test_there_are_mission_files() -> None:
    names = {p.name for p in MISSIONS}
    assert {"example.yaml", "exp1_straight.yaml", "exp1_folded.yaml", "exp1_sine.yaml"} <= names


@pytest.mark.parametrize("path", MISSIONS, ids=[p.name for p in MISSIONS])
def test_every_shipped_mission_validates(path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["validate", str(path)]) == 0
    out, err = capsys.readouterr()
    assert err == ""
    assert out.startswith(f"{path}: ok (") and out.endswith(" vehicles)\n")


def _headings_deg(pts: np.ndarray) -> np.ndarray:
    d = np.diff(pts, axis=0)
    return np.degrees(np.arctan2(d[:, 1], d[:, 0]))


def test_experiment1_geometry() -> None:
    paths = {name: resolve(load_mission(ROOT / "mission_files" / f"exp1_{name}.yaml")).paths[0]
             for name in ("straight", "folded", "sine")}
    assert paths["straight"].length_m == pytest.approx(1000.0)
    assert paths["straight"].n_points == 101
    folded = paths["folded"]
    assert 1000 <= folded.length_m <= 1200
    turns = np.diff(_headings_deg(folded.waypoints_ne_m))
    assert np.allclose(np.abs(turns), 60.0, atol=0.05)
    sine = paths["sine"].waypoints_ne_m
    assert np.allclose(sine[:, 1], 100 * np.sin(2 * np.pi * sine[:, 0] / 400), atol=0.006)
    assert sine[0, 0] == 0 and sine[-1, 0] == 1000 and len(sine) == 101
    for p in paths.values():
        assert p.spacing_m == pytest.approx(10.0, rel=0.01)
    for name in ("straight", "folded", "sine"):
        m = load_mission(ROOT / "mission_files" / f"exp1_{name}.yaml")
        (f,) = m.formations
        assert (f.spawn.radius_m, f.spawn.min_spacing_m, f.spawn.speed_mps) == (40, 3, (0, 3))
        assert f.vehicles.vmax_mps == (7, 10) and f.vehicles.amax_mps2 == (7, 10)
        assert (m.sim.warmup_s, m.sim.window) == (20, "until_first_finish")
        assert with_count(m, 100).formations[0].vehicles.size == 100


def test_show_lists_formations_paths_events_and_sim(split_file: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["show", str(split_file)]) == 0
    out = capsys.readouterr().out
    for text in [
        "mission 'split'",
        "formations (2):",
        "  a: 4 vehicles, sysids 1-3, 10",
        "altitude 30 m, guide path 'p1', end action land",
        "Vmax 8 m/s",
        "Amax 7..10 m/s^2",
        "  b: 4 vehicles, sysids 4-7",
        "altitude 40 m, guide path 'p2', end action hold",
        "spawn: disc r 20 m at N 0 E 100, spacing >= 3 m, speed 0..3 m/s",
        "escape horizon H 1 s, Vmax / Amax ",
        "guide paths (2):",
        "  p1: 500.0 m, 2 vertices, 51 trigger points every 10.00 m (asked 10 m), open",
        "  p2: ",
        "loop",
        "events (2):",
        "  0 'split-off': t = 30 s: join formation 'b', follow guide path 'p2'; "
        "for formation 'a', each with probability 0.5",
        "  1: on triggering point 10 of 'p1' (N 100 m, E 0 m): Vmax 5..6 m/s, w_cohesion = 0.3; "
        "for every vehicle, sysids 1",
        "duration 120 s, warmup 20 s, seed 7",
        "metric window until_first_finish",
    ]:
        assert text in out, text
    # p2 is a closed 200 + 200 + sqrt(500^2+200^2) m loop, cut into equal steps near 15 m
    loop_len = 500 + 200 + math.hypot(500, 200)
    assert f"p2: {loop_len:.1f} m, 3 vertices, {math.ceil(loop_len / 15)} trigger points" in out


def test_show_with_count_and_seed(capsys: pytest.CaptureFixture[str]) -> None:
    path = ROOT / "mission_files" / "exp1_straight.yaml"
    assert cli.main(["show", str(path), "--n", "300", "--seed", "4"]) == 0
    out = capsys.readouterr().out
    assert "alpha: 300 vehicles, sysids 1-300 (above 250: batch engine only, not MAVLink)" in out
    assert "seed 1 (shown with seed 4)" in out


def test_show_bad_file_exits_1(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(SPLIT.replace("rate", "x").replace("version: 1", "version: 3"), encoding="utf-8")
    assert cli.main(["show", str(path)]) == 1
    out, err = capsys.readouterr()
    assert out == "" and err.startswith(f"{path}:1: version: ")


def test_show_n_on_explicit_sysids_exits_1(split_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["show", str(split_file), "--n", "5"]) == 1
    assert "--n cannot resize formation 'a': it lists explicit sysids" in capsys.readouterr().err


def _png_size(data: bytes) -> tuple[int, int]:
    assert data[:8] == PNG_SIGNATURE
    assert data[12:16] == b"IHDR"
    width, height = struct.unpack(">II", data[16:24])
    return width, height


@pytest.mark.parametrize("name", ["exp1_folded.yaml", "split"])
def test_plot_writes_a_png(name: str, split_file: Path, tmp_path: Path,
                           capsys: pytest.CaptureFixture[str]) -> None:
    src = split_file if name == "split" else ROOT / "mission_files" / name
    out = tmp_path / "map.png"
    assert cli.main(["plot", str(src), "-o", str(out)]) == 0
    assert capsys.readouterr().out == f"{out}: written\n"
    data = out.read_bytes()
    assert len(data) > 20_000
    width, height = _png_size(data)
    assert width >= 800 and height >= 800


def test_plot_unwritable_output_exits_1(split_file: Path, tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["plot", str(split_file), "-o", str(tmp_path / "no" / "such" / "dir.png")]) == 1
    assert "No such file or directory" in capsys.readouterr().err


def test_committed_schema_is_the_generated_one() -> None:
    committed = SCHEMA.read_text(encoding="utf-8")
    assert committed == cli.schema_text(), "run: fcs-mission schema -o mission_files/mission.schema.json"
    assert json.loads(committed) == Mission.model_json_schema()


def test_schema_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["schema"]) == 0
    assert capsys.readouterr().out == cli.schema_text()
    out = tmp_path / "s.json"
    assert cli.main(["schema", "-o", str(out)]) == 0
    assert out.read_text(encoding="utf-8") == cli.schema_text()
    schema = json.loads(out.read_text(encoding="utf-8"))
    assert schema["additionalProperties"] is False
    assert {"name", "origin", "guide_paths", "formations"} <= set(schema["required"])


def test_usage_errors_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main([]) == 2
    assert cli.main(["plot", "x.yaml"]) == 2  # -o is required
    assert cli.main(["frobnicate"]) == 2
    assert "usage:" in capsys.readouterr().err


def test_limits_are_seeded_per_vehicle() -> None:
    m = load_mission(ROOT / "mission_files" / "exp1_straight.yaml")
    small = resolve(with_count(m, 5), seed=3)
    large = resolve(with_count(m, 80), seed=3)
    for v in small.vehicles:
        w = large.vehicle(v.sysid)
        assert (w.vmax_mps, w.amax_mps2, w.radius_m) == (v.vmax_mps, v.amax_mps2, v.radius_m)
    other_seed = resolve(with_count(m, 5), seed=4)
    assert [v.vmax_mps for v in other_seed.vehicles] != [v.vmax_mps for v in small.vehicles]
    assert resolve(with_count(m, 5), seed=3).vehicles == small.vehicles  # reproducible
    vmax = large.arrays()["vmax_mps"]
    assert np.all((vmax >= 7) & (vmax <= 10))


def test_limits_do_not_depend_on_other_formations() -> None:
    m = parse_mission(SPLIT)
    base = resolve(m, seed=1)
    data = m.model_dump()
    data["formations"][1]["vehicles"]["count"] = 40
    grown = resolve(Mission.model_validate(data), seed=1)
    for v in base.vehicles:
        assert grown.vehicle(v.sysid).vmax_mps == v.vmax_mps
        assert grown.vehicle(v.sysid).amax_mps2 == v.amax_mps2


def test_with_count_errors() -> None:
    m = parse_mission(SPLIT)
    with pytest.raises(MissionError, match="formation 'a': it lists explicit sysids"):
        with_count(m, 3)
    single = load_mission(ROOT / "mission_files" / "exp1_straight.yaml")
    explicit = single.model_dump()
    explicit["formations"][0]["vehicles"] = {"sysids": [1, 2]}
    with pytest.raises(MissionError, match="explicit sysids"):
        with_count(Mission.model_validate(explicit), 3)
    for bad in (0, -1, 10001):
        with pytest.raises(MissionError, match=f"^--n {bad}: "):
            with_count(single, bad)
    assert with_count(single, 7).formations[0].vehicles.count == 7


def test_mission_model_still_checks_references_without_the_loader() -> None:
    data = parse_mission(SPLIT).model_dump()
    data["formations"][0]["guide_path"] = "nowhere"
    with pytest.raises(ValueError, match=r"formations\.0\.guide_path: unknown guide path 'nowhere'"):
        Mission.model_validate(data)


def test_show_says_which_vehicles_are_outside_the_escape_envelope() -> None:
    # Vmax 6 at Amax 3 needs a 2 s horizon to reach Vmax within it; Amax 6 needs 1 s.
    line = cli._envelope_line([6.0, 6.0], [3.0, 6.0], FcsParams(escape_horizon_s=1.0))
    assert "Vmax / Amax 1.00..2.00 s: 1 vehicle cannot reach Vmax within H: outside" in line
    line = cli._envelope_line([6.0, 6.0], [3.0, 6.0], FcsParams(escape_horizon_s=2.0))
    assert line.endswith("H 2 s, Vmax / Amax 1.00..2.00 s: each reaches its Vmax within H")
