"""The companion's reference velocity V_ref (fcs_companion/core/reference.py): the plant model's
step, the applied acceleration, and when it is re-synchronised to the measured velocity."""

from __future__ import annotations

import numpy as np
import pytest

from fcs_companion.core.reference import ReferenceVelocity, resync_ticks, velocity_tracking_accel

DT = 0.1


def _step(ref: ReferenceVelocity, pos: float, vel: float, accel: float = 1.0, vmax: float = 6.0,
          resync: bool = True) -> float:
    return float(ref.step([[pos, 0.0]], [[vel, 0.0]], [[accel, 0.0]], vmax, DT, resync=resync)[0, 0])


def test_from_the_measured_velocity_then_its_own_and_saturated():
    ref = ReferenceVelocity(1, resync_ticks(DT))
    assert _step(ref, 0.0, 2.0) == pytest.approx(2.1)  # fresh: from the measured velocity
    assert _step(ref, 0.2, 1.0) == pytest.approx(2.2)  # then from itself, not from the 1.0 measured
    assert ref.applied_accel_ne_mps2[0, 0] == pytest.approx(1.0)
    assert _step(ref, 0.4, 2.0, accel=50.0) == pytest.approx(6.0)  # sat(., Vmax)
    assert ref.applied_accel_ne_mps2[0, 0] == pytest.approx(38.0)  # what the step applied, not 50
    ref.reset()
    assert _step(ref, 0.6, 3.0) == pytest.approx(3.1)  # an event: from the measured velocity again


def test_resynchronised_after_two_seconds_of_divergence_or_at_once_when_the_vehicle_stands_still():
    ticks = resync_ticks(DT)
    assert ticks == 20
    ref = ReferenceVelocity(1, ticks)
    _step(ref, 0.0, 3.0, accel=0.0)
    for k in range(ticks - 1):  # 3 m/s commanded, 0.5 flown: 2.5 m/s apart, moving
        assert _step(ref, 0.1 * (k + 1), 0.5, accel=0.0) == pytest.approx(3.0)
    assert _step(ref, 2.0, 0.5, accel=0.0) == pytest.approx(0.5) and ref.resyncs == 1
    assert _step(ref, 2.05, -1.0, accel=0.0) == pytest.approx(0.5)  # 1.5 m/s apart is no divergence
    assert _step(ref, 2.05, 0.0, accel=1.0) == pytest.approx(0.1)  # the same position: not following
    assert _step(ref, 2.05, 0.0, accel=1.0, resync=False) == pytest.approx(0.2)  # a brake never resyncs


def test_rows_and_the_velocity_loop():
    ref = ReferenceVelocity(3, 20)
    out = ref.step(np.zeros((2, 2)), [[1.0, 0.0], [0.0, 1.0]], [[1.0, 0.0], [0.0, -1.0]], [6.0, 6.0], DT,
                   rows=[0, 2])
    np.testing.assert_allclose(out, [[1.1, 0.0], [0.0, 0.9]])
    assert np.isnan(ref.vref_ne_mps[1]).all()
    np.testing.assert_allclose(velocity_tracking_accel([[1.0, 0.0]], [[0.0, 0.0]], [5.0], DT), [[5.0, 0.0]])
    np.testing.assert_allclose(velocity_tracking_accel([[0.1, 0.0]], [[0.0, 0.0]], [5.0], DT), [[1.0, 0.0]])


def _fly(ref: ReferenceVelocity, steps: int, flown: tuple[float, float], pos: list[float],
         accel: tuple[float, float] = (0.0, 0.0)) -> None:
    """``steps`` steps of a vehicle that flies ``flown`` [m/s] whatever V_ref says."""
    for _ in range(steps):
        ref.step([pos], [flown], [accel], 6.0, DT)
        pos[0] += flown[0] * DT
        pos[1] += flown[1] * DT


def test_the_cross_track_error_is_the_drift_across_vref_and_never_the_lag_along_it():
    ref = ReferenceVelocity(1, 20)
    pos = [0.0, 0.0]
    ref.step([pos], [[6.0, 0.0]], [[0.0, 0.0]], 6.0, DT)  # V_ref 6 m/s north from here on
    pos[0] += 0.6
    _fly(ref, 50, (6.0, 0.0), pos)  # flies it: no error
    assert np.array_equal(ref.cross_track_ne_m, np.zeros((1, 2)))
    # 5 m/s north (1 m/s of lag along) and 0.2 m/s east: only the east drift counts, 5 s of it.
    _fly(ref, 50, (5.0, 0.2), pos)
    np.testing.assert_allclose(ref.cross_track_ne_m[0], [0.0, -0.2 * 4.9], atol=1e-9)


def test_the_track_starts_again_at_an_event_and_when_vref_has_no_direction():
    ref = ReferenceVelocity(1, 20)
    pos = [0.0, 0.0]
    ref.step([pos], [[6.0, 0.0]], [[0.0, 0.0]], 6.0, DT)
    pos[0] += 0.6
    _fly(ref, 20, (6.0, 0.5), pos)
    assert ref.cross_track_ne_m[0, 1] < -0.9
    ref.reset()
    ref.step([pos], [[6.0, 0.5]], [[0.0, 0.0]], 6.0, DT)
    assert np.array_equal(ref.cross_track_ne_m, np.zeros((1, 2)))
    ref.vref_ne_mps[0] = (0.3, 0.0)  # slower than TRACK_MIN_SPEED_MPS
    _fly(ref, 5, (0.3, 0.5), pos)
    assert np.array_equal(ref.cross_track_ne_m, np.zeros((1, 2)))
