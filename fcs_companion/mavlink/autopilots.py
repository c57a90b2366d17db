"""Firmware differences as strategy classes: PX4 OFFBOARD and ArduPilot Copter GUIDED.

One object per autopilot flavour knows how to recognise its mode in a
HEARTBEAT, how to ask for it, which end-action commands it takes and how a
setpoint is laid out (type_mask and fields). The daemon never branches on the
firmware itself; it asks the strategy. docs/mavlink.md gives the
numbers used here.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import Any, Literal

from fcs_companion.mavlink.link import mavlink
from fcs_companion.mavlink.packets import Setpoint, command_long

__all__ = [
    "ARDUPILOT_LAYOUTS",
    "ARDUPILOT_MASK_ACCEL",
    "ARDUPILOT_MASK_VELOCITY",
    "ARDUPILOT_MASK_VELOCITY_ACCEL",
    "PX4_MASK_VELOCITY_ACCEL_Z",
    "ArduPilotGuided",
    "AutopilotStrategy",
    "EndAction",
    "Px4Offboard",
    "detect",
]

EndAction = Literal["hold", "land", "rtl", "mission"]
ArduPilotLayout = Literal["velocity-accel", "accel"]
ARDUPILOT_LAYOUTS: tuple[str, ...] = ("velocity-accel", "accel")
"""The ArduPilot setpoint layouts, the default first (docs/mavlink.md, "Setpoints")."""

# type_mask bits: 1 means *ignore* (MAVLink POSITION_TARGET_TYPEMASK).
_X, _Y, _Z = 0x001, 0x002, 0x004
_VX, _VY, _VZ = 0x008, 0x010, 0x020
_AX, _AY, _AZ = 0x040, 0x080, 0x100
_YAW, _YAW_RATE = 0x400, 0x800

PX4_MASK_VELOCITY_ACCEL_Z = _X | _Y | _VZ | _AZ | _YAW | _YAW_RATE
"""0x0D23: z position, horizontal velocity + acceleration feed-forward (PX4 closes z itself)."""
ARDUPILOT_MASK_ACCEL = _X | _Y | _Z | _VX | _VY | _VZ | _YAW | _YAW_RATE
"""0x0C3F: acceleration only (ArduCopter 4.2+ holds altitude itself)."""
ARDUPILOT_MASK_VELOCITY_ACCEL = _X | _Y | _Z | _YAW | _YAW_RATE
"""0x0C07: velocity + acceleration (vz from the companion's altitude loop)."""
ARDUPILOT_MASK_VELOCITY = _X | _Y | _Z | _AX | _AY | _AZ | _YAW | _YAW_RATE
"""0x0DC7: velocity only (every ArduCopter version)."""

_CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED  # 1
ALT_DEADBAND_M = 0.1
"""ArduPilot ``velocity-accel``: altitude errors up to this are left to the autopilot [m]."""


class AutopilotStrategy(ABC):
    """What the companion needs to know about one autopilot flavour."""

    name: str
    """Human-readable firmware name."""
    autopilot_id: int
    """HEARTBEAT.autopilot value (MAV_AUTOPILOT_*)."""
    mode_name: str
    """Name of the mode the companion controls the vehicle in."""
    setpoint_timeout_s: float
    """The autopilot's default fallback after this long without a setpoint [s]."""
    hold_pull_per_s: float
    """Gain of the hold's pull onto its reference position [1/s] (docs/mavlink.md, "Hold"): zero for
    an autopilot that closes a position loop of its own under velocity targets."""
    track_pull_per_s: float = 0.0
    """Gain of the navigating pull back onto V_ref's track [1/s] (docs/mavlink.md, "Track pull"): zero
    for an autopilot that closes a position loop of its own under velocity targets."""
    hold_unwind_s: float = 1.0
    """Time constant of the fading pull that keeps a vehicle where it came to rest while the
    autopilot's velocity integrator unwinds: its P gain over its I gain [s]."""
    alt_trim_per_s: float = 0.0
    """Gain of the slow trim on the z position target [1/s] (docs/mavlink.md, "Altitude trim"):
    zero for a layout whose vz already comes from the companion's own altitude loop."""

    @abstractmethod
    def is_controlled_mode(self, base_mode: int, custom_mode: int) -> bool:
        """True when a HEARTBEAT's mode fields show the companion's mode."""

    @abstractmethod
    def controlled_custom_mode(self) -> int:
        """HEARTBEAT.custom_mode of the controlled mode."""

    @abstractmethod
    def mode_request(self, target_system: int) -> Any:
        """The command that asks for the controlled mode."""

    @abstractmethod
    def end_action_command(self, action: EndAction, target_system: int) -> Any | None:
        """The command for a land / rtl / mission end action (None for hold)."""

    @abstractmethod
    def setpoint(self, *, alt_target_m: float, alt_m: float | None, vel_next_ne_mps: tuple[float, float],
                 accel_ne_mps2: tuple[float, float]) -> Setpoint:
        """The setpoint for one control tick.

        Args:
            alt_target_m: the formation's altitude above the mission origin [m].
            alt_m: the vehicle's own altitude [m] (None if unknown).
            vel_next_ne_mps: the FCM's own next velocity (plant model, Eq. 2) [m/s].
            accel_ne_mps2: the FCM's commanded acceleration [m/s^2].
        """

    def describe_mode(self, base_mode: int, custom_mode: int) -> str:
        """A short text for logs, e.g. ``OFFBOARD`` or ``custom 0x30000``."""
        if self.is_controlled_mode(base_mode, custom_mode):
            return self.mode_name
        return f"custom {custom_mode:#x}" if base_mode & _CUSTOM else f"base {base_mode:#x}"


class Px4Offboard(AutopilotStrategy):
    """PX4 in OFFBOARD: velocity + acceleration feed-forward with z position held.

    PX4 accepts accel-only targets but leaves the vertical axis open loop
    (docs/mavlink.md, measured in SIH), so z is sent as a position PX4 closes itself.
    """

    name = "PX4"
    autopilot_id = mavlink.MAV_AUTOPILOT_PX4  # 12
    mode_name = "OFFBOARD"
    setpoint_timeout_s = 1.0  # COM_OF_LOSS_T default
    # Velocity targets are flown by the velocity loop alone, whose integrator (wound up against the
    # airframe's drag in cruise) carries the vehicle on after a stop: the companion closes position.
    hold_pull_per_s = 0.8
    # Navigating, the velocity loop flies PX4's velocity estimate, which PX4 SIH had off the true
    # velocity by up to 0.6 m/s across the path for seconds; only a position pull answers that.
    track_pull_per_s = 1.5
    hold_unwind_s = 4.5  # MPC_XY_VEL_P_ACC 1.8 / MPC_XY_VEL_I_ACC 0.4 (PX4's defaults)
    # z is a position in PX4's local frame, whose origin is its EKF's, not the mission's: the trim
    # closes the gap the companion measures between the two (0.9 m seen on PX4 SIH).
    alt_trim_per_s = 0.2
    MAIN_OFFBOARD = 6
    MAIN_AUTO = 4
    SUB_AUTO_MISSION = 4

    def is_controlled_mode(self, base_mode: int, custom_mode: int) -> bool:
        return bool(base_mode & _CUSTOM) and ((custom_mode >> 16) & 0xFF) == self.MAIN_OFFBOARD

    def controlled_custom_mode(self) -> int:
        return self.MAIN_OFFBOARD << 16

    def mode_request(self, target_system: int) -> Any:
        return command_long(target_system, mavlink.MAV_CMD_DO_SET_MODE, (_CUSTOM, self.MAIN_OFFBOARD))

    def end_action_command(self, action: EndAction, target_system: int) -> Any | None:
        nan = math.nan
        if action == "land":  # NaN lat/lon/yaw: land here, keep heading
            return command_long(target_system, mavlink.MAV_CMD_NAV_LAND, (0, 0, 0, nan, nan, nan, nan))
        if action == "rtl":
            return command_long(target_system, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH)
        if action == "mission":
            return command_long(target_system, mavlink.MAV_CMD_DO_SET_MODE,
                                (_CUSTOM, self.MAIN_AUTO, self.SUB_AUTO_MISSION))
        return None

    def setpoint(self, *, alt_target_m: float, alt_m: float | None, vel_next_ne_mps: tuple[float, float],
                 accel_ne_mps2: tuple[float, float]) -> Setpoint:
        return Setpoint(type_mask=PX4_MASK_VELOCITY_ACCEL_Z, z=-alt_target_m,
                        vx=vel_next_ne_mps[0], vy=vel_next_ne_mps[1],
                        afx=accel_ne_mps2[0], afy=accel_ne_mps2[1])


class ArduPilotGuided(AutopilotStrategy):
    """ArduPilot Copter in GUIDED.

    Args:
        layout: ``accel`` - accel-only 0x0C3F (firmware 4.2+; the autopilot
            holds altitude); ``velocity-accel`` - 0x0C07 with vz from a
            proportional altitude loop in the companion.
        alt_gain_per_s: altitude loop gain of ``velocity-accel`` [1/s].
        max_climb_mps: its vz limit [m/s].
    """

    name = "ArduPilot"
    autopilot_id = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA  # 3
    mode_name = "GUIDED"
    setpoint_timeout_s = 3.0  # GUID_TIMEOUT default
    # GUIDED integrates velocity targets into a position target and closes position itself: a second
    # position loop in the companion made SITL ring through the hold (3 m/s back, 6.5 s to settle).
    hold_pull_per_s = 0.0
    GUIDED = 4
    AUTO = 3

    def __init__(self, layout: ArduPilotLayout = "velocity-accel", alt_gain_per_s: float = 1.0,
                 max_climb_mps: float = 2.0) -> None:
        if layout not in ARDUPILOT_LAYOUTS:
            raise ValueError(f"unknown ArduPilot setpoint layout {layout!r}")
        self.layout = layout
        self.alt_gain_per_s = alt_gain_per_s
        self.max_climb_mps = max_climb_mps

    def is_controlled_mode(self, base_mode: int, custom_mode: int) -> bool:
        return bool(base_mode & _CUSTOM) and custom_mode == self.GUIDED

    def controlled_custom_mode(self) -> int:
        return self.GUIDED

    def mode_request(self, target_system: int) -> Any:
        return command_long(target_system, mavlink.MAV_CMD_DO_SET_MODE, (_CUSTOM, self.GUIDED))

    def end_action_command(self, action: EndAction, target_system: int) -> Any | None:
        if action == "land":  # ArduPilot: lat/lon 0 means "here"
            return command_long(target_system, mavlink.MAV_CMD_NAV_LAND)
        if action == "rtl":
            return command_long(target_system, mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH)
        if action == "mission":
            return command_long(target_system, mavlink.MAV_CMD_DO_SET_MODE, (_CUSTOM, self.AUTO))
        return None

    @property
    def type_mask(self) -> int:
        return ARDUPILOT_MASK_ACCEL if self.layout == "accel" else ARDUPILOT_MASK_VELOCITY_ACCEL

    def setpoint(self, *, alt_target_m: float, alt_m: float | None, vel_next_ne_mps: tuple[float, float],
                 accel_ne_mps2: tuple[float, float]) -> Setpoint:
        vz = 0.0
        if self.layout == "velocity-accel" and alt_m is not None:
            # A dead band: within it the autopilot holds its altitude by itself (vz = 0), so the
            # loop does not chase GPS noise and the quantisation of the reported altitude.
            err = alt_target_m - alt_m
            beyond = err - max(-ALT_DEADBAND_M, min(ALT_DEADBAND_M, err))
            vz = -self.alt_gain_per_s * beyond  # NED: climb is negative vz
            vz = max(-self.max_climb_mps, min(self.max_climb_mps, vz))
        return Setpoint(type_mask=self.type_mask, z=-alt_target_m,
                        vx=vel_next_ne_mps[0], vy=vel_next_ne_mps[1], vz=vz,
                        afx=accel_ne_mps2[0], afy=accel_ne_mps2[1], afz=0.0)


def detect(autopilot: int, ardupilot_layout: ArduPilotLayout = "velocity-accel") -> AutopilotStrategy | None:
    """The strategy for a HEARTBEAT.autopilot value (12 PX4, 3 ArduPilotMega), None if unsupported."""
    if autopilot == mavlink.MAV_AUTOPILOT_PX4:
        return Px4Offboard()
    if autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return ArduPilotGuided(ardupilot_layout)
    return None
