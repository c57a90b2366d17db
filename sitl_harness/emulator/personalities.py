"""Firmware personalities of the emulated autopilot: PX4 and ArduPilot Copter.

Everything in which the two autopilots differ, as far as a companion computer
or a ground station can see, lives here as one strategy class per firmware:
HEARTBEAT identity, flight-mode numbering (``custom_mode``), which mode
DO_SET_MODE / SET_MODE selects, which SET_POSITION_TARGET_LOCAL_NED type masks
are followed and how, the setpoint-loss failsafe (PX4 OFFBOARD: taken while
the latest setpoint is younger than COM_OF_LOSS_T, fall back to POSCTL
COM_OF_LOSS_T after the last one; ArduPilot GUIDED: stop after GUID_TIMEOUT), and the small
parameter set served over the parameter protocol. The vehicle's parts (the
mode state machine, the setpoint stream, the motion, the telemetry, the command and
parameter protocols) ask their personality and never test which firmware it is.

The module imports only the standard library and numpy, so it is cheap to unit
test; MAVLink numbers are spelled out here once, with their MAVLink names.
"""

from __future__ import annotations

import math
import struct
from abc import ABC, abstractmethod
from dataclasses import dataclass
from enum import Enum
from typing import ClassVar

import numpy as np
from numpy.typing import NDArray

from fcs_companion.core.plant import saturate
from fcs_companion.core.reference import velocity_tracking_accel
from sitl_harness.emulator.response import VelocityLoop

TAKEOFF_TOLERANCE_M = 0.15
"""A take-off must aim higher than this [m], and ends within it of its target unless the firmware
says otherwise (``Personality.takeoff_done_m``)."""

__all__ = [
    "PERSONALITIES",
    "ArduPilotCopter",
    "Behaviour",
    "HorizontalSetpoint",
    "ParamSpec",
    "Personality",
    "Px4",
    "SetpointCommand",
    "VerticalSetpoint",
    "personality_by_name",
]

FloatArray = NDArray[np.float64]

# MAVLink numbers used below (common.xml).
MAV_AUTOPILOT_GENERIC = 0
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
MAV_TYPE_QUADROTOR = 2
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9
MAV_FRAME_LOCAL_NED = 1

# POSITION_TARGET_TYPEMASK bits (a set bit means *ignore* that field).
TM_X, TM_Y, TM_Z = 0x001, 0x002, 0x004
TM_VX, TM_VY, TM_VZ = 0x008, 0x010, 0x020
TM_AX, TM_AY, TM_AZ = 0x040, 0x080, 0x100
TM_FORCE = 0x200
TM_YAW, TM_YAW_RATE = 0x400, 0x800
TM_POS_XY = TM_X | TM_Y
TM_VEL_XY = TM_VX | TM_VY
TM_ACC_XY = TM_AX | TM_AY

# Proportional gain of the emulated position loop [1/s] (position targets only).
POSITION_GAIN_PER_S = 1.0


class Behaviour(Enum):
    """What the vehicle does in a flight mode, independent of firmware."""

    STANDBY = "standby"  # manual/stabilised modes without RC: keeps still
    SINK = "sink"  # a manual position mode without RC (PX4 POSCTL): holds position, sinks to the ground
    HOLD = "hold"  # brake to hover and hold altitude (PX4 Hold, Copter LOITER/BRAKE)
    TAKEOFF = "takeoff"  # climb to the takeoff altitude, then hold
    LAND = "land"  # descend and touch down
    RTL = "rtl"  # fly home at the current altitude, then land
    EXTERNAL = "external"  # follow SET_POSITION_TARGET_LOCAL_NED (OFFBOARD / GUIDED)


class HorizontalSetpoint(Enum):
    """Which horizontal quantity a setpoint commands."""

    ACCELERATION = "acceleration"
    VELOCITY = "velocity"
    POSITION = "position"


class VerticalSetpoint(Enum):
    """Which vertical quantity a setpoint commands."""

    POSITION = "position"  # z [m, down] held
    VELOCITY = "velocity"
    ACCELERATION = "acceleration"
    NONE = "none"  # everything vertical ignored: hold the current altitude


