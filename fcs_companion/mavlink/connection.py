"""Connection strings: the one parser for links, as pymavlink, MAVProxy and MAVSDK users write them.

:func:`parse_connection` turns a string into a :class:`Connection` (a transport
kind and its address); :func:`~fcs_companion.mavlink.link.open_link` and every
command-line option that names a link (:func:`connection_arg`) go through it.
Each form means what it means to the tool it comes from:

- pymavlink (``mavutil.mavlink_connection``) and MAVProxy: ``udpin:``,
  ``udpout:``, ``udp:`` (listens, pymavlink's default direction), a bare
  ``IP:PORT`` (the same), ``udpbcast:``, ``mcast:``, ``tcp:`` (client),
  ``tcpin:`` (server), a serial device with an optional ``,BAUD``;
  ``tcpout:`` as MAVProxy's documentation writes the TCP client.
- MAVSDK (``add_any_connection``): ``udpin://``, ``udpout://``, ``tcpin://``,
  ``tcpout://``, ``serial://DEVICE:BAUD``; and its older ``udp://`` and
  ``tcp://``, which listen when the host is empty or 0.0.0.0 and otherwise
  send to (connect to) the host, as MAVSDK reads them.

An empty host in a listening form means every interface (0.0.0.0). The
accepted forms are listed once, in :data:`FORMS`, which error messages quote.
"""

from __future__ import annotations

import argparse
import os
import re
from dataclasses import dataclass, field
from typing import Literal

from fcs_companion.errors import LinkError

__all__ = ["DEFAULT_BAUD", "FORMS", "Connection", "Kind", "connection_arg", "forms_text", "parse_connection"]

Kind = Literal["udpin", "udpout", "udpbcast", "mcast", "tcpin", "tcpout", "serial"]

DEFAULT_BAUD = 57600
"""Baud rate of a serial device given without one (MAVProxy's default)."""

_MCAST_GROUP, _MCAST_PORT = "239.255.145.50", 14550  # pymavlink's mcast: defaults
_ANY = "0.0.0.0"
_HOST = re.compile(r"[A-Za-z0-9]([A-Za-z0-9.-]*[A-Za-z0-9])?")  # IPv4 or host name (sockets are IPv4)
# Without a transport only an address is taken as UDP, so that a mistyped transport ("tcpn:5760")
# is reported as such instead of as a host name that does not resolve.
_BARE_HOST = re.compile(r"localhost|[0-9]{1,3}(\.[0-9]{1,3}){3}")
_COM = re.compile(r"COM[0-9]+", re.IGNORECASE)
_BARE_COM = re.compile(r"COM[0-9]+(,|$)", re.IGNORECASE)  # COM3:14550 stays a host name and port

FORMS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("UDP, listen (reply to whoever sends)",
     ("udpin:HOST:PORT", "udp:HOST:PORT", "IP:PORT", "udpin://HOST:PORT", "udp://:PORT")),
    ("UDP, send to HOST", ("udpout:HOST:PORT", "udpout://HOST:PORT", "udp://HOST:PORT")),
    ("UDP broadcast (swarm link)", ("udpbcast:ADDR:PORT",)),
    ("UDP multicast", ("mcast:", "mcast:PORT", "mcast:GROUP:PORT")),
    ("TCP server (one client at a time)", ("tcpin:HOST:PORT", "tcpin://HOST:PORT", "tcp://:PORT")),
    ("TCP client", ("tcp:HOST:PORT", "tcpout:HOST:PORT", "tcpout://HOST:PORT", "tcp://HOST:PORT")),
    ("serial", ("/dev/ttyUSB0", "/dev/ttyUSB0,57600", "COM3,57600", "serial:/dev/ttyUSB0:57600",
                "serial:///dev/ttyUSB0:57600")),
)
"""Every accepted form, grouped by what it opens (HOST empty in a listening form: 0.0.0.0)."""


def forms_text() -> str:
    """The accepted forms on one line, for error messages."""
    groups = "; ".join(f"{meaning}: {', '.join(forms)}" for meaning, forms in FORMS)
    return f"accepted forms are {groups} (an empty HOST when listening means 0.0.0.0; see docs/mavlink.md)"


@dataclass(frozen=True, slots=True)
class Connection:
    """One link's transport and address, parsed from a connection string."""

    kind: Kind
    """What to open: UDP listen/send/broadcast, multicast, TCP server/client, serial."""
    host: str = ""
    """IP address or host name (network kinds): the address to bind, send to or connect to."""
    port: int = 0
    """UDP/TCP port (network kinds)."""
    device: str = ""
    """Serial device path (``/dev/ttyUSB0``, ``COM3``)."""
    baud: int = 0
    """Serial baud rate."""
    text: str = field(default="", compare=False)
    """The string as the user wrote it."""

    @property
    def listens(self) -> bool:
        """Whether the link waits for the other side (binds a port or accepts a TCP client)."""
        return self.kind in ("udpin", "tcpin", "mcast", "udpbcast")

    def pymavlink(self) -> str:
        """The device string ``mavutil.mavlink_connection`` opens (serial: the device; baud apart)."""
        if self.kind == "serial":
            return self.device
        prefix = "tcp" if self.kind == "tcpout" else self.kind
        return f"{prefix}:{self.host}:{self.port}"

    def __str__(self) -> str:
        """The canonical form (pymavlink's spelling, serial as ``serial:DEVICE:BAUD``)."""
        return f"serial:{self.device}:{self.baud}" if self.kind == "serial" else self.pymavlink()


