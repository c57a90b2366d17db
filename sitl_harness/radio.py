"""The swarm network emulator: the shared swarm link of a SITL swarm.

Each member (one companion daemon) gets its own UDP socket on 127.0.0.1;
whatever a member sends there is delivered to every other member, as a mesh
radio's broadcast would, subject to a range limit, random loss, latency and
jitter (seeded). Everything dropped is counted by reason.

A companion joins with ``--swarm udpout:127.0.0.1:PORT`` (its member port):
the emulator learns the companion's address from its first datagram and
replies there. A restarted companion sends from a new port: after
:meth:`SwarmNetwork.forget` the member's address is learned again from its
next datagram, so the restart rejoins the swarm.

:meth:`SwarmNetwork.partition` splits the radio into groups that do not hear
each other (a fault a harness schedules), until it is called with None;
:meth:`SwarmNetwork.inject` sends an outsider's datagram (a flood, a forger) to a
member's companion from its member socket, as its radio would hand it over.

The emulator never blocks: :meth:`SwarmNetwork.pump` reads what has arrived
and schedules deliveries, :meth:`SwarmNetwork.deliver_due` sends what is due
at the emulator's clock (the lock-step orchestrator's simulated time, or the
wall clock).
"""

from __future__ import annotations

import heapq
import math
import socket
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from fcs_companion.errors import ParameterError

__all__ = ["NetemConfig", "NetemStats", "SwarmNetwork", "mavlink_message_ids"]

LOOPBACK = "127.0.0.1"
_MAX_DATAGRAM = 65535
_MAX_READS_PER_PUMP = 10_000  # one pump is bounded even under a flood


