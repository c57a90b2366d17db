"""Mission files cannot exhaust the machine: every size a mission asks for is bounded.

The hypothesis test puts absurd values (huge, tiny, negative, NaN, infinite, the limits themselves
and just past them, wrong types) into every numeric field of :data:`FULL`, a mission that gives
every one, and runs ``fcs-mission validate`` and ``fcs-companion --mission`` on each file in a
separate process whose address space is capped at 500 MB: each must end with a mission error
(validate: one ``file:line: field: message`` line per problem; fcs-companion: exit 1) or, for a
valid file, run the companion's first navigation tick. The process runs this file as a script.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import re
import resource
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from fcs_companion.mission import limits

ROOT = Path(__file__).resolve().parents[3]
SCHEMA = json.loads((ROOT / "mission_files" / "mission.schema.json").read_text(encoding="utf-8"))
CAP_BYTES = 500 * 1024 * 1024
PROBLEM = re.compile(r"^.+?(:(\d+|\?): (\(top level\)|\S+))?: .+$")
"""A problem line: ``file:line: field.path: message``, or ``file: message`` for the file as a whole."""

FULL = """\
version: 1
name: full
description: every numeric field of the format, each given once or more
origin: {lat_deg: 47.397742, lon_deg: 8.545594, alt_m: 488.0}
rate_hz: 10
closed_swarm: true
fcs:
  separation_radius_m: 50
  alignment_radius_m: 75
  cohesion_radius_m: 90
  trigger_radius_m: 50
  escape_radius_m: 3
  w_separation: 1.2
  w_guidance: 1.0
  w_alignment: 0.1
  w_cohesion: 0.1
  escape_horizon_s: 1.0
  escape_right_preference: 0.1
  escape_headings: 72
guide_paths:
  - name: ne
    points_ne_m: [[0, 0], [400, 0], [400, 300]]
    trigger_spacing_m: 10
  - name: ll
    points_latlon_deg: [[47.3978, 8.5470], [47.4010, 8.5470], [47.4010, 8.5500]]
    trigger_spacing_m: 15
    loop: true
formations:
  - name: a
    altitude_m: 30
    guide_path: ne
    vehicles:
      count: 4
      vmax_mps: [7, 10]
      amax_mps2: 8
      radius_m: 1
      overrides: [{sysid: 2, vmax_mps: 6, amax_mps2: 5, radius_m: 1.5}]
    spawn: {center_ne_m: [0, 0], radius_m: 40, min_spacing_m: 3, speed_mps: [0, 3], start_s: 0,
            join_interval_s: 1}
  - name: b
    altitude_m: 40
    guide_path: ll
    vehicles: {sysids: [10, 11], vmax_mps: 9, amax_mps2: [6, 9], radius_m: 1}
    spawn: {center_ne_m: [50, 100], radius_m: 20}
events:
  - name: timed
    at_s: 30
    select: {formation: a, sysids: [1, 2], probability: 0.5}
    set:
      formation: b
      guide_path: ll
      vmax_mps: [5, 6]
      amax_mps2: 4
      params: {separation_radius_m: 40, alignment_radius_m: 70, cohesion_radius_m: 80,
               trigger_radius_m: 30, escape_radius_m: 2, escape_horizon_s: 0.5, w_separation: 1,
               w_guidance: 1, w_alignment: 0.2, w_cohesion: 0.2}
  - when: {guide_path: ne, trigger_index: 10}
    set: {vmax_mps: 8}
sim: {duration_s: 120, warmup_s: 20, seed: 1, disturbance: 0.05, param_update_period_s: 30,
      window: all, stop_when_finished: false}
