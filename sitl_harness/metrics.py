"""Flight metrics of Table 2 of the paper (docs/algorithm.md), computed tick by tick.

The batch engine flies up to 10,000 vehicles for thousands of ticks, so nothing
here keeps a whole trajectory: :class:`MetricsAccumulator` takes one tick at a
time and keeps running sums (plus, optionally, one mean per tick for the curves
of Experiments 2 and 3). :func:`compute_metrics` feeds a stored trajectory
through the same accumulator, so a short trajectory and a long run are scored by
the same code.

Per tick ``t`` and vehicle ``i`` (docs/algorithm.md, "Table 2"):

- ``MD_i(t) = min_j d_ij(t)`` over every other *active* vehicle, whatever its
  formation (the paper counts the whole scenario as one formation for metrics).
- ``VCR_i(t) = |V_i(t) - V_i(t-1)| / (Amax_i * dt)``.
- ``VIR_i(t) = 1 - |V_i(t)| / Vmax_i`` (**Decision**: the printed formula lost
  the ``1 -``; the paper's text and run times only fit this form).
- "within Re": ``MD_i(t) <= Re``; "in collision": ``MD_i(t) < R_i + R_j`` with
  ``j`` the closest vehicle.

AMD, AVCR, AVIR, AWR and ACR are means over all (i, t) in the analysed window;
``AESR = 1 - ACR / AWR``, and 1 when AWR = 0 (**Decision**: the printed
``(1 - ACR) / AWR`` contradicts the paper's own tables). Collision and escape
*events* are counted over the whole run, inside the window or not. Escapes are
the engine's to report: a run in which some tick came without them has no
escape count (``None``, "not measured"), never a 0 that nobody measured.

Nearest distances and contacts come from a k-d tree (never a dense N x N
matrix), or, in the batch engine, from the exact cut of neighbour pairs it
makes at the tick's positions for the FCM's next tick (the same distances bit
for bit: the tree computes them with the same two products and sum); pairs are
identified by int64 keys ``i * N + j`` with ``i < j``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from fcs_companion.core.neighbours import ExactPairs, position_tree

__all__ = [
    "GLOSSARY",
    "SERIES_KEYS",
    "MetricDefinition",
    "Metrics",
    "MetricsAccumulator",
    "aesr",
    "art_s_per_km",
    "compute_metrics",
    "contact_pairs",
    "escape_phase_histogram",
    "format_value",
    "glossary_lines",
    "nearest_distances",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

#: Keys of :attr:`Metrics.series`, each a list with one value per analysed tick.
SERIES_KEYS: tuple[str, ...] = ("t_s", "AMD", "AVCR", "AVIR", "AWR")

# query_pairs keeps pairs with d <= r as computed inside the tree; a relative
# pad makes sure no pair that the exact test below would accept is lost to a
# rounding difference between the tree's distance and ours.
_TREE_PAD = 1e-9


# --------------------------------------------------------------------------- glossary


@dataclass(frozen=True, slots=True)
class MetricDefinition:
    """What one reported metric is, for people: the tables, ``--help`` and the README use these."""

    key: str
    """Key in :meth:`Metrics.as_dict` and in result files."""
    name: str
    """Short name printed in tables."""
    meaning: str
    """What it measures, in words."""
    unit: str
    """Unit or range (``m``, ``s/km``, ``0..1``, ``per run``)."""
    decimals: int
    """Decimals printed in tables."""


GLOSSARY: tuple[MetricDefinition, ...] = (
    MetricDefinition("AMD", "AMD", "average minimum distance: each vehicle's distance to its nearest "
                     "neighbour, averaged over vehicles and scored ticks", "m", 2),
    MetricDefinition("AVIR", "AVIR", "average velocity idle rate: mean of 1 - speed / Vmax; 0 means "
                     "every vehicle flies at its top speed", "0..1", 4),
    MetricDefinition("AVCR", "AVCR", "average velocity change rate: mean change of velocity per tick over "
                     "Amax dt; 1 means accelerating or braking at the limit", "0..1", 4),
    MetricDefinition("AWR", "AWR", "average warning rate: share of vehicle-ticks with another vehicle "
                     "within the escape radius Re", "0..1", 5),
    MetricDefinition("ACR", "ACR", "average collision rate: share of vehicle-ticks in contact with the "
                     "nearest vehicle (closer than the sum of their radii)", "0..1", 5),
    MetricDefinition("AESR", "AESR", "average escape success rate: 1 - ACR / AWR, the share of warnings "
                     "that did not end in contact; 1 when there was no warning", "0..1", 4),
    MetricDefinition("ART_s_per_km", "ART", "average run time: seconds per km of guide path, over the "
                     "formations that reached the end of their path; nan when none did", "s/km", 1),
    MetricDefinition("collisions", "collisions", "pairs of vehicles coming into contact, over the whole "
                     "run", "per run", 1),
    MetricDefinition("escapes", "escapes", "escape events: vehicle-ticks on which the escape system "
                     "replaced the command, over the whole run (in a swarm run as the companions report "
                     "them; not measured if one never did)", "per run", 1),
    MetricDefinition("max_path_deviation_m", "max path dev.", "largest distance of any vehicle from its "
                     "guide path", "m", 2),
)
"""Every metric a run reports, in table order (Table 2 of the paper plus the event counts)."""

_SCIENTIFIC_BELOW = 1e-3
# Smaller magnitudes are floating-point rounding of a zero (1 - |V| / Vmax at full speed gives
# about 1e-17), not a measured value: they print as zero.
_ROUNDING_NOISE = 1e-12


def format_value(value: float, decimals: int) -> str:
    """A number for a table: fixed decimals, or scientific notation for a small non-zero value
    that fixed decimals would print as zeros or nearly so; never ``-0.00``."""
    if not math.isfinite(value):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if abs(value) < _ROUNDING_NOISE:
        value = 0.0
    if value != 0.0 and (abs(value) < _SCIENTIFIC_BELOW or round(value, decimals) == 0.0):
        return f"{value:.2e}"
    text = f"{value:.{decimals}f}"
    return text.removeprefix("-") if float(text) == 0.0 else text


def glossary_lines() -> list[str]:
    """One line per metric: name, meaning and unit."""
    width = max(len(d.name) for d in GLOSSARY)
    return [f"{d.name:<{width}}  {d.meaning} [{d.unit}]" for d in GLOSSARY]



# --------------------------------------------------------------------------- geometry


def _positions(pos_ne_m: ArrayLike) -> FloatArray:
    pos = np.asarray(pos_ne_m, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] != 2:
        raise ValueError(f"pos_ne_m must have shape (N, 2), got {pos.shape}")
    return pos


def _active_rows(active: ArrayLike | None, n: int) -> IntArray:
    if active is None:
        return np.arange(n, dtype=np.int64)
    mask = np.asarray(active, dtype=bool)
    if mask.shape != (n,):
        raise ValueError(f"active must have shape ({n},), got {mask.shape}")
    return np.flatnonzero(mask).astype(np.int64)


def _per_vehicle(value: ArrayLike, n: int, name: str) -> FloatArray:
    if isinstance(value, np.ndarray) and value.dtype == np.float64 and value.shape == (n,):
        return value  # the engines' own arrays, every tick: no broadcast needed
    arr = np.asarray(value, dtype=np.float64)
    try:
        return np.broadcast_to(arr, (n,))
    except ValueError:
        raise ValueError(f"{name} must be a scalar or have shape ({n},), got {arr.shape}") from None


@dataclass(frozen=True)
class _ClosePairs:
    """Active pairs closer than ``within_m``: local indices ``a < b`` into the rows, distances."""

    a: IntArray
    b: IntArray
    d: FloatArray
    within_m: float


def _close_pairs(tree: cKDTree | None, local: FloatArray, within_m: float) -> _ClosePairs:
    """One pair query serves both the contacts and the nearest-neighbour search of a tick."""
    empty = np.zeros(0, dtype=np.int64)
    if tree is None or not within_m > 0.0:
        return _ClosePairs(empty, empty, np.zeros(0), 0.0)
    half = tree.query_pairs(within_m * (1.0 + _TREE_PAD), output_type="ndarray")
    diff = local[half[:, 0]] - local[half[:, 1]]
    d = np.sqrt(diff[:, 0] * diff[:, 0] + diff[:, 1] * diff[:, 1])
    return _ClosePairs(half[:, 0], half[:, 1], d, within_m)


def _nearest_in_tree(
    tree: cKDTree | None, pos: FloatArray, rows: IntArray, n: int, close: _ClosePairs | None = None
) -> tuple[FloatArray, IntArray]:
    """MD and nearest index for all n vehicles, given a tree over ``pos[rows]``.

    ``close``: pairs closer than some radius, where each vehicle's nearest is
    looked for first (in a dense swarm much cheaper than a k-nearest query);
    only vehicles with no neighbour that close take the k-nearest query. The
    distances are the same either way; of equally near neighbours the pairs
    name the lowest index.
    """
    md = np.full(n, np.nan)
    nearest = np.full(n, -1, dtype=np.int64)
    if len(rows) == 1:
        md[rows] = np.inf
    if tree is None or len(rows) < 2:
        return md, nearest
    local = pos[rows]
    md_l, nb_l = _nearest_among_pairs(close, len(rows))
    rest = np.flatnonzero(nb_l < 0)
    if len(rest):
        d, idx = tree.query(local[rest], k=2)
        # With coincident points the tree may list the other vehicle before the
        # vehicle itself; in either case column 0 is at distance 0 = the true MD.
        col = np.where(idx[:, 0] == rest, 1, 0)
        pick = np.arange(len(rest))
        md_l[rest] = d[pick, col]
        nb_l[rest] = idx[pick, col]
    md[rows] = md_l
    nearest[rows] = rows[nb_l]
    return md, nearest


def _nearest_among_pairs(close: _ClosePairs | None, m: int) -> tuple[FloatArray, IntArray]:
    """Per row: distance to and index of the nearest other row among the close pairs
    (inf and -1 where none is within ``close.within_m``)."""
    md = np.full(m, np.inf)
    nb = np.full(m, -1, dtype=np.int64)
    if close is None or len(close.a) == 0:
        return md, nb
    src = np.concatenate([close.a, close.b])
    dst = np.concatenate([close.b, close.a])
    dd = np.concatenate([close.d, close.d])
    np.minimum.at(md, src, dd)
    hit = dd == md[src]
    lowest = np.full(m, m, dtype=np.int64)
    np.minimum.at(lowest, src[hit], dst[hit])
    settled = md <= close.within_m  # beyond it a nearer vehicle might be missing from the pairs
    nb[settled] = lowest[settled]
    md[~settled] = np.inf
    return md, nb


def _contacts(close: _ClosePairs, rows: IntArray, radius: FloatArray, n: int) -> IntArray:
    """Sorted int64 keys i*n+j (i<j) of active pairs with d_ij < R_i + R_j
    (``close`` must reach at least twice the largest radius)."""
    # rows is ascending and query_pairs gives local a < b, so global i < j.
    i = rows[close.a]
    j = rows[close.b]
    hit = close.d < radius[i] + radius[j]
    return np.sort(i[hit] * n + j[hit])


def _contact_reach(radius: FloatArray, rows: IntArray) -> float:
    """Twice the largest active radius: no pair farther apart can be in contact."""
    return 2.0 * float(np.max(radius[rows])) if len(rows) else 0.0


def _tree(pos: FloatArray, rows: IntArray) -> cKDTree | None:
    return position_tree(pos[rows]) if len(rows) >= 2 else None


def _close_from_cut(cut: ExactPairs, within_m: float) -> _ClosePairs:
    """The pairs of ``cut`` closer than ``within_m`` (at most its radius), as :func:`_close_pairs`
    finds them: only rows whose nearest is that close have any, so no pass over every pair."""
    present, starts = cut.pairs.segments()
    pad2 = (within_m * (1.0 + _TREE_PAD)) ** 2
    near = np.flatnonzero(cut.nearest_d2[present] <= pad2)
    if len(near) == 0:
        empty = np.zeros(0, dtype=np.int64)
        return _ClosePairs(empty, empty, np.zeros(0), within_m)
    ends = np.append(starts, len(cut.d2))[near + 1]
    counts = ends - starts[near]
    at = np.arange(int(counts.sum())) + np.repeat(starts[near] - (np.cumsum(counts) - counts), counts)
    a, b, d2 = np.repeat(present[near], counts), cut.pairs.other[at], cut.d2[at]
    keep = (a < b) & (d2 <= pad2)  # each pair once, lower row first, as query_pairs gives them
    return _ClosePairs(a[keep], b[keep], np.sqrt(d2[keep]), within_m)


def _nearest_from_cut(cut: ExactPairs, close: _ClosePairs, pos: FloatArray, rows: IntArray,
                      n: int) -> tuple[FloatArray, IntArray]:
    """MD for all n vehicles from the cut's per-row nearest; the nearest index (lowest of
    equally near ones) where MD is within ``close.within_m``, the only rows whose contact test
    needs it, -1 elsewhere. Rows without a pair in the cut take the tree's k-nearest query."""
    md = np.full(n, np.nan)
    nearest = np.full(n, -1, dtype=np.int64)
    md_l = np.sqrt(cut.nearest_d2)  # sqrt is monotonic and correctly rounded: the nearest's distance
    _, nb_l = _nearest_among_pairs(close, len(rows))
    lone = np.flatnonzero(np.isinf(md_l))
    if len(lone) and len(rows) >= 2:
        d, idx = position_tree(pos[rows]).query(pos[rows[lone]], k=2)
        col = np.where(idx[:, 0] == lone, 1, 0)
        pick = np.arange(len(lone))
        md_l[lone] = d[pick, col]
        nb_l[lone] = idx[pick, col]
    md[rows] = md_l
    known = nb_l >= 0
    nearest[rows[known]] = rows[nb_l[known]]
    return md, nearest


