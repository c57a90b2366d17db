"""The emulated autopilot's MAVLink seam: bytes in, packets out, no sockets.

:class:`Inbox` turns received bytes into decoded messages and routes each to the part of the vehicle
that handles its type, after dropping what is not for this vehicle (counted in
:class:`~sitl_harness.emulator.state.VehicleStats`). :class:`Outbox` holds the vehicle's one MAVLink 2
encoder (sysid, compid 1, one sequence number) and queues the encoded packets until the host drains them.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from enum import Enum
from typing import Any, Protocol

from pymavlink.dialects.v20 import common as mavlink2

from sitl_harness.emulator.state import VehicleStats

__all__ = ["MAV_SEVERITY_INFO", "MAV_SEVERITY_WARNING", "Addressed", "Inbox", "Outbox", "VehicleLog",
           "Watcher", "new_parser"]

MAV_SEVERITY_WARNING = 4
MAV_SEVERITY_INFO = 6
AUTOPILOT_COMPID = 1  # MAV_COMP_ID_AUTOPILOT1

Handler = Callable[[Any], None]


class Watcher(Protocol):
    """Told of every message an :class:`Inbox` acts on, before and after."""

    def before(self, msg: Any) -> None: ...

    def after(self) -> None: ...


class VehicleLog(logging.LoggerAdapter):
    """A vehicle's logger: every record starts with its sysid."""

    def __init__(self, logger: logging.Logger, sysid: int) -> None:
        super().__init__(logger, {"sysid": sysid})

    def process(self, msg: Any, kwargs: Any) -> tuple[Any, Any]:
        extra = self.extra or {}
        return f"[sysid {extra.get('sysid')}] {msg}", kwargs


class Addressed(Enum):
    """Which target fields of a message must name this vehicle (0: broadcast) before it is handled."""

    ANYONE = "anyone"  # no target fields (HEARTBEAT, NAMED_VALUE_INT): every handler decides itself
    SYSTEM = "system"  # target_system only (SET_MODE)
    COMPONENT = "component"  # target_system and target_component (commands, setpoints, parameters)


def new_parser() -> mavlink2.MAVLink:
    """A MAVLink 2 parser that skips garbage instead of stopping at it."""
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    return parser


class Outbox:
    """The vehicle's encoder and its queue of encoded MAVLink 2 packets, in the order they were made."""

    def __init__(self, sysid: int, log: VehicleLog) -> None:
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=AUTOPILOT_COMPID)
        """The one encoder every message of this autopilot is packed with (its sequence numbers)."""
        self._log = log
        self._packets: list[bytes] = []

    def send(self, msg: mavlink2.MAVLink_message) -> None:
        """Queue ``msg`` from this autopilot."""
        self._packets.append(bytes(msg.pack(self.mav)))

    def forward(self, packet: bytes) -> None:
        """Queue someone else's packet unchanged (MAVLink routing)."""
        self._packets.append(bytes(packet))

    def ack(self, command: int, result: int, src_sys: int, src_comp: int) -> None:
        """Queue a COMMAND_ACK of ``command`` with ``result`` (MAV_RESULT) to its sender."""
        self.send(self.mav.command_ack_encode(command, result, 0, 0, src_sys, src_comp))

    def statustext(self, severity: int, text: str) -> None:
        """Log ``text`` and queue it as a STATUSTEXT (cut to the field's 50 bytes)."""
        self._log.info("%s", text)
        self.send(self.mav.statustext_encode(severity, text.encode()[:50]))

    def drain(self) -> list[bytes]:
        """The packets queued since the last call, in order."""
        out, self._packets = self._packets, []
        return out


class Inbox:
    """Bytes -> parser -> the handler of each message's type.

    Args:
        sysid: this vehicle's system id (its own echoed traffic is ignored, and targets are checked
            against it).
        stats: counters to update.
        log: where a handler's failure is logged.
    """

    def __init__(self, sysid: int, stats: VehicleStats, log: VehicleLog) -> None:
        self.sysid = sysid
        self.stats = stats
        self._log = log
        self._routes: dict[str, tuple[Handler, Addressed]] = {}
        self.watcher: Watcher | None = None
        """Sees every message before it is acted on, and is told when that is done (the safety
        monitor: a mode change during a message is that message's sender's doing)."""

    def route(self, msg_type: str, handler: Handler, addressed: Addressed) -> None:
        """Hand every ``msg_type`` message to ``handler`` once its targets name this vehicle."""
        self._routes[msg_type] = (handler, addressed)

    def handle_datagram(self, data: bytes) -> None:
        """Decode one datagram's MAVLink packets and act on them; garbage is counted and dropped."""
        self.stats.datagrams += 1
        # A fresh parser per datagram: UDP keeps packets whole, so a truncated
        # tail is garbage and must not glue onto the next datagram.
        parser = new_parser()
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
        if msg.get_srcSystem() == self.sysid and msg.get_srcComponent() == AUTOPILOT_COMPID:
            return  # our own traffic echoed back
        watcher = self.watcher
        if watcher is None:
            self._route(msg)
            return
        watcher.before(msg)
        try:
            self._route(msg)
        finally:
            watcher.after()

    def _route(self, msg: mavlink2.MAVLink_message) -> None:
        route = self._routes.get(msg.get_type())
        if route is None:
            return
        handler, addressed = route
        if addressed is Addressed.ANYONE or self._for_me(msg, addressed):
            handler(msg)

    def _for_me(self, msg: Any, addressed: Addressed) -> bool:
        ok = msg.target_system in (self.sysid, 0) and (
            addressed is Addressed.SYSTEM or msg.target_component in (AUTOPILOT_COMPID, 0))
        if not ok:
            self.stats.foreign += 1
        return ok
