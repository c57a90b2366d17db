"""The peer table: what the companion knows of the other vehicles, and its plausibility filter.

One entry per peer sysid holds its last state (local north/east, altitude,
velocity), its formation, when it was received and the peer's own
``time_boot_ms``. Entries older than ``timeout_s`` are not given to the FCM as
peers; with a :class:`SilentPeerModel` they are *silent*: an obstacle at the
worst-case point of their uncertainty disc (:meth:`PeerTable.obstacles`) until
they are forgotten, ``hold_s`` after their last report (docs/mavlink.md
"Silent peers"). Everything implausible is rejected with a per-reason counter
and never raises (docs/mavlink.md "Peer table"):

=================  ==============================================================
``bad_field``      NaN / out-of-range / unreadable fields
``jump``           a move that would need more than the physical maximum speed (from
                   the held report, fresh or stale, until it is forgotten)
``unknown_sysid``  a sysid that is not in the mission (closed swarm only)
``own_sysid``      our own sysid heard on the swarm link
``out_of_order``   ``time_boot_ms`` older than the one already held
``duplicate``      ``time_boot_ms`` equal to the one already held
``bad_component``  a GLOBAL_POSITION_INT not from the autopilot component (1)
``bad_formation``  an FCS_FORM index the mission does not have
``rate_limited``   more positions from one sysid than its token bucket allows
``time_ahead``     ``time_boot_ms`` further ahead of the one held than our own clock moved
                   since (plus a second): a forger cannot take a peer's slot with a later time
``bad_phase``      a companion HEARTBEAT whose ``custom_mode`` is no phase of the daemon
=================  ==============================================================

A peer companion's HEARTBEAT (sent every second and at each change) gives its phase
(:meth:`PeerTable.on_peer_phase`), known for :data:`PHASE_TIMEOUT_S`: a holding vehicle gives way
early only to peers no companion of the swarm is flying (docs/mavlink.md "Hold").

Peers' reports are aged on a common time base where one is known (:meth:`PeerTable.on_peer_time`,
:meth:`PeerTable.set_own_utc`): each companion relays its autopilot's SYSTEM_TIME, which pairs
UTC with the ``time_boot_ms`` that autopilot stamps its positions with, so a report's true age
(radio latency included) is known on our own autopilot's UTC (docs/mavlink.md "Peer table").

A second copy of the report already held (the same ``time_boot_ms`` and the same
fields: the companion's relay and the autopilot's own message both forwarded onto
the swarm link) is no rejection: it is counted as ``copies`` and changes nothing.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fcs_companion.geodesy import LocalFrame
from fcs_companion.mavlink.fastgpi import PositionBatch
from fcs_companion.mavlink.limits import SourceBuckets
from fcs_companion.mavlink.packets import (
    AUTOPILOT_COMPID,
    PacketError,
    RawPosition,
    check_positions,
    decode_fields,
    fields_of,
    position_problem,
)

__all__ = ["MAX_LINK_AGE_S", "NO_PHASE", "PHASE_TIMEOUT_S", "REJECT_REASONS", "UTC_MIN_US", "PeerArrays",
           "PeerEntry", "PeerTable", "SilentPeerModel", "is_utc", "obstacle_formation"]

log = logging.getLogger(__name__)

REJECT_REASONS = ("bad_field", "jump", "unknown_sysid", "own_sysid", "out_of_order", "duplicate",
                  "bad_component", "bad_formation", "rate_limited", "time_ahead", "bad_phase")
_CODE = {reason: k + 1 for k, reason in enumerate(REJECT_REASONS)}  # 0: not rejected
_COPY = len(REJECT_REASONS) + 1  # a second copy of the held report: neither accepted nor rejected
_SLOTS = 256  # a MAVLink sysid indexes its own slot
_TIME_SLACK_MS = 1000.0  # network jitter: a late report and the next on time arrive together
MAX_LINK_AGE_S = 0.5
"""A report is moved on by at most this much more than the time since its receipt: a radio's
latency beyond it is no longer a radio (and a wrong peer clock cannot move a peer further) [s]."""
CLOCK_DISAGREE_S = 0.05
"""A report whose UTC age is this much below the time since its receipt was not taken on our UTC [s]."""
PHASE_TIMEOUT_S = 3.0
"""A peer's companion phase is known this long after its last companion HEARTBEAT: three missed, and
its vehicle is taken as flown by nobody we know of [s]."""
NO_PHASE = -1
"""A peer's phase when no companion HEARTBEAT of it is recent (or it is a silent peer's obstacle)."""
UTC_MIN_US = 1_500_000_000 * 10**6
"""SYSTEM_TIME.time_unix_usec below this (before mid-2017) is no UTC: the autopilot has no time fix."""


def is_utc(time_unix_usec: int) -> bool:
    """Whether a SYSTEM_TIME.time_unix_usec is a UTC (0, no time fix, and absurd values are not)."""
    return UTC_MIN_US <= time_unix_usec < 2**63

UNKNOWN_FORMATION = -1
"""Formation of a peer whose membership is not known (only separation applies to it)."""


def obstacle_formation(sysid: NDArray[np.int64]) -> NDArray[np.int64]:
    """The formation id of a silent peer's obstacle row: one that no vehicle and no other obstacle
    has (below :data:`UNKNOWN_FORMATION`), so the FCM's alignment and cohesion, which count only
    the own formation, leave it out while separation and the escape system see it."""
    return UNKNOWN_FORMATION - 1 - sysid


@dataclass(frozen=True, slots=True)
class SilentPeerModel:
    """How a peer that fell silent stays an obstacle (docs/mavlink.md "Silent peers").

    Seen ``tau`` seconds after its last report, a silent peer is a disc: its
    centre is the last position moved on by the last velocity for at most
    ``dead_reckoning_s``, then held; its radius is ``min(Amax tau^2 / 2,
    Amax T^2 / 2 + Vmax^2 / (2 Amax))`` with T = ``dead_reckoning_s``: how far
    a vehicle that may change its velocity by Amax can have strayed from the
    dead-reckoned path, up to what it strays if its autopilot flies on for T
    and then brakes to a hover (the setpoint-loss failsafe of PX4 and
    ArduPilot). The obstacle is the point of that disc nearest to the own
    vehicle, never nearer than ``min_gap_m``.
    """

    hold_s: float = 30.0
    """A silent peer is forgotten this long after its last report [s]."""
    dead_reckoning_s: float = 1.0
    """Longest time a silent peer is moved on by its last velocity [s]."""
    min_gap_m: float = 0.1
    """Distance of the obstacle from the own vehicle when the own vehicle is inside the disc [m]."""

    def __post_init__(self) -> None:
        for name in ("hold_s", "dead_reckoning_s", "min_gap_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, not {value!r}")
        if not self.min_gap_m > 0:
            raise ValueError("min_gap_m must be > 0")

    def radius_m(self, age_s: NDArray[np.float64], vmax_mps: NDArray[np.float64],
                 amax_mps2: NDArray[np.float64]) -> NDArray[np.float64]:
        """Uncertainty radius ``age_s`` after the last report, for the peers' Vmax/Amax [m]."""
        t_dr = self.dead_reckoning_s
        cap = 0.5 * amax_mps2 * t_dr**2 + vmax_mps**2 / (2.0 * amax_mps2)
        return np.minimum(0.5 * amax_mps2 * age_s**2, cap)


