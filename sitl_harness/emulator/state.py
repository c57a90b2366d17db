"""What an emulated vehicle is and how it starts: its configuration, spawn, true state and counters.

Plain data shared by the vehicle's parts: :class:`VehicleConfig` and :class:`SpawnState` come in from
the user, :class:`Body` is the true kinematic state the parts move, :class:`VehicleState` is the
snapshot the swarm orchestrator scores, and :class:`VehicleStats` counts what came in and was refused.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from numpy.typing import NDArray

from fcs_companion.errors import ParameterError
from sitl_harness.emulator.response import RESPONSES

__all__ = ["Body", "Clock", "FloatArray", "LandedState", "SpawnState", "VehicleConfig", "VehicleState",
           "VehicleStats"]

FloatArray = NDArray[np.float64]
Clock = Callable[[], float]
"""A time source [s]; every timeout and timestamp of a vehicle reads it."""


class LandedState(IntEnum):
    """MAV_LANDED_STATE as reported in EXTENDED_SYS_STATE."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


@dataclass(frozen=True, slots=True)
class VehicleConfig:
    """How one emulated vehicle flies (limits, timing, noise).

    Attributes:
        vmax_mps: horizontal speed limit Vmax of Eq. 2 [m/s] (becomes MPC_XY_VEL_MAX / WP_SPD).
        amax_mps2: horizontal acceleration limit Amax [m/s^2] (MPC_ACC_HOR_MAX / WP_ACC).
        takeoff_alt_m: default takeoff altitude [m above home] (MIS_TAKEOFF_ALT / PILOT_TKO_ALT_M).
        rate_hz: control and default telemetry rate [Hz].
        disturbance: per-tick velocity disturbance, uniform over the disc of radius
            disturbance·Vmax (Experiment 5, :func:`~fcs_companion.core.plant.velocity_disturbance`),
            added to the flown velocity [fraction of Vmax].
        gps_pos_noise_m: standard deviation of the reported position's Gaussian noise [m].
        gps_vel_noise_mps: standard deviation of the reported velocity's Gaussian noise [m/s].
        vz_max_mps: vertical speed limit [m/s].
        climb_gain_per_s: first-order gain of the altitude loop [1/s].
        land_speed_mps: descent rate when landing [m/s]; None: the personality's, as measured on the
            real autopilot.
        response: how a horizontal velocity setpoint is followed: ``plant`` (Eq. 2-3 exactly) or
            ``autopilot`` (the firmware's measured velocity loop, :mod:`~sitl_harness.emulator.response`).
    """

    vmax_mps: float = 10.0
    amax_mps2: float = 5.0
    takeoff_alt_m: float = 5.0
    rate_hz: float = 10.0
    disturbance: float = 0.0
    gps_pos_noise_m: float = 0.0
    gps_vel_noise_mps: float = 0.0
    vz_max_mps: float = 3.0
    climb_gain_per_s: float = 1.0
    land_speed_mps: float | None = None
    response: str = "plant"

    def __post_init__(self) -> None:
        checks = (("vmax_mps", self.vmax_mps > 0), ("amax_mps2", self.amax_mps2 > 0),
                  ("takeoff_alt_m", self.takeoff_alt_m > 0), ("rate_hz", 0 < self.rate_hz <= 100),
                  ("disturbance", 0 <= self.disturbance <= 1),
                  ("gps_pos_noise_m", self.gps_pos_noise_m >= 0),
                  ("gps_vel_noise_mps", self.gps_vel_noise_mps >= 0),
                  ("vz_max_mps", self.vz_max_mps > 0), ("climb_gain_per_s", self.climb_gain_per_s > 0),
                  ("land_speed_mps", self.land_speed_mps is None or self.land_speed_mps > 0))
        for name, ok in checks:
            value = getattr(self, name)
            if value is not None and not (ok and math.isfinite(value)):
                raise ParameterError(name, value, "a finite value in range")
        if self.response not in RESPONSES:
            raise ParameterError("response", self.response, f"one of {', '.join(RESPONSES)}")


