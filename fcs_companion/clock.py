"""Injected time sources, so tests and the lock-step harness decide what time it is.

Components take a clock instead of reading ``time.monotonic`` themselves. The
daemon calls ``clock.monotonic()``; the emulated vehicles call ``clock()``;
:class:`ManualClock` answers both, so one manual clock can drive either.
"""

from __future__ import annotations

import time
from typing import Protocol

from fcs_companion.errors import ParameterError

__all__ = ["Clock", "ManualClock", "WallClock"]


class Clock(Protocol):
    """A monotonic time source [s]."""

    def monotonic(self) -> float:
        """Seconds on a clock that never goes back."""
        ...


class WallClock:
    """The machine's monotonic clock."""

    def monotonic(self) -> float:
        return time.monotonic()

    def __call__(self) -> float:
        return time.monotonic()


class ManualClock:
    """A clock that moves only when told to (tests, the lock-step orchestrator)."""

    def __init__(self, start_s: float = 0.0) -> None:
        self._now_s = float(start_s)

    def monotonic(self) -> float:
        return self._now_s

    def __call__(self) -> float:
        return self._now_s

    def advance(self, dt_s: float) -> float:
        """Move time forward by ``dt_s`` [s]; returns the new time."""
        if not dt_s >= 0.0:
            raise ParameterError("dt_s", dt_s, ">= 0 (a monotonic clock cannot go back)")
        self._now_s += dt_s
        return self._now_s

    def set(self, t_s: float) -> None:
        """Jump forward to ``t_s`` [s]."""
        if not t_s >= self._now_s:
            raise ParameterError("t_s", t_s, f">= {self._now_s} (a monotonic clock cannot go back)")
        self._now_s = float(t_s)