companion: {silent_peer_hold_s: 20, silent_peer_dead_reckoning_s: 3}
"""

Loc = tuple[int | str, ...]


def numeric_leaves(data: Any, loc: Loc = ()) -> list[Loc]:
    """Where ``data`` holds a number (bools are not numbers)."""
    if isinstance(data, dict):
        return [x for k, v in data.items() for x in numeric_leaves(v, (*loc, k))]
    if isinstance(data, list):
        return [x for k, v in enumerate(data) for x in numeric_leaves(v, (*loc, k))]
    return [loc] if isinstance(data, (int, float)) and not isinstance(data, bool) else []


def _deref(node: dict[str, Any], where: str) -> tuple[dict[str, Any], str]:
    ref = node.get("$ref")
    if ref is None:
        return node, where
    name = ref.rsplit("/", 1)[-1]
    return SCHEMA["$defs"][name], name


def _is_numeric(node: dict[str, Any]) -> bool:
    """True if a value of this (property) schema may be a number, or a list or pair of numbers."""
    if node.get("type") in ("number", "integer"):
        return True
    subs = [*node.get("anyOf", []), *node.get("prefixItems", []),
            *([node["items"]] if isinstance(node.get("items"), dict) else [])]
    return any("$ref" not in s and _is_numeric(s) for s in subs)


def schema_numeric_fields() -> set[tuple[str, str]]:
    """(model, field) of every field of the schema that holds numbers."""
    out = set()
    for name, node in [("Mission", SCHEMA), *SCHEMA["$defs"].items()]:
        out |= {(name, prop) for prop, sub in node.get("properties", {}).items() if _is_numeric(sub)}
    return out


def covered_fields(data: Any, node: dict[str, Any] = SCHEMA, where: str = "Mission",
                   prop: str = "") -> set[tuple[str, str]]:
    """(model, field) of every number in ``data``, found by walking it along the schema."""
    node, where = _deref(node, where)
    if "anyOf" in node:
        kind = {dict: "object", list: "array", type(None): "null", str: "string", bool: "boolean"}.get(
            type(data), "number")
        members = [_deref(m, where) for m in node["anyOf"]]
        node, where = next((m, w) for m, w in members if m.get("type", "object") == kind
                           or (kind == "number" and m.get("type") == "integer"))
    if isinstance(data, dict):
        return {x for k, v in data.items() for x in covered_fields(v, node["properties"][k], where, k)}
    if isinstance(data, list):
        items = node.get("prefixItems") or [node["items"]] * len(data)
        return {x for v, sub in zip(data, items, strict=True) for x in covered_fields(v, sub, where, prop)}
    return {(where, prop)} if isinstance(data, (int, float)) and not isinstance(data, bool) else set()


def _walk_schema(node: Any, path: str = "") -> list[tuple[str, dict[str, Any]]]:
    if isinstance(node, dict):
        return [(path, node), *(x for k, v in node.items() for x in _walk_schema(v, f"{path}/{k}"))]
    if isinstance(node, list):
        return [x for k, v in enumerate(node) for x in _walk_schema(v, f"{path}/{k}")]
    return []


def test_full_mission_is_valid_and_gives_every_numeric_field() -> None:
    from fcs_companion.mission import parse_mission

    parse_mission(FULL)
    assert covered_fields(yaml.safe_load(FULL)) == schema_numeric_fields()


def test_every_number_list_and_string_of_the_schema_is_bounded() -> None:
    unbounded = []
    for path, node in _walk_schema(SCHEMA):
        kind = node.get("type")
        if kind in ("number", "integer") and "const" not in node and not (
                {"minimum", "exclusiveMinimum"} & node.keys() and "maximum" in node):
            unbounded.append(path)
        if kind == "array" and "maxItems" not in node:
            unbounded.append(path)
        if kind == "string" and "maxLength" not in node and "enum" not in node:
            unbounded.append(path)
    assert unbounded == []


def test_docs_list_every_limit() -> None:
    docs = (ROOT / "docs" / "mission-format.md").read_text(encoding="utf-8")
    table = docs[docs.index("## Limits"):]
    assert [name for name in limits.__all__ if f"`{name}`" not in table] == []


# ----------------------------------------------------------------------------------------- absurd values

def _limit_values() -> list[float]:
    """Every limit, its negative, and just past it."""
    out: list[float] = []
    for name in limits.__all__:
        v = float(getattr(limits, name))
        out += [v, -v, math.nextafter(v, math.inf), v * (1 + 1e-9) + 1e-9]
    return out


ABSURD_CONSTANTS: list[Any] = [
    0, -0.0, -1, 1, 0.5, 1e308, -1e308, 1e-308, -1e-308, 5e-324, 1e300, 1e30, math.nan, math.inf, -math.inf,
    2**31, 2**63, -(2**63), 10**400, -(10**400), True, False, None, "10", "1e308", "", [], {}, [1e308, 1e308],
    [0, 0], [1, 2, 3], [math.nan, 1], {"a": 1}, *_limit_values(),
]


SWEEP: list[Any] = [1e308, -1e308, 1e-3, 1e-308, -1, math.nan, math.inf, 10**400, True, "10"]
"""Put into every numeric field, one at a time, before the random combinations."""


def absurd_values() -> Any:
    from hypothesis import strategies as st

    return st.one_of(st.sampled_from(ABSURD_CONSTANTS), st.floats(), st.integers(-(10**30), 10**30),
                     st.floats(-1e6, 1e6))


def edited(data: Any, edits: list[tuple[Loc, Any]]) -> Any:
    """A deep copy of ``data`` with each (location, value) set."""
    out = json.loads(json.dumps(data))
    for loc, value in edits:
        node = out
        for key in loc[:-1]:
            node = node[key]
        node[loc[-1]] = value
    return out


def _first_tick(mission: Any) -> None:
    """What a companion computes on its first navigation tick, for the mission's first vehicle."""
    from fcs_companion.core import compute_accelerations
    from fcs_companion.mission import resolve

    rm = resolve(mission)
    v = rm.vehicles[0]
    pos = np.array([v.spawn_pos_ne_m])
    _, _, target = rm.paths[v.guide_path].update(pos, [0], [0], rm.params.trigger_radius_m)
    compute_accelerations(pos, np.array([v.spawn_vel_ne_mps]), np.array([v.formation]),
                          np.array([v.vmax_mps]), np.array([v.amax_mps2]), target, rm.params, rows=[0])


