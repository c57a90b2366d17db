"""What the emulated autopilot hears from its own companion computer.

An autopilot only routes its companion's messages; the emulator also keeps two of them, which the
swarm orchestrator reads: the companion's phase (the custom_mode of its HEARTBEAT) and its escape count
(the FCS_ESC NAMED_VALUE_INT). Messages of other vehicles' companions are ignored.
"""

from __future__ import annotations

from typing import Any

from fcs_companion.mavlink.packets import PacketError, decode_escape_count
from sitl_harness.emulator.state import VehicleStats

__all__ = ["COMPANION_COMPID", "CompanionReports"]

COMPANION_COMPID = 191  # MAV_COMP_ID_ONBOARD_COMPUTER


class CompanionReports:
    """The own companion's last phase and escape count.

    Args:
        sysid: the vehicle's system id (its companion shares it).
        stats: counts an FCS_ESC with an unusable value.
    """

    def __init__(self, sysid: int, stats: VehicleStats) -> None:
        self._sysid = sysid
        self._stats = stats
        self.phase: int | None = None
        """custom_mode of the last HEARTBEAT from this vehicle's own companion (its phase)."""
        self.escapes: int | None = None
        """The last FCS_ESC from this vehicle's own companion: its escape events so far (None: none heard)."""

    def _own(self, msg: Any) -> bool:
        return bool(msg.get_srcSystem() == self._sysid and msg.get_srcComponent() == COMPANION_COMPID)

    def on_heartbeat(self, msg: Any) -> None:
        """A HEARTBEAT from anyone: the own companion's gives its phase."""
        if self._own(msg):
            self.phase = int(msg.custom_mode)

    def on_named_value_int(self, msg: Any) -> None:
        """A NAMED_VALUE_INT from anyone: the own companion's FCS_ESC gives its escape count."""
        if not self._own(msg):
            return
        try:
            count = decode_escape_count(msg)
        except PacketError:
            self._stats.rejected_telemetry += 1
            return
        if count is not None:
            self.escapes = count
