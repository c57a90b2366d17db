"""Property tests of the FCM core: invariants that hold for every input.

- |A_i| <= Amax_i for every row (Eq. 13 is a convex combination of unit vectors
  scaled by Amax; Eq. 17's candidates have norm Amax).
- Trigger state (laps, next index) only moves forward, lexicographically.
- Any subset of rows, in any order, is bit-identical to the all-rows result
  (the daemon's single row against the batch engine's all rows).
- Permuting the vehicles permutes the results.
- The three ablation switches do what docs/algorithm.md says.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fcs_companion.core import FcsParams, GuidePath, NeighbourList, compute_accelerations

SETTINGS = settings(max_examples=100, deadline=None)


@dataclass
class Swarm:
    pos: np.ndarray
    vel: np.ndarray
    formation: np.ndarray
    vmax: np.ndarray
    amax: np.ndarray
    target: np.ndarray

    @property
    def n(self) -> int:
        return len(self.pos)

    def args(self) -> tuple[np.ndarray, ...]:
        return self.pos, self.vel, self.formation, self.vmax, self.amax, self.target

    def permuted(self, perm: np.ndarray) -> Swarm:
        return Swarm(*(a[perm] for a in self.args()))


def _floats(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


@st.composite
def swarms(draw: st.DrawFn, max_n: int = 14) -> Swarm:
    n = draw(st.integers(1, max_n))
    # A small box makes close encounters (and escapes) common, a large one sparse swarms.
    half = draw(st.sampled_from([4.0, 15.0, 60.0, 150.0]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    pos = rng.uniform(-half, half, (n, 2))
    if n > 1 and draw(st.booleans()):
        pos[1] = pos[0]  # a coincident pair (d = 0)
    vel = rng.uniform(-10.0, 10.0, (n, 2))
    formation = rng.integers(0, draw(st.integers(1, 3)), n)
    vmax = rng.uniform(7.0, 10.0, n)
    amax = rng.uniform(7.0, 10.0, n)
    target = rng.uniform(-200.0, 200.0, (n, 2))
    target[rng.random(n) < 0.2] = np.nan  # some vehicles have finished their path
    return Swarm(pos, vel, formation, vmax, amax, target)


@st.composite
def fcs_params(draw: st.DrawFn) -> FcsParams:
    rs = draw(_floats(5.0, 80.0))
    weights = [draw(_floats(0.0, 2.0)) for _ in range(4)]
    if weights[0] + weights[1] <= 0.0:
        weights[1] = 1.0
    return FcsParams(
        separation_radius_m=rs,
        alignment_radius_m=rs + draw(_floats(0.0, 60.0)),
        cohesion_radius_m=draw(_floats(1.0, 120.0)),
        escape_radius_m=draw(_floats(0.5, 6.0)),
        w_separation=weights[0], w_guidance=weights[1], w_alignment=weights[2], w_cohesion=weights[3],
        dt_s=draw(st.sampled_from([0.05, 0.1, 0.2])),
        escape_headings=draw(st.sampled_from([8, 36, 72])),
        linear_separation=draw(st.booleans()),
        escape=draw(st.booleans()),
        local_interaction=draw(st.booleans()),
    )


def accel(swarm: Swarm, params: FcsParams, rows: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    return compute_accelerations(swarm.pos, swarm.vel, swarm.formation, swarm.vmax, swarm.amax,
                                 swarm.target, params, rows)


@SETTINGS
@given(swarm=swarms(), params=fcs_params())
def test_acceleration_never_exceeds_amax(swarm: Swarm, params: FcsParams) -> None:
    a, escaped = accel(swarm, params)
    assert a.shape == (swarm.n, 2) and escaped.shape == (swarm.n,)
    assert np.all(np.isfinite(a))
    assert np.all(np.hypot(a[:, 0], a[:, 1]) <= swarm.amax + 1e-9)


@SETTINGS
@given(swarm=swarms(), params=fcs_params(), data=st.data())
def test_rows_subset_is_bit_identical_to_all_rows(
    swarm: Swarm, params: FcsParams, data: st.DataObject
) -> None:
    full_a, full_e = accel(swarm, params)
    rows = np.array(data.draw(st.permutations(range(swarm.n))), dtype=np.int64)
    rows = rows[: data.draw(st.integers(1, swarm.n))]
    sub_a, sub_e = accel(swarm, params, rows)
    assert np.array_equal(sub_a, full_a[rows])
    assert np.array_equal(sub_e, full_e[rows])
    for r in rows[:3]:  # the daemon's case: one row on its own
        one_a, one_e = accel(swarm, params, np.array([r]))
        assert np.array_equal(one_a[0], full_a[r]) and one_e[0] == full_e[r]


@SETTINGS
@given(swarm=swarms(), params=fcs_params(), data=st.data())
def test_permuting_vehicles_permutes_results(swarm: Swarm, params: FcsParams, data: st.DataObject) -> None:
    perm = np.array(data.draw(st.permutations(range(swarm.n))), dtype=np.int64)
    a, e = accel(swarm, params)
    pa, pe = accel(swarm.permuted(perm), params)
    np.testing.assert_allclose(pa, a[perm], rtol=0.0, atol=1e-9)
    assert np.array_equal(pe, e[perm])


@SETTINGS
@given(swarm=swarms(), params=fcs_params())
def test_without_escape_nothing_is_reported_escaped(swarm: Swarm, params: FcsParams) -> None:
    _, escaped = accel(swarm, replace(params, escape=False))
    assert not escaped.any()


@SETTINGS
@given(swarm=swarms(), params=fcs_params())
def test_without_linear_separation_a_is_one(swarm: Swarm, params: FcsParams) -> None:
    p = replace(params, escape=False)
    with_ls, _ = accel(swarm, replace(p, linear_separation=True))
    without, _ = accel(swarm, replace(p, linear_separation=False))
    # hat(Fs) on its own: only the separation weight, a_i = 1, times Amax.
    sep_only = replace(p, w_separation=1.0, w_guidance=0.0, w_alignment=0.0, w_cohesion=0.0,
                       linear_separation=False)
    s_hat = accel(swarm, sep_only)[0] / swarm.amax[:, None]
    # a_i by hand (Eq. 14): nearest vehicle of any formation, brute force.
    d = np.hypot(*(swarm.pos[:, None, :] - swarm.pos[None, :, :]).transpose(2, 0, 1))
    np.fill_diagonal(d, np.inf)
    a_i = np.clip(1.0 - d.min(axis=1) / p.separation_radius_m, 0.0, 1.0)
    # Eq. 13: the two differ only in the separation term, by ws*(1 - a_i)*hat(Fs).
    expected = swarm.amax[:, None] * p.w_separation * (1.0 - a_i)[:, None] * s_hat / p.weight_sum
    np.testing.assert_allclose(without - with_ls, expected, rtol=0.0, atol=1e-9)


@SETTINGS
@given(swarm=swarms(), params=fcs_params())
def test_without_local_interaction_keeps_the_denominator(swarm: Swarm, params: FcsParams) -> None:
    p = replace(params, escape=False)
    no_li, _ = accel(swarm, replace(p, local_interaction=False))
    # The same command with wa = wc = 0 is normalised by ws + wg; the ablation keeps
    # ws + wg + wa + wc, so it is that command scaled by (ws + wg) / (ws + wg + wa + wc).
    zero_w = replace(p, w_alignment=0.0, w_cohesion=0.0)
    ref, _ = accel(swarm, zero_w)
    scale = (p.w_separation + p.w_guidance) / p.weight_sum
    np.testing.assert_allclose(no_li, ref * scale, rtol=0.0, atol=1e-9)


# --------------------------------------------------------------------------- trigger state


@st.composite
def paths(draw: st.DrawFn) -> GuidePath:
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    wp = rng.uniform(-300.0, 300.0, (draw(st.integers(2, 6)), 2))
    return GuidePath(wp, spacing_m=draw(_floats(3.0, 60.0)), loop=draw(st.booleans()))


@settings(max_examples=50, deadline=None)
@given(path=paths(), seed=st.integers(0, 2**32 - 1), rtp=_floats(5.0, 80.0), follow=st.booleans())
def test_trigger_state_only_moves_forward(path: GuidePath, seed: int, rtp: float, follow: bool) -> None:
    rng = np.random.default_rng(seed)
    m = 5
    pos = rng.uniform(-300.0, 300.0, (m, 2))
    k = rng.integers(0, path.n_points if path.loop else path.n_points + 1, m)
    laps = np.zeros(m, dtype=np.int64)
    for _ in range(150):
        k_new, laps_new = path.advance(pos, k, laps, rtp)
        assert np.all((laps_new > laps) | ((laps_new == laps) & (k_new >= k)))
        assert np.all(laps_new - laps <= 1)
        assert np.all(k_new >= 0)
        assert np.all(k_new < path.n_points if path.loop else k_new <= path.n_points)
        if not path.loop:
            assert np.all(laps_new == 0)
        k, laps = k_new, laps_new
        step = rng.normal(0.0, 8.0, (m, 2))
        if follow:  # fly towards the target (finished vehicles drift at random)
            tgt = path.target(pos, k)
            to = np.where(np.isnan(tgt), 0.0, tgt - pos)
            step += to * np.minimum(1.0, 10.0 / np.maximum(np.hypot(to[:, 0], to[:, 1]), 1e-9))[:, None]
        pos = pos + step


@settings(max_examples=60, deadline=None)
@given(path=paths(), seed=st.integers(0, 2**32 - 1), rtp=_floats(5.0, 80.0), near=st.booleans())
def test_windowed_trigger_update_equals_the_full_search(path: GuidePath, seed: int, rtp: float,
                                                        near: bool) -> None:
    """The fast window (next few points, triangle-inequality bound) gives exactly what one
    distance matrix over every usable point gives: indices, laps and targets."""
    rng = np.random.default_rng(seed)
    m = 200
    pts = path.trigger_points_ne_m
    k = rng.integers(0, path.n_points if path.loop else path.n_points + 1, m)
    # Near the path (the usual case, mostly settled by the window) or anywhere.
    around = pts[rng.integers(0, path.n_points, m)] + rng.normal(0.0, 30.0, (m, 2))
    pos = around if near else rng.uniform(-400.0, 400.0, (m, 2))
    laps = rng.integers(0, 3, m)
    paths_set = path._as_set()
    which = np.zeros(m, dtype=np.int64)
    fast = paths_set.update(which, pos, k, laps, rtp)
    full = paths_set._full_update(which, pos, k, laps, rtp)
    for got, want in zip(fast, full, strict=True):
        np.testing.assert_array_equal(got, want)


# --------------------------------------------------------------------------- Verlet list


@settings(max_examples=40, deadline=None)
@given(swarm=swarms(max_n=40), params=fcs_params(), seed=st.integers(0, 2**32 - 1),
       skin=st.sampled_from([0.5, 3.0, 10.0]), drift=st.sampled_from([0.3, 2.0, 8.0]))
def test_a_neighbour_list_kept_between_calls_changes_no_result(
        swarm: Swarm, params: FcsParams, seed: int, skin: float, drift: float) -> None:
    """A swarm that moves (with a common shift, jostling and sometimes a vehicle fewer)
    gets bit-identical accelerations with the Verlet list as without it."""
    rng = np.random.default_rng(seed)
    nlist = NeighbourList(skin)
    s = swarm
    for step in range(12):
        want = accel(s, params)
        got = compute_accelerations(*s.args(), params, neighbours=nlist)
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])
        shift = rng.normal(0.0, 5.0, 2)
        moved = s.pos + shift + rng.normal(0.0, drift, s.pos.shape)
        keep = np.arange(s.n) if step % 5 or s.n < 3 else np.arange(1, s.n)
        s = Swarm(moved[keep], s.vel[keep], s.formation[keep], s.vmax[keep], s.amax[keep], s.target[keep])
    assert nlist.builds >= 1


def test_a_neighbour_list_rebuilds_only_when_a_pair_could_be_missed() -> None:
    rng = np.random.default_rng(3)
    pos = rng.uniform(0.0, 100.0, (50, 2))
    nlist = NeighbourList(skin_m=4.0)
    nlist.pairs(pos, 20.0)
    nlist.pairs(pos + np.array([500.0, -300.0]), 20.0)  # the whole swarm moved together
    wiggle = pos.copy()
    wiggle[7] += [1.9, 0.0]  # two vehicles 3.8 m closer to each other than at the build:
    wiggle[8] -= [1.9, 0.0]  # less than 4 m of skin
    nlist.pairs(wiggle, 20.0)
    assert nlist.builds == 1
    wiggle[7] += [0.2, 0.0]  # now 4.0 m: a pair may have closed in by more than the skin
    wiggle[8] -= [0.2, 0.0]
    nlist.pairs(wiggle, 20.0)
    assert nlist.builds == 2
    nlist.pairs(wiggle, 23.9)  # a larger radius, still within the skin
    assert nlist.builds == 2
    nlist.pairs(wiggle, 24.1)  # beyond it
    assert nlist.builds == 3
    nlist.pairs(wiggle[:-1], 24.1)  # a vehicle fewer
    assert nlist.builds == 4
    with pytest.raises(ValueError, match="skin_m"):
        NeighbourList(0.0)


def test_a_neighbour_list_never_misses_two_vehicles_closing_in() -> None:
    """Two vehicles beyond the list's radius at the build fly at each other until they are
    within the radius: the list must have been rebuilt to hold them."""
    radius, skin = 20.0, 4.0
    pos = np.array([[0.0, 0.0], [radius + skin + 0.5, 0.0], [0.0, 50.0], [30.0, 60.0]])
    nlist = NeighbourList(skin)
    nlist.pairs(pos, radius)
    half = (skin + 0.5) / 2.0 + 0.01  # each moves this far: the gap closes to radius - 0.02
    pos[0, 0] += half
    pos[1, 0] -= half
    pairs = nlist.pairs(pos, radius)
    listed = set(zip(pairs.row.tolist(), pairs.other.tolist(), strict=True))
    assert {(0, 1), (1, 0)} <= listed


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 300), radius=st.floats(1.0, 80.0))
def test_brute_force_pairs_equal_the_tree_pairs(seed: int, n: int, radius: float) -> None:
    """Few rows are tested against every vehicle instead of two k-d trees: same pairs within the radius."""
    from fcs_companion.core import neighbours

    rng = np.random.default_rng(seed)
    pos = rng.uniform(-100.0, 100.0, (n, 2))
    pos[rng.integers(n)] = pos[0]  # coincident vehicles too
    rows = rng.choice(n, size=min(n, 3), replace=False).astype(np.int64)
    brute = neighbours._brute_force(pos, rows, radius * (1.0 + 1e-9) + 1e-9)
    limit = neighbours._BRUTE_FORCE_PAIRS
    try:
        neighbours._BRUTE_FORCE_PAIRS = 0
        tree = neighbours.neighbour_pairs(pos, rows, radius)
    finally:
        neighbours._BRUTE_FORCE_PAIRS = limit

    def within(p: neighbours.NeighbourPairs) -> list[tuple[int, int]]:
        d = pos[rows[p.row]] - pos[p.other]
        keep = np.hypot(d[:, 0], d[:, 1]) <= radius
        return list(zip(p.row[keep].tolist(), p.other[keep].tolist(), strict=True))

    assert within(brute) == within(tree)
    assert np.all(np.diff(brute.row) >= 0) and brute.n_rows == len(rows)


def _every_pair(seg, d2, within_m, vel, speed, idx, horizon_s):  # type: ignore[no-untyped-def]
    return seg.pairs


def _every_entry(low, stray, known, slot, done):  # type: ignore[no-untyped-def]
    pairs, headings = np.meshgrid(np.arange(len(low)), np.arange(stray.shape[1]), indexing="ij")
    return pairs.ravel(), headings.ravel()


@settings(max_examples=150, deadline=None)
@given(swarm=swarms(max_n=30), params=fcs_params(), steps=st.sampled_from([1, 3, 10]),
       slow=st.booleans())
def test_the_escape_filters_change_no_result(swarm: Swarm, params: FcsParams, steps: int, slow: bool) -> None:
    """The escape's pair filters only skip work whose answer is known: predicting every pair
    within the search radius, and every candidate heading's gap to each of them, gives the
    same accelerations, bit for bit. Velocities up to
    14 m/s against Vmax 7-10 put some vehicles outside their Vmax disc; ``slow`` keeps
    them inside, flying together (the tightest bounds)."""
    from fcs_companion.core import fcm

    params = replace(params, escape=True, escape_horizon_s=steps * params.dt_s)
    if slow:
        swarm = Swarm(swarm.pos, 0.2 * swarm.vel + np.array([5.0, 0.0]), swarm.formation, swarm.vmax,
                      swarm.amax, swarm.target)
    want = accel(swarm, params)
    with pytest.MonkeyPatch.context() as m:
        m.setattr(fcm, "_could_reach", _every_pair)
        m.setattr(fcm, "_segment_closest", lambda rn, re, cn, ce, t0, t1: np.zeros_like(rn))
        m.setattr(fcm, "_uncertain_entries", _every_entry)
        unfiltered = accel(swarm, params)
    np.testing.assert_array_equal(want[0], unfiltered[0])
    np.testing.assert_array_equal(want[1], unfiltered[1])


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 20), steps=st.integers(1, 12))
def test_the_rollout_is_the_plant_stepped_bit_for_bit(seed: int, n: int, steps: int) -> None:
    """plant_rollout is plant_step applied tick after tick, inside and outside the Vmax disc."""
    from fcs_companion.core.plant import plant_rollout, plant_step

    rng = np.random.default_rng(seed)
    pos, vel = rng.uniform(-50.0, 50.0, (n, 2)), rng.uniform(-12.0, 12.0, (n, 2))
    accel_cmd, vmax = rng.uniform(-10.0, 10.0, (n, 2)), rng.uniform(7.0, 10.0, n)
    vel[: n // 3] = 0.0
    got = plant_rollout(pos, vel, accel_cmd, vmax, 0.1, steps)
    for k in range(steps):
        pos, vel = plant_step(pos, vel, accel_cmd, vmax, 0.1)
        np.testing.assert_array_equal(got[:, k], pos)


def test_a_neighbour_list_knows_when_no_pair_mixes_two_groups() -> None:
    """Two clusters far apart: no listed pair joins them, until a regrouping (a split or a
    merge) puts one vehicle of a cluster into the other's group."""
    pos = np.array([[0.0, 0.0], [5.0, 0.0], [500.0, 0.0], [505.0, 0.0]])
    nlist = NeighbourList(skin_m=2.0)
    assert nlist.within_groups(np.array([0, 0, 1, 1]))  # nothing listed yet
    nlist.pairs(pos, 20.0)
    assert nlist.within_groups(np.array([0, 0, 1, 1]))
    assert not nlist.within_groups(np.array([0, 1, 1, 1]))
    assert nlist.within_groups(np.array([3, 3, 1, 1]))