def nearest_distances(pos_ne_m: ArrayLike, active: ArrayLike | None = None) -> tuple[FloatArray, IntArray]:
    """``MD_i(t) = min_j d_ij(t)`` over every other active vehicle, any formation (Table 2).

    Args:
        pos_ne_m: positions, shape (N, 2) [m; north-east about the mission origin].
        active: optional (N,) bool mask; inactive vehicles are neither measured
            nor measured against.

    Returns:
        ``(md, nearest)``, shapes (N,): the distance to, and index of, the
        closest other active vehicle. ``inf`` / ``-1`` for an active vehicle
        that has no other active vehicle; ``nan`` / ``-1`` for inactive rows.
    """
    pos = _positions(pos_ne_m)
    n = len(pos)
    rows = _active_rows(active, n)
    return _nearest_in_tree(_tree(pos, rows), pos, rows, n)


def contact_pairs(pos_ne_m: ArrayLike, radius_m: ArrayLike, active: ArrayLike | None = None) -> IntArray:
    """Active pairs in contact, ``d_ij < R_i + R_j`` (docs/algorithm.md), as int64 keys.

    Args:
        pos_ne_m: positions, shape (N, 2) [m; north-east].
        radius_m: vehicle disc radius ``R_i``, scalar or (N,) [m].
        active: optional (N,) bool mask.

    Returns:
        Sorted keys ``i * N + j`` with ``i < j`` (decode with ``divmod(key, N)``).
    """
    pos = _positions(pos_ne_m)
    n = len(pos)
    rows = _active_rows(active, n)
    radius = _per_vehicle(radius_m, n, "radius_m")
    close = _close_pairs(_tree(pos, rows), pos[rows], _contact_reach(radius, rows))
    return _contacts(close, rows, radius, n)


