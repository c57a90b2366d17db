"""Emulated autopilots behind real MAVLink: the SITL harness's vehicles.

:class:`EmulatedVehicle` is one autopilot's state machine (armed, mode,
landed / taking off / in the air / landing, setpoint following, failsafes, the
parameter protocol) with a PX4 or ArduPilot Copter personality
(:mod:`sitl_harness.emulator.personalities`). It has no sockets: bytes go in through
:meth:`EmulatedVehicle.handle_datagram`, encoded MAVLink 2 packets come out of
:meth:`EmulatedVehicle.drain_outbox`, and time advances only in
:meth:`EmulatedVehicle.step`. Horizontal motion is the plant model of Eq. 2-3
(:func:`fcs_companion.core.plant.plant_step`), nothing else.

:class:`VehicleHost` runs many vehicles in one process, each on its own UDP
socket on 127.0.0.1, like PX4's multi-vehicle SITL: vehicle ``k`` (0-based)
has sysid ``k + 1`` by default and talks to ``127.0.0.1:base_port + k`` (the
offboard API port, where a companion or MAVSDK listens with ``udpin``) and to
``127.0.0.1:gcs_port`` (the ground station). Like ArduPilot's SITL, a vehicle can
also serve its serial0 on TCP ``serial0_port + 10·k`` (a companion connects with
``tcp:``); :data:`PORT_SCHEMES` holds both autopilots' conventions. It can run on the wall clock
(:meth:`VehicleHost.run`, :meth:`VehicleHost.run_async`) or be stepped from
outside in lock-step (:meth:`VehicleHost.pump` then :meth:`VehicleHost.step`).

``fcs-sitl vehicles`` (:func:`register`) is the command line around it.
"""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported anywhere: MAVLink 2 dialect

import argparse
import asyncio
import logging
import math
import selectors
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from types import FrameType
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink2

from fcs_companion.cli_args import fraction, int_in, nonneg_float, positive_float, seed
from fcs_companion.clock import ManualClock
from fcs_companion.core.plant import hold_accelerations, plant_step, saturate, velocity_disturbance
from fcs_companion.errors import ParameterError
from fcs_companion.geodesy import LocalFrame, encode_gpi
from fcs_companion.mavlink.packets import PacketError, decode_escape_count
from sitl_harness.emulator.personalities import (
    Behaviour,
    ParamSpec,
    Personality,
    SetpointCommand,
    VerticalSetpoint,
    personality_by_name,
)

__all__ = [
    "PORT_SCHEMES",
    "SERIAL0_STEP",
    "Clock",
    "EmulatedVehicle",
    "Endpoint",
    "LandedState",
    "ManualClock",
    "PortScheme",
    "SpawnState",
    "VehicleConfig",
    "VehicleHost",
    "VehicleState",
    "VehicleStats",
    "register",
    "run_vehicles",
]

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
Clock = Callable[[], float]

LOOPBACK = "127.0.0.1"

# MAVLink numbers (common.xml) used by the state machine.
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MAV_RESULT_FAILED = 4

MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_GET_MESSAGE_INTERVAL = 510
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
MSG_ID_SET_MODE = 11
COMPANION_COMPID = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
FORCE_MAGIC = 21196  # ARM_DISARM param2: skip checks (force disarm in flight)

MSG_HEARTBEAT = 0
MSG_SYS_STATUS = 1
MSG_LOCAL_POSITION_NED = 32
MSG_GLOBAL_POSITION_INT = 33
MSG_AUTOPILOT_VERSION = 148
MSG_HOME_POSITION = 242
MSG_EXTENDED_SYS_STATE = 245

MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_VTOL_STATE_UNDEFINED = 0
MAV_SEVERITY_WARNING = 4
MAV_SEVERITY_INFO = 6

# SYS_STATUS sensor bits: gyro, accel, mag, baro, GPS, pre-arm checks passing.
SENSORS = 0x01 | 0x02 | 0x04 | 0x08 | 0x20 | 0x10000000

CAPABILITIES = (0x02  # PARAM_FLOAT
                | 0x04  # MISSION_INT
                | 0x08  # COMMAND_INT
                | 0x80  # SET_POSITION_TARGET_LOCAL_NED
                | 0x2000)  # MAVLINK2

GROUND_EPS_M = 0.02
TAKEOFF_TOLERANCE_M = 0.15
RTL_ARRIVAL_M = 0.5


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
        vmax_mps: horizontal speed limit Vmax of Eq. 2 [m/s] (becomes MPC_XY_VEL_MAX / WPNAV_SPEED).
        amax_mps2: horizontal acceleration limit Amax [m/s^2] (MPC_ACC_HOR_MAX / WPNAV_ACCEL).
        takeoff_alt_m: default takeoff altitude [m above home] (MIS_TAKEOFF_ALT / PILOT_TKOFF_ALT).
        rate_hz: control and default telemetry rate [Hz].
        disturbance: per-tick velocity disturbance, uniform over the disc of radius
            disturbance·Vmax (Experiment 5, :func:`velocity_disturbance`), added to the flown
            velocity [fraction of Vmax].
        gps_pos_noise_m: standard deviation of the reported position's Gaussian noise [m].
        gps_vel_noise_mps: standard deviation of the reported velocity's Gaussian noise [m/s].
        vz_max_mps: vertical speed limit [m/s].
        climb_gain_per_s: first-order gain of the altitude loop [1/s].
        land_speed_mps: descent rate when landing [m/s].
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
    land_speed_mps: float = 1.0

    def __post_init__(self) -> None:
        checks = (("vmax_mps", self.vmax_mps > 0), ("amax_mps2", self.amax_mps2 > 0),
                  ("takeoff_alt_m", self.takeoff_alt_m > 0), ("rate_hz", 0 < self.rate_hz <= 100),
                  ("disturbance", 0 <= self.disturbance <= 1),
                  ("gps_pos_noise_m", self.gps_pos_noise_m >= 0),
                  ("gps_vel_noise_mps", self.gps_vel_noise_mps >= 0),
                  ("vz_max_mps", self.vz_max_mps > 0), ("climb_gain_per_s", self.climb_gain_per_s > 0),
                  ("land_speed_mps", self.land_speed_mps > 0))
        for name, ok in checks:
            value = getattr(self, name)
            if not (ok and math.isfinite(value)):
                raise ParameterError(name, value, "a finite value in range")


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


@dataclass(slots=True)
class _Stream:
    interval_s: float | None
    default_s: float | None
    next_due_s: float = -math.inf


def _speed(vel_ne: FloatArray) -> float:
    return float(np.hypot(vel_ne[0], vel_ne[1]))


class _SysidAdapter(logging.LoggerAdapter):
    def process(self, msg: Any, kwargs: Any) -> tuple[Any, Any]:
        extra = self.extra or {}
        return f"[sysid {extra.get('sysid')}] {msg}", kwargs


