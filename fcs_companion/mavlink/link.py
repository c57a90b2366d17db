"""The link seam: byte transports built from connection strings, and the MAVLink channel on top.

A :class:`Link` moves opaque chunks of bytes (one UDP datagram, or whatever a
serial read returned) without blocking and exposes a file descriptor for the
event loop. Implementations:

- :class:`PymavlinkLink` - a pymavlink connection (UDP listening or sending,
  multicast, TCP server or client, serial; the strings are read by
  :mod:`~fcs_companion.mavlink.connection`); pymavlink only moves the bytes,
  parsing is ours (:class:`Channel`).
- :class:`BroadcastLink` - ``udpbcast:ADDR:PORT`` for a swarm: every member
  binds the port and broadcasts to it (pymavlink's own ``udpbcast:`` locks on
  to the first address that answers, which suits a ground station finding one
  vehicle but not a swarm).
- :func:`memory_pair` - two connected in-memory ends (a datagram socketpair, so
  they have real descriptors and the daemon's loop needs no special case).
- :class:`FaultyLink` - wraps any link and applies seeded loss, duplication,
  corruption and delay (which reorders when jittered), on sending and/or
  receiving; shared by tests and the SITL harness.

:class:`Channel` joins a link to one MAVLink 2 codec of the ``common`` dialect:
packing with a chosen source component, robust parsing that turns garbage into
counters, and optional MAVLink 2 signing that rejects unsigned or wrongly
signed traffic.
"""

from __future__ import annotations

import errno
import heapq
import logging
import math
import os
import socket
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported (docs/mavlink.md)

import contextlib

from pymavlink.dialects.v20 import common as mavlink

from fcs_companion.errors import LinkError
from fcs_companion.mavlink.connection import Connection, parse_connection
from fcs_companion.mavlink.fastgpi import (
    BAD_CRC,
    BAD_PREFIX,
    UNKNOWN_ID,
    GlobalPositionInt,
    Header,
    PositionBatch,
    pack_payload,
    position_batch,
    signed_position,
    split_raw,
)
from fcs_companion.mavlink.signing import SignatureCheck, load_signing_key
from fcs_companion.mavlink.signing import signing_timestamp as signing_now

__all__ = [
    "BroadcastLink",
    "Channel",
    "FaultSpec",
    "FaultyLink",
    "Link",
    "MemoryLink",
    "NullLink",
    "PymavlinkLink",
    "load_signing_key",
    "mavlink",
    "memory_pair",
    "open_link",
]

log = logging.getLogger(__name__)

_UDP_MAX = 65535
_MAX_CHUNKS_PER_READ = 4096  # bound one drain so a flood cannot starve the other link
_UNBOUNDED = 1 << 62
_READ_STEP = 64 * 1024  # a bounded swarm read takes the kernel's queue in pieces this size
_UDP_RCVBUF = 4 * 1024 * 1024  # asked for; the kernel caps it at net.core.rmem_max
_GPI = "GLOBAL_POSITION_INT"
_SO_MEMINFO = 55  # Linux <asm-generic/socket.h>; Python's socket module does not name it
_SK_MEMINFO_DROPS = 8  # index of the socket's drop count in that array (Linux 4.6 and later)


def kernel_drops(sock: object) -> int | None:
    """Datagrams the kernel dropped on arrival at ``sock`` since it was opened (its receive
    buffer was full), or None where the platform does not tell (not Linux, not a socket).

    Read with SO_MEMINFO, so the receive path stays a plain recv: no ancillary data per datagram.
    """
    if not isinstance(sock, socket.socket) or not sys.platform.startswith("linux") or sock.fileno() < 0:
        return None
    end = 4 * (_SK_MEMINFO_DROPS + 1)  # an array of 32-bit counters, up to the drop count
    try:
        raw = sock.getsockopt(socket.SOL_SOCKET, _SO_MEMINFO, end)
    except OSError:
        return None
    if len(raw) < end:
        return None
    return int.from_bytes(raw[end - 4:end], sys.byteorder)


