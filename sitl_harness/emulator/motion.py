"""How the emulated vehicle moves in one tick: setpoint following and the flight modes' motions.

Horizontal motion is the plant model of Eq. 2-3 (:func:`fcs_companion.core.plant.plant_step`) and
nothing else; :class:`Motion` only chooses the acceleration fed to it (the companion's setpoint in the
external mode, flying home in RTL, braking to hover otherwise) and draws the velocity disturbance. In
the external mode the configured response decides how a velocity setpoint becomes that acceleration:
reached within one tick (``plant``) or through the firmware's measured velocity loop (``autopilot``,
:mod:`~sitl_harness.emulator.response`).
The vertical axis is a first-order altitude loop with the take-off, landing and setpoint targets; it
reports take-off completion, lift-off and touchdown to the mode state machine.
"""

from __future__ import annotations

import numpy as np

from fcs_companion.core.plant import hold_accelerations, plant_step, saturate, velocity_disturbance
from sitl_harness.emulator.modes import FlightModes
from sitl_harness.emulator.personalities import (
    Behaviour,
    HorizontalSetpoint,
    Personality,
    SetpointCommand,
    VerticalSetpoint,
)
from sitl_harness.emulator.response import VelocityFollower
from sitl_harness.emulator.setpoints import SetpointStream
from sitl_harness.emulator.state import Body, FloatArray, VehicleConfig

__all__ = ["GROUND_EPS_M", "RTL_ARRIVAL_M", "Motion"]

GROUND_EPS_M = 0.02
"""Climbing from the ground, the vehicle is airborne above this altitude [m]."""
RTL_ARRIVAL_M = 0.5
"""Return to launch descends once this close to home [m] (and slower than 0.5 m/s)."""


def _speed(vel_ne: FloatArray) -> float:
    return float(np.hypot(vel_ne[0], vel_ne[1]))


