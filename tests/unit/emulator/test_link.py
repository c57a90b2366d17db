"""The MAVLink seam of a vehicle: bytes to handlers (:class:`~sitl_harness.emulator.link.Inbox`) and
packets out (:class:`~sitl_harness.emulator.link.Outbox`), with recording handlers in place of the
vehicle's parts; then bad bytes through a whole vehicle."""

from __future__ import annotations

import logging
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sitl_harness.emulator.link import Addressed, Inbox, Outbox, VehicleLog, new_parser
from sitl_harness.emulator.state import VehicleStats

LOG = VehicleLog(logging.getLogger("test.emulator"), 1)


class Routed:
    """An inbox for sysid 1 whose handlers record what reached them."""

    def __init__(self) -> None:
        self.stats = VehicleStats()
        self.inbox = Inbox(1, self.stats, LOG)
        self.got: list[tuple[str, Any]] = []
        self.inbox.route("COMMAND_LONG", lambda m: self.got.append(("command", m)), Addressed.COMPONENT)
        self.inbox.route("SET_MODE", lambda m: self.got.append(("set_mode", m)), Addressed.SYSTEM)
        self.inbox.route("HEARTBEAT", lambda m: self.got.append(("heartbeat", m)), Addressed.ANYONE)

    def packet(self, msg: Any, src: tuple[int, int] = (245, 190)) -> bytes:
        return bytes(msg.pack(mavlink2.MAVLink(None, srcSystem=src[0], srcComponent=src[1])))


def _command(target: int, component: int) -> Any:
    return mavlink2.MAVLink_command_long_message(target, component, 400, 0, 1, 0, 0, 0, 0, 0, 0)


def test_messages_reach_their_handler_when_addressed_to_this_vehicle() -> None:
    r = Routed()
    for target, component in ((1, 1), (0, 0), (1, 0), (0, 1), (2, 1), (1, 2)):
        r.inbox.handle_datagram(r.packet(_command(target, component)))
    assert [(m.target_system, m.target_component) for _, m in r.got] == [(1, 1), (0, 0), (1, 0), (0, 1)]
    assert r.stats.foreign == 2 and r.stats.messages == 6 and r.stats.datagrams == 6


def test_set_mode_is_checked_by_system_only_and_heartbeats_not_at_all() -> None:
    r = Routed()
    r.inbox.handle_datagram(r.packet(mavlink2.MAVLink_set_mode_message(1, 1, 4)))
    r.inbox.handle_datagram(r.packet(mavlink2.MAVLink_set_mode_message(3, 1, 4)))
    r.inbox.handle_datagram(r.packet(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3), src=(7, 191)))
    assert [kind for kind, _ in r.got] == ["set_mode", "heartbeat"] and r.stats.foreign == 1


def test_own_echo_and_unrouted_types_are_dropped_uncounted() -> None:
    r = Routed()
    r.inbox.handle_datagram(r.packet(_command(1, 1), src=(1, 1)))  # our own traffic
    r.inbox.handle_datagram(r.packet(mavlink2.MAVLink_system_time_message(0, 0)))
    assert r.got == [] and r.stats.messages == 2 and r.stats.foreign == 0 and r.stats.bad_packets == 0


def test_several_packets_in_one_datagram_and_a_truncated_tail() -> None:
    r = Routed()
    one, two = r.packet(_command(1, 1)), r.packet(mavlink2.MAVLink_set_mode_message(1, 1, 4))
    r.inbox.handle_datagram(one + two + one[:9])
    assert [kind for kind, _ in r.got] == ["command", "set_mode"] and r.stats.bad_packets == 1


def test_a_failing_handler_is_counted_and_the_next_message_still_handled(caplog: Any) -> None:
    r = Routed()

    def broken(msg: Any) -> None:
        raise ValueError("boom")

    r.inbox.route("SET_MODE", broken, Addressed.SYSTEM)
    with caplog.at_level(logging.ERROR):
        set_mode = r.packet(mavlink2.MAVLink_set_mode_message(1, 1, 4))
        r.inbox.handle_datagram(set_mode + r.packet(_command(1, 1)))
    assert r.stats.bad_packets == 1 and [kind for kind, _ in r.got] == ["command"]
    assert "[sysid 1] error handling SET_MODE" in caplog.text


def test_a_stream_keeps_a_split_packet_and_recovers_after_garbage() -> None:
    r = Routed()
    parser = new_parser()
    packet = r.packet(_command(1, 1))
    r.inbox.handle_stream(parser, b"\x00junk" + packet[:6])
    assert r.got == []
    r.inbox.handle_stream(parser, packet[6:])
    r.inbox.handle_stream(parser, packet)
    assert [kind for kind, _ in r.got] == ["command", "command"]


def test_outbox_packs_from_the_autopilot_forwards_unchanged_and_drains(caplog: Any) -> None:
    out = Outbox(7, LOG)
    out.send(mavlink2.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3))
    foreign = bytes(mavlink2.MAVLink_system_time_message(1, 2).pack(mavlink2.MAVLink(None, 255, 190)))
    out.forward(foreign)
    out.ack(400, 0, 245, 190)
    with caplog.at_level(logging.INFO):
        out.statustext(6, "x" * 60)
    packets = out.drain()
    assert out.drain() == [] and packets[1] == foreign
    msgs = [m for p in packets for m in mavlink2.MAVLink(None).parse_buffer(p) or []]
    assert [(m.get_type(), m.get_srcSystem(), m.get_srcComponent()) for m in msgs] == [
        ("HEARTBEAT", 7, 1), ("SYSTEM_TIME", 255, 190), ("COMMAND_ACK", 7, 1), ("STATUSTEXT", 7, 1)]
    assert (msgs[2].command, msgs[2].target_system, msgs[2].target_component) == (400, 245, 190)
    assert msgs[3].text == "x" * 50 and "x" * 60 in caplog.text


@pytest.mark.parametrize("data", [b"", b"\x00", bytes(range(256)) * 3, b"\xfd\xff" + b"\x00" * 40])
def test_garbage_alone_reaches_no_handler(data: bytes) -> None:
    r = Routed()
    r.inbox.handle_datagram(data)
    assert r.got == [] and r.stats.datagrams == 1


# ----------------------------------------------------------------------------- through the vehicle


def test_malformed_bytes_are_counted_and_dropped(bench: Any) -> None:
    b = bench("px4")
    good = bytes(b.gcs.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(b.gcs))
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    garbage = bytes(range(256)) * 3
    for data in (b"", b"\x00", garbage, bytes(bad_crc), good[:-5], b"\xfd\xff" + b"\x00" * 40,
                 b"\xfe\x05\x00\x00\x00\xff\xff"):
        b.v.handle_datagram(data)
    assert b.v.stats.bad_packets >= 5
    assert not b.v.armed and b.out() == []
    # Still alive: the good packet after the garbage, in the same datagram too.
    b.v.handle_datagram(b"\x01\x02\x03" + good)
    assert b.v.armed
    # Messages for someone else are ignored.
    b.send(b.gcs.command_long_encode(9, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0))
    assert b.v.armed and b.v.stats.foreign == 1
