"""The formation control module: Eq. 4-17 of the paper, on (N, 2) arrays.

One function, :func:`compute_accelerations`, turns the previous tick's states
of every known vehicle into the commanded horizontal accelerations of the
requested rows. The daemon asks for its own row (its peer table holds the
others); the batch engine asks for all rows. Both get the same numbers because
every per-row reduction runs over neighbours in the same canonical order
(:mod:`fcs_companion.core.neighbours`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fcs_companion.core.neighbours import NeighbourPairs, neighbour_pairs
from fcs_companion.core.params import FcsParams
from fcs_companion.core.plant import plant_step
from fcs_companion.errors import ParameterError

__all__ = ["compute_accelerations", "unit"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

_TINY = 1e-9  # below this a force has no direction: hat(F) = 0 (ALGORITHM.md section 4)


def unit(vec: FloatArray) -> FloatArray:
    """hat(F) = F / |F| row-wise, the zero vector where |F| <= 1e-9 or F is NaN."""
    norm = np.hypot(vec[:, 0], vec[:, 1])
    ok = norm > _TINY  # NaN compares False: no target means no guidance
    out = np.zeros_like(vec)
    out[ok] = vec[ok] / norm[ok, None]
    return out


def _row_mean(pairs_row: IntArray, values: FloatArray, n_rows: int) -> tuple[FloatArray, FloatArray]:
    """Per-row sum of 2-vectors (in pair order) and per-row count."""
    count = np.bincount(pairs_row, minlength=n_rows).astype(np.float64)
    total = np.stack([np.bincount(pairs_row, weights=values[:, 0], minlength=n_rows),
                      np.bincount(pairs_row, weights=values[:, 1], minlength=n_rows)], axis=1)
    mean = np.divide(total, count[:, None], out=np.zeros_like(total), where=count[:, None] > 0)
    return mean, count


def _row_min(pairs: NeighbourPairs, values: FloatArray) -> FloatArray:
    """Per-row minimum over the pair axis (axis 0), +inf for rows without pairs."""
    out = np.full((pairs.n_rows,) + values.shape[1:], np.inf)
    present, starts = pairs.segments()
    if len(present):
        out[present] = np.minimum.reduceat(values, starts, axis=0)
    return out


def _check_inputs(pos: FloatArray, vel: FloatArray, formation: IntArray, vmax: FloatArray,
                  amax: FloatArray, target: FloatArray, rows: IntArray) -> None:
    n = len(pos)
    for name, arr, shape in (("pos_ne_m", pos, (n, 2)), ("vel_ne_mps", vel, (n, 2)),
                             ("formation", formation, (n,)), ("vmax_mps", vmax, (n,)),
                             ("amax_mps2", amax, (n,)), ("target_ne_m", target, (n, 2))):
        if arr.shape != shape:
            raise ParameterError(name, arr.shape, f"shape {shape}")
    if len(rows) and (rows.min() < 0 or rows.max() >= n):
        raise ParameterError("rows", rows, f"indices in 0..{n - 1}")


def compute_accelerations(
    pos_ne_m: ArrayLike,
    vel_ne_mps: ArrayLike,
    formation: ArrayLike,
    vmax_mps: ArrayLike,
    amax_mps2: ArrayLike,
    target_ne_m: ArrayLike,
    params: FcsParams,
    rows: ArrayLike | None = None,
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Commanded accelerations of the FCM (Eq. 4-17) for the requested rows.

    Args:
        pos_ne_m: previous-tick positions of every known vehicle, (N, 2)
            [m; north-east about the mission origin].
        vel_ne_mps: previous-tick velocities, (N, 2) [m/s; north-east].
        formation: formation id of each vehicle, (N,) integers.
        vmax_mps: speed limit of each vehicle, (N,) [m/s].
        amax_mps2: acceleration limit of each vehicle, (N,) [m/s^2].
        target_ne_m: each vehicle's current trigger point Ptp, (N, 2) [m]; NaN
            where a vehicle has none (it then gets no guidance term).
        params: FCM parameters (Table 1 defaults).
        rows: indices of the vehicles to compute, default all. The result for a
            row never depends on which other rows were asked for.

    Returns:
        ``(accel_ne_mps2, escaped)``: shape (M, 2) and (M,) for the M requested
        rows, in the order asked; ``escaped`` marks rows whose command was
        replaced by the escape system (Eq. 15-17).
    """
    pos = np.asarray(pos_ne_m, dtype=np.float64)
    vel = np.asarray(vel_ne_mps, dtype=np.float64)
    form = np.asarray(formation).astype(np.int64, copy=False)
    vmax = np.asarray(vmax_mps, dtype=np.float64)
    amax = np.asarray(amax_mps2, dtype=np.float64)
    target = np.asarray(target_ne_m, dtype=np.float64)
    n = len(pos)
    idx = np.arange(n, dtype=np.int64) if rows is None else np.asarray(rows, dtype=np.int64).reshape(-1)
    _check_inputs(pos, vel, form, vmax, amax, target, idx)
    m = len(idx)
    if m == 0:
        return np.zeros((0, 2)), np.zeros(0, dtype=bool)

    p = params
    speed_max = float(np.max(np.hypot(vel[:, 0], vel[:, 1]), initial=0.0))
    escape_reach = p.escape_radius_m + p.dt_s * (4.0 * float(vmax.max()) + 2.0 * speed_max)
    pairs = neighbour_pairs(pos, idx, max(p.separation_radius_m, p.alignment_radius_m,
                                          p.cohesion_radius_m, escape_reach))
    r, j = pairs.row, pairs.other
    i = idx[r]
    rel = pos[i] - pos[j]  # P_i - P_j
    d = np.hypot(rel[:, 0], rel[:, 1])
    same = form[i] == form[j]

    # Eq. 4-5: separation from every vehicle within Rs, any formation.
    sep = (d > 0.0) & (d <= p.separation_radius_m)
    f_sep, _ = _row_mean(r[sep], rel[sep] / (d[sep] ** 2)[:, None], m)
    # Eq. 8: guidance towards the current trigger point.
    f_gui = target[idx] - pos[idx]
    terms = p.w_separation * _linear_separation_factor(pairs, d, p)[:, None] * unit(f_sep) \
        + p.w_guidance * unit(f_gui)
    if p.local_interaction:
        # Eq. 9-10: alignment with same-formation vehicles in the ring Rs < d <= Ra.
        ali = same & (d > p.separation_radius_m) & (d <= p.alignment_radius_m)
        mean_v, n_ali = _row_mean(r[ali], vel[j[ali]], m)
        f_ali = np.where(n_ali[:, None] > 0, mean_v - vel[idx], 0.0)
        # Eq. 11-12: cohesion towards same-formation vehicles within Rc (own velocity subtracted).
        coh = same & (d > 0.0) & (d <= p.cohesion_radius_m)
        mean_off, n_coh = _row_mean(r[coh], -rel[coh], m)
        f_coh = np.where(n_coh[:, None] > 0, mean_off - vel[idx], 0.0)
        terms = terms + p.w_alignment * unit(f_ali) + p.w_cohesion * unit(f_coh)
    # Eq. 13: weighted, normalised, scaled to the vehicle's own Amax.
    accel = amax[idx, None] * terms / p.weight_sum
    escaped = np.zeros(m, dtype=bool)
    if p.escape:
        accel, escaped = _escape(pos, vel, vmax, amax, idx, pairs, d, accel, escape_reach, p)
    return accel, escaped


