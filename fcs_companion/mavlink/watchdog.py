"""The control tick's watchdog: a tick that comes several periods late sends the vehicle to a hold.

The ticks of a healthy loop start at most 1.5 control periods apart (an own position triggers one
at once; the fallback timer runs 1.5 periods after the last). A tick that starts more than
:data:`OVERRUN_PERIODS` periods after the one before shows the loop stalled (a tick or a read that
took that long, swapping, a stopped process): the positions it works from are old, and the
setpoints the autopilot followed meanwhile were older still. From that tick on the daemon sends its
hold setpoints (brake and hover) instead of the FCM's and requests no mode, until the ticks have
been on time (at most :data:`ON_TIME_PERIODS` apart) for :data:`RECOVER_PERIODS` periods in a row.

A loop that stops altogether runs no tick to notice it: that is systemd's watchdog's job, which
hears ``WATCHDOG=1`` only while :meth:`TickWatchdog.on_time` (:mod:`fcs_companion.mavlink.sdnotify`).
In lock-step the clock only moves between ticks, so no tick can overrun: the watchdog is off.
"""

from __future__ import annotations

import enum
import math

__all__ = ["ON_TIME_PERIODS", "OVERRUN_PERIODS", "RECOVER_PERIODS", "TickWatchdog", "Verdict"]

OVERRUN_PERIODS = 5.0
"""A tick starting more than this many control periods after the last one is an overrun."""
ON_TIME_PERIODS = 2.0
"""A tick at most this many periods after the last one is on time."""
RECOVER_PERIODS = 20.0
"""After an overrun the hold lasts until the ticks have been on time this many periods."""


class Verdict(enum.Enum):
    """What one tick changed."""

    NONE = 0
    TRIPPED = 1
    """An overrun: hold from this tick on."""
    RECOVERED = 2
    """On time long enough: back to normal."""


class TickWatchdog:
    """Judges each control tick's start time against the one before.

    Args:
        period_s: the control period [s].
        enabled: False: never trips (lock-step).
    """

    def __init__(self, period_s: float, enabled: bool = True) -> None:
        self.period_s = period_s
        self.enabled = enabled
        self.tripped = False
        self.overruns = 0
        """Ticks that came more than OVERRUN_PERIODS late, since start."""
        self.last_gap_s = 0.0
        """Time between the last two ticks [s]."""
        self.worst_gap_s = 0.0
        self._last_tick_s = -math.inf
        self._on_time_since_s = -math.inf

    @property
    def overrun_s(self) -> float:
        return OVERRUN_PERIODS * self.period_s

    def on_tick(self, now: float) -> Verdict:
        """A tick starts at ``now``; returns whether it trips or ends the hold."""
        gap = now - self._last_tick_s
        first = self._last_tick_s == -math.inf
        self._last_tick_s = now
        if first or not self.enabled:
            self._on_time_since_s = now
            return Verdict.NONE
        self.last_gap_s = gap
        self.worst_gap_s = max(self.worst_gap_s, gap)
        if gap > self.overrun_s:
            self.overruns += 1
            self._on_time_since_s = math.inf
            if not self.tripped:
                self.tripped = True
                return Verdict.TRIPPED
            return Verdict.NONE
        if gap > ON_TIME_PERIODS * self.period_s:
            self._on_time_since_s = math.inf
            return Verdict.NONE
        if self._on_time_since_s == math.inf:
            self._on_time_since_s = now - gap  # the streak starts with the tick before this one
        # (1 us of slack: twenty periods added up in floating point fall short of twenty periods)
        if self.tripped and now - self._on_time_since_s >= RECOVER_PERIODS * self.period_s - 1e-6:
            self.tripped = False
            return Verdict.RECOVERED
        return Verdict.NONE

    def on_time(self, now: float) -> bool:
        """The ticks run on time: the last one was no overrun and the next is not overdue yet."""
        if not self.enabled:
            return True
        return self.last_gap_s <= self.overrun_s and now - self._last_tick_s <= self.overrun_s
