"""What a companion sees of the swarm: exact states, or the wire-faithful view.

The batch engine normally hands the FCM the true float64 states. In the
wire-faithful mode (``fcs-sitl batch --wire``) every state first goes through
the same GLOBAL_POSITION_INT encoding and geodetic conversion the daemon uses
(1e-7 deg, 1 mm, 1 cm/s), and every command is flown as a companion sends it and an
emulated autopilot follows it: the reference velocity V_ref stepped by the FCM's acceleration
(:class:`~fcs_companion.core.reference.ReferenceVelocity`, with the daemon's re-synchronisation
rule), through a float32 setpoint field, reached within a tick as Amax allows
(:func:`~fcs_companion.core.reference.velocity_tracking_accel`). A batch run so predicts a MAVLink
swarm run to the bit.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from fcs_companion.core.reference import ReferenceVelocity, resync_ticks, velocity_tracking_accel
from fcs_companion.geodesy import LocalFrame, decode_gpi, encode_gpi

__all__ = ["ExactObservation", "Observation", "WireObservation"]

FloatArray = NDArray[np.float64]


class Observation:
    """How states reach the FCM and commands reach the plant."""

    def observe(self, pos_ne_m: FloatArray, vel_ne_mps: FloatArray,
                altitude_m: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The (pos, vel) the FCM computes with."""
        raise NotImplementedError

    def command(self, accel_ne_mps2: FloatArray, amax_mps2: FloatArray, vmax_mps: FloatArray,
                obs_pos_ne_m: FloatArray, obs_vel_ne_mps: FloatArray, vel_ne_mps: FloatArray,
                active: NDArray[np.bool_], dt_s: float) -> FloatArray:
        """The acceleration the plant receives, from the FCM's, the limits, the observed and the
        true velocities, and which rows fly."""
        raise NotImplementedError


class ExactObservation(Observation):
    """The paper's setting: the FCM sees exact states and its commands arrive unchanged."""

    def observe(self, pos_ne_m: FloatArray, vel_ne_mps: FloatArray,
                altitude_m: FloatArray) -> tuple[FloatArray, FloatArray]:
        return pos_ne_m, vel_ne_mps

    def command(self, accel_ne_mps2: FloatArray, amax_mps2: FloatArray, vmax_mps: FloatArray,
                obs_pos_ne_m: FloatArray, obs_vel_ne_mps: FloatArray, vel_ne_mps: FloatArray,
                active: NDArray[np.bool_], dt_s: float) -> FloatArray:
        return accel_ne_mps2


class WireObservation(Observation):
    """States through GLOBAL_POSITION_INT and back, commands as V_ref setpoints through float32."""

    def __init__(self, frame: LocalFrame) -> None:
        self.frame = frame
        self.vref: ReferenceVelocity | None = None

    def observe(self, pos_ne_m: FloatArray, vel_ne_mps: FloatArray,
                altitude_m: FloatArray) -> tuple[FloatArray, FloatArray]:
        n = len(pos_ne_m)
        pos_ned = np.column_stack([pos_ne_m, -altitude_m])
        vel_ned = np.column_stack([vel_ne_mps, np.zeros(n)])
        pos, vel = decode_gpi(self.frame, encode_gpi(self.frame, pos_ned, vel_ned))
        return pos[:, :2].copy(), vel[:, :2].copy()

    def command(self, accel_ne_mps2: FloatArray, amax_mps2: FloatArray, vmax_mps: FloatArray,
                obs_pos_ne_m: FloatArray, obs_vel_ne_mps: FloatArray, vel_ne_mps: FloatArray,
                active: NDArray[np.bool_], dt_s: float) -> FloatArray:
        if self.vref is None:
            self.vref = ReferenceVelocity(len(accel_ne_mps2), resync_ticks(dt_s))
        # A row that does not fly starts from its measured velocity when it does (the daemon's
        # engage event); the others step V_ref as their companions do.
        self.vref.reset(~active)
        rows = np.flatnonzero(active)
        out = np.zeros_like(accel_ne_mps2)
        vsp = self.vref.step(obs_pos_ne_m[rows], obs_vel_ne_mps[rows], accel_ne_mps2[rows], vmax_mps[rows],
                             dt_s, rows=rows)
        # The float32 fields of SET_POSITION_TARGET_LOCAL_NED, then the autopilot's velocity loop.
        vsp32 = vsp.astype(np.float32).astype(np.float64)
        out[rows] = velocity_tracking_accel(vsp32, vel_ne_mps[rows], amax_mps2[rows], dt_s)
        return out