@runtime_checkable
class Link(Protocol):
    """A non-blocking byte transport.

    ``read`` returns every chunk waiting now (possibly none) and never blocks;
    ``write`` sends one chunk or drops it silently (a radio link loses packets;
    the protocol above copes), never blocks and never raises for transient
    network errors.
    """

    name: str
    datagrams: bool
    """Each chunk is one datagram that holds whole frames (UDP): a frame cut off at its end
    is dropped, never completed by the next chunk. False: a byte stream (serial, TCP)."""

    def fileno(self) -> int | None:
        """Descriptor that becomes readable when data arrives (None: poll)."""
        ...

    def read(self, max_bytes: int | None = None) -> list[bytes]:
        """Every chunk waiting, in arrival order; with ``max_bytes``, it stops once that many
        bytes are read (the rest stays in the kernel for the next read)."""
        ...

    def write(self, data: bytes) -> None:
        """Send one chunk (one MAVLink packet)."""
        ...

    def wakeup_at(self) -> float | None:
        """Monotonic time at which held-back data becomes due (fault delay), else None."""
        ...

    def kernel_drops(self) -> int | None:
        """Datagrams the kernel dropped before we could read them (None: not known here)."""
        ...

    def close(self) -> None:
        """Release the transport."""
        ...


class PymavlinkLink:
    """A pymavlink ``mavfile`` used as a byte transport (its own parser is not used).

    Args:
        conn: connection string (any form of :data:`~fcs_companion.mavlink.connection.FORMS`
            but ``udpbcast:``) or a parsed :class:`Connection`.
    """

    def __init__(self, conn: str | Connection) -> None:
        from pymavlink import mavutil  # after MAVLINK20 is set

        c = conn if isinstance(conn, Connection) else parse_connection(conn)
        self.name = c.text or str(c)
        if c.kind == "udpbcast":
            raise LinkError(self.name, "udpbcast: is a BroadcastLink (use open_link)")
        try:
            if c.kind == "serial":
                self._file: Any = mavutil.mavlink_connection(c.device, baud=c.baud, autoreconnect=True)
            elif c.kind == "tcpout":
                self._file = mavutil.mavlink_connection(c.pymavlink(), autoreconnect=True, retries=1,
                                                        reconnect_delay=0.5)
            else:
                self._file = mavutil.mavlink_connection(c.pymavlink())
        except ImportError as exc:
            raise LinkError(self.name, f"missing support module: {exc.name} (pip install pyserial?)"
                            ) from None
        except (OSError, ValueError) as exc:
            raise LinkError(self.name, str(exc) or type(exc).__name__) from None
        except Exception as exc:  # pyserial's SerialException and friends
            raise LinkError(self.name, f"{type(exc).__name__}: {exc}") from None
        self._serial = c.kind == "serial"
        self._tcp_server = c.kind == "tcpin"
        # pymavlink's udpin keeps every sender it ever heard and sends each write to all of them:
        # one datagram from each of many source ports would multiply every setpoint and grow that
        # set without bound. This link replies to the last sender only (docs/mavlink.md).
        self._udp_server = c.kind == "udpin" and hasattr(self._file, "clients")
        self.datagrams = c.kind in ("udpin", "udpout", "mcast")
        sock = getattr(self._file, "port", None)
        if isinstance(sock, socket.socket) and sock.type == socket.SOCK_DGRAM:
            # A swarm link is drained once per control tick: room for a tick of every peer.
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _UDP_RCVBUF)

    def fileno(self) -> int | None:
        fd = getattr(self._file, "fd", None)
        return fd if isinstance(fd, int) and fd >= 0 else None

    def read(self, max_bytes: int | None = None) -> list[bytes]:
        out: list[bytes] = []
        left = _UNBOUNDED if max_bytes is None else max_bytes
        for _ in range(_MAX_CHUNKS_PER_READ):
            if left <= 0:
                break
            try:
                data = self._recv()
            except OSError as exc:
                if exc.errno not in (errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED):
                    log.warning("%s: read failed: %s", self.name, exc)
                break
            except Exception as exc:  # pyserial errors, pymavlink reconnect errors
                log.warning("%s: read failed: %s", self.name, exc)
                break
            if not data:
                if self._tcp_server:
                    self._drop_closed_client()
                break
            out.append(data)
            left -= len(data)
        return out

    def _recv(self) -> bytes:
        """One chunk (empty: nothing waiting); a udpin link remembers its sender."""
        if not self._udp_server:
            data = self._file.recv(_UDP_MAX if not self._serial else 4096)
            return bytes(data) if data else b""  # pymavlink answers "" for nothing waiting
        data, addr = self._file.port.recvfrom(_UDP_MAX)
        if self._file.clients != {addr}:
            self._file.clients = {addr}
            self._file.clients_last_alive = {addr: time.time()}  # pymavlink's own clock for them
        return data

    def kernel_drops(self) -> int | None:
        sock = getattr(self._file, "port", None)
        return kernel_drops(sock) if self.datagrams else None

    def _drop_closed_client(self) -> None:
        """Close a TCP client that has hung up, so the server accepts the next one.

        pymavlink's ``tcpin:`` reads a closed client as "no data" and keeps its
        socket, which a selector then reports readable forever.
        """
        client = getattr(self._file, "port", None)
        if client is None:
            return
        try:
            if client.recv(1, socket.MSG_PEEK):
                return
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            pass
        client.close()
        self._file.port = None
        self._file.fd = self._file.listen.fileno()
        log.info("%s: TCP client gone; waiting for the next", self.name)

    def write(self, data: bytes) -> None:
        try:
            self._file.write(data)
        except Exception as exc:  # a dead link must not stop the daemon
            log.debug("%s: write failed: %s", self.name, exc)

    def wakeup_at(self) -> float | None:
        return None

    def close(self) -> None:
        try:
            self._file.close()
        except Exception as exc:
            log.debug("%s: close failed: %s", self.name, exc)


