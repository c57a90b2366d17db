"""The pure formation control core: standard library, numpy and scipy only.

Public contract (stable; the daemon, the batch engine and outside checks call it):

- :class:`FcsParams` - Table 1 parameters and the ablation switches;
  :data:`PAIR_AUTHORITY`, :data:`CROWD_AUTHORITY` - the escape system's measured envelopes.
- :func:`compute_accelerations` - Eq. 4-17 for any subset of rows.
- :func:`plant_step` - Eq. 2-3, the one plant model.
- :class:`GuidePath` - trigger points and per-vehicle trigger state (Eq. 6-7).
- :class:`NeighbourList` - a Verlet list a caller may keep between ticks to
  make all-rows calls of :func:`compute_accelerations` faster (same results);
  its :meth:`NeighbourList.within` gives the exact pairs within a radius
  (:class:`ExactPairs`), and :func:`search_radius_m` the radius the FCM uses.
"""

from fcs_companion.core.fcm import compute_accelerations, search_radius_m, unit
from fcs_companion.core.guide_path import GuidePath, GuidePathSet
from fcs_companion.core.neighbours import ExactPairs, NeighbourList
from fcs_companion.core.params import CROWD_AUTHORITY, PAIR_AUTHORITY, FcsParams
from fcs_companion.core.plant import hold_accelerations, plant_step, saturate, velocity_disturbance

__all__ = [
    "CROWD_AUTHORITY",
    "PAIR_AUTHORITY",
    "ExactPairs",
    "FcsParams",
    "GuidePath",
    "GuidePathSet",
    "NeighbourList",
    "compute_accelerations",
    "hold_accelerations",
    "plant_step",
    "saturate",
    "search_radius_m",
    "unit",
    "velocity_disturbance",
]
