"""An experiment's statistics and tables: per-cell summaries over the repetitions, and the
terminal, Markdown and CSV tables made from them.

**Settled** (Experiment 2), defined once here: a metric's curve (1 s means) has
settled at the earliest time ``t*`` from which every rolling
:data:`SETTLE_WINDOW_S` window that fits in the analysed period has a spread
(max - min) of at most :data:`SETTLE_TOLERANCE` of the curve's whole range over
that period. The range, not the mean, is the scale because AVIR and AVCR settle
near zero, where a fraction of the mean would demand an exact constant. A
curve whose last window is still moving has not settled (NaN).
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from sitl_harness.experiments.definition import Cell
from sitl_harness.metrics import GLOSSARY, format_value

__all__ = [
    "SETTLE_TOLERANCE",
    "SETTLE_WINDOW_S",
    "format_csv",
    "format_markdown_table",
    "format_text_table",
    "settling_time_s",
    "summarise_cell",
    "table_rows",
]

SETTLE_WINDOW_S = 10.0
"""Rolling window of the settling criterion [s]."""
SETTLE_TOLERANCE = 0.02
"""Largest spread of a settled window, as a fraction of the curve's range."""

_SETTLE_METRICS = ("settle_AMD_s", "settle_AVCR_s", "settle_AVIR_s", "settle_AWR_s")


def settling_time_s(t_s: Sequence[float], values: Sequence[float], window_s: float = SETTLE_WINDOW_S,
                    tolerance: float = SETTLE_TOLERANCE) -> float:
    """When a curve has settled (see the module docstring); NaN if it has not by the end."""
    t = np.asarray(t_s, dtype=np.float64)
    y = np.asarray(values, dtype=np.float64)
    ok = np.isfinite(y)
    t, y = t[ok], y[ok]
    if len(t) < 2 or t[-1] - t[0] < window_s:
        return math.nan
    limit = tolerance * float(y.max() - y.min())
    ends = np.searchsorted(t, t + window_s + 1e-9, side="right")
    fits = np.flatnonzero(t + window_s <= t[-1] + 1e-9)
    bad = [i for i in fits if float(np.ptp(y[i:ends[i]])) > limit]
    if not bad:
        return float(t[0])
    if bad[-1] == fits[-1]:
        return math.nan
    return float(t[bad[-1] + 1])


def _rep_metrics(rec: dict[str, Any]) -> dict[str, float]:
    """A record's metrics plus those derived from its stored curves and timings."""
    out = {k: float(v) for k, v in rec["metrics"].items()}
    s = rec["series"]
    for key in _SETTLE_METRICS:
        out[key] = settling_time_s(s["t_s"], s[key.removeprefix("settle_").removesuffix("_s")])
    return out


def _stats(values: list[float]) -> dict[str, Any]:
    arr = np.asarray(values, dtype=np.float64)
    finite = np.isfinite(arr)
    return {"mean": float(np.mean(arr[finite])) if finite.any() else math.nan,
            "std": float(np.std(arr[finite])) if finite.any() else math.nan,
            "per_rep": [float(v) for v in arr]}


def summarise_cell(cell: Cell, records: list[dict[str, Any]]) -> dict[str, Any]:
    """A cell's parameters, seeds and per-metric mean, std (over finite values) and per-rep values."""
    per_rep = [_rep_metrics(r) for r in records]
    keys = list(per_rep[0]) if per_rep else []
    return {"id": cell.id, "index": cell.index, "point": cell.point, "params": cell.params,
            "mission": cell.mission.name,
            "n_vehicles": records[0]["n_vehicles"] if records else None,
            "seeds": [r["seed"] for r in records],
            "metrics": {k: _stats([p[k] for p in per_rep]) for k in keys}}


# Table decimals: the metrics' own (sitl_harness.metrics.GLOSSARY), run times and settling times 0.1 s.
_DECIMALS = {d.key: d.decimals for d in GLOSSARY} | {"run_time_s": 1}


def _fmt(key: str, value: float) -> str:
    if not math.isfinite(value):
        return "–"
    if key in _DECIMALS or key.startswith("settle_"):
        return format_value(value, _DECIMALS.get(key, 1))
    return f"{value:.4g}"


def table_rows(summaries: list[dict[str, Any]], metrics: Sequence[str]) -> tuple[list[str], list[list[str]]]:
    """Header and rows of the experiment's table: parameters, then ``mean ± std`` per metric."""
    params = list(summaries[0]["params"]) if summaries else []
    header = [*params, *metrics]
    rows = []
    for s in summaries:
        row = [str(s["params"][p]) for p in params]
        for k in metrics:
            st = s["metrics"][k]
            row.append(f"{_fmt(k, st['mean'])} ± {_fmt(k, st['std'])}")
        rows.append(row)
    return header, rows


def format_text_table(header: list[str], rows: list[list[str]]) -> str:
    """Aligned columns for the terminal."""
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    return "\n".join(lines)


def format_markdown_table(header: list[str], rows: list[list[str]]) -> str:
    """A GitHub Markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def format_csv(summaries: list[dict[str, Any]], metrics: Sequence[str]) -> str:
    """One row per cell: parameters, reps, then ``<metric>_mean`` and ``<metric>_std`` columns."""
    params = list(summaries[0]["params"]) if summaries else []
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["cell", *params, "reps", *(f"{k}_{s}" for k in metrics for s in ("mean", "std"))])
    for s in summaries:
        vals = [s["metrics"][k][stat] for k in metrics for stat in ("mean", "std")]
        w.writerow([s["id"], *(s["params"][p] for p in params), len(s["seeds"]),
                    *("" if not math.isfinite(v) else repr(v) for v in vals)])
    return buf.getvalue()
