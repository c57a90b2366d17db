"""The vehicle host over real loopback sockets: UDP per vehicle, ArduPilot's serial0 on TCP, the
port conventions, lock-step and wall-clock running."""

from __future__ import annotations

import select
import socket
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from fcs_companion.errors import ParameterError
from fcs_companion.geodesy import LocalFrame
from sitl_harness.emulator import PORT_SCHEMES, ManualClock, SpawnState, VehicleConfig, VehicleHost

FRAME = LocalFrame(47.397742, 8.545594, 488.0)
DT = 0.1
ACCEPTED = mavlink2.MAV_RESULT_ACCEPTED


def test_host_over_loopback_sockets() -> None:
    clock = ManualClock()
    base = 25740
    listeners = []
    try:
        for k in range(2):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", base + k))
            s.settimeout(2.0)
            listeners.append(s)
        spawns = [SpawnState(pos_ne_m=(0.0, 3.0 * k)) for k in range(2)]
        with VehicleHost.create(2, "ardupilot", frame=FRAME, spawns=spawns, clock=clock, base_port=base,
                                gcs_port=None) as host:
            assert [e.sysid for e in host.endpoints] == [1, 2]
            assert [e.api for e in host.endpoints] == [("127.0.0.1", base), ("127.0.0.1", base + 1)]
            clock.advance(DT)
            host.step(DT)
            parser = mavlink2.MAVLink(None)
            for k, s in enumerate(listeners):
                data, addr = s.recvfrom(65535)
                msg = (parser.parse_buffer(data) or [])[0]
                assert msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == k + 1
                assert addr == host.endpoints[k].bound
            # Reply to vehicle 2's source address, as a udpin client does.
            gcs = mavlink2.MAVLink(None, 245, 190)
            listeners[1].sendto(bytes(gcs.command_long_encode(2, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(gcs)),
                                host.endpoints[1].bound)
            listeners[1].sendto(b"garbage", host.endpoints[1].bound)
            readable, _, _ = select.select([host.sockets()[1]], [], [], 2.0)
            assert readable
            assert host.pump() == 2
            assert host.vehicles[1].armed and not host.vehicles[0].armed
            assert host.vehicles[1].stats.bad_packets == 1
            acks = []
            while True:
                data, _ = listeners[1].recvfrom(65535)
                acks += [m for m in parser.parse_buffer(data) or [] if m.get_type() == "COMMAND_ACK"]
                if acks:
                    break
            assert acks[0].result == ACCEPTED
            states = host.states()
            assert states[1].armed and states[1].pos_ne_m.tolist() == [0.0, 3.0]
    finally:
        for s in listeners:
            s.close()


def test_a_frozen_vehicle_publishes_but_does_not_move() -> None:
    clock = ManualClock()
    spawns = [SpawnState(vel_ne_mps=(2.0, 0.0), alt_m=10.0, airborne=True) for _ in range(2)]
    base = 25770
    listeners = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
    try:
        for k, s in enumerate(listeners):
            s.bind(("127.0.0.1", base + k))
            s.settimeout(2.0)
        with VehicleHost.create(2, "px4", frame=FRAME, spawns=spawns, clock=clock, base_port=base,
                                gcs_port=None) as host:
            clock.advance(DT)
            host.step(DT, frozen=[True, False])
            frozen, moving = host.states()
            assert frozen.pos_ne_m.tolist() == [0.0, 0.0] and moving.pos_ne_m[0] > 0.0
            for s in listeners:  # both sent their telemetry
                msgs = mavlink2.MAVLink(None).parse_buffer(s.recv(65535)) or []
                assert msgs and msgs[0].get_type() == "HEARTBEAT"
            assert frozen.time_s == moving.time_s == clock()
    finally:
        for s in listeners:
            s.close()


def test_host_runs_on_the_wall_clock_and_stops() -> None:
    """run() and run_async() tick at rate_hz without busy waiting and end when told to."""
    import asyncio
    import threading
    import time

    base = 25750
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as listener:
        listener.bind(("127.0.0.1", base))
        listener.settimeout(0.0)
        with VehicleHost.create(1, "px4", frame=FRAME, base_port=base, gcs_port=None,
                                config=VehicleConfig(rate_hz=20.0)) as host:
            t0 = time.process_time()
            start = time.monotonic()
            host.run(threading.Event(), duration_s=0.5)
            assert 0.45 < time.monotonic() - start < 1.5
            assert time.process_time() - t0 < 0.4  # asleep most of the time

            async def _async_run() -> None:
                stop = asyncio.Event()
                asyncio.get_running_loop().call_later(0.3, stop.set)
                await asyncio.wait_for(host.run_async(stop), 5.0)

            asyncio.run(_async_run())
        parser = mavlink2.MAVLink(None)
        gpi = 0
        while True:
            try:
                data = listener.recv(65535)
            except BlockingIOError:
                break
            gpi += sum(m.get_type() == "GLOBAL_POSITION_INT" for m in parser.parse_buffer(data) or [])
        assert 10 <= gpi <= 20  # 20 Hz for 0.5 s + 0.3 s, give or take a tick


def _read_until(sock: socket.socket, parser: Any, mtype: str, timeout: float = 3.0,
                pump: Any = None) -> Any:
    """Read the TCP stream (pumping the host in between, if given) until a ``mtype`` arrives."""
    import time

    deadline = time.monotonic() + timeout
    sock.settimeout(0.05)
    while time.monotonic() < deadline:
        if pump is not None:
            pump()
        try:
            data = sock.recv(65535)
        except TimeoutError:
            continue
        assert data, "the vehicle closed the connection"
        for m in parser.parse_buffer(data) or []:
            if m.get_type() == mtype:
                return m
    raise AssertionError(f"no {mtype} within {timeout} s")


def test_port_schemes_are_the_autopilots_sitl_conventions() -> None:
    px4, apm = PORT_SCHEMES["px4"], PORT_SCHEMES["ardupilot"]
    assert (px4.api, px4.gcs, px4.gcs_step, px4.serial0) == (14540, 14550, 0, None)
    assert (apm.api, apm.gcs, apm.gcs_step, apm.serial0) == (None, 14550, 10, 5760)


def test_serial0_serves_a_tcp_stream_in_lock_step() -> None:
    """Vehicle k listens on TCP SERIAL0+10k, sends its stream to every client, parses a packet split
    across reads, and sends UDP to GCS+10k; a client that leaves is forgotten."""
    clock = ManualClock()
    serial0, gcs_port = 25860, 25650
    gcs = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
    clients: list[socket.socket] = []
    try:
        for k, g in enumerate(gcs):
            g.bind(("127.0.0.1", gcs_port + 10 * k))
            g.settimeout(2.0)
        with VehicleHost.create(2, "ardupilot", frame=FRAME, clock=clock, base_port=None, gcs_port=gcs_port,
                                gcs_port_step=10, serial0_port=serial0) as host:
            assert [e.serial0 for e in host.endpoints] == [("127.0.0.1", serial0),
                                                           ("127.0.0.1", serial0 + 10)]
            assert [e.api for e in host.endpoints] == [None, None]
            assert [e.gcs for e in host.endpoints] == [("127.0.0.1", gcs_port), ("127.0.0.1", gcs_port + 10)]

            def tick() -> None:
                host.pump()
                clock.advance(DT)
                host.step(DT)

            clients = [socket.create_connection(("127.0.0.1", serial0 + 10 * k), timeout=2) for k in range(2)]
            parsers = [mavlink2.MAVLink(None) for _ in clients]
            for k, c in enumerate(clients):
                hb = _read_until(c, parsers[k], "HEARTBEAT", pump=tick)
                assert hb.get_srcSystem() == k + 1 and hb.autopilot == 3  # MAV_AUTOPILOT_ARDUPILOTMEGA
            for k, g in enumerate(gcs):  # the UDP output goes on beside the TCP stream
                msg = (mavlink2.MAVLink(None).parse_buffer(g.recv(65535)) or [])[0]
                assert msg.get_srcSystem() == k + 1
            gcs_mav = mavlink2.MAVLink(None, 245, 190)
            arm = bytes(gcs_mav.command_long_encode(2, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(gcs_mav))
            clients[1].sendall(b"\x00garbage" + arm[:7])
            tick()
            assert not host.vehicles[1].armed  # half a packet: waiting for the rest
            clients[1].sendall(arm[7:])
            ack = _read_until(clients[1], parsers[1], "COMMAND_ACK", pump=tick)
            assert ack.command == 400 and ack.result == ACCEPTED
            assert host.vehicles[1].armed and not host.vehicles[0].armed
            clients[1].close()
            for _ in range(3):
                tick()
            again = socket.create_connection(("127.0.0.1", serial0 + 10), timeout=2)
            clients.append(again)
            assert _read_until(again, mavlink2.MAVLink(None), "HEARTBEAT", pump=tick).get_srcSystem() == 2
    finally:
        for sock in gcs + clients:
            sock.close()


def test_serial0_ports_must_fit() -> None:
    with pytest.raises(ParameterError, match="serial0_port"):
        VehicleHost.create(3, "ardupilot", frame=FRAME, base_port=None, gcs_port=None, serial0_port=65520)
    with pytest.raises(ParameterError, match="gcs_port"):
        VehicleHost.create(3, "ardupilot", frame=FRAME, base_port=None, gcs_port=65530, gcs_port_step=10)


@pytest.mark.parametrize("loop", ["run", "run_async"])
def test_serial0_on_the_wall_clock(loop: str) -> None:
    """run() and run_async() watch the TCP server and every client, also one that comes after
    another has left."""
    import asyncio
    import threading

    port = 25880 if loop == "run" else 25890
    gcs_mav = mavlink2.MAVLink(None, 245, 190)

    def session(command: int) -> tuple[Any, Any]:
        with socket.create_connection(("127.0.0.1", port), timeout=2) as c:
            parser = mavlink2.MAVLink(None)
            hb = _read_until(c, parser, "HEARTBEAT")
            c.sendall(bytes(gcs_mav.command_long_encode(1, 1, command, 0, 1, 0, 0, 0, 0, 0, 0).pack(gcs_mav)))
            return hb, _read_until(c, parser, "COMMAND_ACK")

    with VehicleHost.create(1, "ardupilot", frame=FRAME, base_port=None, gcs_port=None,
                            serial0_port=port) as host:
        if loop == "run":
            stop = threading.Event()
            thread = threading.Thread(target=host.run, args=(stop,), daemon=True)
            thread.start()
            try:
                results = [session(400), session(400)]
            finally:
                stop.set()
                thread.join(timeout=5)
        else:
            async def main() -> list[tuple[Any, Any]]:
                stop = asyncio.Event()
                task = asyncio.create_task(host.run_async(stop))
                try:
                    return [await asyncio.to_thread(session, 400), await asyncio.to_thread(session, 400)]
                finally:
                    stop.set()
                    await asyncio.wait_for(task, 5.0)

            results = asyncio.run(main())
    for hb, ack in results:
        assert hb.get_srcSystem() == 1 and ack.command == 400 and ack.result == ACCEPTED
