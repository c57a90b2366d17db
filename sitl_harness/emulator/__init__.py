"""Emulated PX4 and ArduPilot autopilots behind real MAVLink, for companions and ground stations.

May import: ``fcs_companion`` (core plant model, geodesy, MAVLink packets) and pymavlink; never the
batch engine, the swarm, the experiments or the benchmarks.

Modules by job:

- :mod:`~sitl_harness.emulator.vehicle` - :class:`EmulatedVehicle`, one autopilot without sockets,
  joined from the parts below;
- :mod:`~sitl_harness.emulator.state` - configuration, spawn, true state, counters;
- :mod:`~sitl_harness.emulator.link` - bytes in to the handlers, packets out;
- :mod:`~sitl_harness.emulator.modes` - arming and the flight-mode state machine, failsafes;
- :mod:`~sitl_harness.emulator.commands` - COMMAND_LONG / COMMAND_INT, SET_MODE and their acks;
- :mod:`~sitl_harness.emulator.params` - the parameter set and the parameter protocol;
- :mod:`~sitl_harness.emulator.setpoints` - the companion's setpoint stream;
- :mod:`~sitl_harness.emulator.motion` - setpoint following and the plant step (Eq. 2-3);
- :mod:`~sitl_harness.emulator.response` - the ``plant`` and ``autopilot`` responses to a setpoint
  (the firmware's measured velocity loop);
- :mod:`~sitl_harness.emulator.telemetry` - the message streams and their builders;
- :mod:`~sitl_harness.emulator.companion` - the own companion's phase and escape count;
- :mod:`~sitl_harness.emulator.invariants` - the safety invariants over what the companion sends;
- :mod:`~sitl_harness.emulator.personalities` - what PX4 and ArduPilot Copter do differently;
- :mod:`~sitl_harness.emulator.host` - :class:`VehicleHost`, many vehicles on loopback sockets;
- :mod:`~sitl_harness.emulator.serial0` - ArduPilot's serial0 as a TCP stream;
- :mod:`~sitl_harness.emulator.cli` - ``fcs-sitl vehicles``.

Importing this package forces MAVLink 2 (``MAVLINK20=1``) before pymavlink is loaded.
"""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"  # pymavlink picks its dialect generation at import time

from fcs_companion.clock import ManualClock
from sitl_harness.emulator.host import PORT_SCHEMES, SERIAL0_STEP, Endpoint, PortScheme, VehicleHost
from sitl_harness.emulator.personalities import (
    PERSONALITIES,
    ArduPilotCopter,
    Personality,
    Px4,
    personality_by_name,
)
from sitl_harness.emulator.state import (
    Clock,
    LandedState,
    SpawnState,
    VehicleConfig,
    VehicleState,
    VehicleStats,
)
from sitl_harness.emulator.vehicle import EmulatedVehicle

__all__ = [
    "PERSONALITIES",
    "PORT_SCHEMES",
    "SERIAL0_STEP",
    "ArduPilotCopter",
    "Clock",
    "EmulatedVehicle",
    "Endpoint",
    "LandedState",
    "ManualClock",
    "Personality",
    "PortScheme",
    "Px4",
    "SpawnState",
    "VehicleConfig",
    "VehicleHost",
    "VehicleState",
    "VehicleStats",
    "personality_by_name",
]
