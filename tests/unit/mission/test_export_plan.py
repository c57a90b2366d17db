"""``fcs-mission export-plan``: guide paths as QGroundControl plan files.

The validator below is written from QGroundControl's "Plan File Format" (dev guide,
docs/en/qgc-dev-guide/file_formats/plan.md: every key it lists as required, with its type) and the
keys its loader requires (MissionController::_loadJsonMissionFileV2, MissionItem::load): a plan QGC
would refuse fails here first.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fcs_companion.errors import MissionError
from fcs_companion.geodesy import LocalFrame
from fcs_companion.mission import Mission, cli, load_mission, parse_mission, qgc, resolve

ROOT = Path(__file__).resolve().parents[3]
MISSIONS = ROOT / "mission_files"

LATLON = """\
version: 1
name: latlon
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488}
guide_paths:
  - name: north
    points_ne_m: [[0, 0], [300, 0]]
  - name: east_loop
    points_latlon_deg: [[47.3978, 8.5470], [47.4060, 8.5470], [47.4060, 8.5600]]
    loop: true
formations:
  - name: alpha
    altitude_m: 45
    guide_path: east_loop
    vehicles: {count: 2, vmax_mps: 6}
"""


def _number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _integer(x: Any) -> bool:
    return _number(x) and float(x).is_integer()


def _keys(obj: dict[str, Any], where: str, spec: dict[str, Any]) -> list[str]:
    """One problem per key of ``spec`` missing from ``obj`` or failing its check."""
    return [f"{where}.{key} missing" if key not in obj else f"{where}.{key} is {obj[key]!r}: {why}"
            for key, (check, why) in spec.items() if key not in obj or not check(obj[key])]


_TOP = {"fileType": (lambda v: v == "Plan", "must be 'Plan'"), "version": (lambda v: v == 1, "must be 1"),
        "groundStation": (lambda v: isinstance(v, str), "must be a string"),
        "mission": (lambda v: isinstance(v, dict), "must be an object"),
        "geoFence": (lambda v: isinstance(v, dict) and isinstance(v.get("circles"), list)
                     and isinstance(v.get("polygons"), list) and v.get("version") == 2,
                     "must be {circles: [], polygons: [], version: 2}"),
        "rallyPoints": (lambda v: isinstance(v, dict) and isinstance(v.get("points"), list)
                        and v.get("version") == 2, "must be {points: [], version: 2}")}
_MISSION = {"version": (lambda v: v == 2, "must be 2"),
            "firmwareType": (_integer, "must be a MAV_AUTOPILOT number"),
            "vehicleType": (_integer, "must be a MAV_TYPE number"),
            "globalPlanAltitudeMode": (_integer, "must be an altitude mode number"),
            "cruiseSpeed": (_number, "must be a number"), "hoverSpeed": (_number, "must be a number"),
            "plannedHomePosition": (lambda v: isinstance(v, list) and len(v) == 3 and all(map(_number, v))
                                    and -90 <= v[0] <= 90 and -180 <= v[1] <= 180, "must be [lat, lon, alt]"),
            "items": (lambda v: isinstance(v, list) and len(v) > 0, "must be a non-empty list")}
_ITEM = {"type": (lambda v: v == "SimpleItem", "must be 'SimpleItem'"),
         "command": (_integer, "must be a MAV_CMD number"), "frame": (_integer, "must be a MAV_FRAME number"),
         "autoContinue": (lambda v: isinstance(v, bool), "must be a bool"),
         "doJumpId": (_integer, "must be a number"),
         "params": (lambda v: isinstance(v, list) and len(v) == 7 and all(_number(p) or p is None for p in v),
                    "must hold 7 numbers or nulls"),
         "Altitude": (_number, "must be a number"),
         "AltitudeMode": (_integer, "must be an altitude mode number"),
         "AMSLAltAboveTerrain": (lambda v: v is None or _number(v), "must be a number or null")}


def qgc_plan_problems(plan: Any) -> list[str]:
    """What QGroundControl's plan loader, or its plan file format, would object to (empty: a valid plan).

    Every key the format lists as required, with its type; every mission item a SimpleItem with the
    keys QGroundControl writes (MissionItem::load requires type, frame, command, params of 7 numbers or
    nulls, autoContinue), jump ids 1, 2, ... and coordinates on the globe.
    """
    if not isinstance(plan, dict):
        return ["top level is not an object"]
    out = _keys(plan, "plan", _TOP)
    m = plan.get("mission")
    if not isinstance(m, dict):
        return out
    out += _keys(m, "mission", _MISSION)
    items = m.get("items")
    if not (isinstance(items, list) and items):
        return out
    for k, it in enumerate(items):
        if not isinstance(it, dict):
            out.append(f"mission.items.{k} is not an object")
            continue
        out += _keys(it, f"mission.items.{k}", _ITEM)
        if it.get("doJumpId") != k + 1:
            out.append(f"mission.items.{k}.doJumpId is {it.get('doJumpId')!r}, not {k + 1}")
        params = it.get("params")
        lat, lon = (params[4], params[5]) if isinstance(params, list) and len(params) == 7 else (0, 0)
        if _number(lat) and _number(lon) and not (-90 <= lat <= 90 and -180 <= lon <= 180):
            out.append(f"mission.items.{k}.params: lat/lon {params[4:6]} off the globe")
    return out


def _rounded_to_1e7(x: float) -> bool:
    return abs(x * 1e7 - round(x * 1e7)) < 1e-6


def _export(tmp_path: Path, mission: Path, path: str, *extra: str) -> dict[str, Any]:
    out = tmp_path / f"{path}.plan"
    assert cli.main(["export-plan", str(mission), "--path", path, "-o", str(out), *extra]) == 0
    return json.loads(out.read_text(encoding="utf-8"))


def test_the_validator_catches_what_qgc_refuses() -> None:
    good = cli.export_plan(parse_mission(LATLON), "north", alt_m=20)
    assert qgc_plan_problems(good) == []
    bad = json.loads(json.dumps(good))
    bad["fileType"] = "Mission"
    del bad["mission"]["firmwareType"]
    bad["mission"]["hoverSpeed"] = "fast"
    bad["mission"]["items"][0]["params"] = [0, 0, 0]
    del bad["mission"]["items"][1]["Altitude"]
    bad["mission"]["items"][1]["autoContinue"] = 1
    bad["mission"]["items"][2]["doJumpId"] = 7
    bad["mission"]["items"][2]["params"][4] = 91.0
    del bad["rallyPoints"]
    problems = qgc_plan_problems(bad)
    assert [p.split(" ")[0] for p in problems] == [
        "plan.fileType", "plan.rallyPoints", "mission.firmwareType", "mission.hoverSpeed",
        "mission.items.0.params", "mission.items.1.autoContinue", "mission.items.1.Altitude",
        "mission.items.2.doJumpId", "mission.items.2.params:"], problems
    empty = {"fileType": "Plan", "version": 1, "groundStation": "x", "mission": {"items": []},
             "geoFence": {"circles": [], "polygons": [], "version": 2},
             "rallyPoints": {"points": [], "version": 2}}
    assert qgc_plan_problems(empty)[-1] == (
        "mission.items is []: must be a non-empty list")


def _check_plan(plan: dict[str, Any], mission: Mission, paths: list[str], alt_m: float) -> None:
    """A valid plan: takeoff to ``alt_m`` at home, then the vertices of ``paths`` (within 1 cm), at ``alt_m``,
    every coordinate rounded to 1e-7 deg."""
    assert qgc_plan_problems(plan) == []
    o = mission.origin
    home = plan["mission"]["plannedHomePosition"]
    assert home == [round(o.lat_deg, 7), round(o.lon_deg, 7), o.alt_m]
    takeoff, *items = plan["mission"]["items"]
    assert (takeoff["command"], takeoff["frame"], takeoff["params"][4:], takeoff["Altitude"]) == (
        22, 3, [home[0], home[1], alt_m], alt_m)
    assert {(it["command"], it["frame"], it["autoContinue"], it["params"][6], it["Altitude"])
            for it in items} == {(16, 3, True, alt_m, alt_m)}
    assert all(_rounded_to_1e7(x) for it in plan["mission"]["items"] for x in it["params"][4:6])
    assert all(_rounded_to_1e7(x) for x in home[:2])
    frame = LocalFrame(o.lat_deg, o.lon_deg, o.alt_m)
    rm = resolve(mission)
    want = np.vstack([rm.paths[mission.path_index(p)].waypoints_ne_m for p in paths])
    lat = np.array([it["params"][4] for it in items])
    lon = np.array([it["params"][5] for it in items])
    ne = frame.to_ned(lat, lon, np.full(len(lat), o.alt_m))[:, :2]
    assert ne.shape == want.shape  # one waypoint per vertex
    assert np.max(np.hypot(*(ne - want).T)) < 0.01  # within 1 cm after rounding to 1e-7 deg


@pytest.mark.parametrize(("mission", "path"), [("exp1_sine.yaml", "sine"), ("exp3_angle060.yaml", "path_b"),
                                                 ("exp4_hexagon.yaml", "b_to_t1"),
                                                 ("exp5_circle.yaml", "circle")])
def test_plan_of_one_path_is_valid_and_round_trips_to_the_path(mission: str, path: str, tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    m = load_mission(MISSIONS / mission)
    plan = _export(tmp_path, MISSIONS / mission, path)
    n = len(resolve(m).paths[m.path_index(path)].waypoints_ne_m)
    assert capsys.readouterr().out == (f"{tmp_path / path}.plan: written (takeoff and {n} waypoints of guide "
                                       f"path {path!r} at 30 m, firmware px4)\n")
    _check_plan(plan, m, [path], 30.0)


@pytest.mark.parametrize("mission", sorted(p.name for p in MISSIONS.glob("*.yaml")))
def test_one_plan_per_formation_holds_every_path_it_flies(mission: str, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    m = load_mission(MISSIONS / mission)
    out = tmp_path / "plans"
    assert cli.main(["export-plan", str(MISSIONS / mission), "-o", str(out)]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert sorted(p.name for p in out.iterdir()) == sorted(f"{f.name}.plan" for f in m.formations)
    routes = qgc.routes(m)
    for f in m.formations:
        _check_plan(json.loads((out / f"{f.name}.plan").read_text(encoding="utf-8")), m, routes[f.name],
                    f.altitude_m)
    assert len(printed) == len(m.formations)  # no path of a shipped mission is left out
    assert {p for r in routes.values() for p in r} == {p.name for p in m.guide_paths}


def test_a_route_follows_the_events() -> None:
    circle = load_mission(MISSIONS / "exp5_circle.yaml")  # alpha: the lead-in, then the circle by event
    assert qgc.routes(circle) == {"alpha": ["lead_in", "circle"]}
    hexagon = load_mission(MISSIONS / "exp4_hexagon.yaml")  # splits and merges onto the paths they start on
    assert qgc.routes(hexagon) == {f.name: [f.guide_path] for f in hexagon.formations}
    m = parse_mission(LATLON + "events:\n  - {at_s: 5, set: {guide_path: north}}\n")
    assert qgc.routes(m) == {"alpha": ["east_loop", "north"]}  # an event for every vehicle


def test_paths_no_formation_flies_are_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "m.yaml"
    path.write_text(LATLON, encoding="utf-8")
    assert cli.main(["export-plan", str(path), "-o", str(tmp_path / "plans")]) == 0
    assert capsys.readouterr().out.splitlines() == [
        f"{tmp_path / 'plans' / 'alpha.plan'}: written (takeoff and 3 waypoints of guide path 'east_loop' "
        f"at 45 m, firmware px4)",
        "guide path 'north': no formation flies it, so no plan holds it "
        "(export it alone with --path north --alt M)"]


def test_firmware_altitude_and_speed_options(tmp_path: Path) -> None:
    mission = MISSIONS / "exp3_angle090.yaml"
    assert _export(tmp_path, mission, "path_a")["mission"]["firmwareType"] == 12  # px4 by default
    plan = _export(tmp_path, mission, "path_a", "--firmware", "ardupilot", "--alt", "55")
    assert plan["mission"]["firmwareType"] == 3
    assert {it["params"][6] for it in plan["mission"]["items"]} == {55.0}
    assert plan["mission"]["vehicleType"] == 2 and plan["mission"]["hoverSpeed"] == 8.5  # Vmax 7..10
    plans = qgc.formation_plans(load_mission(mission), firmware="ardupilot")
    assert {p["mission"]["firmwareType"] for p in plans.values()} == {3}


def test_latlon_vertices_are_used_as_written_and_event_only_paths_have_an_altitude() -> None:
    plan = cli.export_plan(parse_mission(LATLON), "east_loop")
    assert [it["params"][4:6] for it in plan["mission"]["items"][1:]] == [
        [47.3978, 8.5470], [47.4060, 8.5470], [47.4060, 8.5600]]
    assert plan["mission"]["items"][0]["Altitude"] == 45 and plan["mission"]["cruiseSpeed"] == 6
    hexagon = load_mission(MISSIONS / "exp4_hexagon.yaml")  # a_lower is reached through split_W only
    lower = cli.export_plan(hexagon, "a_lower")
    assert lower["mission"]["items"][0]["Altitude"] == hexagon.formations[3].altitude_m
    with pytest.raises(MissionError, match="no formation flies guide path 'north'; give the altitude"):
        cli.export_plan(parse_mission(LATLON), "north")
    assert cli.export_plan(parse_mission(LATLON), "north", alt_m=20)["mission"]["cruiseSpeed"] == 8.5


@pytest.mark.parametrize("alt", [math.nan, math.inf, 1e308, -5000.0])
def test_an_altitude_off_the_limits_is_refused(alt: float) -> None:
    with pytest.raises(MissionError, match=r"^--alt .*: the altitude above home is a number in "
                                           r"\[-1000, 10000\] m$"):
        cli.export_plan(load_mission(MISSIONS / "exp5_circle.yaml"), "circle", alt_m=alt)


def test_an_altitude_off_the_limits_on_the_command_line(tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "x.plan"
    assert cli.main(["export-plan", str(MISSIONS / "exp5_circle.yaml"), "--path", "circle", "-o", str(out),
                     "--alt", "1e308"]) == 1
    assert capsys.readouterr().err == ("--alt 1e+308: the altitude above home is a number in "
                                       "[-1000, 10000] m\n")
    assert not out.exists()


def test_the_output_is_a_file_with_path_and_a_directory_without(tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    mission = str(MISSIONS / "exp5_circle.yaml")
    a_file = tmp_path / "f.plan"
    a_file.write_text("", encoding="utf-8")
    assert cli.main(["export-plan", mission, "-o", str(a_file)]) == 2
    assert cli.main(["export-plan", mission, "--path", "circle", "-o", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert f"export-plan -o: {a_file} is an existing file, not a directory" in err
    assert f"export-plan -o: {tmp_path} is a directory, not a file" in err
    assert a_file.read_text(encoding="utf-8") == ""


def test_unknown_path_exits_1_with_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    mission = MISSIONS / "exp5_circle.yaml"
    out = tmp_path / "x.plan"
    assert cli.main(["export-plan", str(mission), "--path", "nope", "-o", str(out)]) == 1
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err == f"{mission}: unknown guide path 'nope'; known: lead_in, circle\n"
    assert not out.exists()
    assert cli.main(["export-plan", str(mission), "--path", "circle", "-o", str(out),
                     "--firmware", "apm"]) == 2  # argparse: a bad choice is a usage error
    assert cli.main(["export-plan", str(mission)]) == 2  # -o is required
    assert cli.main(["export-plan", str(mission), "-o", str(tmp_path / "d"), "--alt", "40"]) == 1
    assert capsys.readouterr().err.endswith("--alt needs --path: a formation's plan flies at the formation's "
                                            "altitude\n")