# --------------------------------------------------------------------------- scalar metrics


def aesr(acr: float, awr: float) -> float:
    """AESR, the escape success rate: ``1 - ACR / AWR``, and 1 when AWR = 0 (Table 2).

    **Decision** (docs/algorithm.md): the paper prints ``(1 - ACR) / AWR``,
    which contradicts its own tables (values near 1 with AWR near 0.001). With
    no sample within Re there was nothing to escape from, so the rate is 1.
    """
    if awr == 0.0:
        return 1.0
    return float(1.0 - acr / awr)


def art_s_per_km(run_time_s: Mapping[str, float] | None, path_length_m: Mapping[str, float] | None) -> float:
    """ART (s/km): a formation's run time to finish its guide path over the path length in km (Table 2).

    Averaged over the formations that finished: those with a finite entry in
    ``run_time_s``. ``nan`` if none finished (or no data was given).

    Raises:
        ValueError: a finished formation has no path length, or a non-positive one.
    """
    if not run_time_s:
        return math.nan
    lengths = path_length_m or {}
    rates = []
    for name, t in run_time_s.items():
        if not math.isfinite(t):
            continue
        if name not in lengths:
            raise ValueError(f"formation {name!r} finished but has no path length")
        length = lengths[name]
        if not length > 0.0:
            raise ValueError(f"formation {name!r} has non-positive path length {length!r} m")
        rates.append(t / (length / 1000.0))
    return float(np.mean(rates)) if rates else math.nan