@dataclass(slots=True)
class PeerEntry:
    """The last accepted state of one peer (a snapshot, see :attr:`PeerTable.entries`)."""

    sysid: int
    state: RawPosition
    received_s: float
    """Our monotonic time of receipt [s]."""
    formation: int
    formation_received_s: float | None = None


@dataclass(frozen=True, slots=True)
class PeerArrays:
    """Fresh peers as FCM input rows (sorted by sysid)."""

    sysid: NDArray[np.int64]
    pos_ne_m: NDArray[np.float64]
    vel_ne_mps: NDArray[np.float64]
    formation: NDArray[np.int64]
    phase: NDArray[np.int64]
    """Each peer's companion phase from its HEARTBEAT, :data:`NO_PHASE` where none is recent."""

    def __len__(self) -> int:
        return len(self.sysid)


def _no_peers() -> PeerArrays:
    return PeerArrays(sysid=np.zeros(0, dtype=np.int64), pos_ne_m=np.zeros((0, 2)),
                      vel_ne_mps=np.zeros((0, 2)), formation=np.zeros(0, dtype=np.int64),
                      phase=np.zeros(0, dtype=np.int64))


def _silent_limits(limits: NDArray[np.float64] | None, max_speed_mps: float) -> NDArray[np.float64]:
    """(256, 2) Vmax/Amax by sysid for the uncertainty radius; a sysid without usable limits gets
    the physical maximum speed and the largest Amax known (a larger disc is the safe side)."""
    out = np.full((_SLOTS, 2), np.nan) if limits is None else np.array(limits, dtype=np.float64)
    if out.shape != (_SLOTS, 2):
        raise ValueError(f"limits must have shape ({_SLOTS}, 2), not {out.shape}")
    good = np.isfinite(out) & (out > 0)
    amax = float(out[good[:, 1], 1].max()) if good[:, 1].any() else 10.0
    out[~good[:, 0], 0] = max_speed_mps
    out[~good[:, 1], 1] = amax
    return out


