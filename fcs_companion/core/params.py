"""The FCM's tunable parameters, defaults exactly Table 1 of the paper.

One frozen value object, validated at construction, shared by the daemon, the
batch engine and the task controller (which builds a new one with
:func:`dataclasses.replace` and lets validation refuse a bad value).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, fields

from fcs_companion.errors import ParameterError

__all__ = ["CROWD_AUTHORITY", "PAIR_AUTHORITY", "FcsParams"]

# The escape system's envelopes (docs/algorithm.md): Amax H >= this times Vmax for each vehicle, the
# least authority at which random searches of the encounters found no contact with a margin.
PAIR_AUTHORITY = 0.5
"""Two vehicles alone on a collision course."""
CROWD_AUTHORITY = 1.0
"""Three or more converging on one point (a formation is a crowd)."""

_MAX_ESCAPE_STEPS = 100  # bounds the prediction's arrays: steps x headings x pairs


@dataclass(frozen=True, slots=True)
class FcsParams:
    """Parameters of the formation control module (docs/algorithm.md).

    Radii are in metres, weights are dimensionless. The three booleans switch
    the paper's ablations off (``True`` is the full FCM).
    """

    separation_radius_m: float = 50.0
    """Rs: separation neighbourhood and the linear separation factor's scale (Eq. 5, 14)."""
    alignment_radius_m: float = 75.0
    """Ra: outer edge of the alignment ring Rs < d <= Ra (Eq. 10)."""
    cohesion_radius_m: float = 90.0
    """Rc: cohesion neighbourhood 0 < d <= Rc (Eq. 12)."""
    trigger_radius_m: float = 50.0
    """Rtp: a trigger point closer than this is consumed (Eq. 6-7)."""
    escape_radius_m: float = 3.0
    """Re: a predicted gap below this fires the escape system (Eq. 15-17)."""
    w_separation: float = 1.2
    """ws (Eq. 13)."""
    w_guidance: float = 1.0
    """wg (Eq. 13)."""
    w_alignment: float = 0.1
    """wa (Eq. 13)."""
    w_cohesion: float = 0.1
    """wc (Eq. 13)."""
    dt_s: float = 0.1
    """Control period; the paper's tick (10 Hz)."""
    escape_horizon_s: float = 1.0
    """H: how far ahead the escape system predicts, whole control periods (rounded);
    ``dt_s`` is the one-tick reading of Eq. 16."""
    escape_right_preference: float = 0.1
    """How much the escape search prefers headings right of the own velocity, in units of Re
    (a heading straight to the right scores this much wider), at most this fraction of how far
    the heading moves the vehicle by its closest approach; 0 is the paper's pure maximin."""
    escape_headings: int = 72
    """K: number of evenly spaced candidate headings of the escape search (Eq. 17)."""
    linear_separation: bool = True
    """False: ablation "without linear separation" (a_i = 1 in Eq. 13)."""
    escape: bool = True
    """False: ablation "without escape system" (Eq. 15-17 skipped)."""
    local_interaction: bool = True
    """False: ablation "without local interaction" (alignment and cohesion terms dropped)."""

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.type in ("bool", bool):
                if not isinstance(value, bool):
                    raise ParameterError(f.name, value, "true or false")
                continue
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise ParameterError(f.name, value, "a number")
            if not math.isfinite(value):
                raise ParameterError(f.name, value, "a finite number")
        for name in ("separation_radius_m", "alignment_radius_m", "cohesion_radius_m",
                     "trigger_radius_m", "escape_radius_m", "dt_s"):
            if getattr(self, name) <= 0:
                raise ParameterError(name, getattr(self, name), "a number > 0")
        if not 0.0 <= self.escape_right_preference <= 1.0:
            raise ParameterError("escape_right_preference", self.escape_right_preference, "a number in 0..1")
        for name in ("w_separation", "w_guidance", "w_alignment", "w_cohesion"):
            if getattr(self, name) < 0:
                raise ParameterError(name, getattr(self, name), "a number >= 0")
        if self.weight_sum <= 0:
            raise ParameterError("w_guidance", self.w_guidance, "weights whose sum is > 0")
        if self.alignment_radius_m < self.separation_radius_m:
            raise ParameterError("alignment_radius_m", self.alignment_radius_m,
                                 f">= separation_radius_m ({self.separation_radius_m})")
        if not isinstance(self.escape_headings, numbers.Integral) or not 4 <= self.escape_headings <= 3600:
            raise ParameterError("escape_headings", self.escape_headings, "an integer in 4..3600")
        if self.dt_s > 1.0:
            raise ParameterError("dt_s", self.dt_s, "a control period <= 1 s")
        if not self.dt_s * (1.0 - 1e-9) <= self.escape_horizon_s <= _MAX_ESCAPE_STEPS * self.dt_s:
            raise ParameterError("escape_horizon_s", self.escape_horizon_s,
                                 f"a horizon of 1 to {_MAX_ESCAPE_STEPS} control periods "
                                 f"({self.dt_s:g} to {_MAX_ESCAPE_STEPS * self.dt_s:g} s)")

    @property
    def escape_steps(self) -> int:
        """The escape horizon in control periods (at least one)."""
        return max(1, round(self.escape_horizon_s / self.dt_s))

    @property
    def weight_sum(self) -> float:
        """ws + wg + wa + wc, the normalisation of Eq. 13 (kept in every ablation)."""
        return self.w_separation + self.w_guidance + self.w_alignment + self.w_cohesion