@dataclass(frozen=True, slots=True)
class NetemConfig:
    """How the emulated swarm radio behaves.

    Attributes:
        range_m: datagrams between members farther apart than this are lost
            (None: unlimited).
        loss: probability that a datagram is lost on its way to one receiver.
        latency_s: fixed delivery delay [s].
        jitter_s: extra delay, uniform in [0, jitter_s], drawn per delivery [s].
    """

    range_m: float | None = None
    loss: float = 0.0
    latency_s: float = 0.0
    jitter_s: float = 0.0

    def __post_init__(self) -> None:
        if self.range_m is not None and not (math.isfinite(self.range_m) and self.range_m > 0):
            raise ParameterError("range_m", self.range_m, "a number > 0, or None")
        if not 0.0 <= self.loss <= 1.0:
            raise ParameterError("loss", self.loss, "0..1")
        for name in ("latency_s", "jitter_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value <= 10.0):
                raise ParameterError(name, value, "0..10 s")


@dataclass(slots=True)
class NetemStats:
    """What the emulator saw and did, datagram by datagram (per receiver for deliveries)."""

    received: int = 0
    delivered: int = 0
    dropped_loss: int = 0
    dropped_range: int = 0
    dropped_unknown_receiver: int = 0
    """The receiver had not sent anything yet, so its address was unknown."""
    dropped_foreign: int = 0
    """Arrived from somewhere other than the member's learned address or loopback."""
    dropped_silent: int = 0
    """Sent by a member that is not on the air (a vehicle that has not joined yet)."""
    dropped_partition: int = 0
    """Sender and receiver were in different groups of a partition."""
    forgotten: int = 0
    """Member addresses forgotten (a restarted companion, learned again from its next datagram)."""
    injected: int = 0
    """Datagrams from outside the swarm (a fault's attacker) sent to a member."""
    injected_bytes: int = 0
    dropped_inject_unknown: int = 0
    """An attacker's datagram for a member whose address was not known yet."""
    send_errors: int = 0

    def as_dict(self) -> dict[str, int]:
        """The counters by name."""
        return {name: getattr(self, name) for name in self.__slots__}


def mavlink_message_ids(datagram: bytes) -> list[int]:
    """Message ids of the MAVLink 2 packets in a datagram (header walk, no CRC check).

    Stops at the first byte that is not a MAVLink 2 start marker.
    """
    ids = []
    pos = 0
    while pos + 12 <= len(datagram) and datagram[pos] == 0xFD:
        length = datagram[pos + 1]
        signed = datagram[pos + 2] & 0x01
        ids.append(int.from_bytes(datagram[pos + 7:pos + 10], "little"))
        pos += 12 + length + (13 if signed else 0)
    return ids


@dataclass(order=True)
class _Pending:
    due_s: float
    seq: int
    receiver: int = field(compare=False)
    data: bytes = field(compare=False)
    sender: int = field(compare=False, default=-1)


class SwarmNetwork:
    """A broadcast medium between ``n_members`` members on loopback UDP.

    Args:
        n_members: number of members (companions).
        config: range, loss, latency, jitter.
        rng: the random generator for loss and jitter (seed it for reproducible runs).
        clock: the emulator's time [s] (simulated in lock-step).
        position_of: member index -> (north, east) [m], for the range limit.
        on_receive: called with (member, datagram) for every datagram a
            member sends (the lock-step orchestrator counts relays with it).
        on_air: member index -> whether it transmits at all (default: everyone).
    """

    def __init__(self, n_members: int, config: NetemConfig, rng: np.random.Generator,
                 clock: Callable[[], float],
                 position_of: Callable[[int], tuple[float, float]] | None = None,
                 on_receive: Callable[[int, bytes], None] | None = None,
                 on_air: Callable[[int], bool] | None = None) -> None:
        if n_members < 1:
            raise ParameterError("n_members", n_members, ">= 1")
        if config.range_m is not None and position_of is None:
            raise ParameterError("position_of", None, "a position source when range_m is set")
        self.config = config
        self.stats = NetemStats()
        self._rng = rng
        self._clock = clock
        self._position_of = position_of
        self._on_receive = on_receive
        self._on_air = on_air
        self._socks: list[socket.socket] = []
        self._peer_addr: list[tuple[str, int] | None] = [None] * n_members
        self._queue: list[_Pending] = []
        self._seq = 0
        self._group: list[int] | None = None  # member -> its group while partitioned
        self.delivered_pairs = np.zeros((n_members, n_members), dtype=np.int64)
        """Datagrams delivered, [sender, receiver] (what each member heard from each other one)."""
        try:
            for _ in range(n_members):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                s.setblocking(False)
                s.bind((LOOPBACK, 0))
                self._socks.append(s)
        except OSError:
            self.close()
            raise

    @property
    def ports(self) -> list[int]:
        """Member k's port: its companion connects with ``udpout:127.0.0.1:PORT``."""
        return [int(s.getsockname()[1]) for s in self._socks]

    def sockets(self) -> list[socket.socket]:
        """The member sockets (non-blocking), for an outside selector."""
        return list(self._socks)

    def forget(self, member: int) -> None:
        """Forget ``member``'s address: its companion was restarted and sends from a new port.

        The address is learned again from the member's next datagram; deliveries to it until
        then are dropped as to an unknown receiver.
        """
        if not 0 <= member < len(self._peer_addr):
            raise ParameterError("member", member, f"0..{len(self._peer_addr) - 1}")
        self._peer_addr[member] = None
        self.stats.forgotten += 1

    def partition(self, groups: list[int] | None) -> None:
        """Split the radio: ``groups[k]`` is member k's group, and only members of one group hear
        each other (datagrams already queued are still delivered). None heals the split."""
        if groups is not None and len(groups) != len(self._peer_addr):
            raise ParameterError("groups", len(groups), f"one group per member ({len(self._peer_addr)})")
        self._group = None if groups is None else list(groups)

    def inject(self, member: int, data: bytes) -> bool:
        """Send ``data`` to ``member``'s companion from its member socket, as a transmitter in range
        of its radio would be heard (a fault's flood or forger); True if it was sent."""
        addr = self._peer_addr[member]
        if addr is None:
            self.stats.dropped_inject_unknown += 1
            return False
        try:
            self._socks[member].sendto(data, addr)
        except OSError:  # a full socket buffer on the way: the datagram is lost, as over the air
            self.stats.send_errors += 1
            return False
        self.stats.injected += 1
        self.stats.injected_bytes += len(data)
        return True

    def pump(self) -> int:
        """Read every datagram waiting on every member socket and schedule its deliveries.

        Members are read in index order, so a lock-step run sees the same
        order every time. Returns the number of datagrams read.
        """
        count = 0
        for k, s in enumerate(self._socks):
            while count < _MAX_READS_PER_PUMP:
                try:
                    data, addr = s.recvfrom(_MAX_DATAGRAM)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:  # ICMP errors surface here on Linux: nothing to read
                    continue
                count += 1
                if addr[0] != LOOPBACK:
                    self.stats.dropped_foreign += 1
                    continue
                known = self._peer_addr[k]
                if known is None:
                    self._peer_addr[k] = (addr[0], int(addr[1]))
                elif known != addr:
                    self.stats.dropped_foreign += 1
                    continue
                self.stats.received += 1
                if self._on_receive is not None:
                    self._on_receive(k, data)
                self._broadcast(k, data)
        return count

    def _in_range(self, a: int, b: int) -> bool:
        if self.config.range_m is None or self._position_of is None:
            return True
        pa, pb = self._position_of(a), self._position_of(b)
        return math.hypot(pa[0] - pb[0], pa[1] - pb[1]) <= self.config.range_m

    def _broadcast(self, sender: int, data: bytes) -> None:
        if self._on_air is not None and not self._on_air(sender):
            self.stats.dropped_silent += 1
            return
        now = self._clock()
        cfg = self.config
        for r in range(len(self._socks)):
            if r == sender:
                continue
            if not self._in_range(sender, r):
                self.stats.dropped_range += 1
                continue
            # Two draws per (datagram, receiver) in range whatever the settings: a run's
            # random stream does not depend on which faults (loss, partition) are switched on.
            u_loss, u_jit = self._rng.uniform(0.0, 1.0, 2)
            if self._group is not None and self._group[r] != self._group[sender]:
                self.stats.dropped_partition += 1
                continue
            if u_loss < cfg.loss:
                self.stats.dropped_loss += 1
                continue
            self._seq += 1
            due = now + cfg.latency_s + u_jit * cfg.jitter_s
            heapq.heappush(self._queue, _Pending(due, self._seq, r, data, sender))

    def next_due_s(self) -> float | None:
        """Time of the next scheduled delivery, or None."""
        return self._queue[0].due_s if self._queue else None

    def deliver_due(self) -> int:
        """Send every delivery due by now (in due order, ties in arrival order)."""
        now = self._clock()
        sent = 0
        while self._queue and self._queue[0].due_s <= now + 1e-12:
            item = heapq.heappop(self._queue)
            addr = self._peer_addr[item.receiver]
            if addr is None:
                self.stats.dropped_unknown_receiver += 1
                continue
            try:
                self._socks[item.receiver].sendto(item.data, addr)
                self.stats.delivered += 1
                self.delivered_pairs[item.sender, item.receiver] += 1
                sent += 1
            except OSError:
                self.stats.send_errors += 1
        return sent

    def close(self) -> None:
        """Close every member socket."""
        for s in self._socks:
            s.close()
        self._socks = []
