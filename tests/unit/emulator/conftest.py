"""Shared fixtures of the emulator's unit tests.

- ``bench``: one whole :class:`EmulatedVehicle` on a manual clock, driven through its byte seam
  (``handle_datagram`` / ``drain_outbox``) by a ground station's encoder and decoder.
- ``flight``: the vehicle's parts (parameters, body, setpoint stream, mode state machine, motion,
  telemetry, commands) joined as the vehicle joins them, but without the inbox or any parser, and
  with what the mode state machine says and announces also recorded; each part is tested through
  its own methods.
- ``wire``: a message as it arrives (packed by a sender, decoded), with its source ids.
"""

from __future__ import annotations

import logging
import math
import os

os.environ["MAVLINK20"] = "1"

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from fcs_companion.clock import ManualClock
from fcs_companion.geodesy import LocalFrame
from sitl_harness.emulator import EmulatedVehicle, LandedState, SpawnState, VehicleConfig, personality_by_name
from sitl_harness.emulator.commands import Commands
from sitl_harness.emulator.link import Outbox, VehicleLog
from sitl_harness.emulator.modes import FlightModes
from sitl_harness.emulator.motion import Motion
from sitl_harness.emulator.params import Parameters
from sitl_harness.emulator.setpoints import SetpointStream
from sitl_harness.emulator.state import Body, VehicleStats
from sitl_harness.emulator.telemetry import MSG_HEARTBEAT, Telemetry

FRAME = LocalFrame(47.397742, 8.545594, 488.0)
DT = 0.1
GCS = (245, 190)


class Bench:
    """One vehicle on a manual clock with a ground station's encoder and decoder."""

    def __init__(self, personality: str = "px4", *, spawn: SpawnState | None = None,
                 config: VehicleConfig | None = None, seed: int = 1) -> None:
        self.clock = ManualClock(100.0)
        self.v = EmulatedVehicle(1, personality_by_name(personality), FRAME, config=config, spawn=spawn,
                                 rng=np.random.default_rng(seed), clock=self.clock)
        self.gcs = mavlink2.MAVLink(None, srcSystem=GCS[0], srcComponent=GCS[1])
        self.received: list[Any] = []

    def send(self, msg: Any) -> list[Any]:
        self.v.handle_datagram(bytes(msg.pack(self.gcs)))
        return self.out()

    def out(self) -> list[Any]:
        parser = mavlink2.MAVLink(None)
        msgs: list[Any] = []
        for packet in self.v.drain_outbox():
            msgs.extend(parser.parse_buffer(packet) or [])
        self.received.extend(msgs)
        return msgs

    def command(self, command: int, *params: float) -> int:
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        acks = [m for m in self.send(self.gcs.command_long_encode(1, 1, command, 0, *p))
                if m.get_type() == "COMMAND_ACK"]
        assert len(acks) == 1 and acks[0].command == command
        assert acks[0].target_system == GCS[0] and acks[0].target_component == GCS[1]
        return int(acks[0].result)

    def setpoint(self, type_mask: int, pos: tuple[float, float, float] = (0, 0, 0),
                 vel: tuple[float, float, float] = (0, 0, 0), acc: tuple[float, float, float] = (0, 0, 0),
                 frame: int = 1) -> None:
        self.send(self.gcs.set_position_target_local_ned_encode(0, 1, 1, frame, type_mask, *pos, *vel, *acc,
                                                                0.0, 0.0))

    def tick(self, n: int = 1, each: Any = None) -> list[Any]:
        msgs: list[Any] = []
        for _ in range(n):
            if each is not None:
                each()
            self.clock.advance(DT)
            self.v.step(DT)
            msgs.extend(self.out())
        return msgs

    def fly(self, alt_param7: float = math.nan) -> None:
        if self.v.personality.name == "ardupilot":
            assert self.command(176, 1, 4) == mavlink2.MAV_RESULT_ACCEPTED
        assert self.command(400, 1) == mavlink2.MAV_RESULT_ACCEPTED
        assert self.command(22, 0, 0, 0, 0, 0, 0, alt_param7) == mavlink2.MAV_RESULT_ACCEPTED
        self.tick(100)
        assert self.v.landed_state is LandedState.IN_AIR
        assert self.v.alt_m == pytest.approx(5.0, abs=0.2)


