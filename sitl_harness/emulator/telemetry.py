"""The emulated autopilot's telemetry: its message streams and the messages' builders.

:class:`Telemetry` keeps one stream per periodic message (HEARTBEAT, GLOBAL_POSITION_INT,
LOCAL_POSITION_NED, SYS_STATUS, EXTENDED_SYS_STATE, HOME_POSITION, and the simulator's true state
in the personality's truth message, off until asked for) with its interval, which
SET_MESSAGE_INTERVAL changes, and queues each when it is due. Positions and velocities are reported
with the configured GPS noise on the true state, and not at all while the position is invalid
(:attr:`Telemetry.position_valid`, a GPS loss: PX4 then stops publishing them, and SYS_STATUS shows the
GPS unhealthy); the builders also answer REQUEST_MESSAGE
(AUTOPILOT_VERSION among them) and make the SYSTEM_TIME the lock-step harness ticks the companion with.

SYSTEM_TIME pairs ``time_boot_ms`` with UTC, as a real autopilot with a GPS fix does. The emulator's
UTC is the clock plus one offset per process (:data:`UTC_OFFSET_S`), so every vehicle of a harness,
lock-step or real time, agrees on it to the microsecond, like vehicles on GPS time.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from fcs_companion.geodesy import LocalFrame, encode_gpi
from sitl_harness.emulator.link import Outbox
from sitl_harness.emulator.modes import FlightModes
from sitl_harness.emulator.personalities import Personality
from sitl_harness.emulator.state import Body, Clock, VehicleConfig

__all__ = ["MSG_AUTOPILOT_VERSION", "MSG_HEARTBEAT", "Telemetry"]

MSG_HEARTBEAT = 0
MSG_SYS_STATUS = 1
MSG_LOCAL_POSITION_NED = 32
MSG_SYSTEM_TIME = 2
MSG_GLOBAL_POSITION_INT = 33
MSG_AUTOPILOT_VERSION = 148
MSG_HOME_POSITION = 242
MSG_EXTENDED_SYS_STATE = 245
MSG_SIM_STATE = 108
MSG_HIL_STATE_QUATERNION = 115

UTC_OFFSET_S = time.time() - time.monotonic()
"""UTC minus the clock [s]: one value for every vehicle of this process (their common GPS time)."""

MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_VTOL_STATE_UNDEFINED = 0

# SYS_STATUS sensor bits: gyro, accel, mag, baro, GPS, pre-arm checks passing.
SENSOR_GPS = 0x20
SENSORS = 0x01 | 0x02 | 0x04 | 0x08 | SENSOR_GPS | 0x10000000

CAPABILITIES = (0x02  # PARAM_FLOAT
                | 0x04  # MISSION_INT
                | 0x08  # COMMAND_INT
                | 0x80  # SET_POSITION_TARGET_LOCAL_NED
                | 0x2000)  # MAVLINK2


@dataclass(slots=True)
class _Stream:
    interval_s: float | None  # None: off
    default_s: float | None
    next_due_s: float = -math.inf


class Telemetry:
    """What the vehicle tells the world, and when.

    Args:
        sysid: the vehicle's system id (in AUTOPILOT_VERSION's uid).
        personality: HEARTBEAT identity, custom_mode and capabilities.
        frame: the local frame the true state is kept in (for geodetic positions).
        config: default rate and GPS noise.
        body: the true state reported.
        modes: armed state, mode and landed state reported.
        outbox: where the messages are queued.
        clock: time source [s].
        boot_s: the clock when the vehicle booted [s] (time_boot_ms counts from it).
        rng: the sensor noise's random stream, drawn once every tick.
    """

    def __init__(self, sysid: int, personality: Personality, frame: LocalFrame, config: VehicleConfig,
                 body: Body, modes: FlightModes, outbox: Outbox, *, clock: Clock, boot_s: float,
                 rng: np.random.Generator) -> None:
        self._sysid = sysid
        self._p = personality
        self._frame = frame
        self._config = config
        self._body = body
        self._modes = modes
        self._outbox = outbox
        self._mav = outbox.mav
        self._clock = clock
        self._rng = rng
        self._boot_s = boot_s
        self.position_valid = True
        self.position_offset_ne_m = np.zeros(2)
        """Added to every reported position (a GPS glitch or drift the EKF takes for the truth) [m]."""
        """Whether the vehicle knows its position (False: a GPS loss; no position messages are sent)."""
        self._rep_pos_ned = np.array([body.pos_ne_m[0], body.pos_ne_m[1], -body.alt_m])
        self._rep_vel_ned = np.array([body.vel_ne_mps[0], body.vel_ne_mps[1], 0.0])
        period = 1.0 / config.rate_hz
        position_s = period if personality.streams_position_unasked else None
        self._streams: dict[int, _Stream] = {
            MSG_HEARTBEAT: _Stream(1.0, 1.0),
            MSG_GLOBAL_POSITION_INT: _Stream(position_s, period),
            MSG_LOCAL_POSITION_NED: _Stream(position_s, period),
            MSG_SYS_STATUS: _Stream(1.0, 1.0),
            MSG_EXTENDED_SYS_STATE: _Stream(0.5, 0.5),
            MSG_HOME_POSITION: _Stream(5.0, 5.0),
            MSG_SYSTEM_TIME: _Stream(personality.system_time_s, personality.system_time_s),
            personality.truth_message: _Stream(None, period),
        }
        self._builders: dict[int, Callable[[], mavlink2.MAVLink_message]] = {
            MSG_HEARTBEAT: self.heartbeat,
            MSG_SYS_STATUS: self.sys_status,
            MSG_GLOBAL_POSITION_INT: self.global_position_int,
            MSG_LOCAL_POSITION_NED: self.local_position_ned,
            MSG_EXTENDED_SYS_STATE: self.extended_sys_state,
            MSG_HOME_POSITION: self.home_position,
            MSG_AUTOPILOT_VERSION: self.autopilot_version,
            MSG_SYSTEM_TIME: self.system_time,
            personality.truth_message: self.sim_state if personality.truth_message == MSG_SIM_STATE
            else self.hil_state_quaternion,
        }

    # ------------------------------------------------------------------ streams
    def report(self) -> None:
        """Take this tick's measurement: the true state plus GPS noise (none on the ground's velocity)."""
        b = self._body
        noise_pos = self._rng.normal(0.0, 1.0, 3) * self._config.gps_pos_noise_m
        noise_vel = self._rng.normal(0.0, 1.0, 3) * self._config.gps_vel_noise_mps
        north, east = b.pos_ne_m + self.position_offset_ne_m
        self._rep_pos_ned = np.array([north, east, -b.alt_m]) + noise_pos
        self._rep_vel_ned = np.array([b.vel_ne_mps[0], b.vel_ne_mps[1], -b.vz_up_mps]) + noise_vel
        if b.on_ground:
            self._rep_vel_ned = np.zeros(3) + noise_vel

    def emit_due(self, now: float, dt_s: float) -> None:
        """Queue every stream's message that is due at ``now`` (ticks of ``dt_s``)."""
        for msg_id, stream in self._streams.items():
            if stream.interval_s is None:
                continue
            tolerance = 0.5 * min(stream.interval_s, dt_s)
            if now + tolerance >= stream.next_due_s:
                self.emit(msg_id)
                stream.next_due_s = max(stream.next_due_s + stream.interval_s,
                                        now + stream.interval_s - tolerance)

    def emit(self, msg_id: int) -> None:
        """Queue message ``msg_id`` now (one of :meth:`can_send`); no position without a valid one."""
        if not self.position_valid and msg_id in (MSG_GLOBAL_POSITION_INT, MSG_LOCAL_POSITION_NED):
            return
        self._outbox.send(self._builders[msg_id]())

    def can_send(self, msg_id: int) -> bool:
        """Whether REQUEST_MESSAGE can get message ``msg_id``."""
        return msg_id in self._builders

    def has_stream(self, msg_id: int) -> bool:
        """Whether message ``msg_id`` is streamed (its interval can be set)."""
        return msg_id in self._streams

    def set_interval(self, msg_id: int, interval_us: float) -> None:
        """SET_MESSAGE_INTERVAL of a streamed message: < 0 off, 0 the default, else [us]; the next
        message goes out at the next tick."""
        stream = self._streams[msg_id]
        if interval_us < 0:
            stream.interval_s = None
        elif interval_us == 0:
            stream.interval_s = stream.default_s
        else:
            stream.interval_s = interval_us / 1e6
        stream.next_due_s = -math.inf

    def interval_us(self, msg_id: int) -> int:
        """A streamed message's interval [us] as MESSAGE_INTERVAL gives it (-1: off)."""
        stream = self._streams[msg_id]
        return -1 if stream.interval_s is None else int(stream.interval_s * 1e6)

    # ------------------------------------------------------------------ builders
    def time_boot_ms(self) -> int:
        """Milliseconds since boot, as every message of this autopilot stamps them."""
        return int((self._clock() - self._boot_s) * 1000.0) % (2**32)

    def heartbeat(self) -> mavlink2.MAVLink_message:
        """HEARTBEAT: identity, armed flag, custom_mode, active / standby."""
        armed = self._modes.armed
        base_mode = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        return self._mav.heartbeat_encode(self._p.mav_type, self._p.autopilot, base_mode,
                                          self._p.custom_mode(self._modes.mode),
                                          MAV_STATE_ACTIVE if armed else MAV_STATE_STANDBY)

    def global_position_int(self) -> mavlink2.MAVLink_message:
        """GLOBAL_POSITION_INT of the measured state, with the course as heading when moving."""
        f = encode_gpi(self._frame, self._rep_pos_ned, self._rep_vel_ned)
        speed = float(np.hypot(self._rep_vel_ned[0], self._rep_vel_ned[1]))
        hdg = 65535
        if speed > 0.2:
            course_deg = math.degrees(math.atan2(self._rep_vel_ned[1], self._rep_vel_ned[0]))
            hdg = round(course_deg * 100) % 36000
        return self._mav.global_position_int_encode(self.time_boot_ms(), int(f.lat), int(f.lon), int(f.alt),
                                                    int(f.relative_alt), int(f.vx), int(f.vy), int(f.vz), hdg)

    def _true_fields(self) -> tuple[float, float, float]:
        """(north, east, down) of the true state, as a GLOBAL_POSITION_INT would carry it."""
        b = self._body
        return (float(b.pos_ne_m[0]), float(b.pos_ne_m[1]), -b.alt_m)

    def sim_state(self) -> mavlink2.MAVLink_message:
        """SIM_STATE (ArduPilot SITL): the true position (integer and float degE7, m AMSL) and
        velocity [m/s], level attitude."""
        b = self._body
        f = encode_gpi(self._frame, self._true_fields(), (0.0, 0.0, 0.0))
        level = (1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # quaternion, roll, pitch, yaw
        return self._mav.sim_state_encode(*level, 0.0, 0.0, -9.80665, 0.0, 0.0, 0.0, float(f.lat),
                                          float(f.lon), float(f.alt) / 1e3, 0.0, 0.0,
                                          float(b.vel_ne_mps[0]), float(b.vel_ne_mps[1]), -b.vz_up_mps,
                                          int(f.lat), int(f.lon))

    def hil_state_quaternion(self) -> mavlink2.MAVLink_message:
        """HIL_STATE_QUATERNION (PX4 SIH's ground truth): the true position and velocity, level
        attitude."""
        b = self._body
        f = encode_gpi(self._frame, self._true_fields(), (b.vel_ne_mps[0], b.vel_ne_mps[1], -b.vz_up_mps))
        return self._mav.hil_state_quaternion_encode(int((self._clock() - self._boot_s) * 1e6),
                                                     [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(f.lat),
                                                     int(f.lon), int(f.alt), int(f.vx), int(f.vy), int(f.vz),
                                                     0, 0, 0, 0, 0)

    def local_position_ned(self) -> mavlink2.MAVLink_message:
        """LOCAL_POSITION_NED of the measured state, about home."""
        home = self._body.home_ne_m
        rel = self._rep_pos_ned - np.array([home[0], home[1], 0.0])
        v = self._rep_vel_ned
        return self._mav.local_position_ned_encode(self.time_boot_ms(), float(rel[0]), float(rel[1]),
                                                   float(rel[2]), float(v[0]), float(v[1]), float(v[2]))

    def sys_status(self) -> mavlink2.MAVLink_message:
        """SYS_STATUS: every sensor present, enabled and healthy (the GPS not while the position is
        invalid); a full battery."""
        healthy = SENSORS if self.position_valid else SENSORS & ~SENSOR_GPS
        return self._mav.sys_status_encode(SENSORS, SENSORS, healthy, 100, 16_000, -1, 100,
                                           0, 0, 0, 0, 0, 0)

    def extended_sys_state(self) -> mavlink2.MAVLink_message:
        """EXTENDED_SYS_STATE: the landed state."""
        return self._mav.extended_sys_state_encode(MAV_VTOL_STATE_UNDEFINED, int(self._modes.landed_state))

    def home_position(self) -> mavlink2.MAVLink_message:
        """HOME_POSITION: the ground below the spawn position."""
        home = self._body.home_ne_m
        geo = self._frame.to_geodetic(np.array([home[0], home[1], 0.0]))
        return self._mav.home_position_encode(round(float(geo[0]) * 1e7), round(float(geo[1]) * 1e7),
                                              round(float(geo[2]) * 1e3), 0.0, 0.0, 0.0,
                                              [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                              int((self._clock() - self._boot_s) * 1e6))

    def autopilot_version(self) -> mavlink2.MAVLink_message:
        """AUTOPILOT_VERSION: capabilities, the firmware's version, a uid from the sysid."""
        p = self._p
        return self._mav.autopilot_version_encode(CAPABILITIES | p.extra_capabilities, p.flight_sw_version,
                                                  0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0,
                                                  0x4643530000000000 | self._sysid)

    def system_time(self, time_boot_ms: int | None = None) -> mavlink2.MAVLink_message:
        """SYSTEM_TIME: UTC [us] with the boot time (now, or the lock-step harness's ``time_boot_ms``)."""
        boot_ms = self.time_boot_ms() if time_boot_ms is None else int(time_boot_ms)
        t = self._clock() if time_boot_ms is None else self._boot_s + boot_ms / 1000.0
        unix_us = round((t + UTC_OFFSET_S) * 1e6)
        return self._mav.system_time_encode(unix_us, boot_ms)