def check_file(path: Path, busy_port: int) -> list[str]:
    """``fcs-mission validate`` and ``fcs-companion --mission`` on one file; validate's problems.

    Anything but the mission error (an exception, a traceback, a line that is no problem line)
    fails. A valid file's companion must get as far as opening its links (refused: the port is
    busy), and its first navigation tick is run here.
    """
    from fcs_companion.mavlink import cli as companion
    from fcs_companion.mission import cli, load_mission

    out, err = io.StringIO(), io.StringIO()
    status = cli.validate_files([str(path)], out, err)
    mission = load_mission(path) if status == 0 else None
    if status:
        assert out.getvalue() == "" and err.getvalue(), err.getvalue()
        bad = [line for line in err.getvalue().splitlines() if not PROBLEM.match(line)]
        assert bad == [], bad
    sysid = mission.sysids_by_formation()[0][0] if mission and mission.formations[0].vehicles.size else 1
    log = io.StringIO()
    with contextlib.redirect_stderr(log):
        rc = companion.main(["--mission", str(path), "--sysid", str(min(sysid, 250)),
                             "--autopilot", f"udpin:127.0.0.1:{busy_port}", "--swarm", "udpout:127.0.0.1:9",
                             "--unsigned"])
    assert rc == 1, log.getvalue()
    assert "Traceback" not in log.getvalue()
    if mission is None:
        assert log.getvalue().startswith(f"fcs-companion: {path}:"), log.getvalue()
        return err.getvalue().splitlines()
    if mission.sysids_by_formation()[0] and sysid <= 250:
        assert f"link udpin:127.0.0.1:{busy_port}: " in log.getvalue(), log.getvalue()
    _first_tick(mission)
    return []


def _child(examples: int) -> None:
    """Every numeric field with each :data:`SWEEP` value, then ``examples`` random combinations of
    absurd values, in this (capped) process; print the counts and the peak memory."""
    resource.setrlimit(resource.RLIMIT_AS, (CAP_BYTES, CAP_BYTES))
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    base = yaml.safe_load(FULL)
    locs = numeric_leaves(base)
    counts = {"valid": 0, "refused": 0}
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    port = busy.getsockname()[1]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "m.yaml"
        for loc in locs:
            for value in SWEEP:
                text = yaml.safe_dump(edited(base, [(loc, value)]), sort_keys=False)
                path.write_text(text, encoding="utf-8")
                counts["refused" if check_file(path, port) else "valid"] += 1

        @settings(max_examples=examples, database=None, deadline=None, derandomize=True,
                  suppress_health_check=list(HealthCheck))
        @given(st.lists(st.tuples(st.sampled_from(locs), absurd_values()), min_size=1, max_size=3))
        def check(edits: list[tuple[Loc, Any]]) -> None:
            path.write_text(yaml.safe_dump(edited(base, edits), sort_keys=False), encoding="utf-8")
            counts["refused" if check_file(path, port) else "valid"] += 1

        check()
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({**counts, "peak_rss_mb": peak_mb}))


