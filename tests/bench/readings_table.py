"""Print two runs of one experiment side by side, cell by cell (docs/experiments.md).

The two readings of the escape system compared there are the default horizon
and the paper's one tick (the second made with
``--set fcs.escape_horizon_s=0.1 --set fcs.escape_right_preference=0``).
Cells are matched by id, and every (cell, repetition) has the same seed in
both runs, so the comparison is paired; the ratio is the first run's mean over
the second's.

Usage:

    python tests/bench/readings_table.py HORIZON/results.json ONE_TICK/results.json AMD collisions
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path


def _fmt(value: float | None) -> str:
    if value is None or not math.isfinite(value):
        return "—"
    return f"{value:.3g}" if abs(value) < 10 else f"{value:.1f}"


def table(first: Path, second: Path, metrics: list[str]) -> str:
    """The markdown table: per cell and metric, both means, and their ratio."""
    a = {c["id"]: c for c in json.loads(first.read_text())["cells"]}
    b = {c["id"]: c for c in json.loads(second.read_text())["cells"]}
    reps = {len(next(iter(a.values()))["seeds"]), len(next(iter(b.values()))["seeds"])}
    head = ["cell"] + [f"{m} ({r})" for m in metrics for r in ("horizon", "one tick", "ratio")]
    lines = [f"Repetitions per cell: {' / '.join(str(r) for r in sorted(reps))}.", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for cell_id, cell in a.items():
        if cell_id not in b:
            continue
        row = [cell_id]
        for m in metrics:
            x, y = cell["metrics"][m]["mean"], b[cell_id]["metrics"][m]["mean"]
            ratio = x / y if x is not None and y not in (None, 0) else None
            row += [_fmt(x), _fmt(y), f"{ratio:.3f}" if ratio is not None else "—"]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(table(Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3:]))
