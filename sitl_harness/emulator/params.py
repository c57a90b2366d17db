"""The emulated autopilot's parameters and the MAVLink parameter protocol that serves them.

:class:`Parameters` holds the personality's parameter set (defaults, then the vehicle's Vmax, Amax,
take-off altitude and sysid encoded in the firmware's own parameters), checks every change against the
parameter's range, type and read-only flag, and answers PARAM_REQUEST_LIST, PARAM_REQUEST_READ and
PARAM_SET with PARAM_VALUE in the firmware's encoding (PX4 bytewise, ArduPilot C cast).
"""

from __future__ import annotations

import math
from typing import Any

from fcs_companion.errors import ParameterError
from sitl_harness.emulator.link import Outbox, VehicleLog
from sitl_harness.emulator.personalities import ParamSpec, Personality
from sitl_harness.emulator.state import VehicleConfig

__all__ = ["Parameters", "param_name"]


def param_name(param_id: str | bytes) -> str:
    """A PARAM_* message's ``param_id`` as a name (NUL padding cut)."""
    if isinstance(param_id, bytes):
        param_id = param_id.decode("ascii", errors="replace")
    return param_id.split("\x00", 1)[0]


class Parameters:
    """One vehicle's parameter values and their protocol.

    Args:
        sysid: the vehicle's system id (stored in the firmware's sysid parameter).
        personality: the parameter set and its wire encoding.
        config: Vmax, Amax and the take-off altitude, stored in the firmware's parameters.
        outbox: where PARAM_VALUE answers are queued.
        log: the vehicle's logger.

    Raises:
        ParameterError: a configured value outside its parameter's range.
    """

    def __init__(self, sysid: int, personality: Personality, config: VehicleConfig, outbox: Outbox,
                 log: VehicleLog) -> None:
        self._p = personality
        self._outbox = outbox
        self._log = log
        self._specs: dict[str, ParamSpec] = {p.name: p for p in personality.param_specs}
        self._order = [p.name for p in personality.param_specs]
        self.values: dict[str, float] = personality.default_params()
        """Every parameter's value in its own unit; the dict stays the same object for the vehicle's life."""
        self.values.update(personality.limit_params(config.vmax_mps, config.amax_mps2))
        self.values.update(personality.takeoff_params(config.takeoff_alt_m))
        self.values[personality.sysid_param] = float(sysid)
        for name, value in self.values.items():
            spec = self._specs[name]
            if not spec.minimum <= value <= spec.maximum:
                raise ParameterError(name, value, f"{spec.minimum}..{spec.maximum}")

    def set_limits(self, vmax_mps: float, amax_mps2: float) -> None:
        """Change Vmax/Amax (through the firmware's parameters, as a PARAM_SET would)."""
        new = self._p.limit_params(vmax_mps, amax_mps2)
        for name, value in new.items():
            spec = self._specs[name]
            if not (math.isfinite(value) and spec.minimum <= value <= spec.maximum):
                raise ParameterError(name, value, f"{spec.minimum}..{spec.maximum}")
        self.values.update(new)

    def accepts(self, name: str, value: float) -> bool:
        """Whether parameter ``name`` may be set to ``value`` (known, writable, in range, integral
        for an integer parameter)."""
        spec = self._specs.get(name)
        return (spec is not None and not spec.read_only and math.isfinite(value)
                and spec.minimum <= value <= spec.maximum and (not spec.integer or value == round(value)))

    # ------------------------------------------------------------------ protocol
    def on_request_list(self, msg: Any) -> None:
        """PARAM_REQUEST_LIST: every parameter, in order."""
        for name in self._order:
            self._send(name)

    def on_request_read(self, msg: Any) -> None:
        """PARAM_REQUEST_READ by index (>= 0) or by name; an unknown one is not answered."""
        name: str | None
        if msg.param_index >= 0:
            name = self._order[msg.param_index] if msg.param_index < len(self._order) else None
        else:
            name = param_name(msg.param_id)
        if name in self._specs:
            self._send(name)

    def on_set(self, msg: Any) -> None:
        """PARAM_SET: the new value, or the old one echoed back if refused; an unknown name: no answer."""
        name = param_name(msg.param_id)
        spec = self._specs.get(name)
        if spec is None:
            return
        value = self._p.decode_param(spec, msg.param_value)
        if self.accepts(name, value):
            self.values[name] = value
            self._log.info("param %s = %g", name, value)
        else:
            self._log.warning("param %s: refused %r (allowed %g..%g)", name, value, spec.minimum,
                              spec.maximum)
        self._send(name)

    def _send(self, name: str) -> None:
        spec = self._specs[name]
        wire = self._p.encode_param(spec, self.values[name])
        self._outbox.send(self._outbox.mav.param_value_encode(name.encode(), wire, spec.param_type,
                                                              len(self._order), self._order.index(name)))
