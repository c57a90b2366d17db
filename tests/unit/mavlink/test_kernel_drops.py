"""Datagrams the kernel drops because a socket's receive buffer is full never reach the parser:
they are counted from the socket itself (SO_MEMINFO) and the daemon reports them."""

from __future__ import annotations

import logging
import socket
import sys
import time
from pathlib import Path

import pytest
from test_autopilots import Rig

from fcs_companion.mavlink.link import Channel, Link, memory_pair, open_link

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SO_MEMINFO is Linux's")


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _overfill(port: int) -> int:
    """Send more 1 kB datagrams to ``port`` than any receive buffer holds; how many were sent."""
    rmem_max = int(Path("/proc/sys/net/core/rmem_max").read_text())  # a socket's buffer is at most twice it
    sent = max(20_000, 3 * rmem_max // 1000)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        for _ in range(sent):
            tx.sendto(b"\x00" * 1000, ("127.0.0.1", port))
    return sent


def _drain(link: Link, sent: int) -> int:
    """Read until every datagram sent is read or counted as dropped; how many were read."""
    read = 0
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline:
        chunks = link.read()
        read += len(chunks)
        if not chunks and read + (link.kernel_drops() or 0) >= sent:
            break
    return read


@pytest.mark.parametrize("listen", ["udpin:127.0.0.1:{p}", "udpbcast:127.255.255.255:{p}"])
def test_every_datagram_sent_is_read_or_counted_as_dropped(listen: str) -> None:
    port = _free_udp_port()
    link = open_link(listen.format(p=port))
    try:
        assert link.kernel_drops() == 0
        sent = _overfill(port)
        read = _drain(link, sent)
        drops = link.kernel_drops()
        assert drops is not None and drops > 0 and read > 0
        assert read + drops == sent
    finally:
        link.close()


def test_links_without_a_kernel_queue_of_their_own_say_so() -> None:
    a, b = memory_pair()
    try:
        assert a.kernel_drops() == 0  # a socketpair: the sender is refused instead (MemoryLink.dropped)
    finally:
        a.close(), b.close()
    tcp = socket.socket()
    tcp.bind(("127.0.0.1", 0))
    port = tcp.getsockname()[1]
    tcp.close()
    server = open_link(f"tcpin:127.0.0.1:{port}")
    try:
        assert server.kernel_drops() is None  # a byte stream loses nothing on arrival
    finally:
        server.close()


def test_the_daemon_counts_and_warns_about_them(caplog: pytest.LogCaptureFixture) -> None:
    rig = Rig(stats_period_s=1.0)
    port = _free_udp_port()
    rig.daemon.swarm.close()
    rig.daemon.swarm = Channel(open_link(f"udpin:127.0.0.1:{port}"), rig.sysid, 1)
    try:
        rig.step(n=5)
        assert rig.daemon.stats()["swarm_kernel_drops"] == 0
        sent = _overfill(port)
        with caplog.at_level(logging.WARNING, logger="fcs_companion.mavlink.daemon"):
            rig.step(n=15)  # past a stats period: its line and the warning
        drops = rig.daemon.stats()["swarm_kernel_drops"]
        assert 0 < drops < sent
        warnings = [r.getMessage() for r in caplog.records if "dropped by the kernel" in r.getMessage()]
        assert warnings == [f"swarm link: {drops} datagrams dropped by the kernel since the last stats line "
                            "(receive buffer full)"]
    finally:
        rig.close()