def _local_addresses(towards: str) -> set[str]:
    addrs = {"127.0.0.1", "0.0.0.0"}
    with contextlib.suppress(OSError):
        addrs.update(socket.gethostbyname_ex(socket.gethostname())[2])
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
            s.connect((towards, 9))
            addrs.add(s.getsockname()[0])
    except OSError:
        pass
    return addrs


class BroadcastLink:
    """A shared UDP broadcast segment (``udpbcast:ADDR:PORT``) for the swarm link.

    Every member listens on PORT and sends to ADDR:PORT from a second socket;
    its own packets coming back are recognised by that socket's address and
    dropped (as pymavlink's ``mcast:`` does).
    """

    def __init__(self, conn: str | Connection) -> None:
        c = conn if isinstance(conn, Connection) else parse_connection(conn)
        if c.kind != "udpbcast":
            raise LinkError(c.text or str(c), "a BroadcastLink needs udpbcast:ADDR:PORT")
        self.name = c.text or str(c)
        host, port = c.host, c.port
        try:
            self._rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._rx.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if hasattr(socket, "SO_REUSEPORT"):
                self._rx.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            self._rx.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
            with contextlib.suppress(OSError):
                self._rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _UDP_RCVBUF)
            self._rx.bind(("", port))
            self._rx.setblocking(False)
            self._tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._tx.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
            self._tx.bind(("", 0))
            self._tx.setblocking(False)
        except OSError as exc:
            raise LinkError(self.name, str(exc)) from None
        self._dest = (host, port)
        self._own_port = self._tx.getsockname()[1]
        self._own_addrs = _local_addresses(host)

    def fileno(self) -> int | None:
        return self._rx.fileno()

    datagrams = True

    def read(self, max_bytes: int | None = None) -> list[bytes]:
        out: list[bytes] = []
        left = _UNBOUNDED if max_bytes is None else max_bytes
        for _ in range(_MAX_CHUNKS_PER_READ):
            if left <= 0:
                break
            try:
                data, addr = self._rx.recvfrom(_UDP_MAX)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:
                log.debug("%s: read failed: %s", self.name, exc)
                break
            if addr[1] == self._own_port and addr[0] in self._own_addrs:
                continue
            out.append(data)
            left -= len(data)
        return out

    def kernel_drops(self) -> int | None:
        return kernel_drops(self._rx)

    def write(self, data: bytes) -> None:
        try:
            self._tx.sendto(data, self._dest)
        except OSError as exc:
            log.debug("%s: write failed: %s", self.name, exc)

    def wakeup_at(self) -> float | None:
        return None

    def close(self) -> None:
        self._rx.close()
        self._tx.close()


