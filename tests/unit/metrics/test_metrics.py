"""Table 2 metrics (sitl_harness.metrics) on small hand-built trajectories.

Every expected value is worked by hand in the comment next to it.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from sitl_harness.metrics import (
    GLOSSARY,
    SERIES_KEYS,
    Metrics,
    MetricsAccumulator,
    aesr,
    art_s_per_km,
    compute_metrics,
    contact_pairs,
    escape_phase_histogram,
    format_value,
    glossary_lines,
    nearest_distances,
)

DT = 0.1
RE = 3.0


def on_north_axis(*north_m: float) -> np.ndarray:
    """Positions (N, 2) on the north axis, east = 0."""
    return np.column_stack([np.asarray(north_m, dtype=float), np.zeros(len(north_m))])


def still(n: int) -> np.ndarray:
    return np.zeros((n, 2))


def tick(
    acc: MetricsAccumulator,
    pos: np.ndarray,
    *,
    t_s: float = 0.0,
    vel: np.ndarray | None = None,
    prev: np.ndarray | None = None,
    vmax: float | np.ndarray = 10.0,
    amax: float | np.ndarray = 10.0,
    radius: float | np.ndarray = 1.0,
    active: np.ndarray | None = None,
    in_window: bool = True,
    escaped: np.ndarray | None = None,
) -> None:
    n = len(pos)
    vel = still(n) if vel is None else vel
    prev = vel if prev is None else prev
    acc.add_tick(t_s, pos, vel, prev, vmax, amax, radius, active, in_window, escaped)


# --------------------------------------------------------------------------- nearest distances


def test_nearest_distances_three_on_a_line() -> None:
    # North 0, 3, 10: vehicle 0's nearest is 1 (3 m), 1's is 0 (3 m; 7 m to 2), 2's is 1 (7 m).
    md, nearest = nearest_distances(on_north_axis(0.0, 3.0, 10.0))
    np.testing.assert_array_equal(md, [3.0, 3.0, 7.0])
    np.testing.assert_array_equal(nearest, [1, 0, 1])
    assert nearest.dtype == np.int64


def test_nearest_distances_single_vehicle_is_inf() -> None:
    md, nearest = nearest_distances(on_north_axis(5.0))
    assert md.tolist() == [math.inf]
    assert nearest.tolist() == [-1]


def test_nearest_distances_inactive_rows_are_nan_and_not_neighbours() -> None:
    # Vehicle 1 (inactive, even at nan) would be everyone's nearest; without it 0 and 2 are 10 m apart.
    pos = np.array([[0.0, 0.0], [np.nan, np.nan], [10.0, 0.0]])
    md, nearest = nearest_distances(pos, active=np.array([True, False, True]))
    assert md[0] == 10.0 and md[2] == 10.0 and math.isnan(md[1])
    assert nearest.tolist() == [2, -1, 0]
    # One active vehicle left: inf for it, nan for the others.
    md, nearest = nearest_distances(pos, active=np.array([True, False, False]))
    assert md[0] == math.inf and np.isnan(md[1:]).all()
    assert nearest.tolist() == [-1, -1, -1]


def test_nearest_distances_empty_and_coincident() -> None:
    md, nearest = nearest_distances(np.zeros((0, 2)))
    assert md.shape == (0,) and nearest.shape == (0,)
    # Vehicles 0 and 1 at the same point: each other's nearest at 0 m, never themselves.
    md, nearest = nearest_distances(np.array([[0.0, 0.0], [0.0, 0.0], [5.0, 0.0]]))
    np.testing.assert_array_equal(md, [0.0, 0.0, 5.0])
    assert nearest[0] == 1 and nearest[1] == 0


def test_nearest_distances_matches_dense_brute_force() -> None:
    rng = np.random.default_rng(20250611)
    pos = rng.uniform(-100.0, 100.0, size=(200, 2))
    active = rng.random(200) < 0.8
    for mask in (None, active):
        md, nearest = nearest_distances(pos, active=mask)
        rows = np.arange(200) if mask is None else np.flatnonzero(mask)
        d = np.linalg.norm(pos[rows, None, :] - pos[None, rows, :], axis=2)
        np.fill_diagonal(d, np.inf)
        np.testing.assert_allclose(md[rows], d.min(axis=1), rtol=1e-12)
        np.testing.assert_array_equal(nearest[rows], rows[d.argmin(axis=1)])
        if mask is not None:
            assert np.isnan(md[~mask]).all() and (nearest[~mask] == -1).all()


# --------------------------------------------------------------------------- contacts


def test_contact_pairs_strict_and_non_uniform() -> None:
    # R = 1, 0.5, 3 at north 0, 1.6, -1.8:
    #   (0,1): 1.6 >= 1 + 0.5 -> no;  (0,2): 1.8 < 1 + 3 -> yes;  (1,2): 3.4 < 0.5 + 3 -> yes.
    # Keys i*N + j with N = 3: (0,2) -> 2, (1,2) -> 5.
    keys = contact_pairs(on_north_axis(0.0, 1.6, -1.8), np.array([1.0, 0.5, 3.0]))
    assert keys.dtype == np.int64
    assert keys.tolist() == [2, 5]
    # Exactly touching (d = R_i + R_j = 2) is not contact.
    assert contact_pairs(on_north_axis(0.0, 2.0), 1.0).tolist() == []
    # Inactive vehicles make no contacts.
    assert contact_pairs(on_north_axis(0.0, 1.6, -1.8), np.array([1.0, 0.5, 3.0]),
                         active=np.array([True, True, False])).tolist() == []


@settings(max_examples=40, deadline=None)
@given(
    pos=arrays(np.float64, st.tuples(st.integers(0, 12), st.just(2)),
               elements=st.floats(-5.0, 5.0, allow_nan=False).map(lambda x: round(x, 1))),
    data=st.data(),
)
def test_contact_pairs_matches_brute_force(pos: np.ndarray, data: st.DataObject) -> None:
    n = len(pos)
    radius = np.asarray(data.draw(st.lists(st.sampled_from([0.0, 0.5, 1.0, 1.5]), min_size=n, max_size=n)))
    keys = contact_pairs(pos, radius)
    expected = [i * n + j for i in range(n) for j in range(i + 1, n)
                if np.hypot(*(pos[i] - pos[j])) < radius[i] + radius[j]]
    assert keys.tolist() == expected


# --------------------------------------------------------------------------- per-(i, t) metrics


def test_amd_three_on_a_line_with_series() -> None:
    acc = MetricsAccumulator(3, RE, DT)
    # Tick 1: north 0, 3, 10 -> MD 3, 3, 7 (sum 13, AMD(t) = 13/3).
    tick(acc, on_north_axis(0.0, 3.0, 10.0), t_s=0.0)
    # Tick 2: north 0, 4, 6  -> MD 4, 2, 2 (sum 8, AMD(t) = 8/3).
    tick(acc, on_north_axis(0.0, 4.0, 6.0), t_s=0.1)
    m = acc.result()
    # AMD = (13 + 8) / 6 samples = 3.5.
    assert pytest.approx(3.5) == m.AMD
    assert m.samples == 6
    assert m.series["AMD"] == pytest.approx([13 / 3, 8 / 3])
    assert m.series["t_s"] == [0.0, 0.1]


def test_avir_uses_one_minus_speed_ratio() -> None:
    acc = MetricsAccumulator(2, RE, DT)
    # |V| = 5 of Vmax 10 -> VIR 0.5; |V| = 8 of Vmax 8 -> VIR 0.  AVIR = 0.25.
    vel = np.array([[3.0, 4.0], [0.0, 8.0]])
    tick(acc, on_north_axis(0.0, 50.0), vel=vel, vmax=np.array([10.0, 8.0]))
    assert pytest.approx(0.25) == acc.result().AVIR


def test_avcr_with_and_without_v0() -> None:
    # Amax*dt = 5*0.1 = 0.5 and 10*0.1 = 1.0.
    # Tick 0 from V(-1) = 0: |dV| = |(0.3, 0.4)| = 0.5 -> VCR 1;  |(0.5, 0)| = 0.5 -> VCR 0.5.
    # Tick 1 holds the velocity: VCR 0, 0.  AVCR = (1 + 0.5 + 0 + 0) / 4 = 0.375.
    v = np.array([[0.3, 0.4], [0.5, 0.0]])
    vel = np.stack([v, v])
    pos = np.stack([on_north_axis(0.0, 50.0)] * 2)
    common: dict[str, Any] = dict(
        vmax=10.0, amax=np.array([5.0, 10.0]), radius=1.0, escape_radius_m=RE, dt_s=DT,
        window=np.array([True, True]),
    )
    m = compute_metrics(np.array([0.0, 0.1]), pos, vel, v0=np.zeros((2, 2)), **common)
    assert pytest.approx(0.375) == m.AVCR
    assert m.series["AVCR"] == pytest.approx([0.75, 0.0])
    # Without v0 the first tick's previous velocity is vel[0]: every VCR is 0.
    m = compute_metrics(np.array([0.0, 0.1]), pos, vel, **common)
    assert m.AVCR == 0.0


def test_awr_counts_md_exactly_re_as_within() -> None:
    acc = MetricsAccumulator(4, RE, DT)
    # Pairs 3.0 m apart (MD = Re exactly: within) and 3.5 m apart (not). AWR = 2/4.
    tick(acc, on_north_axis(0.0, 3.0, 20.0, 23.5))
    m = acc.result()
    assert m.AWR == 0.5
    assert m.series["AWR"] == [0.5]


def test_acr_strictly_below_radii_sum_with_non_uniform_radii() -> None:
    acc = MetricsAccumulator(4, RE, DT)
    # R = 1, 0.5, 2, 1.  Pair (0,1) at 1.5 m = R0 + R1 exactly -> not in collision;
    # pair (2,3) at 2.9 m < R2 + R3 = 3 -> both in collision.  ACR = 2/4.
    # Every MD <= 3 -> AWR = 1, so AESR = 1 - 0.5/1 = 0.5.
    tick(acc, on_north_axis(0.0, 1.5, 10.0, 12.9), radius=np.array([1.0, 0.5, 2.0, 1.0]))
    m = acc.result()
    assert m.ACR == 0.5
    assert m.AWR == 1.0
    assert pytest.approx(0.5) == m.AESR
    assert m.collisions == 1  # only the pair (2,3) is in contact


def test_acr_uses_the_closest_vehicle() -> None:
    acc = MetricsAccumulator(3, RE, DT)
    # R = 1, 0.5, 3 at north 0, 1.6, -1.8 (see test_contact_pairs_strict_and_non_uniform).
    # Vehicle 0: closest is 1 at 1.6 >= 1.5 -> not in collision (though it touches 2).
    # Vehicle 1: closest is 0 at 1.6 -> not.  Vehicle 2: closest is 0 at 1.8 < 4 -> yes.  ACR = 1/3.
    # Contact events come from all pairs: (0,2) and (1,2) -> 2 collisions.
    tick(acc, on_north_axis(0.0, 1.6, -1.8), radius=np.array([1.0, 0.5, 3.0]))
    m = acc.result()
    assert pytest.approx(1 / 3) == m.ACR
    assert m.collisions == 2


def test_aesr_definition() -> None:
    # AWR = 0 -> 1 (Decision); otherwise 1 - ACR/AWR = 1 - 0.001/0.004 = 0.75.
    assert aesr(0.0, 0.0) == 1.0
    assert aesr(0.001, 0.004) == pytest.approx(0.75)
    acc = MetricsAccumulator(2, RE, DT)
    tick(acc, on_north_axis(0.0, 50.0))  # 50 m apart: AWR = ACR = 0
    m = acc.result()
    assert (m.AWR, m.ACR, m.AESR) == (0.0, 0.0, 1.0)


# --------------------------------------------------------------------------- events


def _fly_pair(separations_m: list[float], in_window: bool = True) -> int:
    acc = MetricsAccumulator(2, RE, DT)
    for k, d in enumerate(separations_m):
        tick(acc, on_north_axis(0.0, d), t_s=k * DT, radius=1.0, in_window=in_window)
    return acc.result().collisions


def test_collision_in_contact_for_five_ticks_counts_once() -> None:
    # R = 1 each: contact below 2 m.  In contact on ticks 1..5 -> one event.
    assert _fly_pair([5.0, 1.0, 1.0, 1.0, 1.0, 1.0, 5.0]) == 1
    # Counted whether or not the ticks are in the analysed window.
    assert _fly_pair([5.0, 1.0, 1.0, 1.0, 1.0, 1.0, 5.0], in_window=False) == 1


def test_collision_separate_and_reenter_counts_twice() -> None:
    # Contact, contact, apart, contact -> two events (the first tick already counts as entering).
    assert _fly_pair([1.0, 1.0, 5.0, 1.0]) == 2


def test_two_simultaneous_pairs_count_two() -> None:
    acc = MetricsAccumulator(4, RE, DT)
    # Pairs (0,1) and (2,3) 1 m apart, the pairs 50 m from each other: two events.
    tick(acc, on_north_axis(0.0, 1.0, 50.0, 51.0))
    # Next tick (0,1) stays in contact, (2,3) separates, (1,2) stays apart: no new event.
    tick(acc, on_north_axis(0.0, 1.0, 50.0, 55.0))
    # Then (2,3) re-enters while (0,1) is still touching: one more.
    tick(acc, on_north_axis(0.0, 1.0, 50.0, 51.0))
    assert acc.result().collisions == 3


def test_inactive_vehicles_are_ignored() -> None:
    acc = MetricsAccumulator(3, RE, DT)
    # Vehicle 2 is inactive, 0.5 m from vehicle 0, with a nan velocity and Vmax:
    # it is nobody's nearest, makes no contact and is no sample.
    # Vehicles 0 and 1 are 10 m apart and still: MD 10, 10; VIR 1, 1.
    pos = on_north_axis(0.0, 10.0, 0.5)
    vel = np.array([[0.0, 0.0], [0.0, 0.0], [np.nan, np.nan]])
    vmax = np.array([10.0, 10.0, np.nan])
    active = np.array([True, True, False])
    for _ in range(3):
        tick(acc, pos, vel=vel, vmax=vmax, active=active)
    m = acc.result()
    assert m.samples == 6
    assert m.AMD == 10.0
    assert m.AVIR == 1.0
    assert (m.AWR, m.ACR, m.collisions) == (0.0, 0.0, 0)


def test_ticks_outside_the_window_are_excluded() -> None:
    acc = MetricsAccumulator(2, RE, DT)
    # Out of window: 1 m apart, flying at Vmax (would give MD 1, VIR 0, AWR 1, ACR 1).
    tick(acc, on_north_axis(0.0, 1.0), t_s=0.0, vel=np.array([[10.0, 0.0], [10.0, 0.0]]), in_window=False)
    # In window: 20 m apart and still -> MD 20, VIR 1, AWR 0, ACR 0.
    tick(acc, on_north_axis(0.0, 20.0), t_s=0.1, in_window=True)
    m = acc.result()
    assert m.samples == 2
    assert (m.AMD, m.AVIR, m.AWR, m.ACR) == (20.0, 1.0, 0.0, 0.0)
    assert m.collisions == 1  # the out-of-window contact is still an event
    assert m.series["t_s"] == [0.1]


def test_empty_window_gives_nan_means() -> None:
    acc = MetricsAccumulator(2, RE, DT)
    tick(acc, on_north_axis(0.0, 1.0), in_window=False)
    m = acc.result()
    assert m.samples == 0
    assert all(math.isnan(x) for x in (m.AMD, m.AVIR, m.AVCR, m.AWR, m.ACR, m.AESR))


def test_escapes_counted_with_times_and_phase_histogram() -> None:
    acc = MetricsAccumulator(3, RE, DT)
    far = on_north_axis(0.0, 50.0, 100.0)
    # t = 1.5: vehicles 0 and 2 escape; t = 2.5: vehicle 1; t = 9.99 and 12.0: one each,
    # the last one outside the window.  5 escapes.
    tick(acc, far, t_s=1.5, escaped=np.array([True, False, True]))
    tick(acc, far, t_s=2.0, escaped=np.array([False, False, False]))
    tick(acc, far, t_s=2.5, escaped=np.array([0, 1, 0]))
    tick(acc, far, t_s=9.99, escaped=np.array([0, 0, 1]))
    tick(acc, far, t_s=12.0, escaped=np.array([1, 0, 0]), in_window=False)
    m = acc.result()
    assert m.escapes == 5
    assert m.escape_times_s == [1.5, 1.5, 2.5, 9.99, 12.0]
    # Run time 10 s, 10 phase bins of 0.1: phases 0.15, 0.15 -> bin 1; 0.25 -> bin 2;
    # 0.999 -> bin 9; 1.2 is clipped into the last bin -> bin 9 holds 2.
    counts, edges = escape_phase_histogram(m.escape_times_s, run_time_s=10.0, bins=10)
    assert counts.tolist() == [0, 2, 1, 0, 0, 0, 0, 0, 0, 2]
    np.testing.assert_allclose(edges, np.linspace(0.0, 1.0, 11))
    with pytest.raises(ValueError):
        escape_phase_histogram([1.0], run_time_s=0.0)


def test_escapes_not_measured_are_none_never_zero() -> None:
    far = on_north_axis(0.0, 50.0)
    # No tick at all, or one tick that came without its escape events: no count.
    assert MetricsAccumulator(2, RE, DT).result().escapes is None
    acc = MetricsAccumulator(2, RE, DT)
    tick(acc, far, escaped=np.array([1, 0]))
    tick(acc, far)  # not measured this tick
    tick(acc, far, escaped=np.array([0, 1]))
    m = acc.result()
    assert m.escapes is None and m.as_dict()["escapes"] is None
    json.dumps(m.as_dict())
    # Measured on every tick, nothing fired: a real 0.
    acc = MetricsAccumulator(2, RE, DT)
    tick(acc, far, escaped=np.zeros(2, dtype=bool))
    assert acc.result().escapes == 0


# --------------------------------------------------------------------------- ART and result


def test_art_mean_over_finished_formations() -> None:
    # "a": 140 s over 1 km -> 140 s/km;  "b": 90 s over 500 m -> 180 s/km;  "c" did not finish.
    # ART = (140 + 180) / 2 = 160.
    run = {"a": 140.0, "b": 90.0, "c": math.nan}
    length = {"a": 1000.0, "b": 500.0, "c": 800.0}
    assert art_s_per_km(run, length) == pytest.approx(160.0)
    assert math.isnan(art_s_per_km({"c": math.nan}, length))
    assert math.isnan(art_s_per_km(None, None))
    with pytest.raises(ValueError):
        art_s_per_km({"d": 10.0}, length)
    acc = MetricsAccumulator(2, RE, DT)
    tick(acc, on_north_axis(0.0, 50.0))
    m = acc.result(run_time_s=run, path_length_m=length, max_path_deviation_m=4.5)
    assert m.ART_s_per_km == pytest.approx(160.0)
    assert m.max_path_deviation_m == 4.5


def test_as_dict_and_series_lengths() -> None:
    n_ticks, n = 5, 3
    rng = np.random.default_rng(7)
    pos = rng.uniform(0.0, 30.0, size=(n_ticks, n, 2))
    vel = rng.uniform(-5.0, 5.0, size=(n_ticks, n, 2))
    window = np.array([False, False, True, True, True])
    m = compute_metrics(np.arange(n_ticks) * DT, pos, vel, np.full(n, 10.0), 8.0, np.ones(n), RE, DT, window)
    assert m.samples == 3 * n
    series = m.series_dict()
    assert tuple(series) == SERIES_KEYS
    assert all(len(v) == 3 for v in series.values())
    assert series["t_s"] == pytest.approx([0.2, 0.3, 0.4])
    d = m.as_dict()
    assert set(d) == {"AMD", "AVIR", "AVCR", "AWR", "ACR", "AESR", "ART_s_per_km", "collisions",
                      "escapes", "max_path_deviation_m", "samples"}
    assert type(d["collisions"]) is int and type(d["AMD"]) is float
    json.dumps(d)
    json.dumps(series)
    # keep_series=False keeps no curves but the same scalars.
    m2 = compute_metrics(np.arange(n_ticks) * DT, pos, vel, np.full(n, 10.0), 8.0, np.ones(n), RE, DT,
                         window, keep_series=False)
    assert all(v == [] for v in m2.series_dict().values())
    np.testing.assert_equal(m2.as_dict(), d)


def test_compute_metrics_equals_accumulator() -> None:
    # The whole-trajectory helper is the accumulator fed tick by tick (incl. (T, N) Vmax and escapes).
    n_ticks, n = 6, 4
    rng = np.random.default_rng(11)
    pos = rng.uniform(0.0, 8.0, size=(n_ticks, n, 2))
    vel = rng.uniform(-5.0, 5.0, size=(n_ticks, n, 2))
    vmax = rng.uniform(7.0, 10.0, size=(n_ticks, n))
    active = rng.random((n_ticks, n)) < 0.8
    escaped = rng.random((n_ticks, n)) < 0.3
    window = np.array([False, True, True, True, True, False])
    t = np.arange(n_ticks) * DT
    v0 = np.zeros((n, 2))
    m = compute_metrics(t, pos, vel, vmax, 9.0, 1.0, RE, DT, window, active=active, escaped=escaped, v0=v0)
    acc = MetricsAccumulator(n, RE, DT)
    prev = v0
    for k in range(n_ticks):
        acc.add_tick(t[k], pos[k], vel[k], prev, vmax[k], 9.0, 1.0, active[k], bool(window[k]), escaped[k])
        prev = vel[k]
    got = acc.result()
    np.testing.assert_equal(got.as_dict(), m.as_dict())  # assert_equal treats nan == nan
    assert got.series == m.series and got.escape_times_s == m.escape_times_s
    assert m.escapes == int(escaped.sum())
    assert m.samples == int(active[window].sum())


@pytest.mark.parametrize("within_m", [0.0, 0.5, 3.0, 8.0, 1e4])
def test_nearest_search_radius_is_only_a_speed_hint(within_m: float) -> None:
    """The accumulator first looks for nearest neighbours among the pairs closer than a
    hint (last tick's 95th percentile); whatever the hint, MD and the nearest vehicle
    are those of the dense brute force."""
    from scipy.spatial import cKDTree

    from sitl_harness.metrics import _close_pairs, _nearest_in_tree

    rng = np.random.default_rng(7)
    pos = np.concatenate([rng.uniform(0.0, 40.0, (150, 2)), rng.uniform(500.0, 900.0, (30, 2))])
    rows = np.flatnonzero(rng.random(len(pos)) < 0.9)
    tree = cKDTree(pos[rows])
    md, nearest = _nearest_in_tree(tree, pos, rows, len(pos), _close_pairs(tree, pos[rows], within_m))
    d = np.linalg.norm(pos[rows, None, :] - pos[None, rows, :], axis=2)
    np.fill_diagonal(d, np.inf)
    np.testing.assert_allclose(md[rows], d.min(axis=1), rtol=1e-12)
    np.testing.assert_array_equal(nearest[rows], rows[d.argmin(axis=1)])


@pytest.mark.parametrize("seed", range(6))
def test_scoring_from_the_exact_cut_is_the_tree_scoring_bit_for_bit(seed: int) -> None:
    """The batch engine hands the accumulator its exact cut of the neighbour pairs instead of
    a k-d tree: MD, contacts, collisions and every mean come out the same bit for bit, with
    touching and coincident vehicles, non-uniform radii, inactive rows, a vehicle with no pair
    in the cut (the tree's k-nearest query) and ticks outside the window."""
    from fcs_companion.core import NeighbourList

    rng = np.random.default_rng(seed)
    n = 120
    pos = np.concatenate([rng.uniform(0.0, 30.0, (n - 2, 2)), [[400.0, 400.0], [2000.0, 0.0]]])
    pos[1] = pos[0]  # coincident
    pos[3] = pos[2] + [0.9, 0.0]  # in contact
    radius = rng.uniform(0.3, 1.2, n)
    with_cut, plain = MetricsAccumulator(n, RE, DT), MetricsAccumulator(n, RE, DT)
    nlist = NeighbourList(skin_m=2.0)
    prev = vel = rng.normal(0.0, 3.0, (n, 2))
    for k in range(12):
        active = rng.random(n) < 0.95
        active[[0, 1, 2, 3, n - 1]] = True
        cut = nlist.within(pos[active], 60.0 if k != 5 else 1.0)  # too short a cut is not used
        args = (k * DT, pos, vel, prev, 9.0, 4.0, radius, active, k % 4 != 1, active)
        with_cut.add_tick(*args, cut=cut)
        plain.add_tick(*args)
        prev, vel = vel, vel + rng.normal(0.0, 0.5, (n, 2))
        pos = pos + vel * DT
    a, b = with_cut.result(), plain.result()
    assert a.as_dict() == b.as_dict() and a.series == b.series
    assert a.collisions >= 1 and a.samples > 0


# --------------------------------------------------------------------------- glossary and formatting


@pytest.mark.parametrize(("value", "decimals", "text"), [
    (12.345, 2, "12.35"),
    (0.5, 4, "0.5000"),
    (0.0, 5, "0.00000"),
    (-0.0, 2, "0.00"),
    (-0.00001, 1, "-1.00e-05"),  # a real value, not rounding: kept with its sign
    (0.00012, 5, "1.20e-04"),  # ACR of a rare contact: 0.00012 would read as a rounded 0.0001
    (0.000999, 4, "9.99e-04"),
    (0.001, 4, "0.0010"),
    (0.004, 2, "4.00e-03"),  # fixed decimals would print 0.00
    (1e-17, 4, "0.0000"),  # floating-point rounding of a zero
    (-9.78e-18, 4, "0.0000"),
    (float("nan"), 2, "nan"),
    (float("inf"), 2, "inf"),
])
def test_format_value(value: float, decimals: int, text: str) -> None:
    assert format_value(value, decimals) == text


def test_glossary_covers_every_reported_metric_once() -> None:
    keys = [d.key for d in GLOSSARY]
    reported = set(Metrics(*([0.0] * 7), 0, 0, 0.0, 0).as_dict()) - {"samples"}
    assert sorted(keys) == sorted(reported)
    for d in GLOSSARY:
        assert d.meaning and d.unit and d.decimals >= 0
        assert "|" not in d.meaning + d.unit  # they go into Markdown tables
    lines = glossary_lines()
    assert len(lines) == len(GLOSSARY)
    assert lines[0].startswith("AMD ") and "average minimum distance" in lines[0] and lines[0].endswith("[m]")


def test_readme_spells_out_every_metric_as_the_glossary_does() -> None:
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[3] / "README.md").read_text(encoding="utf-8")
    for d in GLOSSARY:
        assert f"| {d.name} | {d.meaning} | {d.unit} |" in readme, d.name
