"""Connection strings: what every pymavlink, MAVProxy and MAVSDK form parses to, the errors for bad
ones, the table in docs/mavlink.md, and real loopback links of each transport that runs here."""

from __future__ import annotations

import contextlib
import os
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from fcs_companion.errors import LinkError
from fcs_companion.mavlink.connection import FORMS, Connection, parse_connection
from fcs_companion.mavlink.link import Channel, Link, open_link
from fcs_companion.mavlink.packets import companion_heartbeat

DOCS = Path(__file__).resolve().parents[3] / "docs" / "mavlink.md"

# (string as a user writes it, kind, host, port, device, baud)
FORMS_PARSED = [
    # pymavlink / MAVProxy
    ("udpin:127.0.0.1:34542", "udpin", "127.0.0.1", 34542, "", 0),
    ("udpin:0.0.0.0:14540", "udpin", "0.0.0.0", 14540, "", 0),
    ("udpin::14540", "udpin", "0.0.0.0", 14540, "", 0),
    ("udpout:192.168.1.7:14550", "udpout", "192.168.1.7", 14550, "", 0),
    ("udpout:gcs.local:14550", "udpout", "gcs.local", 14550, "", 0),
    ("udp:127.0.0.1:14550", "udpin", "127.0.0.1", 14550, "", 0),  # pymavlink's udp: listens
    ("127.0.0.1:14550", "udpin", "127.0.0.1", 14550, "", 0),  # so does a bare address
    ("udpbcast:192.168.1.255:14560", "udpbcast", "192.168.1.255", 14560, "", 0),
    ("mcast:", "mcast", "239.255.145.50", 14550, "", 0),
    ("mcast:14551", "mcast", "239.255.145.50", 14551, "", 0),
    ("mcast:239.1.2.3:14552", "mcast", "239.1.2.3", 14552, "", 0),
    ("tcp:127.0.0.1:5760", "tcpout", "127.0.0.1", 5760, "", 0),  # pymavlink's tcp: is a client
    ("tcpout:10.0.0.1:5760", "tcpout", "10.0.0.1", 5760, "", 0),  # MAVProxy's spelling
    ("tcpin:0.0.0.0:5760", "tcpin", "0.0.0.0", 5760, "", 0),
    ("tcpin::5760", "tcpin", "0.0.0.0", 5760, "", 0),
    ("/dev/ttyUSB0", "serial", "", 0, "/dev/ttyUSB0", 57600),
    ("/dev/ttyUSB0,57600", "serial", "", 0, "/dev/ttyUSB0", 57600),
    ("/dev/ttyACM0,115200", "serial", "", 0, "/dev/ttyACM0", 115200),
    ("COM3,57600", "serial", "", 0, "COM3", 57600),
    ("COM14", "serial", "", 0, "COM14", 57600),
    ("serial:/dev/ttyUSB0:57600", "serial", "", 0, "/dev/ttyUSB0", 57600),
    ("serial:/dev/ttyAMA0:921600", "serial", "", 0, "/dev/ttyAMA0", 921600),
    ("serial:/dev/ttyAMA0", "serial", "", 0, "/dev/ttyAMA0", 57600),
    ("/dev/serial/by-path/pci-0000:00:14.0-usb-0:1:1.0-port0", "serial", "", 0,  # colons of a name
     "/dev/serial/by-path/pci-0000:00:14.0-usb-0:1:1.0-port0", 57600),
    ("serial:///dev/ttyUSB0:fast", "serial", "", 0, "/dev/ttyUSB0:fast", 57600),  # opening then fails
    # MAVSDK
    ("udpin://127.0.0.1:34542", "udpin", "127.0.0.1", 34542, "", 0),
    ("udpin://0.0.0.0:14540", "udpin", "0.0.0.0", 14540, "", 0),
    ("udpin://:14540", "udpin", "0.0.0.0", 14540, "", 0),
    ("udpout://127.0.0.1:14580", "udpout", "127.0.0.1", 14580, "", 0),
    ("udp://:34543", "udpin", "0.0.0.0", 34543, "", 0),  # MAVSDK: empty host listens
    ("udp://0.0.0.0:14540", "udpin", "0.0.0.0", 14540, "", 0),
    ("udp://192.168.1.12:14550", "udpout", "192.168.1.12", 14550, "", 0),  # a host: send there
    ("tcpin://0.0.0.0:5760", "tcpin", "0.0.0.0", 5760, "", 0),
    ("tcpout://127.0.0.1:5760", "tcpout", "127.0.0.1", 5760, "", 0),
    ("tcp://:5760", "tcpin", "0.0.0.0", 5760, "", 0),
    ("tcp://127.0.0.1:5760", "tcpout", "127.0.0.1", 5760, "", 0),
    ("serial:///dev/ttyUSB0:57600", "serial", "", 0, "/dev/ttyUSB0", 57600),
    ("serial:///dev/ttyACM0:921600", "serial", "", 0, "/dev/ttyACM0", 921600),
    ("serial://COM3:57600", "serial", "", 0, "COM3", 57600),
]


