"""Pure encode/decode of every message the companion sends or reads (no I/O, no state).

GLOBAL_POSITION_INT is turned into a local state about the mission origin with
the same geodesy as the batch engine (:mod:`fcs_companion.geodesy`), so its
wire quantisation (1e-7 deg, 1 mm, 1 cm/s) is exactly what the FCM sees.
Everything here is MAVLink 2 ``common``; docs/mavlink.md lists the messages.
"""

from __future__ import annotations

import functools
import math
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fcs_companion.errors import FcsError
from fcs_companion.geodesy import GpiFields, LocalFrame, decode_gpi, encode_gpi
from fcs_companion.mavlink.fastgpi import FIELDS
from fcs_companion.mavlink.link import mavlink

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

__all__ = [
    "AUTOPILOT_COMPID",
    "COMPANION_COMPID",
    "ESCAPES_NAME",
    "FORMATION_NAME",
    "PacketError",
    "RawPosition",
    "Setpoint",
    "VehicleState",
    "check_positions",
    "command_long",
    "companion_heartbeat",
    "decode_escape_count",
    "decode_fields",
    "decode_formation",
    "decode_global_position",
    "encode_global_position",
    "escape_count_message",
    "fields_of",
    "formation_message",
    "param_value",
    "position_problem",
    "relay_global_position",
    "set_message_interval",
    "setpoint_message",
    "statustext",
    "text_of",
]

AUTOPILOT_COMPID = mavlink.MAV_COMP_ID_AUTOPILOT1  # 1
COMPANION_COMPID = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
FORMATION_NAME = "FCS_FORM"
"""NAMED_VALUE_INT name carrying a vehicle's formation index (into the mission's formations)."""
ESCAPES_NAME = "FCS_ESC"
"""NAMED_VALUE_INT name carrying the companion's escape events since it started (Eq. 15-17)."""

_INT32_MAX = 2**31 - 1
_UINT16_MAX = 65535
_FLOAT32_MAX = float(np.finfo(np.float32).max)
_MAX_ALT_MM = 20_000_000  # 20 km AMSL: above this a GLOBAL_POSITION_INT is nonsense for a multirotor
_MIN_ALT_MM = -1_000_000
_MAX_RANGE_M = 1_000_000.0  # a swarm more than 1000 km from its origin is a corrupted position


class PacketError(FcsError, ValueError):
    """A received message whose content cannot be used.

    Attributes:
        reason: short counter key, e.g. ``bad_field``.
        detail: what was wrong, for the log.
    """

    def __init__(self, reason: str, detail: str) -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}")


@dataclass(frozen=True, slots=True)
class VehicleState:
    """A vehicle's state as a GLOBAL_POSITION_INT carried it, in the mission's local frame."""

    sysid: int
    time_boot_ms: int
    """The sender's time since boot [ms]."""
    pos_ne_m: tuple[float, float]
    """[m; north-east about the mission origin]."""
    alt_m: float
    """Altitude above the mission origin [m] (= -down)."""
    vel_ne_mps: tuple[float, float]
    """[m/s; north-east]."""
    vz_mps: float
    """Vertical speed [m/s; down positive]."""


@dataclass(frozen=True, slots=True)
class RawPosition:
    """A checked GLOBAL_POSITION_INT, still in wire units (a peer table entry as it is inspected)."""

    sysid: int
    time_boot_ms: int
    fields: tuple[int, int, int, int, int, int, int]
    """lat, lon [1e-7 deg], alt, relative_alt [mm], vx, vy, vz [cm/s]."""
    approx_ne_m: tuple[float, float]
    """Flat earth about the origin (~0.5 % of the distance): for the plausibility checks."""


_EARTH_RADIUS_M = 6_371_000.0
_M_PER_E7_DEG = math.pi / 180.0 * 1e-7 * _EARTH_RADIUS_M
_PROBLEMS = ("lat out of range", "lon out of range", "lat = lon = 0 (no position fix)", "alt out of range",
             "relative_alt/time_boot_ms out of range", "velocity above the physical maximum",
             "more than 1000 km from the origin")
"""What :func:`check_positions` finds wrong, in the order it is looked for (problem code k + 1)."""