def _linear_separation_factor(pairs: NeighbourPairs, d: FloatArray, p: FcsParams) -> FloatArray:
    """a_i = clip(1 - min_j d_ij / Rs, 0, 1) over every known vehicle (Eq. 14); 1 in the ablation."""
    if not p.linear_separation:
        return np.ones(pairs.n_rows)
    return np.clip(1.0 - _row_min(pairs, d) / p.separation_radius_m, 0.0, 1.0)


def _escape(pos: FloatArray, vel: FloatArray, vmax: FloatArray, amax: FloatArray, idx: IntArray,
            pairs: NeighbourPairs, d: FloatArray, accel: FloatArray, reach_m: float,
            p: FcsParams) -> tuple[FloatArray, NDArray[np.bool_]]:
    """The escape system (Eq. 15-17): replace commands that lead into a near miss.

    Own next position by the plant model, the others' by constant velocity
    (ALGORITHM.md section 7). Only pairs within ``reach_m`` can come closer
    than Re in one tick, so only they are predicted.
    """
    near = d <= reach_m
    sub = NeighbourPairs(pairs.row[near], pairs.other[near], pairs.n_rows)
    if len(sub.row) == 0:
        return accel, np.zeros(len(idx), dtype=bool)
    own_next, _ = plant_step(pos[idx], vel[idx], accel, vmax[idx], p.dt_s)
    others_next = pos[sub.other] + vel[sub.other] * p.dt_s
    gap = own_next[sub.row] - others_next
    escaped = _row_min(sub, np.hypot(gap[:, 0], gap[:, 1])) < p.escape_radius_m
    if not escaped.any():
        return accel, escaped
    # Eq. 17: K headings at full Amax; keep the one whose predicted nearest gap is largest.
    theta = 2.0 * np.pi * np.arange(p.escape_headings) / p.escape_headings
    heading = np.stack([np.cos(theta), np.sin(theta)], axis=1)  # (K, 2)
    rows_e = np.flatnonzero(escaped)
    ve = idx[rows_e]
    cand_a = amax[ve, None, None] * heading[None]  # (E, K, 2)
    e_n, k_n = cand_a.shape[:2]
    cand_p, _ = plant_step(np.repeat(pos[ve], k_n, axis=0), np.repeat(vel[ve], k_n, axis=0),
                           cand_a.reshape(-1, 2), np.repeat(vmax[ve], k_n), p.dt_s)
    cand_p = cand_p.reshape(e_n, k_n, 2)
    # Pairs of the escaping rows, renumbered 0..E-1 so _row_min can reduce them.
    slot = np.full(pairs.n_rows, -1, dtype=np.int64)
    slot[rows_e] = np.arange(e_n)
    sel = slot[sub.row] >= 0
    esc_pairs = NeighbourPairs(slot[sub.row[sel]], sub.other[sel], e_n)
    diff = cand_p[esc_pairs.row] - others_next[sel][:, None, :]  # (Pe, K, 2)
    worst_gap = _row_min(esc_pairs, np.hypot(diff[..., 0], diff[..., 1]))  # (E, K)
    best = np.argmax(worst_gap, axis=1)  # first maximum: ties go to the smallest theta
    accel = accel.copy()
    accel[rows_e] = cand_a[np.arange(e_n), best]
    return accel, escaped
