"""The peer table: what the companion knows of the other vehicles, and its plausibility filter.

One entry per peer sysid holds its last state (local north/east, altitude,
velocity), its formation, when it was received and the peer's own
``time_boot_ms``. Entries older than ``timeout_s`` are not given to the FCM;
entries older than ``drop_after_s`` are forgotten. Everything implausible is
rejected with a per-reason counter and never raises (MAVLINK.md "Peer table"):

=================  ==============================================================
``bad_field``      NaN / out-of-range / unreadable fields
``jump``           a move that would need more than the physical maximum speed
``unknown_sysid``  a sysid that is not in the mission (closed swarm only)
``own_sysid``      our own sysid heard on the swarm link
``out_of_order``   ``time_boot_ms`` older than the one already held
``duplicate``      ``time_boot_ms`` equal to the one already held
``bad_component``  a GLOBAL_POSITION_INT not from the autopilot component (1)
``bad_formation``  an FCS_FORM index the mission does not have
=================  ==============================================================
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fcs_companion.geodesy import LocalFrame
from fcs_companion.mavlink.packets import (
    AUTOPILOT_COMPID,
    PacketError,
    RawPosition,
    decode_raw_positions,
    read_global_position,
)

__all__ = ["REJECT_REASONS", "PeerArrays", "PeerEntry", "PeerTable"]

log = logging.getLogger(__name__)

REJECT_REASONS = ("bad_field", "jump", "unknown_sysid", "own_sysid", "out_of_order", "duplicate",
                  "bad_component", "bad_formation")

UNKNOWN_FORMATION = -1
"""Formation of a peer whose membership is not known (only separation applies to it)."""


@dataclass(slots=True)
class PeerEntry:
    """The last accepted state of one peer."""

    sysid: int
    state: RawPosition
    """As received; converted to local metres, with every fresh peer at once, by :meth:`PeerTable.fresh`."""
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

    def __len__(self) -> int:
        return len(self.sysid)


class PeerTable:
    """Peers heard on the swarm link.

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
        drop_after_s: entries older than this are forgotten [s] (default 10 x timeout).
        jump_slack_m: position noise allowed on top of max speed x elapsed time [m].
    """

    def __init__(self, frame: LocalFrame, own_sysid: int, known_formations: Mapping[int, int],
                 closed: bool, n_formations: int, max_speed_mps: float, timeout_s: float = 1.0,
                 drop_after_s: float | None = None, jump_slack_m: float = 5.0) -> None:
        if not timeout_s > 0:
            raise ValueError("timeout_s must be > 0")
        self.frame = frame
        self.own_sysid = own_sysid
        self.known_formations = dict(known_formations)
        self.closed = closed
        self.n_formations = n_formations
        self.max_speed_mps = max_speed_mps
        self.timeout_s = timeout_s
        self.drop_after_s = 10.0 * timeout_s if drop_after_s is None else drop_after_s
        self.jump_slack_m = jump_slack_m
        self.entries: dict[int, PeerEntry] = {}
        self.rejected: dict[str, int] = dict.fromkeys(REJECT_REASONS, 0)
        self.accepted = 0
        self.dropped = 0
        self._pending_formation: dict[int, tuple[int, float]] = {}

    def _reject(self, reason: str, sysid: object, detail: str = "") -> bool:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        log.debug("peer %s rejected (%s) %s", sysid, reason, detail)
        return False

    def _check_sysid(self, sysid: int) -> bool:
        if sysid == self.own_sysid:
            return self._reject("own_sysid", sysid)
        if not 1 <= sysid <= 255 or (self.closed and sysid not in self.known_formations):
            return self._reject("unknown_sysid", sysid)
        return True

    def on_global_position(self, msg: object, now_s: float) -> bool:
        """Offer a peer's GLOBAL_POSITION_INT; True if it was accepted."""
        try:
            sysid = int(msg.get_srcSystem())  # type: ignore[attr-defined]
            compid = int(msg.get_srcComponent())  # type: ignore[attr-defined]
        except Exception:
            return self._reject("bad_field", "?", "no header")
        if not self._check_sysid(sysid):
            return False
        if compid != AUTOPILOT_COMPID:
            return self._reject("bad_component", sysid, f"compid {compid}")
        try:
            state = read_global_position(self.frame, msg, self.max_speed_mps)
        except PacketError as exc:
            return self._reject(exc.reason, sysid, exc.detail)
        except Exception as exc:  # never let a hostile packet raise out of the table
            return self._reject("bad_field", sysid, repr(exc))
        return self.offer_state(state, now_s)

    def offer_state(self, state: RawPosition, now_s: float) -> bool:
        """Offer a checked position (checks order, jump, sysid); True if accepted."""
        sysid = state.sysid
        if not self._check_sysid(sysid):
            return False
        old = self.entries.get(sysid)
        # A stale entry is no reference: the peer may have rebooted (time_boot_ms
        # restarts) or flown far while unheard, so a fresh start is accepted.
        if old is not None and now_s - old.received_s <= self.timeout_s:
            dt_ms = state.time_boot_ms - old.state.time_boot_ms
            if dt_ms == 0:
                return self._reject("duplicate", sysid)
            if dt_ms < 0:
                return self._reject("out_of_order", sysid, f"{state.time_boot_ms} < {old.state.time_boot_ms}")
            dist = math.hypot(state.approx_ne_m[0] - old.state.approx_ne_m[0],
                              state.approx_ne_m[1] - old.state.approx_ne_m[1])
            if dist > self.max_speed_mps * dt_ms / 1000.0 + self.jump_slack_m:
                return self._reject("jump", sysid, f"{dist:.1f} m in {dt_ms} ms")
        if old is not None:
            formation, f_rx = old.formation, old.formation_received_s
        else:
            formation = self.known_formations.get(sysid, UNKNOWN_FORMATION)
            f_rx = None
            pending = self._pending_formation.pop(sysid, None)
            if pending is not None:
                formation, f_rx = pending
        self.entries[sysid] = PeerEntry(sysid, state, now_s, formation, f_rx)
        self.accepted += 1
        return True

    def on_formation(self, sysid: int, formation: int, now_s: float) -> bool:
        """A peer's FCS_FORM membership; True if accepted."""
        if not self._check_sysid(sysid):
            return False
        if not isinstance(formation, int) or not 0 <= formation < self.n_formations:
            return self._reject("bad_formation", sysid, f"{formation!r}")
        entry = self.entries.get(sysid)
        if entry is None:
            self._pending_formation[sysid] = (formation, now_s)
        else:
            if entry.formation != formation:
                log.info("peer %d now in formation %d (was %d)", sysid, formation, entry.formation)
            entry.formation = formation
            entry.formation_received_s = now_s
        return True

    def prune(self, now_s: float) -> int:
        """Forget entries older than ``drop_after_s``; returns how many were dropped."""
        old = [s for s, e in self.entries.items() if now_s - e.received_s > self.drop_after_s]
        for s in old:
            del self.entries[s]
            log.info("peer %d dropped (silent for > %.1f s)", s, self.drop_after_s)
        for s in [s for s, (_, t) in self._pending_formation.items() if now_s - t > self.drop_after_s]:
            del self._pending_formation[s]
        self.dropped += len(old)
        return len(old)

    def fresh_entries(self, now_s: float) -> list[PeerEntry]:
        """Entries received within ``timeout_s``, sorted by sysid."""
        return [self.entries[s] for s in sorted(self.entries)
                if now_s - self.entries[s].received_s <= self.timeout_s]

    def fresh(self, now_s: float) -> PeerArrays:
        """Fresh peers as FCM input rows: one vectorised geodetic conversion for all of them.

        A peer whose position does not convert to finite local numbers is left
        out (and counted as ``bad_field``): nothing non-finite reaches the FCM.
        """
        es = self.fresh_entries(now_s)
        pos, vel = decode_raw_positions(self.frame, [e.state for e in es])
        ok = np.all(np.isfinite(pos), axis=1) & np.all(np.isfinite(vel), axis=1)
        if not ok.all():
            for e in (e for e, good in zip(es, ok, strict=True) if not good):
                self._reject("bad_field", e.sysid, "no finite local position")
                del self.entries[e.sysid]
        return PeerArrays(
            sysid=np.array([e.sysid for e in es], dtype=np.int64)[ok],
            pos_ne_m=pos[ok, :2].copy(),
            vel_ne_mps=vel[ok, :2].copy(),
            formation=np.array([e.formation for e in es], dtype=np.int64)[ok])

    def counters(self) -> dict[str, int]:
        """Accepted / dropped / per-reason rejection counts."""
        return {"accepted": self.accepted, "dropped": self.dropped, "peers": len(self.entries),
                **{f"rejected_{k}": v for k, v in self.rejected.items()}}

    def sysids(self) -> Iterable[int]:
        return sorted(self.entries)