@functools.lru_cache(maxsize=16)
def _flat_origin(frame: LocalFrame) -> tuple[float, int, float]:
    """The origin in wire units and cos(latitude), for the flat-earth check (once per frame, not per peer)."""
    return frame.lat_deg * 1e7, round(frame.lon_deg * 1e7), math.cos(math.radians(frame.lat_deg))


@functools.lru_cache(maxsize=16)
def _field_bounds(max_speed_mps: float | None) -> tuple[IntArray, IntArray]:
    """Per-column (low, high) of usable wire fields, columns as ``FIELDS``: problems 1, 2, 4, 5, 6."""
    # integer fields: |v| > lim exactly when |v| > floor(lim)
    v = 2**62 if max_speed_mps is None else math.floor(max_speed_mps * 100.0)
    lo = np.array([0, -900_000_000, -1_800_000_000, _MIN_ALT_MM, -_INT32_MAX, -v, -v, -v], dtype=np.int64)
    hi = np.array([2**62, 900_000_000, 1_800_000_000, _MAX_ALT_MM, _INT32_MAX, v, v, v], dtype=np.int64)
    return lo, hi


# The problem (1 + index into _PROBLEMS) of a field outside its bounds, columns as FIELDS.
_COLUMN_PROBLEM = np.array([5, 1, 2, 4, 5, 6, 6, 6], dtype=np.int8)
_NO_PROBLEM = np.int8(len(_PROBLEMS) + 1)


def check_positions(frame: LocalFrame, fields: IntArray,
                    max_speed_mps: float | None = None) -> tuple[NDArray[np.int8], FloatArray]:
    """Check GLOBAL_POSITION_INT fields without converting them, many at once.

    Args:
        fields: (M, 8) wire integers, columns :data:`~fcs_companion.mavlink.fastgpi.FIELDS`.
        max_speed_mps: velocity fields above this are rejected.

    Returns:
        ``(problem, approx_ne_m)``: per row 0 when usable, else 1 + the index of
        the first problem in ``_PROBLEMS`` (see :func:`position_problem`); and the
        flat-earth north/east about the origin, (M, 2) [m].
    """
    lat, lon = fields[:, 1], fields[:, 2]
    lat0, lon0, cos_lat0 = _flat_origin(frame)
    approx = np.empty((len(fields), 2))
    north, east = approx[:, 0], approx[:, 1]
    np.multiply(lat - lat0, _M_PER_E7_DEG, out=north)
    dlon = (lon - lon0 + 1_800_000_000) % 3_600_000_000 - 1_800_000_000
    np.multiply(dlon, _M_PER_E7_DEG * cos_lat0, out=east)
    lo, hi = _field_bounds(max_speed_mps)
    # Few passes over the whole batch (the daemon runs them cold, once per drain): the first
    # problem of a row is the smallest code among its out-of-bounds fields, no fix and range.
    problem = np.where((fields < lo) | (fields > hi), _COLUMN_PROBLEM, _NO_PROBLEM).min(axis=1)
    no_fix = (lat == 0) & (lon == 0)
    problem[no_fix] = np.minimum(problem[no_fix], 3)
    problem[(north * north + east * east > _MAX_RANGE_M * _MAX_RANGE_M) & (problem == _NO_PROBLEM)] = 7
    problem[problem == _NO_PROBLEM] = 0
    return problem, approx


def position_problem(code: int, row: ArrayLike) -> str:
    """The log text of a :func:`check_positions` problem code for one row of fields."""
    return f"{_PROBLEMS[code - 1]} (fields {[int(v) for v in np.asarray(row)]})"


def fields_of(msg: Any) -> IntArray:
    """A decoded GLOBAL_POSITION_INT's fields as one (1, 8) row.

    Raises:
        PacketError: ``bad_field`` for missing or non-integer fields.
    """
    try:
        row = [int(getattr(msg, name)) for name in FIELDS]
        return np.array([row], dtype=np.int64)
    except (AttributeError, TypeError, ValueError, OverflowError) as exc:
        raise PacketError("bad_field", f"unreadable field: {exc}") from None