def _repeat_passes(rows: NDArray[np.int64], slot: NDArray[np.int64]) -> list[NDArray[np.int64]]:
    """``rows`` split into passes of distinct sysids: the k-th message of each sysid in pass k,
    each pass in arrival order (usually one pass: a drain holds one message per peer)."""
    if len(rows) == 0 or np.bincount(slot, minlength=_SLOTS).max() <= 1:
        return [rows] if len(rows) else []
    order = np.argsort(slot, kind="stable")
    s = slot[order]
    start = np.flatnonzero(np.r_[True, s[1:] != s[:-1]])
    repeat = np.empty(len(rows), dtype=np.int64)
    repeat[order] = np.arange(len(rows)) - np.repeat(start, np.diff(np.r_[start, len(rows)]))
    return [rows[repeat == k] for k in range(int(repeat.max()) + 1)]


class PeerTable:
    """Peers heard on the swarm link.

    The table is a set of arrays with one slot per sysid, so a whole drain of
    the swarm link is checked and stored in a few vectorised passes
    (:meth:`offer`) and the tick converts every fresh peer in one call
    (:meth:`fresh`). A message is judged exactly as if the batch came one
    message at a time: repeats of a sysid within a batch are taken in arrival
    order, one pass each.

    Args:
        frame: the mission's local frame (shared geodesy).
        own_sysid: our sysid (rejected when it comes from the swarm).
        known_formations: sysid -> formation index from the mission; the
            formation a peer is assumed in until its FCS_FORM arrives.
        closed: reject sysids not in ``known_formations``.
        n_formations: number of formations in the mission (FCS_FORM range).
        max_speed_mps: physical maximum speed; faster jumps and velocity
            fields are rejected [m/s].
        timeout_s: entries older than this are not fresh [s].
        drop_after_s: entries older than this are forgotten [s] (default: ``silent.hold_s``
            with a silent-peer model, else 10 x timeout; never less than ``timeout_s``).
        jump_slack_m: position noise allowed on top of max speed x elapsed time [m].
        move_on: :meth:`fresh` moves each position on to the asked time by its
            velocity (the wall clock); off where every state is read at the time
            it holds for (lock-step).
        buckets: per-sysid rate limit of positions (judged after the sysid checks,
            before the fields); None: no limit.
        silent: how a silent peer stays an obstacle; None: a stale entry is only held.
        limits: (256, 2) Vmax [m/s] and Amax [m/s^2] by sysid, for the silent peers'
            uncertainty; a sysid without finite positive limits gets ``max_speed_mps``
            and the largest Amax given (or 10 m/s^2). Only read with ``silent``.
    """

    def __init__(self, frame: LocalFrame, own_sysid: int, known_formations: Mapping[int, int],
                 closed: bool, n_formations: int, max_speed_mps: float, timeout_s: float = 1.0,
                 drop_after_s: float | None = None, jump_slack_m: float = 5.0, move_on: bool = True,
                 buckets: SourceBuckets | None = None, silent: SilentPeerModel | None = None,
                 limits: NDArray[np.float64] | None = None) -> None:
        if not timeout_s > 0:
            raise ValueError("timeout_s must be > 0")
        if drop_after_s is None:
            drop_after_s = 10.0 * timeout_s if silent is None else silent.hold_s
        self.frame = frame
        self.own_sysid = own_sysid
        self.known_formations = dict(known_formations)
        self.closed = closed
        self.n_formations = n_formations
        self.max_speed_mps = max_speed_mps
        self.timeout_s = timeout_s
        self.drop_after_s = max(drop_after_s, timeout_s)
        self.silent = silent
        self._limits = _silent_limits(limits, max_speed_mps)
        self.jump_slack_m = jump_slack_m
        self.move_on = move_on
        self.buckets = buckets
        self.rejected: dict[str, int] = dict.fromkeys(REJECT_REASONS, 0)
        self.accepted = 0
        self.dropped = 0
        self.copies = 0
        self.silenced = 0
        """Peers that fell silent (each time one did)."""
        self._pending_formation: dict[int, tuple[int, float]] = {}
        self._known = np.zeros(_SLOTS, dtype=bool)
        self._mission_formation = np.full(_SLOTS, UNKNOWN_FORMATION, dtype=np.int64)
        for sysid, form in self.known_formations.items():
            if 0 <= sysid < _SLOTS:
                self._known[sysid] = True
                self._mission_formation[sysid] = form
        self._have = np.zeros(_SLOTS, dtype=bool)
        self._rx_s = np.full(_SLOTS, -np.inf)
        self._fields = np.zeros((_SLOTS, 8), dtype=np.int64)
        self._approx = np.zeros((_SLOTS, 2))
        self._formation = np.full(_SLOTS, UNKNOWN_FORMATION, dtype=np.int64)
        self._formation_rx = np.full(_SLOTS, np.nan)
        self._silent = np.zeros(_SLOTS, dtype=bool)
        """The peer has been announced silent (:meth:`watch`) and has not reported since."""
        self._epoch_ms = np.full(_SLOTS, np.nan)
        """UTC of each peer autopilot's boot (time_unix_usec - time_boot_ms of its SYSTEM_TIME) [ms]."""
        self._own_utc_s: float | None = None
        """UTC minus our clock, from our own autopilot's SYSTEM_TIME [s]; None: no common time."""
        self.peer_times = 0
        """SYSTEM_TIMEs taken from peers."""
        self.time_base_refused = 0
        """Peer ages on UTC refused because the clocks disagree (each time a position was aged)."""
        self._phase = np.full(_SLOTS, NO_PHASE, dtype=np.int64)
        self._phase_rx = np.full(_SLOTS, -np.inf)
        """When each peer's last companion HEARTBEAT arrived [s, our clock]."""

    def _reject(self, reason: str, sysid: object, detail: str = "") -> bool:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        log.debug("peer %s rejected (%s) %s", sysid, reason, detail)
        return False

    def _check_sysid(self, sysid: int) -> bool:
        if sysid == self.own_sysid:
            return self._reject("own_sysid", sysid)
        if not 1 <= sysid <= 255 or (self.closed and not self._known[sysid]):
            return self._reject("unknown_sysid", sysid)
        return True

    # ------------------------------------------------------------------ positions

    def on_global_position(self, msg: object, now_s: float) -> bool:
        """Offer one peer's GLOBAL_POSITION_INT; True if it was accepted."""
        try:
            sysid = int(msg.get_srcSystem())  # type: ignore[attr-defined]
            compid = int(msg.get_srcComponent())  # type: ignore[attr-defined]
        except Exception:
            return self._reject("bad_field", "?", "no header")
        if not self._check_sysid(sysid):
            return False
        try:
            fields = fields_of(msg)
        except PacketError as exc:
            return self._reject(exc.reason, sysid, exc.detail)
        compid = compid if 0 <= compid <= 255 else -1  # any other value is bad_component: keep it in int64
        batch = PositionBatch(np.array([sysid], dtype=np.int64), np.array([compid], dtype=np.int64), fields)
        return bool(self.offer(batch, now_s)[0])

    def offer(self, batch: PositionBatch, now_s: float) -> NDArray[np.bool_]:
        """Offer a batch of peers' GLOBAL_POSITION_INTs (in arrival order); which were accepted."""
        m = len(batch)
        if m == 0:
            return np.zeros(0, dtype=bool)
        code = np.zeros(m, dtype=np.int8)
        sysid = batch.sysid
        valid = (sysid >= 1) & (sysid <= 255)
        slot = np.where(valid, sysid, 0)
        problem, approx = check_positions(self.frame, batch.fields, self.max_speed_mps)
        # the reasons in the order one message is judged: the first that applies is counted
        for reason, bad in (("bad_field", problem > 0), ("bad_component", batch.compid != AUTOPILOT_COMPID),
                            ("unknown_sysid", ~valid | (self.closed & ~self._known[slot])),
                            ("own_sysid", sysid == self.own_sysid)):
            code[bad] = _CODE[reason]
        if self.buckets is not None:
            heard = np.flatnonzero(valid & (~self.closed | self._known[slot]) & (sysid != self.own_sysid))
            code[heard[~self.buckets.take(slot[heard], now_s)]] = _CODE["rate_limited"]
        rest = np.flatnonzero(code == 0)
        for rows in _repeat_passes(rest, slot[rest]):
            code[rows] = self._store(rows, slot[rows], batch.fields, approx, now_s)
        self._count(code, sysid, batch.fields, problem)
        return code == 0

    def _store(self, rows: NDArray[np.int64], slot: NDArray[np.int64], fields: NDArray[np.int64],
               approx: NDArray[np.float64], now_s: float) -> NDArray[np.int8]:
        """Order, duplicate and jump checks of rows with distinct sysids; store the good ones."""
        # A stale entry is no reference for the peer's clock (it may have rebooted: time_boot_ms
        # restarts), but still one for where it can be: it can have flown no farther than the
        # physical maximum speed allows in the time we have not heard it. Without that, a position
        # jumped far away (a GPS glitch, a forger) would be taken as a fresh start once the held one
        # went stale, a second after the first rejection.
        held = self._have[slot]
        since_s = now_s - self._rx_s[slot]
        ref = held & (since_s <= self.timeout_s)
        dt_ms = fields[rows, 0] - self._fields[slot, 0]
        ahead = dt_ms > since_s * 1000.0 + _TIME_SLACK_MS
        gap = approx[rows] - self._approx[slot]
        elapsed_s = np.where(ref, dt_ms / 1000.0, since_s)
        too_far = np.hypot(gap[:, 0], gap[:, 1]) > self.max_speed_mps * elapsed_s + self.jump_slack_m
        code = np.zeros(len(rows), dtype=np.int8)
        code[held & too_far] = _CODE["jump"]
        code[ref & ahead] = _CODE["time_ahead"]
        code[ref & (dt_ms < 0)] = _CODE["out_of_order"]
        same = ref & (dt_ms == 0)
        code[same] = _CODE["duplicate"]
        code[same & (fields[rows] == self._fields[slot]).all(axis=1)] = _COPY
        ok = code == 0
        for s in slot[ok & ~self._have[slot]]:  # a new peer: its formation from FCS_FORM or the mission
            form, f_rx = self._pending_formation.pop(int(s), (int(self._mission_formation[s]), math.nan))
            self._formation[s], self._formation_rx[s] = form, f_rx
        good = slot[ok]
        for s in good[self._silent[good]]:
            log.info("peer %d heard again", s)
        self._silent[good] = False
        self._have[good] = True
        self._rx_s[good] = now_s
        self._fields[good] = fields[rows[ok]]
        self._approx[good] = approx[rows[ok]]
        return code

    def _count(self, code: NDArray[np.int8], sysid: NDArray[np.int64], fields: NDArray[np.int64],
               problem: NDArray[np.int8]) -> None:
        counts = np.bincount(code, minlength=_COPY + 1)
        self.accepted += int(counts[0])
        self.copies += int(counts[_COPY])
        for reason, k in _CODE.items():
            self.rejected[reason] += int(counts[k])
        if counts[0] < len(code) and log.isEnabledFor(logging.DEBUG):
            for i in np.flatnonzero((code > 0) & (code != _COPY)):
                reason = REJECT_REASONS[code[i] - 1]
                detail = position_problem(int(problem[i]), fields[i]) if reason == "bad_field" else ""
                log.debug("peer %d rejected (%s) %s", sysid[i], reason, detail)

    # ------------------------------------------------------------------ membership and age

    def on_formation(self, sysid: int, formation: int, now_s: float) -> bool:
        """A peer's FCS_FORM membership; True if accepted."""
        if not self._check_sysid(sysid):
            return False
        if not isinstance(formation, int) or not 0 <= formation < self.n_formations:
            return self._reject("bad_formation", sysid, f"{formation!r}")
        if not self._have[sysid]:
            self._pending_formation[sysid] = (formation, now_s)
        else:
            if self._formation[sysid] != formation:
                log.info("peer %d now in formation %d (was %d)", sysid, formation, self._formation[sysid])
            self._formation[sysid] = formation
            self._formation_rx[sysid] = now_s
        return True

    def on_peer_time(self, sysid: int, compid: int, time_unix_usec: int, time_boot_ms: int) -> bool:
        """A peer's relayed SYSTEM_TIME: where its autopilot's ``time_boot_ms`` lies on UTC. True if
        taken; one without UTC (no time fix) or not from the autopilot component is ignored."""
        if not self._check_sysid(sysid):
            return False
        if compid != AUTOPILOT_COMPID:
            return self._reject("bad_component", sysid, "SYSTEM_TIME")
        if not (is_utc(time_unix_usec) and 0 <= time_boot_ms < 2**32):
            return False
        self._epoch_ms[sysid] = time_unix_usec / 1000.0 - time_boot_ms
        self.peer_times += 1
        return True

    def on_peer_phase(self, sysid: int, phase: int, now_s: float, valid: bool = True) -> bool:
        """A peer companion's HEARTBEAT: its phase (the caller says whether ``phase`` is ``valid``,
        counted as ``bad_phase`` if not), known for :data:`PHASE_TIMEOUT_S`. True if taken."""
        if not self._check_sysid(sysid):
            return False
        if not valid:
            return self._reject("bad_phase", sysid, f"custom_mode {phase}")
        self._phase[sysid] = phase
        self._phase_rx[sysid] = now_s
        return True

    def _phases(self, slot: NDArray[np.int64], now_s: float) -> NDArray[np.int64]:
        recent = now_s - self._phase_rx[slot] <= PHASE_TIMEOUT_S
        return np.where(recent, self._phase[slot], NO_PHASE)

    def set_own_utc(self, time_unix_usec: int, now_s: float) -> bool:
        """Our own autopilot's SYSTEM_TIME, received at ``now_s`` on our clock: UTC at our clock's
        time (its latency on the autopilot link, milliseconds, is not made up for). True if taken."""
        if not is_utc(time_unix_usec):
            return False
        self._own_utc_s = time_unix_usec / 1e6 - now_s
        return True

    def _ages(self, slot: NDArray[np.int64], now_s: float) -> NDArray[np.float64]:
        """How long ago each peer's held report was taken [s], to move it on by.

        On the common time base (both clocks known), the report's age on UTC, to the millisecond
        its ``time_boot_ms`` carries (one millisecond or less: 0); with ``move_on`` never less than
        the time since its receipt (it was taken before it arrived) nor more than
        :data:`MAX_LINK_AGE_S` beyond. Without a time base, the time since receipt with
        ``move_on``, else 0 (lock-step: a state is read at the time it holds for).
        """
        since = now_s - self._rx_s[slot]
        floor = since if self.move_on else np.zeros(len(slot))
        if self._own_utc_s is None:
            return floor
        sample_ms = self._epoch_ms[slot] + self._fields[slot, 0]
        utc_age = np.round((now_s + self._own_utc_s) * 1000.0 - sample_ms) / 1000.0
        # Autopilots stamp whole (truncated) milliseconds: an age within one is no age at all.
        utc_age[np.abs(utc_age) <= 0.001] = 0.0
        # A report younger on UTC than the floor (its receipt with move_on, else now), beyond the
        # stamps' jitter, shows clocks that disagree, not a fast radio: it is aged by its receipt.
        known = np.isfinite(utc_age) & (utc_age >= floor - CLOCK_DISAGREE_S)
        self.time_base_refused += int(np.count_nonzero(np.isfinite(utc_age) & ~known))
        return np.where(known, np.clip(np.where(known, utc_age, 0.0), floor, floor + MAX_LINK_AGE_S), floor)

    def prune(self, now_s: float) -> int:
        """Forget entries older than ``drop_after_s``; returns how many were dropped."""
        old = np.flatnonzero(self._have & (now_s - self._rx_s > self.drop_after_s))
        for slot in old:
            log.info("peer %d dropped (silent for > %.1f s)", slot, self.drop_after_s)
        self._have[old] = False
        self._silent[old] = False
        self._phase_rx[old] = -np.inf
        for s in [s for s, (_, t) in self._pending_formation.items() if now_s - t > self.drop_after_s]:
            del self._pending_formation[s]
        self.dropped += len(old)
        return len(old)

    def fresh(self, now_s: float) -> PeerArrays:
        """Fresh peers as FCM input rows: one vectorised geodetic conversion for all of them.

        Each position is moved on by its velocity over its age (:meth:`_ages`: constant
        velocity, as the escape system predicts the others, docs/algorithm.md): the time
        it spent on the radio, where a common time base tells it, and with ``move_on`` the
        time since it was received (the daemon reads the swarm link after its tick, so a
        state waits up to a period in the table).

        A peer whose position does not convert to finite local numbers is left
        out (and counted as ``bad_field``): nothing non-finite reaches the FCM.
        """
        slot = np.flatnonzero(self._have & (now_s - self._rx_s <= self.timeout_s))
        pos, vel = decode_fields(self.frame, self._fields[slot])
        ok = np.isfinite(pos).all(axis=1) & np.isfinite(vel).all(axis=1)
        if not ok.all():
            for s in slot[~ok]:
                self._reject("bad_field", int(s), "no finite local position")
            self._have[slot[~ok]] = False
            slot, pos, vel = slot[ok], pos[ok], vel[ok]
        age = self._ages(slot, now_s)
        moved = age > 0.0  # a state of exactly now stays the same bits (lock-step: swarm = batch)
        pos[moved, :2] += vel[moved, :2] * age[moved, None]
        return PeerArrays(sysid=slot.astype(np.int64), pos_ne_m=pos[:, :2].copy(),
                          vel_ne_mps=vel[:, :2].copy(), formation=self._formation[slot],
                          phase=self._phases(slot, now_s))

    def _silent_slots(self, now_s: float) -> NDArray[np.int64]:
        age = now_s - self._rx_s
        return np.flatnonzero(self._have & (age > self.timeout_s) & (age <= self.drop_after_s))

    def watch(self, now_s: float) -> tuple[list[int], list[int]]:
        """Peers that fell silent since the last call, and peers dropped (forgotten) now.

        With a silent-peer model a peer is silent from ``timeout_s`` after its last
        report until it is dropped; without one nothing is ever silent.
        """
        fell: list[int] = []
        if self.silent is not None:
            new = self._silent_slots(now_s)
            new = new[~self._silent[new]]
            self._silent[new] = True
            self.silenced += len(new)
            fell = [int(s) for s in new]
            for s in fell:
                log.info("peer %d silent for %.1f s: an obstacle until %.1f s after its last report",
                         s, now_s - self._rx_s[s], self.drop_after_s)
        dropped = [int(s) for s in np.flatnonzero(self._have & (now_s - self._rx_s > self.drop_after_s))]
        self.prune(now_s)
        return fell, dropped

    def obstacles(self, now_s: float, own_pos_ne_m: ArrayLike) -> PeerArrays:
        """Silent peers as FCM obstacle rows (sorted by sysid): the worst-case point of each one's
        uncertainty disc seen from ``own_pos_ne_m``, in a formation of its own
        (:func:`obstacle_formation`), with its last velocity while it is dead-reckoned and
        zero once it is held. Empty without a silent-peer model."""
        model = self.silent
        slot = np.zeros(0, dtype=np.int64) if model is None else self._silent_slots(now_s)
        if model is None or len(slot) == 0:
            return _no_peers()
        pos, vel = decode_fields(self.frame, self._fields[slot])
        ok = np.isfinite(pos).all(axis=1) & np.isfinite(vel).all(axis=1)
        slot, pos, vel = slot[ok], pos[ok, :2], vel[ok, :2]
        age = now_s - self._rx_s[slot]
        moving = age < model.dead_reckoning_s
        centre = pos + vel * np.minimum(age, model.dead_reckoning_s)[:, None]
        radius = model.radius_m(age, self._limits[slot, 0], self._limits[slot, 1])
        own = np.asarray(own_pos_ne_m, dtype=np.float64).reshape(2)
        away = own - centre
        dist = np.hypot(away[:, 0], away[:, 1])
        # A peer exactly where we are has no direction: any one will do (probability zero).
        unit = np.where(dist[:, None] > 0, away / np.where(dist > 0, dist, 1.0)[:, None], (1.0, 0.0))
        gap = np.maximum(dist - radius, model.min_gap_m)
        point = own - unit * gap[:, None]
        return PeerArrays(sysid=slot.astype(np.int64), pos_ne_m=point,
                          vel_ne_mps=np.where(moving[:, None], vel, 0.0), formation=obstacle_formation(slot),
                          phase=np.full(len(slot), NO_PHASE, dtype=np.int64))

    # ------------------------------------------------------------------ inspection

    @property
    def entries(self) -> dict[int, PeerEntry]:
        """Every held entry by sysid (a snapshot, for logs and tests)."""
        out = {}
        for s in (int(s) for s in np.flatnonzero(self._have)):
            f = [int(v) for v in self._fields[s]]
            approx = (float(self._approx[s, 0]), float(self._approx[s, 1]))
            f_rx = float(self._formation_rx[s])
            state = RawPosition(s, f[0], tuple(f[1:]), approx)  # type: ignore[arg-type]
            out[s] = PeerEntry(s, state, float(self._rx_s[s]), int(self._formation[s]),
                               None if math.isnan(f_rx) else f_rx)
        return out

    def counters(self) -> dict[str, int]:
        """Accepted / dropped / per-reason rejection counts."""
        return {"accepted": self.accepted, "dropped": self.dropped, "peers": int(self._have.sum()),
                "copies": self.copies, "silenced": self.silenced, "peer_times": self.peer_times,
                "time_base_refused": self.time_base_refused, "silent": int(self._silent.sum()),
                **{f"rejected_{k}": v for k, v in self.rejected.items()}}

    def sysids(self) -> Iterable[int]:
        return [int(s) for s in np.flatnonzero(self._have)]
