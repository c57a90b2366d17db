"""The emulated autopilot's arming and flight-mode state machine.

:class:`FlightModes` holds armed / disarmed, the flight mode and the landed-state transitions (take-off,
landing, return to launch, touchdown), with the checks a real autopilot makes before it obeys: no
arming in LAND or RTL without force, no disarm in the air without force, PX4's fresh setpoint before
OFFBOARD, no arming in a mode that needs RC (the emulated vehicles have none) nor switching to it in
the air, no take-off off the ground. It also runs the setpoint-loss failsafe and the auto-disarm
after landing. Firmware differences come from the
:class:`~sitl_harness.emulator.personalities.Personality`; the state machine knows no MAVLink numbers
and answers requests with accepted (True) or denied (False), and mode requests with an :class:`Answer`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from enum import Enum

import numpy as np

from fcs_companion.errors import ParameterError
from sitl_harness.emulator.link import MAV_SEVERITY_INFO, MAV_SEVERITY_WARNING, VehicleLog
from sitl_harness.emulator.personalities import TAKEOFF_TOLERANCE_M, Behaviour, Personality
from sitl_harness.emulator.setpoints import SetpointStream
from sitl_harness.emulator.state import Body, Clock, LandedState, SpawnState

__all__ = ["Answer", "FlightModes"]


class Answer(Enum):
    """The firmware's answer to a mode request."""

    ACCEPTED = "accepted"
    DENIED = "denied"
    TRY_LATER = "try later"  # refused for now (PX4: no fresh setpoint for OFFBOARD)


