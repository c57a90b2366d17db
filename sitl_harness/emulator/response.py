"""How an emulated vehicle answers a horizontal velocity setpoint: the paper's plant or the autopilot's.

Two responses, chosen per vehicle with :data:`RESPONSES`:

- ``plant``: the exact Eq. 2-3 plant. A velocity target is reached within one tick when Amax allows
  it, so a companion that sends the plant's own next velocity sees exactly that velocity; this is what
  the paper's experiments and the swarm == batch comparison fly.
- ``autopilot``: the firmware's velocity loop as measured on the real autopilots (PX4 SIH, ArduCopter
  SITL, tests/data/autopilot_responses.json): a PI loop on the velocity error with the acceleration
  feed-forward, less the airframe's linear drag, limited to Amax (:class:`VelocityLoop`). Each
  personality carries its fitted loop.

The module imports only numpy and the core's saturation, so the personalities can name their loops.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fcs_companion.core.plant import saturate

__all__ = ["RESPONSES", "VelocityFollower", "VelocityLoop"]

FloatArray = NDArray[np.float64]

RESPONSES = ("plant", "autopilot")
"""The horizontal responses an emulated vehicle can have (``plant`` is the default)."""


@dataclass(frozen=True, slots=True)
class VelocityLoop:
    """An autopilot's horizontal velocity loop and airframe, as fitted to its measured response.

    The loop asks for ``kp·e + ki·∫e + ff·a_ff`` with ``e = v_sp - v``, limited to Amax; the airframe
    reaches that acceleration with a first-order lag (tilting takes time) and loses ``drag·v`` to
    its linear drag (PX4 SIH models drag; ArduCopter's SITL frame shows none its loop leaves).
    Acceleration targets go through the same lag.

    Attributes:
        kp_per_s: proportional gain on the velocity error [1/s].
        ki_per_s2: integral gain on the velocity error [1/s^2].
        ff_gain: share of the acceleration feed-forward that reaches the airframe.
        drag_per_s: linear drag, deceleration per unit of speed [1/s].
        lag_s: time constant of the acceleration's first-order lag [s].
    """

    kp_per_s: float
    ki_per_s2: float = 0.0
    ff_gain: float = 1.0
    drag_per_s: float = 0.0
    lag_s: float = 0.0


class VelocityFollower:
    """One vehicle's velocity loop with its integrator and the airframe's lagged acceleration
    (both reset whenever the loop is not flying)."""

    def __init__(self, loop: VelocityLoop) -> None:
        self.loop = loop
        self.integral = np.zeros(2)
        self.flown_accel = np.zeros(2)

    def reset(self) -> None:
        """Forget the integrator and the lag (a new engagement starts from zero)."""
        self.integral = np.zeros(2)
        self.flown_accel = np.zeros(2)

    def velocity(self, vel_sp_mps: FloatArray, accel_ff_mps2: FloatArray, vel_mps: FloatArray,
                 amax_mps2: float, dt_s: float) -> FloatArray:
        """The acceleration the airframe flies this tick for a velocity target [m/s^2; north-east]."""
        loop = self.loop
        err = vel_sp_mps - vel_mps
        self.integral = self.integral + err * dt_s
        if loop.ki_per_s2 > 0.0:  # anti-windup: the integral alone never asks more than Amax
            self.integral = saturate(self.integral, amax_mps2 / loop.ki_per_s2)
        command = loop.kp_per_s * err + loop.ki_per_s2 * self.integral + loop.ff_gain * accel_ff_mps2
        return self.acceleration(saturate(command, amax_mps2), vel_mps, dt_s)

    def acceleration(self, accel_mps2: FloatArray, vel_mps: FloatArray, dt_s: float) -> FloatArray:
        """The acceleration the airframe flies this tick when ``accel_mps2`` is asked of it."""
        loop = self.loop
        blend = 1.0 if loop.lag_s <= dt_s else dt_s / loop.lag_s
        self.flown_accel = self.flown_accel + (accel_mps2 - self.flown_accel) * blend
        return self.flown_accel - loop.drag_per_s * vel_mps
