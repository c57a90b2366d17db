"""The operator's ground station, one MAVLink link per vehicle: it records what the autopilot
reports (position, mode, arming, landed state, texts) and the simulator's ground truth (see
:data:`TRUTH_MESSAGE`) with the wall time it arrived, sends a
ground-station HEARTBEAT every second, and takes off the way each autopilot is flown by hand
(PX4: arm, NAV_TAKEOFF to MIS_TAKEOFF_ALT; ArduCopter: GUIDED, arm, NAV_TAKEOFF).

Every wait is bounded; a link reads on its own thread so that recording never stops while the
operator waits for something else.
"""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"

import contextlib
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink import mavutil

from fcs_companion.errors import FcsError
from fcs_companion.geodesy import LocalFrame
from sitl_harness.autopilots.instances import AutopilotInstance

__all__ = ["OperatorError", "Sample", "VehicleLink", "state_sample"]

mavlink = mavutil.mavlink
GCS_SYSID = 245
GCS_COMPID = 190
COPTER_GUIDED = 4
PX4_MODES = {"OFFBOARD": 6 << 16, "POSCTL": 3 << 16, "AUTO.LOITER": (4 << 16) | (3 << 24),
             "AUTO.LAND": (4 << 16) | (6 << 24)}
COPTER_MODES = {"GUIDED": 4, "LOITER": 5, "BRAKE": 17, "LAND": 9}
TRUTH_MESSAGE = {"ardupilot": mavlink.MAVLINK_MSG_ID_SIM_STATE,
                 "px4": mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION}
"""The message in which each autopilot's simulator reports the vehicle's true state, on request:
ArduPilot SITL's SIM_STATE, PX4 SIH's HIL_STATE_QUATERNION (its ground-truth topics), and the
emulator's of each personality. GLOBAL_POSITION_INT is the autopilot's estimate, which the companion
flies on; the truth is what the vehicle did."""


_VERSION_TYPES = {0: "-dev", 64: "-alpha", 128: "-beta", 192: "-rc", 255: ""}


def _git_hash(raw: bytes) -> str:
    """The git hash in AUTOPILOT_VERSION's flight_custom_version: ArduPilot sends its first eight
    hex digits as text, PX4 the hash's leading bits as a little-endian number."""
    text = raw.split(b"\0", 1)[0]
    if len(text) >= 6 and all(chr(c) in "0123456789abcdefABCDEF" for c in text):
        return text.decode("ascii")
    return raw[::-1].hex().rstrip("0") if any(raw) else ""


def _version_text(msg: Any) -> str:
    """AUTOPILOT_VERSION's flight software version and git hash as text."""
    v = int(msg.flight_sw_version)
    kind = _VERSION_TYPES.get(v & 0xFF, f"-type{v & 0xFF}")
    git = _git_hash(bytes(int(b) & 0xFF for b in msg.flight_custom_version))
    text = (f"{v >> 24}.{(v >> 16) & 0xFF}.{(v >> 8) & 0xFF}{kind}" if v >> 8
            else "untagged build (version 0.0.0)")
    return text + (f" git {git}" if git else "")


_STATE_MESSAGES = ("GLOBAL_POSITION_INT", "HIL_STATE_QUATERNION", "SIM_STATE")
"""The autopilot's estimate, then the simulators' truth (:data:`TRUTH_MESSAGE`)."""


def state_sample(msg: Any, mtype: str, frame: LocalFrame, now: float) -> Sample | None:
    """One of :data:`_STATE_MESSAGES` about the mission origin; None without a position (an autopilot
    with no estimate yet, or a SIM_STATE without its integer position: older ArduPilot, whose float
    fields have changed units between versions)."""
    if mtype == "SIM_STATE":
        lat, lon, alt, vel = msg.lat_int, msg.lon_int, float(msg.alt), (float(msg.vn), float(msg.ve))
    else:  # GLOBAL_POSITION_INT and HIL_STATE_QUATERNION: the same fields, degE7, mm and cm/s
        lat, lon, alt, vel = msg.lat, msg.lon, msg.alt / 1e3, (msg.vx / 100.0, msg.vy / 100.0)
    if lat == 0 and lon == 0:
        return None
    ned = frame.to_ned(lat / 1e7, lon / 1e7, alt)
    return Sample(now, (float(ned[0]), float(ned[1])), -float(ned[2]), vel)


class OperatorError(FcsError, RuntimeError):
    """The autopilot did not do what the operator asked within the time allowed."""


@dataclass(frozen=True, slots=True)
class Sample:
    """One position report (the autopilot's estimate or the simulator's truth) as the operator
    received it."""

    t_s: float
    """Arrival [s, time.monotonic]."""
    pos_ne_m: tuple[float, float]
    """About the mission origin [m]."""
    alt_m: float
    """Above the mission origin [m]."""
    vel_ne_mps: tuple[float, float]


