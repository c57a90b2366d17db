"""The companion's reference velocity V_ref: what a vehicle is told to fly, by the plant model.

The FCM computes its acceleration A from the measured states (Eq. 4-17). The velocity a companion
sends is not the measured velocity plus A dt (an autopilot then sees an error of A dt, about
0.1-0.3 m/s, and its drag and damping eat the feed-forward) but its own reference, stepped by the one
plant model (Eq. 2)::

    V_ref(t+1) = sat(V_ref(t) + A(t) dt, Vmax)

with the acceleration the step applied, (V_ref(t+1) - V_ref(t)) / dt, sent beside it as the
feed-forward: that is A itself until the speed limit cuts it. (A saturated V_ref with the FCM's full
A as feed-forward made ArduCopter cruise 0.7 m/s above Vmax: its controller adds the two.) A vehicle
that follows its setpoints flies V_ref, so the two agree and A is what it flies.

When they disagree for long (the vehicle cannot follow: wind, an autopilot speed limit below Vmax,
a vehicle held by someone else), V_ref is re-synchronised to the measured velocity, so it never
winds up away from what the FCM's escape prediction starts from: the gap must exceed
:data:`RESYNC_GAP_MPS` for :data:`RESYNC_AFTER_S` of consecutive ticks. A position report that
has not changed at all since the last tick (a vehicle that does not move: held on the ground, an
estimate that froze, the SITL harness's frozen start-up) re-synchronises at once: whatever V_ref
integrated meanwhile was never flown. The daemon also starts V_ref from
the measured velocity at every event that begins a stretch of FCM setpoints (engaging, resuming
after a stale position or a tick-watchdog hold, a new task after a hold).

V_ref also has a *track*: where a vehicle that flew V_ref exactly would be at the next step (the
plant's Eq. 3, from the measured position). What the measured position is off that track across
V_ref's direction at a step, accumulated step by step, is the vehicle's cross-track error against
its own reference (:attr:`ReferenceVelocity.cross_track_ne_m`): zero for a vehicle that follows its
setpoints, the drift of one whose velocity loop does not (PX4's, docs/mavlink.md "Track pull"). The
error along V_ref is dropped at every step (an autopilot's lag behind a ramp is no error to fly
back), and the track starts again from the measured position at every event and below
:data:`TRACK_MIN_SPEED_MPS`, where V_ref has no direction.

The daemon keeps one row; the batch engine's wire-faithful mode keeps every row and feeds the
plant through :func:`velocity_tracking_accel` exactly as the emulated autopilot does, so both
fly the same numbers.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fcs_companion.core.plant import plant_step, saturate

__all__ = ["RESYNC_AFTER_S", "RESYNC_GAP_MPS", "TRACK_MIN_SPEED_MPS", "ReferenceVelocity", "resync_ticks",
           "velocity_tracking_accel"]

FloatArray = NDArray[np.float64]

RESYNC_GAP_MPS = 2.0
"""|V_ref - V_measured| above this is a divergence [m/s]. PX4 SIH lags V_ref by up to 2.9 m/s while
V_ref ramps at Amax 3 m/s^2 from hover to 6 m/s (ArduCopter SITL by 1.6 m/s); a tighter rule (1 m/s
for 0.5 s) re-synchronised it ten times on the way and kept it at half speed for 20 s."""
RESYNC_AFTER_S = 2.0
"""How long the divergence must last before V_ref is re-synchronised [s]: longer than an autopilot
takes to catch up with a full-Amax ramp, short against the seconds a wound-up reference would
mislead the escape prediction."""


TRACK_MIN_SPEED_MPS = 0.5
"""Below this V_ref has no direction to be off across: the track starts again [m/s]."""


def resync_ticks(dt_s: float) -> int:
    """:data:`RESYNC_AFTER_S` in control ticks (at least one)."""
    return max(1, round(RESYNC_AFTER_S / dt_s))


class ReferenceVelocity:
    """V_ref of ``n`` vehicles and their divergence counts.

    Args:
        n: number of rows.
        gap_mps: divergence threshold [m/s].
        ticks: consecutive divergent ticks before a re-synchronisation.
    """

    def __init__(self, n: int, ticks: int, gap_mps: float = RESYNC_GAP_MPS) -> None:
        self.vref_ne_mps: FloatArray = np.full((n, 2), np.nan)
        """The last velocity setpoint per row (NaN: none yet, the next step starts from the measured
        velocity) [m/s]."""
        self.last_pos_ne_m: FloatArray = np.full((n, 2), np.nan)
        """The measured position of the last step per row [m]."""
        self.applied_accel_ne_mps2: FloatArray = np.zeros((n, 2))
        """(V_ref(t+1) - V_ref(t)) / dt of the last step per row, the feed-forward [m/s^2]."""
        self.divergent_ticks = np.zeros(n, dtype=np.int64)
        self.gap_mps = gap_mps
        self.ticks = ticks
        self.resyncs = 0
        """Re-synchronisations by divergence since start (not counting the events)."""
        self.gap_max_mps = 0.0
        """The largest |V_ref - V_measured| seen at a step [m/s]."""
        self.track_ne_m: FloatArray = np.full((n, 2), np.nan)
        """Where a vehicle that flew the last V_ref exactly would be at the next step (NaN: none) [m]."""
        self.cross_track_ne_m: FloatArray = np.zeros((n, 2))
        """The track minus the measured position, across V_ref's direction, at the last step [m]."""

    def reset(self, rows: NDArray[Any] | slice = slice(None)) -> None:
        """An event: the next step of these rows starts from their measured velocity."""
        self.vref_ne_mps[rows] = np.nan
        self.divergent_ticks[rows] = 0
        self.track_ne_m[rows] = np.nan

    def step(self, pos_meas_ne_m: ArrayLike, vel_meas_ne_mps: ArrayLike, accel_ne_mps2: ArrayLike,
             vmax_mps: ArrayLike, dt_s: float, rows: NDArray[Any] | slice = slice(None),
             resync: bool = True) -> FloatArray:
        """V_ref(t+1) of ``rows`` from their measured velocity and the FCM's A; stored and returned.

        Args:
            pos_meas_ne_m: the measured positions of those rows, (M, 2) [m].
            vel_meas_ne_mps: their measured velocities, (M, 2) [m/s].
            accel_ne_mps2: their commanded accelerations, (M, 2) [m/s^2].
            vmax_mps: their speed limits, (M,) or scalar [m/s].
            dt_s: tick length [s].
            rows: which rows (default all).
            resync: apply the divergence rule (a brake or a hold does not: it must never ask for
                more than its own decay, whatever the vehicle flies).
        """
        meas = np.asarray(vel_meas_ne_mps, dtype=np.float64)
        pos = np.asarray(pos_meas_ne_m, dtype=np.float64)
        still = np.all(pos == self.last_pos_ne_m[rows], axis=1)
        self.last_pos_ne_m[rows] = pos
        vref = self.vref_ne_mps[rows]
        fresh = np.isnan(vref[:, 0])
        gap = np.where(fresh, 0.0, np.hypot(vref[:, 0] - meas[:, 0], vref[:, 1] - meas[:, 1]))
        if len(gap):
            self.gap_max_mps = max(self.gap_max_mps, float(gap.max()))
        count = np.where(gap > self.gap_mps, self.divergent_ticks[rows] + 1, 0)
        again = ((count >= self.ticks) | still) & resync
        self.resyncs += int(again.sum())
        base = np.where((fresh | again)[:, None], meas, vref)
        _, nxt = plant_step(np.zeros_like(base), base, accel_ne_mps2, vmax_mps, dt_s)
        cross = self._cross_track(rows, pos, vref, fresh | again)
        self.track_ne_m[rows] = pos + cross + nxt * dt_s
        self.vref_ne_mps[rows] = nxt
        self.applied_accel_ne_mps2[rows] = (nxt - base) / dt_s
        self.divergent_ticks[rows] = np.where(again, 0, count)
        return nxt

    def _cross_track(self, rows: NDArray[Any] | slice, pos: FloatArray, vref: FloatArray,
                     restart: NDArray[np.bool_]) -> FloatArray:
        """The measured positions' offsets from the track across the V_ref flown since the last step
        (zero where the track starts again); stored and returned."""
        err = self.track_ne_m[rows] - pos
        speed = np.hypot(vref[:, 0], vref[:, 1])
        keep = ~restart & np.isfinite(err).all(axis=1) & (speed >= TRACK_MIN_SPEED_MPS)
        unit = vref / np.where(keep, speed, 1.0)[:, None]
        along = np.sum(np.where(keep[:, None], err * unit, 0.0), axis=1)
        cross = np.where(keep[:, None], err - along[:, None] * unit, 0.0)
        self.cross_track_ne_m[rows] = cross
        return cross


def velocity_tracking_accel(vel_sp_ne_mps: ArrayLike, vel_ne_mps: ArrayLike, amax_mps2: ArrayLike,
                            dt_s: float) -> FloatArray:
    """The acceleration with which a vehicle reaches a velocity setpoint within one tick, as far as
    Amax allows: the emulated autopilot's velocity loop (and the batch engine's model of it)."""
    err = np.asarray(vel_sp_ne_mps, dtype=np.float64) - np.asarray(vel_ne_mps, dtype=np.float64)
    return saturate(err / dt_s, amax_mps2)
