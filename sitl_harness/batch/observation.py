"""What a companion sees of the swarm: exact states, or the wire-faithful view.

The batch engine normally hands the FCM the true float64 states. In the
wire-faithful mode (``fcs-sitl batch --wire``) every state first goes through
the same GLOBAL_POSITION_INT encoding and geodetic conversion the daemon uses
(1e-7 deg, 1 mm, 1 cm/s), and every command through a float32 setpoint field,
so a batch run predicts a MAVLink swarm run to the centimetre.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from fcs_companion.core import saturate
from fcs_companion.geodesy import LocalFrame, decode_gpi, encode_gpi

__all__ = ["ExactObservation", "Observation", "WireObservation"]

FloatArray = NDArray[np.float64]


class Observation:
    """How states reach the FCM and commands reach the plant."""

    def observe(self, pos_ne_m: FloatArray, vel_ne_mps: FloatArray,
                altitude_m: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The (pos, vel) the FCM computes with."""
        raise NotImplementedError

    def command(self, accel_ne_mps2: FloatArray, amax_mps2: FloatArray) -> FloatArray:
        """The acceleration the plant receives."""
        raise NotImplementedError


class ExactObservation(Observation):
    """The paper's setting: the FCM sees exact states and its commands arrive unchanged."""

    def observe(self, pos_ne_m: FloatArray, vel_ne_mps: FloatArray,
                altitude_m: FloatArray) -> tuple[FloatArray, FloatArray]:
        return pos_ne_m, vel_ne_mps

    def command(self, accel_ne_mps2: FloatArray, amax_mps2: FloatArray) -> FloatArray:
        return accel_ne_mps2


class WireObservation(Observation):
    """States through GLOBAL_POSITION_INT and back, commands through float32."""

    def __init__(self, frame: LocalFrame) -> None:
        self.frame = frame

    def observe(self, pos_ne_m: FloatArray, vel_ne_mps: FloatArray,
                altitude_m: FloatArray) -> tuple[FloatArray, FloatArray]:
        n = len(pos_ne_m)
        pos_ned = np.column_stack([pos_ne_m, -altitude_m])
        vel_ned = np.column_stack([vel_ne_mps, np.zeros(n)])
        pos, vel = decode_gpi(self.frame, encode_gpi(self.frame, pos_ned, vel_ned))
        return pos[:, :2].copy(), vel[:, :2].copy()

    def command(self, accel_ne_mps2: FloatArray, amax_mps2: FloatArray) -> FloatArray:
        # The float32 fields of SET_POSITION_TARGET_LOCAL_NED, then the autopilot's own
        # Amax limit (rounding can put a full-Amax escape command a hair above it).
        return saturate(accel_ne_mps2.astype(np.float32).astype(np.float64), amax_mps2)
