"""A ground station's MAVLink link to one conformance target, on pymavlink, every wait bounded.

The same class talks to the emulator and to the real autopilots (UDP for PX4's offboard link, TCP for
ArduCopter's serial0). It remembers when it last saw each fact it is asked about, so a test can
measure what the autopilot did (a mode change, a disarm) against when it was told to.
"""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"

import time
from collections.abc import Callable
from typing import Any

from pymavlink import mavutil

MAV_CMD_NAV_LAND = 21
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MAV_RESULT_ACCEPTED = 0
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_LANDED_STATE_ON_GROUND = 1
MAV_LANDED_STATE_IN_AIR = 2
MSG_HEARTBEAT = 0
MSG_SYSTEM_TIME = 2
MSG_GLOBAL_POSITION_INT = 33
MSG_LOCAL_POSITION_NED = 32
MSG_AUTOPILOT_VERSION = 148
MSG_HOME_POSITION = 242
MSG_EXTENDED_SYS_STATE = 245

GCS_SYSID = 245
GCS_COMPID = 190


class LinkTimeoutError(AssertionError):
    """What was waited for did not come in time (the message says what)."""


class Link:
    """pymavlink connection to the autopilot (compid 1) of one target.

    Args:
        address: a pymavlink connection string (``udpin:127.0.0.1:P`` or ``tcp:127.0.0.1:P``).
        heartbeat_timeout_s: how long to wait for the autopilot's first HEARTBEAT.
    """

    def __init__(self, address: str, heartbeat_timeout_s: float = 30.0) -> None:
        self.address = address
        self.conn: Any = mavutil.mavlink_connection(address, source_system=GCS_SYSID,
                                                    source_component=GCS_COMPID, autoreconnect=False)
        self.last: dict[str, Any] = {}
        self.texts: list[str] = []
        try:
            hb = self.wait("HEARTBEAT", timeout_s=heartbeat_timeout_s, what="the autopilot's first HEARTBEAT")
        except BaseException:
            self.close()
            raise
        self.sysid = int(hb.get_srcSystem())
        self.autopilot = int(hb.autopilot)

    def close(self) -> None:
        self.conn.close()

    # ------------------------------------------------------------------ reading
    def _from_autopilot(self, msg: Any) -> bool:
        if msg.get_type() == "HEARTBEAT":
            invalid = mavutil.mavlink.MAV_AUTOPILOT_INVALID
            return bool(msg.get_srcComponent() == 1 and msg.autopilot != invalid)
        return True

    def poll(self, timeout_s: float) -> Any:
        """One message from the autopilot (None: nothing within ``timeout_s``)."""
        msg = self.conn.recv_match(blocking=True, timeout=max(timeout_s, 0.001))
        if msg is None or msg.get_type() == "BAD_DATA" or not self._from_autopilot(msg):
            return None
        self.last[msg.get_type()] = msg
        if msg.get_type() == "STATUSTEXT":
            self.texts.append(str(msg.text))
        return msg

    def drain(self) -> None:
        """Read away what is already queued, so the waits that follow see only fresh messages."""
        end = time.monotonic() + 2.0
        while time.monotonic() < end and self.conn.recv_match(blocking=False) is not None:
            pass

    def listen(self, duration_s: float) -> None:
        """Read what arrives for ``duration_s`` (time passes on the autopilot's side)."""
        end = time.monotonic() + duration_s
        while (now := time.monotonic()) < end:
            self.poll(min(end - now, 0.1))

    def wait(self, msg_type: str, pred: Callable[[Any], bool] = lambda m: True, *, timeout_s: float,
             what: str = "", every: Callable[[], None] | None = None, every_s: float = 0.05) -> Any:
        """The first ``msg_type`` satisfying ``pred`` within ``timeout_s``; ``every`` is called every
        ``every_s`` meanwhile (a setpoint stream)."""
        end = time.monotonic() + timeout_s
        next_call = time.monotonic()
        while (now := time.monotonic()) < end:
            if every is not None and now >= next_call:
                every()
                next_call = now + every_s
            until = min(end, next_call) if every is not None else end
            msg = self.poll(min(until - now, 0.1))
            if msg is not None and msg.get_type() == msg_type and pred(msg):
                return msg
        last = self.last.get(msg_type)
        raise LinkTimeoutError(f"{self.address}: no {what or msg_type} within {timeout_s:g} s "
                          f"(last {msg_type}: {last}; last texts: {self.texts[-5:]})")

    # ------------------------------------------------------------------ commands
    def command(self, command: int, *params: float, timeout_s: float = 10.0,
                every: Callable[[], None] | None = None) -> int:
        """COMMAND_LONG ``command`` with params 1..7; the COMMAND_ACK's result."""
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(self.sysid, 1, command, 0, *p)
        ack = self.wait("COMMAND_ACK", lambda m: m.command == command, timeout_s=timeout_s,
                        what=f"COMMAND_ACK for command {command}", every=every)
        return int(ack.result)

    def set_interval(self, msg_id: int, interval_s: float) -> int:
        return self.command(MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_s * 1e6)

    def set_mode_message(self, custom_mode: int) -> None:
        """The SET_MODE message (custom mode enabled)."""
        self.conn.mav.set_mode_send(self.sysid, 1, custom_mode)

    def param(self, name: str, timeout_s: float = 10.0) -> float | None:
        """A parameter's value as PARAM_VALUE gives it (None: the autopilot has no such parameter).

        Asked three times, a second apart, before concluding the name does not exist."""
        for _ in range(3):
            self.conn.mav.param_request_read_send(self.sysid, 1, name.encode(), -1)
            try:
                return float(self.wait("PARAM_VALUE", lambda m: m.param_id == name, timeout_s=timeout_s / 3,
                                       what=f"PARAM_VALUE {name}").param_value)
            except LinkTimeoutError:
                continue
        return None

    def setpoint(self, type_mask: int, *, pos: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 vel: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 acc: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        """SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED."""
        self.conn.mav.set_position_target_local_ned_send(0, self.sysid, 1, 1, type_mask, *pos, *vel, *acc,
                                                         0.0, 0.0)

    # ------------------------------------------------------------------ state
    def armed(self, timeout_s: float = 5.0) -> bool:
        hb = self.wait("HEARTBEAT", timeout_s=timeout_s)
        return bool(hb.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)

    def wait_custom_mode(self, pred: Callable[[int], bool], *, timeout_s: float, what: str,
                         every: Callable[[], None] | None = None) -> float:
        """Wait for a HEARTBEAT whose custom_mode satisfies ``pred``; the monotonic time it came."""
        self.wait("HEARTBEAT", lambda m: pred(int(m.custom_mode)), timeout_s=timeout_s, what=what,
                  every=every)
        return time.monotonic()

    def wait_disarmed(self, timeout_s: float) -> float:
        """Wait for a disarmed HEARTBEAT; the monotonic time it came."""
        self.wait("HEARTBEAT", lambda m: not m.base_mode & MAV_MODE_FLAG_SAFETY_ARMED, timeout_s=timeout_s,
                  what="a disarmed HEARTBEAT")
        return time.monotonic()

    def relative_alt_m(self, timeout_s: float = 5.0) -> float:
        return float(self.wait("GLOBAL_POSITION_INT", timeout_s=timeout_s).relative_alt) / 1000.0