@dataclass(frozen=True, slots=True)
class SetpointCommand:
    """A SET_POSITION_TARGET_LOCAL_NED the personality accepted, in SI units.

    Vectors are north/east (/down) in the vehicle's local frame [m, m/s, m/s^2];
    fields the type mask ignores are ``None``.
    """

    horizontal: HorizontalSetpoint
    vertical: VerticalSetpoint
    pos_ne_m: tuple[float, float] | None
    vel_ne_mps: tuple[float, float] | None
    accel_ne_mps2: tuple[float, float] | None
    z_m: float | None
    vz_mps: float | None
    az_mps2: float | None
    times_out: bool  # counts for the setpoint-loss failsafe (velocity/acceleration targets)

    def horizontal_accel(self, pos_ne_m: FloatArray, vel_ne_mps: FloatArray, amax_mps2: float,
                         vmax_mps: float, dt_s: float) -> FloatArray:
        """The horizontal acceleration fed to the plant (Eq. 2) for this tick [m/s^2].

        Acceleration targets are flown as given (limited to Amax). A velocity
        target is reached within one tick when Amax allows it, so a companion
        that sends the plant's own next velocity (docs/mavlink.md, Setpoints) sees
        exactly that velocity; an acceleration feed-forward next to a velocity
        is therefore already contained in it. Position targets go through a
        proportional loop to a velocity first.
        """
        if self.horizontal is HorizontalSetpoint.ACCELERATION:
            return saturate(self.accel_feedforward(), amax_mps2)
        return velocity_tracking_accel(self.velocity_target(pos_ne_m, vmax_mps), vel_ne_mps, amax_mps2, dt_s)

    def velocity_target(self, pos_ne_m: FloatArray, vmax_mps: float) -> FloatArray:
        """The horizontal velocity a velocity or position target asks for [m/s]: the velocity as
        given, or a proportional loop on the position error limited to Vmax."""
        if self.horizontal is HorizontalSetpoint.VELOCITY:
            assert self.vel_ne_mps is not None
            return np.asarray(self.vel_ne_mps, dtype=np.float64)
        assert self.pos_ne_m is not None
        err = np.asarray(self.pos_ne_m, dtype=np.float64) - pos_ne_m
        return saturate(POSITION_GAIN_PER_S * err, vmax_mps)

    def accel_feedforward(self) -> FloatArray:
        """The horizontal acceleration field [m/s^2] (zero when the mask ignores it)."""
        if self.accel_ne_mps2 is None:
            return np.zeros(2)
        return np.asarray(self.accel_ne_mps2, dtype=np.float64)


@dataclass(frozen=True, slots=True)
class ParamSpec:
    """One autopilot parameter served over PARAM_* (value in the parameter's own unit)."""

    name: str
    default: float
    minimum: float
    maximum: float
    integer: bool = False
    description: str = ""
    read_only: bool = False

    @property
    def param_type(self) -> int:
        """MAV_PARAM_TYPE of the parameter."""
        return MAV_PARAM_TYPE_INT32 if self.integer else MAV_PARAM_TYPE_REAL32


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


