"""systemd's notification protocol (``sd_notify``), without libsystemd: one datagram per message.

Under a unit with ``Type=notify`` systemd passes ``NOTIFY_SOCKET`` (a path, or ``@name`` for the
abstract namespace) and, with ``WatchdogSec=``, ``WATCHDOG_USEC`` (and ``WATCHDOG_PID``). The daemon
sends ``READY=1`` once it is up, ``STATUS=`` with its phase whenever that changes, ``WATCHDOG=1``
every half ``WATCHDOG_USEC`` from its event loop, but only while the control ticks run on time
(:meth:`fcs_companion.mavlink.watchdog.TickWatchdog.on_time`), and ``STOPPING=1`` on shutdown. A
stalled loop therefore misses its pings and systemd kills and restarts it.

Without ``NOTIFY_SOCKET`` every call does nothing. A socket that cannot be reached is logged once and
counted; it never stops the daemon.
"""

from __future__ import annotations

import logging
import os
import socket
import time
from collections.abc import Callable, Mapping

__all__ = ["SystemdNotifier"]

log = logging.getLogger(__name__)


def _address(value: str) -> str | None:
    """The AF_UNIX address of ``NOTIFY_SOCKET``: a path, or ``@name`` in the abstract namespace."""
    if value.startswith("@"):
        return "\0" + value[1:]
    if value.startswith("/"):
        return value
    return None  # vsock:... and anything else: not a socket this daemon can reach


def _watchdog_interval_s(environ: Mapping[str, str]) -> float | None:
    """Half of ``WATCHDOG_USEC``, if the watchdog is for this process."""
    usec, pid = environ.get("WATCHDOG_USEC"), environ.get("WATCHDOG_PID")
    if usec is None:
        return None
    try:
        value = int(usec)
        if pid is not None and int(pid) != os.getpid():
            return None  # set for another process (an ancestor passed its environment on)
    except ValueError:
        log.warning("WATCHDOG_USEC=%r / WATCHDOG_PID=%r are no integers: not pinging systemd", usec, pid)
        return None
    if value <= 0:
        return None
    return value / 2e6


class SystemdNotifier:
    """Sends state notifications to systemd.

    Args:
        environ: the process environment (``os.environ`` by default).
        clock: monotonic time [s], for the watchdog's pings.
    """

    def __init__(self, environ: Mapping[str, str] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        env = os.environ if environ is None else environ
        self._clock = clock
        self.sent = 0
        self.errors = 0
        self._sock: socket.socket | None = None
        self._addr: str | None = None
        raw = env.get("NOTIFY_SOCKET")
        if raw:
            self._addr = _address(raw)
            if self._addr is None:
                log.warning("NOTIFY_SOCKET=%r is no AF_UNIX socket: no systemd notifications", raw)
            else:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        self.watchdog_interval_s = _watchdog_interval_s(env) if self._sock is not None else None
        """Seconds between WATCHDOG=1 (half WATCHDOG_USEC); None: systemd watches no pings."""
        self._next_ping_s = -float("inf")
        self._status: str | None = None

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, *fields: str) -> bool:
        """Send ``KEY=VALUE`` fields in one datagram; False if not sent."""
        if self._sock is None or self._addr is None:
            return False
        try:
            self._sock.sendto("\n".join(fields).encode("utf-8", errors="replace"), self._addr)
        except OSError as exc:
            self.errors += 1
            if self.errors == 1:
                log.warning("systemd notification to %r failed: %s", self._addr.replace("\0", "@"), exc)
            return False
        self.sent += 1
        return True

    def ready(self, status: str) -> None:
        self._status = status
        self.notify("READY=1", f"STATUS={status}")

    def service(self, status: str, on_time: bool) -> float | None:
        """The event loop's turn: STATUS= on a change, WATCHDOG=1 when due and ``on_time``.

        Returns:
            seconds until the next ping is due (None: no watchdog).
        """
        if self._sock is None:
            return None
        if status != self._status:
            self._status = status
            self.notify(f"STATUS={status}")
        if self.watchdog_interval_s is None:
            return None
        now = self._clock()
        if now >= self._next_ping_s:
            if not on_time:
                return None  # no ping; the loop's own timers (the ticks) bring it back here
            self.notify("WATCHDOG=1")  # a failed send is retried at the next interval, not at once
            self._next_ping_s = now + self.watchdog_interval_s
        return self._next_ping_s - now

    def stopping(self, status: str) -> None:
        self.notify("STOPPING=1", f"STATUS={status}")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
