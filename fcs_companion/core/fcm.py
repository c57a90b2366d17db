"""The formation control module: Eq. 4-17 of the paper, on (N, 2) arrays.

One function, :func:`compute_accelerations`, turns the previous tick's states
of every known vehicle into the commanded horizontal accelerations of the
requested rows. The daemon asks for its own row (its peer table holds the
others); the batch engine asks for all rows. Both get the same numbers because
every per-row reduction runs over neighbours in the same canonical order
(:mod:`fcs_companion.core.neighbours`).

The pair arithmetic works on separate north and east 1-D arrays and on squared
distances: gathers from 1-D arrays are several times faster than from (N, 2)
arrays, and no per-pair square root is needed (Eq. 14 only takes the minimum).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fcs_companion.core.neighbours import NeighbourList, NeighbourPairs, exact_pairs, neighbour_pairs
from fcs_companion.core.params import FcsParams
from fcs_companion.core.plant import plant_rollout
from fcs_companion.errors import ParameterError

__all__ = ["compute_accelerations", "search_radius_m", "unit"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

_TINY = 1e-9  # below this a force has no direction: hat(F) = 0 (docs/algorithm.md)


def unit(vec: FloatArray) -> FloatArray:
    """hat(F) = F / |F| row-wise, the zero vector where |F| <= 1e-9 or F is NaN."""
    norm = np.hypot(vec[:, 0], vec[:, 1])
    ok = norm > _TINY  # NaN compares False: no target means no guidance
    inv = np.divide(1.0, norm, out=np.zeros_like(norm), where=ok)
    return np.where(ok[:, None], vec * inv[:, None], 0.0)


class _Segments:
    """Per-row reductions over canonically sorted pairs (contiguous runs per row).

    ``np.add.reduceat`` over the runs is several times faster than a scatter
    (``np.bincount``) and, like it, adds each row's terms in pair order.
    Masked-out pairs contribute an exact 0.0, which leaves a sum unchanged.
    A mask of ``None`` means "every pair": it saves the passes of applying it.
    """

    def __init__(self, pairs: NeighbourPairs) -> None:
        self.pairs = pairs
        self.n_rows = pairs.n_rows
        self.present, self.starts = pairs.segments()
        self.counts = np.diff(np.append(self.starts, len(pairs.row)))

    def spread(self, per_row: NDArray[Any]) -> NDArray[Any]:
        """The value of each pair's row, for every pair (a repeat: cheaper than a gather)."""
        return np.repeat(per_row[self.present], self.counts)

    def mean(self, mask: NDArray[Any] | None, x: FloatArray, y: FloatArray,
             premasked: bool = False) -> tuple[FloatArray, FloatArray]:
        """Mean of (x, y) over the pairs where ``mask`` (bool, or 0.0/1.0) holds; zero vector
        and count 0 for none.

        ``premasked``: x and y are already zero outside the mask (saves two passes).
        """
        count = np.zeros(self.n_rows)
        if mask is None:
            count[self.present] = self.counts
        elif len(self.present):
            count[self.present] = np.add.reduceat(mask, self.starts, dtype=np.float64)
            if not premasked:
                x, y = x * mask, y * mask
        total = np.zeros((self.n_rows, 2))
        if len(self.present):
            total[self.present, 0] = np.add.reduceat(x, self.starts)
            total[self.present, 1] = np.add.reduceat(y, self.starts)
        mean = np.divide(total, count[:, None], out=np.zeros_like(total), where=count[:, None] > 0)
        return mean, count


def _and(a: BoolArray | None, b: BoolArray | None) -> BoolArray | None:
    """``a & b`` where ``None`` stands for all-true."""
    if a is None:
        return b
    return a if b is None else a & b


def _unless_all(mask: BoolArray) -> BoolArray | None:
    """``None`` (all-true) when every pair passes, so later steps skip applying it."""
    return None if mask.all() else mask


def _row_min(pairs: NeighbourPairs, values: FloatArray) -> FloatArray:
    """Per-row minimum over the pair axis (axis 0), +inf for rows without pairs."""
    out = np.full((pairs.n_rows, *values.shape[1:]), np.inf)
    present, starts = pairs.segments()
    if len(present):
        out[present] = np.minimum.reduceat(values, starts, axis=0)
    return out