class FlightModes:
    """Arming, flight mode and landed state of one vehicle.

    Args:
        personality: the firmware's modes, behaviours and rules.
        params: the vehicle's parameter values.
        body: the true state the transitions act on (a force disarm drops it, touchdown rests it).
        setpoints: the setpoint stream (pre-stream check, loss failsafe, external-mode entry).
        home_amsl_m: altitude of home [m AMSL] (NAV_TAKEOFF's param7 may be AMSL).
        spawn: armed state and mode at start (validated against the body and the personality).
        clock: time source [s].
        say: sends a STATUSTEXT (severity, text).
        announce: sends a HEARTBEAT at once (armed state and mode are read from it).
        log: the vehicle's logger.
        watch: told (old, new) of every mode change (the safety monitor).
    """

    def __init__(self, personality: Personality, params: dict[str, float], body: Body,
                 setpoints: SetpointStream, home_amsl_m: float, spawn: SpawnState, *, clock: Clock,
                 say: Callable[[int, str], None], announce: Callable[[], None], log: VehicleLog,
                 watch: Callable[[str, str], None] | None = None) -> None:
        self._p = personality
        self._params = params
        self._body = body
        self._setpoints = setpoints
        self._home_amsl_m = home_amsl_m
        self._clock = clock
        self._say = say
        self._announce = announce
        self._log = log
        self._watch = watch
        self.armed = spawn.airborne if spawn.armed is None else bool(spawn.armed)
        if not body.on_ground and not self.armed:
            raise ParameterError("spawn.armed", spawn.armed, "True for an airborne spawn")
        mode = spawn.mode or personality.default_mode(spawn.airborne)
        if mode not in personality.modes:
            raise ParameterError("spawn.mode", mode, ", ".join(personality.modes))
        self.mode = mode
        self.alt_target_m = body.alt_m
        """Altitude held [m above home] when nothing else commands the vertical."""
        self.takeoff_target_m: float | None = None
        """Altitude a take-off climbs to [m above home] (None: not taking off)."""
        self.rtl_landing = False
        """Return to launch has arrived above home and descends."""
        self.landed_since_s: float | None = None
        """Time of the last touchdown while armed (the auto-disarm counts from it)."""
        if personality.behaviour(mode) is Behaviour.TAKEOFF and body.on_ground:
            self.takeoff_target_m = personality.takeoff_altitude_m(math.nan, home_amsl_m, params)

    # ------------------------------------------------------------------ state
    @property
    def behaviour(self) -> Behaviour:
        """What the vehicle does in its mode."""
        return self._p.behaviour(self.mode)

    @property
    def landed_state(self) -> LandedState:
        """MAV_LANDED_STATE now."""
        if self._body.on_ground:
            return LandedState.ON_GROUND
        if self.takeoff_target_m is not None and self.armed:
            return LandedState.TAKEOFF
        if self.descending():
            return LandedState.LANDING
        return LandedState.IN_AIR

    def descending(self) -> bool:
        """Armed and landing (LAND, or RTL above home)."""
        behaviour = self._p.behaviour(self.mode)
        return self.armed and (behaviour is Behaviour.LAND
                               or (behaviour is Behaviour.RTL and self.rtl_landing))

    # ------------------------------------------------------------------ requests (commands)
    def arm(self, force: bool) -> Answer:
        """Arm (already armed: accepted); denied in LAND and RTL unless forced, refused for now in a
        mode the firmware arms in only with RC (PX4's manual modes)."""
        if self.armed:
            return Answer.ACCEPTED
        if self._p.behaviour(self.mode) in (Behaviour.LAND, Behaviour.RTL) and not force:
            return Answer.DENIED
        if self.mode in self._p.rc_modes and not force:
            self._say(MAV_SEVERITY_WARNING, f"Arming refused: {self.mode} needs manual control")
            return Answer.TRY_LATER
        self.armed = True
        self.landed_since_s = None
        self.alt_target_m = self._body.alt_m
        self._say(MAV_SEVERITY_INFO, "Armed")
        self._announce()
        return Answer.ACCEPTED

    def disarm(self, force: bool) -> bool:
        """Disarm (already disarmed: accepted); denied in the air unless forced, when the vehicle drops."""
        if not self.armed:
            return True
        if not self._body.on_ground and not force:
            return False
        self._disarm("Disarmed" if self._body.on_ground else "Force disarm in flight: vehicle dropped")
        return True

    def request_mode(self, mode: str) -> Answer:
        """A mode change asked for over MAVLink: the firmware's checks, then the change."""
        p = self._p
        if mode in p.rc_modes and mode != self.mode and not self._body.on_ground:
            self._say(MAV_SEVERITY_WARNING, f"{mode} refused: no manual control")
            return Answer.TRY_LATER
        if (mode == p.external_mode and mode != self.mode and p.needs_fresh_setpoint
                and not self._setpoints.fresh()):
            self._say(MAV_SEVERITY_WARNING, f"{mode} refused: no recent setpoint")
            return Answer.TRY_LATER
        if p.behaviour(mode) is Behaviour.RTL and self._body.on_ground:
            return Answer.DENIED
        if mode != self.mode:
            self.enter(mode)
        return Answer.ACCEPTED

    def takeoff(self, param7: float) -> bool:
        """NAV_TAKEOFF: armed on the ground in a mode the firmware takes off from, to a target
        above the tolerance (from ``param7``, NaN: the firmware's default)."""
        mode = self._p.takeoff_mode(self.mode)
        if mode is None or not self.armed or not self._body.on_ground:
            return False
        target = self._p.takeoff_altitude_m(param7, self._home_amsl_m, self._params)
        if not (math.isfinite(target) and target > TAKEOFF_TOLERANCE_M):
            return False
        self.enter(mode)
        self.takeoff_target_m = target
        self._say(MAV_SEVERITY_INFO, f"Takeoff to {target:.1f} m")
        return True

    def land(self) -> bool:
        """NAV_LAND: always accepted."""
        self.enter(self._p.land_mode)
        return True

    def return_to_launch(self) -> bool:
        """NAV_RETURN_TO_LAUNCH: denied on the ground."""
        if self._body.on_ground:
            return False
        self.enter(self._p.rtl_mode)
        return True

    def override_mode(self, mode: str) -> None:
        """Put the vehicle in ``mode`` without any check (operator/orchestrator override)."""
        if mode not in self._p.modes:
            raise ParameterError("mode", mode, ", ".join(self._p.modes))
        self.enter(mode)

    def enter(self, mode: str) -> None:
        """Switch to ``mode``: targets reset, take-off and external-mode entry prepared, and a
        HEARTBEAT at once if the mode changed."""
        p = self._p
        old, self.mode = self.mode, mode
        self.takeoff_target_m = None
        self.rtl_landing = False
        self.alt_target_m = self._body.alt_m
        behaviour = p.behaviour(mode)
        if behaviour is Behaviour.TAKEOFF and self._body.on_ground:
            self.takeoff_target_m = p.takeoff_altitude_m(math.nan, self._home_amsl_m, self._params)
        if behaviour is Behaviour.EXTERNAL:
            self._setpoints.restart(p.keeps_setpoint_on_entry)
        if old != mode:
            if self._watch is not None:
                self._watch(old, mode)
            self._log.info("mode %s -> %s", old, mode)
            self._announce()  # tell everyone at once, as autopilots do

    # ------------------------------------------------------------------ events of a tick
    def check_setpoint_loss(self, now: float) -> None:
        """The setpoint-loss failsafe: in the external mode, without a setpoint for longer than the
        timeout, drop the setpoint and hold, or switch to the firmware's fallback mode."""
        if self._p.behaviour(self.mode) is not Behaviour.EXTERNAL or not self._setpoints.loss_due(now):
            return
        self._setpoints.loss_fired = True
        fallback = self._p.setpoint_loss_mode()
        self._say(MAV_SEVERITY_WARNING, f"Setpoint loss ({self._setpoints.timeout_s():g} s): "
                  + (f"switching to {fallback}" if fallback else "braking to hover"))
        self._setpoints.command = None
        self.alt_target_m = self._body.alt_m
        if fallback is not None:
            self.enter(fallback)

    def abort_takeoff(self) -> None:
        """A companion's setpoint replaced the take-off (Copter GUIDED): no more climbing, the
        vehicle holds the altitude it has (on the ground it stays there)."""
        self.takeoff_target_m = None
        self.alt_target_m = self._body.alt_m
        self._log.info("take-off ended by a setpoint at %.1f m", self._body.alt_m)

    def takeoff_reached(self, alt_m: float) -> None:
        """The take-off altitude ``alt_m`` is reached: hold it, in the firmware's next mode."""
        self.takeoff_target_m = None
        self.alt_target_m = alt_m
        next_mode = self._p.mode_after_takeoff(self.mode)
        if next_mode != self.mode:
            self.enter(next_mode)
            self.alt_target_m = alt_m

    def lifted_off(self) -> None:
        """The body left the ground."""
        self._body.on_ground = False
        self.landed_since_s = None

    def touchdown(self, now: float) -> None:
        """The body reached the ground while descending."""
        self._body.stop_on_ground()
        self.alt_target_m = 0.0
        self.rtl_landing = False
        self.landed_since_s = now
        self._say(MAV_SEVERITY_INFO, "Landing detected")

    def auto_disarm(self, now: float) -> None:
        """Disarm once the firmware's delay after touchdown has passed (a negative delay: never)."""
        if not (self.armed and self._body.on_ground and self.landed_since_s is not None):
            return
        delay = self._p.auto_disarm_delay_s(self._params)
        if delay >= 0.0 and now - self.landed_since_s >= delay:
            self._disarm("Disarmed by auto disarm on land")
            next_mode = self._p.mode_after_auto_disarm(self.mode)
            if next_mode != self.mode:
                self.enter(next_mode)

    def _disarm(self, reason: str) -> None:
        self.armed = False
        self.takeoff_target_m = None
        body = self._body
        if body.on_ground:
            body.vz_up_mps = 0.0
            body.vel_ne_mps = np.zeros(2)
        else:  # dropped out of the sky: it ends on the ground below
            body.stop_on_ground()
        self.landed_since_s = None
        self._say(MAV_SEVERITY_INFO, reason)
        self._announce()
