"""Neighbour pairs for the FCM, in one canonical order.

The FCM only ever needs vehicles closer than a bounded radius (Table 1's
interaction radii, and the escape system's one-tick reach), so pairs come from
a k-d tree rather than a dense N x N matrix. The pairs are returned sorted by
(row, neighbour index): every per-row sum then adds the same terms in the same
order whichever rows were asked for, which makes a single-row result (the
daemon's) bit-identical to the same row of an all-rows result (the batch
engine's).

A :class:`NeighbourList` (a Verlet list) lets a caller that computes every row
each tick skip the tree search on most ticks: it keeps the pairs within the
radius plus a skin and reuses them while no vehicle can have come closer than
that skin allows. :func:`exact_pairs` keeps only the pairs within the exact
radius, so the pairs the FCM sums over, and their order, are the same either
way. The list remembers its last exact cut: the batch engine cuts once at the
positions a tick ends with, scores that tick's metrics from the cut, and the
FCM of the next tick, handed the same positions, reuses it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

__all__ = ["ExactPairs", "NeighbourList", "NeighbourPairs", "exact_pairs", "neighbour_pairs", "position_tree"]

IntArray = NDArray[np.int64]
FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class NeighbourPairs:
    """Directed pairs (row r, vehicle j), r indexing the requested rows.

    Attributes:
        row: index into the requested rows, sorted ascending, shape (P,).
        other: index of the neighbouring vehicle, ascending within a row.
        n_rows: number of requested rows.
        runs: optional ``(rows that have pairs, index of each one's first pair)``
            when the builder already knows them (saves a pass over the pairs).
    """

    row: IntArray
    other: IntArray
    n_rows: int
    runs: tuple[IntArray, IntArray] | None = None

    def select(self, mask: NDArray[np.bool_]) -> NeighbourPairs:
        """The pairs where ``mask`` holds (order kept, so still canonical)."""
        return self.take(np.flatnonzero(mask), mask)

    def take(self, at: IntArray, mask: NDArray[np.bool_]) -> NeighbourPairs:
        """The pairs at the ascending indices ``at``, which are ``flatnonzero(mask)``."""
        present, starts = self.segments()
        if len(present) == 0:
            return self
        # Per-row counts of the kept pairs give the new runs without another pass, and
        # the kept rows as a repeat (rows are sorted): cheaper than a gather.
        counts = np.add.reduceat(mask, starts, dtype=np.int64)
        has = counts > 0
        kept = counts[has]
        rows = present[has]
        return NeighbourPairs(np.repeat(rows, kept), self.other.take(at), self.n_rows,
                              (rows, np.cumsum(kept) - kept))

    def segments(self) -> tuple[IntArray, IntArray]:
        """(rows that have at least one pair, index of each such row's first pair)."""
        if self.runs is not None:
            return self.runs
        if len(self.row) == 0:
            return self.row, np.zeros(0, dtype=np.int64)
        starts = np.flatnonzero(np.concatenate(([True], self.row[1:] != self.row[:-1])))
        return self.row[starts], starts


@dataclass(frozen=True, slots=True)
class ExactPairs:
    """The pairs within exactly ``radius_m``, canonical, with their geometry (read-only arrays).

    Attributes:
        pairs: the kept pairs, with their runs.
        dn, de: P_i - P_j of each pair, north and east [m].
        d2: |P_i - P_j|^2 of each pair [m^2], computed as ``dn * dn + de * de``.
        nearest_d2: each row's smallest ``d2``, +inf for a row without pairs.
        radius_m: the radius of the cut [m].
    """

    pairs: NeighbourPairs
    dn: FloatArray
    de: FloatArray
    d2: FloatArray
    nearest_d2: FloatArray
    radius_m: float


def _read_only(*arrays: NDArray[np.generic]) -> None:
    for arr in arrays:
        arr.setflags(write=False)  # shared by the FCM and the metrics: nobody may change them


def exact_pairs(pairs: NeighbourPairs, pos_ne_m: NDArray[np.float64], rows: IntArray | None,
                radius_m: float) -> ExactPairs:
    """Keep exactly the pairs with d^2 <= radius_m^2, with P_i - P_j and d^2.

    ``rows`` are the vehicles the pairs' rows stand for, None for every vehicle in order.

    The tree search and the Verlet list return a superset. The FCM's per-row
    sums run over every kept pair, masked terms adding 0.0, and numpy's pairwise
    summation depends on each term's position in the row: so the kept set is
    decided by this one arithmetic, the same for one row or all rows.
    """
    pn, pe = np.ascontiguousarray(pos_ne_m[:, 0]), np.ascontiguousarray(pos_ne_m[:, 1])
    present, starts = pairs.segments()
    counts = np.diff(np.append(starts, len(pairs.row)))
    j = pairs.other
    own_n, own_e = (pn, pe) if rows is None else (pn[rows], pe[rows])
    dn = np.repeat(own_n[present], counts)  # each pair's own row as a repeat: cheaper than a gather
    dn -= pn.take(j)
    de = np.repeat(own_e[present], counts)
    de -= pe.take(j)
    d2 = dn * dn
    d2 += de * de
    keep = d2 <= radius_m * radius_m
    at = np.flatnonzero(keep)
    if len(at) < len(keep):
        pairs = pairs.take(at, keep)
        dn, de, d2 = dn.take(at), de.take(at), d2.take(at)
        present, starts = pairs.segments()
    nearest = np.full(pairs.n_rows, np.inf)
    if len(present):
        nearest[present] = np.minimum.reduceat(d2, starts)
    _read_only(dn, de, d2, nearest)
    return ExactPairs(pairs, dn, de, d2, nearest, float(radius_m))


def position_tree(points: NDArray[np.float64]) -> cKDTree:
    """A k-d tree over one tick's positions.

    Built anew every tick and queried once or twice, so it is built the fast way
    (plain median splits, no node shrinking): 15-25 % faster per build and query
    than scipy's defaults on swarms of 1,000 to 10,000. Which pairs a query
    returns does not depend on how the tree was built.
    """
    return cKDTree(points, balanced_tree=False, compact_nodes=False)


def _canonical(r: NDArray[np.integer], j: NDArray[np.integer], n: int, m: int) -> NeighbourPairs:
    """Sort pairs by (row, other) through one key sort (32-bit keys when they fit: faster).

    The row of each sorted key comes from the per-row counts (a repeat), which
    is much cheaper than dividing every key by ``n``.
    """
    dtype = np.int32 if m * n < 2**31 else np.int64
    key = np.sort(np.add(np.multiply(r, n, dtype=dtype), j, dtype=dtype))
    counts = np.bincount(r, minlength=m)
    row = np.repeat(np.arange(m, dtype=np.int64), counts)
    return NeighbourPairs(row, key.astype(np.int64) - row * n, m, _runs(counts))


def _runs(counts: IntArray) -> tuple[IntArray, IntArray]:
    """:meth:`NeighbourPairs.segments` of canonically sorted pairs from each row's pair count."""
    present = np.flatnonzero(counts)
    return present, (np.cumsum(counts) - counts)[present]


_BRUTE_FORCE_PAIRS = 1 << 16
"""Up to this many (row, vehicle) distances, testing them all beats building two k-d trees
(the daemon's one row among a few hundred vehicles: about 10 times faster)."""


def _brute_force(pos_ne_m: NDArray[np.float64], rows: IntArray, search_r: float) -> NeighbourPairs:
    """Every (row, vehicle) distance tested; ``nonzero`` yields them in canonical order already."""
    dn = pos_ne_m[rows, 0][:, None] - pos_ne_m[None, :, 0]
    de = pos_ne_m[rows, 1][:, None] - pos_ne_m[None, :, 1]
    near = dn * dn + de * de <= search_r * search_r
    near[np.arange(len(rows)), rows] = False
    r, j = np.nonzero(near)
    return NeighbourPairs(r.astype(np.int64), j.astype(np.int64), len(rows),
                          _runs(np.count_nonzero(near, axis=1)))


def neighbour_pairs(pos_ne_m: NDArray[np.float64], rows: IntArray, radius_m: float,
                    full: bool = False) -> NeighbourPairs:
    """All pairs (r, j), j != rows[r], with |P_rows[r] - P_j| <= radius_m (or a hair more).

    ``full`` says that ``rows`` is ``arange(N)``, which allows the faster
    symmetric search. The tree search is padded by a relative 1e-9 so that no
    pair the caller's own distance test would accept is lost to rounding
    inside the tree; the caller's masks decide membership.
    """
    n = len(pos_ne_m)
    m = len(rows)
    search_r = radius_m * (1.0 + 1e-9) + 1e-9
    if n < 2 or m == 0:
        empty = np.zeros(0, dtype=np.int64)
        return NeighbourPairs(empty, empty, m)
    if not full and m * n <= _BRUTE_FORCE_PAIRS:
        return _brute_force(pos_ne_m, rows, search_r)
    tree = position_tree(pos_ne_m)
    if full:
        half = tree.query_pairs(search_r, output_type="ndarray")
        return _canonical(np.concatenate([half[:, 0], half[:, 1]]),
                          np.concatenate([half[:, 1], half[:, 0]]), n, m)
    rec = position_tree(pos_ne_m[rows]).sparse_distance_matrix(tree, search_r, output_type="ndarray")
    r, j = rec["i"], rec["j"]
    keep = rows[r] != j
    return _canonical(r[keep], j[keep], n, m)


class NeighbourList:
    """All-rows pairs within ``radius + skin``, reused while they hold every pair within ``radius``.

    A Verlet list. Pairs closer than ``radius`` now were closer than
    ``radius + 2 * dev`` at the build, where ``dev`` is the largest
    displacement of any vehicle since the build after removing the common
    shift of them all (a formation flying straight moves together, so only the
    jostling inside it counts). The list is rebuilt when that could miss a
    pair, or when the number of vehicles changes. The rows are positions in
    the array: whoever occupies a row, the bound holds for that row's position.

    Args:
        skin_m: extra search radius [m]; larger means fewer rebuilds but more pairs.
    """

    def __init__(self, skin_m: float = 10.0) -> None:
        if not skin_m > 0.0:
            raise ValueError(f"skin_m must be > 0, got {skin_m}")
        self.skin_m = float(skin_m)
        self.builds = 0
        self._pos0: NDArray[np.float64] | None = None
        self._radius0 = 0.0
        self._pairs: NeighbourPairs | None = None
        self._within_groups: tuple[bytes, bool] | None = None
        self._cut: tuple[NDArray[np.float64], ExactPairs] | None = None

    def pairs(self, pos_ne_m: NDArray[np.float64], radius_m: float) -> NeighbourPairs:
        """A canonical superset of every pair within ``radius_m`` of ``pos_ne_m``, all rows."""
        if self._pairs is None or not self._holds(pos_ne_m, radius_m):
            n = len(pos_ne_m)
            self._radius0 = radius_m + self.skin_m
            self._pairs = self._cut = None  # the old lists go before the new one is built (peak memory)
            self._pairs = neighbour_pairs(pos_ne_m, np.arange(n, dtype=np.int64), self._radius0, full=True)
            self._pos0 = np.array(pos_ne_m, dtype=np.float64)
            self.builds += 1
            self._within_groups = None
        return self._pairs

    def within(self, pos_ne_m: NDArray[np.float64], radius_m: float) -> ExactPairs:
        """:func:`exact_pairs` of every row at ``pos_ne_m``; the last answer again for the same
        positions (bit for bit) and radius, without a pass over the pairs."""
        cut = self._cut
        if (cut is not None and cut[1].radius_m == radius_m and cut[0].shape == pos_ne_m.shape
                and np.array_equal(cut[0], pos_ne_m)):
            return cut[1]
        self._cut = None  # let the old cut's arrays go before the new ones are made (peak memory)
        exact = exact_pairs(self.pairs(pos_ne_m, radius_m), pos_ne_m, None, radius_m)
        self._cut = (np.array(pos_ne_m, dtype=np.float64), exact)
        return exact

    def within_groups(self, group: NDArray[np.integer]) -> bool:
        """Whether every listed pair joins two vehicles of the same group (``group`` by row).

        Kept per build and per grouping: true means every subset of the pairs, such as the
        pairs within a smaller radius, is within groups too, and saves the test per tick.
        """
        key = np.ascontiguousarray(group).tobytes()
        if self._pairs is None:
            return True
        if self._within_groups is None or self._within_groups[0] != key:
            pairs = self._pairs
            self._within_groups = (key, bool(np.array_equal(group[pairs.row], group[pairs.other])))
        return self._within_groups[1]

    def _holds(self, pos: NDArray[np.float64], radius_m: float) -> bool:
        pos0 = self._pos0
        if pos0 is None or pos.shape != pos0.shape:
            return False
        if len(pos) == 0:
            return True
        dn, de = pos[:, 0] - pos0[:, 0], pos[:, 1] - pos0[:, 1]
        dn -= 0.5 * (dn.max() + dn.min())  # the common shift: the middle of the displacements
        de -= 0.5 * (de.max() + de.min())
        dev = float(np.sqrt(np.max(dn * dn + de * de)))
        # The relative margin covers rounding in dev and in the caller's distances.
        return (radius_m + 2.0 * dev) * (1.0 + 1e-9) <= self._radius0
