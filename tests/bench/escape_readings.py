"""Print the table of docs/experiments.md that sets the escape system's two readings side by side,
one row per experiment, from the committed results files.

    python tests/bench/escape_readings.py [RESULTS_DIR]

RESULTS_DIR (default: the repository's docs/results) holds ``<experiment>/results.json`` made with
the default horizon and ``one-tick/<experiment>/results.json`` made with
``--set fcs.escape_horizon_s=0.1 --set fcs.escape_right_preference=0``. Both use the same seeds,
so the first repetitions of a cell are paired runs; the differences are over those.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

EXPERIMENTS = ("exp1", "exp2", "exp3", "exp4", "exp5", "ablation")
HEADER = ("| experiment | cells | repetitions per cell, horizon / one tick | paired repetitions "
          "| AMD, largest difference | ART, largest difference | collision events / runs, horizon "
          "| one tick | lowest cell AESR, horizon | one tick |")


def _mean(cell: dict[str, Any], key: str, reps: int) -> float:
    values = [v for v in cell["metrics"][key]["per_rep"][:reps] if v is not None]  # null = NaN
    return sum(values) / len(values) if values else math.nan


def _largest_difference(horizon: list[dict[str, Any]], one_tick: list[dict[str, Any]], key: str,
                        reps: int) -> str:
    diffs = [abs(_mean(h, key, reps) / _mean(o, key, reps) - 1.0) * 100.0
             for h, o in zip(horizon, one_tick, strict=True)]
    diffs = [d for d in diffs if math.isfinite(d)]
    return f"{max(diffs):.1f} %" if diffs else "—"


def _collisions(cells: list[dict[str, Any]], reps: int) -> str:
    events = sum(v or 0 for c in cells for v in c["metrics"]["collisions"]["per_rep"][:reps])
    return f"{events:.0f} / {len(cells) * reps}"


def row(name: str, horizon: dict[str, Any], one_tick: dict[str, Any]) -> str:
    """One experiment's row: paired cells by id, every figure over the paired repetitions."""
    one = {c["id"]: c for c in one_tick["cells"]}
    h_cells = [c for c in horizon["cells"] if c["id"] in one]
    o_cells = [one[c["id"]] for c in h_cells]
    rh, ro = horizon["settings"]["reps"], one_tick["settings"]["reps"]
    paired = min(rh, ro)
    aesr = [min(_mean(c, "AESR", reps) for c in cells) for cells, reps in ((h_cells, rh), (o_cells, ro))]
    return (f"| {name} | {len(h_cells)} | {rh} / {ro} | {paired} "
            f"| {_largest_difference(h_cells, o_cells, 'AMD', paired)} "
            f"| {_largest_difference(h_cells, o_cells, 'ART_s_per_km', paired)} "
            f"| {_collisions(h_cells, rh)} | {_collisions(o_cells, ro)} | {aesr[0]:.2f} | {aesr[1]:.2f} |")


def main(argv: list[str]) -> int:
    root = Path(argv[0]) if argv else Path(__file__).resolve().parents[2] / "docs" / "results"
    print(HEADER)
    print("|" + "---|" * (HEADER.count("|") - 1))
    for name in EXPERIMENTS:
        horizon = json.loads((root / name / "results.json").read_text(encoding="utf-8"))
        one_tick = json.loads((root / "one-tick" / name / "results.json").read_text(encoding="utf-8"))
        print(row(name, horizon, one_tick))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