class Motion:
    """One vehicle's physics.

    Args:
        personality: the firmware's limits (from the parameters) and vertical rules.
        config: vertical limits and gains, and the disturbance.
        params: the vehicle's parameter values.
        body: the true state it moves.
        modes: the mode state machine (targets, and the transitions motion causes).
        setpoints: the setpoint followed in the external mode.
        rng: the disturbance's random stream, drawn once every tick.
    """

    def __init__(self, personality: Personality, config: VehicleConfig, params: dict[str, float],
                 body: Body, modes: FlightModes, setpoints: SetpointStream, rng: np.random.Generator) -> None:
        self._p = personality
        self._config = config
        self._params = params
        self._body = body
        self._modes = modes
        self._setpoints = setpoints
        self._rng = rng
        self._follower: VelocityFollower | None = None
        if config.response == "autopilot":
            self._follower = VelocityFollower(personality.velocity_loop)

    @property
    def vmax_mps(self) -> float:
        """Current horizontal speed limit [m/s] (from the parameters)."""
        return self._p.speed_limit_mps(self._params)

    @property
    def amax_mps2(self) -> float:
        """Current horizontal acceleration limit [m/s^2] (from the parameters)."""
        return self._p.accel_limit_mps2(self._params)

    @property
    def land_speed_mps(self) -> float:
        """Descent rate when landing [m/s]: the configured one, else the firmware's."""
        configured = self._config.land_speed_mps
        return self._p.land_speed_mps if configured is None else configured

    def draw_disturbance(self) -> FloatArray:
        """This tick's velocity disturbance [m/s; north-east]; drawn every tick whatever the state,
        so the random stream does not depend on it."""
        return velocity_disturbance(self._rng, self.vmax_mps, self._config.disturbance)[0]

    def step_vertical(self, dt_s: float, now: float) -> None:
        """The altitude loop for one tick, with lift-off and touchdown."""
        cfg, body, modes = self._config, self._body, self._modes
        if not modes.armed:
            body.vz_up_mps = 0.0
            return
        vz_cmd: float | None = None
        target = modes.alt_target_m
        cmd = self._setpoints.command
        if modes.takeoff_target_m is not None:
            target = modes.takeoff_target_m
            if abs(body.alt_m - target) < self._p.takeoff_done_m(self._params):
                modes.takeoff_reached(target)
        elif modes.descending():
            vz_cmd = -self.land_speed_mps
        elif modes.behaviour is Behaviour.SINK:
            vz_cmd = -self._p.sink_speed_mps
        elif modes.behaviour is Behaviour.EXTERNAL and cmd is not None:
            if cmd.vertical is VerticalSetpoint.POSITION and cmd.z_m is not None:
                target = modes.alt_target_m = -cmd.z_m
            elif cmd.vertical is VerticalSetpoint.VELOCITY and cmd.vz_mps is not None:
                vz_cmd = -cmd.vz_mps
            elif (cmd.vertical is VerticalSetpoint.ACCELERATION and cmd.az_mps2 is not None
                  and not self._p.vertical_accel_holds_altitude(self._config.response)):
                vz_cmd = body.vz_up_mps - cmd.az_mps2 * dt_s  # open loop, as PX4 with accel-only
        if vz_cmd is None:
            vz_cmd = cfg.climb_gain_per_s * (target - body.alt_m)
        vz_up_max = min(cfg.vz_max_mps, self._p.climb_limit_mps(self._params))
        body.vz_up_mps = float(np.clip(vz_cmd, -cfg.vz_max_mps, vz_up_max))
        if body.on_ground and body.vz_up_mps <= 0.0:
            body.vz_up_mps = 0.0
            return
        body.alt_m += body.vz_up_mps * dt_s
        if body.on_ground and body.alt_m > GROUND_EPS_M:
            modes.lifted_off()
        if not body.on_ground and body.alt_m <= 0.0 and body.vz_up_mps <= 0.0:
            modes.touchdown(now)

    def step_horizontal(self, dt_s: float, disturbance: FloatArray) -> None:
        """The plant step (Eq. 2-3) for one tick; on the ground the vehicle stays put."""
        body = self._body
        if body.on_ground:
            body.vel_ne_mps = np.zeros(2)
            return
        accel = self._horizontal_accel(dt_s)
        pos, vel = plant_step(body.pos_ne_m[None, :], body.vel_ne_mps[None, :], accel[None, :],
                              self.vmax_mps, dt_s, disturbance[None, :])
        body.pos_ne_m, body.vel_ne_mps = pos[0], vel[0]

    def _horizontal_accel(self, dt_s: float) -> FloatArray:
        body, modes = self._body, self._modes
        behaviour = modes.behaviour
        amax, vmax = self.amax_mps2, self.vmax_mps
        cmd = self._setpoints.command
        if behaviour is Behaviour.EXTERNAL and cmd is not None and modes.takeoff_target_m is None:
            if self._follower is not None:
                return self._autopilot_accel(cmd, amax, vmax, dt_s)
            return cmd.horizontal_accel(body.pos_ne_m - body.home_ne_m, body.vel_ne_mps, amax, vmax, dt_s)
        if self._follower is not None:
            self._follower.reset()
        if behaviour is Behaviour.RTL and not modes.rtl_landing:
            err = body.home_ne_m - body.pos_ne_m
            if float(np.hypot(*err)) < RTL_ARRIVAL_M and _speed(body.vel_ne_mps) < 0.5:
                modes.rtl_landing = True
            else:
                vel_sp = saturate(err, vmax)
                return saturate((vel_sp - body.vel_ne_mps) / dt_s, amax)
        return hold_accelerations(body.vel_ne_mps, amax, dt_s)

    def _autopilot_accel(self, cmd: SetpointCommand, amax: float, vmax: float, dt_s: float) -> FloatArray:
        """The firmware's answer to the setpoint: acceleration targets limited to Amax and flown
        through the airframe's lag (the speed limit is the plant step's), velocity and position
        targets through the measured velocity loop, the setpoint limited to Vmax as the firmware
        limits it."""
        assert self._follower is not None
        body = self._body
        if cmd.horizontal is HorizontalSetpoint.ACCELERATION:
            return self._follower.acceleration(saturate(cmd.accel_feedforward(), amax), body.vel_ne_mps, dt_s)
        vel_sp = saturate(cmd.velocity_target(body.pos_ne_m - body.home_ne_m, vmax), vmax)
        return self._follower.velocity(vel_sp, cmd.accel_feedforward(), body.vel_ne_mps, amax, dt_s)