class EmulatedVehicle:
    """One emulated autopilot (compid 1) speaking MAVLink 2; no I/O of its own.

    Args:
        sysid: MAVLink system id (1..250).
        personality: firmware strategy (PX4 or ArduPilot Copter).
        frame: the local frame truth is kept in (the mission origin); home is the
            ground below the spawn position, at the frame origin's altitude.
        config: limits, rate and noise.
        spawn: initial state.
        rng: random generator; the disturbance and the sensor noise each get a
            child stream from it, drawn every tick, so runs repeat for a seed.
        clock: time source [s]; every timeout and timestamp reads it.
    """

    def __init__(self, sysid: int, personality: Personality, frame: LocalFrame, *,
                 config: VehicleConfig | None = None, spawn: SpawnState | None = None,
                 rng: np.random.Generator | None = None, clock: Clock = time.monotonic) -> None:
        if not 1 <= sysid <= 250:
            raise ParameterError("sysid", sysid, "1..250")
        self.sysid = sysid
        self.personality = personality
        self.frame = frame
        self.config = config or VehicleConfig()
        spawn = spawn or SpawnState()
        self._clock = clock
        gen = rng if rng is not None else np.random.default_rng(sysid)
        self._rng_disturbance, self._rng_noise = gen.spawn(2)
        self._log = _SysidAdapter(log, {"sysid": sysid})

        self._mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self._outbox: list[bytes] = []
        self.stats = VehicleStats()
        self.companion_phase: int | None = None
        """custom_mode of the last HEARTBEAT from this vehicle's own companion (its phase)."""
        self.companion_escapes: int | None = None
        """The last FCS_ESC from this vehicle's own companion: its escape events so far (None: none heard)."""
        self.last_setpoint_boot_ms: int | None = None
        """time_boot_ms of the last SET_POSITION_TARGET_LOCAL_NED received."""

        self._specs: dict[str, ParamSpec] = {p.name: p for p in personality.param_specs}
        self._param_order = [p.name for p in personality.param_specs]
        self.params: dict[str, float] = personality.default_params()
        self.params.update(personality.limit_params(self.config.vmax_mps, self.config.amax_mps2))
        self.params.update(personality.takeoff_params(self.config.takeoff_alt_m))
        self.params[personality.sysid_param] = float(sysid)
        for name, value in self.params.items():
            spec = self._specs[name]
            if not spec.minimum <= value <= spec.maximum:
                raise ParameterError(name, value, f"{spec.minimum}..{spec.maximum}")

        now = clock()
        self._boot_s = now
        self.time_s = now
        self.home_ne_m = np.asarray(spawn.pos_ne_m, dtype=np.float64).copy()
        self.pos_ne_m = self.home_ne_m.copy()
        self.alt_m = 0.0
        self.vz_up_mps = 0.0
        self.vel_ne_mps = np.zeros(2)
        self.on_ground = not spawn.airborne
        if spawn.airborne:
            self.alt_m = spawn.alt_m if spawn.alt_m > 0 else self.config.takeoff_alt_m
            self.vel_ne_mps = np.asarray(spawn.vel_ne_mps, dtype=np.float64).copy()
        self.armed = spawn.airborne if spawn.armed is None else bool(spawn.armed)
        if self.on_ground is False and not self.armed:
            raise ParameterError("spawn.armed", spawn.armed, "True for an airborne spawn")
        mode = spawn.mode or personality.default_mode(spawn.airborne)
        if mode not in personality.modes:
            raise ParameterError("spawn.mode", mode, ", ".join(personality.modes))
        self.mode = mode
        self._alt_target_m = self.alt_m
        self._takeoff_target_m: float | None = None
        self._rtl_landing = False
        self._landed_since_s: float | None = None
        # Setpoint stream bookkeeping (failsafe and pre-stream requirement).
        self._cmd: SetpointCommand | None = None
        self._cmd_s = -math.inf
        self._stream_start_s = -math.inf
        self._last_sp_s = -math.inf
        self._external_ref_s = now  # last setpoint or entry into the external mode
        self._loss_fired = False
        if personality.behaviour(mode) is Behaviour.TAKEOFF and self.on_ground:
            self._takeoff_target_m = personality.takeoff_altitude_m(math.nan, frame.alt_m, self.params)

        self._rep_pos_ned = np.array([self.pos_ne_m[0], self.pos_ne_m[1], -self.alt_m])
        self._rep_vel_ned = np.array([self.vel_ne_mps[0], self.vel_ne_mps[1], 0.0])
        period = 1.0 / self.config.rate_hz
        self._streams: dict[int, _Stream] = {
            MSG_HEARTBEAT: _Stream(1.0, 1.0),
            MSG_GLOBAL_POSITION_INT: _Stream(period, period),
            MSG_LOCAL_POSITION_NED: _Stream(period, period),
            MSG_SYS_STATUS: _Stream(1.0, 1.0),
            MSG_EXTENDED_SYS_STATE: _Stream(0.5, 0.5),
            MSG_HOME_POSITION: _Stream(5.0, 5.0),
        }

    # ------------------------------------------------------------------ state access
    @property
    def landed_state(self) -> LandedState:
        """MAV_LANDED_STATE now."""
        if self.on_ground:
            return LandedState.ON_GROUND
        if self._takeoff_target_m is not None and self.armed:
            return LandedState.TAKEOFF
        if self._descending():
            return LandedState.LANDING
        return LandedState.IN_AIR

    @property
    def vmax_mps(self) -> float:
        """Current horizontal speed limit [m/s] (from the parameters)."""
        return self.personality.speed_limit_mps(self.params)

    @property
    def amax_mps2(self) -> float:
        """Current horizontal acceleration limit [m/s^2] (from the parameters)."""
        return self.personality.accel_limit_mps2(self.params)

    def state(self) -> VehicleState:
        """The true state (what the swarm orchestrator scores; telemetry adds noise to it)."""
        return VehicleState(time_s=self.time_s, pos_ne_m=self.pos_ne_m.copy(),
                            vel_ne_mps=self.vel_ne_mps.copy(), alt_m=self.alt_m,
                            vz_up_mps=self.vz_up_mps, armed=self.armed, mode=self.mode,
                            landed_state=self.landed_state)

    def drain_outbox(self) -> list[bytes]:
        """Encoded MAVLink 2 packets produced since the last call, in order."""
        out, self._outbox = self._outbox, []
        return out

    # ------------------------------------------------------------------ input
    def handle_datagram(self, data: bytes) -> None:
        """Decode one datagram's MAVLink packets and act on them; garbage is counted and dropped."""
        self.stats.datagrams += 1
        # A fresh parser per datagram: UDP keeps packets whole, so a truncated
        # tail is garbage and must not glue onto the next datagram.
        parser = _new_parser()
        if self._handle_bytes(parser, data) and parser.buf_len() > 0:
            self.stats.bad_packets += 1

    def handle_stream(self, parser: mavlink2.MAVLink, data: bytes) -> None:
        """Act on bytes read from a stream link (TCP serial0) with that link's own parser, which
        keeps a packet split across reads until the rest arrives."""
        if not self._handle_bytes(parser, data):
            parser.buf = bytearray()  # start afresh after what broke the parser
            parser.buf_index = 0
            parser.expected_length = mavlink2.HEADER_LEN_V1 + 2

    def _handle_bytes(self, parser: mavlink2.MAVLink, data: bytes) -> bool:
        """Parse and act on ``data``; False if the parser gave up on it (counted)."""
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception:  # pymavlink raises more than MAVError on hostile input
            self.stats.bad_packets += 1
            return False
        for msg in msgs:
            if isinstance(msg, mavlink2.MAVLink_bad_data):
                self.stats.bad_packets += 1
                continue
            try:
                self.handle_message(msg)
            except Exception:  # a message that decodes but breaks a handler must not kill the host
                self.stats.bad_packets += 1
                self._log.exception("error handling %s", msg.get_type())
        return True

    def handle_message(self, msg: mavlink2.MAVLink_message) -> None:
        """Act on one decoded message."""
        self.stats.messages += 1
        if msg.get_srcSystem() == self.sysid and msg.get_srcComponent() == 1:
            return  # our own traffic echoed back
        handler = self._HANDLERS.get(msg.get_type())
        if handler is not None:
            handler(self, msg)

    def _for_me(self, target_system: int, target_component: int | None = None) -> bool:
        ok = target_system in (self.sysid, 0) and (target_component is None or target_component in (1, 0))
        if not ok:
            self.stats.foreign += 1
        return ok

    def _on_command_long(self, msg: Any) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            return
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._command(msg.command, params, msg.get_srcSystem(), msg.get_srcComponent())

    def _on_command_int(self, msg: Any) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            return
        params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        self._command(msg.command, params, msg.get_srcSystem(), msg.get_srcComponent())

    def _on_set_mode(self, msg: Any) -> None:
        if not self._for_me(msg.target_system):
            return
        mode = None
        if msg.base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            mode = self.personality.mode_from_custom(msg.custom_mode)
        result = MAV_RESULT_DENIED if mode is None else self._request_mode(mode)
        if self.personality.acks_set_mode_message:
            self._ack(MSG_ID_SET_MODE, result, msg.get_srcSystem(), msg.get_srcComponent())

    def _on_heartbeat(self, msg: Any) -> None:
        # Our own companion (same sysid, onboard-computer component) reports its phase in
        # custom_mode; the swarm orchestrator reads it to know who is navigating or finished.
        if msg.get_srcSystem() == self.sysid and msg.get_srcComponent() == COMPANION_COMPID:
            self.companion_phase = int(msg.custom_mode)

    def _on_named_value_int(self, msg: Any) -> None:
        # An autopilot just routes its companion's telemetry; the emulator also keeps the
        # escape count, which the swarm orchestrator scores.
        if msg.get_srcSystem() != self.sysid or msg.get_srcComponent() != COMPANION_COMPID:
            return
        try:
            count = decode_escape_count(msg)
        except PacketError:
            self.stats.rejected_telemetry += 1
            return
        if count is not None:
            self.companion_escapes = count

    def _on_setpoint(self, msg: Any) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            return
        self.stats.setpoints += 1
        self.last_setpoint_boot_ms = int(msg.time_boot_ms)
        now = self._clock()
        cmd = None
        if self.personality.accepts_setpoints_in(self.mode):
            cmd = self.personality.parse_setpoint(msg.type_mask, msg.coordinate_frame,
                                                  (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz),
                                                  (msg.afx, msg.afy, msg.afz))
        if cmd is None:
            self.stats.rejected_setpoints += 1
            return
        if now - self._last_sp_s > self.personality.setpoint_loss_timeout_s(self.params):
            self._stream_start_s = now
        self._last_sp_s = now
        self._cmd = cmd
        self._cmd_s = now
        self._external_ref_s = now
        self._loss_fired = False

    def _on_param_request_list(self, msg: Any) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            return
        for name in self._param_order:
            self._send_param(name)

    def _on_param_request_read(self, msg: Any) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            return
        name: str | None
        if msg.param_index >= 0:
            name = self._param_order[msg.param_index] if msg.param_index < len(self._param_order) else None
        else:
            name = _param_name(msg.param_id)
        if name in self._specs:
            self._send_param(name)

    def _on_param_set(self, msg: Any) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            return
        name = _param_name(msg.param_id)
        spec = self._specs.get(name)
        if spec is None:
            return
        value = self.personality.decode_param(spec, msg.param_value)
        ok = (not spec.read_only and math.isfinite(value) and spec.minimum <= value <= spec.maximum
              and (not spec.integer or value == round(value)))
        if ok:
            self.params[name] = value
            self._log.info("param %s = %g", name, value)
        else:
            self._log.warning("param %s: refused %r (allowed %g..%g)", name, value, spec.minimum,
                              spec.maximum)
        self._send_param(name)  # the new value, or the old one echoed back

    def _on_mission_request_list(self, msg: Any) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            return
        self._send(self._mav.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(), 0,
                                                  getattr(msg, "mission_type", 0)))

    _HANDLERS: dict[str, Callable[[EmulatedVehicle, Any], None]] = {  # noqa: RUF012
        "COMMAND_LONG": _on_command_long,
        "COMMAND_INT": _on_command_int,
        "SET_MODE": _on_set_mode,
        "SET_POSITION_TARGET_LOCAL_NED": _on_setpoint,
        "HEARTBEAT": _on_heartbeat,
        "NAMED_VALUE_INT": _on_named_value_int,
        "PARAM_REQUEST_LIST": _on_param_request_list,
        "PARAM_REQUEST_READ": _on_param_request_read,
        "PARAM_SET": _on_param_set,
        "MISSION_REQUEST_LIST": _on_mission_request_list,
    }

    # ------------------------------------------------------------------ commands
    def _command(self, command: int, p: tuple[float, ...], src_sys: int, src_comp: int) -> None:
        self.stats.commands += 1
        handler = self._COMMANDS.get(command)
        result = MAV_RESULT_UNSUPPORTED if handler is None else handler(self, p)
        self._log.debug("command %d %s from %d/%d -> result %d", command, p, src_sys, src_comp, result)
        self._ack(command, result, src_sys, src_comp)
        # Messages a command asks for go out after its ACK, as PX4 does.
        if result == MAV_RESULT_ACCEPTED and command in (MAV_CMD_REQUEST_MESSAGE,
                                                         MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            msg_id = MSG_AUTOPILOT_VERSION if command == MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES else int(p[0])
            self._send_message_by_id(msg_id)
        elif result == MAV_RESULT_ACCEPTED and command == MAV_CMD_GET_MESSAGE_INTERVAL:
            stream = self._streams[int(p[0])]
            interval_us = -1 if stream.interval_s is None else int(stream.interval_s * 1e6)
            self._send(self._mav.message_interval_encode(int(p[0]), interval_us))

    def _cmd_arm_disarm(self, p: tuple[float, ...]) -> int:
        force = int(p[1]) == FORCE_MAGIC if math.isfinite(p[1]) else False
        if p[0] >= 0.5:
            if self.armed:
                return MAV_RESULT_ACCEPTED
            if self.personality.behaviour(self.mode) in (Behaviour.LAND, Behaviour.RTL) and not force:
                return MAV_RESULT_DENIED
            self.armed = True
            self._landed_since_s = None
            self._alt_target_m = self.alt_m
            self._statustext(MAV_SEVERITY_INFO, "Armed")
            self._emit(MSG_HEARTBEAT)  # armed state is read from the heartbeat: tell at once
            return MAV_RESULT_ACCEPTED
        if not self.armed:
            return MAV_RESULT_ACCEPTED
        if not self.on_ground and not force:
            return MAV_RESULT_DENIED
        self._disarm("Disarmed" if self.on_ground else "Force disarm in flight: vehicle dropped")
        return MAV_RESULT_ACCEPTED

    def _cmd_set_mode(self, p: tuple[float, ...]) -> int:
        mode = self.personality.mode_from_do_set_mode(p[0], p[1], p[2])
        return MAV_RESULT_DENIED if mode is None else self._request_mode(mode)

    def _cmd_takeoff(self, p: tuple[float, ...]) -> int:
        mode = self.personality.takeoff_mode(self.mode)
        if mode is None or not self.armed or not self.on_ground:
            return MAV_RESULT_DENIED
        target = self.personality.takeoff_altitude_m(p[6], self.frame.alt_m, self.params)
        if not (math.isfinite(target) and target > TAKEOFF_TOLERANCE_M):
            return MAV_RESULT_DENIED
        self._set_mode(mode)
        self._takeoff_target_m = target
        self._statustext(MAV_SEVERITY_INFO, f"Takeoff to {target:.1f} m")
        return MAV_RESULT_ACCEPTED

    def _cmd_land(self, p: tuple[float, ...]) -> int:
        self._set_mode(self.personality.land_mode)
        return MAV_RESULT_ACCEPTED

    def _cmd_rtl(self, p: tuple[float, ...]) -> int:
        if self.on_ground:
            return MAV_RESULT_DENIED
        self._set_mode(self.personality.rtl_mode)
        return MAV_RESULT_ACCEPTED

    def _cmd_set_message_interval(self, p: tuple[float, ...]) -> int:
        if not math.isfinite(p[0]) or int(p[0]) not in self._streams or not math.isfinite(p[1]):
            return MAV_RESULT_UNSUPPORTED if math.isfinite(p[0]) else MAV_RESULT_DENIED
        stream = self._streams[int(p[0])]
        interval_us = p[1]
        if interval_us < 0:
            stream.interval_s = None
        elif interval_us == 0:
            stream.interval_s = stream.default_s
        else:
            stream.interval_s = interval_us / 1e6
        stream.next_due_s = -math.inf
        return MAV_RESULT_ACCEPTED

    def _cmd_get_message_interval(self, p: tuple[float, ...]) -> int:
        ok = math.isfinite(p[0]) and int(p[0]) in self._streams
        return MAV_RESULT_ACCEPTED if ok else MAV_RESULT_UNSUPPORTED

    def _cmd_request_message(self, p: tuple[float, ...]) -> int:
        ok = math.isfinite(p[0]) and int(p[0]) in self._SENDERS
        return MAV_RESULT_ACCEPTED if ok else MAV_RESULT_UNSUPPORTED

    def _cmd_request_capabilities(self, p: tuple[float, ...]) -> int:
        return MAV_RESULT_ACCEPTED

    _COMMANDS: dict[int, Callable[[EmulatedVehicle, tuple[float, ...]], int]] = {  # noqa: RUF012
        MAV_CMD_COMPONENT_ARM_DISARM: _cmd_arm_disarm,
        MAV_CMD_DO_SET_MODE: _cmd_set_mode,
        MAV_CMD_NAV_TAKEOFF: _cmd_takeoff,
        MAV_CMD_NAV_LAND: _cmd_land,
        MAV_CMD_NAV_RETURN_TO_LAUNCH: _cmd_rtl,
        MAV_CMD_SET_MESSAGE_INTERVAL: _cmd_set_message_interval,
        MAV_CMD_GET_MESSAGE_INTERVAL: _cmd_get_message_interval,
        MAV_CMD_REQUEST_MESSAGE: _cmd_request_message,
        MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: _cmd_request_capabilities,
    }

    # ------------------------------------------------------------------ modes
    def _request_mode(self, mode: str) -> int:
        """A mode change asked for over MAVLink: checks, then :meth:`_set_mode`."""
        p = self.personality
        if mode == p.external_mode and mode != self.mode and p.prestream_s > 0.0:
            now = self._clock()
            alive = now - self._last_sp_s <= p.setpoint_loss_timeout_s(self.params)
            if not alive or now - self._stream_start_s < p.prestream_s:
                self._statustext(MAV_SEVERITY_WARNING, f"{mode} denied: no setpoint stream")
                return MAV_RESULT_DENIED
        if p.behaviour(mode) in (Behaviour.RTL,) and self.on_ground:
            return MAV_RESULT_DENIED
        if mode != self.mode:
            self._set_mode(mode)
        return MAV_RESULT_ACCEPTED

    def set_limits(self, vmax_mps: float, amax_mps2: float) -> None:
        """Change Vmax/Amax in flight (through the firmware's parameters, as a PARAM_SET would)."""
        new = self.personality.limit_params(vmax_mps, amax_mps2)
        for name, value in new.items():
            spec = self._specs[name]
            if not (math.isfinite(value) and spec.minimum <= value <= spec.maximum):
                raise ParameterError(name, value, f"{spec.minimum}..{spec.maximum}")
        self.params.update(new)

    def set_mode(self, mode: str) -> None:
        """Put the vehicle in ``mode`` without any check (operator/orchestrator override)."""
        if mode not in self.personality.modes:
            raise ParameterError("mode", mode, ", ".join(self.personality.modes))
        self._set_mode(mode)

    def _set_mode(self, mode: str) -> None:
        p = self.personality
        old, self.mode = self.mode, mode
        self._takeoff_target_m = None
        self._rtl_landing = False
        self._alt_target_m = self.alt_m
        behaviour = p.behaviour(mode)
        if behaviour is Behaviour.TAKEOFF and self.on_ground:
            self._takeoff_target_m = p.takeoff_altitude_m(math.nan, self.frame.alt_m, self.params)
        if behaviour is Behaviour.EXTERNAL:
            self._external_ref_s = self._clock()
            self._loss_fired = False
            if not p.keeps_setpoint_on_entry:
                self._cmd = None
        if old != mode:
            self._log.info("mode %s -> %s", old, mode)
            self._emit(MSG_HEARTBEAT)  # tell everyone at once, as autopilots do

    def _disarm(self, reason: str) -> None:
        self.armed = False
        self._takeoff_target_m = None
        if not self.on_ground:  # dropped out of the sky: it ends on the ground below
            self.alt_m = 0.0
            self.on_ground = True
        self.vz_up_mps = 0.0
        self.vel_ne_mps = np.zeros(2)
        self._landed_since_s = None
        self._statustext(MAV_SEVERITY_INFO, reason)
        self._emit(MSG_HEARTBEAT)

    def send(self, msg: mavlink2.MAVLink_message) -> None:
        """Queue any message from this autopilot (sysid, compid 1); the host sends it."""
        self._send(msg)

    def forward(self, packet: bytes) -> None:
        """Queue a packet from someone else unchanged, as MAVLink routing forwards a
        ground station's message to the companion."""
        self._outbox.append(bytes(packet))

    def system_time(self, time_boot_ms: int, time_unix_usec: int = 0) -> mavlink2.MAVLink_message:
        """A SYSTEM_TIME message (the lock-step harness's tick to the companion)."""
        return self._mav.system_time_encode(time_unix_usec, time_boot_ms)

    # ------------------------------------------------------------------ time
    def publish(self, dt_s: float) -> None:
        """Queue the telemetry that is due without moving the vehicle (a frozen start-up tick)."""
        now = self._clock()
        self.time_s = now
        self._emit_due(now, dt_s)

    def step(self, dt_s: float) -> None:
        """Advance the vehicle by one tick of ``dt_s`` and queue the telemetry that is due."""
        if not (dt_s > 0.0 and math.isfinite(dt_s)):
            raise ParameterError("dt_s", dt_s, "> 0")
        now = self._clock()
        self.time_s = now
        # Draw every tick whatever the state, so the random streams do not depend on it.
        disturbance = velocity_disturbance(self._rng_disturbance, self.vmax_mps, self.config.disturbance)[0]
        noise_pos = self._rng_noise.normal(0.0, 1.0, 3) * self.config.gps_pos_noise_m
        noise_vel = self._rng_noise.normal(0.0, 1.0, 3) * self.config.gps_vel_noise_mps

        self._check_setpoint_loss(now)
        self._step_vertical(dt_s, now)
        if self.on_ground:
            self.vel_ne_mps = np.zeros(2)
        else:
            accel = self._horizontal_accel(dt_s)
            pos, vel = plant_step(self.pos_ne_m[None, :], self.vel_ne_mps[None, :], accel[None, :],
                                  self.vmax_mps, dt_s, disturbance[None, :])
            self.pos_ne_m, self.vel_ne_mps = pos[0], vel[0]
        self._auto_disarm(now)

        self._rep_pos_ned = np.array([self.pos_ne_m[0], self.pos_ne_m[1], -self.alt_m]) + noise_pos
        self._rep_vel_ned = np.array([self.vel_ne_mps[0], self.vel_ne_mps[1], -self.vz_up_mps]) + noise_vel
        if self.on_ground:
            self._rep_vel_ned = np.zeros(3) + noise_vel
        self._emit_due(now, dt_s)

    def _check_setpoint_loss(self, now: float) -> None:
        p = self.personality
        if p.behaviour(self.mode) is not Behaviour.EXTERNAL or self._loss_fired:
            return
        if self._cmd is not None and not self._cmd.times_out:
            return
        if self._cmd is None and p.setpoint_loss_mode() is None:
            return  # nothing to time out: the vehicle already holds
        timeout = p.setpoint_loss_timeout_s(self.params)
        if now - self._external_ref_s <= timeout:
            return
        self._loss_fired = True
        fallback = p.setpoint_loss_mode()
        self._statustext(MAV_SEVERITY_WARNING, f"Setpoint loss ({timeout:g} s): "
                         + (f"switching to {fallback}" if fallback else "braking to hover"))
        self._cmd = None
        self._alt_target_m = self.alt_m
        if fallback is not None:
            self._set_mode(fallback)

    def _descending(self) -> bool:
        behaviour = self.personality.behaviour(self.mode)
        return self.armed and (behaviour is Behaviour.LAND
                               or (behaviour is Behaviour.RTL and self._rtl_landing))

    def _step_vertical(self, dt_s: float, now: float) -> None:
        cfg = self.config
        behaviour = self.personality.behaviour(self.mode)
        if not self.armed:
            self.vz_up_mps = 0.0
            return
        vz_cmd: float | None = None
        target = self._alt_target_m
        if self._takeoff_target_m is not None:
            target = self._takeoff_target_m
            if abs(self.alt_m - target) < TAKEOFF_TOLERANCE_M:
                self._takeoff_target_m = None
                self._alt_target_m = target
                next_mode = self.personality.mode_after_takeoff(self.mode)
                if next_mode != self.mode:
                    self._set_mode(next_mode)
                    self._alt_target_m = target
        elif self._descending():
            vz_cmd = -cfg.land_speed_mps
        elif behaviour is Behaviour.EXTERNAL and self._cmd is not None:
            cmd = self._cmd
            if cmd.vertical is VerticalSetpoint.POSITION and cmd.z_m is not None:
                target = self._alt_target_m = -cmd.z_m
            elif cmd.vertical is VerticalSetpoint.VELOCITY and cmd.vz_mps is not None:
                vz_cmd = -cmd.vz_mps
            elif (cmd.vertical is VerticalSetpoint.ACCELERATION and cmd.az_mps2 is not None
                  and not self.personality.vertical_accel_holds_altitude()):
                vz_cmd = self.vz_up_mps - cmd.az_mps2 * dt_s  # open loop, as PX4 with accel-only
        if vz_cmd is None:
            vz_cmd = cfg.climb_gain_per_s * (target - self.alt_m)
        vz_up_max = min(cfg.vz_max_mps, self.personality.climb_limit_mps(self.params))
        self.vz_up_mps = float(np.clip(vz_cmd, -cfg.vz_max_mps, vz_up_max))
        if self.on_ground and self.vz_up_mps <= 0.0:
            self.vz_up_mps = 0.0
            return
        self.alt_m += self.vz_up_mps * dt_s
        if self.on_ground and self.alt_m > GROUND_EPS_M:
            self.on_ground = False
            self._landed_since_s = None
        if not self.on_ground and self.alt_m <= 0.0 and self.vz_up_mps <= 0.0:
            self._touchdown(now)

    def _touchdown(self, now: float) -> None:
        self.alt_m = 0.0
        self.vz_up_mps = 0.0
        self.vel_ne_mps = np.zeros(2)
        self.on_ground = True
        self._alt_target_m = 0.0
        self._rtl_landing = False
        self._landed_since_s = now
        self._statustext(MAV_SEVERITY_INFO, "Landing detected")

    def _auto_disarm(self, now: float) -> None:
        if not (self.armed and self.on_ground and self._landed_since_s is not None):
            return
        delay = self.personality.auto_disarm_delay_s(self.params)
        if delay >= 0.0 and now - self._landed_since_s >= delay:
            self._disarm("Disarmed by auto disarm on land")

    def _horizontal_accel(self, dt_s: float) -> FloatArray:
        behaviour = self.personality.behaviour(self.mode)
        amax, vmax = self.amax_mps2, self.vmax_mps
        if behaviour is Behaviour.EXTERNAL and self._cmd is not None and self._takeoff_target_m is None:
            return self._cmd.horizontal_accel(self.pos_ne_m - self.home_ne_m, self.vel_ne_mps,
                                              amax, vmax, dt_s)
        if behaviour is Behaviour.RTL and not self._rtl_landing:
            err = self.home_ne_m - self.pos_ne_m
            if float(np.hypot(*err)) < RTL_ARRIVAL_M and _speed(self.vel_ne_mps) < 0.5:
                self._rtl_landing = True
            else:
                vel_sp = saturate(err, vmax)
                return saturate((vel_sp - self.vel_ne_mps) / dt_s, amax)
        return hold_accelerations(self.vel_ne_mps, amax, dt_s)

    # ------------------------------------------------------------------ output
    def _send(self, msg: mavlink2.MAVLink_message) -> None:
        self._outbox.append(bytes(msg.pack(self._mav)))

    def _ack(self, command: int, result: int, src_sys: int, src_comp: int) -> None:
        self._send(self._mav.command_ack_encode(command, result, 0, 0, src_sys, src_comp))

    def _statustext(self, severity: int, text: str) -> None:
        self._log.info("%s", text)
        self._send(self._mav.statustext_encode(severity, text.encode()[:50]))

    def _send_param(self, name: str) -> None:
        spec = self._specs[name]
        wire = self.personality.encode_param(spec, self.params[name])
        self._send(self._mav.param_value_encode(name.encode(), wire, spec.param_type,
                                                len(self._param_order), self._param_order.index(name)))

    def _emit_due(self, now: float, dt_s: float) -> None:
        for msg_id, stream in self._streams.items():
            if stream.interval_s is None:
                continue
            tolerance = 0.5 * min(stream.interval_s, dt_s)
            if now + tolerance >= stream.next_due_s:
                self._emit(msg_id)
                stream.next_due_s = max(stream.next_due_s + stream.interval_s,
                                        now + stream.interval_s - tolerance)

    def _emit(self, msg_id: int) -> None:
        self._send(self._SENDERS[msg_id](self))

    def _send_message_by_id(self, msg_id: int) -> None:
        self._emit(msg_id)

    def _time_boot_ms(self) -> int:
        return int((self._clock() - self._boot_s) * 1000.0) % (2**32)

    def _msg_heartbeat(self) -> mavlink2.MAVLink_message:
        base_mode = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        return self._mav.heartbeat_encode(self.personality.mav_type, self.personality.autopilot, base_mode,
                                          self.personality.custom_mode(self.mode),
                                          MAV_STATE_ACTIVE if self.armed else MAV_STATE_STANDBY)

    def _msg_global_position_int(self) -> mavlink2.MAVLink_message:
        f = encode_gpi(self.frame, self._rep_pos_ned, self._rep_vel_ned)
        speed = float(np.hypot(self._rep_vel_ned[0], self._rep_vel_ned[1]))
        hdg = 65535
        if speed > 0.2:
            course_deg = math.degrees(math.atan2(self._rep_vel_ned[1], self._rep_vel_ned[0]))
            hdg = round(course_deg * 100) % 36000
        return self._mav.global_position_int_encode(self._time_boot_ms(), int(f.lat), int(f.lon), int(f.alt),
                                                    int(f.relative_alt), int(f.vx), int(f.vy), int(f.vz), hdg)

    def _msg_local_position_ned(self) -> mavlink2.MAVLink_message:
        rel = self._rep_pos_ned - np.array([self.home_ne_m[0], self.home_ne_m[1], 0.0])
        v = self._rep_vel_ned
        return self._mav.local_position_ned_encode(self._time_boot_ms(), float(rel[0]), float(rel[1]),
                                                   float(rel[2]), float(v[0]), float(v[1]), float(v[2]))

    def _msg_sys_status(self) -> mavlink2.MAVLink_message:
        return self._mav.sys_status_encode(SENSORS, SENSORS, SENSORS, 100, 16_000, -1, 100,
                                           0, 0, 0, 0, 0, 0)

    def _msg_extended_sys_state(self) -> mavlink2.MAVLink_message:
        return self._mav.extended_sys_state_encode(MAV_VTOL_STATE_UNDEFINED, int(self.landed_state))

    def _msg_home_position(self) -> mavlink2.MAVLink_message:
        geo = self.frame.to_geodetic(np.array([self.home_ne_m[0], self.home_ne_m[1], 0.0]))
        return self._mav.home_position_encode(round(float(geo[0]) * 1e7), round(float(geo[1]) * 1e7),
                                              round(float(geo[2]) * 1e3), 0.0, 0.0, 0.0,
                                              [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                              int((self._clock() - self._boot_s) * 1e6))

    def _msg_autopilot_version(self) -> mavlink2.MAVLink_message:
        p = self.personality
        return self._mav.autopilot_version_encode(CAPABILITIES | p.extra_capabilities, p.flight_sw_version,
                                                  0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0,
                                                  0x4643530000000000 | self.sysid)

    _SENDERS: dict[int, Callable[[EmulatedVehicle], mavlink2.MAVLink_message]] = {  # noqa: RUF012
        MSG_HEARTBEAT: _msg_heartbeat,
        MSG_SYS_STATUS: _msg_sys_status,
        MSG_GLOBAL_POSITION_INT: _msg_global_position_int,
        MSG_LOCAL_POSITION_NED: _msg_local_position_ned,
        MSG_EXTENDED_SYS_STATE: _msg_extended_sys_state,
        MSG_HOME_POSITION: _msg_home_position,
        MSG_AUTOPILOT_VERSION: _msg_autopilot_version,
    }


def _new_parser() -> mavlink2.MAVLink:
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    return parser


def _param_name(param_id: str | bytes) -> str:
    if isinstance(param_id, bytes):
        param_id = param_id.decode("ascii", errors="replace")
    return param_id.split("\x00", 1)[0]


# ====================================================================== host


@dataclass(frozen=True, slots=True)
class PortScheme:
    """The ports of hosted vehicle k (0-based), after one autopilot's SITL conventions.

    Attributes:
        api: UDP offboard API port of vehicle 0; vehicle k sends to ``api + k`` (a companion listens
            there with ``udpin``), or None for no such output.
        gcs: UDP ground-station port of vehicle 0, or None.
        gcs_step: vehicle k sends to ``gcs + gcs_step * k`` (0: all send to one ground station).
        serial0: TCP port of vehicle 0's serial0 server; vehicle k listens on
            ``serial0 + SERIAL0_STEP * k`` (a companion connects with ``tcp:``), or None.
    """

    api: int | None
    gcs: int | None
    gcs_step: int
    serial0: int | None


SERIAL0_STEP = 10
"""ArduPilot SITL's instance offset: instance I serves serial0 on TCP 5760 + 10·I."""

PORT_SCHEMES = {
    # PX4 multi-vehicle SITL: offboard API on UDP 14540 + k, one ground station on UDP 14550.
    "px4": PortScheme(api=14540, gcs=14550, gcs_step=0, serial0=None),
    # ArduPilot SITL: serial0 on TCP 5760 + 10·I, and sim_vehicle.py's MAVProxy output to
    # UDP 14550 + 10·I.
    "ardupilot": PortScheme(api=None, gcs=14550, gcs_step=10, serial0=5760),
}
"""The port conventions ``fcs-sitl vehicles --ports`` offers."""


@dataclass(frozen=True, slots=True)
class Endpoint:
    """Where one hosted vehicle sends and receives.

    Attributes:
        sysid: the vehicle's MAVLink system id.
        bound: the vehicle's own UDP socket address (clients reply here).
        api: the offboard API address it sends to (a companion listens there with udpin), or None.
        gcs: the ground-station address it also sends to, or None.
        serial0: the address of its TCP serial0 server (a companion connects with tcp:), or None.
    """

    sysid: int
    bound: tuple[str, int]
    api: tuple[str, int] | None
    gcs: tuple[str, int] | None
    serial0: tuple[str, int] | None = None


MAX_DATAGRAMS_PER_PUMP = 512
MAX_DATAGRAM_BYTES = 65_535
MAX_SERIAL0_CLIENTS = 8
MAX_SERIAL0_BACKLOG = 256 * 1024
"""Bytes kept for a TCP client that does not read; beyond them its backlog is dropped (a serial
port that is not read loses bytes too, and the MAVLink parser on the far side resynchronises)."""


@dataclass
class _StreamClient:
    sock: socket.socket
    parser: mavlink2.MAVLink = field(default_factory=_new_parser)
    backlog: bytearray = field(default_factory=bytearray)


class _Serial0:
    """A vehicle's serial0 as ArduPilot SITL serves it: a TCP server on 127.0.0.1. Every client
    gets the whole outgoing stream and may send; each has its own parser (a stream splits packets)."""

    def __init__(self, port: int) -> None:
        self.address = (LOOPBACK, port)
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.listener.bind(self.address)
            self.listener.listen(MAX_SERIAL0_CLIENTS)
            self.listener.setblocking(False)
        except OSError:
            self.listener.close()
            raise
        self.clients: list[_StreamClient] = []
        self.dropped_bytes = 0

    def sockets(self) -> list[socket.socket]:
        return [self.listener, *(c.sock for c in self.clients)]

    def accept(self) -> bool:
        """Take every pending connection; True if the set of clients changed."""
        changed = False
        while True:
            try:
                sock, _ = self.listener.accept()
            except (BlockingIOError, InterruptedError):
                return changed
            except OSError:  # e.g. the client gave up before we accepted
                return changed
            changed = True
            if len(self.clients) >= MAX_SERIAL0_CLIENTS:
                sock.close()
                continue
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # a packet goes out when sent
            self.clients.append(_StreamClient(sock))

    def read(self) -> tuple[list[tuple[_StreamClient, bytes]], bool]:
        """Every chunk waiting from every client, and whether a client went away."""
        chunks: list[tuple[_StreamClient, bytes]] = []
        gone = []
        for c in self.clients:
            for _ in range(MAX_DATAGRAMS_PER_PUMP):
                try:
                    data = c.sock.recv(MAX_DATAGRAM_BYTES)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    data = b""
                if not data:
                    gone.append(c)
                    break
                chunks.append((c, data))
        for c in gone:
            self._drop(c)
        return chunks, bool(gone)

    def write(self, packet: bytes) -> bool:
        """Send one packet to every client; True if a client went away."""
        gone = []
        for c in self.clients:
            c.backlog += packet
            try:
                sent = c.sock.send(c.backlog)
            except (BlockingIOError, InterruptedError):
                sent = 0
            except OSError:
                gone.append(c)
                continue
            del c.backlog[:sent]
            if len(c.backlog) > MAX_SERIAL0_BACKLOG:
                self.dropped_bytes += len(c.backlog)
                c.backlog.clear()
        for c in gone:
            self._drop(c)
        return bool(gone)

    def _drop(self, client: _StreamClient) -> None:
        self.clients.remove(client)
        client.sock.close()

    def close(self) -> None:
        for c in list(self.clients):
            self._drop(c)
        self.listener.close()


@dataclass
class _Slot:
    vehicle: EmulatedVehicle
    sock: socket.socket
    endpoint: Endpoint
    index: int
    send_errors: int = 0
    sent: int = 0
    destinations: list[tuple[str, int]] = field(default_factory=list)
    serial0: _Serial0 | None = None


class VehicleHost:
    """Many emulated vehicles in one process, each on its own UDP socket on 127.0.0.1.

    Args:
        vehicles: the vehicles, in port order: vehicle ``k`` sends to ``base_port + k``.
        base_port: first offboard API port (PX4 SITL: 14540), or None for no offboard API output.
        gcs_port: ground-station port (14550), or None.
        gcs_port_step: vehicle ``k`` sends to ``gcs_port + gcs_port_step * k`` (0: one ground
            station for all; ArduPilot SITL: 10).
        serial0_port: vehicle ``k`` also serves its MAVLink stream on TCP
            ``serial0_port + 10 * k`` (ArduPilot SITL: 5760), or None.
        rate_hz: tick rate of :meth:`run` / :meth:`run_async` [Hz].
        clock: wall-clock time source for :meth:`run` (the vehicles keep their own).
        tap: called with (vehicle index, outgoing?, datagram) for every datagram a
            vehicle receives or sends (telemetry logs).

    Lock-step use (the swarm orchestrator)::

        clock = ManualClock()
        host = VehicleHost.create(n, "px4", frame=frame, clock=clock, seed=seed)
        while running:
            host.pump()          # every datagram that has arrived, without blocking
            clock.advance(dt)
            host.step(dt)        # physics of every vehicle + its due telemetry, sent at once
            states = host.states()
    """

    def __init__(self, vehicles: Sequence[EmulatedVehicle], *, base_port: int | None = 14540,
                 gcs_port: int | None = 14550, gcs_port_step: int = 0, serial0_port: int | None = None,
                 rate_hz: float = 10.0, clock: Clock = time.monotonic,
                 tap: Callable[[int, bool, bytes], None] | None = None) -> None:
        self._tap = tap
        if not vehicles:
            raise ParameterError("vehicles", len(vehicles), "at least one")
        _check_ports("base_port", base_port, 1, len(vehicles))
        _check_ports("gcs_port", gcs_port, gcs_port_step, len(vehicles))
        _check_ports("serial0_port", serial0_port, SERIAL0_STEP, len(vehicles))
        if not 0 < rate_hz <= 100:
            raise ParameterError("rate_hz", rate_hz, "0 < rate <= 100")
        self.rate_hz = float(rate_hz)
        self._clock = clock
        self._slots: list[_Slot] = []
        self._socket_changes = 0  # bumped when a TCP client comes or goes (the wall-clock loops re-watch)
        try:
            for k, vehicle in enumerate(vehicles):
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                sock.setblocking(False)
                slot = _Slot(vehicle, sock, Endpoint(vehicle.sysid, (LOOPBACK, 0), None, None), k)
                self._slots.append(slot)
                sock.bind((LOOPBACK, 0))
                api = (LOOPBACK, base_port + k) if base_port else None
                gcs = (LOOPBACK, gcs_port + gcs_port_step * k) if gcs_port else None
                if serial0_port:
                    slot.serial0 = _Serial0(serial0_port + SERIAL0_STEP * k)
                bound = sock.getsockname()
                slot.endpoint = Endpoint(vehicle.sysid, (bound[0], int(bound[1])), api, gcs,
                                         slot.serial0.address if slot.serial0 else None)
                slot.destinations = [a for a in (api, gcs) if a is not None]
        except OSError:
            self.close()
            raise

    @classmethod
    def create(cls, count: int, personality: str | Personality, *, frame: LocalFrame,
               config: VehicleConfig | None = None, spawns: Sequence[SpawnState] | None = None,
               sysids: Sequence[int] | None = None, seed: int = 0, clock: Clock = time.monotonic,
               base_port: int | None = 14540, gcs_port: int | None = 14550, gcs_port_step: int = 0,
               serial0_port: int | None = None,
               tap: Callable[[int, bool, bytes], None] | None = None) -> VehicleHost:
        """``count`` vehicles of one personality, sysids 1..count unless given, seeded from ``seed``."""
        if count < 1:
            raise ParameterError("count", count, ">= 1")
        sysids = list(sysids) if sysids is not None else list(range(1, count + 1))
        spawns = list(spawns) if spawns is not None else [SpawnState() for _ in range(count)]
        if len(sysids) != count or len(spawns) != count or len(set(sysids)) != count:
            raise ParameterError("sysids/spawns", (len(sysids), len(spawns)), f"{count} distinct entries")
        cfg = config or VehicleConfig()
        seeds = np.random.SeedSequence(seed).spawn(count)
        vehicles = [
            EmulatedVehicle(sysid,
                            personality_by_name(personality) if isinstance(personality, str) else personality,
                            frame, config=cfg, spawn=spawn, rng=np.random.default_rng(ss), clock=clock)
            for sysid, spawn, ss in zip(sysids, spawns, seeds, strict=True)
        ]
        return cls(vehicles, base_port=base_port, gcs_port=gcs_port, gcs_port_step=gcs_port_step,
                   serial0_port=serial0_port, rate_hz=cfg.rate_hz, clock=clock, tap=tap)

    # ------------------------------------------------------------------ access
    @property
    def vehicles(self) -> list[EmulatedVehicle]:
        """The hosted vehicles, in port order."""
        return [s.vehicle for s in self._slots]

    @property
    def endpoints(self) -> list[Endpoint]:
        """Each vehicle's addresses, in port order."""
        return [s.endpoint for s in self._slots]

    def states(self) -> list[VehicleState]:
        """True states of all vehicles, in port order."""
        return [s.vehicle.state() for s in self._slots]

    def sockets(self) -> list[socket.socket]:
        """The vehicles' UDP sockets (non-blocking), for an outside selector or event loop."""
        return [s.sock for s in self._slots]

    def _readable(self) -> dict[socket.socket, int]:
        """Every socket to watch for input (UDP, TCP servers and their clients) -> vehicle index."""
        out = {slot.sock: slot.index for slot in self._slots}
        for slot in self._slots:
            if slot.serial0 is not None:
                out.update(dict.fromkeys(slot.serial0.sockets(), slot.index))
        return out

    def _rewatch(self, watched: dict[socket.socket, int], watch: Callable[[int, int], object],
                 unwatch: Callable[[int], object]) -> None:
        """Bring ``watched`` (socket -> its descriptor when watched) up to :meth:`_readable`.

        Sockets are unwatched by the descriptor they were watched with: a closed socket no longer
        knows its own, and its number may already belong to a new client.
        """
        want = self._readable()
        for sock in [s for s in watched if s not in want]:
            unwatch(watched.pop(sock))
        for sock, index in want.items():
            if sock not in watched:
                watched[sock] = sock.fileno()
                watch(watched[sock], index)

    # ------------------------------------------------------------------ I/O
    def pump(self) -> int:
        """Read every datagram waiting on every socket, act on it, send the replies; never blocks.

        Returns the number of datagrams read.
        """
        return sum(self.pump_vehicle(k) for k in range(len(self._slots)))

    def pump_vehicle(self, index: int) -> int:
        """:meth:`pump` for one vehicle (by port order)."""
        slot = self._slots[index]
        count = 0
        while count < MAX_DATAGRAMS_PER_PUMP:
            try:
                data, addr = slot.sock.recvfrom(MAX_DATAGRAM_BYTES)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ICMP port unreachable surfacing on Linux
                continue
            count += 1
            if addr[0] != LOOPBACK:
                continue
            if self._tap is not None:
                self._tap(index, False, data)
            slot.vehicle.handle_datagram(data)
        if slot.serial0 is not None:
            count += self._pump_serial0(slot, slot.serial0)
        self._flush(slot)
        return count

    def _pump_serial0(self, slot: _Slot, serial0: _Serial0) -> int:
        changed = serial0.accept()
        chunks, gone = serial0.read()
        if changed or gone:
            self._socket_changes += 1
        for client, data in chunks:
            if self._tap is not None:
                self._tap(slot.index, False, data)
            slot.vehicle.handle_stream(client.parser, data)
        return len(chunks)

    def step(self, dt_s: float, frozen: Sequence[bool] | None = None) -> None:
        """Advance every vehicle by ``dt_s`` and send what they queued.

        ``frozen[k]``: vehicle k only publishes its telemetry and does not move
        (a vehicle that has not joined the mission yet).
        """
        for slot in self._slots:
            if frozen is not None and frozen[slot.index]:
                slot.vehicle.publish(dt_s)
            else:
                slot.vehicle.step(dt_s)
            self._flush(slot)

    def flush(self) -> None:
        """Send every vehicle's queued packets."""
        for slot in self._slots:
            self._flush(slot)

    def _flush(self, slot: _Slot) -> None:
        for packet in slot.vehicle.drain_outbox():
            if self._tap is not None:
                self._tap(slot.index, True, packet)
            for dest in slot.destinations:
                try:
                    slot.sock.sendto(packet, dest)
                    slot.sent += 1
                except OSError:
                    slot.send_errors += 1
            if slot.serial0 is not None and slot.serial0.clients and slot.serial0.write(packet):
                self._socket_changes += 1

    # ------------------------------------------------------------------ wall clock
    def run(self, stop: threading.Event | None = None, duration_s: float | None = None) -> None:
        """Run on the wall clock at ``rate_hz`` until ``stop`` is set or ``duration_s`` has passed.

        One selector over all sockets; it sleeps until the next tick or the next datagram.
        """
        dt = 1.0 / self.rate_hz
        stop = stop or threading.Event()
        start = self._clock()
        next_tick = start
        watched: dict[socket.socket, int] = {}
        seen = -1
        with selectors.DefaultSelector() as sel:
            while not stop.is_set():
                if seen != self._socket_changes:
                    seen = self._socket_changes
                    self._rewatch(watched, lambda fd, k: sel.register(fd, selectors.EVENT_READ, k),
                                  sel.unregister)
                now = self._clock()
                if duration_s is not None and now - start >= duration_s:
                    break
                if now >= next_tick:
                    self.pump()
                    self.step(dt)
                    next_tick += dt
                    if next_tick < now - 5 * dt:  # stalled (debugger, suspended): resynchronise
                        next_tick = now + dt
                    continue
                for key, _ in sel.select(timeout=min(next_tick - now, dt)):
                    self.pump_vehicle(int(key.data))

    async def run_async(self, stop: asyncio.Event | None = None) -> None:
        """:meth:`run` on an asyncio loop: readers on the sockets, a tick every 1/rate_hz s."""
        loop = asyncio.get_running_loop()
        dt = 1.0 / self.rate_hz
        watched: dict[socket.socket, int] = {}
        seen = -1

        def rewatch() -> None:  # when a TCP client came or went
            nonlocal seen
            if seen != self._socket_changes:
                seen = self._socket_changes
                self._rewatch(watched, lambda fd, k: loop.add_reader(fd, pump, k), loop.remove_reader)

        def pump(index: int) -> None:
            self.pump_vehicle(index)
            rewatch()

        rewatch()
        try:
            next_tick = self._clock()
            while stop is None or not stop.is_set():
                rewatch()
                now = self._clock()
                if now < next_tick:
                    await asyncio.sleep(next_tick - now)
                    continue
                self.step(dt)
                next_tick += dt
                if next_tick < now - 5 * dt:
                    next_tick = now + dt
        finally:
            for fd in watched.values():
                loop.remove_reader(fd)

    def close(self) -> None:
        """Close every socket (idempotent)."""
        for slot in self._slots:
            slot.sock.close()
            if slot.serial0 is not None:
                slot.serial0.close()

    def __enter__(self) -> VehicleHost:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _check_ports(name: str, first: int | None, step: int, count: int) -> None:
    """``first + step * k`` for k < count must be ports (None: not used)."""
    if first is None:
        return
    last = first + step * (count - 1)
    if not 1 <= first <= 65535 or step < 0 or last > 65535:
        raise ParameterError(name, first, f"a port such that {count} vehicles' ports "
                                          f"({name} + {step}·k) lie in 1..65535")


# ====================================================================== CLI


def _parse_home(text: str) -> LocalFrame:
    try:
        lat, lon, alt = (float(x) for x in text.split(","))
        return LocalFrame(lat, lon, alt)
    except (ValueError, ParameterError) as exc:
        raise argparse.ArgumentTypeError(f"--home wants LAT,LON,ALT in degrees and metres: {exc}") from None


def register(subparsers: Any) -> None:
    """Add ``fcs-sitl vehicles`` to the ``fcs-sitl`` parser."""
    p = subparsers.add_parser("vehicles", help="run emulated PX4 / ArduPilot vehicles on loopback UDP",
                              description="Run N emulated autopilots (MAVLink 2 over UDP on 127.0.0.1), "
                              "like PX4's multi-vehicle SITL, until Ctrl-C.")
    p.add_argument("--count", type=int_in(1, 250), default=1, help="number of vehicles (sysids 1..N)")
    p.add_argument("--personality", choices=("px4", "ardupilot"), default="px4", help="firmware to emulate")
    p.add_argument("--home", type=_parse_home, default=LocalFrame(47.397742, 8.545594, 488.0),
                   metavar="LAT,LON,ALT",
                   help="frame origin, vehicle 1's home [deg, deg, m AMSL] (default: 47.397742,8.545594,488, "
                        "PX4 SITL's home)")
    p.add_argument("--rate-hz", type=positive_float, default=10.0, help="control/telemetry rate [Hz]")
    p.add_argument("--ports", choices=sorted(PORT_SCHEMES), default="px4",
                   help="port convention: px4 = vehicle k sends to UDP 14540+k and 14550; ardupilot = "
                        "vehicle k serves serial0 on TCP 5760+10k and sends to UDP 14550+10k "
                        "(default: px4, for either personality)")
    p.add_argument("--base-port", type=int_in(0, 65535), default=None,
                   help="vehicle k sends to UDP BASE_PORT+k, the offboard API port (0: none; "
                        "default: 14540 with --ports px4, none with --ports ardupilot)")
    p.add_argument("--gcs-port", type=int_in(0, 65535), default=None,
                   help="ground station UDP port of vehicle 0 (0: none; default 14550)")
    p.add_argument("--serial0-port", type=int_in(0, 65535), default=None,
                   help="vehicle k serves serial0 on TCP SERIAL0_PORT+10k (0: none; "
                        "default: 5760 with --ports ardupilot, none with --ports px4)")
    p.add_argument("--disturbance", type=fraction, default=0.0, help="velocity disturbance, fraction of Vmax")
    p.add_argument("--gps-noise", type=nonneg_float, default=0.0, help="reported position noise std [m]")
    p.add_argument("--seed", type=seed, default=0, help="random seed")
    p.add_argument("--spacing", type=nonneg_float, default=3.0,
                   help="vehicles spawn this far apart eastwards [m]")
    p.add_argument("--vmax", type=positive_float, default=10.0, help="horizontal speed limit [m/s]")
    p.add_argument("--amax", type=positive_float, default=5.0, help="horizontal acceleration limit [m/s^2]")
    p.add_argument("--takeoff-alt", type=positive_float, default=5.0,
                   help="takeoff altitude when a takeoff command gives none [m]")
    p.add_argument("--duration", type=positive_float, default=None,
                   help="stop after this many seconds (default: run until Ctrl-C)")
    p.set_defaults(func=run_vehicles)


def _address(addr: tuple[str, int] | None) -> str:
    return f"{addr[0]}:{addr[1]}" if addr else "-"


def run_vehicles(args: argparse.Namespace) -> int:
    """``fcs-sitl vehicles``: build the host from parsed arguments and run it until stopped."""
    try:
        config = VehicleConfig(vmax_mps=args.vmax, amax_mps2=args.amax, takeoff_alt_m=args.takeoff_alt,
                               rate_hz=args.rate_hz, disturbance=args.disturbance,
                               gps_pos_noise_m=args.gps_noise)
        spawns = [SpawnState(pos_ne_m=(0.0, k * args.spacing)) for k in range(args.count)]
        scheme = PORT_SCHEMES[args.ports]

        def port(given: int | None, default: int | None) -> int | None:
            return (given or None) if given is not None else default

        host = VehicleHost.create(args.count, args.personality, frame=args.home, config=config,
                                  spawns=spawns, seed=args.seed, base_port=port(args.base_port, scheme.api),
                                  gcs_port=port(args.gcs_port, scheme.gcs), gcs_port_step=scheme.gcs_step,
                                  serial0_port=port(args.serial0_port, scheme.serial0))
    except (ParameterError, OSError) as exc:
        print(f"fcs-sitl vehicles: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def _stop(signum: int, frame: FrameType | None) -> None:
        stop.set()

    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with host:
            for ep in host.endpoints:
                serial0 = f" serial0=tcp:{_address(ep.serial0)}" if ep.serial0 else ""
                print(f"vehicle sysid={ep.sysid} personality={args.personality} api={_address(ep.api)} "
                      f"gcs={_address(ep.gcs)}{serial0} local={_address(ep.bound)}", flush=True)
            host.run(stop, duration_s=args.duration)
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)
    print("vehicles stopped", flush=True)
    return 0

