"""The companion daemon: one vehicle's FCM row between its autopilot and the swarm.

The :class:`Daemon` is the per-vehicle state machine (phases, failsafes, the
control tick); it reads and writes two :class:`~fcs_companion.mavlink.link.Channel`
objects and reads time from an injected :class:`Clock`, so tests drive it with
in-memory links and a manual clock. :func:`serve` is the event loop around it:
one ``selectors`` loop over the links' descriptors, sleeping until data or the
next timer, never busy-waiting.

Phases (docs/mavlink.md)::

    WAIT_AUTOPILOT -> PRESTREAM -> ENGAGE -> NAVIGATE -> FINISHED
         ^   |            (any of these, heartbeat lost > 3 s) -> LOST -> WAIT_AUTOPILOT
         |   '-- (NAVIGATE / FINISHED(hold), mode changed by someone else or disarmed) -> OVERRIDDEN

Lock-step (``lockstep=True``): the clock is a :class:`SimClock` advanced only
by SYSTEM_TIME on the autopilot link; on each one the daemon drains both links,
sets the clock to its ``time_boot_ms`` and runs the control tick, whose setpoint
carries that same ``time_boot_ms``.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import enum
import functools
import logging
import math
import os
import selectors
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from fcs_companion.clock import Clock, ManualClock, WallClock
from fcs_companion.core import FcsParams, compute_accelerations, hold_accelerations, plant_step, saturate
from fcs_companion.core.reference import ReferenceVelocity, resync_ticks
from fcs_companion.errors import MissionError
from fcs_companion.mavlink.autopilots import ArduPilotLayout, AutopilotStrategy, detect
from fcs_companion.mavlink.clockrate import ClockRate
from fcs_companion.mavlink.limits import SourceBuckets
from fcs_companion.mavlink.link import Channel, mavlink
from fcs_companion.mavlink.packets import (
    AUTOPILOT_COMPID,
    COMPANION_COMPID,
    PacketError,
    Setpoint,
    VehicleState,
    companion_heartbeat,
    decode_formation,
    decode_global_position,
    escape_count_message,
    formation_message,
    relay_global_position,
    set_message_interval,
    setpoint_message,
    statustext,
)
from fcs_companion.mavlink.params import TaskController, TaskState
from fcs_companion.mavlink.peers import PeerArrays, PeerTable, SilentPeerModel, is_utc
from fcs_companion.mavlink.restart import StartInFlight
from fcs_companion.mavlink.sdnotify import SystemdNotifier
from fcs_companion.mavlink.watchdog import (
    ON_TIME_PERIODS,
    OVERRUN_PERIODS,
    RECOVER_PERIODS,
    TickWatchdog,
    Verdict,
)
from fcs_companion.mission import ResolvedMission
from fcs_companion.mission.model import sysid_ranges

__all__ = ["Clock", "Daemon", "DaemonConfig", "ManualClock", "Phase", "SimClock", "WallClock", "serve"]

log = logging.getLogger(__name__)


class SimClock:
    """Lock-step simulated time: the last SYSTEM_TIME.time_boot_ms, starting at 0."""

    def __init__(self) -> None:
        self.ms = 0

    def monotonic(self) -> float:
        return self.ms / 1000.0

    def set_ms(self, ms: int) -> None:
        if ms < self.ms:
            raise ValueError("simulated time cannot go back")
        self.ms = int(ms)


class Phase(enum.IntEnum):
    """The daemon's phases; the value is sent as the companion HEARTBEAT's custom_mode."""

    WAIT_AUTOPILOT = 0
    PRESTREAM = 1
    ENGAGE = 2
    NAVIGATE = 3
    FINISHED = 4
    LOST = 5
    OVERRIDDEN = 6


_PHASE_CODES = frozenset(p.value for p in Phase)

_ESS_RATE_HZ = 2.0  # EXTENDED_SYS_STATE, asked for by the daemon itself
_LATENCY_SAMPLES = 10_000  # the last ~17 minutes of own-position-triggered ticks at 10 Hz
# One read of the swarm link takes at most this many bytes and this share of a control period,
# so a flood of swarm traffic cannot hold up the next own position and setpoint.
_SWARM_READ_BYTES = 1 << 20
_SWARM_READ_SHARE = 0.25
# Per peer sysid: positions (a peer sends one per period) and other messages handled
# (FCS_FORM, parameters: a few a second), each with a second's burst.
_POSITIONS_PER_PERIOD = 4.0
_OTHERS_PER_S = 20.0
_CHANNEL_COUNTERS = ("bad_data", "bad_prefix", "bad_crc", "bad_flags", "truncated", "unknown_message",
                     "read_cut", "shed", "unsigned_rejected", "bad_signature", "old_timestamp",
                     "future_timestamp", "streams_full")

# The finished vehicle's hold (docs/mavlink.md, "Hold"): it keeps clear of vehicles closer than
# HOLD_SEPARATION_RADII escape radii (the FCM's separation with that radius, and its escape system),
# and otherwise flies a reference that brakes at Amax to the point where it stops, with a proportional
# pull towards that reference (the strategy's gain) where the autopilot does not close position itself.
HOLD_SEPARATION_RADII = 2.0
HOLD_PULL_MPS = 2.0  # largest pull towards the reference [m/s]
HOLD_REST_MPS = 0.2  # slower than this once V_ref is zero: the vehicle is at rest, and held there [m/s]
# ... or advancing along its brake slower than HOLD_REST_MPS, and slower than this in all: the velocity
# estimate's bias at rest (PX4 SIH's read up to 0.6 m/s with the vehicle still) [m/s].
HOLD_REST_BIAS_MPS = 0.6
# At rest, no pull this close to the point: PX4 SIH's position and velocity estimates wander apart by
# 0.5 m (and 0.5 m/s) at rest, and a pull on that chased the estimate at 0.4-0.6 m/s for seconds.
# (Not while stopping: there the full pull is what unwinds the autopilot's integrator.)
HOLD_DEADBAND_M = 1.0
# Navigating, PX4's velocity loop drifts off the track V_ref would fly (3 m across a 300 m path on
# PX4 SIH); the pull back onto it acts only beyond this, so the position fields' centimetres are not
# chased and a vehicle that flies its setpoints gets none [m].
TRACK_DEADBAND_M = 0.15
# The z target's trim (an autopilot whose local frame's origin is not the mission's) stays within this;
# a larger gap is a misconfigured origin, which no trim should hide [m].
ALT_TRIM_MAX_M = 3.0
# Level: climbing or sinking slower than this. The trim integrates only then, and engaging waits for it
# (or ENGAGE_ALT_BAND_M) [m/s].
ALT_TRIM_LEVEL_MPS = 0.2
ENGAGE_ALT_BAND_M = 0.3  # engaging waits for a climb to settle unless this close to the formation altitude

_SEVERITY = {Phase.LOST: mavlink.MAV_SEVERITY_WARNING, Phase.OVERRIDDEN: mavlink.MAV_SEVERITY_WARNING}


@dataclass(frozen=True, slots=True)
class DaemonConfig:
    """How one daemon runs (the mission gives everything else)."""

    sysid: int
    """The vehicle's sysid (autopilot and companion share it)."""
    lockstep: bool = False
    """Simulated time from SYSTEM_TIME (SITL harness) instead of the wall clock."""
    engage: bool = True
    """Initial FCS_ENGAGE: the companion may request OFFBOARD/GUIDED itself."""
    position_timeout_s: float = 1.0
    """Own and peer positions older than this are stale [s]."""
    heartbeat_timeout_s: float = 3.0
    """Autopilot heartbeat older than this: LOST [s]."""
    prestream_s: float = 1.5
    """Setpoints streamed this long before the mode may be requested (PX4 wants > 1 s) [s]."""
    engage_altitude_tolerance_m: float = 2.0
    """The companion requests the mode only this close to the formation altitude [m]."""
    retry_s: float = 1.0
    """Period of re-sent requests (mode, message interval, end action) [s]."""
    end_action_retries: int = 5
    """End-action commands sent before giving up and holding."""
    ardupilot_layout: ArduPilotLayout = "velocity-accel"
    """ArduPilot setpoint layout: 0x0C07 (default) or accel-only 0x0C3F."""
    max_speed_mps: float | None = None
    """Physical maximum speed for plausibility checks; default 1.5 x the mission's largest Vmax + 5."""
    stats_period_s: float = 10.0
    """Period of the counters' log line [s]."""
    escape_status_period_s: float = 5.0
    """Shortest time between two escape STATUSTEXTs (FCS_ESC reports every escape) [s]."""
    gcs_sysids: tuple[int, ...] = (255,)
    """The ground stations whose PARAM_* the task controller obeys."""


def _max_vmax(resolved: ResolvedMission) -> float:
    vm = [v.vmax_mps for v in resolved.vehicles]
    for f in resolved.mission.formations:
        lim = f.vehicles.vmax_mps
        vm.append(max(lim) if isinstance(lim, tuple) else float(lim))
    return max(vm, default=10.0)


