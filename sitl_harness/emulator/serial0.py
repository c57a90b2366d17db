"""A vehicle's serial0 as ArduPilot SITL serves it: a MAVLink byte stream on a TCP server on 127.0.0.1.

Every client gets the vehicle's whole outgoing stream and may send to it; each has its own parser,
because a stream splits packets across reads. A client that does not read loses its backlog beyond
:data:`MAX_SERIAL0_BACKLOG` bytes, as a serial port that is not read loses bytes.
"""

from __future__ import annotations

import socket
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink2

from sitl_harness.emulator.link import new_parser

__all__ = ["LOOPBACK", "MAX_DATAGRAMS_PER_PUMP", "MAX_DATAGRAM_BYTES", "MAX_SERIAL0_BACKLOG",
           "MAX_SERIAL0_CLIENTS", "Serial0", "StreamClient"]

LOOPBACK = "127.0.0.1"
MAX_DATAGRAMS_PER_PUMP = 512
"""Reads per socket (and per TCP client) in one pump, so one busy sender cannot starve the others."""
MAX_DATAGRAM_BYTES = 65_535
MAX_SERIAL0_CLIENTS = 8
MAX_SERIAL0_BACKLOG = 256 * 1024
"""Bytes kept for a TCP client that does not read; beyond them its backlog is dropped (a serial
port that is not read loses bytes too, and the MAVLink parser on the far side resynchronises)."""


@dataclass
class StreamClient:
    """One TCP client of serial0: its socket, its parser, what it has not read yet."""

    sock: socket.socket
    parser: mavlink2.MAVLink = field(default_factory=new_parser)
    backlog: bytearray = field(default_factory=bytearray)


class Serial0:
    """A vehicle's serial0 as ArduPilot SITL serves it: a TCP server on 127.0.0.1. Every client
    gets the whole outgoing stream and may send; each has its own parser (a stream splits packets)."""

    def __init__(self, port: int) -> None:
        self.address = (LOOPBACK, port)
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.listener.bind(self.address)
            self.listener.listen(MAX_SERIAL0_CLIENTS)
            self.listener.setblocking(False)
        except OSError:
            self.listener.close()
            raise
        self.clients: list[StreamClient] = []
        self.dropped_bytes = 0

    def sockets(self) -> list[socket.socket]:
        """The listener and every client's socket (to watch for input)."""
        return [self.listener, *(c.sock for c in self.clients)]

    def accept(self) -> bool:
        """Take every pending connection; True if the set of clients changed."""
        changed = False
        while True:
            try:
                sock, _ = self.listener.accept()
            except (BlockingIOError, InterruptedError):
                return changed
            except OSError:  # e.g. the client gave up before we accepted
                return changed
            changed = True
            if len(self.clients) >= MAX_SERIAL0_CLIENTS:
                sock.close()
                continue
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # a packet goes out when sent
            self.clients.append(StreamClient(sock))

    def read(self) -> tuple[list[tuple[StreamClient, bytes]], bool]:
        """Every chunk waiting from every client, and whether a client went away."""
        chunks: list[tuple[StreamClient, bytes]] = []
        gone = []
        for c in self.clients:
            for _ in range(MAX_DATAGRAMS_PER_PUMP):
                try:
                    data = c.sock.recv(MAX_DATAGRAM_BYTES)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    data = b""
                if not data:
                    gone.append(c)
                    break
                chunks.append((c, data))
        for c in gone:
            self._drop(c)
        return chunks, bool(gone)

    def write(self, packet: bytes) -> bool:
        """Send one packet to every client; True if a client went away."""
        gone = []
        for c in self.clients:
            c.backlog += packet
            try:
                sent = c.sock.send(c.backlog)
            except (BlockingIOError, InterruptedError):
                sent = 0
            except OSError:
                gone.append(c)
                continue
            del c.backlog[:sent]
            if len(c.backlog) > MAX_SERIAL0_BACKLOG:
                self.dropped_bytes += len(c.backlog)
                c.backlog.clear()
        for c in gone:
            self._drop(c)
        return bool(gone)

    def _drop(self, client: StreamClient) -> None:
        self.clients.remove(client)
        client.sock.close()

    def close(self) -> None:
        """Close every client and the listener."""
        for c in list(self.clients):
            self._drop(c)
        self.listener.close()


