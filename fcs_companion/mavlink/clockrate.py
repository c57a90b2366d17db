"""How fast the autopilot's clock runs against the companion's, from the stamps of its messages.

On the wall clock every timeout and rate of the daemon is measured in wall seconds: the 10 Hz
setpoint stream, the position and heartbeat timeouts, the pre-stream, the tick watchdog. A SITL
autopilot run with a speed-up (ArduPilot's ``--speedup 3``, PX4's ``PX4_SIM_SPEED_FACTOR``) lives on
a faster clock: its vehicle flies three simulated seconds per wall second while the companion still
streams ten setpoints per *wall* second, so each setpoint is held three times as long as the FCM
assumed, and GUID_TIMEOUT / COM_OF_LOSS_T run out three times sooner. The companion cannot follow
that clock on the wall clock, so it refuses to fly it: the daemon engages no vehicle, and holds one
it was navigating, while the autopilot's clock runs off its own by more than the tolerance. Lock-step
(``--lockstep``) takes the companion's whole clock from SYSTEM_TIME instead, and is the way to fly a
sped-up simulator.

The rate is the autopilot's ``time_boot_ms`` advance over the wall time between the first and the last
stamp of a sliding window of several seconds, so the transport's jitter (tens of milliseconds) moves
it by about 1 %. A stamp that goes back (the autopilot rebooted) starts the window anew.
"""

from __future__ import annotations

import collections

__all__ = ["ClockRate"]


class ClockRate:
    """The autopilot clock's rate against the companion's wall clock.

    Args:
        window_s: the wall time the estimate spans [s]; no verdict before it is covered.
        tolerance: the largest relative difference still taken as the same clock (0.3: 0.7x to 1.43x; a loaded
            machine runs a 1x SITL a little slow, a speed-up of 2 or more is refused).
    """

    def __init__(self, window_s: float = 5.0, tolerance: float = 0.3) -> None:
        if not window_s > 0.0 or not 0.0 < tolerance < 1.0:
            raise ValueError("window_s must be > 0 and tolerance in (0, 1)")
        self.window_s = window_s
        self.tolerance = tolerance
        self._stamps: collections.deque[tuple[float, int]] = collections.deque()
        self.restarts = 0
        """Times the autopilot's clock went back (a reboot), which restarts the estimate."""

    def on_stamp(self, boot_ms: int, wall_s: float) -> None:
        """One autopilot message's ``time_boot_ms``, received at ``wall_s`` on the companion's clock."""
        stamps = self._stamps
        if stamps and boot_ms < stamps[-1][1]:
            stamps.clear()
            self.restarts += 1
        stamps.append((wall_s, boot_ms))
        while len(stamps) > 2 and stamps[1][0] <= wall_s - self.window_s:
            stamps.popleft()

    @property
    def rate(self) -> float | None:
        """Autopilot seconds per companion second over the window (None: not covered yet)."""
        if len(self._stamps) < 2:
            return None
        (w0, b0), (w1, b1) = self._stamps[0], self._stamps[-1]
        span_s = w1 - w0
        if span_s < self.window_s:
            return None
        return (b1 - b0) / 1000.0 / span_s

    @property
    def mismatched(self) -> bool:
        """The autopilot's clock runs off the companion's by more than the tolerance."""
        rate = self.rate
        return rate is not None and not (1.0 - self.tolerance) <= rate <= 1.0 / (1.0 - self.tolerance)