def _fail(text: str, reason: str) -> LinkError:
    return LinkError(text, f"{reason}; {forms_text()}")


def _port(text: str, port_s: str) -> int:
    if not port_s.isdigit():
        raise _fail(text, f"port {port_s!r} is not a whole number" if port_s else "no port given")
    port = int(port_s)
    if not 0 < port < 65536:
        raise _fail(text, f"port {port} is not in 1..65535")
    return port


def _address(text: str, rest: str, *, listen: bool) -> tuple[str, int]:
    """HOST:PORT of a network form; an empty host is 0.0.0.0 when listening, an error otherwise."""
    host, sep, port_s = rest.rpartition(":")
    if not sep:
        raise _fail(text, f"expected HOST:PORT after the transport, got {rest!r}")
    port = _port(text, port_s)
    if not host:
        if not listen:
            raise _fail(text, "no host to send to or connect to")
        return _ANY, port
    if not _HOST.fullmatch(host):
        raise _fail(text, f"{host!r} is not an IPv4 address or host name")
    return host, port


def _network(text: str, kind: Kind, rest: str) -> Connection:
    host, port = _address(text, rest, listen=kind in ("udpin", "tcpin"))
    return Connection(kind, host=host, port=port, text=text)


def _either_way(text: str, udp_or_tcp: str, rest: str) -> Connection:
    """MAVSDK's ``udp://`` and ``tcp://``: listen on an empty host or 0.0.0.0, else send/connect there."""
    host = rest.rpartition(":")[0]
    way = "in" if host in ("", _ANY) else "out"
    return _network(text, f"{udp_or_tcp}{way}", rest)  # type: ignore[arg-type]


def _mcast(text: str, rest: str) -> Connection:
    if not rest:
        return Connection("mcast", host=_MCAST_GROUP, port=_MCAST_PORT, text=text)
    if ":" not in rest:
        return Connection("mcast", host=_MCAST_GROUP, port=_port(text, rest), text=text)
    host, port = _address(text, rest, listen=False)
    return Connection("mcast", host=host, port=port, text=text)


def _serial(text: str, rest: str) -> Connection:
    """DEVICE, DEVICE,BAUD or DEVICE:BAUD, DEVICE a path (``/dev/...``) or a Windows ``COMn``.

    A ``:`` followed by something other than digits belongs to the device (``/dev/serial/by-path/``
    names contain colons), and so does anything after a separator when the whole is an existing file.
    """
    device, sep, baud_s = rest, "", ""
    cut = max(rest.rfind(","), rest.rfind(":"))
    tail = rest[cut + 1:]
    if cut > 0 and not os.path.exists(rest) and (rest[cut] == "," or tail.isdigit()):
        device, sep, baud_s = rest[:cut], rest[cut], tail
    if not (device.startswith("/") and len(device) > 1) and not _COM.fullmatch(device):
        raise _fail(text, f"serial device {device!r} must be a path such as /dev/ttyUSB0, or COMn")
    if not sep:
        return Connection("serial", device=device, baud=DEFAULT_BAUD, text=text)
    if not baud_s.isdigit() or int(baud_s) == 0:
        raise _fail(text, f"baud rate {baud_s!r} is not a positive whole number")
    return Connection("serial", device=device, baud=int(baud_s), text=text)


_URL_SCHEMES = ("udpin", "udpout", "tcpin", "tcpout", "udp", "tcp", "serial")
_PREFIXES = ("udpin", "udpout", "udp", "udpbcast", "mcast", "tcpin", "tcpout", "tcp", "serial")


def _url(text: str, scheme: str, rest: str) -> Connection:
    """A MAVSDK URL, ``scheme://rest``."""
    if scheme not in _URL_SCHEMES:
        raise _fail(text, f"unknown connection type {scheme + '://'!r}")
    if scheme == "serial":
        return _serial(text, rest)
    if scheme in ("udp", "tcp"):
        return _either_way(text, scheme, rest)
    return _network(text, scheme, rest)  # type: ignore[arg-type]


def _prefixed(text: str, prefix: str, rest: str) -> Connection:
    """A pymavlink/MAVProxy string, ``prefix:rest``."""
    if prefix == "serial":
        return _serial(text, rest)
    if prefix == "mcast":
        return _mcast(text, rest)
    kind = {"udp": "udpin", "tcp": "tcpout"}.get(prefix, prefix)
    return _network(text, kind, rest)  # type: ignore[arg-type]


def parse_connection(text: str) -> Connection:
    """The :class:`Connection` a connection string names (forms: :data:`FORMS`).

    Raises:
        LinkError: the string is none of the accepted forms; the message says
            what is wrong and lists the forms.
    """
    if not isinstance(text, str) or not text.strip():
        raise _fail(str(text), "empty connection string")
    s = text.strip()
    scheme, sep, rest = s.partition("://")
    if sep:
        return _url(text, scheme.lower(), rest)
    if s.startswith("/") or _BARE_COM.match(s):
        return _serial(text, s)
    prefix, sep, rest = s.partition(":")
    if sep and prefix.lower() in _PREFIXES:
        return _prefixed(text, prefix.lower(), rest)
    if sep and _BARE_HOST.fullmatch(prefix) and rest.isdigit():  # pymavlink's bare HOST:PORT listens
        return _network(text, "udpin", s)
    what = f"unknown connection type {prefix + ':'!r}" if sep else "not a connection string"
    raise _fail(text, what)


def connection_arg(text: str) -> Connection:
    """``argparse`` type of a link option: a bad string is a usage error (exit 2) naming the forms."""
    try:
        return parse_connection(text)
    except LinkError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