def search_radius_m(params: FcsParams, speed_max_mps: float, vmax_max_mps: float) -> float:
    """The radius within which the FCM takes pairs: the largest interaction radius, or the
    escape horizon's reach when that is larger (docs/algorithm.md).

    Args:
        speed_max_mps: the largest |V| among the vehicles.
        vmax_max_mps: the largest Vmax among them.
    """
    p = params
    reach = p.escape_radius_m + p.escape_steps * p.dt_s * (4.0 * vmax_max_mps + 2.0 * speed_max_mps)
    return max(p.separation_radius_m, p.alignment_radius_m, p.cohesion_radius_m, reach)


def _check_inputs(arrays: dict[str, NDArray[np.generic]], n: int, rows: IntArray) -> None:
    for name, arr in arrays.items():
        shape = (n, 2) if name in ("pos_ne_m", "vel_ne_mps", "target_ne_m") else (n,)
        if arr.shape != shape:
            raise ParameterError(name, arr.shape, f"shape {shape}")
        if not np.all(np.isfinite(arr)) and name != "target_ne_m":
            raise ParameterError(name, "non-finite values", "finite numbers (filter peers before the FCM)")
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
    neighbours: NeighbourList | None = None,
) -> tuple[FloatArray, BoolArray]:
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
        neighbours: optional Verlet list that a caller computing all rows every
            tick keeps between calls, so most calls skip the tree search
            (ignored when ``rows`` is given). The results are the same with or
            without it: the pairs are cut to the exact radius here either way.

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
    full = rows is None
    idx = np.arange(n, dtype=np.int64) if rows is None else np.asarray(rows, dtype=np.int64).reshape(-1)
    _check_inputs({"pos_ne_m": pos, "vel_ne_mps": vel, "formation": form, "vmax_mps": vmax,
                   "amax_mps2": amax, "target_ne_m": target}, n, idx)
    m = len(idx)
    if m == 0:
        return np.zeros((0, 2)), np.zeros(0, dtype=bool)

    p = params
    speed = np.hypot(vel[:, 0], vel[:, 1])
    cut = search_radius_m(p, float(np.max(speed, initial=0.0)), float(vmax.max()))
    if full and neighbours is not None:
        near = neighbours.within(pos, cut)  # the caller's cut at these positions, if it made one
    else:
        near = exact_pairs(neighbour_pairs(pos, idx, cut, full=full), pos, None if full else idx, cut)
    seg, j, dn, de, d2 = _Segments(near.pairs), near.pairs.other, near.dn, near.de, near.d2
    nearest_d2 = near.nearest_d2  # +inf for rows without pairs
    closest = float(nearest_d2.min())
    # Coincident vehicles have no direction to each other; the row minima tell whether any are.
    apart = None if closest > 0.0 else d2 > 0.0
    # The masks within Rs and of the alignment ring as 0.0/1.0: multiplied and counted
    # without a cast from bool each time (the same products and counts).
    in_rs = np.less_equal(d2, p.separation_radius_m**2, out=np.empty_like(d2))

    # Eq. 4-5: separation from every vehicle within Rs, any formation. The clamp only
    # keeps 1/d^2 finite for coincident vehicles, which the mask then leaves out; it
    # changes no d^2 when none is below it.
    sep = in_rs if apart is None else in_rs * apart
    w_sep = sep / (d2 if closest >= 1e-300 else np.maximum(d2, 1e-300))
    f_sep, _ = seg.mean(sep, dn * w_sep, de * w_sep, premasked=True)
    # Eq. 14: a_i from the nearest known vehicle; pairs beyond Rs give a_i <= 0, clipped to 0.
    if p.linear_separation:
        a_lin = np.clip(1.0 - np.sqrt(nearest_d2) / p.separation_radius_m, 0.0, 1.0)
    else:
        a_lin = np.ones(m)
    # Eq. 8: guidance towards the current trigger point.
    f_gui = target.take(idx, axis=0) - pos.take(idx, axis=0)  # take: cheaper than fancy indexing
    forces = [f_sep, f_gui]
    if p.local_interaction:
        # Alignment and cohesion only count the own formation; no test when no pair mixes two.
        mixed = form.min() != form.max() and not (full and neighbours is not None
                                                   and neighbours.within_groups(form))
        same = _unless_all(seg.spread(form[idx]) == form[j]) if mixed else None
        own_v = vel.take(idx, axis=0)
        # Eq. 9-10: alignment with same-formation vehicles in the ring Rs < d <= Ra.
        # Rs <= Ra (FcsParams), so within Ra minus within Rs is 0.0 or 1.0.
        if p.alignment_radius_m >= cut:
            ring = 1.0 - in_rs
        else:
            ring = np.less_equal(d2, p.alignment_radius_m**2, out=np.empty_like(d2))
            ring -= in_rs
        ali = ring if same is None else ring * same
        vn, ve = np.ascontiguousarray(vel[:, 0]), np.ascontiguousarray(vel[:, 1])
        v_n, v_e = vn.take(j), ve.take(j)
        v_n *= ali
        v_e *= ali
        mean_v, n_ali = seg.mean(ali, v_n, v_e, premasked=True)
        f_ali = np.where(n_ali[:, None] > 0, mean_v - own_v, 0.0)
        # Eq. 11-12: cohesion towards same-formation vehicles within Rc (own velocity
        # subtracted). Every kept pair is within Rc when Rc is the search radius.
        within_rc = None if p.cohesion_radius_m >= cut else d2 <= p.cohesion_radius_m**2
        coh = _and(_and(same, apart), within_rc)
        mean_rel, n_coh = seg.mean(coh, dn, de)  # mean of P_i - P_j: negate for P_j - P_i
        f_coh = np.where(n_coh[:, None] > 0, -mean_rel - own_v, 0.0)
        forces += [f_ali, f_coh]
    # Every hat(F) in one call: unit() works row by row, so stacking changes no value.
    hats = unit(np.concatenate(forces)).reshape(len(forces), m, 2)
    terms = p.w_separation * a_lin[:, None] * hats[0] + p.w_guidance * hats[1]
    if p.local_interaction:
        terms = terms + p.w_alignment * hats[2] + p.w_cohesion * hats[3]
    # Eq. 13: weighted, normalised, scaled to the vehicle's own Amax.
    accel = amax.take(idx)[:, None] * terms / p.weight_sum
    escaped = np.zeros(m, dtype=bool)
    if p.escape:
        accel, escaped = _escape(pos, vel, speed, vmax, amax, idx, seg, d2, accel, p)
    return accel, escaped


