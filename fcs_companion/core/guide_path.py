"""Guide paths and their trigger points (Eq. 6-7, docs/algorithm.md).

A guide path is a polyline from any global planner. It is cut into trigger
points spaced evenly along its length; every vehicle keeps its own index of
the first untriggered point. The path itself is immutable and shared; the
per-vehicle trigger state is a pair of integer arrays (next index, laps) that
:meth:`GuidePath.update` moves forward for many vehicles at once.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fcs_companion.errors import ParameterError

__all__ = ["GuidePath", "GuidePathSet"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

_WINDOW = 16
"""Trigger points each vehicle looks at first; farther ones only when they could matter."""


def _usable_end(n: ArrayLike, k: ArrayLike, loop: ArrayLike) -> IntArray:
    """One past the last point a vehicle at index ``k`` may use: ``Nt`` on an open path,
    half a lap ahead on a loop (see :class:`GuidePathSet`). Broadcasts over arrays."""
    n_, k_ = np.asarray(n, dtype=np.int64), np.asarray(k, dtype=np.int64)
    return np.where(loop, np.minimum(n_, k_ + np.maximum(1, n_ // 2)), n_)


class GuidePath:
    """A polyline cut into trigger points, optionally a closed track.

    Args:
        waypoints_ne_m: polyline vertices, shape (M, 2), M >= 2 [m; north-east
            about the mission origin]. For a loop the closing segment back to
            the first vertex is implied (a repeated first vertex is dropped).
        spacing_m: target distance between trigger points along the path; the
            actual spacing is ``length / ceil(length / spacing_m)`` so the
            points are exactly evenly spaced and include both ends.
        loop: a closed track; when a vehicle has triggered every point its
            index restarts at the first point and its lap count goes up.
    """

    def __init__(self, waypoints_ne_m: ArrayLike, spacing_m: float = 10.0, loop: bool = False) -> None:
        pts = np.array(waypoints_ne_m, dtype=np.float64, copy=True)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise ParameterError("waypoints_ne_m", pts.shape, "an (M, 2) array with M >= 2")
        if not np.all(np.isfinite(pts)):
            raise ParameterError("waypoints_ne_m", "non-finite", "finite coordinates")
        if not (math.isfinite(spacing_m) and spacing_m > 0):
            raise ParameterError("spacing_m", spacing_m, "a number > 0")
        if loop and np.allclose(pts[0], pts[-1]):
            pts = pts[:-1]
        closed = np.vstack([pts, pts[:1]]) if loop else pts
        seg = np.diff(closed, axis=0)
        seg_len = np.hypot(seg[:, 0], seg[:, 1])
        length = float(seg_len.sum())
        if length <= 0:
            raise ParameterError("waypoints_ne_m", "zero length", "a path longer than 0 m")
        self.waypoints_ne_m: FloatArray = pts
        self.loop = bool(loop)
        self.length_m = length
        self._vertices = closed
        self._seg_start = closed[:-1]
        self._seg_vec = seg
        self._seg_len2 = seg_len**2
        n = max(1, math.ceil(length / spacing_m - 1e-9))
        self.spacing_m = length / n
        # A loop's last point would coincide with its first one: leave it out.
        s = self.spacing_m * np.arange(n if loop else n + 1, dtype=np.float64)
        self.trigger_points_ne_m: FloatArray = self._point_at(s, np.cumsum(np.r_[0.0, seg_len]))
        self.trigger_points_ne_m.setflags(write=False)
        self._set: GuidePathSet | None = None

    def _point_at(self, s: FloatArray, cum: FloatArray) -> FloatArray:
        k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(self._seg_vec) - 1)
        frac = np.divide(s - cum[k], np.sqrt(self._seg_len2[k]),
                         out=np.zeros_like(s), where=self._seg_len2[k] > 0)
        return self._seg_start[k] + self._seg_vec[k] * frac[:, None]

    @property
    def n_points(self) -> int:
        """Number of trigger points Nt."""
        return len(self.trigger_points_ne_m)

    def _as_set(self) -> GuidePathSet:
        if self._set is None:
            self._set = GuidePathSet((self,))
        return self._set

    def advance(
        self, pos_ne_m: ArrayLike, next_index: ArrayLike, laps: ArrayLike, trigger_radius_m: float
    ) -> tuple[IntArray, IntArray]:
        """Consume trigger points within ``trigger_radius_m`` (Eq. 6-7).

        For each vehicle, every untriggered point up to and including the
        furthest one within the trigger radius becomes invalid. Points before
        the vehicle's index are never looked at again, so the state
        ``(laps, next_index)`` only moves forward.

        Returns:
            new ``(next_index, laps)`` arrays, shape (M,).
        """
        k_new, lap, _ = self.update(pos_ne_m, next_index, laps, trigger_radius_m)
        return k_new, lap

    def update(
        self, pos_ne_m: ArrayLike, next_index: ArrayLike, laps: ArrayLike, trigger_radius_m: float
    ) -> tuple[IntArray, IntArray, FloatArray]:
        """:meth:`advance`, then :meth:`target` at the same positions, sharing one distance matrix.

        Returns:
            new ``(next_index, laps, target)``; target is (M, 2), NaN where finished.
        """
        k = np.asarray(next_index, dtype=np.int64).reshape(-1)
        return self._as_set().update(np.zeros(len(k), dtype=np.int64), pos_ne_m, k, laps, trigger_radius_m)

    def target(self, pos_ne_m: ArrayLike, next_index: ArrayLike) -> FloatArray:
        """Ptp: the closest untriggered point (index >= k) to each vehicle (Eq. 8).

        A vehicle that has triggered every point of an open path gets NaN: it
        has finished its navigation phase and has no guidance target.
        """
        k = np.asarray(next_index, dtype=np.int64).reshape(-1)
        return self._as_set().target(np.zeros(len(k), dtype=np.int64), pos_ne_m, k)

    def finished(self, next_index: ArrayLike) -> NDArray[np.bool_]:
        """True where a vehicle has triggered every point of an open path."""
        k = np.asarray(next_index, dtype=np.int64)
        return np.zeros(k.shape, dtype=bool) if self.loop else k >= self.n_points

    def distance_to_path(self, pos_ne_m: ArrayLike) -> FloatArray:
        """Shortest distance from each position to the polyline [m]."""
        p = np.asarray(pos_ne_m, dtype=np.float64).reshape(-1, 2)
        return self._as_set().distance_to_path(np.zeros(len(p), dtype=np.int64), p)

    def __repr__(self) -> str:
        return (f"GuidePath(length_m={self.length_m:.1f}, n_points={self.n_points}, "
                f"spacing_m={self.spacing_m:.2f}, loop={self.loop})")


class GuidePathSet:
    """Several guide paths, so vehicles on different paths advance in one vectorised pass.

    Every vehicle looks at the window of its own path's points it may still use:
    indices ``k <= index < Nt`` on an open path; on a loop only half a lap ahead,
    ``k <= index < k + Nt // 2``, because the closing points of a lap lie next to
    its start and consuming them would end the lap at once, on every tick. The
    vehicles of one path share one small distance matrix (its points broadcast
    against them); the engines make one call per tick for all paths.

    Most vehicles are settled by their next ``_WINDOW`` points: a point past
    them is at least ``far(k) - |P - Tp_k|`` away (triangle inequality, ``far``
    precomputed per point), and when that is beyond both Rtp and the nearest
    point found, the window's answer is the whole path's. Only the others
    take the full distance matrix of their path.
    """

    def __init__(self, paths: tuple[GuidePath, ...]) -> None:
        self.paths = paths
        self._points = np.concatenate([p.trigger_points_ne_m for p in paths])
        self._n = np.array([p.n_points for p in paths], dtype=np.int64)
        self._offset = np.concatenate([[0], np.cumsum(self._n)[:-1]]).astype(np.int64)
        self._loop = np.array([p.loop for p in paths], dtype=bool)
        self._pn = np.ascontiguousarray(self._points[:, 0])
        self._pe = np.ascontiguousarray(self._points[:, 1])
        self._far = np.concatenate([_far_bound(p.trigger_points_ne_m, p.loop) for p in paths])
        # Segments padded to the longest path by repeating each path's last segment
        # (a repeated segment cannot change a minimum distance).
        width = max(len(p._seg_start) for p in paths)
        pad = [np.arange(width).clip(max=len(p._seg_start) - 1) for p in paths]
        self._seg_start = np.stack([p._seg_start[i] for p, i in zip(paths, pad, strict=True)])
        self._seg_vec = np.stack([p._seg_vec[i] for p, i in zip(paths, pad, strict=True)])
        self._seg_len2 = np.stack([p._seg_len2[i] for p, i in zip(paths, pad, strict=True)])

    def _groups(self, path: IntArray) -> list[tuple[int, IntArray]]:
        """(path, rows on it) for every path with vehicles; rows ascending."""
        order = np.argsort(path, kind="stable")
        bounds = np.searchsorted(path[order], np.arange(len(self.paths) + 1))
        return [(p, order[bounds[p]:bounds[p + 1]]) for p in range(len(self.paths))
                if bounds[p + 1] > bounds[p]]

    def _d2(self, p: int, pos: FloatArray, k: IntArray) -> tuple[FloatArray, IntArray]:
        """Squared distances from vehicles on path ``p`` to the points they may still use
        (+inf elsewhere), over the columns any of them may use, and those columns' indices.

        The points of one path broadcast against its vehicles: no gather, one small
        matrix per path.
        """
        n = int(self._n[p])
        hi_row = _usable_end(n, k, self._loop[p])
        lo = int(k.min(initial=n))
        hi = max(lo, int(hi_row.max(initial=0)))
        idx = np.arange(lo, hi)
        tp = self._points[self._offset[p] + lo:self._offset[p] + hi]
        dn = pos[:, None, 0] - tp[None, :, 0]
        de = pos[:, None, 1] - tp[None, :, 1]
        ok = (idx[None, :] >= k[:, None]) & (idx[None, :] < hi_row[:, None])
        return np.where(ok, dn * dn + de * de, np.inf), idx

    def _nearest(self, p: int, d2: FloatArray, idx: IntArray, k: IntArray) -> FloatArray:
        out = np.full((len(k), 2), np.nan)
        if d2.shape[1] == 0:
            return out
        col = np.argmin(d2, axis=1)
        ok = np.isfinite(d2[np.arange(len(k)), col]) & (k < self._n[p])
        out[ok] = self._points[self._offset[p] + idx[col[ok]]]
        return out

    def update(self, path_index: ArrayLike, pos_ne_m: ArrayLike, next_index: ArrayLike, laps: ArrayLike,
               trigger_radius_m: float) -> tuple[IntArray, IntArray, FloatArray]:
        """Eq. 6-7 and Eq. 8 for vehicles on any of the paths.

        Args:
            path_index: each vehicle's path (index into ``paths``), (M,).
            pos_ne_m, next_index, laps: the vehicles' positions and trigger states.

        Returns:
            new ``(next_index, laps, target)``, target NaN where an open path is finished.
        """
        path = np.asarray(path_index, dtype=np.int64).reshape(-1)
        pos = np.asarray(pos_ne_m, dtype=np.float64).reshape(-1, 2)
        k_all = np.asarray(next_index, dtype=np.int64).reshape(-1)
        lap_out = np.asarray(laps, dtype=np.int64).reshape(-1).copy()
        k_out, target, exact = self._window_update(path, pos, k_all, trigger_radius_m)
        rest = np.flatnonzero(~exact)
        if len(rest):
            k_out[rest], lap_out[rest], target[rest] = self._full_update(
                path[rest], pos[rest], k_all[rest], lap_out[rest], trigger_radius_m)
        return k_out, lap_out, target

    def _window_update(self, path: IntArray, pos: FloatArray, k: IntArray,
                       trigger_radius_m: float) -> tuple[IntArray, FloatArray, NDArray[np.bool_]]:
        """Eq. 6-8 over each vehicle's next ``_WINDOW`` points, and where that is provably exact.

        Loop vehicles that consume a point are never marked exact: their window
        (and maybe their lap) moves, which :meth:`_full_update` handles.
        """
        n, base = self._n[path], self._offset[path]
        hi = _usable_end(n, k, self._loop[path])
        cols = k[:, None] + np.arange(_WINDOW)
        # Most ticks every window lies inside its usable range: no clamp and no mask needed.
        inside = bool(np.all(k + (_WINDOW - 1) < hi))
        g = base[:, None] + (cols if inside else np.minimum(cols, n[:, None] - 1))
        dn = pos[:, 0, None] - self._pn.take(g)
        de = pos[:, 1, None] - self._pe.take(g)
        d2 = dn * dn + de * de
        if not inside:
            d2[cols >= hi[:, None]] = np.inf
        r2 = trigger_radius_m * trigger_radius_m
        furthest = np.where(d2 <= r2, cols, -1).max(axis=1)
        k_new = np.where(furthest >= 0, furthest + 1, k)
        cand = np.where(cols >= k_new[:, None], d2, np.inf)
        rows = np.arange(len(k))
        col = np.argmin(cand, axis=1)
        best2 = cand[rows, col]
        target = np.full((len(k), 2), np.nan)
        found = np.isfinite(best2)
        target[found] = self._points[g[rows, col][found]]
        # Everything past the window is at least far - |P - Tp_k| away; a micrometre of
        # margin absorbs rounding, so a point the full search would pick is never missed.
        # (inf - inf where no point is left: the window covers that case.)
        far = self._far[base + np.minimum(k, n - 1)]
        with np.errstate(invalid="ignore"):
            beyond = far - np.sqrt(d2[:, 0]) > np.sqrt(np.maximum(best2, r2)) + 1e-6
        moved_loop = self._loop[path] & (k_new != k)
        exact = ((k + _WINDOW >= hi) | beyond) & ~moved_loop
        return k_new, target, exact

    def _full_update(self, path: IntArray, pos: FloatArray, k_all: IntArray, laps: IntArray,
                     trigger_radius_m: float) -> tuple[IntArray, IntArray, FloatArray]:
        """Eq. 6-8 over every point each vehicle may still use, one distance matrix per path."""
        k_out = k_all.copy()
        lap_out = laps.copy()
        target = np.full((len(path), 2), np.nan)
        r2 = trigger_radius_m * trigger_radius_m
        for p, rows in self._groups(path):
            k = k_all[rows]
            d2, idx = self._d2(p, pos[rows], k)
            furthest = np.where(d2 <= r2, idx[None, :], -1).max(axis=1, initial=-1)
            k_new = np.where(furthest >= 0, furthest + 1, k)
            if self._loop[p]:
                wrapped = k_new >= self._n[p]
                k_new = np.where(wrapped, 0, k_new)
                lap_out[rows] += wrapped
            k_out[rows] = k_new
            # The target: the same distances without the points just consumed; on a loop
            # a moved index moves the window, so those distances are taken again.
            target[rows] = self._nearest(p, np.where(idx[None, :] < k_new[:, None], np.inf, d2), idx, k_new)
            moved = np.flatnonzero(k_new != k) if self._loop[p] else np.zeros(0, dtype=np.int64)
            if len(moved):
                d2m, idxm = self._d2(p, pos[rows[moved]], k_new[moved])
                target[rows[moved]] = self._nearest(p, d2m, idxm, k_new[moved])
        return k_out, lap_out, target

    def distance_to_path(self, path_index: ArrayLike, pos_ne_m: ArrayLike) -> FloatArray:
        """Shortest distance from each vehicle to its own path's polyline [m], all paths at once."""
        path = np.asarray(path_index, dtype=np.int64).reshape(-1)
        p = np.asarray(pos_ne_m, dtype=np.float64).reshape(-1, 2)
        start, vec, len2 = self._seg_start[path], self._seg_vec[path], self._seg_len2[path]
        rel = p[:, None, :] - start
        t = np.einsum("msk,msk->ms", rel, vec)
        t = np.clip(np.divide(t, len2, out=np.zeros_like(t), where=len2 > 0), 0.0, 1.0)
        closest = start + t[..., None] * vec
        return np.min(np.hypot(p[:, None, 0] - closest[..., 0], p[:, None, 1] - closest[..., 1]), axis=1,
                      initial=np.inf)

    def finished(self, path_index: ArrayLike, next_index: ArrayLike) -> NDArray[np.bool_]:
        """True where a vehicle has triggered every point of an open path."""
        path = np.asarray(path_index, dtype=np.int64).reshape(-1)
        k = np.asarray(next_index, dtype=np.int64).reshape(-1)
        return ~self._loop[path] & (k >= self._n[path])

    def target(self, path_index: ArrayLike, pos_ne_m: ArrayLike, next_index: ArrayLike) -> FloatArray:
        """Ptp for vehicles on any of the paths (Eq. 8)."""
        path = np.asarray(path_index, dtype=np.int64).reshape(-1)
        pos = np.asarray(pos_ne_m, dtype=np.float64).reshape(-1, 2)
        k = np.asarray(next_index, dtype=np.int64).reshape(-1)
        out = np.full((len(path), 2), np.nan)
        for p, rows in self._groups(path):
            d2, idx = self._d2(p, pos[rows], k[rows])
            out[rows] = self._nearest(p, d2, idx, k[rows])
        return out


def _far_bound(points: FloatArray, loop: bool, window: int = _WINDOW) -> FloatArray:
    """far[a]: the smallest distance from point a to a point that a vehicle at index a may
    use past its window (indices a + window up to its bound), +inf if there is none."""
    n = len(points)
    h = np.arange(n)
    out = np.full(n, np.inf)
    for lo in range(0, n, 256):  # blocks of rows keep the matrix small for long paths
        a = np.arange(lo, min(n, lo + 256))
        hi = _usable_end(n, a, loop)
        d = np.hypot(points[a, None, 0] - points[None, :, 0], points[a, None, 1] - points[None, :, 1])
        ok = (h[None, :] >= a[:, None] + window) & (h[None, :] < hi[:, None])
        out[a] = np.where(ok, d, np.inf).min(axis=1, initial=np.inf)
    return out