@pytest.mark.parametrize(("text", "kind", "host", "port", "device", "baud"), FORMS_PARSED)
def test_each_form_means_what_its_tool_means(text: str, kind: str, host: str, port: int, device: str,
                                             baud: int) -> None:
    c = parse_connection(text)
    assert (c.kind, c.host, c.port, c.device, c.baud) == (kind, host, port, device, baud)
    assert c.text == text


@pytest.mark.parametrize(("text", "canonical"), [
    ("udp://:14540", "udpin:0.0.0.0:14540"), ("tcpout://h:5760", "tcp:h:5760"),
    ("tcp://:5760", "tcpin:0.0.0.0:5760"), ("/dev/ttyUSB0,921600", "serial:/dev/ttyUSB0:921600"),
    ("udpbcast:10.0.0.255:14560", "udpbcast:10.0.0.255:14560")])
def test_canonical_form_reparses_to_the_same_connection(text: str, canonical: str) -> None:
    c = parse_connection(text)
    assert str(c) == canonical
    assert parse_connection(str(c)) == c


def test_pymavlink_device_strings() -> None:
    assert parse_connection("tcpout://10.0.0.1:5760").pymavlink() == "tcp:10.0.0.1:5760"
    assert parse_connection("udp://:14540").pymavlink() == "udpin:0.0.0.0:14540"
    assert parse_connection("serial:///dev/ttyUSB0:57600").pymavlink() == "/dev/ttyUSB0"


@pytest.mark.parametrize(("text", "why"), [
    ("", "empty connection string"),
    ("   ", "empty connection string"),
    ("bogus:1", "unknown connection type 'bogus:'"),
    ("tcpn:5760", "unknown connection type 'tcpn:'"),
    ("http://x:80", "unknown connection type 'http://'"),
    ("y", "not a connection string"),
    ("udpin:nohostport", "expected HOST:PORT"),
    ("udpin:127.0.0.1", "expected HOST:PORT"),
    ("udpout:127.0.0.1:notaport", "port 'notaport' is not a whole number"),
    ("udpin:127.0.0.1:70000", "port 70000 is not in 1..65535"),
    ("udpin:127.0.0.1:0", "port 0 is not in 1..65535"),
    ("udpin:127.0.0.1:", "no port given"),
    ("udpout::14550", "no host to send to"),
    ("udpout://:14550", "no host to send to"),
    ("tcp::5760", "no host to send to or connect to"),
    ("udpbcast::14560", "no host"),
    ("udpin:a b:14550", "'a b' is not an IPv4 address or host name"),
    ("serial:ttyS0", "serial device 'ttyS0' must be a path"),
    ("/dev/ttyUSB0,fast", "baud rate 'fast' is not a positive whole number"),
    ("/dev/ttyUSB0,0", "baud rate '0' is not a positive whole number"),
    ("COMX,57600", "not a connection string"),
])
def test_bad_strings_name_the_string_the_problem_and_the_forms(text: str, why: str) -> None:
    with pytest.raises(LinkError) as info:
        parse_connection(text)
    err = info.value
    assert err.connection == text
    assert why in err.reason
    for _meaning, forms in FORMS:
        for form in forms:
            assert form in err.reason


def test_open_link_reports_a_bad_string_before_opening_anything() -> None:
    with pytest.raises(LinkError, match="accepted forms are"):
        open_link("udp:/14540")


def test_docs_table_lists_every_form() -> None:
    text = DOCS.read_text(encoding="utf-8")
    section = text[text.index("## Connection strings"):]
    section = section[:section.index("\n## ", 1)]
    for _meaning, forms in FORMS:
        for form in forms:
            assert f"`{form}`" in section, form


# -- real links on loopback -----------------------------------------------------------------------

def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _receive(ch: Channel, timeout_s: float = 3.0) -> list[object]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = ch.receive()
        if got:
            return got
        time.sleep(0.01)
    return []


@contextlib.contextmanager
def _links(*conns: str | Connection) -> Iterator[list[Link]]:
    opened: list[Link] = []
    try:
        for c in conns:
            opened.append(open_link(c))
        yield opened
    finally:
        for link in opened:
            link.close()


def _round_trip(server: Link, client: Link) -> None:
    """The client speaks first (a listening end learns its peer from it); the server answers."""
    tx, rx = Channel(client, 5, 191), Channel(server, 1, 1)
    tx.send(companion_heartbeat(1))
    got = _receive(rx)
    assert got and got[0].get_srcSystem() == 5  # type: ignore[attr-defined]
    rx.send(companion_heartbeat(2))
    back = _receive(tx)
    assert back and back[0].get_srcSystem() == 1 and back[0].custom_mode == 2  # type: ignore[attr-defined]