def _escape(pos: FloatArray, vel: FloatArray, speed: FloatArray, vmax: FloatArray, amax: FloatArray,
            idx: IntArray, seg: _Segments, d2: FloatArray, accel: FloatArray,
            p: FcsParams) -> tuple[FloatArray, BoolArray]:
    """The escape system (Eq. 15-17): replace commands that lead into a near miss.

    Over the horizon H = ``p.escape_steps`` ticks, the own vehicle is predicted
    by the plant model under its constant command and the others by constant
    velocity; a row escapes when its closest predicted approach at any of those
    ticks is below Re. ``seg`` holds every pair within the FCM's search radius,
    which covers the horizon's reach (docs/algorithm.md), ``d2`` their squared
    distances and ``speed`` every vehicle's |V|.

    The replacement is the candidate heading with the widest closest predicted
    gap, plus up to ``escape_right_preference * Re`` for headings to the right
    of the own velocity (less when the closest approach is near: see
    :func:`_escape_commands`).
    """
    escaped = np.zeros(len(idx), dtype=bool)
    if len(seg.pairs.row) == 0:
        return accel, escaped
    steps = p.escape_steps
    t: FloatArray = p.dt_s * np.arange(1, steps + 1, dtype=np.float64)
    horizon = float(t[-1])
    # How far each row's prediction can stray from flying on at constant velocity, without
    # predicting it: the saturation of Eq. 2 is a projection onto the Vmax disc, so from a
    # velocity inside it k ticks of A change the velocity by at most k |A| dt, and the
    # position by at most |A| H (H + dt) / 2. From a velocity d outside the disc (a
    # disturbance, or a saturated velocity that rounding left an ulp long) the projection
    # first moves it by d, so by at most that plus 2 d H; and never by more than (Vmax + |V|) H.
    own_speed = speed[idx]
    own_vmax = vmax[idx]
    pushed = np.hypot(accel[:, 0], accel[:, 1]) * horizon * (horizon + p.dt_s) / 2.0
    outside = np.maximum(own_speed - own_vmax, 0.0)
    stray = np.minimum(pushed + 2.0 * outside * horizon, (own_vmax + own_speed) * horizon)
    # A pair can only come within Re if its straight-line relative motion does within Re +
    # stray: first a pass on distances, then the straight-line closest approach (the
    # continuous minimum is at most the ticks').
    near = _could_reach(seg, d2, p.escape_radius_m + stray, vel, speed, idx, horizon)
    if len(near.row) == 0:
        return accel, escaped
    pn, pe, vn, ve = _columns(pos, vel)
    me, other = idx.take(near.row), near.other
    straight = _segment_closest(pn.take(me) - pn.take(other), pe.take(me) - pe.take(other),
                                vn.take(me) - vn.take(other), ve.take(me) - ve.take(other), t[0], horizon)
    near = near.select(straight < p.escape_radius_m + stray.take(near.row) + 1e-6)
    if len(near.row):
        # Only rows with a pair left are predicted, through the plant tick by tick.
        first = _run_starts(near.row)  # the pairs are canonical: rows ascending
        rows = near.row[first]
        own_rows = idx[rows]
        own = plant_rollout(pos.take(own_rows, axis=0), vel.take(own_rows, axis=0), accel.take(rows, axis=0),
                            vmax.take(own_rows), p.dt_s, steps)
        slot = np.repeat(np.arange(len(rows)), np.diff(np.append(first, len(near.row))))
        own_n, own_e = np.ascontiguousarray(own[..., 0]), np.ascontiguousarray(own[..., 1])
        gap = _closest_gaps(own_n.take(slot, axis=0), own_e.take(slot, axis=0), pos, vel, t, near.other)
        escaped = _row_min(near, gap) < p.escape_radius_m
    if not escaped.any():
        return accel, escaped
    accel = accel.copy()
    accel[escaped] = _escape_commands(pos, vel, speed, vmax, amax, idx, escaped, seg, t, p)
    return accel, escaped


