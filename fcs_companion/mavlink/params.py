"""The task controller (TC): the vehicle's FCM data, changed in flight over the parameter protocol.

The companion component (compid 191) answers PARAM_REQUEST_LIST,
PARAM_REQUEST_READ and PARAM_SET with PARAM_VALUE, so QGroundControl, MAVProxy
or the harness can tune a live swarm. Only the listed ground-station sysids are
obeyed; everything from any other sysid is ignored and counted. Every value is
validated against its physical bounds (:data:`BOUNDS`) and then, for the FCM
parameters, by :class:`FcsParams` itself; a refused value is answered with the
*old* value, which is how the parameter protocol says "no". All parameters are
MAV_PARAM_TYPE_REAL32 (a PARAM_SET of another type is refused); the integer ones
(FCS_FORM, FCS_PATH, FCS_ENGAGE) must hold whole numbers. PARAM_REQUEST_LIST is
answered at most once a second (each answer is one PARAM_VALUE per parameter).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable, Collection
from dataclasses import dataclass
from typing import Any

from fcs_companion.core import FcsParams
from fcs_companion.errors import ParameterError
from fcs_companion.mavlink.packets import COMPANION_COMPID, param_value, text_of

__all__ = ["BOUNDS", "FIELD_PARAMS", "MAV_PARAM_TYPE_REAL32", "PARAM_NAMES", "TaskController", "TaskState"]

log = logging.getLogger(__name__)

_FCS_FIELDS = {
    "FCS_RS": "separation_radius_m",
    "FCS_RA": "alignment_radius_m",
    "FCS_RC": "cohesion_radius_m",
    "FCS_RTP": "trigger_radius_m",
    "FCS_RE": "escape_radius_m",
    "FCS_EH": "escape_horizon_s",
    "FCS_WS": "w_separation",
    "FCS_WG": "w_guidance",
    "FCS_WA": "w_alignment",
    "FCS_WC": "w_cohesion",
}
PARAM_NAMES: tuple[str, ...] = (*_FCS_FIELDS, "FCS_VMAX", "FCS_AMAX", "FCS_FORM", "FCS_PATH", "FCS_ENGAGE")
"""Every task-controller parameter, in PARAM_VALUE index order."""
FIELD_PARAMS: dict[str, str] = {field: name for name, field in _FCS_FIELDS.items()}
"""FcsParams field name -> task-controller parameter name (what a ground station sets)."""

BOUNDS: dict[str, tuple[float, float]] = {
    "FCS_RS": (0.5, 1000.0),
    "FCS_RA": (0.5, 2000.0),
    "FCS_RC": (0.5, 2000.0),
    "FCS_RTP": (0.5, 500.0),
    "FCS_RE": (0.1, 100.0),
    "FCS_WS": (0.0, 100.0),
    "FCS_WG": (0.0, 100.0),
    "FCS_WA": (0.0, 100.0),
    "FCS_WC": (0.0, 100.0),
    "FCS_VMAX": (0.5, 50.0),
    "FCS_AMAX": (0.5, 50.0),
}
"""Physical [lower, upper] bounds of the real-valued parameters, both included (m, m/s, m/s^2,
weights): a multirotor that brakes at less than 0.5 m/s^2 or a trigger radius that swallows
a whole guide path is a typo or an attack, not a tuning."""
MAV_PARAM_TYPE_REAL32 = 9
_LIST_INTERVAL_S = 1.0


@dataclass(frozen=True, slots=True)
class TaskState:
    """The vehicle data the task controller owns."""

    params: FcsParams
    vmax_mps: float
    amax_mps2: float
    formation: int
    """Index into the mission's formations."""
    guide_path: int
    """Index into the mission's guide paths."""
    engage: bool
    """The companion may request the controlled mode itself."""


Change = tuple[str, float, float]
"""(parameter name, old value, new value)."""


