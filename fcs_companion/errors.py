"""The exception tree of fcs-companion.

Every error the package raises on purpose derives from :class:`FcsError`::

    FcsError
    ├── ParameterError(ValueError)   a parameter value outside its allowed range
    ├── MissionError(ValueError)     a mission file that cannot be used
    │   └── sitl_harness.experiments.definition.ExperimentError   an experiment definition that cannot be used
    ├── LinkError(OSError)           a MAVLink connection that cannot be opened or used
    └── sitl_harness.swarm.companions.SwarmError(RuntimeError)   a swarm run that cannot start or go on

(``fcs_companion.mavlink.packets.PacketError`` is internal: a rejected packet is counted,
never raised out of the daemon.)

Errors carry their facts as fields, so callers (the CLIs, the task controller)
can format them for their audience instead of parsing strings.
"""

from __future__ import annotations

__all__ = ["FcsError", "LinkError", "MissionError", "ParameterError"]


class FcsError(Exception):
    """Root of every error raised on purpose by fcs-companion."""


class ParameterError(FcsError, ValueError):
    """A parameter value outside its allowed range.

    Attributes:
        name: the parameter's name, e.g. ``separation_radius_m``.
        value: the refused value.
        allowed: a human-readable statement of what is allowed.
    """

    def __init__(self, name: str, value: object, allowed: str) -> None:
        self.name = name
        self.value = value
        self.allowed = allowed
        super().__init__(f"{name}={value!r} is not allowed: {allowed}")


class MissionError(FcsError, ValueError):
    """A mission file that cannot be used.

    Attributes:
        problems: one entry per problem found, each already phrased for a
            person: ``file:line: field.path: what is wrong (what is allowed)``.
    """

    def __init__(self, problems: list[str]) -> None:
        self.problems = list(problems)
        super().__init__("\n".join(self.problems) if self.problems else "invalid mission")


class LinkError(FcsError, OSError):
    """A MAVLink connection that cannot be opened or used.

    Attributes:
        connection: the pymavlink connection string.
        reason: why it failed.
    """

    def __init__(self, connection: str, reason: str) -> None:
        self.connection = connection
        self.reason = reason
        super().__init__(f"{connection}: {reason}")