class Daemon:
    """One vehicle's companion: phases, failsafes, the FCM row and the task controller.

    Args:
        resolved: the mission resolved for the run's seed.
        config: daemon settings.
        autopilot: channel to the own autopilot.
        swarm: channel to the shared swarm link.
        clock: time source (a :class:`SimClock` when ``config.lockstep``).
        wall_clock: real time, only used in lock-step to announce the
            companion (HEARTBEAT) before simulated time starts.

    Raises:
        MissionError: the sysid is not in the mission.
    """

    def __init__(self, resolved: ResolvedMission, config: DaemonConfig, autopilot: Channel, swarm: Channel,
                 clock: Clock, wall_clock: Clock | None = None) -> None:
        self.resolved = resolved
        self.config = config
        self.autopilot = autopilot
        self.swarm = swarm
        self.clock = clock
        self.wall_clock = wall_clock or WallClock()
        self.sysid = config.sysid
        mission = resolved.mission
        try:
            self.spec = resolved.vehicle(config.sysid)
        except KeyError:
            known = sysid_ranges(v.sysid for v in resolved.vehicles)
            raise MissionError([f"sysid {config.sysid} is not a vehicle of mission {mission.name!r} "
                                f"(its sysids: {known})"]) from None
        if config.lockstep and not isinstance(clock, SimClock):
            raise ValueError("lock-step needs a SimClock")
        self.dt_s = resolved.params.dt_s
        self.max_speed_mps = config.max_speed_mps or 1.5 * _max_vmax(resolved) + 5.0
        self.tc = TaskController(
            config.sysid,
            TaskState(params=resolved.params, vmax_mps=self.spec.vmax_mps, amax_mps2=self.spec.amax_mps2,
                      formation=self.spec.formation, guide_path=self.spec.guide_path, engage=config.engage),
            n_formations=len(mission.formations), n_paths=len(resolved.paths), on_change=self._on_task_change,
            gcs_sysids=config.gcs_sysids)
        self._limits_by_sysid = np.full((256, 2), np.nan)
        """(Vmax, Amax) of every vehicle the mission lists, by sysid; NaN for the others."""
        for v in resolved.vehicles:
            self._limits_by_sysid[v.sysid] = (v.vmax_mps, v.amax_mps2)
        known_formations = {v.sysid: v.formation for v in resolved.vehicles}
        silent = SilentPeerModel(hold_s=mission.companion.silent_peer_hold_s,
                                 dead_reckoning_s=mission.companion.silent_peer_dead_reckoning_s)
        self.peers = PeerTable(resolved.frame, config.sysid, known_formations,
                               closed=mission.closed_swarm, n_formations=len(mission.formations),
                               max_speed_mps=self.max_speed_mps, timeout_s=config.position_timeout_s,
                               move_on=not config.lockstep,
                               buckets=SourceBuckets(_POSITIONS_PER_PERIOD / self.dt_s,
                                                     _POSITIONS_PER_PERIOD / self.dt_s),
                               silent=silent, limits=self._limits_by_sysid)
        self._other_buckets = SourceBuckets(_OTHERS_PER_S, _OTHERS_PER_S)
        self.strategy: AutopilotStrategy | None = None
        self.phase = Phase.WAIT_AUTOPILOT
        self.phase_since_s = clock.monotonic()
        self._t0 = 0.0 if config.lockstep else clock.monotonic()
        # autopilot
        self.hb_rx_s: float | None = None
        self.hb_mode: tuple[int, int] = (0, 0)
        self.in_mode = False
        self._hb_seen = False  # in_mode holds a heartbeat's word (a change of it is someone's switch)
        self.own: VehicleState | None = None
        self.own_rx_s: float | None = None
        self._last_relay_s = -math.inf
        self._last_time_relay_s = -math.inf
        self._time_relay: Any = None
        """The SYSTEM_TIME that goes out with the next position relay (None: none due)."""
        self._contact_holding = False
        self._utc_seen = False
        self._time_tries = 0
        # navigation
        self.trigger_index = 0
        self.laps = 0
        self.vref = ReferenceVelocity(1, resync_ticks(self.dt_s))
        """The own reference velocity V_ref, sent as the velocity setpoint (core/reference.py)."""
        self._fcm_last_tick = False
        """The last tick sent the FCM's setpoint: V_ref restarts from the measured velocity otherwise."""
        self._cross_track_max_m = 0.0
        """The largest offset across V_ref from the track it commanded, while navigating [m]."""
        self._path_dev_max_m = 0.0
        """The largest distance from the guide path while navigating [m]."""
        self._outside_corridor = False
        """Navigating farther than Rtp from the guide path, and said so (cleared back inside)."""
        self._hold_ref_ne_m: np.ndarray | None = None
        """The hold's reference position: V_ref integrated while it brakes, then the point where it
        stopped (None: not holding, or pushed aside by a peer)."""
        self._hold_pull_mps = np.zeros(2)
        """The last tick's pull onto the hold's reference [m/s]."""
        self._hold_bias_mps: np.ndarray | None = None
        """The fading pull kept since the vehicle came to rest (None: not at rest yet)."""
        self._hold_brake_dir: np.ndarray | None = None
        """Unit vector of V_ref as the hold's brake began (None: V_ref was already at rest)."""
        self._wait_reason = ""
        self._ess_seen = False
        self._ess_tries = 0
        self.engaged_once = False
        self.start_in_flight = StartInFlight(mission.companion.reengage_after_restart)
        self._stale = False
        self._mode_next_s = -math.inf
        self._interval_next_s = -math.inf
        self._interval_acked = False
        self._interval_tries = 0
        self.end_action = self._formation_end_action()
        self._handed_off = False
        self._end_tries = 0
        self._end_next_s = -math.inf
        self._end_command: int | None = None
        # timers
        self._lockstep_started = False
        self._next_tick_s = clock.monotonic()
        self._last_tick_s = -math.inf
        self._last_tick_by_timer = False
        self.watchdog = TickWatchdog(self.dt_s, enabled=not config.lockstep)
        self.clock_rate = ClockRate()
        """The autopilot clock's rate against ours (wall clock only): a sped-up SITL is not flown."""
        self._own_arrived = False
        """An own position has arrived that no tick has used yet."""
        self._arrival_wake_s = 0.0
        """Wall time of the wake-up that read the oldest such position [s]."""
        self._next_second_s = clock.monotonic()
        self._next_stats_s = clock.monotonic() + config.stats_period_s
        self._next_wall_hb_s = -math.inf
        self._next_escape_status_s = -math.inf
        self.counters: dict[str, int] = {
            "ticks": 0, "setpoints": 0, "escapes": 0, "relays": 0, "time_relays": 0, "contact_holds": 0,
            "mode_requests": 0, "corridor_exits": 0,
            "autopilot_rejected": 0, "autopilot_foreign": 0, "unknown_autopilot": 0, "tick_errors": 0,
            "handler_errors": 0, "lockstep_time_backwards": 0, "param_replies": 0, "swarm_rate_limited": 0,
        }
        self.statustexts: list[str] = []
        """Every phase/status text sent (for tests and the final log line)."""
        self._kernel_drops_said: dict[str, int] = {}
        """Each link's kernel drop count at the last warning about them."""
        self._latency_s: collections.deque[float] = collections.deque(maxlen=_LATENCY_SAMPLES)
        """Wall time from the wake-up that read an own position to its setpoint sent [s] (wall clock
        only): the daemon's own latency, without the operating system's wake-up delay."""
        self._latency_cpu_s: collections.deque[float] = collections.deque(maxlen=_LATENCY_SAMPLES)
        """The CPU time this process spent over the same span [s]: the latency without pre-emption."""
        self._arrival_cpu_s = 0.0
        self._alt_trim_m = 0.0
        """What the z target adds to the formation altitude [m] (``AutopilotStrategy.alt_trim_per_s``)."""

    # ------------------------------------------------------------------ time

    def now(self) -> float:
        return self.clock.monotonic()

    def boot_ms(self) -> int:
        """time_boot_ms of what we send (lock-step: exactly the simulated clock)."""
        if isinstance(self.clock, SimClock):
            return self.clock.ms
        return max(0, round((self.clock.monotonic() - self._t0) * 1000.0))

    # ------------------------------------------------------------------ helpers

    def _formation_end_action(self) -> Literal["hold", "land", "rtl", "mission"]:
        return self.resolved.mission.formations[self.tc.state.formation].end_action

    @property
    def altitude_target_m(self) -> float:
        """The own formation's altitude above the mission origin [m]."""
        return float(self.resolved.mission.formations[self.tc.state.formation].altitude_m)

    def _update_alt_trim(self, now: float) -> None:
        """Integrate the gap between the formation altitude and the measured one into the z target.

        Only while the vehicle flies our setpoints, near the altitude and level: a climb, a descent
        or another mode's hold would wind the trim up (the last 2 m of a climb at 1 m/s alone add
        0.4 m), and the vehicle would overshoot once it is ours. The trim is for the offset of a
        vehicle that has come to rest at its z target, not for the way there.
        """
        assert self.strategy is not None
        if not (self.strategy.alt_trim_per_s > 0.0 and self.in_mode and self._position_fresh(now)
                and self.own is not None):
            return
        err = self.altitude_target_m - self.own.alt_m
        if abs(err) <= self.config.engage_altitude_tolerance_m and abs(self.own.vz_mps) <= ALT_TRIM_LEVEL_MPS:
            trim = self._alt_trim_m + self.strategy.alt_trim_per_s * self.dt_s * err
            self._alt_trim_m = max(-ALT_TRIM_MAX_M, min(ALT_TRIM_MAX_M, trim))

    def _at_altitude(self) -> bool:
        """Near the formation altitude: the take-off is over (never take a vehicle mid-climb)."""
        return self.own is not None and abs(self.own.alt_m - self.altitude_target_m) \
            <= self.config.engage_altitude_tolerance_m

    def _position_fresh(self, now: float) -> bool:
        return self.own_rx_s is not None and now - self.own_rx_s <= self.config.position_timeout_s

    def _heartbeat_fresh(self, now: float) -> bool:
        return self.hb_rx_s is not None and now - self.hb_rx_s <= self.config.heartbeat_timeout_s

    def _status(self, text: str, severity: int = mavlink.MAV_SEVERITY_NOTICE) -> None:
        msg = statustext(text, severity)
        self.autopilot.send(msg, COMPANION_COMPID)
        self.swarm.send(msg, COMPANION_COMPID)
        self.statustexts.append(text)

    def _set_phase(self, phase: Phase, reason: str) -> None:
        if phase == self.phase:
            return
        old = self.phase
        self.phase = phase
        self.phase_since_s = self.now()
        log.log(logging.WARNING if phase in _SEVERITY else logging.INFO,
                "phase %s -> %s: %s", old.name, phase.name, reason)
        self._status(f"FCS {phase.name}: {reason}", _SEVERITY.get(phase, mavlink.MAV_SEVERITY_NOTICE))
        self._send_heartbeat()

    def _send_heartbeat(self) -> None:
        hb = companion_heartbeat(int(self.phase))
        self.autopilot.send(hb, COMPANION_COMPID)
        self.swarm.send(hb, COMPANION_COMPID)

    def _formation(self) -> Any:
        return formation_message(self.boot_ms(), self.tc.state.formation)

    def _send_formation(self) -> None:
        self.swarm.send(self._formation(), COMPANION_COMPID)

    def _send_escapes(self) -> None:
        # On the autopilot link, which a ground station hears through the autopilot (and the SITL
        # harness's emulated vehicle reads); the swarm link carries only what the peers use.
        self.autopilot.send(escape_count_message(self.boot_ms(), self.counters["escapes"]), COMPANION_COMPID)

    def _on_escape(self, now: float) -> None:
        """The escape system replaced this tick's acceleration: count it and report the count at once
        (before the tick's setpoint), and say so in a STATUSTEXT at most every escape_status_period_s."""
        self.counters["escapes"] += 1
        self._send_escapes()
        if now >= self._next_escape_status_s:
            self._next_escape_status_s = now + self.config.escape_status_period_s
            log.info("escape: %d since start", self.counters["escapes"])
            self._status(f"FCS escape: {self.counters['escapes']} since start", mavlink.MAV_SEVERITY_WARNING)

    def _send_setpoint(self, sp: Setpoint) -> None:
        self.autopilot.send(setpoint_message(self.sysid, self.boot_ms(), sp), COMPANION_COMPID)
        self.counters["setpoints"] += 1

    # ------------------------------------------------------------------ the loop's entry points

    def start(self) -> None:
        """Announce the companion (first HEARTBEAT, FCS_FORM)."""
        log.info("companion sysid %d: formation %d (%s), guide path %d, Vmax %.2f m/s, Amax %.2f m/s^2, "
                 "altitude %.1f m, %s", self.sysid, self.tc.state.formation,
                 self.resolved.mission.formations[self.tc.state.formation].name, self.tc.state.guide_path,
                 self.tc.state.vmax_mps, self.tc.state.amax_mps2, self.altitude_target_m,
                 "lock-step" if self.config.lockstep else f"{1 / self.dt_s:g} Hz wall clock")
        self._status(f"FCS {self.phase.name}: companion up")
        self._announce()
        self._send_escapes()
        self._next_wall_hb_s = self.wall_clock.monotonic() + 1.0

    def service(self) -> float | None:
        """Handle everything waiting on both links and every due timer.

        Returns:
            seconds until the next timer is due (None: nothing is timed, wait for data).
        """
        wake_s = self.wall_clock.monotonic()
        wake_cpu_s = time.thread_time()
        held = self._own_arrived
        self._drain_autopilot()
        if self._own_arrived and not held:
            self._arrival_wake_s, self._arrival_cpu_s = wake_s, wake_cpu_s
        if self.config.lockstep:
            self._drain_swarm()  # the harness delivered the peers of this tick before SYSTEM_TIME
            if not self._lockstep_started:  # announce ourselves until simulated time starts
                wall = self.wall_clock.monotonic()
                if wall >= self._next_wall_hb_s:
                    self._send_heartbeat()
                    self._next_wall_hb_s = wall + 1.0
                return max(0.0, self._next_wall_hb_s - wall)
            return None
        # A fresh own position triggers the tick at once (latency = processing time); the
        # timer stays as the fallback that keeps setpoints flowing when positions stop. No two
        # position-triggered ticks are less than half a period apart (a burst of positions must
        # not burst setpoints): a position held back by that waits half a period after the last
        # tick, not for the fallback timer. A position just after a timer tick is never held
        # back, or the timer could stay ahead of every position and its phase be the latency.
        now = self.now()
        if self._own_arrived and (self._last_tick_by_timer or now >= self._last_tick_s + 0.5 * self.dt_s):
            self._own_arrived = False
            sent = self.counters["setpoints"]
            self._run_timers(tick=True)
            self._next_tick_s = now + 1.5 * self.dt_s
            if self.counters["setpoints"] > sent:
                self._latency_s.append(self.wall_clock.monotonic() - self._arrival_wake_s)
                self._latency_cpu_s.append(time.thread_time() - self._arrival_cpu_s)
        else:
            self._run_timers(tick=None)
        # The peers are read after the tick, off the latency path, in the same wake-up: on this
        # kind of machine a wake-up of its own costs more CPU than the reading. The tick uses
        # the table as the last wake-up left it, each peer moved on to the tick's time
        # (PeerTable.fresh), so the later reading costs the FCM no staleness.
        self._drain_swarm()
        # The once-a-second work (HEARTBEAT, FCS_FORM, ...) rides on the next tick's wake-up,
        # at most 1.5 periods late, instead of a wake-up of its own (see the note above).
        next_s = self._next_tick_s
        if self._own_arrived:
            next_s = min(next_s, self._last_tick_s + 0.5 * self.dt_s)
        return max(0.0, next_s - self.now())

    def shutdown(self, reason: str = "shutdown") -> None:
        """Tell the autopilot side we stop (STATUSTEXT) and log the counters."""
        try:
            self._status(f"FCS stopping: {reason}", mavlink.MAV_SEVERITY_WARNING)
        except Exception as exc:  # shutting down over a broken link is fine
            log.debug("final STATUSTEXT failed: %s", exc)
        self._log_stats("final")

    # ------------------------------------------------------------------ links

    def _drain_autopilot(self) -> None:
        for msg in self.autopilot.receive():
            try:
                self._on_autopilot(msg)
            except Exception:
                self.counters["handler_errors"] += 1
                log.exception("error handling %s from the autopilot link", msg.get_type())

    def _drain_swarm(self) -> None:
        positions, others = self.swarm.receive_batch(_SWARM_READ_BYTES, _SWARM_READ_SHARE * self.dt_s)
        for msg in others:
            try:
                self._on_swarm(msg)
            except Exception:
                self.counters["handler_errors"] += 1
                log.exception("error handling %s from the swarm link", msg.get_type())
        # The peers' positions, the bulk of the traffic, are judged and stored in one pass.
        try:
            self.peers.offer(positions, self.now())
        except Exception:
            self.counters["handler_errors"] += 1
            log.exception("error handling %d GLOBAL_POSITION_INT from the swarm link", len(positions))

    def _on_autopilot(self, msg: Any) -> None:
        mtype = msg.get_type()
        src, comp = msg.get_srcSystem(), msg.get_srcComponent()
        if mtype in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"):
            self._on_param(msg, self.autopilot)
            return
        if src != self.sysid or comp != AUTOPILOT_COMPID:
            self.counters["autopilot_foreign"] += 1
            return
        if mtype == "HEARTBEAT":
            self._on_heartbeat(msg)
        elif mtype == "GLOBAL_POSITION_INT":
            self._on_own_position(msg)
        elif mtype == "SYSTEM_TIME":
            self._on_system_time(msg)
        elif mtype == "COMMAND_ACK":
            self._on_command_ack(msg)
        elif mtype == "EXTENDED_SYS_STATE":
            self._ess_seen = True
            self.start_in_flight.on_extended_sys_state(int(msg.landed_state))
        elif mtype == "STATUSTEXT":
            log.debug("autopilot: %s", getattr(msg, "text", ""))

    def _on_swarm(self, msg: Any) -> None:
        mtype = msg.get_type()
        if mtype not in ("HEARTBEAT", "NAMED_VALUE_INT", "SYSTEM_TIME", "PARAM_REQUEST_LIST",
                         "PARAM_REQUEST_READ", "PARAM_SET"):
            return
        now = self.now()
        if not self._other_buckets.take_one(int(msg.get_srcSystem()), now):
            self.counters["swarm_rate_limited"] += 1
            return
        if mtype == "NAMED_VALUE_INT":
            try:
                form = decode_formation(msg)
            except PacketError:
                self.peers.rejected["bad_formation"] += 1
                return
            if form is not None:
                self.peers.on_formation(int(msg.get_srcSystem()), form, now)
        elif mtype == "HEARTBEAT":
            self._on_peer_heartbeat(msg, now)
        elif mtype == "SYSTEM_TIME":
            self.peers.on_peer_time(int(msg.get_srcSystem()), int(msg.get_srcComponent()),
                                    int(msg.time_unix_usec), int(msg.time_boot_ms))
        elif mtype in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"):
            self._on_param(msg, self.swarm)

    def _on_peer_heartbeat(self, msg: Any, now: float) -> None:
        """A peer companion's phase (its HEARTBEAT's custom_mode). Ground stations' and autopilots'
        HEARTBEATs on the swarm link carry none."""
        if (msg.get_srcComponent() != COMPANION_COMPID or msg.type != mavlink.MAV_TYPE_ONBOARD_CONTROLLER
                or msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID):
            return
        code = int(msg.custom_mode)
        self.peers.on_peer_phase(int(msg.get_srcSystem()), code, now,
                                 valid=code in _PHASE_CODES)

    def _on_param(self, msg: Any, channel: Channel) -> None:
        for reply in self.tc.handle(msg, self.now()):
            channel.send(reply, COMPANION_COMPID)
            self.counters["param_replies"] += 1

    def _on_heartbeat(self, msg: Any) -> None:
        if msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID or msg.type == mavlink.MAV_TYPE_GCS:
            self.counters["autopilot_foreign"] += 1
            return
        if self.strategy is None:
            self.strategy = detect(int(msg.autopilot), self.config.ardupilot_layout)
            if self.strategy is None:
                self.counters["unknown_autopilot"] += 1
                if self.counters["unknown_autopilot"] == 1:
                    log.error("autopilot type %d is neither PX4 (12) nor ArduPilot (3); not commanding",
                              msg.autopilot)
                return
            log.info("autopilot detected: %s (controlled mode %s)", self.strategy.name,
                     self.strategy.mode_name)
            self._request_interval(self.now())
        elif int(msg.autopilot) != self.strategy.autopilot_id:
            self.counters["autopilot_rejected"] += 1
            return
        now = self.now()
        self.hb_rx_s = now
        base, custom = int(msg.base_mode), int(msg.custom_mode)
        changed = (base, custom) != self.hb_mode
        self.hb_mode = (base, custom)
        was_in_mode, self.in_mode = self.in_mode, self.strategy.is_controlled_mode(base, custom)
        if self.in_mode and not was_in_mode and self._hb_seen and self.start_in_flight.in_flight:
            self.start_in_flight.release()  # the operator selected the mode: their word, as FCS_ENGAGE
        self._hb_seen = True
        self.start_in_flight.on_heartbeat(base)
        if changed:
            log.info("autopilot mode: %s", self.strategy.describe_mode(base, custom))
        if self.phase == Phase.LOST:
            self._set_phase(Phase.WAIT_AUTOPILOT, "autopilot heartbeat back")
        controlling = self.phase == Phase.NAVIGATE or (self.phase == Phase.FINISHED and not self._handed_off)
        # A vehicle disarmed in flight (a ground station's forced disarm, the firmware's own) flies no
        # more, whatever its mode still says: it is not ours to command, re-arm or take back.
        disarmed = not base & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if controlling and (disarmed or not self.in_mode):
            if self.phase == Phase.FINISHED and self.end_action != "hold":
                # The mode change the end action asked for (or one that ends our command anyway).
                self._handed_off = True
                self._status(f"FCS end action {self.end_action}: autopilot took over")
            elif disarmed:
                self._set_phase(Phase.OVERRIDDEN, "vehicle disarmed: not commanding it")
            else:
                # Someone else (pilot, ground station, failsafe) took the vehicle: stop at once.
                self._set_phase(Phase.OVERRIDDEN, f"mode now {self.strategy.describe_mode(base, custom)}")
        self._update_phase(now)

    def _on_own_position(self, msg: Any) -> None:
        now = self.now()
        try:
            state = decode_global_position(self.resolved.frame, msg, self.max_speed_mps)
        except PacketError as exc:
            self.counters["autopilot_rejected"] += 1
            log.debug("own position rejected: %s", exc)
            return
        if (self.own is not None and self._position_fresh(now)
                and state.time_boot_ms <= self.own.time_boot_ms):
            self.counters["autopilot_rejected"] += 1
            return
        self.own = state
        self.own_rx_s = now
        self._own_arrived = True
        if not self.config.lockstep:
            self._judge_clock(state.time_boot_ms, now)
        # Relay at once (lock-step relies on it: the harness forwards before SYSTEM_TIME), with the
        # SYSTEM_TIME due for relay in the same datagram (the same signing stream: see _take_utc).
        if self.config.lockstep or now - self._last_relay_s >= 0.5 * self.dt_s:
            relays = [relay_global_position(msg)]
            if self._time_relay is not None:
                relays.append(self._time_relay)
                self._time_relay = None
                self.counters["time_relays"] += 1
            self.swarm.send_together(relays, AUTOPILOT_COMPID)
            self._last_relay_s = now
            self.counters["relays"] += 1
        self._update_phase(now)

    def _judge_clock(self, boot_ms: int, now: float) -> None:
        """Track the autopilot clock's rate; say when it starts or stops running off ours."""
        rate = self.clock_rate
        was = rate.mismatched
        rate.on_stamp(boot_ms, now)
        if rate.mismatched and not was:
            log.warning("the autopilot's clock runs at %.2fx ours (a sped-up simulator?): holding, no mode "
                        "request; a companion on the wall clock cannot follow it (run it with --lockstep)",
                        rate.rate)
            self._status(f"FCS autopilot clock {rate.rate:.1f}x ours: holding", mavlink.MAV_SEVERITY_WARNING)
        elif was and not rate.mismatched:
            log.info("the autopilot's clock runs with ours again")
            self._status("FCS autopilot clock matches ours again")

    @property
    def _holding(self) -> bool:
        """Navigation is held back: the tick watchdog tripped, or the autopilot's clock runs off ours."""
        return self.watchdog.tripped or self.clock_rate.mismatched

    def _on_system_time(self, msg: Any) -> None:
        """Our autopilot's clock: the lock-step tick, and UTC for the swarm's common time base."""
        if self.config.lockstep:
            ms = int(msg.time_boot_ms)
            if self._lockstep_started and ms <= self.clock.ms:  # type: ignore[attr-defined]
                self.counters["lockstep_time_backwards"] += 1
                return
            self._drain_swarm()  # the tick's peer relays were delivered before this SYSTEM_TIME
            self.clock.set_ms(ms)  # type: ignore[attr-defined]
        self._take_utc(msg)
        if not self.config.lockstep:
            return
        if not self._lockstep_started:
            self._lockstep_started = True
            self._next_second_s = self.now()
            self._next_stats_s = self.now() + self.config.stats_period_s
        self._run_timers(tick=True)

    def _take_utc(self, msg: Any) -> None:
        """UTC on our clock, and once a second the SYSTEM_TIME relayed to the swarm, so that peers can
        age our positions by the time they spent on the radio (docs/mavlink.md "Peer table"). It goes
        out with the next position relay, in one datagram: both are signed as (S, 1), and two
        datagrams sent together may swap places on a jittery radio, where the later timestamp would
        make the other "old"."""
        now = self.now()
        try:
            unix_us, boot_ms = int(msg.time_unix_usec), int(msg.time_boot_ms)
        except (AttributeError, TypeError, ValueError):
            self.counters["autopilot_rejected"] += 1
            return
        if not is_utc(unix_us):
            return  # no time fix yet: peers are aged by their receipt
        self._utc_seen = True
        if self.resolved.mission.companion.peer_time_base == "utc":
            self.peers.set_own_utc(unix_us, now)
        if now - self._last_time_relay_s >= 1.0 - 1e-9:
            self._time_relay = mavlink.MAVLink_system_time_message(unix_us, boot_ms)
            self._last_time_relay_s = now

    def _on_command_ack(self, msg: Any) -> None:
        cmd, result = int(msg.command), int(msg.result)
        ok = result == mavlink.MAV_RESULT_ACCEPTED
        log.log(logging.INFO if ok else logging.WARNING, "COMMAND_ACK command %d result %d", cmd, result)
        if cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL and ok:
            self._interval_acked = True
        if (self.phase == Phase.FINISHED and self._end_command == cmd and not self._handed_off and ok):
            self._handed_off = True
            self._status(f"FCS end action {self.end_action}: accepted")

    # ------------------------------------------------------------------ task controller

    def _on_task_change(self, old: TaskState, new: TaskState,
                        changes: list[tuple[str, float, float]]) -> None:
        for name, a, b in changes:
            self._status(f"FCS param {name} {a:g} -> {b:g}")
        if new.formation != old.formation:
            self._send_formation()
        if new.guide_path != old.guide_path:
            self.trigger_index, self.laps = 0, 0
            log.info("guide path %d -> %d: trigger state reset", old.guide_path, new.guide_path)
        engage_written = any(name == "FCS_ENGAGE" for name, _, _ in changes)
        if engage_written:
            self.start_in_flight.release()  # the operator's word replaces the start-in-flight judgement
        if engage_written and self.phase == Phase.OVERRIDDEN:
            self.engaged_once = False
            self._set_phase(Phase.PRESTREAM if self._heartbeat_fresh(self.now()) else Phase.WAIT_AUTOPILOT,
                            "re-armed by FCS_ENGAGE")
        if (self.phase == Phase.FINISHED and not self._handed_off and self.end_action == "hold"
                and (new.guide_path != old.guide_path or new.formation != old.formation)
                and not self._path().finished([self.trigger_index])[0]):
            self._set_phase(Phase.NAVIGATE, "new task")

    def _path(self) -> Any:
        return self.resolved.paths[self.tc.state.guide_path]

    # ------------------------------------------------------------------ timers and phases

    def _run_timers(self, tick: bool | None) -> None:
        now = self.now()
        by_timer = tick is None
        if now >= self._next_second_s:
            self._second(now)
            self._next_second_s = max(self._next_second_s + 1.0, now + 0.5)
        self._update_phase(now)
        if tick is None:
            tick = now >= self._next_tick_s
            if tick:
                self._next_tick_s += self.dt_s
                if self._next_tick_s <= now:  # fell behind: skip, do not burst
                    self._next_tick_s = now + self.dt_s
        if tick:
            self._last_tick_s = now
            self._last_tick_by_timer = by_timer
            self.counters["ticks"] += 1
            self._watch_peers(now)
            self._judge_tick(now)
            try:
                self._control_tick(now)
            except Exception:
                self.counters["tick_errors"] += 1
                log.exception("control tick failed")
        if now >= self._next_stats_s:
            self._next_stats_s = now + self.config.stats_period_s
            self._say_kernel_drops(self._log_stats("stats"))

    def _judge_tick(self, now: float) -> None:
        """The tick watchdog's verdict on this tick's start (mavlink/watchdog.py), said and logged."""
        wd = self.watchdog
        verdict = wd.on_tick(now)
        if verdict is Verdict.TRIPPED:
            log.warning("control tick %.2f s after the last one (> %g periods): hold setpoints, no mode "
                        "request, until the ticks are on time for %g periods", wd.last_gap_s, OVERRUN_PERIODS,
                        RECOVER_PERIODS)
            self._status(f"FCS tick overrun {wd.last_gap_s:.2f} s: hold until on time",
                         mavlink.MAV_SEVERITY_WARNING)
        elif verdict is Verdict.RECOVERED:
            log.info("control ticks on time (<= %g periods apart) for %g periods: back to normal",
                     ON_TIME_PERIODS, RECOVER_PERIODS)
            self._status("FCS ticks on time again: hold over")
        elif wd.tripped and wd.last_gap_s > wd.overrun_s:
            log.warning("control tick %.2f s after the last one: still holding", wd.last_gap_s)

    def status_line(self) -> str:
        """The phase, and the tick watchdog's hold if any (systemd's STATUS=)."""
        if self.clock_rate.mismatched:
            return self.phase.name + " (autopilot clock off ours: holding)"
        return self.phase.name + (" (tick overrun: holding)" if self.watchdog.tripped else "")

    def _announce(self) -> None:
        """HEARTBEAT on both links, with FCS_FORM in the same swarm datagram (one signing stream,
        (S, 191): a jittery radio cannot swap them)."""
        hb = companion_heartbeat(int(self.phase))
        self.autopilot.send(hb, COMPANION_COMPID)
        self.swarm.send_together([hb, self._formation()], COMPANION_COMPID)

    def _second(self, now: float) -> None:
        self._announce()
        self._send_escapes()
        self._request_interval(now)

    def _watch_peers(self, now: float) -> None:
        """Say which peers fell silent (an obstacle from now on) and which were dropped."""
        fell, dropped = self.peers.watch(now)
        hold_s = self.peers.drop_after_s
        for sysid in fell:
            self._status(f"FCS peer {sysid} silent: obstacle {hold_s:g} s", mavlink.MAV_SEVERITY_WARNING)
        for sysid in dropped:
            self._status(f"FCS peer {sysid} dropped: silent {hold_s:g} s")

    def _request_interval(self, now: float) -> None:
        """Ask for GLOBAL_POSITION_INT at the control rate until acknowledged, and whenever it is stale;
        and for EXTENDED_SYS_STATE (the landed state engaging waits for) until one arrives."""
        if now < self._interval_next_s:
            return
        unacked = not self._interval_acked and self._interval_tries < 10
        if unacked or not self._position_fresh(now):
            self.autopilot.send(set_message_interval(self.sysid, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                                                     1.0 / self.dt_s), COMPANION_COMPID)
            self._interval_next_s = now + self.config.retry_s
            self._interval_tries += 1
        if not self.config.lockstep and not self._utc_seen and self._time_tries < 10:
            # UTC for the common time base; in lock-step the harness's SYSTEM_TIME is the tick itself.
            self.autopilot.send(set_message_interval(self.sysid, mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, 1.0),
                                COMPANION_COMPID)
            self._interval_next_s = now + self.config.retry_s
            self._time_tries += 1
        if not self._ess_seen and self._ess_tries < 10:
            self.autopilot.send(set_message_interval(self.sysid, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
                                                     _ESS_RATE_HZ), COMPANION_COMPID)
            self._interval_next_s = now + self.config.retry_s
            self._ess_tries += 1

    def _update_phase(self, now: float) -> None:
        cfg = self.config
        hb_fresh = self._heartbeat_fresh(now)
        phase = self.phase
        silent = phase in (Phase.WAIT_AUTOPILOT, Phase.LOST, Phase.OVERRIDDEN) or (
            phase == Phase.FINISHED and self._handed_off)
        if not silent and not hb_fresh:
            self._set_phase(Phase.LOST, f"autopilot heartbeat lost > {cfg.heartbeat_timeout_s:g} s")
            return
        if phase == Phase.WAIT_AUTOPILOT:
            if hb_fresh and self._position_fresh(now) and self.strategy is not None:
                self._set_phase(Phase.PRESTREAM, "autopilot and position ok")
            return
        if phase == Phase.PRESTREAM:
            if now - self.phase_since_s >= cfg.prestream_s:
                self._set_phase(Phase.ENGAGE, self._engage_reason())
            return
        if phase == Phase.ENGAGE:
            waiting = self._flight_wait() or self._climb_wait()
            self._say_wait(waiting)
            # A vehicle already flying when the companion came up waits for the operator's word (holds_back).
            if self.in_mode and not waiting and not self.start_in_flight.holds_back:
                self.engaged_once = True
                self._stale = False
                self._set_phase(Phase.NAVIGATE, f"{self._mode_name()} active")
            elif (self.tc.state.engage and not self.engaged_once and self.strategy is not None
                  and not self.in_mode and not self.start_in_flight.holds_back and not self._holding
                  and now >= self._mode_next_s and not waiting):
                self.autopilot.send(self.strategy.mode_request(self.sysid), COMPANION_COMPID)
                self.counters["mode_requests"] += 1
                self._mode_next_s = now + cfg.retry_s
                log.info("requesting %s", self._mode_name())
            return
        if phase == Phase.NAVIGATE:
            fresh = self._position_fresh(now)
            if not fresh and not self._stale:
                self._stale = True
                log.warning("own position stale: braking to hover")
                self._status("FCS own position stale: braking", mavlink.MAV_SEVERITY_WARNING)
            elif fresh and self._stale:
                self._stale = False
                self._status("FCS own position back: navigating")
            return
        if phase == Phase.FINISHED:
            self._advance_end_action(now)

    def _flight_wait(self) -> str:
        """What the vehicle must still do before it may be navigated ("": nothing): be armed, in the
        air and done with its take-off (docs/mavlink.md, "Engaging")."""
        return self.start_in_flight.wait_for_flight(self._at_altitude())

    def _climb_wait(self) -> str:
        """"climb to end" while an airborne vehicle still climbs (or sinks) to the formation altitude:
        PX4 reports its take-off up to 1.2 m short of MIS_TAKEOFF_ALT and its Hold climbs on. Taken
        there, the vehicle finished the climb while it accelerated along the path, which PX4 SIH flew
        at 0.1-0.2 m/s and 1.2 m low for seconds, winding up the altitude trim. Engaging waits until
        the vertical speed has settled, or the vehicle is within ENGAGE_ALT_BAND_M (the companion
        climbs the rest itself from an altitude where the vehicle stays)."""
        if self.own is None or abs(self.own.vz_mps) <= ALT_TRIM_LEVEL_MPS:
            return ""
        return "" if abs(self.altitude_target_m - self.own.alt_m) <= ENGAGE_ALT_BAND_M else "climb to end"

    def _say_wait(self, waiting: str) -> None:
        """Tell the operator once what ENGAGE waits for, whenever that changes."""
        if waiting == self._wait_reason:
            return
        self._wait_reason = waiting
        if waiting:
            log.info("engage waits for %s", waiting)
            self._status(f"FCS ENGAGE: waiting for {waiting}")

    def _engage_reason(self) -> str:
        """The ENGAGE STATUSTEXT; the first time, judge whether the vehicle was already flying."""
        sif = self.start_in_flight
        first = sif.in_flight is None
        if not sif.judge(self._at_altitude()) or self.engaged_once:
            return f"waiting for {self._mode_name()}"
        mode = self._mode_name()
        if sif.reengage:
            plan = f"engaging in {mode} (companion.reengage_after_restart)"
        elif self.in_mode:
            plan = f"not navigating until the operator selects {mode} again or writes FCS_ENGAGE"
        else:
            plan = f"not requesting {mode}; waiting for the operator to select it"
        if first:
            now_in = self.strategy.describe_mode(*self.hb_mode) if self.strategy else "no autopilot"
            log.warning("vehicle %s when the companion came up (%s): %s", sif.describe(), now_in, plan)
        if not sif.holds_back:
            return f"in air at start in {mode}" if self.in_mode else f"in air at start, requesting {mode}"
        if self.in_mode:
            return f"in air at start: re-select {mode}"
        return f"in air at start, waiting for {mode}"

    def _mode_name(self) -> str:
        return self.strategy.mode_name if self.strategy is not None else "mode"

    def _finish(self, now: float) -> None:
        self.end_action = self._formation_end_action()
        self._hold_ref_ne_m = None
        self._handed_off = False
        self._end_tries = 0
        self._end_next_s = -math.inf
        self._set_phase(Phase.FINISHED, f"guide path done, end action {self.end_action}")
        self._log_stats("finished")  # how the path was flown (cross-track, resyncs, escapes)
        self._advance_end_action(now)

    def _advance_end_action(self, now: float) -> None:
        if self.end_action == "hold" or self._handed_off or self.strategy is None:
            return
        if now < self._end_next_s:
            return
        if self._end_tries >= self.config.end_action_retries:
            self._status(f"FCS end action {self.end_action} not taken: holding", mavlink.MAV_SEVERITY_WARNING)
            self.end_action = "hold"
            return
        cmd = self.strategy.end_action_command(self.end_action, self.sysid)
        if cmd is None:
            self.end_action = "hold"
            return
        self._end_command = int(cmd.command)
        self.autopilot.send(cmd, COMPANION_COMPID)
        self._end_tries += 1
        self._end_next_s = now + self.config.retry_s

    # ------------------------------------------------------------------ the control tick

    def _control_tick(self, now: float) -> None:
        phase = self.phase
        if self.strategy is None:
            return
        fcm = False
        if phase in (Phase.PRESTREAM, Phase.ENGAGE):
            # In its own mode but not yet flying (ArduCopter GUIDED on the ground or taking off):
            # any setpoint would replace the autopilot's take-off, so nothing is sent.
            if not (self.in_mode and self._flight_wait()):
                self._send_setpoint(self._brake_setpoint(now))
        elif phase == Phase.NAVIGATE:
            self._update_alt_trim(now)
            flying = self._position_fresh(now) and not self._holding
            if flying and self._contact_hold(now):
                self._send_setpoint(self._finished_setpoint(now))
            elif flying:
                sp = self._fcm_setpoint(now)
                if sp is None:  # the path was finished this tick
                    self._finish(now)
                    if self.phase == Phase.FINISHED and not self._handed_off:
                        self._send_setpoint(self._finished_setpoint(now))
                    return
                self._send_setpoint(sp)
                fcm = True
            else:
                self._send_setpoint(self._stale_setpoint(now))
        elif phase == Phase.FINISHED and not self._handed_off:
            self._update_alt_trim(now)
            # hold, or keep the vehicle steady until the autopilot takes the end action
            self._send_setpoint(self._finished_setpoint(now))
        self._fcm_last_tick = fcm

    def _contact_hold(self, now: float) -> bool:
        """Whether navigation waits for a silent neighbour: a peer within the FCM's neighbourhood of
        this vehicle that has not been heard for ``--position-timeout`` (docs/mavlink.md "Contact hold").

        Such a peer is either a vehicle whose companion died, which its autopilot's failsafe brakes to
        a hover, or one cut off by the radio, whose companion sees this vehicle fall silent too. Both
        are where the silent-peer model puts them only if a vehicle that loses a neighbour stops as
        well: so it brakes and holds (keeping clear of every vehicle it still hears and of the silent
        ones' discs) until the peer is heard again or forgotten.
        """
        if self.own is None:
            return False
        p = self.tc.state.params
        reach = max(p.separation_radius_m, p.alignment_radius_m, p.cohesion_radius_m)
        own = np.asarray(self.own.pos_ne_m, dtype=np.float64)
        obstacles = self.peers.obstacles(now, own)
        gap = np.hypot(*(obstacles.pos_ne_m - own).T) if len(obstacles) else np.zeros(0)
        near = [int(s) for s in obstacles.sysid[gap <= reach]]
        if bool(near) != self._contact_holding:
            self._contact_holding = bool(near)
            self._hold_ref_ne_m = None
            if near:
                self.counters["contact_holds"] += 1
                self._status(f"FCS contact lost: peer {near[0]} silent, holding",
                             mavlink.MAV_SEVERITY_WARNING)
            else:
                self._status("FCS contact: no silent neighbour, navigating")
        return self._contact_holding

    def _amax_hold(self) -> float:
        """Amax of a brake: the larger of the task controller's and the mission's, so a hold (the end
        action, a failsafe) brakes as the vehicle can, whatever FCS_AMAX a ground station tuned down."""
        return max(self.tc.state.amax_mps2, self.spec.amax_mps2)

    def _vmax_hold(self) -> float:
        return max(self.tc.state.vmax_mps, self.spec.vmax_mps)

    def _vref_setpoint(self, vel_next: np.ndarray, alt_m: float | None) -> Setpoint:
        """V_ref(t+1) with the acceleration its step applied as the feed-forward."""
        return self._setpoint(vel_next, self.vref.applied_accel_ne_mps2[0], alt_m)

    def _setpoint(self, vel_next: np.ndarray, accel: np.ndarray, alt_m: float | None) -> Setpoint:
        assert self.strategy is not None
        return self.strategy.setpoint(alt_target_m=self.altitude_target_m + self._alt_trim_m, alt_m=alt_m,
                                      vel_next_ne_mps=(float(vel_next[0]), float(vel_next[1])),
                                      accel_ne_mps2=(float(accel[0]), float(accel[1])))

    def _brake_setpoint(self, now: float) -> Setpoint:
        """Before the vehicle is ours (PRESTREAM, ENGAGE): brake its measured velocity towards hover,
        so that the autopilot, once it switches, starts from a setpoint close to what it flies."""
        fresh = self._position_fresh(now) and self.own is not None
        vel = np.asarray(self.own.vel_ne_mps if fresh and self.own else (0.0, 0.0), dtype=np.float64)
        accel = hold_accelerations(vel[None, :], self._amax_hold(), self.dt_s)
        _, vel_next = plant_step(np.zeros((1, 2)), vel[None, :], accel, self._vmax_hold(), self.dt_s)
        self.vref.reset()
        return self._setpoint(vel_next[0], accel[0], self.own.alt_m if fresh and self.own else None)

    def _brake_vref(self, vel_meas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One tick of braking V_ref towards zero at Amax (never re-synchronised to a vehicle that does
        not slow down: a hold never asks for more than the brake's decay)."""
        vref = self.vref.vref_ne_mps[0]
        base = vel_meas if np.isnan(vref[0]) else vref
        accel = hold_accelerations(base[None, :], self._amax_hold(), self.dt_s)
        pos = self.vref.last_pos_ne_m[0]  # a brake takes no position (it may be stale)
        vel_next = self.vref.step(pos[None, :], vel_meas[None, :], accel, self._vmax_hold(), self.dt_s,
                                  resync=False)
        return vel_next[0], accel[0]

    def _stale_setpoint(self, now: float) -> Setpoint:
        """Own position stale or a tick-watchdog hold: brake to hover, from the measured velocity when
        it is fresh at the hold's first tick, else from V_ref (with no fresh position the best estimate
        of what the vehicle flies), and on from V_ref."""
        meas = np.asarray(self.own.vel_ne_mps if self.own is not None else (0.0, 0.0), dtype=np.float64)
        if self._fcm_last_tick and self._position_fresh(now):
            self.vref.reset()
        vel_next, _ = self._brake_vref(meas)
        self._hold_ref_ne_m = None
        return self._vref_setpoint(vel_next, None)

    def _finished_setpoint(self, now: float) -> Setpoint:
        """FINISHED: brake to a stop and hold that point; a peer that comes closer than the hold's
        separation radius (or an escape) pushes the vehicle aside, and it stops and holds again there."""
        if not self._position_fresh(now) or self.own is None or self._holding:
            return self._stale_setpoint(now)
        pos = np.asarray(self.own.pos_ne_m, dtype=np.float64)
        vel = np.asarray(self.own.vel_ne_mps, dtype=np.float64)
        push, escaped = self._hold_push(now, pos, vel)
        if escaped or np.any(push != 0.0):
            self._hold_ref_ne_m = None
            vel_next = self.vref.step(pos[None, :], vel[None, :], push[None, :], self._vmax_hold(), self.dt_s,
                                      resync=False)
            return self._vref_setpoint(vel_next[0], self.own.alt_m)
        assert self.strategy is not None
        vref = self.vref.vref_ne_mps[0]
        vref_now = vel if np.isnan(vref[0]) else vref
        if self._hold_ref_ne_m is None:
            self._hold_ref_ne_m, self._hold_bias_mps, self._hold_pull_mps = pos, None, np.zeros(2)
            speed = math.hypot(*vref_now)
            self._hold_brake_dir = vref_now / speed if speed >= HOLD_REST_MPS else None
        vel_next, accel = self._brake_vref(vel)
        # The reference position moves with V_ref (trapezoid, as the plant model steps it), so it comes
        # to rest where a vehicle that flew V_ref exactly would have stopped.
        self._hold_ref_ne_m = self._hold_ref_ne_m + 0.5 * (vref_now + vel_next) * self.dt_s
        if self._hold_bias_mps is None and not np.any(vel_next != 0.0) and self._stopped(vel):
            # At rest (past the reference if the autopilot lagged): hold this point, and keep the pull
            # that stopped the vehicle, fading as the autopilot's integrator unwinds, so the integrator
            # is not left to carry it on and the point is not flown back to.
            self._hold_ref_ne_m, self._hold_bias_mps = pos, self._hold_pull_mps
            log.info("holding at (%.1f, %.1f) m", *pos)
        bias = np.zeros(2) if self._hold_bias_mps is None else self._hold_bias_mps
        # At rest: only the error beyond the dead band.
        deadband_m = HOLD_DEADBAND_M if self._hold_bias_mps is not None else 0.0
        pull = bias + self._pull(self._hold_ref_ne_m - pos, deadband_m, self.strategy.hold_pull_per_s)
        self._hold_pull_mps = saturate(pull, HOLD_PULL_MPS)
        if self._hold_bias_mps is not None:
            self._hold_bias_mps = self._hold_bias_mps * math.exp(-self.dt_s / self.strategy.hold_unwind_s)
        sp_vel = saturate(vel_next + self._hold_pull_mps, self._vmax_hold())
        return self._setpoint(sp_vel, accel, self.own.alt_m)

    def _stopped(self, vel: np.ndarray) -> bool:
        """The braking vehicle has come to rest: slower than HOLD_REST_MPS, or advancing along its brake
        slower than that (and slower than HOLD_REST_BIAS_MPS in all). The second holds where the autopilot's
        velocity estimate carries a bias across the brake (PX4 SIH's read 0.4 m/s sideways for
        seconds at rest): on speed alone the vehicle counted as moving, and the pull flew it 1.7 m
        back to the reference's stop."""
        speed = math.hypot(*vel)
        if speed < HOLD_REST_MPS:
            return True
        return (self._hold_brake_dir is not None and float(vel @ self._hold_brake_dir) < HOLD_REST_MPS
                and speed < HOLD_REST_BIAS_MPS)

    def _hold_push(self, now: float, pos: np.ndarray, vel: np.ndarray) -> tuple[np.ndarray, bool]:
        """The hold's FCM (docs/mavlink.md "Hold"): separation within the hold's safety distance from
        every peer, and the escape system only where a peer that no companion flies could reach this
        vehicle. A peer whose companion navigates gives way itself, and its escape system predicts
        this vehicle as the still obstacle it is: were the holder to dodge too, each would dodge a
        vehicle it takes for one that does not. Once at rest, this vehicle stands on for a holding
        peer as well: that one is still braking, or at rest itself, and gives way by the same rule.
        At rest, a peer that a companion flies pushes it only from within Re: one passing farther
        keeps its distance itself, and a holder shoved aside by every neighbour that finishes beside
        it would never come to rest."""
        st = self.tc.state
        escaping = _hold_fcs_params(st.params, escape=True)
        no_target = np.full(2, np.nan)
        peers = self._peer_rows(now, pos)
        flown = peers.phase == Phase.NAVIGATE
        resting = self._hold_bias_mps is not None
        if resting:
            flown |= peers.phase == Phase.FINISHED
        give_way = ~flown
        if give_way.any():
            _, threat = self._fcm_row(now, pos, vel, no_target, escaping, _peer_subset(peers, give_way),
                                      count=False)
            if threat:  # the escape, weighing every peer in its choice of heading
                return self._fcm_row(now, pos, vel, no_target, escaping, peers)
        if resting:
            near = np.hypot(*(peers.pos_ne_m - pos).T) < st.params.escape_radius_m
            peers = _peer_subset(peers, ~flown | near)
        return self._fcm_row(now, pos, vel, no_target, _hold_fcs_params(st.params, escape=False), peers)

    def _fcm_row(self, now: float, pos: np.ndarray, vel: np.ndarray, target: np.ndarray,
                 params: FcsParams, peers: PeerArrays | None = None,
                 count: bool = True) -> tuple[np.ndarray, bool]:
        """The FCM's acceleration of this vehicle (Eq. 4-17) from its state and ``peers`` (default:
        the fresh peers and the silent ones' obstacles); an escape is counted unless ``count`` is off."""
        st = self.tc.state
        if peers is None:
            peers = self._peer_rows(now, pos)
        # Rows in sysid order, as the batch engine keeps them: the FCM then sums every
        # neighbour in the same order, so this row equals the batch engine's bit for bit.
        # (The peers come sorted by sysid; the own row goes in between.)
        r = int(np.searchsorted(peers.sysid, self.sysid))
        all_pos = np.concatenate([peers.pos_ne_m[:r], pos[None, :], peers.pos_ne_m[r:]])
        all_vel = np.concatenate([peers.vel_ne_mps[:r], vel[None, :], peers.vel_ne_mps[r:]])
        formation = np.insert(peers.formation, r, st.formation)
        # Mission limits by sysid; a peer the mission does not list gets ours.
        limits = self._limits_by_sysid[peers.sysid]
        limits = np.where(np.isnan(limits), (st.vmax_mps, st.amax_mps2), limits)
        limits = np.insert(limits, r, (st.vmax_mps, st.amax_mps2), axis=0)
        targets = np.full((len(all_pos), 2), np.nan)
        targets[r] = target
        accel, escaped = compute_accelerations(all_pos, all_vel, formation, limits[:, 0], limits[:, 1],
                                               targets, params, rows=[r])
        if bool(escaped[0]) and count:
            self._on_escape(now)
        return accel[0], bool(escaped[0])

    def _fcm_setpoint(self, now: float) -> Setpoint | None:
        """The FCM row of this vehicle (Eq. 4-17) from its measured state and the fresh peers, flown
        as V_ref (core/reference.py) with the FCM's acceleration as feed-forward."""
        assert self.strategy is not None and self.own is not None
        st = self.tc.state
        path = self._path()
        pos = np.asarray(self.own.pos_ne_m, dtype=np.float64)
        vel = np.asarray(self.own.vel_ne_mps, dtype=np.float64)
        k, laps, target = path.update(pos[None, :], [self.trigger_index], [self.laps],
                                      st.params.trigger_radius_m)
        if int(k[0]) != self.trigger_index:
            log.debug("trigger points consumed: next %d of %d", int(k[0]), path.n_points)
        self.trigger_index, self.laps = int(k[0]), int(laps[0])
        if path.finished(k)[0]:
            return None
        accel, escaped = self._fcm_row(now, pos, vel, target[0], st.params)
        self._watch_corridor(float(path.distance_to_path(pos[None, :])[0]), st.params.trigger_radius_m,
                             escaped)
        if not self._fcm_last_tick:  # engaging, or after a hold: start from what the vehicle flies
            self.vref.reset()
        vel_next = self.vref.step(pos[None, :], vel[None, :], accel[None, :], st.vmax_mps, self.dt_s)
        # Where the autopilot does not close position itself (PX4), a pull back onto V_ref's track
        # across the direction of flight (docs/mavlink.md "Track pull"); none for a vehicle that
        # flies its setpoints.
        cross = self.vref.cross_track_ne_m[0]
        self._cross_track_max_m = max(self._cross_track_max_m, math.hypot(*cross))
        track_pull = self._pull(cross, TRACK_DEADBAND_M, self.strategy.track_pull_per_s)
        return self._vref_setpoint(saturate(vel_next[0] + track_pull, st.vmax_mps), self.own.alt_m)

    def _watch_corridor(self, off_m: float, corridor_m: float, escaping: bool) -> None:
        """Say so, once per excursion, when the vehicle navigates farther than Rtp from its guide path
        (the corridor the paper's formations keep): whether an escape or the formation took it there,
        a pilot should know."""
        self._path_dev_max_m = max(self._path_dev_max_m, off_m)
        if off_m <= corridor_m:
            self._outside_corridor = False
            return
        if not self._outside_corridor:
            self._outside_corridor = True
            self.counters["corridor_exits"] += 1
            why = "escaping" if escaping else "formation"
            log.warning("%.0f m off the guide path, beyond Rtp %.0f m (%s)", off_m, corridor_m, why)
            self._status(f"FCS off path: {off_m:.0f} m > Rtp {corridor_m:.0f} m ({why})",
                         mavlink.MAV_SEVERITY_WARNING)

    def _pull(self, err_ne_m: np.ndarray, deadband_m: float, gain_per_s: float) -> np.ndarray:
        """A pull towards a reference ``err_ne_m`` away, on the error beyond ``deadband_m``, at most
        HOLD_PULL_MPS (the hold's and the track's) [m/s]."""
        beyond = err_ne_m - saturate(err_ne_m, deadband_m)
        return saturate(gain_per_s * beyond, HOLD_PULL_MPS)

    def _peer_rows(self, now: float, own_pos_ne_m: np.ndarray) -> PeerArrays:
        """The fresh peers and the silent peers' obstacles, together in sysid order."""
        peers = self.peers.fresh(now)
        obstacles = self.peers.obstacles(now, own_pos_ne_m)
        if len(obstacles) == 0:
            return peers
        order = np.argsort(np.concatenate([peers.sysid, obstacles.sysid]), kind="stable")
        return _peer_fields(lambda name: np.concatenate([getattr(peers, name),
                                                         getattr(obstacles, name)])[order])

    # ------------------------------------------------------------------ stats

    def stats(self) -> dict[str, int]:
        """Every counter (daemon, peer table, both channels) and the daemon's own latency [us]."""
        out = dict(self.counters)
        out.update(self.peers.counters())
        for tag, ch in (("autopilot", self.autopilot), ("swarm", self.swarm)):
            s = ch.stats
            out.update({f"{tag}_rx": s.rx_packets, f"{tag}_tx": s.tx_packets})
            out.update({f"{tag}_{name}": getattr(s, name) for name in _CHANNEL_COUNTERS})
            out[f"{tag}_kernel_drops"] = ch.link.kernel_drops() or 0
        out["tc_refused"] = self.tc.refused
        out["tc_accepted"] = self.tc.accepted
        out["tc_foreign"] = self.tc.foreign
        out["tc_list_limited"] = self.tc.list_limited
        out["vref_resyncs"] = self.vref.resyncs
        out["vref_gap_max_cms"] = round(self.vref.gap_max_mps * 100.0)
        out["cross_track_max_cm"] = round(self._cross_track_max_m * 100.0)
        out["path_dev_max_cm"] = round(self._path_dev_max_m * 100.0)
        out["alt_trim_cm"] = round(self._alt_trim_m * 100.0)
        out["tick_overruns"] = self.watchdog.overruns
        out["tick_gap_max_ms"] = round(self.watchdog.worst_gap_s * 1000.0)
        for key, samples in (("latency", self._latency_s), ("latency_cpu", self._latency_cpu_s)):
            if samples:
                lat_us = np.asarray(samples) * 1e6
                out[f"{key}_p50_us"] = round(float(np.percentile(lat_us, 50)))
                out[f"{key}_p99_us"] = round(float(np.percentile(lat_us, 99)))
                out[f"{key}_max_us"] = round(float(lat_us.max()))
        return out

    def _say_kernel_drops(self, stats: dict[str, int]) -> None:
        """Warn, once per stats period, about datagrams the kernel dropped since the last period
        (``stats``: that period's counters): a full receive buffer (a flood, or reads too slow)
        loses what no counter of ours sees."""
        for tag in ("autopilot", "swarm"):
            drops = stats[f"{tag}_kernel_drops"]
            new = drops - self._kernel_drops_said.get(tag, 0)
            self._kernel_drops_said[tag] = drops
            if new > 0:
                log.warning("%s link: %d datagrams dropped by the kernel since the last stats line "
                            "(receive buffer full)", tag, new)

    def _log_stats(self, what: str) -> dict[str, int]:
        """Log every non-zero counter in one line; the counters logged."""
        s = self.stats()
        nonzero = " ".join(f"{k}={v}" for k, v in s.items() if v)
        log.info("%s: phase %s, trigger %d/%d, %s", what, self.phase.name, self.trigger_index,
                 self._path().n_points, nonzero)
        return s


def serve(daemon: Daemon, should_stop: Callable[[], bool], wake_fd: int | None = None,
          notifier: SystemdNotifier | None = None) -> None:
    """Run the daemon until ``should_stop()``: one selector over both links, no busy waiting.

    Args:
        daemon: the daemon (its channels' links provide the descriptors).
        should_stop: checked after every wake-up.
        wake_fd: a readable descriptor that wakes the loop (a signal handler's self-pipe).
        notifier: systemd's notifications (READY, STATUS, WATCHDOG while the ticks are on time,
            STOPPING); None: none.

    A :class:`~fcs_companion.mavlink.link.FaultyLink` used here must take its
    time from ``time.monotonic`` (its default): its ``wakeup_at`` is compared
    with the machine's clock to bound the select timeout.
    """
    sel = selectors.DefaultSelector()
    registered: dict[str, int] = {}
    if wake_fd is not None:
        sel.register(wake_fd, selectors.EVENT_READ, "wake")
    # Only the autopilot link (own state, SYSTEM_TIME) and the timers wake the loop. The swarm
    # link is drained at every wake-up (after the tick), so peers are read in batches instead
    # of one wake-up per datagram.
    links = {"autopilot": daemon.autopilot.link}
    swarm_link = daemon.swarm.link

    def _register() -> bool:
        polling = False
        for key, link in links.items():
            fd = link.fileno()
            old = registered.get(key)
            if fd == old:
                continue
            if old is not None:
                with contextlib.suppress(KeyError, ValueError):
                    sel.unregister(old)
                del registered[key]
            if fd is None:
                polling = True
            else:
                sel.register(fd, selectors.EVENT_READ, key)
                registered[key] = fd
        return polling or links["autopilot"].fileno() is None

    notifier = notifier or SystemdNotifier({})
    daemon.start()
    notifier.ready(daemon.status_line())
    try:
        while not should_stop():
            polling = _register()
            timeout = daemon.service()
            ping = notifier.service(daemon.status_line(), daemon.watchdog.on_time(daemon.now()))
            if ping is not None:
                timeout = ping if timeout is None else min(timeout, ping)
            mono = time.monotonic()
            for link in (*links.values(), swarm_link):
                due = link.wakeup_at()
                if due is not None:
                    timeout = max(0.0, due - mono) if timeout is None else min(timeout, max(0.0, due - mono))
            if polling:
                timeout = 0.01 if timeout is None else min(timeout, 0.01)
            if should_stop():
                break
            for key, _ in sel.select(timeout):
                if key.data == "wake":
                    with contextlib.suppress(OSError):
                        os.read(key.fd, 512)
    finally:
        notifier.stopping("stopping")
        sel.close()
        daemon.shutdown()


@functools.lru_cache(maxsize=8)
def _hold_fcs_params(params: FcsParams, escape: bool) -> FcsParams:
    """The FCM of a holding vehicle, from the task controller's ``params`` (whatever it changes):
    separation within HOLD_SEPARATION_RADII escape radii (not the formation's spacing Rs, which would
    spread the finished formation), no alignment or cohesion, the escape system if ``escape``."""
    rs = min(params.separation_radius_m, HOLD_SEPARATION_RADII * params.escape_radius_m)
    return dataclasses.replace(params, separation_radius_m=rs, local_interaction=False,
                               escape=escape and params.escape)


def _peer_fields(field_of: Callable[[str], np.ndarray]) -> PeerArrays:
    """PeerArrays with every field made by ``field_of(name)`` (rows picked or joined alike)."""
    return PeerArrays(**{f.name: field_of(f.name) for f in dataclasses.fields(PeerArrays)})


def _peer_subset(peers: PeerArrays, mask: np.ndarray) -> PeerArrays:
    """The peers where ``mask`` holds, in the same (sysid) order."""
    return _peer_fields(lambda name: getattr(peers, name)[mask])
