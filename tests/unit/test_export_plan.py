"""``fcs-mission export-plan``: guide paths as QGroundControl plan files.

The validator below is written from QGroundControl's "Plan File Format" (dev guide,
docs/en/qgc-dev-guide/file_formats/plan.md) and the keys its loader requires
(MissionController::_loadJsonMissionFileV2, SimpleMissionItem::load): a plan QGC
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
from fcs_companion.mission import cli, load_mission, parse_mission, resolve

ROOT = Path(__file__).resolve().parents[2]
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


def qgc_plan_problems(plan: Any) -> list[str]:
    """What QGroundControl's plan loader would object to (empty list: a valid plan)."""
    out: list[str] = []
    if not isinstance(plan, dict):
        return ["top level is not an object"]
    if plan.get("fileType") != "Plan":
        out.append("fileType must be 'Plan'")
    if plan.get("version") != 1:
        out.append("version must be 1")
    if not isinstance(plan.get("groundStation"), str):
        out.append("groundStation must be a string")
    fence = plan.get("geoFence", {"circles": [], "polygons": [], "version": 2})
    if not (isinstance(fence, dict) and isinstance(fence.get("circles"), list)
            and isinstance(fence.get("polygons"), list) and fence.get("version") == 2):
        out.append("geoFence must be {circles: [], polygons: [], version: 2}")
    rally = plan.get("rallyPoints", {"points": [], "version": 2})
    if not (isinstance(rally, dict) and isinstance(rally.get("points"), list) and rally.get("version") == 2):
        out.append("rallyPoints must be {points: [], version: 2}")
    m = plan.get("mission")
    if not isinstance(m, dict):
        return [*out, "mission must be an object"]
    if m.get("version") != 2:
        out.append("mission.version must be 2")
    for key, required in (("firmwareType", True), ("vehicleType", False), ("cruiseSpeed", False),
                          ("hoverSpeed", False), ("globalPlanAltitudeMode", False)):
        if (key in m and not _number(m[key])) or (required and key not in m):
            out.append(f"mission.{key} must be a number")
    home = m.get("plannedHomePosition")
    if not (isinstance(home, list) and len(home) == 3 and all(_number(v) for v in home)):
        out.append("mission.plannedHomePosition must be [lat, lon, alt]")
    items = m.get("items")
    if not (isinstance(items, list) and items):
        return [*out, "mission.items must be a non-empty list"]
    for k, it in enumerate(items):
        where = f"mission.items.{k}"
        if not isinstance(it, dict) or it.get("type") != "SimpleItem":
            out.append(f"{where}: not a SimpleItem")
            continue
        for key in ("frame", "command"):
            if not _number(it.get(key)):
                out.append(f"{where}.{key} must be a number")
        if not isinstance(it.get("autoContinue"), bool):
            out.append(f"{where}.autoContinue must be a bool")
        if "doJumpId" in it and not _number(it["doJumpId"]):
            out.append(f"{where}.doJumpId must be a number")
        params = it.get("params")
        if not (isinstance(params, list) and len(params) == 7):
            out.append(f"{where}.params must hold 7 values")
        elif not all(_number(p) or p is None for p in params):
            out.append(f"{where}.params must be numbers or null")
        alt_keys = ("AltitudeMode", "Altitude", "AMSLAltAboveTerrain")
        given = [key in it for key in alt_keys]
        if any(given) and not all(given):
            out.append(f"{where}: AltitudeMode, Altitude and AMSLAltAboveTerrain go together")
        elif all(given) and not all(_number(it[key]) or it[key] is None for key in alt_keys):
            out.append(f"{where}: altitude keys must be numbers or null")
    return out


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
    bad["mission"]["items"][0]["params"] = [0, 0, 0]
    del bad["mission"]["items"][1]["Altitude"]
    assert len(qgc_plan_problems(bad)) == 4
    assert qgc_plan_problems({"fileType": "Plan", "version": 1, "groundStation": "x",
                              "mission": {"items": []}})[-1] == "mission.items must be a non-empty list"


@pytest.mark.parametrize(("mission", "path"), [("exp1_sine.yaml", "sine"), ("exp3_angle060.yaml", "path_b"),
                                                 ("exp4_hexagon.yaml", "b_to_t1"),
                                                 ("exp5_circle.yaml", "circle")])
def test_plan_is_valid_and_round_trips_to_the_path(mission: str, path: str, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    m = load_mission(MISSIONS / mission)
    plan = _export(tmp_path, MISSIONS / mission, path)
    assert f"{path}.plan: written (" in capsys.readouterr().out
    assert qgc_plan_problems(plan) == []
    items = plan["mission"]["items"]
    gp = resolve(m).paths[m.path_index(path)]
    assert len(items) == len(gp.waypoints_ne_m)  # one waypoint per vertex
    assert [it["doJumpId"] for it in items] == list(range(1, len(items) + 1))
    assert {(it["command"], it["frame"], it["autoContinue"]) for it in items} == {(16, 3, True)}
    o = m.origin
    assert plan["mission"]["plannedHomePosition"] == [o.lat_deg, o.lon_deg, o.alt_m]
    frame = LocalFrame(o.lat_deg, o.lon_deg, o.alt_m)
    lat = np.array([it["params"][4] for it in items])
    lon = np.array([it["params"][5] for it in items])
    ne = frame.to_ned(lat, lon, np.full(len(lat), o.alt_m))[:, :2]
    assert np.max(np.hypot(*(ne - gp.waypoints_ne_m).T)) < 0.01  # within 1 cm
    flown_by = next(f for f in m.formations if f.guide_path == path) if path != "circle" else m.formations[0]
    assert {it["params"][6] for it in items} == {it["Altitude"] for it in items} == {flown_by.altitude_m}


def test_firmware_altitude_and_speed_options(tmp_path: Path) -> None:
    mission = MISSIONS / "exp3_angle090.yaml"
    assert _export(tmp_path, mission, "path_a")["mission"]["firmwareType"] == 12  # px4 by default
    plan = _export(tmp_path, mission, "path_a", "--firmware", "ardupilot", "--alt", "55")
    assert plan["mission"]["firmwareType"] == 3
    assert {it["params"][6] for it in plan["mission"]["items"]} == {55.0}
    assert plan["mission"]["vehicleType"] == 2 and plan["mission"]["hoverSpeed"] == 8.5  # Vmax 7..10


def test_latlon_vertices_are_used_as_written_and_event_only_paths_have_an_altitude() -> None:
    plan = cli.export_plan(parse_mission(LATLON), "east_loop")
    assert [it["params"][4:6] for it in plan["mission"]["items"]] == [
        [47.3978, 8.5470], [47.4060, 8.5470], [47.4060, 8.5600]]
    assert plan["mission"]["items"][0]["Altitude"] == 45 and plan["mission"]["cruiseSpeed"] == 6
    hexagon = load_mission(MISSIONS / "exp4_hexagon.yaml")  # a_lower is reached through split_W only
    lower = cli.export_plan(hexagon, "a_lower")
    assert lower["mission"]["items"][0]["Altitude"] == hexagon.formations[3].altitude_m
    with pytest.raises(MissionError, match="no formation flies guide path 'north'; give the altitude"):
        cli.export_plan(parse_mission(LATLON), "north")
    assert cli.export_plan(parse_mission(LATLON), "north", alt_m=20)["mission"]["cruiseSpeed"] == 8.5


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
    assert cli.main(["export-plan", str(mission), "-o", str(out)]) == 2  # --path is required