def escape_phase_histogram(
    escape_times_s: ArrayLike, run_time_s: float, bins: int = 10
) -> tuple[IntArray, FloatArray]:
    """Escape events per time phase ``t / run time`` (Experiment 4, Fig. 17 of the paper).

    The phase axis [0, 1] is cut into ``bins`` equal bins; an event after
    ``run_time_s`` is counted in the last bin rather than dropped.

    Returns:
        ``(counts, edges)`` with shapes (bins,) and (bins + 1,).
    """
    if not run_time_s > 0.0:
        raise ValueError(f"run_time_s must be positive, got {run_time_s!r}")
    if bins < 1:
        raise ValueError(f"bins must be at least 1, got {bins!r}")
    phase = np.clip(np.asarray(escape_times_s, dtype=np.float64).ravel() / run_time_s, 0.0, 1.0)
    counts, edges = np.histogram(phase, bins=bins, range=(0.0, 1.0))
    return counts.astype(np.int64), edges


# --------------------------------------------------------------------------- result


@dataclass(frozen=True)
class Metrics:
    """One run's metrics (Table 2; docs/algorithm.md).

    Attributes:
        AMD: mean of ``MD_i(t)`` over (i, t) in the window [m] (samples with no
            other active vehicle, MD = inf, are left out of this mean only).
        AVIR: mean of ``VIR_i(t) = 1 - |V_i(t)| / Vmax_i`` (Decision: with ``1 -``).
        AVCR: mean of ``VCR_i(t) = |V_i(t) - V_i(t-1)| / (Amax_i * dt)``.
        AWR: fraction of (i, t) with ``MD_i(t) <= Re``.
        ACR: fraction of (i, t) with ``MD_i(t) < R_i + R_j``, j the closest vehicle.
        AESR: ``1 - ACR / AWR``, 1 when AWR = 0 (Decision).
        ART_s_per_km: mean run time per km over formations that finished; nan if none.
        collisions: collision events over the whole run (a pair entering contact
            counts once until it separates).
        escapes: escape events over the whole run; None when they were not measured
            (some tick came without them).
        max_path_deviation_m: largest distance of any vehicle from its guide path
            (measured by the engine, passed through) [m].
        samples: number of (i, t) in the window.
        series: per analysed tick, keys :data:`SERIES_KEYS` (empty lists unless
            the accumulator kept series).
        escape_times_s: time of every escape event [s].
    """

    AMD: float
    AVIR: float
    AVCR: float
    AWR: float
    ACR: float
    AESR: float
    ART_s_per_km: float
    collisions: int
    escapes: int | None
    max_path_deviation_m: float
    samples: int
    series: dict[str, list[float]] = field(default_factory=lambda: {k: [] for k in SERIES_KEYS})
    escape_times_s: list[float] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        """Scalar metrics as plain Python floats/ints (nan stays ``float('nan')``, escapes not measured
        are None)."""
        return {
            "AMD": float(self.AMD),
            "AVIR": float(self.AVIR),
            "AVCR": float(self.AVCR),
            "AWR": float(self.AWR),
            "ACR": float(self.ACR),
            "AESR": float(self.AESR),
            "ART_s_per_km": float(self.ART_s_per_km),
            "collisions": int(self.collisions),
            "escapes": None if self.escapes is None else int(self.escapes),
            "max_path_deviation_m": float(self.max_path_deviation_m),
            "samples": int(self.samples),
        }

    def series_dict(self) -> dict[str, list[float]]:
        """Per-tick curves (AMD(t), AVCR(t), AVIR(t), AWR(t) against t_s) as plain lists."""
        return {k: [float(v) for v in self.series.get(k, [])] for k in SERIES_KEYS}