def _run_capped(*args: str, timeout_s: float = 240) -> dict[str, Any]:
    """This file as a script in a fresh process capped at 500 MB; its JSON summary."""
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}  # no per-thread BLAS arenas
    proc = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True, env=env,
                          timeout=timeout_s, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-6000:]
    summary: dict[str, Any] = json.loads(proc.stdout.splitlines()[-1])
    return summary


@pytest.mark.slow
def test_absurd_values_end_in_the_mission_error_within_500_mb() -> None:
    summary = _run_capped("absurd", "120")
    assert summary["valid"] >= 20 and summary["refused"] >= 500, summary  # both branches were run
    assert summary["peak_rss_mb"] < 500, summary


# ----------------------------------------------------------------------------------------- large files

def _mission(points: str, spacing: float = 10.0) -> str:
    return (f"version: 1\nname: big\norigin: {{lat_deg: 47.4, lon_deg: 8.5}}\n"
            f"guide_paths:\n  - name: p\n    points_ne_m: {points}\n    trigger_spacing_m: {spacing}\n"
            f"formations:\n  - name: a\n    guide_path: p\n    vehicles: {{count: 3}}\n"
            f"sim: {{stop_when_finished: false}}\n")


def _zigzag(n: int, step_m: float) -> str:
    return "[" + ", ".join(f"[{k * step_m:g}, {(k % 2) * step_m:g}]" for k in range(n)) + "]"


_LAP = "[0, 0], [100000, 0], [100000, 100000], [0, 100000]"
_1000_KM = f"[{_LAP}, {_LAP}, [0, 0], [100000, 0], [100000, 100000]]"
"""Laps of a 100 km square: 10 legs of 100 km."""
_1100_KM = f"[{_LAP}, {_LAP}, {_LAP}]"
# The reports: each file was accepted by validate, or took minutes and gigabytes to refuse.
LARGE = {
    "1e6-points": (_zigzag(1_000_000, 0.1), 10.0, r"\.yaml: larger than 4194304 bytes; a mission file is at"),
    "300k-vertices": ("[" + ", ".join(f"[{k % 1000}, {k // 1000}]" for k in range(300_000)) + "]", 10.0,
                      r":6: guide_paths\.0\.points_ne_m: a list of more than 10000 items"),
    "3km-at-1mm": ("[[0, 0], [3000, 0]]", 0.001,
                   r":7: guide_paths\.0\.trigger_spacing_m: Input should be greater than or equal to 0\.1 "),
    "3km-at-0.2m": ("[[0, 0], [3000, 0]]", 0.2,
                    r":7: guide_paths\.0\.trigger_spacing_m: 3000 m cut every 0\.2 m gives 15001 trigger "
                    r"points, at most 5000 per path: make trigger_spacing_m >= 0\.601$"),
    "1000km-at-1mm": (_1000_KM, 0.001,
                      r":7: guide_paths\.0\.trigger_spacing_m: Input should be greater than or equal to 0\.1"
                      ),
    "1000km-at-1m": (_1000_KM, 1.0,
                     r":7: guide_paths\.0\.trigger_spacing_m: 1000000 m cut every 1 m gives 1000001 trigger "
                     r"points, at most 5000 per path: make trigger_spacing_m >= 201$"),
    "1100km": (_1100_KM, 1000.0, r":6: guide_paths\.0\.points_ne_m: the path is 1100000 m long; a guide path "
                                 r"is at most 1000000 m$"),
}


