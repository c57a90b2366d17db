"""The ``fcs-companion`` processes of a swarm run, and what they need from the orchestrator.

One real daemon per vehicle, started as a subprocess on consecutive free
loopback ports with the run's mission file and a swarm key made for the run,
supervised while the run goes on and always stopped at its end. Each process
is started with a parent-death signal, so none outlives the orchestrator, even
on Ctrl-C or a crash. A companion that exits during the run is recorded
(:class:`CompanionExit`) and the run goes on; one can be killed and started
again on purpose (:meth:`Companions.kill`, :meth:`Companions.restart`).
Every datagram between an emulated autopilot and its companion goes to one
MAVLink telemetry log (.tlog) per vehicle.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import random
import signal
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import yaml

from fcs_companion.errors import FcsError
from fcs_companion.mission import Mission

__all__ = ["CompanionExit", "Companions", "SwarmError", "TlogWriter", "free_port_range", "process_usage",
           "write_companion_mission", "write_swarm_key"]


def process_usage(pid: int) -> tuple[float, float] | None:
    """A running process's CPU time so far (user + system) [s] and peak resident memory (VmHWM) [MB],
    from /proc; None if it is gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    # The command name in parentheses may hold spaces: the fields counted from after its ')'.
    fields = stat[stat.rindex(")") + 2:].split()
    cpu_s = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime
    hwm = next((line.split()[1] for line in status.splitlines() if line.startswith("VmHWM:")), "0")
    return cpu_s, int(hwm) / 1024.0


class SwarmError(FcsError, RuntimeError):
    """The swarm could not be started or flown (companions not up, ports taken, ...)."""


def _die_with_parent() -> None:  # runs in the child between fork and exec
    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def _ephemeral_low() -> int:
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


def free_port_range(n: int) -> int:
    """First port of ``n`` consecutive free UDP ports on 127.0.0.1 (probed by binding).

    Chosen below the kernel's ephemeral range, so the sockets this process and
    its companions bind to port 0 can never take one of them.
    """
    rnd = random.Random()  # ports do not affect results: no need to seed
    high = _ephemeral_low() - n
    for _ in range(200):
        base = rnd.randrange(15000, max(15001, high))
        socks: list[socket.socket] = []
        try:
            for k in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + k))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise SwarmError(f"no {n} consecutive free UDP ports on 127.0.0.1")


def write_swarm_key(path: Path) -> Path:
    """A fresh random MAVLink 2 key in a file only its owner can read (what the companions demand)."""
    with contextlib.suppress(FileNotFoundError):
        path.unlink()  # a key of an earlier run in the same folder, whatever its mode
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(os.urandom(32))
    return path


def write_companion_mission(mission: Mission, folder: Path) -> Path:
    """The mission as the companions load it (after ``--n``), written next to the run's results."""
    path = folder / "mission.yaml"
    folder.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(mission.model_dump(mode="json"), sort_keys=False), encoding="utf-8")
    return path


class TlogWriter:
    """One .tlog per vehicle: every datagram in and out, stamped with a microsecond time (big-endian)."""

    def __init__(self, folder: Path, sysids: list[int], epoch_us: int, clock: Callable[[], float]) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        self.paths = [folder / f"vehicle_{s:03d}.tlog" for s in sysids]
        self._files: list[IO[bytes]] = [p.open("wb") for p in self.paths]
        self._epoch_us = epoch_us
        self._clock = clock

    def __call__(self, index: int, outgoing: bool, data: bytes) -> None:
        stamp = struct.pack(">Q", self._epoch_us + round(self._clock() * 1e6))
        self._files[index].write(stamp + data)

    def close(self) -> None:
        for f in self._files:
            f.close()


@dataclass(frozen=True, slots=True)
class CompanionExit:
    """A companion process that ended while the run went on.

    Attributes:
        row: the vehicle's row (sysid order).
        sysid: the vehicle's sysid.
        returncode: the exit status; negative: killed by that signal.
        killed: the harness killed it (a scheduled fault); False: it exited by itself.
    """

    row: int
    sysid: int
    returncode: int
    killed: bool

    def describe(self) -> str:
        """The exit status in words: ``exit status 1`` or ``killed by SIGKILL``."""
        if self.returncode < 0:
            with contextlib.suppress(ValueError):
                return f"killed by {signal.Signals(-self.returncode).name}"
            return f"killed by signal {-self.returncode}"
        return f"exit status {self.returncode}"