# --------------------------------------------------------------------------- accumulator


class MetricsAccumulator:
    """Running sums for the Table 2 metrics, fed one tick at a time.

    Memory is O(N) for the state plus, with ``keep_series``, five floats per
    analysed tick and one float per escape event.
    """

    def __init__(
        self, n_vehicles: int, escape_radius_m: float, dt_s: float, keep_series: bool = True
    ) -> None:
        if n_vehicles < 0:
            raise ValueError(f"n_vehicles must be non-negative, got {n_vehicles!r}")
        if not dt_s > 0.0:
            raise ValueError(f"dt_s must be positive, got {dt_s!r}")
        self.n_vehicles = int(n_vehicles)
        self.escape_radius_m = float(escape_radius_m)
        self.dt_s = float(dt_s)
        self.keep_series = keep_series
        self._contacts: IntArray = np.zeros(0, dtype=np.int64)
        self._md_within_m = 0.0  # the pair search radius for MD (a speed hint only)
        self._collisions = 0
        self._escapes = 0
        self._escape_times: list[float] = []
        self._escape_ticks = 0  # ticks that came with their escape events
        self._ticks = 0
        self._samples = 0
        self._md_samples = 0
        self._md_sum = 0.0
        self._vcr_sum = 0.0
        self._vir_sum = 0.0
        self._within = 0
        self._in_collision = 0
        self._series: dict[str, list[float]] = {k: [] for k in SERIES_KEYS}

    @property
    def escapes(self) -> int | None:
        """Escape events counted so far; None unless every tick so far came with them (not measured)."""
        return self._escapes if self._ticks and self._escape_ticks == self._ticks else None

    def add_tick(
        self,
        t_s: float,
        pos_ne_m: ArrayLike,
        vel_ne_mps: ArrayLike,
        prev_vel_ne_mps: ArrayLike,
        vmax_mps: ArrayLike,
        amax_mps2: ArrayLike,
        radius_m: ArrayLike,
        active: ArrayLike | None,
        in_window: bool,
        escaped: ArrayLike | None = None,
        cut: ExactPairs | None = None,
    ) -> None:
        """Score one tick.

        Args:
            t_s: time of the tick [s].
            pos_ne_m: positions ``P_i(t)``, (N, 2) [m; north-east].
            vel_ne_mps: velocities ``V_i(t)``, (N, 2) [m/s].
            prev_vel_ne_mps: velocities ``V_i(t-1)``, (N, 2) [m/s].
            vmax_mps, amax_mps2, radius_m: ``Vmax_i``, ``Amax_i``, ``R_i``; scalar or (N,).
            active: (N,) bool mask of vehicles in the scenario, or None for all.
            in_window: whether this tick is in the analysed window.
            escaped: (N,) escape events this tick (bool or count per vehicle); None: not
                measured, and the run then has no escape count.
            cut: optional exact cut of the active vehicles' pairs at ``pos_ne_m``
                (:meth:`fcs_companion.core.NeighbourList.within`, rows in the order of the
                active vehicles); used instead of a k-d tree when its radius covers the contacts.

        Collision and escape events are counted on every tick; the per-(i, t)
        means only on ticks in the window.
        """
        n = self.n_vehicles
        pos = _positions(pos_ne_m)
        if len(pos) != n:
            raise ValueError(f"expected {n} vehicles, got {len(pos)}")
        rows = _active_rows(active, n)
        radius = _per_vehicle(radius_m, n, "radius_m")
        reach = _contact_reach(radius, rows)
        if cut is not None and (cut.pairs.n_rows != len(rows) or cut.radius_m < reach):
            cut = None
        tree = None
        if cut is not None:
            close = _close_from_cut(cut, reach)
        else:
            # One pair query for the contacts and, in the window, most nearest neighbours.
            tree = _tree(pos, rows)
            close = _close_pairs(tree, pos[rows], max(reach, self._md_within_m) if in_window else reach)

        # A pair entering contact is one event; it stays one until the pair separates.
        contacts = _contacts(close, rows, radius, n)
        self._collisions += int(np.count_nonzero(~np.isin(contacts, self._contacts, assume_unique=True)))
        self._contacts = contacts

        self._ticks += 1
        if escaped is not None:
            self._escape_ticks += 1
            esc = np.asarray(escaped)
            k = int(np.count_nonzero(esc)) if esc.dtype == np.bool_ else int(np.sum(esc.astype(np.int64)))
            if k:
                self._escapes += k
                self._escape_times.extend([float(t_s)] * k)

        if not in_window:
            return

        if cut is not None:
            md_all, nearest_all = _nearest_from_cut(cut, close, pos, rows, n)
        else:
            md_all, nearest_all = _nearest_in_tree(tree, pos, rows, n, close)
        md = md_all[rows]
        nearest = nearest_all[rows]
        # Next tick, about 95 % of the vehicles will have their nearest this close.
        finite = md[np.isfinite(md)]
        q = (len(finite) * 19) // 20
        self._md_within_m = float(np.partition(finite, q)[q]) if q < len(finite) else 0.0
        vel = np.asarray(vel_ne_mps, dtype=np.float64)[rows]
        prev = np.asarray(prev_vel_ne_mps, dtype=np.float64)[rows]
        vmax = _per_vehicle(vmax_mps, n, "vmax_mps")[rows]
        amax = _per_vehicle(amax_mps2, n, "amax_mps2")[rows]

        vcr = np.hypot(*(vel - prev).T) / (amax * self.dt_s)
        vir = 1.0 - np.hypot(*vel.T) / vmax
        has_other = np.isfinite(md)  # inf: no other active vehicle
        within = md <= self.escape_radius_m  # inf <= Re is False
        # A nearest index is known wherever the contact test can hold (MD within twice the
        # largest radius); elsewhere the vehicle is not in contact whichever is nearest.
        known = nearest >= 0
        colliding = np.zeros(len(rows), dtype=bool)
        colliding[known] = md[known] < radius[rows][known] + radius[nearest[known]]

        m = len(rows)
        m_md = int(np.count_nonzero(has_other))
        md_sum = float(np.sum(md[has_other]))
        vcr_sum = float(np.sum(vcr))
        vir_sum = float(np.sum(vir))
        n_within = int(np.count_nonzero(within))
        self._samples += m
        self._md_samples += m_md
        self._md_sum += md_sum
        self._vcr_sum += vcr_sum
        self._vir_sum += vir_sum
        self._within += n_within
        self._in_collision += int(np.count_nonzero(colliding))

        if self.keep_series:
            s = self._series
            s["t_s"].append(float(t_s))
            s["AMD"].append(md_sum / m_md if m_md else math.nan)
            s["AVCR"].append(vcr_sum / m if m else math.nan)
            s["AVIR"].append(vir_sum / m if m else math.nan)
            s["AWR"].append(n_within / m if m else math.nan)

    def result(
        self,
        *,
        run_time_s: dict[str, float] | None = None,
        path_length_m: dict[str, float] | None = None,
        max_path_deviation_m: float = float("nan"),
    ) -> Metrics:
        """The metrics so far; ``nan`` for means with no sample in the window.

        Args:
            run_time_s: per formation, time to finish its guide path [s]
                (non-finite or missing = did not finish).
            path_length_m: per formation, guide path length [m].
            max_path_deviation_m: passed through to :attr:`Metrics.max_path_deviation_m`.
        """
        m = self._samples
        awr = self._within / m if m else math.nan
        acr = self._in_collision / m if m else math.nan
        return Metrics(
            AMD=self._md_sum / self._md_samples if self._md_samples else math.nan,
            AVIR=self._vir_sum / m if m else math.nan,
            AVCR=self._vcr_sum / m if m else math.nan,
            AWR=awr,
            ACR=acr,
            AESR=aesr(acr, awr),
            ART_s_per_km=art_s_per_km(run_time_s, path_length_m),
            collisions=self._collisions,
            escapes=self.escapes,
            max_path_deviation_m=float(max_path_deviation_m),
            samples=m,
            series={k: list(v) for k, v in self._series.items()},
            escape_times_s=list(self._escape_times),
        )


