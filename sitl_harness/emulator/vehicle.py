"""One emulated autopilot speaking MAVLink 2: its parts, joined.

:class:`EmulatedVehicle` has no sockets: bytes go in through :meth:`~EmulatedVehicle.handle_datagram`,
encoded MAVLink 2 packets come out of :meth:`~EmulatedVehicle.drain_outbox`, and time advances only in
:meth:`~EmulatedVehicle.step`. It is made of one object per job, each given what it needs:

- :class:`~sitl_harness.emulator.link.Inbox` / :class:`~sitl_harness.emulator.link.Outbox` - bytes to
  handlers, packets to the host;
- :class:`~sitl_harness.emulator.modes.FlightModes` - arming, flight modes, take-off / landing / RTL,
  the setpoint-loss failsafe and auto-disarm;
- :class:`~sitl_harness.emulator.commands.Commands` - COMMAND_LONG / COMMAND_INT, SET_MODE, acks;
- :class:`~sitl_harness.emulator.params.Parameters` - the parameter set and protocol;
- :class:`~sitl_harness.emulator.setpoints.SetpointStream` and
  :class:`~sitl_harness.emulator.motion.Motion` - setpoints received, and the physics that follows them;
- :class:`~sitl_harness.emulator.telemetry.Telemetry` - the message streams;
- :class:`~sitl_harness.emulator.companion.CompanionReports` - the own companion's phase and escapes;
- :class:`~sitl_harness.emulator.invariants.SafetyMonitor` - the safety invariants over everything the
  companion sends (``vehicle.safety``);
- a :class:`~sitl_harness.emulator.personalities.Personality` - everything PX4 and ArduPilot do differently.
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from fcs_companion.errors import ParameterError
from fcs_companion.geodesy import LocalFrame
from sitl_harness.emulator.commands import Commands
from sitl_harness.emulator.companion import CompanionReports
from sitl_harness.emulator.invariants import SafetyMonitor
from sitl_harness.emulator.link import Addressed, Inbox, Outbox, VehicleLog
from sitl_harness.emulator.modes import FlightModes
from sitl_harness.emulator.motion import Motion
from sitl_harness.emulator.params import Parameters
from sitl_harness.emulator.personalities import Personality
from sitl_harness.emulator.setpoints import SetpointStream
from sitl_harness.emulator.state import (
    Body,
    Clock,
    FloatArray,
    LandedState,
    SpawnState,
    VehicleConfig,
    VehicleState,
    VehicleStats,
)
from sitl_harness.emulator.telemetry import MSG_HEARTBEAT, Telemetry

__all__ = ["EmulatedVehicle"]

log = logging.getLogger(__name__)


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
        self.config = cfg = config or VehicleConfig()
        spawn = spawn or SpawnState()
        self._clock = clock
        gen = rng if rng is not None else np.random.default_rng(sysid)
        rng_disturbance, rng_noise = gen.spawn(2)
        vlog = VehicleLog(log, sysid)
        self.stats = VehicleStats()
        self.outbox = Outbox(sysid, vlog)
        self.parameters = Parameters(sysid, personality, cfg, self.outbox, vlog)
        self.params = self.parameters.values
        """Every parameter's value (the same dict as ``parameters.values``)."""
        now = clock()
        self.time_s = now
        self.body = Body.spawned(spawn, cfg.takeoff_alt_m)
        self.setpoints = SetpointStream(personality, self.params, clock, self.stats, now)
        self.modes = FlightModes(personality, self.params, self.body, self.setpoints, frame.alt_m, spawn,
                                 clock=clock, say=self.outbox.statustext, announce=self._announce, log=vlog,
                                 watch=self._mode_changed)
        self.safety = SafetyMonitor(sysid, personality, cfg, self.body, self.modes, self.params, clock)
        """The safety invariants over what the companion sends (docs/sitl.md)."""
        self.motion = Motion(personality, cfg, self.params, self.body, self.modes, self.setpoints,
                             rng_disturbance)
        self.telemetry = Telemetry(sysid, personality, frame, cfg, self.body, self.modes, self.outbox,
                                   clock=clock, boot_s=now, rng=rng_noise)
        self.commands = Commands(personality, self.modes, self.telemetry, self.outbox, self.stats, vlog)
        self.companion = CompanionReports(sysid, self.stats)
        self.inbox = inbox = Inbox(sysid, self.stats, vlog)
        inbox.watcher = self.safety
        for msg_type, handler, addressed in (
            ("COMMAND_LONG", self.commands.on_command_long, Addressed.COMPONENT),
            ("COMMAND_INT", self.commands.on_command_int, Addressed.COMPONENT),
            ("SET_MODE", self.commands.on_set_mode, Addressed.SYSTEM),
            ("SET_POSITION_TARGET_LOCAL_NED", self._on_setpoint, Addressed.COMPONENT),
            ("HEARTBEAT", self.companion.on_heartbeat, Addressed.ANYONE),
            ("NAMED_VALUE_INT", self.companion.on_named_value_int, Addressed.ANYONE),
            ("PARAM_REQUEST_LIST", self.parameters.on_request_list, Addressed.COMPONENT),
            ("PARAM_REQUEST_READ", self.parameters.on_request_read, Addressed.COMPONENT),
            ("PARAM_SET", self._on_param_set, Addressed.COMPONENT),
            ("MISSION_REQUEST_LIST", self.commands.on_mission_request_list, Addressed.COMPONENT),
        ):
            inbox.route(msg_type, handler, addressed)

    def _announce(self) -> None:
        self.telemetry.emit(MSG_HEARTBEAT)

    def _on_setpoint(self, msg: Any) -> None:
        taken = self.stats.setpoints - self.stats.rejected_setpoints
        self.setpoints.receive(msg, self.modes.mode)
        if (self.stats.setpoints - self.stats.rejected_setpoints > taken
                and self.modes.takeoff_target_m is not None and self.personality.setpoint_aborts_takeoff):
            self.modes.abort_takeoff()

    def _mode_changed(self, old: str, new: str) -> None:
        self.safety.mode_changed(old, new)

    def _on_param_set(self, msg: Any) -> None:
        self.safety.limits_changing(self.motion.vmax_mps, self.motion.amax_mps2)
        self.parameters.on_set(msg)

    # ------------------------------------------------------------------ state access
    @property
    def armed(self) -> bool:
        """Whether the motors are armed."""
        return self.modes.armed

    @property
    def mode(self) -> str:
        """The flight mode's name (the personality's)."""
        return self.modes.mode

    @property
    def landed_state(self) -> LandedState:
        """MAV_LANDED_STATE now."""
        return self.modes.landed_state

    @property
    def home_ne_m(self) -> FloatArray:
        """Home [m; north-east about the frame origin]."""
        return self.body.home_ne_m

    @property
    def pos_ne_m(self) -> FloatArray:
        """True position [m; north-east about the frame origin]."""
        return self.body.pos_ne_m

    @property
    def vel_ne_mps(self) -> FloatArray:
        """True velocity [m/s; north-east]."""
        return self.body.vel_ne_mps

    @property
    def alt_m(self) -> float:
        """True altitude [m above home]."""
        return self.body.alt_m

    @property
    def vz_up_mps(self) -> float:
        """True climb rate [m/s, up positive]."""
        return self.body.vz_up_mps

    @property
    def on_ground(self) -> bool:
        """Whether the vehicle rests on the ground."""
        return self.body.on_ground

    @property
    def vmax_mps(self) -> float:
        """Current horizontal speed limit [m/s] (from the parameters)."""
        return self.motion.vmax_mps

    @property
    def amax_mps2(self) -> float:
        """Current horizontal acceleration limit [m/s^2] (from the parameters)."""
        return self.motion.amax_mps2

    @property
    def companion_phase(self) -> int | None:
        """custom_mode of the last HEARTBEAT from this vehicle's own companion (its phase)."""
        return self.companion.phase

    @property
    def companion_escapes(self) -> int | None:
        """The last FCS_ESC from this vehicle's own companion: its escape events so far (None: none heard)."""
        return self.companion.escapes

    @property
    def last_setpoint_boot_ms(self) -> int | None:
        """time_boot_ms of the last SET_POSITION_TARGET_LOCAL_NED received."""
        return self.setpoints.last_boot_ms

    def state(self) -> VehicleState:
        """The true state (what the swarm orchestrator scores; telemetry adds noise to it)."""
        b = self.body
        return VehicleState(time_s=self.time_s, pos_ne_m=b.pos_ne_m.copy(), vel_ne_mps=b.vel_ne_mps.copy(),
                            alt_m=b.alt_m, vz_up_mps=b.vz_up_mps, armed=self.modes.armed,
                            mode=self.modes.mode, landed_state=self.modes.landed_state)

    # ------------------------------------------------------------------ MAVLink in and out
    def handle_datagram(self, data: bytes) -> None:
        """Decode one datagram's MAVLink packets and act on them; garbage is counted and dropped."""
        self.inbox.handle_datagram(data)

    def handle_stream(self, parser: mavlink2.MAVLink, data: bytes) -> None:
        """Act on bytes read from a stream link (TCP serial0) with that link's own parser."""
        self.inbox.handle_stream(parser, data)

    def handle_message(self, msg: mavlink2.MAVLink_message) -> None:
        """Act on one decoded message."""
        self.inbox.handle_message(msg)

    def drain_outbox(self) -> list[bytes]:
        """Encoded MAVLink 2 packets produced since the last call, in order."""
        return self.outbox.drain()

    def send(self, msg: mavlink2.MAVLink_message) -> None:
        """Queue any message from this autopilot (sysid, compid 1); the host sends it."""
        self.outbox.send(msg)

    def forward(self, packet: bytes) -> None:
        """Queue a packet from someone else unchanged, as MAVLink routing forwards a
        ground station's message to the companion."""
        self.safety.forwarded(packet)
        self.outbox.forward(packet)

    def system_time(self, time_boot_ms: int | None = None) -> mavlink2.MAVLink_message:
        """A SYSTEM_TIME message (UTC with the boot time; the lock-step harness's tick to the companion)."""
        return self.telemetry.system_time(time_boot_ms)

    # ------------------------------------------------------------------ overrides
    def set_limits(self, vmax_mps: float, amax_mps2: float) -> None:
        """Change Vmax/Amax in flight (through the firmware's parameters, as a PARAM_SET would)."""
        self.safety.limits_changing(self.motion.vmax_mps, self.motion.amax_mps2)
        self.parameters.set_limits(vmax_mps, amax_mps2)

    def set_mode(self, mode: str) -> None:
        """Put the vehicle in ``mode`` without any check (operator/orchestrator override)."""
        self.modes.override_mode(mode)

    def set_position_valid(self, valid: bool) -> None:
        """Lose (False) or regain the own position, as on a GPS loss: no position messages meanwhile."""
        self.telemetry.position_valid = valid

    def set_position_offset(self, offset_ne_m: tuple[float, float]) -> None:
        """Report every position this far [m; north, east] from the truth (a GPS jump or drift; the
        vehicle itself flies on its true state, which is what the referee scores)."""
        self.telemetry.position_offset_ne_m = np.array(offset_ne_m, dtype=float)

    # ------------------------------------------------------------------ time
    def publish(self, dt_s: float) -> None:
        """Queue the telemetry that is due without moving the vehicle (a frozen start-up tick)."""
        now = self._clock()
        self.time_s = now
        self.telemetry.emit_due(now, dt_s)

    def step(self, dt_s: float) -> None:
        """Advance the vehicle by one tick of ``dt_s`` and queue the telemetry that is due."""
        if not (dt_s > 0.0 and math.isfinite(dt_s)):
            raise ParameterError("dt_s", dt_s, "> 0")
        now = self._clock()
        self.time_s = now
        disturbance = self.motion.draw_disturbance()
        self.modes.check_setpoint_loss(now)
        self.motion.step_vertical(dt_s, now)
        self.motion.step_horizontal(dt_s, disturbance)
        self.modes.auto_disarm(now)
        self.telemetry.report()
        self.telemetry.emit_due(now, dt_s)