@pytest.mark.parametrize(("listen", "send"), [
    ("udpin:127.0.0.1:{p}", "udpout:127.0.0.1:{p}"),  # pymavlink
    ("udpin://127.0.0.1:{p}", "udpout://127.0.0.1:{p}"),  # MAVSDK
    ("udp://:{p}", "udp://127.0.0.1:{p}"),  # MAVSDK's older form, both directions
    ("udp:127.0.0.1:{p}", "udpout:localhost:{p}"),  # pymavlink's udp: listens
])
def test_udp_listen_and_send_talk_over_loopback(listen: str, send: str) -> None:
    port = _free_port(socket.SOCK_DGRAM)
    with _links(listen.format(p=port), send.format(p=port)) as (server, client):
        _round_trip(server, client)


def test_a_udp_listener_replies_to_the_last_sender_only() -> None:
    """Datagrams from 200 source ports: the link's packets go to the last sender alone, not to
    all 200 (pymavlink's own udpin would send every packet to each of them)."""
    port = _free_port(socket.SOCK_DGRAM)
    senders = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(200)]
    try:
        with _links(f"udpin:127.0.0.1:{port}") as (server,):
            for s in senders:
                s.sendto(b"\x00junk", ("127.0.0.1", port))
            deadline = time.monotonic() + 3.0
            while sum(len(c) for c in server.read()) < 1 and time.monotonic() < deadline:
                time.sleep(0.01)
            while time.monotonic() < deadline and server.read():
                time.sleep(0.01)
            rx = Channel(server, 1, 1)
            rx.send(companion_heartbeat(2))
            last = senders[-1]
            last.settimeout(2.0)
            assert last.recv(65535)  # the last sender hears the reply
            for s in senders[:-1]:
                s.setblocking(False)
                with pytest.raises(BlockingIOError):
                    s.recv(65535)
    finally:
        for s in senders:
            s.close()


@pytest.mark.parametrize(("listen", "connect"), [
    ("tcpin:127.0.0.1:{p}", "tcp:127.0.0.1:{p}"),  # pymavlink
    ("tcpin://127.0.0.1:{p}", "tcpout://127.0.0.1:{p}"),  # MAVSDK
    ("tcp://:{p}", "tcpout:127.0.0.1:{p}"),  # MAVSDK server, MAVProxy client
])
def test_tcp_server_and_client_talk_over_loopback(listen: str, connect: str) -> None:
    port = _free_port(socket.SOCK_STREAM)
    with _links(listen.format(p=port), connect.format(p=port)) as (server, client):  # server first
        _round_trip(server, client)


def test_tcp_server_takes_the_next_client_after_one_hangs_up() -> None:
    port = _free_port(socket.SOCK_STREAM)
    with _links(f"tcpin:127.0.0.1:{port}") as (server,):
        with _links(f"tcp:127.0.0.1:{port}") as (first,):
            _round_trip(server, first)
        first_fd = server.fileno()
        deadline = time.monotonic() + 3.0
        while server.fileno() == first_fd and time.monotonic() < deadline:
            assert server.read() == []  # the hang-up reads as nothing, then the socket is let go
            time.sleep(0.01)
        assert server.fileno() != first_fd  # back to the listening socket, not spinning on a dead one
        with _links(f"tcp:127.0.0.1:{port}") as (second,):
            _round_trip(server, second)


def test_tcp_client_without_a_server_is_a_link_error() -> None:
    port = _free_port(socket.SOCK_STREAM)  # nothing listens there now
    with pytest.raises(LinkError) as info:
        open_link(f"tcpout://127.0.0.1:{port}")
    assert info.value.connection == f"tcpout://127.0.0.1:{port}"


def test_serial_link_over_a_pseudo_terminal() -> None:
    pytest.importorskip("serial")
    import tty

    master, slave = os.openpty()
    tty.setraw(master)
    try:
        with _links(f"{os.ttyname(slave)},115200") as (link,):
            ch = Channel(link, 1, 191)
            ch.send(companion_heartbeat(3))
            os.set_blocking(master, False)
            deadline = time.monotonic() + 3.0
            data = b""
            while len(data) < 21 and time.monotonic() < deadline:  # a MAVLink 2 HEARTBEAT: 21 bytes
                with contextlib.suppress(BlockingIOError):
                    data += os.read(master, 64)
                time.sleep(0.01)
            got = Channel(link, 9, 1).parse(data)
            assert got and got[0].get_srcSystem() == 1 and got[0].custom_mode == 3
            os.write(master, Channel(link, 7, 1).pack(companion_heartbeat(4)))
            back = _receive(Channel(link, 1, 191))
            assert back and back[0].get_srcSystem() == 7  # type: ignore[attr-defined]
    finally:
        os.close(master)
        os.close(slave)