class MemoryLink:
    """One end of an in-memory link pair (see :func:`memory_pair`)."""

    def __init__(self, sock: socket.socket, name: str) -> None:
        self.name = name
        self._sock = sock
        self._sock.setblocking(False)
        self.dropped = 0
        """Chunks dropped because the other end's buffer was full."""

    def fileno(self) -> int | None:
        return self._sock.fileno()

    datagrams = True

    def read(self, max_bytes: int | None = None) -> list[bytes]:
        out: list[bytes] = []
        left = _UNBOUNDED if max_bytes is None else max_bytes
        for _ in range(_MAX_CHUNKS_PER_READ):
            if left <= 0:
                break
            try:
                data = self._sock.recv(_UDP_MAX)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            out.append(data)
            left -= len(data)
        return out

    def kernel_drops(self) -> int | None:
        return kernel_drops(self._sock)

    def write(self, data: bytes) -> None:
        try:
            self._sock.send(data)
        except (BlockingIOError, InterruptedError):
            self.dropped += 1
        except OSError:
            self.dropped += 1

    def wakeup_at(self) -> float | None:
        return None

    def close(self) -> None:
        self._sock.close()


class NullLink:
    """A link that carries nothing: a :class:`Channel` over it only packs and parses
    (decoding recorded bytes, tests)."""

    name = "null"
    datagrams = False

    def fileno(self) -> int | None:
        return None

    def read(self, max_bytes: int | None = None) -> list[bytes]:
        return []

    def write(self, data: bytes) -> None:
        """Drops the bytes: there is nobody on the other end."""

    def kernel_drops(self) -> int | None:
        return None

    def wakeup_at(self) -> float | None:
        return None

    def close(self) -> None:
        """Nothing to close."""


def memory_pair(name_a: str = "mem-a", name_b: str = "mem-b") -> tuple[MemoryLink, MemoryLink]:
    """Two connected in-memory links: what one writes, the other reads (datagram boundaries kept)."""
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    for s in (a, b):
        s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    return MemoryLink(a, name_a), MemoryLink(b, name_b)


def open_link(conn: str | Connection) -> Link:
    """A link from a connection string in any pymavlink, MAVProxy or MAVSDK form, or a parsed one.

    The forms are those of :data:`~fcs_companion.mavlink.connection.FORMS`: UDP
    listening (replies go to whoever sent), UDP sending, ``udpbcast:`` (a
    :class:`BroadcastLink`), multicast, TCP server and client, serial.

    Raises:
        LinkError: malformed string (the message lists the accepted forms) or
            the transport cannot be opened.
    """
    c = conn if isinstance(conn, Connection) else parse_connection(conn)
    if c.kind == "udpbcast":
        return BroadcastLink(c)
    return PymavlinkLink(c)


# --------------------------------------------------------------------------- faults


