"""The emulated autopilot's command protocol: COMMAND_LONG / COMMAND_INT, SET_MODE, MISSION_REQUEST_LIST.

:class:`Commands` decodes each command's parameters, asks the mode state machine or the telemetry to
act, and answers every command with exactly one COMMAND_ACK to its sender (MAV_RESULT_UNSUPPORTED for
a command it does not know). What a command asks to be sent (REQUEST_MESSAGE,
GET_MESSAGE_INTERVAL) goes out after its ACK, as PX4 does; what the change itself announces
(STATUSTEXT, HEARTBEAT) goes out before it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from sitl_harness.emulator.link import Outbox, VehicleLog
from sitl_harness.emulator.modes import Answer, FlightModes
from sitl_harness.emulator.personalities import Personality
from sitl_harness.emulator.state import VehicleStats
from sitl_harness.emulator.telemetry import MSG_AUTOPILOT_VERSION, Telemetry

__all__ = ["Commands"]

MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3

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
FORCE_MAGIC = 21196  # ARM_DISARM param2: skip checks (force disarm in flight)
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1

Params = tuple[float, ...]


_MODE_RESULTS = {Answer.ACCEPTED: MAV_RESULT_ACCEPTED, Answer.DENIED: MAV_RESULT_DENIED,
                 Answer.TRY_LATER: MAV_RESULT_TEMPORARILY_REJECTED}


def _result(accepted: bool) -> int:
    return MAV_RESULT_ACCEPTED if accepted else MAV_RESULT_DENIED


class Commands:
    """Commands to one vehicle, and their acknowledgements.

    Args:
        personality: mode numbering (DO_SET_MODE, SET_MODE) and whether SET_MODE is acked.
        modes: the mode state machine the commands act on.
        telemetry: message intervals and requested messages.
        outbox: where ACKs and answers are queued.
        stats: the command counter.
        log: the vehicle's logger.
    """

    def __init__(self, personality: Personality, modes: FlightModes, telemetry: Telemetry, outbox: Outbox,
                 stats: VehicleStats, log: VehicleLog) -> None:
        self._p = personality
        self._modes = modes
        self._telemetry = telemetry
        self._outbox = outbox
        self._stats = stats
        self._log = log
        self._table: dict[int, Callable[[Params], int]] = {
            MAV_CMD_COMPONENT_ARM_DISARM: self._arm_disarm,
            MAV_CMD_DO_SET_MODE: self._set_mode,
            MAV_CMD_NAV_TAKEOFF: lambda p: _result(modes.takeoff(p[6])),
            MAV_CMD_NAV_LAND: lambda p: _result(modes.land()),
            MAV_CMD_NAV_RETURN_TO_LAUNCH: lambda p: _result(modes.return_to_launch()),
            MAV_CMD_SET_MESSAGE_INTERVAL: self._set_message_interval,
            MAV_CMD_GET_MESSAGE_INTERVAL: self._get_message_interval,
            MAV_CMD_REQUEST_MESSAGE: self._request_message,
            MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: lambda p: MAV_RESULT_ACCEPTED,
        }

    # ------------------------------------------------------------------ messages
    def on_command_long(self, msg: Any) -> None:
        """COMMAND_LONG for this vehicle."""
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self.execute(msg.command, params, msg.get_srcSystem(), msg.get_srcComponent())

    def on_command_int(self, msg: Any) -> None:
        """COMMAND_INT for this vehicle (x, y as params 5, 6)."""
        params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        self.execute(msg.command, params, msg.get_srcSystem(), msg.get_srcComponent())

    def on_set_mode(self, msg: Any) -> None:
        """The SET_MODE message (custom_mode in the firmware's numbering); Copter acks it as command 11."""
        mode = None
        if msg.base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            mode = self._p.mode_from_custom(msg.custom_mode)
        result = MAV_RESULT_DENIED if mode is None else _MODE_RESULTS[self._modes.request_mode(mode)]
        if self._p.acks_set_mode_message:
            self._outbox.ack(MSG_ID_SET_MODE, result, msg.get_srcSystem(), msg.get_srcComponent())

    def on_mission_request_list(self, msg: Any) -> None:
        """MISSION_REQUEST_LIST: the vehicle holds no mission (count 0)."""
        self._outbox.send(self._outbox.mav.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(),
                                                                0, getattr(msg, "mission_type", 0)))

    def execute(self, command: int, p: Params, src_sys: int, src_comp: int) -> int:
        """Run ``command`` with params 1-7 ``p``, ack it to ``src_sys``/``src_comp``, then send what it
        asked for; returns the MAV_RESULT."""
        self._stats.commands += 1
        handler = self._table.get(command)
        result = MAV_RESULT_UNSUPPORTED if handler is None else handler(p)
        self._log.debug("command %d %s from %d/%d -> result %d", command, p, src_sys, src_comp, result)
        self._outbox.ack(command, result, src_sys, src_comp)
        if result != MAV_RESULT_ACCEPTED:
            return result
        if command == MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._telemetry.emit(MSG_AUTOPILOT_VERSION)
        elif command == MAV_CMD_REQUEST_MESSAGE:
            self._telemetry.emit(int(p[0]))
        elif command == MAV_CMD_GET_MESSAGE_INTERVAL:
            msg_id = int(p[0])
            self._outbox.send(self._outbox.mav.message_interval_encode(msg_id,
                                                                       self._telemetry.interval_us(msg_id)))
        return result

    # ------------------------------------------------------------------ commands
    def _arm_disarm(self, p: Params) -> int:
        force = int(p[1]) == FORCE_MAGIC if math.isfinite(p[1]) else False
        if p[0] >= 0.5:
            return _MODE_RESULTS[self._modes.arm(force)]
        return _result(self._modes.disarm(force))

    def _set_mode(self, p: Params) -> int:
        mode = self._p.mode_from_do_set_mode(p[0], p[1], p[2])
        return MAV_RESULT_DENIED if mode is None else _MODE_RESULTS[self._modes.request_mode(mode)]

    def _set_message_interval(self, p: Params) -> int:
        if not math.isfinite(p[0]):
            return MAV_RESULT_DENIED
        if not self._telemetry.has_stream(int(p[0])) or not math.isfinite(p[1]):
            return MAV_RESULT_UNSUPPORTED
        self._telemetry.set_interval(int(p[0]), p[1])
        return MAV_RESULT_ACCEPTED

    def _get_message_interval(self, p: Params) -> int:
        ok = math.isfinite(p[0]) and self._telemetry.has_stream(int(p[0]))
        return MAV_RESULT_ACCEPTED if ok else MAV_RESULT_UNSUPPORTED

    def _request_message(self, p: Params) -> int:
        ok = math.isfinite(p[0]) and self._telemetry.can_send(int(p[0]))
        return MAV_RESULT_ACCEPTED if ok else MAV_RESULT_UNSUPPORTED