def _columns(pos: FloatArray, vel: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """North and east of positions and velocities as contiguous 1-D arrays: gathers from them by
    ``take`` are several times cheaper than fancy indexing of (N, 2) rows."""
    return (np.ascontiguousarray(pos[:, 0]), np.ascontiguousarray(pos[:, 1]),
            np.ascontiguousarray(vel[:, 0]), np.ascontiguousarray(vel[:, 1]))


def _strayed(path: FloatArray, start: FloatArray, vel: FloatArray, t: FloatArray) -> FloatArray:
    """How far each predicted ``path`` (2, rows, headings, ticks) strays from ``start + vel * t``,
    flying on at the row's current velocity: (rows, headings). A bound for the filters only,
    so no correctly rounded norm is needed (the filters' micrometre covers the rounding)."""
    on = path[0] - (start[:, 0, None, None] + vel[:, 0, None, None] * t)
    oe = path[1] - (start[:, 1, None, None] + vel[:, 1, None, None] * t)
    return np.sqrt((on * on + oe * oe).max(axis=2))


def _segment_closest(rel_n: FloatArray, rel_e: FloatArray, closing_n: FloatArray, closing_e: FloatArray,
                     t0: float, t1: float) -> FloatArray:
    """min over t in [t0, t1] of |rel + closing * t|, per pair (north and east components).

    A bound for the filters only, at most the minimum over the ticks in [t0, t1]."""
    tc = _closest_time(rel_n, rel_e, closing_n, closing_e, t0, t1)
    gn, ge = rel_n + closing_n * tc, rel_e + closing_e * tc
    return np.sqrt(gn * gn + ge * ge)


def _closest_time(rel_n: FloatArray, rel_e: FloatArray, closing_n: FloatArray, closing_e: FloatArray,
                  t0: float, t1: float) -> FloatArray:
    """The time in [t0, t1] at which |rel + closing * t| is smallest."""
    ww = closing_n * closing_n + closing_e * closing_e
    rw = rel_n * closing_n + rel_e * closing_e
    return np.clip(np.divide(-rw, ww, out=np.zeros_like(ww), where=ww > 0.0), t0, t1)


def _pairs_of(seg: _Segments, rows: IntArray) -> NeighbourPairs:
    """The pairs of the ascending ``rows``, cut from their runs (no pass over every pair)."""
    if len(seg.present) == 0:
        return NeighbourPairs(seg.pairs.other[:0], seg.pairs.other[:0], seg.n_rows)
    k = np.searchsorted(seg.present, rows)
    k = k[(k < len(seg.present)) & (seg.present[np.minimum(k, len(seg.present) - 1)] == rows)]
    counts = seg.counts[k]
    firsts = np.cumsum(counts) - counts
    at = np.arange(int(counts.sum())) + np.repeat(seg.starts[k] - firsts, counts)
    return NeighbourPairs(np.repeat(seg.present[k], counts), seg.pairs.other[at], seg.n_rows,
                          (seg.present[k], firsts))


def _could_reach(seg: _Segments, d2: FloatArray, within_m: FloatArray, vel: FloatArray, speed: FloatArray,
                 idx: IntArray, horizon_s: float) -> NeighbourPairs:
    """The pairs whose straight-line relative motion over the horizon can come below their
    row's ``within_m``.

    Exact, by the triangle inequality: over a horizon H the gap shrinks by at most
    |V_i - V_j| H, and |V_i - V_j| <= dev_i + dev_j with dev = |V - c| for any one
    velocity c. With c = 0 that is the two speeds; with c the middle of all velocities it
    is much less for vehicles flying together, which most neighbours do. One comparison
    of every pair with the largest such reach keeps the per-pair test to few pairs; the
    micrometres keep rounding from dropping a pair on the boundary.
    """
    empty = np.zeros(0, dtype=np.int64)
    vn, ve = vel[:, 0], vel[:, 1]  # column reductions: several times cheaper than axis=0 of (N, 2)
    dev = np.hypot(vn - 0.5 * (vn.max() + vn.min()), ve - 0.5 * (ve.max() + ve.min()))
    if not dev.max() < speed.max():
        dev = speed
    drift = dev * horizon_s
    reach = within_m + drift[idx]
    coarse = float(reach.max()) + float(drift.max()) + 2e-6
    if not coarse > 0.0:
        return NeighbourPairs(empty, empty, seg.n_rows)
    at = np.flatnonzero(d2 <= coarse * coarse)
    row, other = seg.pairs.row.take(at), seg.pairs.other.take(at)
    keep = np.flatnonzero(np.sqrt(d2.take(at)) < reach.take(row) + drift.take(other) + 2e-6)
    return NeighbourPairs(row.take(keep), other.take(keep), seg.n_rows)


_CHUNK_ELEMENTS = 1 << 15  # (pair, heading) entries x ticks per pass: 256 KB temporaries stay in cache


def _escape_commands(pos: FloatArray, vel: FloatArray, speed: FloatArray, vmax: FloatArray,
                     amax: FloatArray, idx: IntArray, escaped: BoolArray, seg: _Segments, t: FloatArray,
                     p: FcsParams) -> FloatArray:
    """Eq. 17: of K headings at full Amax, the one whose closest predicted gap is widest.

    A heading's score is its smallest predicted gap to any vehicle within the search
    radius. Only the (vehicle, heading) gaps that can be that minimum are predicted: with
    M_j the closest approach of the straight-line relative motion at the ticks and E_h how
    far heading h strays from flying on at constant velocity, heading h's gap to j lies
    within M_j +- E_h. The gaps to each row's likely nearest vehicle are predicted for every
    heading first; a (vehicle, heading) whose lower bound is not below that gap cannot be
    the heading's minimum, so leaving it out changes no score. The right-hand preference is
    added last, capped per heading by how far its command moves the vehicle by that heading's
    closest approach to the likely nearest vehicle (docs/algorithm.md, reading 5).
    """
    steps = len(t)
    rows = np.flatnonzero(escaped)
    ve = idx[rows]
    theta = 2.0 * np.pi * np.arange(p.escape_headings) / p.escape_headings
    heading = np.stack([np.cos(theta), np.sin(theta)], axis=1)  # (K, 2)
    cand_a = amax[ve, None, None] * heading[None]  # (E, K, 2)
    e_n, k_n = cand_a.shape[:2]
    cand_p = plant_rollout(np.repeat(pos[ve], k_n, axis=0), np.repeat(vel[ve], k_n, axis=0),
                           cand_a.reshape(-1, 2), np.repeat(vmax[ve], k_n), p.dt_s, steps)
    # North and east apart, (2, E, K, S): the gap arithmetic then runs on contiguous rows.
    cand = np.ascontiguousarray(np.moveaxis(cand_p.reshape(e_n, k_n, steps, 2), -1, 0))
    stray = _strayed(cand, pos[ve], vel[ve], t)  # (E, K)
    cand_n, cand_e = cand[0].reshape(e_n * k_n, steps), cand[1].reshape(e_n * k_n, steps)
    mine = _pairs_of(seg, rows)
    slot = np.searchsorted(rows, mine.row)  # each pair's escaping row, 0..E-1
    me, other = idx.take(mine.row), mine.other
    pn, pe, vn, vel_e = _columns(pos, vel)
    rn, re = pn.take(me) - pn.take(other), pe.take(me) - pe.take(other)
    cn, ce = vn.take(me) - vn.take(other), vel_e.take(me) - vel_e.take(other)
    low = _segment_closest(rn, re, cn, ce, float(t[0]), float(t[-1]))  # <= M_j
    tick = np.clip(np.rint(_closest_time(rn, re, cn, ce, float(t[0]), float(t[-1])) / p.dt_s) - 1,
                   0, steps - 1).astype(np.int64)
    hn, he = rn + cn * t[tick], re + ce * t[tick]
    high = np.sqrt(hn * hn + he * he)  # >= M_j: the straight-line gap at one tick
    nearest = _first_min(slot, high, e_n)  # each escaping row's likely nearest pair
    near_n, near_e = _gaps(cand[0], cand[1], pos, vel, t, other[nearest])
    score = _min_hypot(near_n, near_e)  # (E, K)
    entry_pair, entry_heading = _uncertain_entries(low, stray, score, slot, nearest)
    flat = score.reshape(-1)
    chunk = max(1, _CHUNK_ELEMENTS // steps)
    for a in range(0, len(entry_pair), chunk):
        at, h = entry_pair[a:a + chunk], entry_heading[a:a + chunk]
        eh = slot.take(at) * k_n + h  # rows of the (E * K, S) candidate paths: a take, not a 2-D fancy index
        gap = _closest_gaps(cand_n.take(eh, axis=0), cand_e.take(eh, axis=0), pos, vel, t, other.take(at))
        np.minimum.at(flat, eh, gap)
    if p.escape_right_preference > 0.0:
        # Two vehicles that see each other alike (head-on, equal speeds) would pick the same
        # heading, stay on a collision course and dance; preferring the right of the own
        # velocity, as pilots and sailors do, makes them pass on opposite sides.
        own_speed = speed[ve, None]
        right = np.divide(np.stack([-vel[ve, 1], vel[ve, 0]], axis=1), own_speed,
                          out=np.zeros((e_n, 2)), where=own_speed > 0)
        # The preference is capped by how far the heading's command moves the vehicle by its
        # closest approach to the nearest vehicle: when that approach is now (already within Re
        # and turning away), the headings' scores differ by millimetres, and a preference of a
        # fixed size would pick the right over away, and crowds would circle into each other.
        t_close = t[np.argmin(near_n * near_n + near_e * near_e, axis=-1)]  # (E, K)
        moved = 0.5 * amax[ve, None] * t_close * (t_close + p.dt_s)
        score = score + p.escape_right_preference * np.minimum(p.escape_radius_m, moved) * (right @ heading.T)
    best = np.argmax(score, axis=1)  # first maximum: ties go to the smallest theta
    return cand_a[np.arange(e_n), best]


def _first_min(slot: IntArray, values: FloatArray, n_slots: int) -> IntArray:
    """For each slot 0..n_slots-1 (every one has an entry; ``slot`` ascending), the index of
    its first entry with the slot's smallest value."""
    low = np.full(n_slots, np.inf)
    starts = _run_starts(slot)
    low[slot[starts]] = np.minimum.reduceat(values, starts)
    at = np.flatnonzero(values == low[slot])
    return at[_run_starts(slot[at])]


def _run_starts(sorted_keys: IntArray) -> IntArray:
    """Index of the first entry of each run of equal values in an ascending array."""
    if len(sorted_keys) == 0:
        return np.zeros(0, dtype=np.int64)
    return np.flatnonzero(np.concatenate(([True], sorted_keys[1:] != sorted_keys[:-1])))


def _closest_gaps(path_n: FloatArray, path_e: FloatArray, pos: FloatArray, vel: FloatArray, t: FloatArray,
                  others: IntArray) -> FloatArray:
    """Closest predicted gap min_k |path[i, ..., k] - (P_j + V_j t_k)|, j = others[i], over the
    ticks (last axis) of the north and east components of predicted paths (R, ..., S)."""
    return _min_hypot(*_gaps(path_n, path_e, pos, vel, t, others))


def _gaps(path_n: FloatArray, path_e: FloatArray, pos: FloatArray, vel: FloatArray, t: FloatArray,
          others: IntArray) -> tuple[FloatArray, FloatArray]:
    """North and east of path[i, ..., k] - (P_j + V_j t_k), j = others[i], for predicted paths (R, ..., S)."""
    lead = (len(others),) + (1,) * (path_n.ndim - 2) + (len(t),)
    # Gathers by take from 1-D columns: much cheaper than fancy indexing of (N, 2) rows.
    dn = path_n - (pos[:, 0].take(others)[:, None] + vel[:, 0].take(others)[:, None] * t).reshape(lead)
    de = path_e - (pos[:, 1].take(others)[:, None] + vel[:, 1].take(others)[:, None] * t).reshape(lead)
    return dn, de


def _min_hypot(dn: FloatArray, de: FloatArray) -> FloatArray:
    """``np.hypot(dn, de).min(axis=-1)``, the same bits, with hypot (slow: correctly rounded)
    taken only where it can be the minimum.

    ``dn * dn + de * de`` is within a few ulps of the true square and hypot within one ulp
    of the true norm, so an entry whose square exceeds the row's smallest by more than a
    relative 1e-12 has a larger hypot than that one; below 1e-200 (underflow) every entry
    is a candidate.
    """
    if dn.size == 0:
        return np.zeros(dn.shape[:-1])
    sq = dn * dn
    sq += de * de
    bound = np.maximum(sq.min(axis=-1, keepdims=True) * (1.0 + 1e-12), 1e-200)
    at = np.flatnonzero(sq <= bound)  # ascending, at least one entry of every row
    h = np.hypot(dn.reshape(-1)[at], de.reshape(-1)[at])
    return np.minimum.reduceat(h, _run_starts(at // dn.shape[-1])).reshape(dn.shape[:-1])


def _uncertain_entries(low: FloatArray, stray: FloatArray, known: FloatArray, slot: IntArray,
                       done: IntArray) -> tuple[IntArray, IntArray]:
    """The (pair, heading) entries whose gap may be below the row's ``known`` gap for that
    heading: the lower bound ``low - stray`` is not above it (the pairs ``done`` excluded).

    Returns the pair and heading indices of those entries, pairs ascending."""
    reach = (known + stray).max(axis=1)  # a pair farther than this is no heading's candidate
    pairs = np.flatnonzero(low < reach[slot] + 1e-6)
    if len(done):
        at_done = np.searchsorted(done, pairs)  # both ascending
        pairs = pairs[done[np.minimum(at_done, len(done) - 1)] != pairs]
    mask = low[pairs, None] - stray[slot[pairs]] < known[slot[pairs]] + 1e-6
    at, h = np.nonzero(mask)
    return pairs[at], h
