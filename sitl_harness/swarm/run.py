"""A whole mission flown by one real ``fcs-companion`` process per vehicle.

The orchestrator hosts the emulated autopilots (:mod:`sitl_harness.emulator.vehicle`)
and the swarm network emulator (:mod:`sitl_harness.radio`) in this process and
starts one companion daemon per vehicle (:mod:`sitl_harness.swarm.companions`),
talking real MAVLink over loopback UDP. It is the harness's referee
(:mod:`sitl_harness.swarm.referee`): it scores the true states with the same
metrics as the batch engine and writes the same JSON and plots, plus one
MAVLink telemetry log (.tlog) per vehicle.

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

A companion that dies during the flight is recorded (time, vehicle, exit
status) and the run goes on, its vehicle flying on as its autopilot's
failsafe makes it. Faults (:mod:`sitl_harness.swarm.faults`) are carried out
at their times, in lock-step and in real time alike. A lock-step tick waits
only for the companions in step: one hit by a fault (dead, restarted, cut
off, without position, overridden) is waited for again from the first tick
it answers on time; one whose link or position comes back is waited for once
on trial, and stays in step only if it answers. A restart in lock-step holds the simulated clock until
the new process announces itself, so a slow start costs no simulated time.

The companions are always terminated in a ``finally``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import selectors
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fcs_companion.mavlink.link import mavlink
from fcs_companion.mavlink.packets import COMPANION_COMPID, FORMATION_NAME
from fcs_companion.mission import Mission, ResolvedMission, resolve
from sitl_harness.batch.results import RunResult
from sitl_harness.emulator import ManualClock, SpawnState, VehicleConfig, VehicleHost, personality_by_name
from sitl_harness.emulator.invariants import Allowances, summarise
from sitl_harness.radio import NetemConfig, SwarmNetwork, mavlink_message_ids
from sitl_harness.swarm.companions import (
    CompanionExit,
    Companions,
    SwarmError,
    TlogWriter,
    free_port_range,
    write_companion_mission,
)
from sitl_harness.swarm.faults import Fault, FaultInjector, FaultObserver
from sitl_harness.swarm.referee import Referee, Scorecard

__all__ = ["CONTROLLED_MODE", "SwarmOptions", "SwarmRun", "run_swarm"]

log = logging.getLogger(__name__)

MSG_GLOBAL_POSITION_INT = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
MSG_NAMED_VALUE_INT = mavlink.MAVLINK_MSG_ID_NAMED_VALUE_INT
MSG_SYSTEM_TIME = mavlink.MAVLINK_MSG_ID_SYSTEM_TIME
_FORMATION_NAME = FORMATION_NAME.encode("ascii")
PHASE_ENGAGE = 2  # fcs_companion.mavlink.daemon.Phase
PHASE_NAVIGATE = 3
STARTUP_DEADLINE_S = 0.1
"""A start-up tick's barrier waits this long [s]: the vehicles are frozen and nothing is measured,
so a companion still booting only costs ticks; a longer wait made every run's start-up seconds
longer, since the first HEARTBEAT a companion hears is a second of simulated time in."""
_STEP_HIT = {"kill": (True, True), "restart": (True, True), "link-block": (True, True),
             "gps-loss": (True, False), "mode-override": (False, True), "partition": (False, False),
             "disarm": (False, True), "flood": (False, False), "forge": (False, False),
             "gps-jump": (False, False), "gps-drift": (False, False)}
"""Per fault kind: whether it stops a row's (relays, setpoints) at the lock-step barrier (an
overridden or disarmed vehicle's companion sends no setpoint; one without position relays none; a
partition, an attack on the swarm link or a wrong position stops neither: the companion must keep
answering, and a miss is counted)."""
CONTROLLED_MODE = {"px4": "OFFBOARD", "ardupilot": "GUIDED"}
"""The flight mode each emulated autopilot flies the companion's setpoints in."""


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
    response: str = "plant"
    """How the emulated vehicles follow setpoints: ``plant`` (Eq. 2-3 exactly, the batch engine's)
    or ``autopilot`` (the firmware's measured velocity loop, with its speed and acceleration
    parameters at the firmware's defaults as on a real vehicle, not the mission's Vmax and Amax)."""
    netem: NetemConfig = field(default_factory=NetemConfig)
    """Swarm radio: range, loss, latency, jitter."""
    deadline_s: float = 5.0
    """Wall seconds a lock-step tick waits for relays and setpoints before going on without them."""
    startup_timeout_s: float = 120.0
    """Wall seconds for every companion to come up and start navigating."""
    faults: tuple[Fault, ...] = ()
    """Faults to carry out, checked against the mission (:func:`~sitl_harness.swarm.faults.check_faults`)."""