class Personality(ABC):
    """The firmware-specific half of an emulated autopilot."""

    #: CLI / log name.
    name: str
    #: HEARTBEAT.autopilot (MAV_AUTOPILOT).
    autopilot: int
    #: HEARTBEAT.type (MAV_TYPE).
    mav_type: int = MAV_TYPE_QUADROTOR
    #: AUTOPILOT_VERSION.flight_sw_version (major<<24 | minor<<16 | patch<<8 | FIRMWARE_VERSION_TYPE).
    flight_sw_version: int
    #: Extra MAV_PROTOCOL_CAPABILITY bits (parameter encoding).
    extra_capabilities: int
    #: The mode in which companion setpoints are followed.
    external_mode: str
    #: Mode names known to this firmware, in custom_mode order.
    modes: tuple[str, ...]
    #: Whether the external mode is taken only while the latest setpoint is younger than the
    #: setpoint-loss timeout (PX4 OFFBOARD; refused "temporarily" otherwise).
    needs_fresh_setpoint: bool = False
    #: Whether a setpoint streamed before entering the external mode is followed at once
    #: (PX4 OFFBOARD) or the vehicle first holds until a new target arrives (Copter GUIDED).
    keeps_setpoint_on_entry: bool = False
    #: Whether the SET_MODE message is answered with a COMMAND_ACK (command = 11), as Copter does.
    acks_set_mode_message: bool = False
    #: Whether a setpoint taken during a take-off in the external mode ends the take-off where the
    #: vehicle is (Copter GUIDED: measured on ArduCopter 4.8 SITL, one setpoint at 5 m of a 20 m
    #: take-off left it at 8.5 m; on the ground it never lifts off).
    setpoint_aborts_takeoff: bool = False
    #: The parameter holding the MAVLink system id.
    sysid_param: str
    #: Whether GLOBAL_POSITION_INT and LOCAL_POSITION_NED are streamed before anyone asks (PX4 does;
    #: ArduCopter's serial0 sends them only after a SET_MESSAGE_INTERVAL or a stream-rate request).
    streams_position_unasked: bool = True
    #: SYSTEM_TIME's interval before anyone asks [s]; None: sent only on SET_MESSAGE_INTERVAL.
    system_time_s: float | None = None
    #: The message in which the simulator reports the true state, sent only on SET_MESSAGE_INTERVAL
    #: (ArduPilot SITL: SIM_STATE, 108; PX4 SIH: HIL_STATE_QUATERNION, 115, its ground truth).
    truth_message: int
    #: Modes that need manual control (RC): without it the firmware does not arm in them and, in the
    #: air, does not switch to them on request (a failsafe may still put the vehicle there).
    rc_modes: tuple[str, ...] = ()

    # --- modes ---------------------------------------------------------------------------
    @abstractmethod
    def custom_mode(self, mode: str) -> int:
        """HEARTBEAT.custom_mode for ``mode``."""

    @abstractmethod
    def mode_from_custom(self, custom_mode: int) -> str | None:
        """The mode a SET_MODE's ``custom_mode`` selects, or None if unknown."""

    @abstractmethod
    def mode_from_do_set_mode(self, param1: float, param2: float, param3: float) -> str | None:
        """The mode MAV_CMD_DO_SET_MODE (params 1-3) selects, or None if unknown/not custom."""

    @abstractmethod
    def behaviour(self, mode: str) -> Behaviour:
        """What the vehicle does in ``mode``."""

    @abstractmethod
    def default_mode(self, airborne: bool) -> str:
        """The mode a vehicle boots (or spawns) in."""

    hold_mode: str
    land_mode: str
    rtl_mode: str

    @abstractmethod
    def takeoff_mode(self, current_mode: str) -> str | None:
        """The mode NAV_TAKEOFF puts the vehicle in, or None if takeoff is refused in ``current_mode``."""

    @abstractmethod
    def mode_after_takeoff(self, current_mode: str) -> str:
        """The mode once the takeoff altitude is reached."""

    def mode_after_auto_disarm(self, current_mode: str) -> str:
        """The mode after the auto-disarm that follows a landing."""
        return current_mode

    @abstractmethod
    def takeoff_altitude_m(self, param7: float, home_amsl_m: float, params: dict[str, float]) -> float:
        """Takeoff target [m above home] from NAV_TAKEOFF's param7 (NaN: the firmware's default)."""

    def takeoff_done_m(self, params: dict[str, float]) -> float:
        """A take-off ends (landed state IN_AIR, the next mode) this close to its target [m]; the
        next mode climbs the rest."""
        return TAKEOFF_TOLERANCE_M

    # --- setpoints and their failsafe ----------------------------------------------------
    def accepts_setpoints_in(self, mode: str) -> bool:
        """Whether a SET_POSITION_TARGET_LOCAL_NED is taken at all in ``mode`` (stream bookkeeping)."""
        return True

    @abstractmethod
    def accepts_mask(self, type_mask: int) -> bool:
        """Whether this firmware follows a setpoint with ``type_mask``."""

    def parse_setpoint(self, type_mask: int, frame: int, pos: tuple[float, float, float],
                       vel: tuple[float, float, float],
                       acc: tuple[float, float, float]) -> SetpointCommand | None:
        """Decode a SET_POSITION_TARGET_LOCAL_NED into a command, or None if it is refused."""
        if frame != MAV_FRAME_LOCAL_NED or not self.accepts_mask(type_mask):
            return None
        bits = (TM_X, TM_Y, TM_Z, TM_VX, TM_VY, TM_VZ, TM_AX, TM_AY, TM_AZ)
        if not _finite(*(v for v, bit in zip((*pos, *vel, *acc), bits, strict=True) if not type_mask & bit)):
            return None
        use_pos_xy = not type_mask & TM_POS_XY
        use_vel_xy = not type_mask & TM_VEL_XY
        use_acc_xy = not type_mask & TM_ACC_XY
        if use_vel_xy:
            horizontal = HorizontalSetpoint.VELOCITY
        elif use_acc_xy:
            horizontal = HorizontalSetpoint.ACCELERATION
        elif use_pos_xy:
            horizontal = HorizontalSetpoint.POSITION
        else:
            return None
        if not type_mask & TM_Z:
            vertical = VerticalSetpoint.POSITION
        elif not type_mask & TM_VZ:
            vertical = VerticalSetpoint.VELOCITY
        elif not type_mask & TM_AZ:
            vertical = VerticalSetpoint.ACCELERATION
        else:
            vertical = VerticalSetpoint.NONE
        return SetpointCommand(
            horizontal=horizontal,
            vertical=vertical,
            pos_ne_m=(pos[0], pos[1]) if use_pos_xy else None,
            vel_ne_mps=(vel[0], vel[1]) if use_vel_xy else None,
            accel_ne_mps2=(acc[0], acc[1]) if use_acc_xy else None,
            z_m=pos[2] if not type_mask & TM_Z else None,
            vz_mps=vel[2] if not type_mask & TM_VZ else None,
            az_mps2=acc[2] if not type_mask & TM_AZ else None,
            times_out=self.setpoint_times_out(horizontal),
        )

    def setpoint_times_out(self, horizontal: HorizontalSetpoint) -> bool:
        """Whether a setpoint of this kind is subject to the setpoint-loss failsafe."""
        return True

    @abstractmethod
    def vertical_accel_holds_altitude(self, response: str) -> bool:
        """With a vertical acceleration target: True if the vehicle holds altitude itself under the
        ``response`` (``plant`` or ``autopilot``, :mod:`~sitl_harness.emulator.response`)."""

    #: The firmware's horizontal velocity loop and airframe as measured (the ``autopilot`` response).
    velocity_loop: ClassVar[VelocityLoop]
    #: Descent rate of the land mode below its slow-down altitude, as measured [m/s].
    land_speed_mps: ClassVar[float]
    #: Descent rate in a manual position mode without RC (:attr:`Behaviour.SINK`), as measured [m/s].
    sink_speed_mps: ClassVar[float] = 0.0

    @abstractmethod
    def setpoint_loss_timeout_s(self, params: dict[str, float]) -> float:
        """Seconds without setpoints after which the failsafe acts."""

    @abstractmethod
    def setpoint_loss_mode(self) -> str | None:
        """Mode switched to on setpoint loss; None: stay in the mode and brake to hover."""

    # --- limits and parameters -----------------------------------------------------------
    param_specs: tuple[ParamSpec, ...]
    speed_param: ClassVar[str]
    """The parameter holding the horizontal speed limit Vmax [m/s]."""
    accel_param: ClassVar[str]
    """The parameter holding the horizontal acceleration limit Amax [m/s^2]."""
    climb_param: ClassVar[str]
    """The parameter holding the maximum climb rate [m/s]."""

    def speed_limit_mps(self, params: dict[str, float]) -> float:
        """Horizontal speed limit Vmax [m/s] from the parameters."""
        return params[self.speed_param]

    def accel_limit_mps2(self, params: dict[str, float]) -> float:
        """Horizontal acceleration limit Amax [m/s^2] from the parameters."""
        return params[self.accel_param]

    def climb_limit_mps(self, params: dict[str, float]) -> float:
        """Maximum climb rate [m/s] from the parameters."""
        return params[self.climb_param]

    def limit_params(self, vmax_mps: float, amax_mps2: float) -> dict[str, float]:
        """Parameter values that encode a vehicle's Vmax and Amax."""
        return {self.speed_param: vmax_mps, self.accel_param: amax_mps2}

    @abstractmethod
    def takeoff_params(self, takeoff_alt_m: float) -> dict[str, float]:
        """Parameter values that encode the default takeoff altitude [m above home]."""

    def auto_disarm_delay_s(self, params: dict[str, float]) -> float:
        """Seconds on the ground after landing before the vehicle disarms itself."""
        return 2.0

    @abstractmethod
    def encode_param(self, spec: ParamSpec, value: float) -> float:
        """PARAM_VALUE.param_value for ``value`` (the firmware's integer encoding)."""

    @abstractmethod
    def decode_param(self, spec: ParamSpec, wire_value: float) -> float:
        """The value a PARAM_SET's ``param_value`` means for ``spec``."""

    def default_params(self) -> dict[str, float]:
        """Every parameter at its default."""
        return {p.name: p.default for p in self.param_specs}


