"""The companion's setpoint stream as the emulated autopilot keeps it.

:class:`SetpointStream` takes SET_POSITION_TARGET_LOCAL_NED, lets the personality decode it into a
:class:`~sitl_harness.emulator.personalities.SetpointCommand` (or refuse it), and keeps the timing the
firmware's rules need: whether the latest setpoint is fresh (PX4 takes OFFBOARD only while it is
younger than COM_OF_LOSS_T) and when the setpoint-loss failsafe is due (COM_OF_LOSS_T / GUID_TIMEOUT).
What the vehicle does with the command is :mod:`sitl_harness.emulator.motion`'s job; switching modes
on loss is :mod:`sitl_harness.emulator.modes`'.
"""

from __future__ import annotations

import math
from typing import Any

from sitl_harness.emulator.personalities import Personality, SetpointCommand
from sitl_harness.emulator.state import Clock, VehicleStats

__all__ = ["SetpointStream"]


class SetpointStream:
    """The setpoint the vehicle follows and the timing of its stream.

    Args:
        personality: decodes setpoints and gives the loss timeout and the pre-stream time.
        params: the vehicle's parameter values (the timeout is one of them).
        clock: time source [s].
        stats: counters of setpoints taken and refused.
        start_s: when the vehicle started [s] (the loss timer runs from it).
    """

    def __init__(self, personality: Personality, params: dict[str, float], clock: Clock,
                 stats: VehicleStats, start_s: float) -> None:
        self._personality = personality
        self._params = params
        self._clock = clock
        self._stats = stats
        self.command: SetpointCommand | None = None
        """The setpoint being followed (None: none, or dropped by the failsafe or a mode entry)."""
        self.last_boot_ms: int | None = None
        """time_boot_ms of the last SET_POSITION_TARGET_LOCAL_NED received, taken or not."""
        self.loss_fired = False
        """The failsafe acted since the last setpoint or entry into the external mode."""
        self._last_s = -math.inf  # when the latest setpoint was taken
        self._ref_s = start_s  # last setpoint or entry into the external mode

    def timeout_s(self) -> float:
        """Seconds without setpoints after which the failsafe acts."""
        return self._personality.setpoint_loss_timeout_s(self._params)

    def receive(self, msg: Any, mode: str) -> None:
        """A SET_POSITION_TARGET_LOCAL_NED for this vehicle, in flight mode ``mode``."""
        self._stats.setpoints += 1
        self.last_boot_ms = int(msg.time_boot_ms)
        now = self._clock()
        cmd = None
        p = self._personality
        if p.accepts_setpoints_in(mode):
            cmd = p.parse_setpoint(msg.type_mask, msg.coordinate_frame, (msg.x, msg.y, msg.z),
                                   (msg.vx, msg.vy, msg.vz), (msg.afx, msg.afy, msg.afz))
        if cmd is None:
            self._stats.rejected_setpoints += 1
            return
        self._last_s = now
        self.command = cmd
        self._ref_s = now
        self.loss_fired = False

    def fresh(self) -> bool:
        """Whether the latest setpoint taken is younger than the loss timeout (PX4's condition for
        OFFBOARD: one setpoint is enough, as MAVSDK's "set one setpoint, then start" relies on)."""
        return self._clock() - self._last_s <= self.timeout_s()

    def restart(self, keep_command: bool) -> None:
        """Entry into the external mode: the loss timer starts again, and the last setpoint is
        followed on (``keep_command``) or dropped until a new one arrives."""
        self._ref_s = self._clock()
        self.loss_fired = False
        if not keep_command:
            self.command = None

    def loss_due(self, now: float) -> bool:
        """Whether the setpoint-loss failsafe must act at ``now`` (in the external mode)."""
        if self.loss_fired:
            return False
        if self.command is not None and not self.command.times_out:
            return False
        if self.command is None and self._personality.setpoint_loss_mode() is None:
            return False  # nothing to time out: the vehicle already holds
        return now - self._ref_s > self.timeout_s()
