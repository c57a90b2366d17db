"""The plant model of Eq. 2-3: the one place vehicle motion is defined.

The emulated autopilot moves by it, the batch engine moves by it, and the
escape system (Eq. 16-17) predicts with it. docs/algorithm.md makes the
paper's per-tick update explicit in SI units::

    V(t) = sat(V(t-1) + A(t) * dt, Vmax)
    P(t) = P(t-1) + V(t) * dt
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["hold_accelerations", "plant_rollout", "plant_step", "saturate", "velocity_disturbance"]

FloatArray = NDArray[np.float64]


def saturate(vec: ArrayLike, limit: ArrayLike) -> FloatArray:
    """Scale each row of ``vec`` (shape (..., 2)) down to norm ``limit`` if longer (Eq. 2's sat)."""
    v = np.asarray(vec, dtype=np.float64)
    m = np.asarray(limit, dtype=np.float64)
    norm = np.hypot(v[..., 0], v[..., 1])
    # Rows already within the limit keep their exact value (scale 1.0), so the
    # saturation is an identity on feasible inputs, bit for bit.
    scale = np.where(norm > m, m / np.where(norm > 0.0, norm, 1.0), 1.0)
    return v * scale[..., None]


def plant_step(
    pos_ne_m: ArrayLike,
    vel_ne_mps: ArrayLike,
    accel_ne_mps2: ArrayLike,
    vmax_mps: ArrayLike,
    dt_s: float,
    disturbance_ne_mps: ArrayLike | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Advance vehicles one tick by Eq. 2-3.

    Args:
        pos_ne_m: positions, shape (N, 2) [m; north-east about the mission origin].
        vel_ne_mps: velocities, shape (N, 2) [m/s; north-east].
        accel_ne_mps2: commanded accelerations, shape (N, 2) [m/s^2].
        vmax_mps: speed limits, shape (N,) or scalar [m/s].
        dt_s: tick length [s].
        disturbance_ne_mps: optional velocity disturbance added to the flown
            velocity after saturation (Experiment 5), shape (N, 2) [m/s].

    Returns:
        ``(pos, vel)`` after the tick, new arrays.
    """
    vel = saturate(np.asarray(vel_ne_mps, dtype=np.float64)
                   + np.asarray(accel_ne_mps2, dtype=np.float64) * dt_s, vmax_mps)
    if disturbance_ne_mps is not None:
        vel = vel + np.asarray(disturbance_ne_mps, dtype=np.float64)
    pos = np.asarray(pos_ne_m, dtype=np.float64) + vel * dt_s
    return pos, vel


def plant_rollout(
    pos_ne_m: ArrayLike,
    vel_ne_mps: ArrayLike,
    accel_ne_mps2: ArrayLike,
    vmax_mps: ArrayLike,
    dt_s: float,
    steps: int,
) -> FloatArray:
    """Positions after each of ``steps`` ticks of Eq. 2-3 under a constant command.

    The escape system's own-vehicle prediction: the plant itself, stepped
    tick by tick, so a prediction is exactly where the vehicle would fly.
    Shapes as :func:`plant_step` with any leading axes; returns (..., steps, 2).
    """
    pos = np.asarray(pos_ne_m, dtype=np.float64)
    vel = np.asarray(vel_ne_mps, dtype=np.float64)
    limit = np.asarray(vmax_mps, dtype=np.float64)
    # The same operations as plant_step, in the same order, so every bit is the same; the
    # step's A dt is computed once, and a tick on which no velocity leaves the disc skips
    # the saturation, whose scale would be exactly 1.0 for every row.
    step_v = np.asarray(accel_ne_mps2, dtype=np.float64) * dt_s
    out = np.empty((*pos.shape[:-1], steps, 2))
    for k in range(steps):
        vel = vel + step_v
        norm = np.hypot(vel[..., 0], vel[..., 1])
        over = norm > limit
        if over.any():
            vel = vel * np.where(over, limit / np.where(norm > 0.0, norm, 1.0), 1.0)[..., None]
        pos = pos + vel * dt_s
        out[..., k, :] = pos
    return out


def hold_accelerations(vel_ne_mps: ArrayLike, amax_mps2: ArrayLike, dt_s: float) -> FloatArray:
    """Acceleration that brakes towards hover as fast as Amax allows.

    Used for the "hold" end action and the stale-position failsafe: one tick
    of it never overshoots zero velocity.
    """
    vel = np.asarray(vel_ne_mps, dtype=np.float64)
    return saturate(-vel / dt_s, amax_mps2)


def velocity_disturbance(rng: np.random.Generator, vmax_mps: ArrayLike, fraction: float) -> FloatArray:
    """Experiment 5's disturbance: one velocity kick per vehicle, uniform over the disc
    of radius ``fraction * Vmax_i`` (so its largest magnitude is the stated maximum).

    Draws exactly two uniforms per vehicle, in row order, whatever ``fraction`` is,
    so a run's random stream does not depend on the disturbance level.
    Returns shape (N, 2) [m/s; north-east].
    """
    vmax = np.atleast_1d(np.asarray(vmax_mps, dtype=np.float64))
    u = rng.uniform(0.0, 1.0, (len(vmax), 2))
    radius = fraction * vmax * np.sqrt(u[:, 0])
    angle = 2.0 * np.pi * u[:, 1]
    return np.stack([radius * np.cos(angle), radius * np.sin(angle)], axis=1)