class Companions:
    """The run's ``fcs-companion`` processes, one per vehicle, their logs in ``out/logs``.

    Args:
        out: the run's folder.
        sysids: the vehicles' sysids, in row order.
    """

    def __init__(self, out: Path, sysids: Sequence[int]) -> None:
        self.logs = out / "logs"
        self._out = out
        self._sysids = list(sysids)
        self._procs: list[subprocess.Popen[bytes]] = []
        self._files: list[IO[bytes]] = []
        self._cmds: list[list[str]] = []
        self._reported: list[bool] = []  # the exit of the current process was returned by exits()
        self._killed: list[bool] = []  # the current process was killed on purpose
        self._ended: list[CompanionExit] = []  # killed by a restart, not yet returned by exits()
        # CPU and peak memory of each row's processes that the harness ended (sampled just before).
        self._cpu_ended: list[float] = [0.0] * len(self._sysids)
        self._rss_ended: list[float] = [0.0] * len(self._sysids)

    def start(self, mission_file: Path, seed: int, autopilot_base_port: int,
              swarm_ports: Sequence[int]) -> None:
        """Start one process per vehicle: the ``k``-th talks to its autopilot on
        ``autopilot_base_port + k`` and to the swarm on ``swarm_ports[k]``, lock-step; the swarm link
        is signed with a key made for this run (``out/swarm.key``, mode 0600)."""
        self.logs.mkdir(parents=True, exist_ok=True)
        key_file = write_swarm_key(self._out / "swarm.key")
        for k, sysid in enumerate(self._sysids):
            self._cmds.append([
                sys.executable, "-m", "fcs_companion.mavlink.cli", "--mission", str(mission_file),
                "--sysid", str(sysid), "--autopilot", f"udpin:127.0.0.1:{autopilot_base_port + k}",
                "--swarm", f"udpout:127.0.0.1:{swarm_ports[k]}", "--seed", str(seed),
                "--signing-key", str(key_file), "--lockstep", "--log-format", "json"])
            log_file = self.logs / f"companion_{sysid:03d}.log"
            log_file.write_bytes(b"")
            # Appending: a restarted process and this one write at the end of what is there.
            self._files.append(log_file.open("ab"))
            self._procs.append(self._spawn(k))
            self._reported.append(False)
            self._killed.append(False)

    def _spawn(self, k: int) -> subprocess.Popen[bytes]:
        f = self._files[k]
        return subprocess.Popen(self._cmds[k], stdin=subprocess.DEVNULL, stdout=f, stderr=subprocess.STDOUT,
                                preexec_fn=_die_with_parent)

    def alive(self, k: int) -> bool:
        """Whether row ``k``'s companion process is running."""
        return self._procs[k].poll() is None

    def kill(self, k: int) -> bool:
        """SIGKILL row ``k``'s companion and reap it; False if it was not running."""
        p = self._procs[k]
        if p.poll() is not None:
            return False
        self._killed[k] = True
        self._keep_usage(k)
        p.kill()
        p.wait()
        return True

    def restart(self, k: int) -> None:
        """Start row ``k``'s companion again with the same command line (its log goes on in the
        same file); a companion still running is killed first, as a crash would end it."""
        if self.kill(k):
            self._ended.append(CompanionExit(k, self._sysids[k], int(self._procs[k].returncode), True))
        self._files[k].write(b"--- restarted by the harness ---\n")
        self._files[k].flush()
        self._procs[k] = self._spawn(k)
        self._reported[k] = False
        self._killed[k] = False

    def _keep_usage(self, k: int) -> None:
        """Add row ``k``'s running process's CPU and peak memory to what its ended ones used."""
        used = process_usage(self._procs[k].pid)
        if used is not None:
            self._cpu_ended[k] += used[0]
            self._rss_ended[k] = max(self._rss_ended[k], used[1])

    def usage(self) -> list[tuple[float, float]]:
        """Per row: CPU time [s] of its companion processes so far and their peak resident memory
        [MB], from /proc (the processes the harness killed included; one that exited by itself
        counts for what was sampled before)."""
        out = []
        for k, p in enumerate(self._procs):
            used = process_usage(p.pid) if p.poll() is None else None
            cpu, rss = used if used is not None else (0.0, 0.0)
            out.append((self._cpu_ended[k] + cpu, max(self._rss_ended[k], rss)))
        return out

    def exits(self) -> list[CompanionExit]:
        """The companions that ended since the last call (each exit once)."""
        out, self._ended = self._ended, []
        for k, p in enumerate(self._procs):
            if not self._reported[k] and p.poll() is not None:
                self._reported[k] = True
                out.append(CompanionExit(k, self._sysids[k], int(p.returncode), self._killed[k]))
        return out

    def check_alive(self) -> None:
        """Raise :class:`SwarmError` if a companion has exited."""
        dead = [(s, p.returncode) for s, p in zip(self._sysids, self._procs, strict=True)
                if p.poll() is not None]
        if dead:
            raise SwarmError(f"companion process(es) exited: {dead}; see {self.logs}")

    def stop(self) -> None:
        """Stop every companion (SIGTERM, then SIGKILL) and close their logs."""
        for p in self._procs:
            if p.poll() is None:
                p.terminate()
        deadline = time.monotonic() + 5.0
        for p in self._procs:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for f in self._files:
            f.close()
        self._files = []
