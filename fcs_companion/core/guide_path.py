"""Guide paths and their trigger points (Eq. 6-7, ALGORITHM.md section 5).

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
        rel = p[:, None, :] - self._seg_start[None, :, :]
        t = np.einsum("msk,sk->ms", rel, self._seg_vec)
        t = np.clip(np.divide(t, self._seg_len2, out=np.zeros_like(t), where=self._seg_len2 > 0), 0.0, 1.0)
        closest = self._seg_start[None] + t[..., None] * self._seg_vec[None]
        return np.min(np.hypot(p[:, None, 0] - closest[..., 0], p[:, None, 1] - closest[..., 1]), axis=1)

    def __repr__(self) -> str:
        return (f"GuidePath(length_m={self.length_m:.1f}, n_points={self.n_points}, "
                f"spacing_m={self.spacing_m:.2f}, loop={self.loop})")


class GuidePathSet:
    """Several guide paths, so vehicles on different paths advance in one vectorised pass.

    Every vehicle looks at the window of its own path's points it may still use:
    indices ``k <= index < Nt`` on an open path; on a loop only half a lap ahead,
    ``k <= index < k + Nt // 2``, because the closing points of a lap lie next to
    its start and consuming them would end the lap at once, on every tick. The
    windows are padded to one width, so a batch of vehicles on a hundred paths
    costs one array pass instead of a hundred small ones.
    """

    def __init__(self, paths: tuple[GuidePath, ...]) -> None:
        self.paths = paths
        self._points = np.concatenate([p.trigger_points_ne_m for p in paths])
        self._n = np.array([p.n_points for p in paths], dtype=np.int64)
        self._offset = np.concatenate([[0], np.cumsum(self._n)[:-1]]).astype(np.int64)
        self._loop = np.array([p.loop for p in paths], dtype=bool)

    def _d2(self, path: IntArray, pos: FloatArray, k: IntArray) -> tuple[FloatArray, IntArray]:
        """Squared distances to each vehicle's window of points (+inf beyond it), and the point indices."""
        n = self._n[path]
        hi = np.where(self._loop[path], np.minimum(n, k + np.maximum(1, n // 2)), n)
        width = int(np.max(hi - k, initial=0))
        idx = k[:, None] + np.arange(max(width, 0))[None, :]
        flat = self._offset[path][:, None] + np.minimum(idx, n[:, None] - 1)
        tp = self._points[flat]
        dn = pos[:, None, 0] - tp[..., 0]
        de = pos[:, None, 1] - tp[..., 1]
        return np.where(idx < hi[:, None], dn * dn + de * de, np.inf), idx

    def _nearest(self, path: IntArray, d2: FloatArray, idx: IntArray, k: IntArray) -> FloatArray:
        out = np.full((len(k), 2), np.nan)
        if d2.shape[1] == 0:
            return out
        best = idx[np.arange(len(k)), np.argmin(d2, axis=1)]
        ok = np.isfinite(np.min(d2, axis=1)) & (k < self._n[path])
        out[ok] = self._points[self._offset[path[ok]] + best[ok]]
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
        k = np.asarray(next_index, dtype=np.int64).reshape(-1)
        lap = np.asarray(laps, dtype=np.int64).reshape(-1)
        d2, idx = self._d2(path, pos, k)
        hit = d2 <= trigger_radius_m * trigger_radius_m
        furthest = np.where(hit, idx, -1).max(axis=1, initial=-1)
        k_new = np.where(furthest >= 0, furthest + 1, k)
        wrapped = self._loop[path] & (k_new >= self._n[path])
        k_new = np.where(wrapped, 0, k_new)
        lap = lap + wrapped
        # The target: the same distances without the points just consumed; a loop vehicle whose
        # index moved has a new window, so its distances are taken again.
        target = self._nearest(path, np.where(idx < k_new[:, None], np.inf, d2), idx, k_new)
        moved = np.flatnonzero(self._loop[path] & (k_new != k))
        if len(moved):
            target[moved] = self.target(path[moved], pos[moved], k_new[moved])
        return k_new, lap, target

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
        d2, idx = self._d2(path, pos, k)
        return self._nearest(path, d2, idx, k)