# --------------------------------------------------------------------------- whole trajectory


def compute_metrics(
    t_s: ArrayLike,
    pos: ArrayLike,
    vel: ArrayLike,
    vmax: ArrayLike,
    amax: ArrayLike,
    radius: ArrayLike,
    escape_radius_m: float,
    dt_s: float,
    window: ArrayLike,
    active: ArrayLike | None = None,
    escaped: ArrayLike | None = None,
    v0: ArrayLike | None = None,
    *,
    run_time_s: dict[str, float] | None = None,
    path_length_m: dict[str, float] | None = None,
    max_path_deviation_m: float = float("nan"),
    keep_series: bool = True,
) -> Metrics:
    """Metrics of a stored trajectory, fed tick by tick through :class:`MetricsAccumulator`.

    Args:
        t_s: tick times, (T,) [s].
        pos, vel: (T, N, 2) positions [m] and velocities [m/s], north-east.
        vmax, amax: ``Vmax_i`` [m/s], ``Amax_i`` [m/s^2]; scalar, (N,) or (T, N).
        radius: ``R_i`` [m]; scalar or (N,).
        escape_radius_m: ``Re`` [m]; dt_s: tick [s].
        window: (T,) bool, ticks in the analysed window.
        active: optional (T, N) bool; escaped: optional (T, N) escape events (without
            them the result has no escape count).
        v0: ``V_i(t-1)`` for the first tick, (N, 2); defaults to ``vel[0]``
            (so the first tick's VCR is 0).
    """
    t = np.asarray(t_s, dtype=np.float64)
    p = np.asarray(pos, dtype=np.float64)
    v = np.asarray(vel, dtype=np.float64)
    if p.ndim != 3 or p.shape[2] != 2 or v.shape != p.shape or t.shape != (p.shape[0],):
        raise ValueError(f"need t_s (T,), pos and vel (T, N, 2); got {t.shape}, {p.shape}, {v.shape}")
    n_ticks, n = p.shape[:2]
    win = np.asarray(window, dtype=bool)
    if win.shape != (n_ticks,):
        raise ValueError(f"window must have shape ({n_ticks},), got {win.shape}")
    vmax_t = np.broadcast_to(np.asarray(vmax, dtype=np.float64), (n_ticks, n))
    amax_t = np.broadcast_to(np.asarray(amax, dtype=np.float64), (n_ticks, n))
    act = None if active is None else np.broadcast_to(np.asarray(active, dtype=bool), (n_ticks, n))
    esc = None if escaped is None else np.broadcast_to(np.asarray(escaped), (n_ticks, n))
    prev = v[0] if v0 is None else np.asarray(v0, dtype=np.float64)

    acc = MetricsAccumulator(n, escape_radius_m, dt_s, keep_series=keep_series)
    for k in range(n_ticks):
        acc.add_tick(
            float(t[k]), p[k], v[k], prev, vmax_t[k], amax_t[k], radius,
            None if act is None else act[k], bool(win[k]), None if esc is None else esc[k],
        )
        prev = v[k]
    return acc.result(
        run_time_s=run_time_s, path_length_m=path_length_m, max_path_deviation_m=max_path_deviation_m
    )
