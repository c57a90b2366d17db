"""Many emulated vehicles in one process, each on its own sockets on 127.0.0.1.

:class:`VehicleHost` runs vehicles like PX4's multi-vehicle SITL: vehicle ``k`` (0-based) has sysid
``k + 1`` by default and talks from its own UDP socket to ``127.0.0.1:base_port + k`` (the offboard API
port, where a companion or MAVSDK listens with ``udpin``) and to ``127.0.0.1:gcs_port`` (the ground
station). Like ArduPilot's SITL, a vehicle can also serve its serial0 on TCP ``serial0_port + 10·k``
(a companion connects with ``tcp:``; :mod:`sitl_harness.emulator.serial0`); :data:`PORT_SCHEMES` holds
both autopilots' conventions. The host runs on the wall clock (:meth:`VehicleHost.run`,
:meth:`VehicleHost.run_async`) or is stepped from outside in lock-step (:meth:`VehicleHost.pump` then
:meth:`VehicleHost.step`).
"""

from __future__ import annotations

import asyncio
import selectors
import socket
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from fcs_companion.errors import ParameterError
from fcs_companion.geodesy import LocalFrame
from sitl_harness.emulator.personalities import Personality, personality_by_name
from sitl_harness.emulator.serial0 import LOOPBACK, MAX_DATAGRAM_BYTES, MAX_DATAGRAMS_PER_PUMP, Serial0
from sitl_harness.emulator.state import Clock, SpawnState, VehicleConfig, VehicleState
from sitl_harness.emulator.vehicle import EmulatedVehicle

__all__ = ["PORT_SCHEMES", "SERIAL0_STEP", "Endpoint", "PortScheme", "VehicleHost"]

@dataclass(frozen=True, slots=True)
class PortScheme:
    """The ports of hosted vehicle k (0-based), after one autopilot's SITL conventions.

    Attributes:
        api: UDP offboard API port of vehicle 0; vehicle k sends to ``api + k`` (a companion listens
            there with ``udpin``), or None for no such output.
        gcs: UDP ground-station port of vehicle 0, or None.
        gcs_step: vehicle k sends to ``gcs + gcs_step * k`` (0: all send to one ground station).
        serial0: TCP port of vehicle 0's serial0 server; vehicle k listens on
            ``serial0 + SERIAL0_STEP * k`` (a companion connects with ``tcp:``), or None.
    """

    api: int | None
    gcs: int | None
    gcs_step: int
    serial0: int | None


SERIAL0_STEP = 10
"""ArduPilot SITL's instance offset: instance I serves serial0 on TCP 5760 + 10·I."""

PORT_SCHEMES = {
    # PX4 multi-vehicle SITL: offboard API on UDP 14540 + k, one ground station on UDP 14550.
    "px4": PortScheme(api=14540, gcs=14550, gcs_step=0, serial0=None),
    # ArduPilot SITL: serial0 on TCP 5760 + 10·I, and sim_vehicle.py's MAVProxy output to
    # UDP 14550 + 10·I.
    "ardupilot": PortScheme(api=None, gcs=14550, gcs_step=10, serial0=5760),
}
"""The port conventions ``fcs-sitl vehicles --ports`` offers."""


@dataclass(frozen=True, slots=True)
class Endpoint:
    """Where one hosted vehicle sends and receives.

    Attributes:
        sysid: the vehicle's MAVLink system id.
        bound: the vehicle's own UDP socket address (clients reply here).
        api: the offboard API address it sends to (a companion listens there with udpin), or None.
        gcs: the ground-station address it also sends to, or None.
        serial0: the address of its TCP serial0 server (a companion connects with tcp:), or None.
    """

    sysid: int
    bound: tuple[str, int]
    api: tuple[str, int] | None
    gcs: tuple[str, int] | None
    serial0: tuple[str, int] | None = None



@dataclass
class _Slot:
    vehicle: EmulatedVehicle
    sock: socket.socket
    endpoint: Endpoint
    index: int
    send_errors: int = 0
    sent: int = 0
    destinations: list[tuple[str, int]] = field(default_factory=list)
    serial0: Serial0 | None = None
    blocked: bool = False
    """The link is cut (a fault): what comes in is read and dropped, what goes out is dropped."""
    blocked_datagrams: int = 0