def _child_files(paths: list[str]) -> None:
    """validate and fcs-companion on each file, in this (capped) process; their problems and times."""
    resource.setrlimit(resource.RLIMIT_AS, (CAP_BYTES, CAP_BYTES))
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    out: dict[str, Any] = {}
    for path in paths:
        t0 = time.monotonic()
        out[path] = {"problems": check_file(Path(path), busy.getsockname()[1]), "s": time.monotonic() - t0}
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"files": out, "peak_rss_mb": peak_mb}))


@pytest.mark.slow
def test_oversized_missions_are_refused_fast_within_500_mb(tmp_path: Path) -> None:
    files = {}
    for name, (points, spacing, _) in LARGE.items():
        files[name] = tmp_path / f"{name}.yaml"
        files[name].write_text(_mission(points, spacing), encoding="utf-8")
    summary = _run_capped("files", *map(str, files.values()))
    assert summary["peak_rss_mb"] < 500, summary
    for name, (_, _, expected) in LARGE.items():
        res = summary["files"][str(files[name])]
        assert len(res["problems"]) == 1, res
        assert re.search(expected, res["problems"][0]), res["problems"][0]
        assert res["s"] < 30, (name, res)  # the reports: minutes, or never


def largest_mission(paths: int = 1) -> str:
    """A valid mission with ``paths`` guide paths of the most vertices, 4 715 trigger points each."""
    vertices = limits.MAX_PATH_VERTICES
    body = "".join(f"  - name: p{k}\n    points_ne_m: {_zigzag(vertices, 10.0)}\n    trigger_spacing_m: 30\n"
                   for k in range(paths))
    forms = "".join(f"  - name: f{k}\n    guide_path: p{k}\n    vehicles: {{count: 50}}\n"
                    for k in range(paths))
    return (f"version: 1\nname: largest\norigin: {{lat_deg: 47.4, lon_deg: 8.5}}\nguide_paths:\n{body}"
            f"formations:\n{forms}")


@pytest.mark.slow
def test_a_mission_at_the_limits_validates_and_flies_within_500_mb(tmp_path: Path) -> None:
    path = tmp_path / "largest.yaml"
    path.write_text(largest_mission(), encoding="utf-8")
    summary = _run_capped("files", str(path))
    res = summary["files"][str(path)]
    assert res["problems"] == [], res
    assert summary["peak_rss_mb"] < 500, summary


# ----------------------------------------------------------------------------------------- every command

_POINT_1E308 = FULL.replace("[[0, 0], [400, 0], [400, 300]]", "[[0, 0], [1e308, 0], [400, 300]]")


@pytest.mark.parametrize("command", [["fcs-mission", "validate"], ["fcs-mission", "show"],
                                     ["fcs-mission", "plot", "-o", "map.png"], ["fcs-sitl", "batch"],
                                     ["fcs-companion", "--sysid", "1", "--autopilot", "udpin:127.0.0.1:14540",
                                      "--swarm", "udpout:127.0.0.1:9", "--unsigned", "--mission"]],
                         ids=["validate", "show", "plot", "batch", "fcs-companion"])
def test_every_command_refuses_a_point_at_1e308_in_one_line(command: list[str], tmp_path: Path) -> None:
    path = tmp_path / "m.yaml"
    path.write_text(_POINT_1E308, encoding="utf-8")
    exe = Path(sys.executable).parent / command[0]
    proc = subprocess.run([str(exe), *command[1:2], str(path), *command[2:]] if command[0] != "fcs-companion"
                          else [str(exe), *command[1:], str(path)], capture_output=True, text=True,
                          timeout=120, cwd=tmp_path)
    prefix = "fcs-companion: " if command[0] == "fcs-companion" else ""
    line = next(k for k, text in enumerate(_POINT_1E308.splitlines(), start=1) if "1e308" in text)
    assert (proc.returncode, proc.stdout, proc.stderr) == (
        1, "", f"{prefix}{path}:{line}: guide_paths.0.points_ne_m.1.0: Input should be less than or equal to "
               f"100000 (got 1e+308)\n")


if __name__ == "__main__":
    if sys.argv[1] == "absurd":
        _child(int(sys.argv[2]))
    elif sys.argv[1] == "files":
        _child_files(sys.argv[2:])
