"""Experiment 5's velocity disturbance: one definition, shared by the batch engine and the emulator."""

from __future__ import annotations

import numpy as np

from fcs_companion.core import velocity_disturbance


def test_disturbance_is_uniform_over_the_disc_of_fraction_times_vmax() -> None:
    rng = np.random.default_rng(7)
    vmax = np.full(200_000, 8.0)
    w = velocity_disturbance(rng, vmax, 0.15)
    mag = np.hypot(w[:, 0], w[:, 1])
    assert w.shape == (200_000, 2)
    assert mag.max() <= 0.15 * 8.0 + 1e-12
    assert mag.max() > 0.99 * 0.15 * 8.0
    # Uniform over the disc: a quarter of the draws lie within half the radius.
    assert abs(np.mean(mag <= 0.6) - 0.25) < 0.005
    assert np.all(np.abs(w.mean(axis=0)) < 0.01)


def test_disturbance_scales_with_each_vehicles_own_vmax_and_zero_fraction_is_zero() -> None:
    w = velocity_disturbance(np.random.default_rng(1), np.array([7.0, 10.0]), 0.1)
    assert np.hypot(*w[0]) <= 0.7 and np.hypot(*w[1]) <= 1.0
    assert np.all(velocity_disturbance(np.random.default_rng(1), np.array([7.0, 10.0]), 0.0) == 0.0)


def test_disturbance_draws_the_same_stream_whatever_the_level() -> None:
    a = np.random.default_rng(3)
    b = np.random.default_rng(3)
    velocity_disturbance(a, np.ones(5), 0.0)
    velocity_disturbance(b, np.ones(5), 0.15)
    assert a.uniform() == b.uniform()