class VehicleHost:
    """Many emulated vehicles in one process, each on its own UDP socket on 127.0.0.1.

    Args:
        vehicles: the vehicles, in port order: vehicle ``k`` sends to ``base_port + k``.
        base_port: first offboard API port (PX4 SITL: 14540), or None for no offboard API output.
        gcs_port: ground-station port (14550), or None.
        gcs_port_step: vehicle ``k`` sends to ``gcs_port + gcs_port_step * k`` (0: one ground
            station for all; ArduPilot SITL: 10).
        serial0_port: vehicle ``k`` also serves its MAVLink stream on TCP
            ``serial0_port + 10 * k`` (ArduPilot SITL: 5760), or None.
        rate_hz: tick rate of :meth:`run` / :meth:`run_async` [Hz].
        clock: wall-clock time source for :meth:`run` (the vehicles keep their own).
        tap: called with (vehicle index, outgoing?, datagram) for every datagram a
            vehicle receives or sends (telemetry logs).

    Lock-step use (the swarm orchestrator)::

        clock = ManualClock()
        host = VehicleHost.create(n, "px4", frame=frame, clock=clock, seed=seed)
        while running:
            host.pump()          # every datagram that has arrived, without blocking
            clock.advance(dt)
            host.step(dt)        # physics of every vehicle + its due telemetry, sent at once
            states = host.states()
    """

    def __init__(self, vehicles: Sequence[EmulatedVehicle], *, base_port: int | None = 14540,
                 gcs_port: int | None = 14550, gcs_port_step: int = 0, serial0_port: int | None = None,
                 rate_hz: float = 10.0, clock: Clock = time.monotonic,
                 tap: Callable[[int, bool, bytes], None] | None = None) -> None:
        self._tap = tap
        if not vehicles:
            raise ParameterError("vehicles", len(vehicles), "at least one")
        _check_ports("base_port", base_port, 1, len(vehicles))
        _check_ports("gcs_port", gcs_port, gcs_port_step, len(vehicles))
        _check_ports("serial0_port", serial0_port, SERIAL0_STEP, len(vehicles))
        if not 0 < rate_hz <= 100:
            raise ParameterError("rate_hz", rate_hz, "0 < rate <= 100")
        self.rate_hz = float(rate_hz)
        self._clock = clock
        self._slots: list[_Slot] = []
        self._socket_changes = 0  # bumped when a TCP client comes or goes (the wall-clock loops re-watch)
        try:
            for k, vehicle in enumerate(vehicles):
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                sock.setblocking(False)
                slot = _Slot(vehicle, sock, Endpoint(vehicle.sysid, (LOOPBACK, 0), None, None), k)
                self._slots.append(slot)
                sock.bind((LOOPBACK, 0))
                api = (LOOPBACK, base_port + k) if base_port else None
                gcs = (LOOPBACK, gcs_port + gcs_port_step * k) if gcs_port else None
                if serial0_port:
                    slot.serial0 = Serial0(serial0_port + SERIAL0_STEP * k)
                bound = sock.getsockname()
                slot.endpoint = Endpoint(vehicle.sysid, (bound[0], int(bound[1])), api, gcs,
                                         slot.serial0.address if slot.serial0 else None)
                slot.destinations = [a for a in (api, gcs) if a is not None]
        except OSError:
            self.close()
            raise

    @classmethod
    def create(cls, count: int, personality: str | Personality, *, frame: LocalFrame,
               config: VehicleConfig | None = None, spawns: Sequence[SpawnState] | None = None,
               sysids: Sequence[int] | None = None, seed: int = 0, clock: Clock = time.monotonic,
               base_port: int | None = 14540, gcs_port: int | None = 14550, gcs_port_step: int = 0,
               serial0_port: int | None = None,
               tap: Callable[[int, bool, bytes], None] | None = None) -> VehicleHost:
        """``count`` vehicles of one personality, sysids 1..count unless given, seeded from ``seed``."""
        if count < 1:
            raise ParameterError("count", count, ">= 1")
        sysids = list(sysids) if sysids is not None else list(range(1, count + 1))
        spawns = list(spawns) if spawns is not None else [SpawnState() for _ in range(count)]
        if len(sysids) != count or len(spawns) != count or len(set(sysids)) != count:
            raise ParameterError("sysids/spawns", (len(sysids), len(spawns)), f"{count} distinct entries")
        cfg = config or VehicleConfig()
        seeds = np.random.SeedSequence(seed).spawn(count)
        vehicles = [
            EmulatedVehicle(sysid,
                            personality_by_name(personality) if isinstance(personality, str) else personality,
                            frame, config=cfg, spawn=spawn, rng=np.random.default_rng(ss), clock=clock)
            for sysid, spawn, ss in zip(sysids, spawns, seeds, strict=True)
        ]
        return cls(vehicles, base_port=base_port, gcs_port=gcs_port, gcs_port_step=gcs_port_step,
                   serial0_port=serial0_port, rate_hz=cfg.rate_hz, clock=clock, tap=tap)

    # ------------------------------------------------------------------ access
    @property
    def vehicles(self) -> list[EmulatedVehicle]:
        """The hosted vehicles, in port order."""
        return [s.vehicle for s in self._slots]

    @property
    def endpoints(self) -> list[Endpoint]:
        """Each vehicle's addresses, in port order."""
        return [s.endpoint for s in self._slots]

    def states(self) -> list[VehicleState]:
        """True states of all vehicles, in port order."""
        return [s.vehicle.state() for s in self._slots]

    def sockets(self) -> list[socket.socket]:
        """The vehicles' UDP sockets (non-blocking), for an outside selector or event loop."""
        return [s.sock for s in self._slots]

    def block_link(self, index: int, blocked: bool) -> None:
        """Cut (or restore) vehicle ``index``'s links, as a broken cable or radio would: while cut,
        datagrams and serial0 bytes in are read and dropped and nothing goes out (all counted in
        :meth:`blocked_datagrams`); the vehicle itself goes on flying."""
        self._slots[index].blocked = blocked

    def blocked_datagrams(self, index: int) -> int:
        """Datagrams, serial0 chunks and packets vehicle ``index`` lost to a cut link."""
        return self._slots[index].blocked_datagrams

    def _readable(self) -> dict[socket.socket, int]:
        """Every socket to watch for input (UDP, TCP servers and their clients) -> vehicle index."""
        out = {slot.sock: slot.index for slot in self._slots}
        for slot in self._slots:
            if slot.serial0 is not None:
                out.update(dict.fromkeys(slot.serial0.sockets(), slot.index))
        return out

    def _rewatch(self, watched: dict[socket.socket, int], watch: Callable[[int, int], object],
                 unwatch: Callable[[int], object]) -> None:
        """Bring ``watched`` (socket -> its descriptor when watched) up to :meth:`_readable`.

        Sockets are unwatched by the descriptor they were watched with: a closed socket no longer
        knows its own, and its number may already belong to a new client.
        """
        want = self._readable()
        for sock in [s for s in watched if s not in want]:
            unwatch(watched.pop(sock))
        for sock, index in want.items():
            if sock not in watched:
                watched[sock] = sock.fileno()
                watch(watched[sock], index)

    # ------------------------------------------------------------------ I/O
    def pump(self) -> int:
        """Read every datagram waiting on every socket, act on it, send the replies; never blocks.

        Returns the number of datagrams read.
        """
        return sum(self.pump_vehicle(k) for k in range(len(self._slots)))

    def pump_vehicle(self, index: int) -> int:
        """:meth:`pump` for one vehicle (by port order)."""
        slot = self._slots[index]
        count = 0
        while count < MAX_DATAGRAMS_PER_PUMP:
            try:
                data, addr = slot.sock.recvfrom(MAX_DATAGRAM_BYTES)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ICMP port unreachable surfacing on Linux
                continue
            count += 1
            if addr[0] != LOOPBACK:
                continue
            if slot.blocked:
                slot.blocked_datagrams += 1
                continue
            if self._tap is not None:
                self._tap(index, False, data)
            slot.vehicle.handle_datagram(data)
        if slot.serial0 is not None:
            count += self._pump_serial0(slot, slot.serial0)
        self._flush(slot)
        return count

    def _pump_serial0(self, slot: _Slot, serial0: Serial0) -> int:
        changed = serial0.accept()
        chunks, gone = serial0.read()
        if changed or gone:
            self._socket_changes += 1
        if slot.blocked:
            slot.blocked_datagrams += len(chunks)
            return len(chunks)
        for client, data in chunks:
            if self._tap is not None:
                self._tap(slot.index, False, data)
            slot.vehicle.handle_stream(client.parser, data)
        return len(chunks)

    def step(self, dt_s: float, frozen: Sequence[bool] | None = None) -> None:
        """Advance every vehicle by ``dt_s`` and send what they queued.

        ``frozen[k]``: vehicle k only publishes its telemetry and does not move
        (a vehicle that has not joined the mission yet).
        """
        for slot in self._slots:
            if frozen is not None and frozen[slot.index]:
                slot.vehicle.publish(dt_s)
            else:
                slot.vehicle.step(dt_s)
            self._flush(slot)

    def flush(self) -> None:
        """Send every vehicle's queued packets."""
        for slot in self._slots:
            self._flush(slot)

    def _flush(self, slot: _Slot) -> None:
        packets = slot.vehicle.drain_outbox()
        if slot.blocked:
            slot.blocked_datagrams += len(packets)
            return
        for packet in packets:
            if self._tap is not None:
                self._tap(slot.index, True, packet)
            for dest in slot.destinations:
                try:
                    slot.sock.sendto(packet, dest)
                    slot.sent += 1
                except OSError:
                    slot.send_errors += 1
            if slot.serial0 is not None and slot.serial0.clients and slot.serial0.write(packet):
                self._socket_changes += 1

    # ------------------------------------------------------------------ wall clock
    def run(self, stop: threading.Event | None = None, duration_s: float | None = None) -> None:
        """Run on the wall clock at ``rate_hz`` until ``stop`` is set or ``duration_s`` has passed.

        One selector over all sockets; it sleeps until the next tick or the next datagram.
        """
        dt = 1.0 / self.rate_hz
        stop = stop or threading.Event()
        start = self._clock()
        next_tick = start
        watched: dict[socket.socket, int] = {}
        seen = -1
        with selectors.DefaultSelector() as sel:
            while not stop.is_set():
                if seen != self._socket_changes:
                    seen = self._socket_changes
                    self._rewatch(watched, lambda fd, k: sel.register(fd, selectors.EVENT_READ, k),
                                  sel.unregister)
                now = self._clock()
                if duration_s is not None and now - start >= duration_s:
                    break
                if now >= next_tick:
                    self.pump()
                    self.step(dt)
                    next_tick += dt
                    if next_tick < now - 5 * dt:  # stalled (debugger, suspended): resynchronise
                        next_tick = now + dt
                    continue
                for key, _ in sel.select(timeout=min(next_tick - now, dt)):
                    self.pump_vehicle(int(key.data))

    async def run_async(self, stop: asyncio.Event | None = None) -> None:
        """:meth:`run` on an asyncio loop: readers on the sockets, a tick every 1/rate_hz s."""
        loop = asyncio.get_running_loop()
        dt = 1.0 / self.rate_hz
        watched: dict[socket.socket, int] = {}
        seen = -1

        def rewatch() -> None:  # when a TCP client came or went
            nonlocal seen
            if seen != self._socket_changes:
                seen = self._socket_changes
                self._rewatch(watched, lambda fd, k: loop.add_reader(fd, pump, k), loop.remove_reader)

        def pump(index: int) -> None:
            self.pump_vehicle(index)
            rewatch()

        rewatch()
        try:
            next_tick = self._clock()
            while stop is None or not stop.is_set():
                rewatch()
                now = self._clock()
                if now < next_tick:
                    await asyncio.sleep(next_tick - now)
                    continue
                self.step(dt)
                next_tick += dt
                if next_tick < now - 5 * dt:
                    next_tick = now + dt
        finally:
            for fd in watched.values():
                loop.remove_reader(fd)

    def close(self) -> None:
        """Close every socket (idempotent)."""
        for slot in self._slots:
            slot.sock.close()
            if slot.serial0 is not None:
                slot.serial0.close()

    def __enter__(self) -> VehicleHost:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _check_ports(name: str, first: int | None, step: int, count: int) -> None:
    """``first + step * k`` for k < count must be ports (None: not used)."""
    if first is None:
        return
    last = first + step * (count - 1)
    if not 1 <= first <= 65535 or step < 0 or last > 65535:
        raise ParameterError(name, first, f"a port such that {count} vehicles' ports "
                                          f"({name} + {step}·k) lie in 1..65535")


