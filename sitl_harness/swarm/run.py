"""``fcs-sitl swarm``: a whole mission flown by one real ``fcs-companion`` process per vehicle.

The orchestrator hosts the emulated autopilots (:mod:`sitl_harness.emulator.vehicle`)
and the swarm network emulator (:mod:`sitl_harness.radio`) in this process and
starts one companion daemon per vehicle as a real subprocess, talking real
MAVLink over loopback UDP. It is the harness's referee: it scores the true
states with the same metrics as the batch engine and writes the same JSON and
plots, plus one MAVLink telemetry log (.tlog) per vehicle.

Lock-step (the default) makes a run deterministic for a seed and independent
of machine load. Per tick, at simulated boot time T:

1. every vehicle has sent its GLOBAL_POSITION_INT(T) to its companion, which
   relays it to the swarm link at once;
2. the orchestrator waits until every companion's relay has reached the
   network emulator (or the tick's deadline passed), then delivers them;
3. it sends SYSTEM_TIME(T) to every companion, which then computes its FCM
   row and answers with a setpoint stamped T;
4. once every setpoint is in (or the deadline passed), the vehicles step.

Escapes are the companions' own: each reports its escape count (NAMED_VALUE_INT
``FCS_ESC``) to its autopilot, before the setpoint of the tick the escape fired
in, and the referee scores the increase with the tick that setpoint is flown to.

``--realtime`` runs the same protocol paced by the wall clock, without
waiting for anybody.

Processes are started with a parent-death signal and always terminated in a
``finally``, so none outlives the orchestrator, even on Ctrl-C or a crash.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import logging
import os
import random
import selectors
import signal
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import yaml
from numpy.typing import NDArray

from fcs_companion.cli_args import (
    add_json,
    add_out,
    fraction,
    nonneg_float,
    out_dir,
    positive_float,
    report_stream,
    seed,
)
from fcs_companion.core import GuidePathSet
from fcs_companion.errors import FcsError, MissionError
from fcs_companion.mavlink.link import mavlink
from fcs_companion.mavlink.params import FIELD_PARAMS
from fcs_companion.mission import Mission, ResolvedMission, load_mission, resolve, with_count
from sitl_harness.batch.cli import add_run_options
from sitl_harness.batch.engine import path_deviation
from sitl_harness.batch.events import MissionEvents, TaskUpdate, advance_tasks
from sitl_harness.batch.observation import WireObservation
from sitl_harness.batch.results import RunResult, Trajectory, format_table, summarise, warn_if_unscored
from sitl_harness.emulator import ManualClock, SpawnState, VehicleConfig, VehicleHost
from sitl_harness.metrics import MetricsAccumulator, glossary_lines
from sitl_harness.radio import NetemConfig, SwarmNetwork
from sitl_harness.records import versions, write_json

__all__ = ["EscapeTally", "SwarmError", "SwarmOptions", "SwarmRun", "register", "run_swarm"]

log = logging.getLogger(__name__)

MSG_GLOBAL_POSITION_INT = 33
MSG_NAMED_VALUE_INT = 251  # FCS_FORM membership
MAV_PARAM_TYPE_REAL32 = 9
COMPANION_COMPID = 191
PHASE_NAVIGATE = 3  # fcs_companion.mavlink.daemon.Phase
_CONTROLLED_MODE = {"px4": "OFFBOARD", "ardupilot": "GUIDED"}


class SwarmError(FcsError, RuntimeError):
    """The swarm could not be started or flown (companions not up, ports taken, ...)."""


@dataclass(frozen=True, slots=True)
class SwarmOptions:
    """How a swarm run is flown."""

    personality: str = "px4"
    """Emulated autopilot: ``px4`` (OFFBOARD) or ``ardupilot`` (GUIDED)."""
    realtime: bool = False
    """Pace by the wall clock instead of lock-step."""
    speed: float = 1.0
    """With ``realtime``: simulated seconds per wall second."""
    from_ground: bool = False
    """Arm, take off and engage from the ground instead of starting airborne and navigating."""
    netem: NetemConfig = field(default_factory=NetemConfig)
    """Swarm radio: range, loss, latency, jitter."""
    deadline_s: float = 5.0
    """Wall seconds a lock-step tick waits for relays and setpoints before going on without them."""
    startup_timeout_s: float = 120.0
    """Wall seconds for every companion to come up and start navigating."""


class EscapeTally:
    """Escape events per tick from the companions' FCS_ESC reports (each one's count since it started)."""

    def __init__(self, n: int) -> None:
        self._last = np.zeros(n, dtype=np.int64)

    def take(self, reports: Sequence[int | None]) -> NDArray[np.int64] | None:
        """Each companion's escape events since the last call; None while one of them has never
        reported (the run's escapes are then not measured)."""
        if any(r is None for r in reports):
            return None
        now = np.asarray(reports, dtype=np.int64)
        # A count below the last one: that companion restarted and counts from 0 again.
        new = np.where(now >= self._last, now - self._last, now)
        self._last = now
        return new


@dataclass
class _TickWait:
    relays: set[int] = field(default_factory=set)
    forms: set[int] = field(default_factory=set)
    forms_expected: set[int] = field(default_factory=set)


def _die_with_parent() -> None:  # runs in the child between fork and exec
    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def _ephemeral_low() -> int:
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


def _free_port_range(n: int) -> int:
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


def _write_swarm_key(path: Path) -> Path:
    """A fresh random MAVLink 2 key in a file only its owner can read (what the companions demand)."""
    with contextlib.suppress(FileNotFoundError):
        path.unlink()  # a key of an earlier run in the same folder, whatever its mode
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(os.urandom(32))
    return path


class _TlogWriter:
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


class SwarmRun:
    """One swarm run: vehicles, network, companions; use as a context manager.

    Args:
        resolved: the mission resolved for the run's seed.
        mission_file: the mission file the companions load (same vehicles as ``resolved``).
        options: how to fly.
        out: folder for logs and telemetry logs.
    """

    def __init__(self, resolved: ResolvedMission, mission_file: Path, options: SwarmOptions,
                 out: Path) -> None:
        m = resolved.mission
        vs = sorted(resolved.vehicles, key=lambda v: v.sysid)
        if any(v.sysid > 250 for v in vs):
            raise SwarmError("MAVLink swarms need sysids 1..250; this mission has more vehicles")
        if options.personality not in _CONTROLLED_MODE:
            raise SwarmError(f"personality {options.personality!r}: use px4 or ardupilot")
        self.resolved, self.mission, self.options, self.out = resolved, m, options, out
        self.vehicles = vs
        self.sysid = np.array([v.sysid for v in vs], dtype=np.int64)
        self.dt = resolved.params.dt_s
        self.clock = ManualClock()
        self._procs: list[subprocess.Popen[bytes]] = []
        self._logs: list[IO[bytes]] = []
        self._wait = _TickWait()
        self._mission_file = mission_file
        self._boot_ms = 0
        out.mkdir(parents=True, exist_ok=True)
        self.tlog = _TlogWriter(out / "tlogs", [v.sysid for v in vs], int(time.time() * 1e6), self.clock)
        n = len(vs)
        self._base_port = _free_port_range(n)
        spawns = [SpawnState(pos_ne_m=v.spawn_pos_ne_m, vel_ne_mps=v.spawn_vel_ne_mps, alt_m=v.altitude_m,
                             airborne=not options.from_ground,
                             mode=None if options.from_ground else _CONTROLLED_MODE[options.personality],
                             armed=not options.from_ground) for v in vs]
        config = VehicleConfig(rate_hz=m.rate_hz, disturbance=m.sim.disturbance,
                               takeoff_alt_m=max(v.altitude_m for v in vs))
        self.host = VehicleHost.create(n, options.personality, frame=resolved.frame, config=config,
                                       spawns=spawns, sysids=[v.sysid for v in vs], seed=resolved.seed,
                                       clock=self.clock,
                                       base_port=self._base_port, gcs_port=None, tap=self.tlog)
        for veh, spec in zip(self.host.vehicles, vs, strict=True):
            veh.set_limits(spec.vmax_mps, spec.amax_mps2)
        # The referee: what every companion's trigger state is (it computes it from the same
        # GLOBAL_POSITION_INT), so events fire at the same ticks as in the batch engine.
        self.events = MissionEvents(m, resolved.seed, self.sysid)
        self.path_set = GuidePathSet(resolved.paths)
        self.obs = WireObservation(resolved.frame)
        self.formation = np.array([v.formation for v in vs], dtype=np.int64)
        self.path = np.array([v.guide_path for v in vs], dtype=np.int64)
        self.next_index = np.zeros(n, dtype=np.int64)
        self.laps = np.zeros(n, dtype=np.int64)
        self.vmax = np.array([v.vmax_mps for v in vs])
        self.amax = np.array([v.amax_mps2 for v in vs])
        self.altitude = np.array([v.altitude_m for v in vs])
        # Vehicles joining later wait frozen at their spawn state, their swarm traffic
        # silenced, until their join time: the batch engine's inactive rows.
        self.join_s = np.array([v.join_s for v in vs])
        self.joined = self.join_s <= 1e-9
        self.updates_sent = 0
        self.escapes = EscapeTally(n)
        # What an operator's ground station sends (take-off, task-controller updates) comes from here.
        self._gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.net = SwarmNetwork(n, options.netem, np.random.default_rng([resolved.seed, 6]), self.clock,
                                position_of=self._position_of, on_receive=self._on_relay,
                                on_air=lambda k: bool(self.joined[k]))
        self._sel = selectors.DefaultSelector()
        for s in self.host.sockets() + self.net.sockets():
            self._sel.register(s, selectors.EVENT_READ)

    # ------------------------------------------------------------------ plumbing

    def _position_of(self, k: int) -> tuple[float, float]:
        p = self.host.vehicles[k].pos_ne_m
        return float(p[0]), float(p[1])

    def _on_relay(self, member: int, msg_ids: list[int]) -> None:
        if MSG_GLOBAL_POSITION_INT in msg_ids:
            self._wait.relays.add(member)
        if MSG_NAMED_VALUE_INT in msg_ids:
            self._wait.forms.add(member)

    def __enter__(self) -> SwarmRun:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start_companions(self) -> None:
        """Start one ``fcs-companion`` process per vehicle, logs in ``out/logs``; the swarm link is
        signed with a key made for this run (``out/swarm.key``, mode 0600)."""
        logs = self.out / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        key_file = _write_swarm_key(self.out / "swarm.key")
        for k, spec in enumerate(self.vehicles):
            cmd = [sys.executable, "-m", "fcs_companion.mavlink.cli", "--mission", str(self._mission_file),
                   "--sysid", str(spec.sysid), "--autopilot", f"udpin:127.0.0.1:{self._base_port + k}",
                   "--swarm", f"udpout:127.0.0.1:{self.net.ports[k]}", "--seed", str(self.resolved.seed),
                   "--signing-key", str(key_file), "--lockstep", "--log-format", "json"]
            f = (logs / f"companion_{spec.sysid:03d}.log").open("wb")
            self._logs.append(f)
            self._procs.append(subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=f,
                                                stderr=subprocess.STDOUT, preexec_fn=_die_with_parent))

    def close(self) -> None:
        """Stop every companion (SIGTERM, then SIGKILL), close sockets and logs."""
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
        for f in self._logs:
            f.close()
        self._logs = []
        with contextlib.suppress(Exception):
            self._sel.close()
        self.host.close()
        self.net.close()
        self.tlog.close()

    def _pump(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for any datagram, then read everything waiting (no busy wait)."""
        if self._sel.select(timeout=max(0.0, timeout_s)):
            self.host.pump()
            self.net.pump()
            self.net.deliver_due()

    def _wait_until(self, done: Callable[[], bool], timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        self.host.pump()
        self.net.pump()
        while not done():
            left = end - time.monotonic()
            if left <= 0:
                return False
            self._check_alive()
            self._pump(min(left, 0.05))
        return True

    def _check_alive(self) -> None:
        dead = [(s.sysid, p.returncode) for s, p in zip(self.vehicles, self._procs, strict=True)
                if p.poll() is not None]
        if dead:
            raise SwarmError(f"companion process(es) exited: {dead}; see {self.out / 'logs'}")

    # ------------------------------------------------------------------ one tick of the protocol

    def _barrier(self, deadline_s: float) -> tuple[int, int]:
        """Steps 2-3 of the protocol at the current boot time; returns (relays missed, setpoints missed)."""
        n = len(self.vehicles)
        alive = set(range(n))
        w = self._wait
        self._wait_until(lambda: w.relays >= alive and w.forms >= w.forms_expected, deadline_s)
        missed_relays = n - len(self._wait.relays & alive)
        self.net.deliver_due()
        self._boot_ms = round(self.clock() * 1000.0)
        for veh in self.host.vehicles:
            veh.send(veh.system_time(self._boot_ms))
        self.host.flush()
        stamp = self._boot_ms

        def answered() -> bool:
            return all(v.last_setpoint_boot_ms == stamp for v in self.host.vehicles)

        self._wait_until(answered, deadline_s)
        missed_sp = sum(v.last_setpoint_boot_ms != stamp for v in self.host.vehicles)
        return missed_relays, missed_sp

    def _advance(self, move: bool) -> None:
        """Step 4 and step 1 of the next tick: move (or only publish) and send telemetry."""
        self._wait = _TickWait()
        self.clock.advance(self.dt)
        if move:
            self.host.step(self.dt, frozen=[not j for j in self.joined])
        else:
            for veh in self.host.vehicles:
                veh.publish(self.dt)
            self.host.flush()

    def phases(self) -> list[int | None]:
        """Each companion's phase, from its last HEARTBEAT."""
        return [v.companion_phase for v in self.host.vehicles]

    def escape_reports(self) -> list[int | None]:
        """Each companion's escape count, from its last FCS_ESC (None: none heard)."""
        return [v.companion_escapes for v in self.host.vehicles]

    def _flown_escapes(self, active: np.ndarray) -> NDArray[np.int64] | None:
        """The escapes the companions reported since the last tick, of the vehicles that flew it (None:
        not measured). A vehicle waiting to join runs its companion, which reads the peers and may
        escape, but its row is not flown: the batch engine computes none for it."""
        new = self.escapes.take(self.escape_reports())
        return None if new is None else np.where(active, new, 0)

    def start_up(self) -> float:
        """Bring every companion to NAVIGATE with the vehicles frozen at their spawn states.

        Returns the simulated time it took. From the ground, the vehicles are
        armed and take off first (as an operator would) and do move.
        """
        self.start_companions()
        wall_end = time.monotonic() + self.options.startup_timeout_s
        if self.options.from_ground:
            self._launch()
        self._advance(move=self.options.from_ground)
        while True:
            if time.monotonic() > wall_end:
                stuck = {int(s): ph for s, ph in zip(self.sysid, self.phases(), strict=True)
                         if ph != PHASE_NAVIGATE}
                raise SwarmError(f"companions not navigating after {self.options.startup_timeout_s:g} s "
                                 f"(sysid: phase) {stuck}; see {self.out / 'logs'}")
            # Escapes of the frozen start-up do not count; those of the barrier that ends it
            # do: the first tick is flown with its setpoints.
            self.escapes.take(self.escape_reports())
            self._barrier(0.5)
            if all(ph == PHASE_NAVIGATE for ph in self.phases()) and \
                    all(v.last_setpoint_boot_ms == self._boot_ms for v in self.host.vehicles):
                return self.clock()
            self._advance(move=self.options.from_ground)

    def _launch(self) -> None:
        """What an operator's ground station does before the companions engage: the
        flight mode to take off in (ArduPilot: GUIDED), arm, take off (to the
        configured take-off altitude: MIS_TAKEOFF_ALT / the formation altitude)."""
        gcs = self._gcs
        nan = float("nan")
        for veh, spec in zip(self.host.vehicles, self.vehicles, strict=True):
            # ArduPilot takes off in GUIDED to param7 above home; PX4 to MIS_TAKEOFF_ALT (param7 NaN).
            ardupilot = self.options.personality == "ardupilot"
            if ardupilot:
                veh.set_mode("GUIDED")
            arm = mavlink.MAVLink_command_long_message(veh.sysid, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                       1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
            takeoff = mavlink.MAVLink_command_long_message(veh.sysid, 1, mavlink.MAV_CMD_NAV_TAKEOFF, 0,
                                                           nan, nan, nan, nan, nan, nan,
                                                           spec.altitude_m if ardupilot else nan)
            for msg in (arm, takeoff):
                veh.handle_datagram(bytes(msg.pack(gcs)))
        self.host.flush()

    # ------------------------------------------------------------------ the referee and the task controller

    def _referee(self, t_s: float, pos: np.ndarray, vel: np.ndarray, active: np.ndarray) -> np.ndarray:
        """Trigger state from what the companions see, events, updates; returns who finished now."""
        obs_pos, _ = self.obs.observe(pos, vel, self.altitude)
        _, done = advance_tasks(self, self.events, self.path_set, obs_pos, active, t_s,
                                self.resolved.params.trigger_radius_m, self._deliver)
        self.host.flush()
        finished = np.zeros(len(self.vehicles), dtype=bool)
        finished[done] = True
        return finished

    def _deliver(self, u: TaskUpdate) -> None:
        """A task-controller update: PARAM_SET to the companion (from a ground station's
        identity, forwarded by the autopilot), and the vehicle's new limits."""
        i, veh = u.row, self.host.vehicles[u.row]
        sets: list[tuple[str, float]] = [(FIELD_PARAMS[k], v) for k, v in u.params.items()]
        if u.formation is not None:
            self.formation[i] = u.formation
            sets.append(("FCS_FORM", float(u.formation)))
            self._wait.forms_expected.add(i)
        if u.guide_path is not None:
            self.path[i] = u.guide_path
            self.next_index[i], self.laps[i] = 0, 0  # as the companion's FCS_PATH does
            sets.append(("FCS_PATH", float(u.guide_path)))
        if u.vmax_mps is not None:
            self.vmax[i] = u.vmax_mps
            sets.append(("FCS_VMAX", u.vmax_mps))
        if u.amax_mps2 is not None:
            self.amax[i] = u.amax_mps2
            sets.append(("FCS_AMAX", u.amax_mps2))
        if u.vmax_mps is not None or u.amax_mps2 is not None:
            veh.set_limits(float(self.vmax[i]), float(self.amax[i]))  # the vehicle itself changed
        for name, value in sets:
            msg = mavlink.MAVLink_param_set_message(veh.sysid, COMPANION_COMPID, name.encode(), value,
                                                    MAV_PARAM_TYPE_REAL32)
            veh.forward(bytes(msg.pack(self._gcs)))
            self.updates_sent += 1
        log.info("t=%.1f %s: sysid %d gets %s", self.clock(), u.source, veh.sysid,
                 ", ".join(f"{k}={v:g}" for k, v in sets))

    # ------------------------------------------------------------------ the run

    def fly(self, duration_s: float, record: bool = True,
            progress: Callable[[float], None] | None = None) -> RunResult:
        """Fly the mission for ``duration_s`` simulated seconds (after start-up) and score it."""
        wall0 = time.perf_counter()
        boot0 = self.start_up()
        log.info("all %d companions navigating after %.1f simulated s of start-up", len(self.vehicles), boot0)
        p = self.resolved.params
        n = len(self.vehicles)
        acc = MetricsAccumulator(n, p.escape_radius_m, self.dt)
        rec = Trajectory() if record else None
        radius = np.array([v.radius_m for v in self.vehicles])
        finish_t = np.full(n, np.nan)
        first_finish = np.inf
        max_dev = 0.0
        missed = [0, 0]
        ticks = 0
        t = 0.0
        realtime0 = time.monotonic()
        prev_vel = np.array([s.vel_ne_mps for s in self.host.states()])
        while t < duration_s - 1e-9:
            self._advance(move=True)
            ticks += 1
            t = ticks * self.dt
            states = self.host.states()
            pos = np.array([s.pos_ne_m for s in states])
            vel = np.array([s.vel_ne_mps for s in states])
            # The tick is scored and recorded with the task data (limits, membership, path) the
            # vehicles flew it with, before the referee's updates at t, which apply from the next
            # step on: the batch engine's order.
            active = self.joined & np.isnan(finish_t)  # a finished vehicle has left the formation flight
            in_window = t >= self.mission.sim.warmup_s - 1e-9 and (
                self.mission.sim.window == "all" or not np.isfinite(first_finish))
            acc.add_tick(t, pos, vel, prev_vel, self.vmax, self.amax, radius, active, in_window,
                         self._flown_escapes(active))
            if in_window:
                max_dev = max(max_dev, path_deviation(self.path_set, pos, self.path, active))
            prev_vel = vel
            if rec is not None:
                rec.add(t, pos, vel, active, self.path, self.formation)
            if progress is not None and ticks % max(1, round(10.0 / self.dt)) == 0:
                progress(t)
            if self.mission.sim.stop_when_finished and np.all(~np.isnan(finish_t)):
                break
            self.joined = self.join_s <= t + 1e-9  # newcomers are on the air from this tick on
            done = self._referee(t, pos, vel, self.joined & np.isnan(finish_t)) & np.isnan(finish_t)
            finish_t[done] = t
            if done.any() and not np.isfinite(first_finish):
                first_finish = t
            if self.options.realtime:
                self._pace(realtime0, t)
            else:
                r, s = self._barrier(self.options.deadline_s)
                missed[0] += r
                missed[1] += s
        finish = {}
        lengths = {}
        for f, ids in zip(self.mission.formations, self.mission.sysids_by_formation(), strict=True):
            ft = finish_t[np.isin(self.sysid, ids)]
            finish[f.name] = float(ft.max()) if len(ft) and np.all(np.isfinite(ft)) else float("nan")
            lengths[f.name] = self.resolved.paths[self.mission.path_index(f.guide_path)].length_m
        metrics = acc.result(run_time_s=finish, path_length_m=lengths, max_path_deviation_m=max_dev)
        if metrics.escapes is None:
            silent = [int(s) for s, c in zip(self.sysid, self.escape_reports(), strict=True) if c is None]
            log.warning("escapes not measured: some ticks came without every companion's FCS_ESC "
                        "(never heard from sysids %s)", silent)
        settings = {"mission": self.mission.name, "seed": self.resolved.seed, "n_vehicles": n,
                    "duration_s": duration_s, "dt_s": self.dt, "engine": "swarm",
                    "lockstep": not self.options.realtime, "personality": self.options.personality,
                    "from_ground": self.options.from_ground, "netem": dataclasses.asdict(self.options.netem),
                    "startup_s": boot0, "missed_relays": missed[0], "missed_setpoints": missed[1],
                    "netem_stats": self.net.stats.as_dict(), "task_updates_sent": self.updates_sent,
                    "params": dataclasses.asdict(p), "sim": self.mission.sim.model_dump()}
        return RunResult(metrics=metrics, settings=settings, finish_time_s=finish, ticks=ticks,
                         wall_s=time.perf_counter() - wall0, trajectory=rec, sysid=self.sysid,
                         formation=self.formation.copy())

    def _pace(self, wall0: float, t: float) -> None:
        """Realtime: keep serving datagrams until the wall clock reaches simulated time t."""
        end = wall0 + t / self.options.speed
        self.net.deliver_due()
        self._boot_ms = round(self.clock() * 1000.0)
        for veh in self.host.vehicles:
            veh.send(veh.system_time(self._boot_ms))
        self.host.flush()
        while (left := end - time.monotonic()) > 0:
            self._pump(left)
        self._check_alive()


def write_companion_mission(mission: Mission, folder: Path) -> Path:
    """The mission as the companions load it (after ``--n``), written next to the run's results."""
    path = folder / "mission.yaml"
    folder.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(mission.model_dump(mode="json"), sort_keys=False), encoding="utf-8")
    return path


def run_swarm(mission: Mission, out: Path, *, seed: int | None = None, duration_s: float | None = None,
              options: SwarmOptions | None = None, record: bool = True,
              progress: Callable[[float], None] | None = None) -> RunResult:
    """Fly ``mission`` with one companion process per vehicle; logs and tlogs go to ``out``."""
    options = options or SwarmOptions()
    resolved = resolve(mission, seed)
    mission_file = write_companion_mission(mission, out)
    with SwarmRun(resolved, mission_file, options, out) as run:
        return run.fly(mission.sim.duration_s if duration_s is None else duration_s, record, progress)


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """Treat SIGTERM like Ctrl-C so the ``finally`` clean-up runs."""
    def handler(_sig: int, _frame: object) -> None:
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _cmd_swarm(args: Any) -> int:
    from sitl_harness.batch.plots import save_run
    from sitl_harness.progress import progress_bar

    try:
        mission = load_mission(args.mission)
        if args.n is not None:
            mission = with_count(mission, args.n)
        netem = NetemConfig(range_m=args.range, loss=args.loss, latency_s=args.latency, jitter_s=args.jitter)
    except MissionError as exc:
        for line in exc.problems:
            print(line, file=sys.stderr)
        return 1
    except FcsError as exc:
        print(f"fcs-sitl swarm: {exc}", file=sys.stderr)
        return 2
    options = SwarmOptions(personality=args.personality, realtime=args.realtime, speed=args.speed,
                           from_ground=args.from_ground, netem=netem)
    duration = mission.sim.duration_s if args.duration is None else args.duration
    warn_if_unscored("fcs-sitl swarm", duration, mission.sim.warmup_s)
    out = Path(args.out) if args.out else Path("runs") / f"swarm-{mission.name}"
    report = report_stream(args.json)
    try:
        with _sigterm_as_interrupt(), progress_bar(total=duration, unit="sim-s", desc=mission.name) as bar:
            done = [0.0]

            def tick(t: float) -> None:
                bar.update(t - done[0])
                done[0] = t

            result = run_swarm(mission, out, seed=args.seed, duration_s=duration, options=options,
                               progress=tick)
    except SwarmError as exc:
        print(f"fcs-sitl swarm: {exc}", file=sys.stderr)
        return 1
    summary = summarise([result])
    print(format_table(summary, 1), file=report)
    settings = {**result.settings, "mission_file": str(args.mission), "versions": versions()}
    payload = {"settings": settings, "metrics": summary}
    if args.json:
        write_json(args.json, payload)
    for path in save_run(out, result, mission, payload):
        print(f"wrote {path}", file=report)
    print(f"wrote {out / 'tlogs'} ({len(result.sysid)} telemetry logs), companion logs in {out / 'logs'}",
          file=report)
    return 0


def register(sub: Any) -> None:
    """Add ``fcs-sitl swarm``."""
    p = sub.add_parser("swarm", help="fly a mission with one real fcs-companion process per vehicle",
                       description="Fly a mission with one real fcs-companion process per vehicle, against "
                                   "emulated autopilots and an emulated swarm radio, and print the paper's "
                                   "metrics.",
                       epilog="metrics:\n  " + "\n  ".join(glossary_lines()))
    add_run_options(p)
    p.add_argument("--seed", type=seed, metavar="S", help="seed (default: the mission's sim.seed)")
    p.add_argument("--duration", type=positive_float, metavar="S",
                   help="simulated seconds after start-up (default: the mission's sim.duration_s)")
    p.add_argument("--personality", choices=sorted(_CONTROLLED_MODE), default="px4",
                   help="emulated autopilot")
    p.add_argument("--realtime", action="store_true", help="wall-clock pacing instead of lock-step")
    p.add_argument("--speed", type=positive_float, default=1.0, metavar="X",
                   help="with --realtime: simulated seconds per wall-clock second")
    p.add_argument("--from-ground", action="store_true",
                   help="arm, take off and engage instead of starting airborne")
    p.add_argument("--range", type=positive_float, default=None, metavar="M",
                   help="swarm radio range [m] (default: unlimited)")
    p.add_argument("--loss", type=fraction, default=0.0, metavar="P", help="swarm radio loss probability")
    p.add_argument("--latency", type=nonneg_float, default=0.0, metavar="S", help="swarm radio latency [s]")
    p.add_argument("--jitter", type=nonneg_float, default=0.0, metavar="S", help="swarm radio jitter [s]")
    add_json(p, "the settings and metrics")
    add_out(p, "directory for trajectories, plots, tlogs and companion logs "
               "(default: runs/swarm-MISSION)", metavar="DIR", type=out_dir)
    p.set_defaults(func=_cmd_swarm)