@dataclass(frozen=True, slots=True)
class SpawnState:
    """Where and how a vehicle starts.

    Attributes:
        pos_ne_m: [m; north-east about the frame origin]; home is the ground below it.
        vel_ne_mps: [m/s; north-east] (ignored on the ground).
        alt_m: [m above home]; if ``airborne`` and 0, the config's takeoff altitude.
        airborne: start flying (armed) instead of on the ground.
        mode: flight mode name of the personality (e.g. ``OFFBOARD``, ``GUIDED``);
            None: the firmware's default for the ground / the air.
        armed: None: armed iff airborne.
    """

    pos_ne_m: tuple[float, float] = (0.0, 0.0)
    vel_ne_mps: tuple[float, float] = (0.0, 0.0)
    alt_m: float = 0.0
    airborne: bool = False
    mode: str | None = None
    armed: bool | None = None


@dataclass(slots=True)
class Body:
    """The vehicle's true (noise-free) kinematic state, moved by the setpoint follower and the
    mode state machine.

    Attributes:
        home_ne_m: [m; north-east about the frame origin]; the ground below the spawn position.
        pos_ne_m: [m; north-east about the frame origin].
        vel_ne_mps: [m/s; north-east], including the disturbance flown this tick.
        alt_m: [m above home].
        vz_up_mps: climb rate [m/s, up positive].
        on_ground: resting on the ground (not moving).
    """

    home_ne_m: FloatArray
    pos_ne_m: FloatArray
    vel_ne_mps: FloatArray
    alt_m: float
    vz_up_mps: float
    on_ground: bool

    @classmethod
    def spawned(cls, spawn: SpawnState, takeoff_alt_m: float) -> Body:
        """The body at ``spawn``: on the ground at rest, or in the air at the spawn's altitude
        (the default take-off altitude if it gives none) and velocity."""
        home = np.asarray(spawn.pos_ne_m, dtype=np.float64).copy()
        body = cls(home_ne_m=home, pos_ne_m=home.copy(), vel_ne_mps=np.zeros(2), alt_m=0.0,
                   vz_up_mps=0.0, on_ground=not spawn.airborne)
        if spawn.airborne:
            body.alt_m = spawn.alt_m if spawn.alt_m > 0 else takeoff_alt_m
            body.vel_ne_mps = np.asarray(spawn.vel_ne_mps, dtype=np.float64).copy()
        return body

    def stop_on_ground(self) -> None:
        """Come to rest on the ground below (touchdown, or a vehicle dropped by a force disarm)."""
        self.alt_m = 0.0
        self.vz_up_mps = 0.0
        self.vel_ne_mps = np.zeros(2)
        self.on_ground = True


@dataclass(frozen=True, slots=True)
class VehicleState:
    """A snapshot of a vehicle's true (noise-free) state.

    Attributes:
        time_s: clock time of the snapshot [s].
        pos_ne_m: [m; north-east about the frame origin].
        vel_ne_mps: [m/s; north-east], including the disturbance flown this tick.
        alt_m: [m above home / the frame origin's altitude].
        vz_up_mps: climb rate [m/s, up positive].
        armed, mode, landed_state: the autopilot's state.
    """

    time_s: float
    pos_ne_m: FloatArray
    vel_ne_mps: FloatArray
    alt_m: float
    vz_up_mps: float
    armed: bool
    mode: str
    landed_state: LandedState


@dataclass(slots=True)
class VehicleStats:
    """Counters of what a vehicle received and refused."""

    datagrams: int = 0
    messages: int = 0
    bad_packets: int = 0  # undecodable bytes (bad CRC, unknown id, garbage, truncation)
    foreign: int = 0  # well-formed but addressed to someone else
    commands: int = 0
    setpoints: int = 0
    rejected_setpoints: int = 0  # wrong frame, unsupported mask, non-finite, wrong mode
    rejected_telemetry: int = 0  # the own companion's FCS_ESC with an unusable value