def decode(packets: list[bytes]) -> list[Any]:
    """The messages in encoded packets."""
    parser = mavlink2.MAVLink(None)
    return [m for p in packets for m in parser.parse_buffer(p) or []]


def arrived(msg: Any, src: tuple[int, int] = GCS) -> Any:
    """``msg`` packed by ``src`` (sysid, compid) and decoded, as a handler gets it."""
    sender = mavlink2.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    (out,) = mavlink2.MAVLink(None).parse_buffer(bytes(msg.pack(sender))) or []
    return out


class Flight:
    """The vehicle's parts without the inbox: what each gets, and what the mode machine says."""

    def __init__(self, personality: str = "px4", *, spawn: SpawnState | None = None,
                 config: VehicleConfig | None = None, seed: int = 1) -> None:
        self.clock = ManualClock(100.0)
        self.personality = personality_by_name(personality)
        self.config = config or VehicleConfig()
        spawn = spawn or SpawnState()
        log = VehicleLog(logging.getLogger("test.emulator"), 1)
        self.stats = VehicleStats()
        self.outbox = Outbox(1, log)
        self.parameters = Parameters(1, self.personality, self.config, self.outbox, log)
        self.params = self.parameters.values
        self.body = Body.spawned(spawn, self.config.takeoff_alt_m)
        self.setpoints = SetpointStream(self.personality, self.params, self.clock, self.stats, self.clock())
        self.said: list[tuple[int, str]] = []
        self.announced = 0
        self.modes = FlightModes(self.personality, self.params, self.body, self.setpoints, FRAME.alt_m, spawn,
                                 clock=self.clock, say=self._say, announce=self._announce, log=log)
        rng_disturbance, rng_noise = np.random.default_rng(seed).spawn(2)
        self.motion = Motion(self.personality, self.config, self.params, self.body, self.modes,
                             self.setpoints, rng_disturbance)
        self.telemetry = Telemetry(1, self.personality, FRAME, self.config, self.body, self.modes,
                                   self.outbox, clock=self.clock, boot_s=self.clock(), rng=rng_noise)
        self.commands = Commands(self.personality, self.modes, self.telemetry, self.outbox, self.stats, log)

    def _say(self, severity: int, text: str) -> None:
        self.said.append((severity, text))
        self.outbox.statustext(severity, text)

    def _announce(self) -> None:
        self.announced += 1
        self.telemetry.emit(MSG_HEARTBEAT)

    def texts(self) -> list[str]:
        return [text for _, text in self.said]

    def setpoint(self, type_mask: int, pos: tuple[float, float, float] = (0, 0, 0),
                 vel: tuple[float, float, float] = (0, 0, 0), acc: tuple[float, float, float] = (0, 0, 0),
                 boot_ms: int = 0) -> None:
        """A SET_POSITION_TARGET_LOCAL_NED (LOCAL_NED) offered to the setpoint stream in the current mode."""
        msg = mavlink2.MAVLink_set_position_target_local_ned_message(boot_ms, 1, 1, 1, type_mask, *pos, *vel,
                                                                     *acc, 0.0, 0.0)
        self.setpoints.receive(msg, self.modes.mode)

    def move(self, n: int = 1, each: Callable[[], None] | None = None) -> None:
        """``n`` ticks of the mode machine and the motion, in the vehicle's order (no telemetry)."""
        for _ in range(n):
            if each is not None:
                each()
            self.clock.advance(DT)
            now = self.clock()
            disturbance = self.motion.draw_disturbance()
            self.modes.check_setpoint_loss(now)
            self.motion.step_vertical(DT, now)
            self.motion.step_horizontal(DT, disturbance)
            self.modes.auto_disarm(now)


@pytest.fixture
def bench() -> Callable[..., Bench]:
    """Make a :class:`Bench` (personality, spawn=, config=, seed=)."""
    return Bench


@pytest.fixture
def flight() -> Callable[..., Flight]:
    """Make a :class:`Flight` (personality, spawn=, config=, seed=)."""
    return Flight


@pytest.fixture
def wire() -> Callable[..., Any]:
    """:func:`arrived`: a message as a handler gets it."""
    return arrived


@pytest.fixture
def decoded() -> Callable[[list[bytes]], list[Any]]:
    """:func:`decode`: the messages in encoded packets."""
    return decode
