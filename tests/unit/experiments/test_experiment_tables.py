"""An experiment's statistics and tables: settling times, summaries over repetitions, table formats."""

from __future__ import annotations

import csv
import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from fcs_companion.mission import load_mission
from sitl_harness.experiments import tables as ex
from sitl_harness.experiments.definition import Cell

MISSIONS = Path(__file__).resolve().parents[3] / "mission_files"


def test_settling_time() -> None:
    t = np.arange(1.0, 201.0)
    y = 10.0 - 8.0 * np.exp(-t / 20.0)  # range ~7.6 m, 2 % ~ 0.15 m
    ts = ex.settling_time_s(t, y)
    # the first 10 s window starting at ts spreads <= 2 % of the range, the one before does not
    limit = 0.02 * (y.max() - y.min())
    k = int(ts) - 1
    assert np.ptp(y[k:k + 11]) <= limit < np.ptp(y[k - 1:k + 10])
    assert ex.settling_time_s(t, np.ones_like(t)) == 1.0
    moving = y.copy()
    moving[-3:] += 5.0  # still moving at the end
    assert math.isnan(ex.settling_time_s(t, moving))
    assert math.isnan(ex.settling_time_s(t[:5], y[:5]))  # shorter than one window
    with_nan = y.copy()
    with_nan[:5] = np.nan
    assert ex.settling_time_s(t, with_nan) == ex.settling_time_s(t[5:], y[5:])  # NaN ticks left out


# -- summaries and tables ---------------------------------------------------------------------------

def _record(seed: int, amd: float, collisions: float) -> dict[str, Any]:
    t = [float(k) for k in range(30)]
    flat = [1.0] * len(t)
    return {"seed": seed, "n_vehicles": 3, "metrics": {"AMD": amd, "collisions": collisions},
            "series": {"t_s": t, "AMD": flat, "AVCR": flat, "AVIR": flat, "AWR": flat}}


def test_a_cell_summary_takes_mean_and_std_over_the_finite_repetitions() -> None:
    mission = load_mission(MISSIONS / "exp1_straight.yaml")
    cell = Cell(0, 0, "exp1_straight_n003", {"mission": "exp1_straight", "n": 3}, mission)
    s = ex.summarise_cell(cell, [_record(11, 2.0, 0.0), _record(12, 4.0, math.nan)])
    assert (s["id"], s["seeds"], s["n_vehicles"]) == ("exp1_straight_n003", [11, 12], 3)
    assert s["metrics"]["AMD"] == {"mean": 3.0, "std": 1.0, "per_rep": [2.0, 4.0]}
    collisions = s["metrics"]["collisions"]
    assert collisions["mean"] == 0.0 and collisions["std"] == 0.0 and math.isnan(collisions["per_rep"][1])
    assert s["metrics"]["settle_AMD_s"]["per_rep"] == [0.0, 0.0]  # flat curves settle at once

    header, rows = ex.table_rows([s], ["AMD", "collisions", "settle_AMD_s"])
    assert header == ["mission", "n", "AMD", "collisions", "settle_AMD_s"]
    assert rows == [["exp1_straight", "3", "3.00 ± 1.00", "0.0 ± 0.0", "0.0 ± 0.0"]]
    top, rule, row = ex.format_text_table(header, rows).splitlines()
    starts = [m.start() for m in re.finditer(r"-+", rule)]
    assert [top[k:].split("  ")[0] for k in starts] == header  # every column starts at its rule
    assert [row[k:].split("  ")[0] for k in starts] == rows[0]
    assert ex.format_markdown_table(header, rows).splitlines()[2] == \
        "| exp1_straight | 3 | 3.00 ± 1.00 | 0.0 ± 0.0 | 0.0 ± 0.0 |"
    csv_rows = list(csv.reader(ex.format_csv([s], ["AMD"]).splitlines()))
    assert csv_rows == [["cell", "mission", "n", "reps", "AMD_mean", "AMD_std"],
                        ["exp1_straight_n003", "exp1_straight", "3", "2", "3.0", "1.0"]]


def test_a_metric_with_no_finite_repetition_shows_as_a_dash_and_an_empty_csv_field() -> None:
    mission = load_mission(MISSIONS / "exp1_straight.yaml")
    cell = Cell(0, 0, "c", {"mission": "m"}, mission)
    s = ex.summarise_cell(cell, [_record(1, math.nan, 0.0)])
    _, rows = ex.table_rows([s], ["AMD"])
    assert rows == [["m", "– ± –"]]
    assert ex.format_csv([s], ["AMD"]).splitlines()[1] == "c,m,1,,"