class TaskController:
    """The parameter server of the companion component.

    Args:
        sysid: our sysid (PARAM_* messages must target it).
        state: the initial values (from the mission).
        n_formations, n_paths: index ranges of FCS_FORM and FCS_PATH.
        on_change: called with the accepted changes of one PARAM_SET.
        gcs_sysids: the ground stations obeyed (None: any sender, for tests of the protocol alone).
    """

    def __init__(self, sysid: int, state: TaskState, n_formations: int, n_paths: int,
                 on_change: Callable[[TaskState, TaskState, list[Change]], None] | None = None,
                 gcs_sysids: Collection[int] | None = None) -> None:
        self.sysid = sysid
        self.gcs_sysids = None if gcs_sysids is None else frozenset(gcs_sysids)
        self.foreign = 0
        """PARAM_* messages from a sysid that is not a listed ground station."""
        self.list_limited = 0
        """PARAM_REQUEST_LIST not answered: less than a second after the last answer."""
        self._next_list_s = -math.inf
        self.state = state
        self.n_formations = n_formations
        self.n_paths = n_paths
        self.on_change = on_change
        self.refused = 0
        self.accepted = 0

    def value(self, name: str) -> float:
        """Current value of a parameter as the wire carries it (a float)."""
        s = self.state
        if name in _FCS_FIELDS:
            return float(getattr(s.params, _FCS_FIELDS[name]))
        return float({"FCS_VMAX": s.vmax_mps, "FCS_AMAX": s.amax_mps2, "FCS_FORM": s.formation,
                      "FCS_PATH": s.guide_path, "FCS_ENGAGE": int(s.engage)}[name])

    def param_value(self, name: str) -> Any:
        """PARAM_VALUE of one parameter."""
        return param_value(name, self.value(name), len(PARAM_NAMES), PARAM_NAMES.index(name))

    def all_values(self) -> list[Any]:
        """PARAM_VALUE of every parameter, in index order (the answer to PARAM_REQUEST_LIST)."""
        return [self.param_value(n) for n in PARAM_NAMES]

    def _for_us(self, msg: Any) -> bool:
        try:
            return int(msg.target_system) == self.sysid and int(msg.target_component) in (COMPANION_COMPID, 0)
        except (AttributeError, TypeError, ValueError):
            return False

    def handle(self, msg: Any, now_s: float | None = None) -> list[Any]:
        """Answer one PARAM_* message; returns the PARAM_VALUE replies (none if not for us).

        Args:
            msg: the message.
            now_s: the caller's clock [s], for the PARAM_REQUEST_LIST rate (None: no limit).
        """
        mtype = msg.get_type()
        if mtype not in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET") or not self._for_us(msg):
            return []
        if self.gcs_sysids is not None and msg.get_srcSystem() not in self.gcs_sysids:
            self.foreign += 1
            log.debug("%s from sysid %s ignored: not a listed ground station", mtype, msg.get_srcSystem())
            return []
        if mtype == "PARAM_REQUEST_LIST":
            if now_s is not None:
                if now_s < self._next_list_s:
                    self.list_limited += 1
                    return []
                self._next_list_s = now_s + _LIST_INTERVAL_S
            return self.all_values()
        if mtype == "PARAM_REQUEST_READ":
            try:
                index = int(msg.param_index)
            except (AttributeError, TypeError, ValueError):
                return []
            if index >= 0:
                return [self.param_value(PARAM_NAMES[index])] if index < len(PARAM_NAMES) else []
            name = text_of(getattr(msg, "param_id", ""))
            return [self.param_value(name)] if name in PARAM_NAMES else []
        name = text_of(getattr(msg, "param_id", ""))
        if name not in PARAM_NAMES:
            log.info("PARAM_SET of unknown parameter %r ignored", name)
            return []
        try:
            value = float(msg.param_value)
            ptype = int(msg.param_type)
        except (AttributeError, TypeError, ValueError):
            value, ptype = math.nan, MAV_PARAM_TYPE_REAL32
        if ptype != MAV_PARAM_TYPE_REAL32:
            self.refused += 1
            log.warning("task controller: %s refused: param_type %d, every parameter is REAL32 (9)",
                        name, ptype)
        else:
            self.set(name, value)
        return [self.param_value(name)]

    def set(self, name: str, value: float) -> bool:
        """Validate and apply one value; True if accepted. A refusal keeps the old value."""
        old_state = self.state
        old = self.value(name)
        try:
            new_state = self._apply(name, value)
        except ParameterError as exc:
            self.refused += 1
            log.warning("task controller: %s = %r refused (%s); keeping %r", name, value, exc.allowed, old)
            return False
        self.state = new_state
        self.accepted += 1
        new = self.value(name)
        if new != old:
            log.info("task controller: %s %r -> %r", name, old, new)
        if self.on_change is not None:
            self.on_change(old_state, new_state, [(name, old, new)])
        return True

    def _apply(self, name: str, value: float) -> TaskState:
        s = self.state
        if not math.isfinite(value):
            raise ParameterError(name, value, "a finite number")
        if name in BOUNDS:
            low, high = BOUNDS[name]
            if not low <= value <= high:
                raise ParameterError(name, value, f"a number in [{low:g}, {high:g}]")
        if name in _FCS_FIELDS:
            # FcsParams validates consistency (Ra >= Rs, weights' sum > 0).
            kw: dict[str, Any] = {_FCS_FIELDS[name]: value}
            return dataclasses.replace(s, params=dataclasses.replace(s.params, **kw))
        if name in ("FCS_VMAX", "FCS_AMAX"):
            if name == "FCS_VMAX":
                return dataclasses.replace(s, vmax_mps=value)
            return dataclasses.replace(s, amax_mps2=value)
        if value != round(value):
            raise ParameterError(name, value, "a whole number")
        k = round(value)
        if name == "FCS_FORM":
            if not 0 <= k < self.n_formations:
                raise ParameterError(name, value, f"a formation index 0..{self.n_formations - 1}")
            return dataclasses.replace(s, formation=k)
        if name == "FCS_PATH":
            if not 0 <= k < self.n_paths:
                raise ParameterError(name, value, f"a guide path index 0..{self.n_paths - 1}")
            return dataclasses.replace(s, guide_path=k)
        if k not in (0, 1):
            raise ParameterError(name, value, "0 or 1")
        return dataclasses.replace(s, engage=bool(k))
