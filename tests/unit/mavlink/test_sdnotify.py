"""systemd notifications over a real AF_UNIX datagram socket set as NOTIFY_SOCKET (a path and an
abstract-namespace name), the watchdog's cadence on a manual clock."""

from __future__ import annotations

import logging
import os
import socket
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from fcs_companion.clock import ManualClock
from fcs_companion.mavlink.sdnotify import SystemdNotifier


@pytest.fixture
def systemd() -> Iterator[tuple[socket.socket, str]]:
    """systemd's side: a bound datagram socket, and its NOTIFY_SOCKET value (a path)."""
    with tempfile.TemporaryDirectory(dir="/tmp") as d:  # AF_UNIX paths are short (108 bytes)
        path = str(Path(d) / "notify")
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        sock.bind(path)
        sock.settimeout(0.5)
        try:
            yield sock, path
        finally:
            sock.close()


def _received(sock: socket.socket) -> list[str]:
    out = []
    sock.settimeout(0.05)
    while True:
        try:
            out.append(sock.recv(4096).decode())
        except TimeoutError:
            return out


def test_ready_status_stopping_on_a_path_socket(systemd):
    sock, path = systemd
    n = SystemdNotifier({"NOTIFY_SOCKET": path})
    try:
        assert n.enabled and n.watchdog_interval_s is None
        n.ready("WAIT_AUTOPILOT")
        assert n.service("WAIT_AUTOPILOT", on_time=True) is None  # no watchdog asked for
        n.service("PRESTREAM", on_time=True)
        n.service("PRESTREAM", on_time=True)  # unchanged: not sent again
        n.stopping("stopping")
        assert _received(sock) == ["READY=1\nSTATUS=WAIT_AUTOPILOT", "STATUS=PRESTREAM",
                                   "STOPPING=1\nSTATUS=stopping"]
        assert n.sent == 3 and n.errors == 0
    finally:
        n.close()


def test_abstract_namespace_name():
    name = f"fcs-test-notify-{os.getpid()}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    n = SystemdNotifier({"NOTIFY_SOCKET": "@" + name})
    try:
        n.ready("WAIT_AUTOPILOT")
        assert _received(sock) == ["READY=1\nSTATUS=WAIT_AUTOPILOT"]
    finally:
        n.close()
        sock.close()


def test_watchdog_pings_at_half_watchdog_usec_only_while_on_time(systemd):
    sock, path = systemd
    clock = ManualClock(100.0)
    n = SystemdNotifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())},
                        clock)
    try:
        assert n.watchdog_interval_s == 1.0
        assert n.service("NAVIGATE", on_time=True) == pytest.approx(1.0)
        for _ in range(16):  # 4 s in steps of 0.25 s (exact in binary)
            clock.advance(0.25)
            due = n.service("NAVIGATE", on_time=True)
            assert due is not None and 0.0 <= due <= 1.0
        pings = [m for m in _received(sock) if m == "WATCHDOG=1"]
        assert len(pings) == 5  # at 100 s, then every second
        clock.advance(1.5)
        assert n.service("NAVIGATE", on_time=False) is None  # overdue, but the ticks are late: no ping
        assert _received(sock) == []
        assert n.service("NAVIGATE", on_time=True) == pytest.approx(1.0)
        assert _received(sock) == ["WATCHDOG=1"]
    finally:
        n.close()


@pytest.mark.parametrize("env", [
    {"WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "1"},  # another process's watchdog
    {"WATCHDOG_USEC": "0"},
    {"WATCHDOG_USEC": "soon"},
])
def test_no_watchdog_when_it_is_not_ours_or_unusable(systemd, env, caplog):
    _, path = systemd
    with caplog.at_level(logging.WARNING):
        n = SystemdNotifier({"NOTIFY_SOCKET": path, **env})
    try:
        assert n.enabled and n.watchdog_interval_s is None
        assert ("no integers" in caplog.text) == (env["WATCHDOG_USEC"] == "soon")
    finally:
        n.close()


def test_without_notify_socket_nothing_is_sent():
    n = SystemdNotifier({"WATCHDOG_USEC": "1000000"})
    assert not n.enabled and n.watchdog_interval_s is None
    assert n.notify("READY=1") is False and n.service("NAVIGATE", on_time=True) is None


def test_an_unusable_socket_is_logged_once_and_never_raises(caplog):
    with caplog.at_level(logging.WARNING):
        vsock = SystemdNotifier({"NOTIFY_SOCKET": "vsock:2:1234"})
        assert not vsock.enabled and "no AF_UNIX socket" in caplog.text
        gone = SystemdNotifier({"NOTIFY_SOCKET": "/tmp/fcs-no-such-dir/notify", "WATCHDOG_USEC": "100000"},
                               ManualClock())
        try:
            gone.ready("WAIT_AUTOPILOT")
            assert gone.service("WAIT_AUTOPILOT", on_time=True) == pytest.approx(0.05)  # retried later
            gone.stopping("stopping")
            assert gone.errors == 3 and gone.sent == 0
            assert caplog.text.count("systemd notification to") == 1
        finally:
            gone.close()
