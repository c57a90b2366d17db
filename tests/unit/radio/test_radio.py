"""The swarm network emulator, over real loopback UDP sockets."""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Iterator

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mavlink

from fcs_companion.errors import ParameterError
from sitl_harness.radio import NetemConfig, SwarmNetwork, mavlink_message_ids


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _client(port: int) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.connect(("127.0.0.1", port))
    s.settimeout(0.5)
    return s


def _drain(s: socket.socket) -> list[bytes]:
    out = []
    s.settimeout(0.05)
    while True:
        try:
            out.append(s.recv(65535))
        except (TimeoutError, BlockingIOError):
            return out


def _settle(net: SwarmNetwork) -> None:
    """Loopback delivery is synchronous, but give the kernel a moment anyway."""
    time.sleep(0.01)
    net.pump()


@pytest.fixture
def three() -> Iterator[tuple[SwarmNetwork, list[socket.socket], Clock]]:
    clock = Clock()
    positions = {0: (0.0, 0.0), 1: (100.0, 0.0), 2: (1000.0, 0.0)}
    net = SwarmNetwork(3, NetemConfig(range_m=500.0), np.random.default_rng(1), clock,
                       position_of=lambda k: positions[k])
    clients = [_client(p) for p in net.ports]
    for k, c in enumerate(clients):  # everyone says hello so the emulator learns their addresses
        c.send(b"hello %d" % k)
    _settle(net)
    net.deliver_due()
    for c in clients:
        _drain(c)
    yield net, clients, clock
    for c in clients:
        c.close()
    net.close()


def test_delivers_to_every_other_member_in_range_and_counts_range_drops(three: tuple) -> None:
    net, clients, _ = three
    before = net.stats.dropped_range
    clients[0].send(b"from 0")
    _settle(net)
    assert net.deliver_due() == 1
    assert _drain(clients[1]) == [b"from 0"]
    assert _drain(clients[0]) == []  # never back to the sender
    assert _drain(clients[2]) == []  # 1000 m away: out of range
    assert net.stats.dropped_range == before + 1


def test_latency_and_jitter_follow_the_emulator_clock() -> None:
    clock = Clock()
    net = SwarmNetwork(2, NetemConfig(latency_s=0.3, jitter_s=0.1), np.random.default_rng(2), clock)
    a, b = _client(net.ports[0]), _client(net.ports[1])
    try:
        b.send(b"hi")
        _settle(net)
        a.send(b"late")
        _settle(net)
        assert net.deliver_due() == 0
        due = net.next_due_s()
        assert due is not None and 0.3 <= due <= 0.4
        clock.t = 0.29
        assert net.deliver_due() == 0
        clock.t = 0.41
        assert net.deliver_due() == 2  # "hi" to a and "late" to b
        assert _drain(b) == [b"late"]
    finally:
        a.close()
        b.close()
        net.close()


def test_loss_is_seeded_and_counted() -> None:
    def run(seed: int) -> tuple[int, int]:
        clock = Clock()
        net = SwarmNetwork(2, NetemConfig(loss=0.3), np.random.default_rng(seed), clock)
        a, b = _client(net.ports[0]), _client(net.ports[1])
        try:
            b.send(b"hi")
            _settle(net)
            got = 0
            for batch in range(8):  # small batches: a socket buffer holds only a few hundred datagrams
                for k in range(50):
                    a.send(b"%d" % (batch * 50 + k))
                _settle(net)
                net.deliver_due()
                got += len(_drain(b))
            assert got + net.stats.dropped_loss == 400
            return got, net.stats.dropped_loss
        finally:
            a.close()
            b.close()
            net.close()

    got, lost = run(5)
    assert 80 < lost < 160  # 30 % of 400 = 120
    assert run(5) == (got, lost)


def test_a_receiver_that_never_spoke_is_counted_not_crashed() -> None:
    net = SwarmNetwork(2, NetemConfig(), np.random.default_rng(0), Clock())
    a = _client(net.ports[0])
    try:
        a.send(b"x")
        _settle(net)
        net.deliver_due()
        assert net.stats.dropped_unknown_receiver == 1
    finally:
        a.close()
        net.close()


def test_message_ids_are_read_from_mavlink2_headers() -> None:
    mav = mavlink.MAVLink(None, srcSystem=3, srcComponent=1)
    gpi = mavlink.MAVLink_global_position_int_message(1, 2, 3, 4, 5, 6, 7, 8, 9).pack(mav)
    hb = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 0, 3).pack(mav)
    assert mavlink_message_ids(bytes(gpi) + bytes(hb)) == [33, 0]
    assert mavlink_message_ids(b"garbage") == []


def test_bad_configuration_is_refused() -> None:
    with pytest.raises(ParameterError):
        NetemConfig(loss=1.5)
    with pytest.raises(ParameterError):
        NetemConfig(latency_s=-1)
    with pytest.raises(ParameterError):
        SwarmNetwork(2, NetemConfig(range_m=10), np.random.default_rng(0), Clock())


def test_a_forgotten_member_is_learned_again_from_its_new_port() -> None:
    """A restarted companion sends from a new port: before forget() it is foreign, after it a member."""
    net = SwarmNetwork(2, NetemConfig(), np.random.default_rng(0), Clock())
    a, old = _client(net.ports[0]), _client(net.ports[1])
    new = _client(net.ports[1])
    try:
        for c in (a, old):
            c.send(b"hello")
        _settle(net)
        net.deliver_due()
        _drain(a)
        _drain(old)
        new.send(b"restarted")
        _settle(net)
        assert net.stats.dropped_foreign == 1
        net.forget(1)
        new.send(b"restarted")
        _settle(net)
        net.deliver_due()
        assert _drain(a) == [b"restarted"]
        a.send(b"to the new one")
        _settle(net)
        net.deliver_due()
        assert _drain(new) == [b"to the new one"] and _drain(old) == []
        assert net.stats.forgotten == 1
    finally:
        for c in (a, old, new):
            c.close()
        net.close()


def test_a_partition_drops_across_the_groups_until_healed(three: tuple) -> None:
    net, clients, _ = three
    heard = net.delivered_pairs.copy()  # the fixture's hellos
    net.partition([0, 1, 1])
    clients[1].send(b"from 1")
    _settle(net)
    net.deliver_due()
    assert _drain(clients[0]) == []  # the other group
    assert net.stats.dropped_partition == 1
    net.partition(None)
    clients[1].send(b"healed")
    _settle(net)
    net.deliver_due()
    assert _drain(clients[0]) == [b"healed"]
    new = net.delivered_pairs - heard
    assert new[1, 0] == 1 and new.sum() == 1  # 2 is out of range
    with pytest.raises(ParameterError):
        net.partition([0, 1])