def _bytewise_encode(spec: ParamSpec, value: float) -> float:
    if not spec.integer:
        return float(value)
    return float(struct.unpack("<f", struct.pack("<i", int(value)))[0])


def _bytewise_decode(spec: ParamSpec, wire_value: float) -> float:
    if not spec.integer:
        return float(wire_value)
    return float(struct.unpack("<i", struct.pack("<f", wire_value))[0])


class Px4(Personality):
    """PX4 multicopter: OFFBOARD control, custom_mode = (sub_mode << 24) | (main_mode << 16)."""

    name = "px4"
    autopilot = MAV_AUTOPILOT_PX4
    flight_sw_version = (1 << 24) | (15 << 16) | (0 << 8) | 0xFF  # v1.15.0 official
    extra_capabilities = 0x10  # MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    external_mode = "OFFBOARD"
    speed_param = "MPC_XY_VEL_MAX"
    accel_param = "MPC_ACC_HOR_MAX"
    climb_param = "MPC_Z_VEL_MAX_UP"
    hold_mode = "AUTO.LOITER"
    land_mode = "AUTO.LAND"
    rtl_mode = "AUTO.RTL"
    needs_fresh_setpoint = True
    keeps_setpoint_on_entry = True
    sysid_param = "MAV_SYS_ID"
    truth_message = 115  # HIL_STATE_QUATERNION
    system_time_s = 1.0  # measured on PX4 SIH's onboard link (ArduCopter sends it only when asked)
    # Measured on PX4 SIH without RC: arming in POSCTL, and switching to it in the air, are
    # TEMPORARILY_REJECTED (on the ground the switch is accepted).
    rc_modes = ("MANUAL", "ALTCTL", "POSCTL")
    # Fitted to PX4 SIH's 0x0D23 step and ramp responses (tests/autopilots/response_replay.py).
    velocity_loop = VelocityLoop(kp_per_s=1.235, ki_per_s2=0.227, ff_gain=0.804, drag_per_s=0.699,
                                 lag_s=0.305)
    land_speed_mps = 0.7
    sink_speed_mps = 0.7

    #: name -> (main_mode, sub_mode) (PX4 px4_custom_mode.h).
    MODE_NUMBERS: dict[str, tuple[int, int]] = {  # noqa: RUF012 (read-only table)
        "MANUAL": (1, 0),
        "ALTCTL": (2, 0),
        "POSCTL": (3, 0),
        "AUTO.TAKEOFF": (4, 2),
        "AUTO.LOITER": (4, 3),
        "AUTO.RTL": (4, 5),
        "AUTO.LAND": (4, 6),
        "OFFBOARD": (6, 0),
    }
    modes = tuple(MODE_NUMBERS)
    _BEHAVIOUR: dict[str, Behaviour] = {  # noqa: RUF012
        "MANUAL": Behaviour.STANDBY,
        "ALTCTL": Behaviour.STANDBY,
        "POSCTL": Behaviour.SINK,  # measured on PX4 SIH without RC, after the offboard-loss fallback
        "AUTO.TAKEOFF": Behaviour.TAKEOFF,
        "AUTO.LOITER": Behaviour.HOLD,
        "AUTO.RTL": Behaviour.RTL,
        "AUTO.LAND": Behaviour.LAND,
        "OFFBOARD": Behaviour.EXTERNAL,
    }
    _BY_NUMBERS: ClassVar[dict[tuple[int, int], str]] = {v: k for k, v in MODE_NUMBERS.items()}

    param_specs = (
        ParamSpec("COM_OF_LOSS_T", 1.0, 0.0, 60.0, description="Offboard setpoint loss timeout [s]"),
        ParamSpec("COM_DISARM_LAND", 2.0, -1.0, 20.0, description="Auto-disarm delay after landing [s]"),
        ParamSpec("MPC_XY_VEL_MAX", 12.0, 0.0, 30.0, description="Max horizontal velocity [m/s]"),
        ParamSpec("MPC_ACC_HOR_MAX", 5.0, 0.5, 30.0, description="Max horizontal acceleration [m/s^2]"),
        ParamSpec("MPC_Z_VEL_MAX_UP", 3.0, 0.5, 8.0, description="Max climb rate [m/s]"),
        ParamSpec("MIS_TAKEOFF_ALT", 2.5, 0.0, 100.0, description="Takeoff altitude [m above home]"),
        ParamSpec("SYS_HITL", 0, 0, 2, integer=True, description="Hardware in the loop (always 0)"),
        ParamSpec("MAV_SYS_ID", 1, 1, 250, integer=True, description="MAVLink system id", read_only=True),
        ParamSpec("NAV_MC_ALT_RAD", 0.8, 0.05, 5.0, description="MC altitude acceptance radius [m]"),
    )

    def custom_mode(self, mode: str) -> int:
        main, sub = self.MODE_NUMBERS[mode]
        return (sub << 24) | (main << 16)

    def mode_from_custom(self, custom_mode: int) -> str | None:
        main = (custom_mode >> 16) & 0xFF
        sub = (custom_mode >> 24) & 0xFF
        return self._BY_NUMBERS.get((main, sub))

    def mode_from_do_set_mode(self, param1: float, param2: float, param3: float) -> str | None:
        if not _finite(param1, param2) or not int(param1) & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        sub = int(param3) if math.isfinite(param3) else 0
        return self._BY_NUMBERS.get((int(param2), sub))

    def behaviour(self, mode: str) -> Behaviour:
        return self._BEHAVIOUR[mode]

    def default_mode(self, airborne: bool) -> str:
        # Measured on PX4 SIH: it boots in Hold (AUTO.LOITER).
        return "AUTO.LOITER"

    def takeoff_mode(self, current_mode: str) -> str | None:
        return "AUTO.TAKEOFF"

    def mode_after_takeoff(self, current_mode: str) -> str:
        return "AUTO.LOITER"

    def mode_after_auto_disarm(self, current_mode: str) -> str:
        # Measured on PX4 SIH: disarmed after AUTO.LAND, the vehicle is in Hold and can arm again.
        return "AUTO.LOITER"

    def takeoff_done_m(self, params: dict[str, float]) -> float:
        # AUTO.TAKEOFF is over within NAV_MC_ALT_RAD, and AUTO.LOITER climbs on to MIS_TAKEOFF_ALT:
        # the companions' engage on PX4 SIH came 0.9-1.2 m short of 20 m.
        return params["NAV_MC_ALT_RAD"]

    def takeoff_altitude_m(self, param7: float, home_amsl_m: float, params: dict[str, float]) -> float:
        # PX4's NAV_TAKEOFF param7 is AMSL; MAVSDK sends NaN and sets MIS_TAKEOFF_ALT instead.
        if math.isfinite(param7) and param7 > home_amsl_m:
            return param7 - home_amsl_m
        return params["MIS_TAKEOFF_ALT"]

    def accepts_mask(self, type_mask: int) -> bool:
        return not type_mask & TM_FORCE

    def vertical_accel_holds_altitude(self, response: str) -> bool:
        # Measured on PX4 SIH: with accel-only targets the vertical axis is open loop.
        return False

    def setpoint_loss_timeout_s(self, params: dict[str, float]) -> float:
        return params["COM_OF_LOSS_T"]

    def setpoint_loss_mode(self) -> str | None:
        # COM_OBL_RC_ACT's default (0, Position mode), as PX4 SIH without RC does it.
        return "POSCTL"

    def takeoff_params(self, takeoff_alt_m: float) -> dict[str, float]:
        return {"MIS_TAKEOFF_ALT": takeoff_alt_m}

    def auto_disarm_delay_s(self, params: dict[str, float]) -> float:
        return params["COM_DISARM_LAND"]

    def encode_param(self, spec: ParamSpec, value: float) -> float:
        return _bytewise_encode(spec, value)

    def decode_param(self, spec: ParamSpec, wire_value: float) -> float:
        return _bytewise_decode(spec, wire_value)


