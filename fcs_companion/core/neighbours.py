"""Neighbour pairs for the FCM, in one canonical order.

The FCM only ever needs vehicles closer than a bounded radius (Table 1's
interaction radii, and the escape system's one-tick reach), so pairs come from
a k-d tree rather than a dense N x N matrix. The pairs are returned sorted by
(row, neighbour index): every per-row sum then adds the same terms in the same
order whichever rows were asked for, which makes a single-row result (the
daemon's) bit-identical to the same row of an all-rows result (the batch
engine's).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

__all__ = ["NeighbourPairs", "neighbour_pairs"]

IntArray = NDArray[np.int64]


@dataclass(frozen=True, slots=True)
class NeighbourPairs:
    """Directed pairs (row r, vehicle j), r indexing the requested rows.

    Attributes:
        row: index into the requested rows, sorted ascending, shape (P,).
        other: index of the neighbouring vehicle, ascending within a row.
        n_rows: number of requested rows.
    """

    row: IntArray
    other: IntArray
    n_rows: int

    def select(self, mask: NDArray[np.bool_]) -> NeighbourPairs:
        """The pairs where ``mask`` holds (order kept, so still canonical)."""
        return NeighbourPairs(self.row[mask], self.other[mask], self.n_rows)

    def segments(self) -> tuple[IntArray, IntArray]:
        """(rows that have at least one pair, index of each such row's first pair)."""
        if len(self.row) == 0:
            return self.row, np.zeros(0, dtype=np.int64)
        starts = np.flatnonzero(np.r_[True, self.row[1:] != self.row[:-1]])
        return self.row[starts], starts


def _canonical(r: NDArray[np.integer], j: NDArray[np.integer], n: int, m: int) -> NeighbourPairs:
    """Sort pairs by (row, other) through one key sort (32-bit keys when they fit: faster).

    The row of each sorted key comes from the per-row counts (a repeat), which
    is much cheaper than dividing every key by ``n``.
    """
    dtype = np.int32 if m * n < 2**31 else np.int64
    key = np.sort(np.add(np.multiply(r, n, dtype=dtype), j, dtype=dtype))
    row = np.repeat(np.arange(m, dtype=np.int64), np.bincount(r, minlength=m))
    return NeighbourPairs(row, key.astype(np.int64) - row * n, m)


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
    return NeighbourPairs(r.astype(np.int64), j.astype(np.int64), len(rows))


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
    tree = cKDTree(pos_ne_m)
    if full:
        half = tree.query_pairs(search_r, output_type="ndarray")
        return _canonical(np.concatenate([half[:, 0], half[:, 1]]),
                          np.concatenate([half[:, 1], half[:, 0]]), n, m)
    rec = cKDTree(pos_ne_m[rows]).sparse_distance_matrix(tree, search_r, output_type="ndarray")
    r, j = rec["i"], rec["j"]
    keep = rows[r] != j
    return _canonical(r[keep], j[keep], n, m)
