"""Malformed mission files: ``fcs-mission validate`` exits 1 with one clear line per problem.

Every case edits a known-good mission (:data:`BASE`) in one place and checks
that the printed line names the file, the line of the offending YAML node, the
field path and what is allowed -- and that nothing else (no traceback) is printed.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from fcs_companion.mission import cli

BASE = """\
version: 1
name: t
origin: {lat_deg: 47.4, lon_deg: 8.5, alt_m: 488}
rate_hz: 10
guide_paths:
  - name: p1
    points_ne_m: [[0, 0], [500, 0]]
  - name: p2
    points_ne_m: [[0, 100], [500, 100]]
formations:
  - name: a
    guide_path: p1
    end_action: hold
    vehicles:
      sysids: [1, 2, 3]
  - name: b
    guide_path: p2
    vehicles:
      count: 4
      vmax_mps: [7, 10]
events:
  - at_s: 30
    select: {formation: a}
    set: {formation: b}
  - when: {guide_path: p1, trigger_index: 10}
    select: {sysids: [1]}
    set: {guide_path: p2}
"""

LINE = re.compile(r"^(?P<file>.+?):(?P<line>\d+|\?): (?P<path>\(top level\)|\S+): (?P<msg>.+)$")


@dataclass
class Case:
    id: str
    edits: list[tuple[str, str]] = field(default_factory=list)
    """(old, new) replacements applied to BASE (every old must occur)."""
    path: str = ""
    """Expected field path."""
    marker: str = ""
    """Expected line: the line of BASE-after-edits containing this text ..."""
    nth: int = 1
    """... at its nth occurrence."""
    allowed: str = ""
    """Text of the message saying what is allowed."""
    text: str | bytes | None = None
    """Whole file content instead of edits."""
    line: int | None = None
    """Expected line when there is no marker."""

    def content(self) -> str | bytes:
        if self.text is not None:
            return self.text
        out = BASE
        for old, new in self.edits:
            assert old in out, f"{self.id}: {old!r} not in the mission"
            out = out.replace(old, new)
        return out

    def expected_line(self) -> int:
        if self.line is not None:
            return self.line
        content = self.content()
        assert isinstance(content, str)
        hits = [k + 1 for k, text in enumerate(content.splitlines()) if self.marker in text]
        return hits[self.nth - 1]


def _bomb() -> str:
    lines = ["a0: &a0 [x, x, x, x, x, x, x, x, x, x]"]
    for k in range(1, 7):
        lines.append(f"a{k}: &a{k} [{', '.join([f'*a{k - 1}'] * 10)}]")
    return "\n".join(lines) + "\n"


CASES = [
    # wrong types
    Case("type-rate", [("rate_hz: 10", "rate_hz: fast")], "rate_hz", "rate_hz", allowed="valid number"),
    Case(
        "type-count",
        [("count: 4", "count: four")],
        "formations.1.vehicles.count",
        "count:",
        allowed="valid integer",
    ),
    Case(
        "type-limit",
        [("vmax_mps: [7, 10]", "vmax_mps: quick")],
        "formations.1.vehicles.vmax_mps",
        "vmax_mps",
        allowed="a number > 0 or a [low, high] pair",
    ),
    Case(
        "type-points",
        [("[[0, 0], [500, 0]]", "nowhere")],
        "guide_paths.0.points_ne_m",
        "nowhere",
        allowed="valid list",
    ),
    Case(
        "type-bool",
        [("rate_hz: 10", "rate_hz: 10\nclosed_swarm: maybe")],
        "closed_swarm",
        "closed_swarm",
        allowed="valid boolean",
    ),
    Case(
        "short-point",
        [("[[0, 0], [500, 0]]", "[[0, 0], [500]]")],
        "guide_paths.0.points_ne_m.1.1",
        "[500]",
        allowed="expected a pair",
    ),
    Case(
        "end-action",
        [("end_action: hold", "end_action: crash")],
        "formations.0.end_action",
        "crash",
        allowed="'hold', 'land', 'rtl' or 'mission'",
    ),
    Case("name-pattern", [("name: t", "name: 'bad name'")], "name", "bad name", allowed="letters, digits"),
    Case("missing-name", [("name: t\n", "")], "name", line=1, allowed="required field is missing"),
    # unknown keys
    Case(
        "unknown-top",
        [("rate_hz: 10", "rate_hz: 10\ncolour: red")],
        "colour",
        "colour",
        allowed="allowed here: version, name",
    ),
    Case(
        "unknown-nested",
        [("count: 4", "count: 4\n      speed: 3")],
        "formations.1.vehicles.speed",
        "speed: 3",
        allowed="allowed here: count, sysids",
    ),
    Case(
        "unknown-origin",
        [("alt_m: 488", "alt_m: 488, height: 3")],
        "origin.height",
        "height",
        allowed="allowed here: lat_deg, lon_deg, alt_m",
    ),
    Case(
        "unknown-event",
        [("set: {formation: b}", "set: {formation: b, colour: 1}")],
        "events.0.set.colour",
        "colour",
        allowed="allowed here: formation, guide_path",
    ),
    # numbers out of range
    Case(
        "negative-radius",
        [("count: 4", "count: 4\n      radius_m: -1")],
        "formations.1.vehicles.radius_m",
        "radius_m: -1",
        allowed="greater than 0",
    ),
    Case(
        "negative-spawn",
        [("    end_action: hold", "    end_action: hold\n    spawn: {radius_m: -5}")],
        "formations.0.spawn.radius_m",
        "spawn:",
        allowed="greater than or equal to 0",
    ),
    Case(
        "zero-rate",
        [("rate_hz: 10", "rate_hz: 0")],
        "rate_hz",
        "rate_hz",
        allowed="greater than or equal to 2",
    ),
    Case("version-2", [("version: 1", "version: 2")], "version", "version", allowed="reads version 1"),
    Case(
        "lat-91",
        [("lat_deg: 47.4", "lat_deg: 91")],
        "origin.lat_deg",
        "lat_deg",
        allowed="less than or equal to 90",
    ),
    Case(
        "lon-181",
        [("lon_deg: 8.5", "lon_deg: 181")],
        "origin.lon_deg",
        "lon_deg",
        allowed="less than or equal to 180",
    ),
    Case(
        "path-lat-91",
        [("points_ne_m: [[0, 0], [500, 0]]", "points_latlon_deg: [[47.4, 8.5], [91, 8.5]]")],
        "guide_paths.0.points_latlon_deg.1.0",
        "91",
        allowed="less than or equal to 90",
    ),
    Case(
        "probability",
        [("select: {formation: a}", "select: {formation: a, probability: 1.5}")],
        "events.0.select.probability",
        "probability",
        allowed="less than or equal to 1",
    ),
    Case("nan", [("alt_m: 488", "alt_m: .nan")], "origin.alt_m", ".nan", allowed="NaN and infinity are not"),
    Case("inf", [("rate_hz: 10", "rate_hz: .inf")], "rate_hz", ".inf", allowed="finite"),
    Case(
        "minus-inf-limit",
        [("vmax_mps: [7, 10]", "vmax_mps: [7, .inf]")],
        "formations.1.vehicles.vmax_mps",
        ".inf",
        allowed="a number > 0 or a [low, high] pair",
    ),
    Case(
        "negative-count",
        [("count: 4", "count: -1")],
        "formations.1.vehicles.count",
        "count:",
        allowed="greater than or equal to 0",
    ),
    Case(
        "no-vehicles",
        [("sysids: [1, 2, 3]", "count: 0"), ("count: 4", "count: 0"),
         ("select: {sysids: [1]}", "select: {}")],
        "formations",
        "- name: a",  # the list's first item: where the formations begin
        allowed="the mission has no vehicles",
    ),
    Case(
        "huge-int",
        [("count: 4", "count: 1" + "0" * 30)],
        "formations.1.vehicles.count",
        "count:",
        allowed="less than or equal to 10000",
    ),
    Case(
        "huge-float", [("alt_m: 488", "alt_m: 1" + "0" * 400)], "origin.alt_m", "alt_m", allowed="too large"
    ),
    Case("huge-exponent", [("alt_m: 488", "alt_m: 1.0e+999")], "origin.alt_m", "alt_m", allowed="finite"),
    Case(
        "range-low-high",
        [("vmax_mps: [7, 10]", "vmax_mps: [10, 7]")],
        "formations.1.vehicles.vmax_mps",
        "vmax_mps",
        allowed="low <= high",
    ),
    Case(
        "speed-range",
        [("    end_action: hold", "    end_action: hold\n    spawn: {speed_mps: [3, 1]}")],
        "formations.0.spawn.speed_mps",
        "spawn:",
        allowed="low <= high",
    ),
    Case(
        "event-range",
        [("set: {formation: b}", "set: {amax_mps2: [9, 8]}")],
        "events.0.set.amax_mps2",
        "amax_mps2",
        allowed="low <= high",
    ),
    Case(
        "ra-below-rs",
        [("rate_hz: 10", "rate_hz: 10\nfcs: {alignment_radius_m: 40}")],
        "fcs.alignment_radius_m",
        "alignment_radius_m",
        allowed=">= separation_radius_m",
    ),
    Case(
        "zero-weights",
        [
            (
                "rate_hz: 10",
                "rate_hz: 10\nfcs: {w_separation: 0, w_guidance: 0, w_alignment: 0, w_cohesion: 0}",
            )
        ],
        "fcs.w_guidance",
        "fcs:",
        allowed="sum is > 0",
    ),
    # guide path shape
    Case(
        "no-paths",
        [
            (
                "guide_paths:\n  - name: p1\n    points_ne_m: [[0, 0], [500, 0]]\n"
                "  - name: p2\n    points_ne_m: [[0, 100], [500, 100]]\n",
                "guide_paths: []\n",
            )
        ],
        "guide_paths",
        "guide_paths",
        allowed="at least 1 item",
    ),
    Case(
        "one-point",
        [("[[0, 0], [500, 0]]", "[[0, 0]]")],
        "guide_paths.0.points_ne_m",
        "[[0, 0]]",
        allowed="at least 2 points",
    ),
    Case(
        "empty-points",
        [("[[0, 0], [500, 0]]", "[]")],
        "guide_paths.0.points_ne_m",
        "[]",
        allowed="at least 2 points",
    ),
    Case(
        "zero-length",
        [("[[0, 0], [500, 0]]", "[[5, 5], [5, 5]]")],
        "guide_paths.0.points_ne_m",
        "[[5, 5]",
        allowed="at least 2 distinct points",
    ),
    Case(
        "both-points",
        [
            (
                "    points_ne_m: [[0, 0], [500, 0]]",
                "    points_ne_m: [[0, 0], [500, 0]]\n    points_latlon_deg: [[47.4, 8.5], [47.5, 8.5]]",
            )
        ],
        "guide_paths.0",
        "name: p1",
        allowed="exactly one of points_ne_m or points_latlon_deg (got both)",
    ),
    Case(
        "neither-points",
        [("    points_ne_m: [[0, 0], [500, 0]]\n", "    trigger_spacing_m: 5\n")],
        "guide_paths.0",
        "name: p1",
        allowed="exactly one of points_ne_m or points_latlon_deg (got neither)",
    ),
    Case(
        "zero-spacing",
        [("[[0, 0], [500, 0]]", "[[0, 0], [500, 0]]\n    trigger_spacing_m: 0")],
        "guide_paths.0.trigger_spacing_m",
        "trigger_spacing_m",
        allowed="greater than or equal to 0.1",
    ),
    # sysids and names
    Case(
        "dup-sysid-within",
        [("sysids: [1, 2, 3]", "sysids: [1, 2, 2]")],
        "formations.0.vehicles.sysids",
        "sysids: [1, 2, 2]",
        allowed="each sysid once per formation",
    ),
    Case(
        "dup-sysid-across",
        [("count: 4", "sysids: [3, 4]")],
        "formations.1.vehicles.sysids.0",
        "sysids: [3, 4]",
        allowed="a sysid belongs to one formation only",
    ),
    Case(
        "sysid-0",
        [("sysids: [1, 2, 3]", "sysids: [0, 2, 3]")],
        "formations.0.vehicles.sysids.0",
        "sysids:",
        allowed="greater than or equal to 1",
    ),
    Case(
        "sysid-251",
        [("sysids: [1, 2, 3]", "sysids: [1, 2, 251]")],
        "formations.0.vehicles.sysids.2",
        "sysids:",
        allowed="less than or equal to 250",
    ),
    Case(
        "count-and-sysids",
        [("count: 4", "count: 4\n      sysids: [7]")],
        "formations.1.vehicles",
        "count: 4",
        allowed="exactly one of count or sysids (got both)",
    ),
    Case(
        "override-unknown",
        [("sysids: [1, 2, 3]", "sysids: [1, 2, 3]\n      overrides: [{sysid: 9, vmax_mps: 5}]")],
        "formations.0.vehicles.overrides.0.sysid",
        "overrides",
        allowed="its sysids: 1-3",
    ),
    Case(
        "dup-formation",
        [("  - name: b", "  - name: a"), ("set: {formation: b}", "set: {formation: a}")],
        "formations.1.name",
        "name: a",
        nth=2,
        allowed="names must be unique",
    ),
    Case(
        "dup-path",
        [("  - name: p2", "  - name: p1"), ("guide_path: p2", "guide_path: p1")],
        "guide_paths.1.name",
        "name: p1",
        nth=2,
        allowed="names must be unique",
    ),
    Case(
        "formation-missing-path",
        [("guide_path: p1\n    end_action", "guide_path: p9\n    end_action")],
        "formations.0.guide_path",
        "p9",
        allowed="known: p1, p2",
    ),
    # events
    Case(
        "event-missing-formation",
        [("select: {formation: a}", "select: {formation: zz}")],
        "events.0.select.formation",
        "zz",
        allowed="known: a, b",
    ),
    Case(
        "event-missing-set-formation",
        [("set: {formation: b}", "set: {formation: zz}")],
        "events.0.set.formation",
        "zz",
        allowed="known: a, b",
    ),
    Case(
        "event-missing-path",
        [("when: {guide_path: p1,", "when: {guide_path: p7,")],
        "events.1.when.guide_path",
        "p7",
        allowed="known: p1, p2",
    ),
    Case(
        "event-missing-set-path",
        [("set: {guide_path: p2}", "set: {guide_path: p8}")],
        "events.1.set.guide_path",
        "p8",
        allowed="known: p1, p2",
    ),
    Case(
        "event-missing-sysid",
        [("select: {sysids: [1]}", "select: {sysids: [99]}")],
        "events.1.select.sysids.0",
        "[99]",
        allowed="in no formation (mission sysids: 1-7)",
    ),
    Case(
        "event-both",
        [("  - when:", "  - at_s: 5\n    when:")],
        "events.1",
        "at_s: 5",
        allowed="exactly one of at_s or when (got both)",
    ),
    Case(
        "event-neither",
        [("  - at_s: 30\n    select: {formation: a}", "  - select: {formation: a}")],
        "events.0",
        "select: {formation: a}",
        allowed="exactly one of at_s or when (got neither)",
    ),
    Case(
        "event-empty-set",
        [("set: {formation: b}", "set: {}")],
        "events.0.set",
        "set: {}",
        allowed="must set at least one of formation, guide_path",
    ),
    Case(
        "event-negative-time",
        [("at_s: 30", "at_s: -1")],
        "events.0.at_s",
        "at_s",
        allowed="greater than or equal to 0",
    ),
    Case(
        "event-trigger-past-end",
        [("trigger_index: 10", "trigger_index: 60")],
        "events.1.when.trigger_index",
        "trigger_index",
        allowed="allowed: 0..50",
    ),
    # YAML level
    Case("yaml-syntax", [("name: t", "name: t: u")], "(top level)", "name: t: u", allowed="not valid YAML"),
    Case(
        "yaml-unclosed",
        [("rate_hz: 10", "rate_hz: [10")],
        "(top level)",
        "guide_paths:",
        allowed="not valid YAML",
    ),
    Case(
        "yaml-tab",
        [("rate_hz: 10", "rate_hz: 10\n\tname: x")],
        "(top level)",
        "name: x",
        allowed="not valid YAML",
    ),
    Case(
        "dup-key-top",
        [("rate_hz: 10", "rate_hz: 10\nrate_hz: 20")],
        "rate_hz",
        "rate_hz: 20",
        allowed="give each key once",
    ),
    Case(
        "dup-key-nested",
        [("count: 4", "count: 4\n      count: 5")],
        "formations.1.vehicles.count",
        "count: 5",
        allowed="first given at line 19",
    ),
    Case(
        "dup-key-flow",
        [("alt_m: 488", "alt_m: 488, lat_deg: 1")],
        "origin.lat_deg",
        "origin",
        allowed="give each key once",
    ),
    Case(
        "python-tag",
        [("name: t", "name: !!python/object:os.system t")],
        "(top level)",
        "python/object",
        allowed="could not determine a constructor",
    ),
    Case(
        "two-documents",
        [("rate_hz: 10", "rate_hz: 10\n---\nname: u")],
        "(top level)",
        "---",
        allowed="expected a single document",
    ),
    Case(
        "non-string-key", [("rate_hz: 10", "rate_hz: 10\n1: x")], "1", "1: x", allowed="keys must be strings"
    ),
    Case("alias-bomb", text=_bomb(), path="(top level)", line=1, allowed="through aliases"),
    Case(
        "deep-nesting", text="[" * 3000 + "]" * 3000, path="(top level)", line=1, allowed="nested too deeply"
    ),
    # types as the JSON Schema says: no strings for numbers, no booleans as numbers
    Case("rate-string", [("rate_hz: 10", "rate_hz: '10'")], "rate_hz", "rate_hz",
         allowed="valid number (got '10')"),
    Case("rate-true", [("rate_hz: 10", "rate_hz: true")], "rate_hz", "rate_hz",
         allowed="valid number (got True)"),
    Case("count-true", [("count: 4", "count: true")], "formations.1.vehicles.count", "count:",
         allowed="valid integer (got True)"),
    Case("count-fraction", [("count: 4", "count: 4.5")], "formations.1.vehicles.count", "count:",
         allowed="valid integer (got 4.5)"),
    Case("version-true", [("version: 1", "version: true")], "version", "version", allowed="reads version 1"),
    Case("exponent-is-a-number", [("[[0, 0], [500, 0]]", "[[0, 0], [500, 0]]\n    trigger_spacing_m: 1e-3")],
         "guide_paths.0.trigger_spacing_m", "trigger_spacing_m",
         allowed="greater than or equal to 0.1 (got 0.001)"),
    # sysids each once
    Case("dup-sysid-event", [("select: {sysids: [1]}", "select: {sysids: [1, 1]}")], "events.1.select.sysids",
         "[1, 1]", allowed="each sysid once per event"),
    Case("dup-override", [("sysids: [1, 2, 3]", "sysids: [1, 2, 3]\n      overrides: "
                                                 "[{sysid: 2, vmax_mps: 5}, {sysid: 2, vmax_mps: 6}]")],
         "formations.0.vehicles.overrides", "overrides", allowed="sysid(s) 2 overridden more than once"),
    Case("too-many-sysids", [("sysids: [1, 2, 3]", f"sysids: {list(range(1, 252))}")],
         "formations.0.vehicles.sysids", "sysids", allowed="at most 250 items"),
    # sizes: every one bounded, the field and the limit named
    Case("tiny-spacing", [("[[0, 0], [500, 0]]", "[[0, 0], [500, 0]]\n    trigger_spacing_m: 1.0e-308")],
         "guide_paths.0.trigger_spacing_m", "trigger_spacing_m", allowed="greater than or equal to 0.1"),
    Case("huge-point", [("[[0, 0], [500, 0]]", "[[0, 0], [1e308, 0]]")], "guide_paths.0.points_ne_m.1.0",
         "1e308", allowed="less than or equal to 100000 (got 1e+308)"),
    Case("huge-latlon",
         [("points_ne_m: [[0, 0], [500, 0]]", "points_latlon_deg: [[47.4, 8.5], [48.5, 8.5]]")],
         "guide_paths.0.points_latlon_deg", "points_latlon_deg",
         allowed="vertex 1 lies 122 km north or east of the origin; every vertex lies within 100 km of it"),
    Case("huge-spawn", [("    end_action: hold", "    end_action: hold\n    spawn: {radius_m: 1e308}")],
         "formations.0.spawn.radius_m", "spawn:", allowed="less than or equal to 10000"),
    Case("huge-duration",
         [("rate_hz: 10", "rate_hz: 10\nsim: {duration_s: 1e300, stop_when_finished: false}")],
         "sim.duration_s", "sim:", allowed="less than or equal to 86400"),
    Case("huge-speed", [("vmax_mps: [7, 10]", "vmax_mps: [7, 1000]")], "formations.1.vehicles.vmax_mps",
         "vmax_mps", allowed="each at most 100"),
    Case("huge-seed", [("rate_hz: 10", "rate_hz: 10\nsim: {seed: 10000000000000}")], "sim.seed", "sim:",
         allowed="less than or equal to 4294967295"),
    Case("huge-radius", [("rate_hz: 10", "rate_hz: 10\nfcs: {cohesion_radius_m: 1e6}")],
         "fcs.cohesion_radius_m", "fcs:", allowed="less than or equal to 10000"),
    Case("huge-trigger-index", [("trigger_index: 10", "trigger_index: 1000000000")],
         "events.1.when.trigger_index", "trigger_index", allowed="less than or equal to 4999"),
    Case("too-many-trigger-points",
         [("[[0, 0], [500, 0]]", "[[0, 0], [2000, 0]]\n    trigger_spacing_m: 0.15")],
         "guide_paths.0.trigger_spacing_m", "trigger_spacing_m",
         allowed="2000 m cut every 0.15 m gives 13335 trigger points, at most 5000 per path: make "
                 "trigger_spacing_m >= 0.401"),
    Case("too-many-vehicles", [("count: 4", "count: 9999")], "formations", "- name: a",
         allowed="the formations hold 10002 vehicles; a mission holds at most 10000"),
    Case("too-many-events", [("events:\n", "events:\n" + "  - {at_s: 1, set: {formation: b}}\n" * 1001)],
         "events", "- {at_s: 1", allowed="at most 1000 items"),
    Case("long-list", [("[[0, 0], [500, 0]]", "[" + ", ".join(["[0, 0]"] * 10001) + "]")],
         "guide_paths.0.points_ne_m", "points_ne_m", allowed="a list of more than 10000 items"),
    Case("too-many-nodes", [("rate_hz: 10", "rate_hz: 10\ndescription: [" + ", ".join(["[1, 2]"] * 9000)
                             + "]\ncolour: [" + ", ".join(["[1, 2, 3, 4, 5, 6, 7, 8, 9, 10]"] * 9000) + "]")],
         "(top level)", "colour", allowed="more than 100000 YAML nodes"),
    # whole-file problems
    Case("empty-file", text="", path="(top level)", line=1, allowed="the file is empty"),
    Case("comment-only", text="# nothing here\n\n", path="(top level)", line=1, allowed="the file is empty"),
    Case("top-list", text="- a\n- b\n", path="(top level)", line=1, allowed="must be a YAML mapping"),
    Case("top-scalar", text="hello\n", path="(top level)", line=1, allowed="must be a YAML mapping"),
    Case("top-number", text="42\n", path="(top level)", line=1, allowed="got a single number"),
    Case(
        "non-utf8",
        text=BASE.replace("name: t", "name: t\xe9").encode("latin-1"),
        path="(top level)",
        line=2,
        allowed="save the file as UTF-8",
    ),
    Case(
        "binary-nul",
        text=b"version: 1\n\x00\x01\x02\x03garbage",
        path="(top level)",
        line=2,
        allowed="not a text file",
    ),
]


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_malformed_mission_gets_one_clear_line(
    case: Case, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "m.yaml"
    content = case.content()
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content, encoding="utf-8")

    rc = cli.main(["validate", str(path)])

    out, err = capsys.readouterr()
    assert rc == 1
    assert out == ""
    lines = err.splitlines()
    assert len(lines) == 1, err
    m = LINE.match(lines[0])
    assert m is not None, lines[0]
    assert m["file"] == str(path)
    assert (m["path"], m["line"]) == (case.path, str(case.expected_line())), lines[0]
    assert case.allowed in m["msg"], lines[0]
    assert "Traceback" not in err


def test_base_mission_is_valid(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "m.yaml"
    path.write_text(BASE, encoding="utf-8")
    assert cli.main(["validate", str(path)]) == 0
    assert capsys.readouterr().out == f"{path}: ok (2 formations, 7 vehicles)\n"


def test_several_problems_give_one_line_each(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "m.yaml"
    path.write_text(
        BASE.replace("rate_hz: 10", "rate_hz: 0")
        .replace("lat_deg: 47.4", "lat_deg: 99")
        .replace("count: 4", "count: 4\n      colour: red"),
        encoding="utf-8",
    )
    assert cli.main(["validate", str(path)]) == 1
    lines = capsys.readouterr().err.splitlines()
    assert [LINE.match(x)["path"] for x in lines if LINE.match(x)] == [  # type: ignore[index]
        "origin.lat_deg",
        "rate_hz",
        "formations.1.vehicles.colour",
    ]
    assert len(lines) == 3


def test_missing_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "nope.yaml"
    assert cli.main(["validate", str(path)]) == 1
    assert capsys.readouterr().err == f"{path}: cannot read: No such file or directory\n"


def test_directory(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["validate", str(tmp_path)]) == 1
    assert capsys.readouterr().err == f"{tmp_path}: cannot read: is a directory; give a mission file\n"


def test_good_and_bad_files_together(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    good, bad = tmp_path / "good.yaml", tmp_path / "bad.yaml"
    good.write_text(BASE, encoding="utf-8")
    bad.write_text(BASE.replace("version: 1", "version: 2"), encoding="utf-8")
    assert cli.main(["validate", str(good), str(bad)]) == 1
    out, err = capsys.readouterr()
    assert out == f"{good}: ok (2 formations, 7 vehicles)\n"
    assert err.startswith(f"{bad}:1: version: ")