class ArduPilotCopter(Personality):
    """ArduPilot Copter: GUIDED control, custom_mode = the Copter mode number."""

    name = "ardupilot"
    autopilot = MAV_AUTOPILOT_ARDUPILOTMEGA
    flight_sw_version = (4 << 24) | (8 << 16) | (0 << 8) | 0x00  # v4.8.0-dev, as the SITL tested reports
    extra_capabilities = 0x20000  # MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    external_mode = "GUIDED"
    speed_param = "WP_SPD"
    accel_param = "WP_ACC"
    climb_param = "PILOT_SPD_UP"
    hold_mode = "LOITER"
    land_mode = "LAND"
    rtl_mode = "RTL"
    acks_set_mode_message = True
    setpoint_aborts_takeoff = True
    sysid_param = "MAV_SYSID"
    truth_message = 108  # SIM_STATE
    streams_position_unasked = False  # measured on ArduCopter SITL's serial0
    # Fitted to ArduCopter SITL's 0x0C07 and 0x0C3F step and ramp responses (response_replay.py).
    velocity_loop = VelocityLoop(kp_per_s=3.095, ki_per_s2=0.0, ff_gain=0.765, drag_per_s=0.002,
                                 lag_s=0.422)
    land_speed_mps = 0.5

    MODE_NUMBERS: dict[str, int] = {  # noqa: RUF012
        "STABILIZE": 0,
        "ALT_HOLD": 2,
        "GUIDED": 4,
        "LOITER": 5,
        "RTL": 6,
        "LAND": 9,
        "POSHOLD": 16,
        "BRAKE": 17,
    }
    modes = tuple(MODE_NUMBERS)
    _BEHAVIOUR: dict[str, Behaviour] = {  # noqa: RUF012
        "STABILIZE": Behaviour.STANDBY,
        "ALT_HOLD": Behaviour.STANDBY,
        "GUIDED": Behaviour.EXTERNAL,
        "LOITER": Behaviour.HOLD,
        "RTL": Behaviour.RTL,
        "LAND": Behaviour.LAND,
        "POSHOLD": Behaviour.HOLD,
        "BRAKE": Behaviour.HOLD,
    }
    _BY_NUMBER: ClassVar[dict[int, str]] = {v: k for k, v in MODE_NUMBERS.items()}
    #: Masks Copter's GUIDED handles (mode_guided.cpp / GCS_MAVLink_Copter.cpp), yaw bits aside.
    _ACCEPTED_CORE_MASKS = frozenset({
        0x0C3F & 0x1FF,  # acceleration only (4.2+)
        0x0DC7 & 0x1FF,  # velocity only
        0x0C07 & 0x1FF,  # velocity + acceleration feed-forward
        0x0DF8 & 0x1FF,  # position only
        0x0DC0 & 0x1FF,  # position + velocity
        0x0C00 & 0x1FF,  # position + velocity + acceleration
    })

    param_specs = (
        ParamSpec("GUID_TIMEOUT", 3.0, 0.1, 5.0, description="Guided velocity/accel target timeout [s]"),
        # The names and SI units of ArduCopter 4.7 and later, as ArduCopter 4.8 SITL lists them (4.6 and
        # earlier: WPNAV_SPEED, WPNAV_ACCEL [cm/s, cm/s^2], PILOT_SPEED_UP, PILOT_TKOFF_ALT, SYSID_THISMAV).
        ParamSpec("WP_SPD", 10.0, 0.2, 20.0, description="Horizontal speed limit [m/s]"),
        ParamSpec("WP_ACC", 2.5, 0.5, 20.0, description="Horizontal acceleration limit [m/s^2]"),
        ParamSpec("PILOT_SPD_UP", 2.5, 0.5, 5.0, description="Max climb rate [m/s]"),
        ParamSpec("PILOT_TKO_ALT_M", 0.0, 0.0, 10.0, description="Default takeoff altitude [m]"),
        ParamSpec("MAV_SYSID", 1, 1, 255, integer=True, description="MAVLink system id", read_only=True),
        ParamSpec("FRAME_CLASS", 1, 0, 20, integer=True, description="Frame class (1 = quad)"),
    )

    def custom_mode(self, mode: str) -> int:
        return self.MODE_NUMBERS[mode]

    def mode_from_custom(self, custom_mode: int) -> str | None:
        return self._BY_NUMBER.get(custom_mode)

    def mode_from_do_set_mode(self, param1: float, param2: float, param3: float) -> str | None:
        if not _finite(param1, param2) or not int(param1) & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        return self._BY_NUMBER.get(int(param2))

    def behaviour(self, mode: str) -> Behaviour:
        return self._BEHAVIOUR[mode]

    def default_mode(self, airborne: bool) -> str:
        return "LOITER" if airborne else "STABILIZE"

    def takeoff_mode(self, current_mode: str) -> str | None:
        # Copter takes off by command only in GUIDED (and stays in it).
        return "GUIDED" if current_mode == "GUIDED" else None

    def mode_after_takeoff(self, current_mode: str) -> str:
        return current_mode

    def takeoff_altitude_m(self, param7: float, home_amsl_m: float, params: dict[str, float]) -> float:
        # Copter's NAV_TAKEOFF param7 is relative to home.
        if math.isfinite(param7) and param7 > 0.0:
            return param7
        return params["PILOT_TKO_ALT_M"]

    def accepts_setpoints_in(self, mode: str) -> bool:
        return mode == self.external_mode

    def accepts_mask(self, type_mask: int) -> bool:
        return (type_mask & 0x1FF) in self._ACCEPTED_CORE_MASKS and not type_mask & TM_FORCE

    def setpoint_times_out(self, horizontal: HorizontalSetpoint) -> bool:
        # GUID_TIMEOUT applies to velocity and acceleration targets; position targets stay.
        return horizontal is not HorizontalSetpoint.POSITION

    def vertical_accel_holds_altitude(self, response: str) -> bool:
        # Measured on ArduCopter SITL: accel-only targets leave z free, the climb rate persists. The
        # paper's plant keeps the formation altitude, so that response holds it.
        return response == "plant"

    def setpoint_loss_timeout_s(self, params: dict[str, float]) -> float:
        return params["GUID_TIMEOUT"]

    def setpoint_loss_mode(self) -> str | None:
        return None

    def takeoff_params(self, takeoff_alt_m: float) -> dict[str, float]:
        # The parameter only goes to 10 m; higher take-offs come with NAV_TAKEOFF's param7.
        return {"PILOT_TKO_ALT_M": min(takeoff_alt_m, 10.0)}

    def auto_disarm_delay_s(self, params: dict[str, float]) -> float:
        return 1.0

    def encode_param(self, spec: ParamSpec, value: float) -> float:
        return float(value)  # C cast

    def decode_param(self, spec: ParamSpec, wire_value: float) -> float:
        return float(round(wire_value)) if spec.integer else float(wire_value)


PERSONALITIES: dict[str, type[Personality]] = {"px4": Px4, "ardupilot": ArduPilotCopter}


def personality_by_name(name: str) -> Personality:
    """A fresh personality for ``px4`` or ``ardupilot``."""
    try:
        return PERSONALITIES[name]()
    except KeyError:
        raise ValueError(f"unknown personality {name!r} (known: {', '.join(PERSONALITIES)})") from None