@dataclass(frozen=True, slots=True)
class FaultSpec:
    """Faults applied to each chunk in one direction (probabilities per chunk)."""

    loss: float = 0.0
    """Probability a chunk is dropped."""
    duplicate: float = 0.0
    """Probability a chunk is delivered twice."""
    corrupt: float = 0.0
    """Probability one random byte of a chunk is flipped."""
    delay_s: float = 0.0
    """Fixed delay added to every chunk [s]."""
    jitter_s: float = 0.0
    """Uniform extra delay in [0, jitter_s] [s]; reorders chunks."""

    def __post_init__(self) -> None:
        for name in ("loss", "duplicate", "corrupt"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name}={v} must be in 0..1")
        for name in ("delay_s", "jitter_s"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{name} must be >= 0")

    @property
    def active(self) -> bool:
        return any((self.loss, self.duplicate, self.corrupt, self.delay_s, self.jitter_s))


@dataclass
class FaultCounters:
    """What a :class:`FaultyLink` did, per direction."""

    dropped: int = 0
    duplicated: int = 0
    corrupted: int = 0
    delayed: int = 0


class FaultyLink:
    """A link wrapper that loses, duplicates, corrupts and delays chunks, reproducibly.

    Args:
        inner: the link to wrap.
        rng: the random generator (seed it; every decision is drawn from it).
        now: monotonic time source [s] for delays (a clock's ``monotonic``).
        tx: faults on :meth:`write`.
        rx: faults on :meth:`read`.
    """

    def __init__(self, inner: Link, rng: np.random.Generator, now: Callable[[], float] = time.monotonic,
                 tx: FaultSpec | None = None, rx: FaultSpec | None = None) -> None:
        self.inner = inner
        self.name = f"faulty({inner.name})"
        self.datagrams = inner.datagrams
        self._rng = rng
        self._now = now
        self.tx = tx or FaultSpec()
        self.rx = rx or FaultSpec()
        self.tx_counters = FaultCounters()
        self.rx_counters = FaultCounters()
        self._seq = 0
        self._tx_held: list[tuple[float, int, bytes]] = []
        self._rx_held: list[tuple[float, int, bytes]] = []

    def _apply(self, data: bytes, spec: FaultSpec, counters: FaultCounters) -> list[tuple[float, bytes]]:
        """(due time, chunk) pairs for one incoming chunk."""
        if not spec.active:
            return [(0.0, data)]
        rng = self._rng
        if rng.random() < spec.loss:
            counters.dropped += 1
            return []
        copies = 2 if rng.random() < spec.duplicate else 1
        if copies == 2:
            counters.duplicated += 1
        out = []
        now = self._now()
        for _ in range(copies):
            chunk = data
            if chunk and rng.random() < spec.corrupt:
                b = bytearray(chunk)
                b[int(rng.integers(len(b)))] ^= int(rng.integers(1, 256))
                chunk = bytes(b)
                counters.corrupted += 1
            delay = spec.delay_s + (float(rng.uniform(0.0, spec.jitter_s)) if spec.jitter_s > 0 else 0.0)
            if delay > 0:
                counters.delayed += 1
            out.append((now + delay if delay > 0 else 0.0, chunk))
        return out

    def _push(self, heap: list[tuple[float, int, bytes]], due: float, chunk: bytes) -> None:
        self._seq += 1
        heapq.heappush(heap, (due, self._seq, chunk))

    def _due(self, heap: list[tuple[float, int, bytes]]) -> list[bytes]:
        now = self._now()
        out = []
        while heap and heap[0][0] <= now:
            out.append(heapq.heappop(heap)[2])
        return out

    def flush(self) -> None:
        """Send held-back outgoing chunks that are due."""
        for chunk in self._due(self._tx_held):
            self.inner.write(chunk)

    def fileno(self) -> int | None:
        return self.inner.fileno()

    def read(self, max_bytes: int | None = None) -> list[bytes]:
        self.flush()
        immediate: list[bytes] = []
        for data in self.inner.read(max_bytes):
            for due, chunk in self._apply(data, self.rx, self.rx_counters):
                if due == 0.0 and not self._rx_held:
                    immediate.append(chunk)
                else:
                    self._push(self._rx_held, due, chunk)
        return immediate + self._due(self._rx_held)

    def write(self, data: bytes) -> None:
        for due, chunk in self._apply(data, self.tx, self.tx_counters):
            if due == 0.0:
                self.inner.write(chunk)
            else:
                self._push(self._tx_held, due, chunk)
        self.flush()

    def wakeup_at(self) -> float | None:
        times = [h[0][0] for h in (self._tx_held, self._rx_held) if h]
        inner = self.inner.wakeup_at()
        if inner is not None:
            times.append(inner)
        return min(times) if times else None

    def kernel_drops(self) -> int | None:
        return self.inner.kernel_drops()

    def close(self) -> None:
        self.inner.close()


# --------------------------------------------------------------------------- channel


_CRC_EXTRAS = {msgid: bytes([cls.crc_extra]) for msgid, cls in mavlink.mavlink_map.items()}


@dataclass
class ChannelStats:
    """Counters of one channel."""

    rx_packets: int = 0
    tx_packets: int = 0
    bad_data: int = 0
    """Bytes that did not form a valid packet, counted per parser event: the sum of the four
    counters below and of decoder errors."""
    bad_prefix: int = 0
    """Runs of bytes before the next start marker (garbage)."""
    bad_crc: int = 0
    """Frames whose CRC is wrong (skipped whole, as every MAVLink parser skips them)."""
    bad_flags: int = 0
    """MAVLink 2 frames with an incompatibility flag other than "signed"."""
    truncated: int = 0
    """Datagrams that end inside a frame: the partial frame is dropped, the next datagram
    starts afresh."""
    read_cut: int = 0
    """Bounded reads that stopped at their byte or time budget with data still waiting."""
    shed: int = 0
    """Whole frames of messages other than GLOBAL_POSITION_INT left undecoded because the
    read's time budget was spent (pymavlink costs ~10-30 us a frame; positions still pass)."""
    unsigned_rejected: int = 0
    bad_signature: int = 0
    """Signed with another key (or altered): never touches the signing state."""
    old_timestamp: int = 0
    """Genuine signature, but a replay: not newer than the stream's last, or a new stream more
    than the window behind our clock."""
    future_timestamp: int = 0
    """Genuine signature, timestamp more than the window ahead of our clock."""
    streams_full: int = 0
    """Genuine signature from a new stream while the stream table is full."""
    unknown_message: int = 0
    by_type: dict[str, int] = field(default_factory=dict)


class Channel:
    """A MAVLink 2 codec (``common`` dialect) joined to a link.

    Args:
        link: the transport.
        src_system: our system id (the vehicle's sysid).
        src_component: default source component of what we send.
        signing_key: 32-byte MAVLink 2 key; when given, everything sent is
            signed and every unsigned, wrongly signed or replayed packet received
            is rejected (counted, never returned; see :mod:`.signing`).
        link_id: MAVLink 2 signing link id.
        signing_timestamp: initial signing timestamp [10 us since 2015-01-01];
            what is sent never carries one older than the wall clock's.
        wall_time: the wall clock [s since 1970] of the signing timestamps.
    """

    def __init__(self, link: Link, src_system: int, src_component: int,
                 signing_key: bytes | None = None, link_id: int = 0,
                 signing_timestamp: int | None = None, wall_time: Callable[[], float] = time.time) -> None:
        self.link = link
        self.mav = mavlink.MAVLink(None, src_system, src_component)
        """Packs (and signs) what we send."""
        self._rx = mavlink.MAVLink(None, src_system, src_component)
        """Decodes the whole frames the splitter hands on; it never checks signatures (we do)."""
        self._rx.robust_parsing = True
        self._partial = b""
        """The start of a frame that the next chunk of a byte stream completes."""
        self._datagrams = bool(getattr(link, "datagrams", False))
        self._deadline = math.inf
        """Thread CPU time after which a bounded read decodes no more frames with pymavlink."""
        self._wall = wall_time
        self.stats = ChannelStats()
        self.signed = signing_key is not None
        self._signature: SignatureCheck | None = None
        if signing_key is not None:
            self._signature = SignatureCheck(signing_key, link.name, now=wall_time)
            s = self.mav.signing
            s.secret_key = bytes(signing_key)
            s.sign_outgoing = True
            s.link_id = link_id
            s.timestamp = signing_timestamp if signing_timestamp is not None else signing_now(wall_time())

    @property
    def name(self) -> str:
        return self.link.name

    def pack(self, msg: Any, src_component: int | None = None) -> bytes:
        """Encode (and sign) one message with our sysid and the given component."""
        mav = self.mav
        if self.signed:  # pymavlink only counts up from the first timestamp
            mav.signing.timestamp = max(mav.signing.timestamp, signing_now(self._wall()))
        saved = mav.srcComponent
        if src_component is not None:
            mav.srcComponent = src_component
        try:
            buf = bytes(msg.pack(mav))
        finally:
            mav.srcComponent = saved
        mav.seq = (mav.seq + 1) % 256
        return buf

    def send(self, msg: Any, src_component: int | None = None) -> None:
        """Encode and write one message."""
        self.link.write(self.pack(msg, src_component))
        self.stats.tx_packets += 1

    def send_together(self, msgs: list[Any], src_component: int | None = None) -> None:
        """Encode the messages and write them in one datagram, in this order: a radio's jitter cannot
        reorder them, which would make the later one's signing timestamp old on arrival."""
        self.link.write(b"".join(self.pack(msg, src_component) for msg in msgs))
        self.stats.tx_packets += len(msgs)

    def parse(self, data: bytes) -> list[Any]:
        """Decode bytes into messages; garbage and rejected signatures only bump counters."""
        return [GlobalPositionInt(*item) if isinstance(item, tuple) else item for item in self._decode(data)]

    def _decode(self, data: bytes) -> Iterator[tuple[Header, bytes] | Any]:
        """Clean GLOBAL_POSITION_INT frames as (header, payload), every other message decoded.

        :func:`~fcs_companion.mavlink.fastgpi.split_raw` delimits and CRC-checks every
        frame; pymavlink decodes the whole frames of other messages. On a signed
        channel every frame must carry a signature that :class:`SignatureCheck`
        accepts; its GLOBAL_POSITION_INTs are then decoded by ``struct`` as well.
        """
        if self._partial:
            data, self._partial = self._partial + data, b""
        try:
            items, end = split_raw(data, _CRC_EXTRAS)
        except Exception as exc:  # a decoder bug must not take the daemon down
            log.debug("%s: splitter error %s; chunk dropped", self.name, exc)
            self.stats.bad_data += 1
            return
        stats = self.stats
        if end < len(data):
            if self._datagrams:  # a datagram holds whole frames: no frame goes on in the next one
                stats.truncated += 1
                stats.bad_data += 1
            else:
                self._partial = data[end:]
        for item in items:
            if type(item) is tuple:
                if self.signed:
                    stats.unsigned_rejected += 1
                    continue
                self._count(_GPI)
                yield item
            elif type(item) is int:
                if item == UNKNOWN_ID:
                    stats.unknown_message += 1
                else:
                    stats.bad_data += 1
                    if item == BAD_PREFIX:
                        stats.bad_prefix += 1
                    elif item == BAD_CRC:
                        stats.bad_crc += 1
                    else:
                        stats.bad_flags += 1
            elif self._signature is None:
                yield from self._parse_frame(item)  # type: ignore[arg-type]
            else:
                yield from self._signed_frame(item)  # type: ignore[arg-type]

    def _signed_frame(self, frame: bytes) -> Iterator[tuple[Header, bytes] | Any]:
        """One whole frame with a good CRC on a signed channel: checked, then decoded."""
        assert self._signature is not None
        stats = self.stats
        if frame[0] != 0xFD or not frame[2] & 0x01:
            stats.unsigned_rejected += 1
            return
        reason = self._signature.check(frame)
        if reason is not None:
            setattr(stats, reason, getattr(stats, reason) + 1)
            return
        position = signed_position(frame)
        if position is not None:
            self._count(_GPI)
            yield position
        else:
            yield from self._parse_frame(frame)

    def _parse_frame(self, frame: bytes) -> list[Any]:
        """One whole frame through pymavlink, unless the read's time budget is spent."""
        if self._deadline != math.inf and time.thread_time() > self._deadline:
            self.stats.shed += 1
            return []
        return self._parse_pymavlink(frame)

    def _parse_pymavlink(self, data: bytes) -> list[Any]:
        """pymavlink's decoding of ``data`` (it keeps a partial frame for the next call)."""
        rx = self._rx
        try:
            msgs = rx.parse_buffer(data) or []
        except Exception as exc:  # a decoder bug must not take the daemon down
            log.debug("%s: parser error %s; buffer reset", self.name, exc)
            rx.buf = bytearray()
            rx.buf_index = 0
            rx.expected_length = mavlink.HEADER_LEN_V1 + 2
            self.stats.bad_data += 1
            return []
        out = []
        for m in msgs:
            mtype = m.get_type()
            if mtype == "BAD_DATA":
                self.stats.bad_data += 1
                continue
            if mtype == "UNKNOWN" or mtype.startswith("UNKNOWN_"):
                self.stats.unknown_message += 1
                continue
            self._count(mtype)
            out.append(m)
        return out

    def _count(self, mtype: str) -> None:
        """One message received, whichever decoder read it."""
        self.stats.rx_packets += 1
        self.stats.by_type[mtype] = self.stats.by_type.get(mtype, 0) + 1

    def receive(self) -> list[Any]:
        """Every message waiting on the link now (non-blocking)."""
        out: list[Any] = []
        for chunk in self.link.read():
            out.extend(self.parse(chunk))
        return out

    def receive_batch(self, max_bytes: int | None = None,
                      budget_s: float | None = None) -> tuple[PositionBatch, list[Any]]:
        """:meth:`receive` with every GLOBAL_POSITION_INT in one :class:`PositionBatch` (a swarm
        link's bulk, decoded with one ``np.frombuffer``), the other messages in order.

        Args:
            max_bytes: read at most about this many bytes (the rest waits in the kernel).
            budget_s: stop reading once this much CPU time is spent [s].
        """
        headers: list[tuple[int, int]] = []
        payloads: list[bytes] = []
        others: list[Any] = []
        bounded = max_bytes is not None or budget_s is not None
        left = _UNBOUNDED if max_bytes is None else max_bytes
        # CPU time, not wall time: a read pre-empted by the scheduler (a busy machine, a lock-step
        # swarm of many processes on few cores) is not cut short and reads the same as ever.
        deadline = math.inf if budget_s is None else time.thread_time() + budget_s
        self._deadline = deadline
        while True:
            step = min(left, _READ_STEP) if bounded else None
            got = 0
            for chunk in self.link.read(step):
                got += len(chunk)
                for item in self._decode(chunk):
                    if isinstance(item, tuple):
                        headers.append(item[0][:2])
                        payloads.append(item[1])
                    elif item.get_type() == _GPI:  # from pymavlink: a payload struct does not take
                        headers.append((item.get_srcSystem(), item.get_srcComponent()))
                        payloads.append(pack_payload(item))
                    else:
                        others.append(item)
            left -= got
            if step is None or got < step:  # the link is drained
                break
            if left <= 0 or time.thread_time() >= deadline:
                self.stats.read_cut += 1
                break
        self._deadline = math.inf
        return position_batch(headers, payloads), others

    def close(self) -> None:
        self.link.close()
