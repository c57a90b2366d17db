"""The fault campaign's table and targets (``fcs-sitl campaign``), without flying."""

from __future__ import annotations

from typing import Any

from sitl_harness.cli import build_parser
from sitl_harness.swarm.campaign import (
    KILLED_CLEAR,
    MISSIONS,
    NO_COLLISION,
    NO_GAP,
    NO_VIOLATION,
    SCENARIOS,
    _fault_texts,
    _unknown_kind,
    check_targets,
    exit_status,
    merge_rows,
    row_figures,
)
from sitl_harness.swarm.faults import FAULT_KINDS, parse_fault


def test_every_known_kind_of_the_table_parses_for_both_missions() -> None:
    for case in MISSIONS:
        sysids = list(range(1, 2 * case.count + 1)) if case.name == "exp3" else list(range(1, case.count + 1))
        for sc in SCENARIOS:
            texts = _fault_texts(sc, case, sysids)
            if _unknown_kind(texts) is None:
                for text in texts:
                    assert case.fault_s - 5 <= parse_fault(text).start_s <= case.fault_s + 2 < case.duration_s
    exp3 = next(c for c in MISSIONS if c.name == "exp3")
    (partition,) = [s for s in SCENARIOS if s.name == "partition"]
    assert _fault_texts(partition, exp3, list(range(1, 21))) == ["partition:1-10/11-20@50s+20s"]


def test_a_kind_not_known_is_named_in_the_skip_reason() -> None:
    reason = _unknown_kind(["kill:3@5s", "teleport:3@5s"])
    assert reason is not None and "'teleport'" in reason and all(k in reason for k in FAULT_KINDS)
    assert _unknown_kind(["kill:3@5s"]) is None


def _settings(gaps: dict[str, float], hit_sep: float | None, hover: float | None) -> dict[str, Any]:
    return {"flight": {"flown_s": 10.0, "min_separation_m": 4.0, "max_setpoint_gap_s": gaps,
                       "companion_cpu_s": {"1": 0.5, "2": 1.0},
                       "companion_peak_rss_mb": {"1": 90.0, "2": 95.5}},
            "faults": [{"min_separation_of_hit_after_m": hit_sep, "time_to_hover_s": {"1": hover}}],
            "invariants": {"violations": 0, "by_rule": {"mode": 0}}, "companion_exits": [],
            "missed_setpoints": 0}


def test_figures_split_hit_and_other_vehicles_and_a_vehicle_still_moving_has_no_hover_time() -> None:
    f = row_figures(_settings({"1": 7.0, "2": 0.1}, 2.5, None), 0, [1], hover=True)
    gaps = (f["max_setpoint_gap_hit_s"], f["max_setpoint_gap_others_s"], f["max_setpoint_gap_s"])
    assert gaps == (7.0, 0.1, 7.0)
    assert f["time_to_hover_s"] is None and f["min_separation_of_hit_m"] == 2.5
    assert (f["cpu_s_per_flight_s_mean"], f["cpu_s_per_flight_s_max"], f["peak_rss_mb"]) == (0.075, 0.1, 95.5)
    hovered = row_figures(_settings({"1": 7.0, "2": 0.1}, 2.5, 1.5), 0, [1], hover=True)
    assert hovered["time_to_hover_s"] == 1.5


def test_targets_meet_and_miss_on_the_figures() -> None:
    f = row_figures(_settings({"1": 0.6, "2": 0.1}, 2.5, 1.5), 1, [1], hover=True)
    checks = {c["target"]: c["meets"] for c in check_targets(f, (NO_COLLISION, NO_GAP, KILLED_CLEAR), 3.0)}
    assert checks == {NO_COLLISION: False, NO_GAP: False, KILLED_CLEAR: False, NO_VIOLATION: True}
    f = row_figures(_settings({"1": 0.5, "2": 0.1}, 3.0, 1.5), 0, [1], hover=True)
    assert all(c["meets"] for c in check_targets(f, (NO_COLLISION, NO_GAP, KILLED_CLEAR), 3.0))
    ok = {"status": "ok", "checks": [{"meets": True}]}
    assert exit_status([ok, {"status": "skipped"}]) == 0
    assert exit_status([ok, {"status": "failed"}]) == 1
    assert exit_status([ok, {"status": "ok", "checks": [{"meets": False}]}]) == 1


def test_rows_flown_again_replace_the_same_rows_only() -> None:
    def payload(rows: list[tuple[str, str, str]], seed: int | None = None) -> dict[str, Any]:
        return {"settings": {"quick": False, "seed": seed, "scenarios": [rows[0][2]]},
                "rows": [{"mission": m, "scenario": s, "status": v} for m, s, v in rows]}

    old = payload([("exp1", "kill", "old"), ("exp1", "restart", "old"), ("exp3", "restart", "old")])
    new = payload([("exp1", "restart", "new"), ("exp3", "restart", "new")])
    merged = merge_rows(old, new)
    assert [r["status"] for r in merged["rows"]] == ["old", "new", "new"]
    assert merged["settings"]["reflown"] == [new["settings"]] and merged["settings"]["scenarios"] == ["new"]
    assert merge_rows(old, payload([("exp1", "kill", "new")], seed=5))["rows"] == [
        {"mission": "exp1", "scenario": "kill", "status": "new"}]  # another seed: not merged


def test_the_command_is_registered() -> None:
    args = build_parser().parse_args(["campaign", "--quick", "--only", "kill,baseline"])
    assert args.quick and args.only == "kill,baseline"