def decode_fields(frame: LocalFrame, fields: IntArray) -> tuple[FloatArray, FloatArray]:
    """Exact local (pos_ned_m, vel_ned_mps), each (M, 3), for (M, 8) checked wire fields, in one call."""
    pos, vel = decode_gpi(frame, GpiFields(*(fields[:, k] for k in range(1, 8))))
    return pos.reshape(-1, 3), vel.reshape(-1, 3)


def decode_global_position(frame: LocalFrame, msg: Any, max_speed_mps: float | None = None) -> VehicleState:
    """GLOBAL_POSITION_INT to a local state (checked by :func:`check_positions`).

    Raises:
        PacketError: ``bad_field`` for missing, non-integer, out-of-range or
            non-finite fields (including lat = lon = 0, "no fix"), or when the
            position does not convert to a finite local position.
    """
    fields = fields_of(msg)
    problem, _ = check_positions(frame, fields, max_speed_mps)
    if problem[0]:
        raise PacketError("bad_field", position_problem(int(problem[0]), fields[0]))
    pos, vel = decode_fields(frame, fields)
    if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(vel))):
        raise PacketError("bad_field", "position does not convert to a finite local position")
    n, e, d = (float(x) for x in pos[0])
    sysid = int(msg.get_srcSystem()) if hasattr(msg, "get_srcSystem") else 0
    return VehicleState(sysid=sysid, time_boot_ms=int(fields[0, 0]), pos_ne_m=(n, e), alt_m=-d,
                        vel_ne_mps=(float(vel[0, 0]), float(vel[0, 1])), vz_mps=float(vel[0, 2]))


def encode_global_position(frame: LocalFrame, time_boot_ms: int, pos_ne_m: tuple[float, float], alt_m: float,
                           vel_ne_mps: tuple[float, float], vz_mps: float = 0.0,
                           hdg_cdeg: int = _UINT16_MAX) -> Any:
    """A GLOBAL_POSITION_INT for a local state (rounded to the wire's resolution)."""
    f = encode_gpi(frame, np.array([pos_ne_m[0], pos_ne_m[1], -alt_m]),
                   np.array([vel_ne_mps[0], vel_ne_mps[1], vz_mps]))
    return mavlink.MAVLink_global_position_int_message(
        int(time_boot_ms) & 0xFFFFFFFF, int(f.lat), int(f.lon), int(f.alt), int(f.relative_alt),
        int(f.vx), int(f.vy), int(f.vz), int(hdg_cdeg))


def relay_global_position(msg: Any) -> Any:
    """A copy of a received GLOBAL_POSITION_INT, to be re-sent (and re-signed) on the swarm link."""
    return mavlink.MAVLink_global_position_int_message(
        msg.time_boot_ms, msg.lat, msg.lon, msg.alt, msg.relative_alt, msg.vx, msg.vy, msg.vz, msg.hdg)


@dataclass(frozen=True, slots=True)
class Setpoint:
    """The fields of a SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED).

    ``type_mask`` bits mean *ignore* (bit 0 x ... bit 8 afz, bit 10 yaw, bit 11
    yaw rate). Positions [m], velocities [m/s], accelerations [m/s^2], NED.
    """

    type_mask: int
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    vx: float = 0.0
    vy: float = 0.0
    vz: float = 0.0
    afx: float = 0.0
    afy: float = 0.0
    afz: float = 0.0
    yaw: float = 0.0
    yaw_rate: float = 0.0


_F32 = struct.Struct("<f")


def _f32(v: float) -> float:
    """Nearest float32, finite values clamped to the float32 range (struct would overflow)."""
    if math.isnan(v):
        return float("nan")
    return float(_F32.unpack(_F32.pack(min(max(v, -_FLOAT32_MAX), _FLOAT32_MAX)))[0])


def setpoint_message(target_system: int, time_boot_ms: int, sp: Setpoint,
                     target_component: int = AUTOPILOT_COMPID) -> Any:
    """SET_POSITION_TARGET_LOCAL_NED to (target_system, target_component), frame MAV_FRAME_LOCAL_NED."""
    return mavlink.MAVLink_set_position_target_local_ned_message(
        int(time_boot_ms) & 0xFFFFFFFF, target_system, target_component, mavlink.MAV_FRAME_LOCAL_NED,
        sp.type_mask & 0xFFFF, _f32(sp.x), _f32(sp.y), _f32(sp.z), _f32(sp.vx), _f32(sp.vy), _f32(sp.vz),
        _f32(sp.afx), _f32(sp.afy), _f32(sp.afz), _f32(sp.yaw), _f32(sp.yaw_rate))