@dataclass
class _Record:
    samples: list[Sample] = field(default_factory=list)
    truth: list[Sample] = field(default_factory=list)
    """The simulator's true state (:data:`TRUTH_MESSAGE`), when it sends one."""
    modes: list[tuple[float, int, bool]] = field(default_factory=list)
    """(arrival, custom_mode, armed) at every change."""
    landed: list[tuple[float, int]] = field(default_factory=list)
    texts: list[tuple[float, str]] = field(default_factory=list)


class VehicleLink:
    """The operator's link to one autopilot.

    Args:
        instance: the autopilot.
        frame: the mission's origin (positions are recorded about it).
        connect_timeout_s: how long to wait for its first HEARTBEAT.
    """

    def __init__(self, instance: AutopilotInstance, frame: LocalFrame,
                 connect_timeout_s: float = 30.0) -> None:
        self.instance = instance
        self.sysid = instance.sysid
        self.frame = frame
        self.record = _Record()
        self._lock = threading.Condition()
        self._acks: dict[int, int] = {}
        self._params: dict[str, float] = {}
        self._custom_mode: int | None = None
        self._armed = False
        self._stop = threading.Event()
        self.version: str | None = None
        """The autopilot's AUTOPILOT_VERSION as text (``4.8.0-dev git 531699d0``), once answered."""
        self.conn: Any = mavutil.mavlink_connection(instance.operator_address, source_system=GCS_SYSID,
                                                    source_component=GCS_COMPID, autoreconnect=False)
        self._send_heartbeat()  # PX4's ground-station link answers whoever spoke to it last
        self._thread = threading.Thread(target=self._run, name=f"operator-{self.sysid}", daemon=True)
        self._thread.start()
        try:
            self.wait(lambda: self._custom_mode is not None, connect_timeout_s,
                      "the autopilot's first HEARTBEAT")
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ the reader thread
    def _send_heartbeat(self) -> None:
        self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def _run(self) -> None:
        next_hb = time.monotonic() + 1.0
        while not self._stop.is_set() and self.instance.alive():
            try:
                msg = self.conn.recv_match(blocking=True, timeout=0.1)
            except (OSError, ValueError):  # closed under us, or a broken TCP stream
                if self._stop.is_set():
                    return
                time.sleep(0.1)
                continue
            now = time.monotonic()
            if now >= next_hb:
                next_hb = now + 1.0
                with contextlib.suppress(OSError):
                    self._send_heartbeat()
            if msg is not None and msg.get_srcSystem() == self.sysid:
                self._on(msg, now)

    def _on(self, msg: Any, now: float) -> None:
        mtype = msg.get_type()
        rec = self.record
        if mtype in _STATE_MESSAGES:
            sample = state_sample(msg, mtype, self.frame, now)
            if sample is not None:
                (rec.samples if mtype == "GLOBAL_POSITION_INT" else rec.truth).append(sample)
            return
        with self._lock:
            if (mtype == "HEARTBEAT" and msg.get_srcComponent() == 1
                    and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID):
                armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                if (int(msg.custom_mode), armed) != (self._custom_mode, self._armed):
                    rec.modes.append((now, int(msg.custom_mode), armed))
                self._custom_mode, self._armed = int(msg.custom_mode), armed
            elif mtype == "EXTENDED_SYS_STATE":
                if not rec.landed or rec.landed[-1][1] != msg.landed_state:
                    rec.landed.append((now, int(msg.landed_state)))
            elif mtype == "STATUSTEXT" and msg.get_srcComponent() == 1:
                rec.texts.append((now, str(msg.text)))
            elif mtype == "AUTOPILOT_VERSION":
                self.version = _version_text(msg)
            elif mtype == "COMMAND_ACK":
                self._acks[int(msg.command)] = int(msg.result)
            elif mtype == "PARAM_VALUE":
                self._params[str(msg.param_id)] = float(msg.param_value)
            self._lock.notify_all()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.conn.close()

    # ------------------------------------------------------------------ state and waits
    @property
    def custom_mode(self) -> int | None:
        return self._custom_mode

    @property
    def armed(self) -> bool:
        return self._armed

    def latest(self) -> Sample | None:
        return self.record.samples[-1] if self.record.samples else None

    def wait(self, pred: Callable[[], bool], timeout_s: float, what: str) -> None:
        """Until ``pred()`` holds; :class:`OperatorError` naming ``what`` after ``timeout_s``."""
        end = time.monotonic() + timeout_s
        with self._lock:
            while not pred():
                left = end - time.monotonic()
                if left <= 0:
                    texts = [t for _, t in self.record.texts[-4:]]
                    raise OperatorError(f"sysid {self.sysid}: no {what} within {timeout_s:g} s "
                                        f"(mode {self._custom_mode}, armed {self._armed}, texts {texts})")
                if not self.instance.alive():
                    raise OperatorError(f"sysid {self.sysid}: the autopilot exited while waiting for {what}: "
                                        f"{self.instance.console_tail(500)}")
                self._lock.wait(min(left, 0.2))

    # ------------------------------------------------------------------ commands
    def command(self, command: int, *params: float, timeout_s: float = 10.0) -> int:
        """COMMAND_LONG with params 1..7 (0 where unused: ArduCopter SITL traps a NaN it converts to an
        integer, and dies of it), resent with a rising confirmation; the COMMAND_ACK's result."""
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        # Sent up to three times, as ground stations do: a datagram or its ack may be lost.
        for attempt in range(3):
            with self._lock:
                self._acks.pop(command, None)
            self.conn.mav.command_long_send(self.sysid, 1, command, attempt, *p)
            try:
                self.wait(lambda: command in self._acks, timeout_s / 3, f"COMMAND_ACK for command {command}")
            except OperatorError:
                if attempt == 2 or not self.instance.alive():
                    raise
                continue
            return self._acks[command]
        raise AssertionError("unreachable")

    def set_interval(self, msg_id: int, rate_hz: float) -> int:
        return self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / rate_hz, 0, 0, 0, 0, 0)

    def set_mode(self, name: str) -> int:
        """DO_SET_MODE to a mode by name (``PX4_MODES`` / ``COPTER_MODES``); the ack's result."""
        if self.instance.target.personality == "px4":
            custom = PX4_MODES[name]
            main, sub = (custom >> 16) & 0xFF, (custom >> 24) & 0xFF
            return self.command(mavlink.MAV_CMD_DO_SET_MODE, 1, main, sub)
        return self.command(mavlink.MAV_CMD_DO_SET_MODE, 1, COPTER_MODES[name])

    def set_param(self, name: str, value: float, timeout_s: float = 10.0) -> None:
        with self._lock:
            self._params.pop(name, None)
        ptype = mavlink.MAV_PARAM_TYPE_REAL32
        self.conn.mav.param_set_send(self.sysid, 1, name.encode(), float(value), ptype)
        self.wait(lambda: name in self._params, timeout_s, f"PARAM_VALUE {name}")

    def in_mode(self, name: str) -> bool:
        modes = PX4_MODES if self.instance.target.personality == "px4" else COPTER_MODES
        return self._custom_mode == modes[name]

    # ------------------------------------------------------------------ the operator's take-off
    def prepare(self, rate_hz: float, truth: bool = False) -> None:
        """Ask for positions at ``rate_hz``, the landed state at 2 Hz, the autopilot's version and, with
        ``truth``, the simulator's true state at ``rate_hz`` (the battery, which judges the estimate,
        does not ask for it). PX4 SIH's occasional sensor fault after a take-off (docs/sitl.md) comes
        with and without it."""
        self.set_interval(mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, rate_hz)
        self.set_interval(mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 2.0)
        self.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        if truth:  # last: what the flight needs is asked first
            self.set_interval(TRUTH_MESSAGE[self.instance.target.personality], rate_hz)

    def arm_when_ready(self, timeout_s: float) -> float:
        """Arm as soon as the autopilot allows it (ArduCopter: in GUIDED, which it enters once its EKF
        has a position); the monotonic time it armed."""
        end = time.monotonic() + timeout_s
        result = None
        while time.monotonic() < end:
            if self.instance.target.personality == "ardupilot" and self.set_mode("GUIDED") != 0:
                time.sleep(1.0)
                continue
            result = self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            if result == mavlink.MAV_RESULT_ACCEPTED:
                self.wait(lambda: self._armed, 10.0, "an armed HEARTBEAT")
                return time.monotonic()
            time.sleep(1.0)
        raise OperatorError(f"sysid {self.sysid}: not armable within {timeout_s:g} s (last result {result}, "
                            f"texts {[t for _, t in self.record.texts[-4:]]})")

    def take_off(self, alt_m: float) -> None:
        """NAV_TAKEOFF to ``alt_m`` above home: PX4 climbs to MIS_TAKEOFF_ALT (set first), ArduCopter
        to param7 in GUIDED."""
        if self.instance.target.personality == "px4":
            nan = math.nan  # PX4: NaN yaw and position, and MIS_TAKEOFF_ALT for the altitude
            result = self.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, nan, nan, nan, nan)
        else:
            result = self.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt_m)
        if result != mavlink.MAV_RESULT_ACCEPTED:
            raise OperatorError(f"sysid {self.sysid}: NAV_TAKEOFF refused (result {result})")
