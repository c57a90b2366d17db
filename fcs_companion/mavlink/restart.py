"""Whether the companion came up with its vehicle already flying, and so must not take it by itself.

A companion that starts while its vehicle is armed and in the air is a restart in flight (a crash
under systemd's ``Restart=on-failure``, a reboot of the companion computer): the autopilot has
usually left OFFBOARD for its failsafe (PX4), or still is in GUIDED (ArduPilot, which stays there when
its companion dies); asking for the mode again, or flying on in it, would take the vehicle back every
time a crash-looping daemon came up. So the daemon streams its hold setpoints (the operator can
switch at once), requests the mode only if the mission's ``companion.reengage_after_restart`` allows
it or the operator writes FCS_ENGAGE, and navigates only then or once the operator has selected the
mode (:meth:`StartInFlight.release`).

"In the air" is the autopilot's EXTENDED_SYS_STATE ``landed_state`` IN_AIR or LANDING (TAKEOFF is an
operator's take-off under way, which a normal start waits out anyway). An autopilot that sends no
EXTENDED_SYS_STATE is judged by the HEARTBEAT's armed flag and the altitude: armed and near the
formation altitude is flying.

The same facts decide when a normal start may navigate (:meth:`StartInFlight.wait_for_flight`): armed,
``landed_state`` IN_AIR (ArduCopter and PX4 report TAKEOFF until their take-off is complete), or, from an
autopilot that sends no EXTENDED_SYS_STATE, near the formation altitude.
"""

from __future__ import annotations

from fcs_companion.mavlink.link import mavlink

__all__ = ["AIRBORNE_LANDED_STATES", "StartInFlight"]

AIRBORNE_LANDED_STATES = frozenset({mavlink.MAV_LANDED_STATE_IN_AIR, mavlink.MAV_LANDED_STATE_LANDING})


class StartInFlight:
    """What the companion saw of its vehicle when it came up, judged once per process.

    Args:
        reengage: the mission's ``companion.reengage_after_restart``.
    """

    def __init__(self, reengage: bool) -> None:
        self.reengage = reengage
        self.armed = False
        self.landed_state: int | None = None
        """The last EXTENDED_SYS_STATE landed_state (None: the autopilot sent none)."""
        self.in_flight: bool | None = None
        """The judgement: the vehicle was flying when the companion came up (None: not judged yet)."""
        self.released = False
        """The operator wrote FCS_ENGAGE: their word replaces the judgement."""

    def on_heartbeat(self, base_mode: int) -> None:
        self.armed = bool(base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    def on_extended_sys_state(self, landed_state: int) -> None:
        self.landed_state = int(landed_state)

    @property
    def _reports_landed_state(self) -> bool:
        """The autopilot tells its landed state (an EXTENDED_SYS_STATE other than UNDEFINED came)."""
        return self.landed_state is not None and self.landed_state != mavlink.MAV_LANDED_STATE_UNDEFINED

    def airborne(self, at_altitude: bool) -> bool:
        """Flying now, from the last HEARTBEAT and EXTENDED_SYS_STATE (or the altitude without one)."""
        if not self.armed:
            return False
        if self._reports_landed_state:
            return self.landed_state in AIRBORNE_LANDED_STATES
        return at_altitude

    def wait_for_flight(self, at_altitude: bool) -> str:
        """What the vehicle must still do before the companion may navigate it, for the operator's
        STATUSTEXT ("" when nothing: armed, in the air and its take-off complete)."""
        if not self.armed:
            return "arming"
        if not self._reports_landed_state:
            return "" if at_altitude else "formation altitude"
        state = self.landed_state
        if state == mavlink.MAV_LANDED_STATE_IN_AIR:
            return ""
        if state == mavlink.MAV_LANDED_STATE_TAKEOFF:
            return "take-off to complete"
        if state == mavlink.MAV_LANDED_STATE_LANDING:
            return "landing to end"
        return "take-off"

    def judge(self, at_altitude: bool) -> bool:
        """Judge once (later calls return the first answer): was the vehicle flying at start?"""
        if self.in_flight is None:
            self.in_flight = self.airborne(at_altitude)
        return self.in_flight

    def release(self) -> None:
        """The operator re-armed the companion (FCS_ENGAGE) or selected the mode: no more waiting."""
        self.released = True

    @property
    def holds_back(self) -> bool:
        """The companion must not request the mode itself: it came up in flight and nothing allows it."""
        return bool(self.in_flight) and not (self.reengage or self.released)

    def describe(self) -> str:
        """How the vehicle was judged to be flying (for the STATUSTEXT and log)."""
        if self._reports_landed_state:
            how = "landing" if self.landed_state == mavlink.MAV_LANDED_STATE_LANDING else "in air"
            return f"armed, {how}"
        return "armed, at altitude"