def formation_message(time_boot_ms: int, formation: int) -> Any:
    """NAMED_VALUE_INT ``FCS_FORM`` = the vehicle's formation index."""
    return mavlink.MAVLink_named_value_int_message(int(time_boot_ms) & 0xFFFFFFFF,
                                                   FORMATION_NAME.encode("ascii"), int(formation))


def text_of(value: Any) -> str:
    """A char[] field as text (pymavlink gives str when decoding, bytes when built)."""
    if isinstance(value, bytes | bytearray):
        value = bytes(value).split(b"\x00", 1)[0].decode("ascii", errors="replace")
    return str(value).split("\x00", 1)[0]


def escape_count_message(time_boot_ms: int, escapes: int) -> Any:
    """NAMED_VALUE_INT ``FCS_ESC`` = the escape events the companion counted since it started."""
    return mavlink.MAVLink_named_value_int_message(int(time_boot_ms) & 0xFFFFFFFF,
                                                   ESCAPES_NAME.encode("ascii"), int(escapes))


def _named_count(msg: Any, name: str) -> int | None:
    """The value of a NAMED_VALUE_INT called ``name`` (a non-negative integer), None for any other name.

    Raises:
        PacketError: ``bad_field`` for a negative or unreadable value.
    """
    if text_of(getattr(msg, "name", "")) != name:
        return None
    try:
        value = int(msg.value)
    except (TypeError, ValueError, AttributeError):
        raise PacketError("bad_field", f"{name} value unreadable") from None
    if value < 0:
        raise PacketError("bad_field", f"{name} value {value} < 0")
    return value


def decode_formation(msg: Any) -> int | None:
    """The formation index of an ``FCS_FORM`` NAMED_VALUE_INT, None for any other name.

    Raises:
        PacketError: ``bad_field`` for a negative or unreadable value.
    """
    return _named_count(msg, FORMATION_NAME)


def decode_escape_count(msg: Any) -> int | None:
    """The escape count of an ``FCS_ESC`` NAMED_VALUE_INT, None for any other name.

    Raises:
        PacketError: ``bad_field`` for a negative or unreadable value.
    """
    return _named_count(msg, ESCAPES_NAME)


def statustext(text: str, severity: int = mavlink.MAV_SEVERITY_NOTICE) -> Any:
    """STATUSTEXT with ``text`` cut to the field's 50 characters (ASCII)."""
    raw = text.encode("ascii", errors="replace")[:50]
    return mavlink.MAVLink_statustext_message(severity, raw)


def companion_heartbeat(phase: int, active: bool = True) -> Any:
    """The companion's HEARTBEAT: MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID.

    ``custom_mode`` carries the daemon's phase number (docs/mavlink.md) so a
    ground station or the harness can see it without parsing STATUSTEXT.
    """
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, int(phase),
        mavlink.MAV_STATE_ACTIVE if active else mavlink.MAV_STATE_STANDBY, 3)


def command_long(target_system: int, command: int, params: tuple[float, ...] = (),
                 target_component: int = AUTOPILOT_COMPID, confirmation: int = 0) -> Any:
    """COMMAND_LONG with up to seven parameters (missing ones 0)."""
    p = [float(x) for x in params] + [0.0] * (7 - len(params))
    return mavlink.MAVLink_command_long_message(target_system, target_component, command,
                                                confirmation & 0xFF, *p[:7])


def set_message_interval(target_system: int, message_id: int, rate_hz: float) -> Any:
    """MAV_CMD_SET_MESSAGE_INTERVAL (511): ``message_id`` every 1/rate_hz (interval in us)."""
    return command_long(target_system, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                        (float(message_id), float(round(1e6 / rate_hz))))


def param_value(name: str, value: float, count: int, index: int,
                param_type: int = mavlink.MAV_PARAM_TYPE_REAL32) -> Any:
    """PARAM_VALUE for one parameter (value sent as float32)."""
    return mavlink.MAVLink_param_value_message(name.encode("ascii")[:16], _f32(value), param_type,
                                               count, index)