def _firmware_limits(options: SwarmOptions) -> dict[str, float]:
    """With the ``autopilot`` response, the firmware's default speed and acceleration limits."""
    if options.response == "plant":
        return {}
    personality = personality_by_name(options.personality)
    defaults = personality.default_params()
    return {"vmax_mps": defaults[personality.speed_param], "amax_mps2": defaults[personality.accel_param]}


@dataclass
class _TickWait:
    relays: set[int] = field(default_factory=set)
    forms: set[int] = field(default_factory=set)
    forms_expected: set[int] = field(default_factory=set)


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
        if options.personality not in CONTROLLED_MODE:
            raise SwarmError(f"personality {options.personality!r}: use px4 or ardupilot")
        self.resolved, self.mission, self.options, self.out = resolved, m, options, out
        self.vehicles = vs
        self.sysid = np.array([v.sysid for v in vs], dtype=np.int64)
        self.dt = resolved.params.dt_s
        self.clock = ManualClock()
        self.companions = Companions(out, [v.sysid for v in vs])
        self._wait = _TickWait()
        self._mission_file = mission_file
        self._boot_ms = 0
        out.mkdir(parents=True, exist_ok=True)
        self.tlog = TlogWriter(out / "tlogs", [v.sysid for v in vs], int(time.time() * 1e6), self.clock)
        n = len(vs)
        self._base_port = free_port_range(n)
        spawns = [SpawnState(pos_ne_m=v.spawn_pos_ne_m, vel_ne_mps=v.spawn_vel_ne_mps, alt_m=v.altitude_m,
                             airborne=not options.from_ground,
                             mode=None if options.from_ground else CONTROLLED_MODE[options.personality],
                             armed=not options.from_ground) for v in vs]
        config = VehicleConfig(rate_hz=m.rate_hz, disturbance=m.sim.disturbance,
                               takeoff_alt_m=max(v.altitude_m for v in vs), response=options.response,
                               **_firmware_limits(options))
        self.host = VehicleHost.create(n, options.personality, frame=resolved.frame, config=config,
                                       spawns=spawns, sysids=[v.sysid for v in vs], seed=resolved.seed,
                                       clock=self.clock,
                                       base_port=self._base_port, gcs_port=None, tap=self.tlog)
        allow = Allowances(reengage_after_restart=m.companion.reengage_after_restart)
        for veh, spec in zip(self.host.vehicles, vs, strict=True):
            veh.telemetry.set_interval(MSG_SYSTEM_TIME, -1)  # the harness's SYSTEM_TIME is the tick
            if options.response == "plant":  # the batch engine's vehicles: the mission's own limits
                veh.set_limits(spec.vmax_mps, spec.amax_mps2)
            veh.safety.allow = allow
        # What an operator's ground station sends (take-off, task-controller updates) comes from here.
        self._gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.referee = Referee(resolved, vs, self.host, self._gcs, self.clock)
        # Vehicles joining later wait frozen at their spawn state, their swarm traffic
        # silenced, until their join time: the batch engine's inactive rows.
        self.join_s = np.array([v.join_s for v in vs])
        self.joined = self.join_s <= 1e-9
        self.net = SwarmNetwork(n, options.netem, np.random.default_rng([resolved.seed, 6]), self.clock,
                                position_of=self._position_of, on_receive=self._on_relay,
                                on_air=lambda k: bool(self.joined[k]))
        self._sel = selectors.DefaultSelector()
        for s in self.host.sockets() + self.net.sockets():
            self._sel.register(s, selectors.EVENT_READ)
        self.faults = FaultInjector(options.faults, self.sysid.tolist(), self.companions, self.host, self.net,
                                    self._gcs, np.random.default_rng([resolved.seed, 7]))
        self.observer = FaultObserver(options.faults, self.faults.rows, self.sysid.tolist(), self.net,
                                      self.faults.sent)
        # The rows a lock-step barrier waits for (relays, setpoints): a fault takes a row out,
        # and it is back once it answers on time again.
        self._in_step_relay = np.ones(n, dtype=bool)
        self._in_step_sp = np.ones(n, dtype=bool)
        # Rows back from a cut link or a GPS loss, waited for on trial: one miss and they are out.
        self._trial_relay = np.zeros(n, dtype=bool)
        self._trial_sp = np.zeros(n, dtype=bool)
        self._alive = np.ones(n, dtype=bool)
        self._flying = False
        self._flight_clock0 = 0.0

    # ------------------------------------------------------------------ plumbing

    def _position_of(self, k: int) -> tuple[float, float]:
        p = self.host.vehicles[k].pos_ne_m
        return float(p[0]), float(p[1])

    def _on_relay(self, member: int, datagram: bytes) -> None:
        msg_ids = mavlink_message_ids(datagram)
        if MSG_GLOBAL_POSITION_INT in msg_ids:
            self._wait.relays.add(member)
        # FCS_FORM, not the FCS_ESC that shares its message: the new membership must be relayed
        # before the tick it counts for (the name is the payload's last field, never truncated away).
        if MSG_NAMED_VALUE_INT in msg_ids and _FORMATION_NAME in datagram:
            self._wait.forms.add(member)

    def __enter__(self) -> SwarmRun:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop every companion (SIGTERM, then SIGKILL), close sockets and logs."""
        self.companions.stop()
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
            self._supervise()
            self._pump(min(left, 0.05))
        return True

    def _supervise(self, t_s: float | None = None) -> None:
        """During start-up a companion's death ends the run; in flight it is recorded (at mission
        time ``t_s``, default now) and the run goes on."""
        if not self._flying:
            self.companions.check_alive()
            return
        for e in self.companions.exits():
            self._record_exit(e, self.clock() - self._flight_clock0 if t_s is None else t_s)

    def _record_exit(self, e: CompanionExit, t: float) -> None:
        self._alive[e.row] = False
        self._in_step_relay[e.row] = self._in_step_sp[e.row] = False
        (log.info if e.killed else log.warning)("t=%.1f companion of sysid %d ended: %s", t, e.sysid,
                                                 e.describe())
        self.observer.exited(t, e.sysid, e.describe(), e.killed)

    # ------------------------------------------------------------------ one tick of the protocol

    def _send_system_time(self) -> int:
        """Step 3: SYSTEM_TIME at the current boot time to every companion; returns that time [ms]."""
        self.net.deliver_due()
        self._boot_ms = round(self.clock() * 1000.0)
        for veh in self.host.vehicles:
            veh.send(veh.system_time(self._boot_ms))
        self.host.flush()
        return self._boot_ms

    def _barrier(self, deadline_s: float) -> tuple[int, int]:
        """Steps 2-3 of the protocol at the current boot time, for the rows in step; returns
        (relays missed, setpoints missed) among them."""
        relays = {int(k) for k in np.flatnonzero(self._in_step_relay)}
        w = self._wait
        self._wait_until(lambda: w.relays >= relays and w.forms >= w.forms_expected, deadline_s)
        missed_relays = len(relays - self._wait.relays)
        stamp = self._send_system_time()
        vehicles = self.host.vehicles
        setpoints = np.flatnonzero(self._in_step_sp)

        def answered() -> bool:
            return all(vehicles[k].last_setpoint_boot_ms == stamp for k in setpoints)

        self._wait_until(answered, deadline_s)
        missed_sp = sum(vehicles[k].last_setpoint_boot_ms != stamp for k in setpoints)
        self._back_in_step(stamp)
        return missed_relays, missed_sp

    def _back_in_step(self, stamp: int) -> None:
        """Rows out of step (or on trial) that answered this tick on time, with nothing cutting them off,
        are waited for again; a row on trial that did not is out of step."""
        healthy = self._alive & ~self.faults.link_blocked
        relayed = np.isin(np.arange(len(self.vehicles)), list(self._wait.relays))
        answered = np.array([v.last_setpoint_boot_ms == stamp for v in self.host.vehicles])
        for in_step, trial, ok, fit in ((self._in_step_relay, self._trial_relay, relayed,
                                         healthy & ~self.faults.gps_lost),
                                        (self._in_step_sp, self._trial_sp, answered, healthy)):
            in_step[trial] = ok[trial]
            trial[:] = False
            back = ~in_step & fit & ok
            in_step[back] = True

    def _apply_faults(self, t_s: float) -> None:
        """The faults due by mission time ``t_s``: carried out, their rows out of step."""
        for fault, begins in self.faults.apply_due(t_s):
            log.info("t=%.1f fault %s %s", t_s, fault.describe(), "begins" if begins else "ends")
            relay, setpoint = _STEP_HIT[fault.kind]
            rows = [k for k in self.faults.rows(fault.sysids) if self._alive[k]]
            for hit, in_step, trial in ((relay, self._in_step_relay, self._trial_relay),
                                        (setpoint, self._in_step_sp, self._trial_sp)):
                if hit:
                    # Out while the fault lasts; at its end on trial (the link and position are back).
                    in_step[rows] = not begins
                    trial[rows] = not begins
        self._supervise(t_s)  # a kill is recorded at its time
        for k in self.faults.restarted:
            self._alive[k] = True
            if not self.options.realtime:
                self._await_restart(k)

    def _await_restart(self, k: int) -> None:
        """Lock-step: hold the simulated clock until the restarted companion's first HEARTBEAT."""
        veh = self.host.vehicles[k]
        next_hb = [0.0]

        def heard() -> bool:
            # The companion replies to the address the vehicle's packets come from: with the clock
            # held, only a heartbeat now and then (at the same simulated time) gives it one.
            if time.monotonic() >= next_hb[0]:
                veh.send(veh.telemetry.heartbeat())
                self.host.flush()
                next_hb[0] = time.monotonic() + 0.2
            return veh.companion_phase is not None

        if not self._wait_until(heard, self.options.startup_timeout_s):
            log.warning("restarted companion of sysid %d not heard after %g s; going on", veh.sysid,
                        self.options.startup_timeout_s)
            return
        # Its simulated clock starts at the run's time now, not at 0: what it heard while it waited is
        # then not taken for seconds old at the first tick (a spurious LOST).
        veh.send(veh.system_time(self._boot_ms))
        self.host.flush()

    def _companion_phases(self) -> list[int | None]:
        """Each companion's phase from its last HEARTBEAT; None for one that is not running."""
        return [ph if alive else None for ph, alive in zip(self.phases(), self._alive, strict=True)]

    def _pace(self, wall0: float, t: float) -> None:
        """Realtime: keep serving datagrams until the wall clock reaches simulated time t."""
        end = wall0 + t / self.options.speed
        self._send_system_time()
        # Serve once even when already behind the wall clock (a loaded machine): otherwise no
        # datagram is read, the setpoints never reach the vehicles and they hover.
        self._pump(0.0)
        while (left := end - time.monotonic()) > 0:
            self._pump(left)
        self._supervise()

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

    # ------------------------------------------------------------------ start-up

    def start_up(self) -> float:
        """Bring every companion to NAVIGATE with the vehicles frozen at their spawn states.

        Returns the simulated time it took. From the ground, the vehicles are
        armed and take off first (as an operator would) and do move.
        """
        self.companions.start(self._mission_file, self.resolved.seed, self._base_port, self.net.ports)
        wall_end = time.monotonic() + self.options.startup_timeout_s
        worded: set[int] = set()
        if self.options.from_ground:
            self._launch()
        self._advance(move=self.options.from_ground)
        while True:
            if time.monotonic() > wall_end:
                stuck = {int(s): ph for s, ph in zip(self.sysid, self.phases(), strict=True)
                         if ph != PHASE_NAVIGATE}
                raise SwarmError(f"companions not navigating after {self.options.startup_timeout_s:g} s "
                                 f"(sysid: phase) {stuck}; see {self.companions.logs}")
            # Escapes of the frozen start-up do not count; those of the barrier that ends it
            # do: the first tick is flown with its setpoints.
            self.referee.escapes.take(self.referee.escape_reports())
            self._barrier(STARTUP_DEADLINE_S)
            if not self.options.from_ground:
                self._engage_in_flight(worded)
            if all(ph == PHASE_NAVIGATE for ph in self.phases()) and \
                    all(v.last_setpoint_boot_ms == self._boot_ms for v in self.host.vehicles):
                return self.clock()
            self._advance(move=self.options.from_ground)

    def _engage_in_flight(self, worded: set[int]) -> None:
        """The vehicles start flying in the companions' mode, as if the operator had flown them there
        and then started the companions. A companion that comes up so waits for the operator's word
        (docs/mavlink.md "Start in flight"); the harness gives it as an operator would, FCS_ENGAGE = 1
        from its ground station, once to each companion that waits in ENGAGE."""
        for veh in self.host.vehicles:
            if veh.companion_phase == PHASE_ENGAGE and veh.sysid not in worded:
                msg = mavlink.MAVLink_param_set_message(veh.sysid, COMPANION_COMPID, b"FCS_ENGAGE", 1.0,
                                                        mavlink.MAV_PARAM_TYPE_REAL32)
                veh.forward(bytes(msg.pack(self._gcs)))
                worded.add(veh.sysid)
        self.host.flush()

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

    # ------------------------------------------------------------------ the run

    def fly(self, duration_s: float, record: bool = True,
            progress: Callable[[float], None] | None = None) -> RunResult:
        """Fly the mission for ``duration_s`` simulated seconds (after start-up) and score it."""
        wall0 = time.perf_counter()
        boot0 = self.start_up()
        log.info("all %d companions navigating after %.1f simulated s of start-up", len(self.vehicles), boot0)
        score = Scorecard(self.resolved, self.vehicles, record)
        referee = self.referee
        missed = [0, 0]
        ticks = 0
        t = 0.0
        realtime0 = time.monotonic()
        prev_vel = np.array([s.vel_ne_mps for s in self.host.states()])
        self._flying, self._flight_clock0 = True, self.clock()
        usage0 = self.companions.usage()
        self.observer.phases(0.0, self._companion_phases())
        while t < duration_s - 1e-9:
            # A fault at time T is in effect from the step that reaches T on.
            self._apply_faults((ticks + 1) * self.dt)
            # The step's attack datagrams, and the drift its position reports carry.
            self.faults.send_due((ticks + 1) * self.dt)
            self._advance(move=True)
            ticks += 1
            t = ticks * self.dt
            states = self.host.states()
            pos = np.array([s.pos_ne_m for s in states])
            vel = np.array([s.vel_ne_mps for s in states])
            # The tick is scored and recorded with the task data (limits, membership, path) the
            # vehicles flew it with, before the referee's updates at t, which apply from the next
            # step on: the batch engine's order.
            active = self.joined & score.running()
            score.add_tick(t, pos, vel, prev_vel, active, referee, referee.flown_escapes(active))
            self.observer.tick(t, pos, vel, self.joined, [v.stats.setpoints for v in self.host.vehicles])
            self.observer.phases(t, self._companion_phases())
            prev_vel = vel
            if progress is not None and ticks % max(1, round(10.0 / self.dt)) == 0:
                progress(t)
            if self.mission.sim.stop_when_finished and not score.running().any():
                break
            self.joined = self.join_s <= t + 1e-9  # newcomers are on the air from this tick on
            done, forms = referee.judge(t, pos, vel, self.joined & score.running())
            self._wait.forms_expected |= forms
            score.finished(t, done)
            if self.options.realtime:
                self._pace(realtime0, t)
            else:
                r, s = self._barrier(self.options.deadline_s)
                missed[0] += r
                missed[1] += s
        metrics, finish = score.result(self.sysid)
        flight = self._flight(t, usage0)
        for veh in self.host.vehicles:
            for violation in veh.safety.violations:
                log.error("safety invariant broken: %s", violation)
        if metrics.escapes is None:
            log.warning("escapes not measured: some ticks came without every companion's FCS_ESC "
                        "(never heard from sysids %s)", referee.silent())
        settings = {**self._settings(duration_s, boot0, missed), "flight": flight}
        return RunResult(metrics=metrics, settings=settings,
                         finish_time_s=finish, ticks=ticks, wall_s=time.perf_counter() - wall0,
                         trajectory=score.trajectory, sysid=self.sysid, formation=referee.formation.copy())

    def _flight(self, flown_s: float, usage0: list[tuple[float, float]]) -> dict[str, Any]:
        """Whole-flight figures per sysid: the longest setpoint gap, the companions' CPU time over the
        flight and peak memory (from /proc, start-up excluded from the CPU), and the minimum separation."""
        usage1 = self.companions.usage()
        sysids = [str(s) for s in self.sysid]
        gaps = np.round(self.observer.max_setpoint_gap_s, 3).tolist()
        return {"flown_s": round(flown_s, 3), "min_separation_m": _rounded(self.observer.min_separation_m),
                "max_setpoint_gap_s": dict(zip(sysids, gaps, strict=True)),
                "companion_cpu_s": {s: round(b[0] - a[0], 3)
                                    for s, a, b in zip(sysids, usage0, usage1, strict=True)},
                "companion_peak_rss_mb": {s: round(b[1], 1) for s, b in zip(sysids, usage1, strict=True)}}

    def _settings(self, duration_s: float, startup_s: float, missed: list[int]) -> dict[str, Any]:
        """How the run was flown, for its result files."""
        o = self.options
        return {"mission": self.mission.name, "seed": self.resolved.seed, "n_vehicles": len(self.vehicles),
                "duration_s": duration_s, "dt_s": self.dt, "engine": "swarm", "lockstep": not o.realtime,
                "personality": o.personality, "from_ground": o.from_ground, "response": o.response,
                "netem": dataclasses.asdict(o.netem), "startup_s": startup_s,
                "missed_relays": missed[0], "missed_setpoints": missed[1],
                "netem_stats": self.net.stats.as_dict(), "task_updates_sent": self.referee.updates_sent,
                "faults": self.observer.report(), "companion_exits": self.observer.exits,
                "companion_phase_changes": self.observer.phase_changes,
                "invariants": summarise([v.safety for v in self.host.vehicles]),
                "params": dataclasses.asdict(self.resolved.params), "sim": self.mission.sim.model_dump()}


def _rounded(x: float) -> float | None:
    return round(x, 3) if np.isfinite(x) else None


def run_swarm(mission: Mission, out: Path, *, seed: int | None = None, duration_s: float | None = None,
              options: SwarmOptions | None = None, record: bool = True,
              progress: Callable[[float], None] | None = None) -> RunResult:
    """Fly ``mission`` with one companion process per vehicle; logs and tlogs go to ``out``."""
    options = options or SwarmOptions()
    resolved = resolve(mission, seed)
    mission_file = write_companion_mission(mission, out)
    with SwarmRun(resolved, mission_file, options, out) as run:
        return run.fly(mission.sim.duration_s if duration_s is None else duration_s, record, progress)
