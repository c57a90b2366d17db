"""Faults scheduled into a swarm run (``fcs-sitl swarm --fault``), and what they did.

A fault is written ``KIND:VEHICLES@START[+DURATION]``, times in simulated
seconds after start-up (``20``, ``20s``, ``2.5s``), vehicles as sysids and
ranges (``3``, ``1-3,7``):

- ``kill:3@20s`` - SIGKILL vehicle 3's companion;
- ``restart:3@30s`` - start it again (killed first if it still runs); in flight
  it waits for the operator unless the mission allows re-engagement
  (``companion.reengage_after_restart``);
- ``link-block:3@20s+5s`` - vehicle 3's autopilot link cut for 5 s;
- ``mode-override:3=LOITER@20s`` - a ground station switches vehicle 3 to
  LOITER (a mode of the personality; PX4's AUTO.* modes also by their short
  name);
- ``gps-loss:3@20s+5s`` - vehicle 3 loses its own position for 5 s;
- ``partition:1-5/6-10@30s+20s`` - the swarm radio split in two groups (which
  together hold every vehicle) for 20 s;
- ``disarm:3@20s`` - a ground station force-disarms vehicle 3 in flight
  (COMMAND_LONG ARM_DISARM, param1 0, param2 21196): its motors stop and it drops;
- ``flood:3@20s+10s``, ``flood:3=RATE[xSIZE]@20s+10s`` - junk datagrams sent by the
  radio to vehicle 3's companion, RATE a second (default 1000), SIZE bytes each
  (``N`` or ``LO-HI``, ``k`` = 1000, default ``10k-65507``; ``junk``: small broken
  MAVLink frames such as ``fd ff``);
- ``forge:3@20s+10s``, ``forge:3=RATE@20s+10s`` - an attacker on the radio without
  the swarm key sends vehicle 3's companion RATE forged frames a second (default
  100): peer positions unsigned and signed with a wrong key ten years ahead,
  placed to push the victim, a peer's ``time_boot_ms`` an hour ahead, PARAM_SET
  and COMMAND_LONG from sysid 200 (:data:`FORGER_SYSID`);
- ``gps-jump:3=1000@20s+5s`` - vehicle 3's reported position (what its autopilot
  tells its companion, and so what the swarm hears) 1000 m north of the truth;
- ``gps-drift:3=0.5@20s+30s`` - it drifts north away from the truth at 0.5 m/s, and
  is back on the truth at the end.

Flood and forge datagrams leave the victim's member socket of the swarm radio
(:meth:`~sitl_harness.radio.SwarmNetwork.inject`), as a transmitter within range
of the victim's radio would be heard: the companion cannot tell them from the
radio's genuine deliveries by their source.

:func:`parse_fault` reads one (its errors say what is wrong with the text),
:func:`check_faults` checks a list against the mission and the run,
:class:`FaultInjector` carries them out at their times and :class:`FaultObserver`
records their effect for ``result.json``.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fcs_companion.errors import FcsError
from fcs_companion.mavlink.daemon import Phase
from fcs_companion.mavlink.link import mavlink
from fcs_companion.mission.model import sysid_ranges
from sitl_harness.emulator import VehicleHost
from sitl_harness.metrics import nearest_distances
from sitl_harness.radio import SwarmNetwork
from sitl_harness.swarm.attacks import Flood, Forger
from sitl_harness.swarm.companions import Companions

__all__ = ["FAULT_KINDS", "Fault", "FaultError", "FaultInjector", "FaultObserver", "check_faults",
           "parse_fault", "phase_name"]

FAULT_KINDS = {
    "kill": "SIGKILL the vehicles' companions",
    "restart": "start the vehicles' companions again",
    "link-block": "cut the vehicles' autopilot links for DURATION",
    "mode-override": "a ground station switches the vehicles to MODE",
    "gps-loss": "the vehicles lose their own position for DURATION",
    "partition": "split the swarm radio into groups A/B for DURATION",
    "disarm": "a ground station force-disarms the vehicles in flight",
    "flood": "junk datagrams (=RATE[xSIZE], default 1000 a second of 10k-65507 bytes; SIZE junk: "
             "broken frames) to the vehicles' companions for DURATION",
    "forge": "forged swarm frames without the key (=RATE, default 100 a second) to the vehicles' "
             "companions for DURATION",
    "gps-jump": "the vehicles' reported position =M metres north of the truth for DURATION",
    "gps-drift": "the vehicles' reported position drifts north at =M/S for DURATION",
}
"""Each fault kind and what it does."""
_LASTING = frozenset({"link-block", "gps-loss", "partition", "flood", "forge", "gps-jump", "gps-drift"})
"""The kinds that take +DURATION."""
_EXAMPLE = {"kill": "kill:3@20s", "restart": "restart:3@30s", "link-block": "link-block:3@20s+5s",
            "mode-override": "mode-override:3=LOITER@20s", "gps-loss": "gps-loss:3@20s+5s",
            "partition": "partition:1-5/6-10@30s+20s", "disarm": "disarm:3@20s",
            "flood": "flood:3=1000x10k-65k@20s+10s", "forge": "forge:3=100@20s+10s",
            "gps-jump": "gps-jump:3=1000@20s+5s", "gps-drift": "gps-drift:3=0.5@20s+30s"}
MAX_DATAGRAM_B = 65507
"""The largest UDP payload over IPv4 (a flood's largest datagram)."""
FLOOD_RATE_HZ, FLOOD_SIZE_B = 1000.0, (10_000, MAX_DATAGRAM_B)
"""A flood's datagrams a second and their size range [bytes] unless the fault says."""
FORGE_RATE_HZ = 100.0
"""A forge's frames a second unless the fault says."""
MAX_RATE_HZ = 20_000.0
"""Most datagrams a second a flood or forge sends (the machine runs the whole swarm too)."""
FORGER_SYSID = 200
"""The sysid the forger's PARAM_SET and COMMAND_LONG come from (in no mission of 1..199 vehicles)."""
FORCE_DISARM_MAGIC = 21196.0
"""ARM_DISARM param2 that skips the firmware's checks: a disarm in flight (PX4 and ArduPilot)."""
_NUMBER = re.compile(r"(\d+(?:\.\d*)?|\.\d+)")
_TIME = re.compile(r"(\d+(?:\.\d*)?|\.\d+)s?")
WINDOW_BEFORE_S = 5.0
"""The effect of a fault is observed from this long before it starts ..."""
WINDOW_AFTER_S = 10.0
"""... to this long after it ends (a fault without a duration ends where it starts)."""
HOVER_MPS = 0.3
"""A hit vehicle slower than this hovers (its time to hover: from the fault until it stays below)."""


class FaultError(FcsError, ValueError):
    """A ``--fault`` that cannot be used; the message says what is wrong with it."""


def phase_name(phase: int | None) -> str:
    """A companion phase's name (``none``: no companion heard, or it is not running)."""
    if phase is None:
        return "none"
    try:
        return Phase(phase).name
    except ValueError:
        return f"phase {phase}"


@dataclass(frozen=True, slots=True)
class Fault:
    """One scheduled fault.

    Attributes:
        text: as written.
        kind: one of :data:`FAULT_KINDS`.
        start_s: when it happens [s of mission time after start-up].
        duration_s: how long it lasts [s] (None: it does not end by itself).
        sysids: the vehicles it hits (for a partition: the first group).
        others: a partition's second group.
        mode: a mode override's flight mode.
        rate_hz: a flood's or forge's datagrams a second.
        size_b: a flood's datagram sizes (smallest, largest) [bytes]; None for a junk flood.
        amount: a GPS jump's offset [m] or a GPS drift's speed [m/s] (north).
    """

    text: str
    kind: str
    start_s: float
    duration_s: float | None
    sysids: tuple[int, ...]
    others: tuple[int, ...] = ()
    mode: str | None = None
    rate_hz: float | None = None
    size_b: tuple[int, int] | None = None
    amount: float | None = None

    @property
    def end_s(self) -> float:
        """When it ends (its start if it has no duration)."""
        return self.start_s + (self.duration_s or 0.0)

    def describe(self) -> str:
        """One line for the summary: ``link-block 3 at 20 s for 5 s``."""
        who = _compact(self.sysids) + (f" / {_compact(self.others)}" if self.kind == "partition" else "")
        mode = f" to {self.mode}" if self.mode else ""
        lasting = f" for {self.duration_s:g} s" if self.duration_s is not None else ""
        return f"{self.kind} {who}{mode}{self._what()} at {self.start_s:g} s{lasting}"

    def _what(self) -> str:
        """A flood's, forge's or GPS fault's own figures, for :meth:`describe`."""
        if self.kind == "flood":
            size = "junk frames" if self.size_b is None else f"{self.size_b[0]}-{self.size_b[1]} B"
            return f" ({self.rate_hz:g}/s, {size})"
        if self.kind == "forge":
            return f" ({self.rate_hz:g}/s)"
        if self.kind == "gps-jump":
            return f" by {self.amount:g} m north"
        if self.kind == "gps-drift":
            return f" at {self.amount:g} m/s north"
        return ""


def _compact(sysids: Sequence[int]) -> str:
    """``1-3,7`` for (1, 2, 3, 7): the fault syntax's own way of writing vehicles."""
    return sysid_ranges(sysids, ",")


def _seconds(text: str, what: str) -> float:
    if not _TIME.fullmatch(text):
        raise FaultError(f"{what} {text!r} is not a time in seconds (write e.g. 20s or 2.5)")
    return float(text.rstrip("s"))


def _sysids(text: str, what: str) -> tuple[int, ...]:
    out: list[int] = []
    if not text:
        raise FaultError(f"{what} is empty (write sysids and ranges, e.g. 3 or 1-3,7)")
    for part in text.split(","):
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", part.strip())
        if m is None:
            raise FaultError(f"{what}: {part!r} is not a sysid or a range like 1-5")
        lo, hi = int(m.group(1)), int(m.group(2) or m.group(1))
        if hi < lo:
            raise FaultError(f"{what}: range {part!r} runs backwards (write {hi}-{lo})")
        out.extend(range(lo, hi + 1))
    if len(set(out)) != len(out):
        raise FaultError(f"{what}: a vehicle is listed twice in {text!r}")
    return tuple(out)


def _split_time(text: str, kind: str) -> tuple[str, float, float | None]:
    """``VEHICLES@START[+DURATION]`` -> (VEHICLES, start, duration)."""
    if "@" not in text:
        raise FaultError(f"no start time: add @START, e.g. {_EXAMPLE[kind]}")
    target, _, when = text.rpartition("@")
    start_text, plus, dur_text = when.partition("+")
    start = _seconds(start_text, "start time")
    duration = _seconds(dur_text, "duration") if plus else None
    if kind in _LASTING and duration is None:
        raise FaultError(f"{kind} needs a duration: add +DURATION, e.g. {_EXAMPLE[kind]}")
    if kind not in _LASTING and duration is not None:
        raise FaultError(f"{kind} takes no duration (it lasts until the run ends): drop '+{dur_text}'")
    if duration is not None and duration <= 0:
        raise FaultError(f"duration {dur_text!r} must be more than 0 s")
    return target, start, duration


def parse_fault(text: str) -> Fault:
    """Read one ``KIND:VEHICLES@START[+DURATION]``; a :class:`FaultError` says what is wrong."""
    kind, colon, rest = text.strip().partition(":")
    if not colon:
        raise FaultError(f"expected KIND:VEHICLES@START[+DURATION], e.g. kill:3@20s (kinds: "
                         f"{', '.join(FAULT_KINDS)})")
    if kind not in FAULT_KINDS:
        raise FaultError(f"unknown fault kind {kind!r} (kinds: {', '.join(FAULT_KINDS)})")
    target, start, duration = _split_time(rest, kind)
    mode = None
    others: tuple[int, ...] = ()
    figures: dict[str, Any] = {}
    if kind == "mode-override":
        target, eq, mode = target.partition("=")
        if not eq or not mode:
            raise FaultError(f"mode-override needs the mode: VEHICLES=MODE, e.g. {_EXAMPLE[kind]}")
        mode = mode.upper()
    elif kind in _ARGUMENTS:
        target, eq, arg = target.partition("=")
        if eq and not arg:
            raise FaultError(f"nothing after '=' (e.g. {_EXAMPLE[kind]})")
        figures = _ARGUMENTS[kind](arg if eq else None)
    if kind == "partition":
        first, slash, second = target.partition("/")
        if not slash:
            raise FaultError(f"partition needs two groups A/B, e.g. {_EXAMPLE[kind]}")
        sysids, others = _sysids(first, "first group"), _sysids(second, "second group")
        both = sorted(set(sysids) & set(others))
        if both:
            raise FaultError(f"vehicles {_compact(both)} are in both groups")
    else:
        sysids = _sysids(target, "vehicles")
    return Fault(text.strip(), kind, start, duration, sysids, others, mode, **figures)


def _number(text: str, what: str) -> float:
    if not _NUMBER.fullmatch(text):
        raise FaultError(f"{what} {text!r} is not a number (e.g. 1000 or 0.5)")
    return float(text)


def _rate(text: str, kind: str) -> float:
    rate = _number(text, f"{kind} rate")
    if not 0 < rate <= MAX_RATE_HZ:
        raise FaultError(f"{kind} rate {text} must be more than 0 and at most {MAX_RATE_HZ:g} a second")
    return rate


def _bytes(text: str) -> int:
    """``800``, ``10k`` (k = 1000) -> bytes in 1..:data:`MAX_DATAGRAM_B`."""
    m = re.fullmatch(r"(\d+)(k?)", text)
    if m is None:
        raise FaultError(f"datagram size {text!r} is not a number of bytes (e.g. 800 or 10k)")
    size = int(m.group(1)) * (1000 if m.group(2) else 1)
    if not 1 <= size <= MAX_DATAGRAM_B:
        raise FaultError(f"datagram size {text} must be 1 to {MAX_DATAGRAM_B} bytes (a UDP datagram)")
    return size


def _flood_figures(arg: str | None) -> dict[str, Any]:
    """``RATE[xSIZE]``, SIZE ``N``, ``LO-HI`` or ``junk``."""
    if arg is None:
        return {"rate_hz": FLOOD_RATE_HZ, "size_b": FLOOD_SIZE_B}
    rate_text, x, size_text = arg.lower().partition("x")
    if x and not size_text:
        raise FaultError(f"nothing after 'x': write the size, e.g. {_EXAMPLE['flood']} or 1000xjunk")
    size: tuple[int, int] | None = FLOOD_SIZE_B
    if size_text == "junk":
        size = None
    elif size_text:
        lo_text, dash, hi_text = size_text.partition("-")
        lo = _bytes(lo_text)
        hi = _bytes(hi_text) if dash else lo
        if hi < lo:
            raise FaultError(f"datagram sizes {size_text!r} run backwards")
        size = (lo, min(hi, MAX_DATAGRAM_B))
    return {"rate_hz": _rate(rate_text, "flood"), "size_b": size}


def _forge_figures(arg: str | None) -> dict[str, Any]:
    return {"rate_hz": FORGE_RATE_HZ if arg is None else _rate(arg, "forge")}


def _gps_figures(kind: str, unit: str) -> Callable[[str | None], dict[str, Any]]:
    def figures(arg: str | None) -> dict[str, Any]:
        if arg is None:
            raise FaultError(f"{kind} needs how far: VEHICLES={unit}, e.g. {_EXAMPLE[kind]}")
        amount = _number(arg, f"{kind} {unit}")
        if not amount > 0:
            raise FaultError(f"{kind} {unit} must be more than 0")
        return {"amount": amount}
    return figures


_ARGUMENTS: dict[str, Callable[[str | None], dict[str, Any]]] = {
    "flood": _flood_figures, "forge": _forge_figures,
    "gps-jump": _gps_figures("gps-jump", "METRES"), "gps-drift": _gps_figures("gps-drift", "M/S")}
"""The kinds that take ``=ARGUMENT`` (besides mode-override) and how each reads it."""


def _override_mode(fault: Fault, modes: Sequence[str], controlled: str) -> str:
    """The personality's name of a mode override's mode (PX4's AUTO.X also as X)."""
    wanted = fault.mode or ""
    name = wanted if wanted in modes else f"AUTO.{wanted}" if f"AUTO.{wanted}" in modes else None
    choices = ", ".join(m for m in modes if m != controlled)
    if name is None:
        raise FaultError(f"no flight mode {wanted!r} on this autopilot (modes: {choices})")
    if name == controlled:
        raise FaultError(f"{name} is the mode the companion flies in, not an override (modes: {choices})")
    return name


def check_faults(faults: Sequence[Fault], sysids: Sequence[int], duration_s: float,
                 modes: Sequence[str], controlled_mode: str) -> list[Fault]:
    """Check every fault against the mission's vehicles, the run's length and the autopilot's
    modes; returns them in time order, mode names as the autopilot spells them."""
    known = set(sysids)
    out = []
    for f in faults:
        try:
            unknown = sorted(set(f.sysids + f.others) - known)
            if unknown:
                raise FaultError(f"no vehicle with sysid {_compact(unknown)} in the mission "
                                 f"(its sysids: {_compact(sorted(known))})")
            if f.kind == "partition" and set(f.sysids) | set(f.others) != known:
                missing = sorted(known - set(f.sysids) - set(f.others))
                raise FaultError(f"vehicles {_compact(missing)} are in neither group (the groups must hold "
                                 f"every vehicle)")
            if f.start_s >= duration_s:
                raise FaultError(f"starts at {f.start_s:g} s, not before the end of the run "
                                 f"({duration_s:g} s)")
            if f.kind == "mode-override":
                f = dataclasses.replace(f, mode=_override_mode(f, modes, controlled_mode))
            if f.kind == "forge" and (len(known) < 2 or FORGER_SYSID in known):
                raise FaultError(f"forge needs a mission of 2 to {FORGER_SYSID - 1} vehicles (it claims a "
                                 f"genuine peer's sysid, and {FORGER_SYSID} for its commands)")
        except FaultError as exc:
            raise FaultError(f"--fault {f.text}: {exc}") from None
        out.append(f)
    return sorted(out, key=lambda f: f.start_s)


# ---------------------------------------------------------------------------- carrying them out


@dataclass
class _Action:
    t_s: float
    fault: Fault
    begins: bool


class FaultInjector:
    """Carries out the faults at their times, as a ground station, a cable or a crash would.

    Args:
        faults: checked faults (:func:`check_faults`).
        sysids: the vehicles' sysids in row order.
        companions, host, net: the run's companions, emulated vehicles and radio.
        gcs: the ground station's MAVLink identity (mode overrides are sent as its SET_MODE, a
            forced disarm as its COMMAND_LONG).
        rng: the attackers' random stream (flood sizes and bytes, the forger's key).
    """

    def __init__(self, faults: Sequence[Fault], sysids: Sequence[int], companions: Companions,
                 host: VehicleHost, net: SwarmNetwork, gcs: mavlink.MAVLink,
                 rng: np.random.Generator | None = None) -> None:
        self.faults = list(faults)
        self._row = {int(s): k for k, s in enumerate(sysids)}
        for f in faults:  # check_faults says more; this keeps a caller that skipped it from a KeyError
            unknown = sorted(set(f.sysids + f.others) - set(self._row))
            if unknown:
                raise FaultError(f"--fault {f.text}: no vehicle with sysid {_compact(unknown)} "
                                 "in the mission")
        self._companions, self._host, self._net, self._gcs = companions, host, net, gcs
        self._actions = sorted([_Action(f.start_s, f, True) for f in faults]
                               + [_Action(f.end_s, f, False) for f in faults if f.duration_s is not None],
                               key=lambda a: a.t_s)
        n = len(sysids)
        self.link_blocked = np.zeros(n, dtype=bool)
        self.gps_lost = np.zeros(n, dtype=bool)
        self.restarted: list[int] = []
        """Rows whose companion was started again by the last :meth:`apply_due`."""
        self._rng = rng if rng is not None else np.random.default_rng(0)
        self._attacks: dict[int, tuple[Fault, list[tuple[int, Flood | Forger]]]] = {}
        """Running floods and forges by id(fault): each victim row and its attacker."""
        self._drifts: dict[int, Fault] = {}
        self.sent: dict[str, dict[str, Any]] = {}
        """What each flood and forge sent, by fault text: datagrams, bytes, and by kind of frame."""

    def rows(self, sysids: Sequence[int]) -> list[int]:
        """The rows of ``sysids``."""
        return [self._row[s] for s in sysids]

    def apply_due(self, t_s: float) -> list[tuple[Fault, bool]]:
        """Carry out every start and end due by ``t_s``; returns them as (fault, begins)."""
        self.restarted = []
        done = []
        while self._actions and self._actions[0].t_s <= t_s + 1e-9:
            a = self._actions.pop(0)
            (self._begin if a.begins else self._end)(a.fault)
            done.append((a.fault, a.begins))
        return done

    def _begin(self, f: Fault) -> None:
        rows = self.rows(f.sysids)
        if f.kind == "kill":
            for k in rows:
                self._companions.kill(k)
                self._net.forget(k)  # nothing more goes to the dead process's port
        elif f.kind == "restart":
            for k in rows:
                self._companions.restart(k)
                self._net.forget(k)  # the new process sends from a new port
                self._host.vehicles[k].companion.phase = None  # not heard from yet
                self._host.vehicles[k].safety.companion_restarted()
                self.restarted.append(k)
        elif f.kind == "link-block":
            self._set_blocked(rows, True)
        elif f.kind == "gps-loss":
            self._set_gps(rows, False)
        elif f.kind == "mode-override":
            self._override(rows, f.mode or "")
        elif f.kind == "partition":
            groups = [0] * len(self._row)
            for k in self.rows(f.others):
                groups[k] = 1
            self._net.partition(groups)
        elif f.kind == "disarm":
            self._force_disarm(rows)
        elif f.kind in ("flood", "forge"):
            self.sent[f.text] = {"datagrams": 0, "bytes": 0, "by_kind": {}}
            self._attacks[id(f)] = (f, [(k, self._attacker(f, k)) for k in rows])
        elif f.kind == "gps-jump":
            self._offset(rows, f.amount or 0.0)
        elif f.kind == "gps-drift":
            self._drifts[id(f)] = f

    def _end(self, f: Fault) -> None:
        rows = self.rows(f.sysids)
        if f.kind == "link-block":
            self._set_blocked(rows, False)
        elif f.kind == "gps-loss":
            self._set_gps(rows, True)
        elif f.kind == "partition":
            self._net.partition(None)
        elif f.kind in ("flood", "forge"):
            self._attacks.pop(id(f), None)
        elif f.kind in ("gps-jump", "gps-drift"):
            self._drifts.pop(id(f), None)
            self._offset(rows, 0.0)

    def send_due(self, t_s: float) -> None:
        """The running floods' and forges' datagrams due by mission time ``t_s`` (at their rate since
        their start), and the drifting positions' offsets at ``t_s``."""
        for f, attackers in self._attacks.values():
            due = math.floor(f.rate_hz * (min(t_s, f.end_s) - f.start_s) + 1e-9) if f.rate_hz else 0
            tally = self.sent[f.text]
            for k, attacker in attackers:
                for _ in range(max(0, due - sum(attacker.sent.values()))):
                    data = attacker.datagram()
                    if self._net.inject(k, data):
                        tally["datagrams"] += 1
                        tally["bytes"] += len(data)
            tally["by_kind"] = dict(sum((a.sent for _, a in attackers), Counter()))
        for f in self._drifts.values():
            self._offset(self.rows(f.sysids), (f.amount or 0.0) * max(0.0, min(t_s, f.end_s) - f.start_s))

    def _attacker(self, f: Fault, k: int) -> Flood | Forger:
        """A flood's junk or a forger for victim row ``k`` (claiming the next two vehicles' sysids)."""
        if f.kind == "flood":
            return Flood(f.size_b, self._rng)
        vehicles = self._host.vehicles
        n = len(vehicles)
        return Forger(vehicles[k], vehicles[(k + 1) % n], vehicles[(k + 2) % n if n > 2 else (k + 1) % n],
                      FORGER_SYSID, self._rng)

    def _offset(self, rows: list[int], north_m: float) -> None:
        for k in rows:
            self._host.vehicles[k].set_position_offset((north_m, 0.0))

    def _force_disarm(self, rows: list[int]) -> None:
        """ARM_DISARM(0, 21196) from the ground station, handled by the vehicle as its firmware does."""
        for k in rows:
            veh = self._host.vehicles[k]
            msg = mavlink.MAVLink_command_long_message(veh.sysid, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                       0.0, FORCE_DISARM_MAGIC, 0.0, 0.0, 0.0, 0.0, 0.0)
            veh.handle_datagram(bytes(msg.pack(self._gcs)))
        self._host.flush()

    def _set_blocked(self, rows: list[int], blocked: bool) -> None:
        for k in rows:
            self._host.block_link(k, blocked)
            self.link_blocked[k] = blocked

    def _set_gps(self, rows: list[int], valid: bool) -> None:
        for k in rows:
            self._host.vehicles[k].set_position_valid(valid)
            self.gps_lost[k] = not valid

    def _override(self, rows: list[int], mode: str) -> None:
        """SET_MODE from the ground station, handled by the vehicle as any GCS's would be."""
        for k in rows:
            veh = self._host.vehicles[k]
            msg = mavlink.MAVLink_set_mode_message(veh.sysid, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                                   veh.personality.custom_mode(mode))
            veh.handle_datagram(bytes(msg.pack(self._gcs)))
        self._host.flush()


# ---------------------------------------------------------------------------- their effect


@dataclass
class _Watch:
    """What is observed around one fault."""

    fault: Fault
    rows: list[int]
    min_sep_m: float = math.inf
    min_sep_affected_m: float = math.inf
    gap_s: dict[int, float] = field(default_factory=dict)
    speeds: dict[str, list[float]] = field(default_factory=dict)
    pairs: dict[str, np.ndarray] = field(default_factory=dict)
    min_sep_hit_after_m: float = math.inf  # from the start to the end of the run, not only the window
    still_since: dict[int, float | None] = field(default_factory=dict)  # below HOVER_MPS since then


class FaultObserver:
    """Each fault's observed effect, tick by tick: the companions' phase changes, the minimum
    separation around it, the longest setpoint gap at the vehicles it hit, their speed at its start
    and end, for a partition what each group heard from the other (radio deliveries), for a flood or
    forge what was sent and what the victims heard from their genuine peers before, during and after.

    Args:
        faults: the run's faults.
        rows_of: sysids -> rows.
        sysids: the vehicles' sysids in row order.
        net: the radio (its per-pair delivery counts).
        sent: what each flood and forge sent, by fault text (:attr:`FaultInjector.sent`, read at
            :meth:`report`).
    """

    def __init__(self, faults: Sequence[Fault], rows_of: Callable[[Sequence[int]], list[int]],
                 sysids: Sequence[int], net: SwarmNetwork,
                 sent: dict[str, dict[str, Any]] | None = None) -> None:
        self._sysid = [int(s) for s in sysids]
        self._net = net
        self._sent = sent if sent is not None else {}
        self._watches = [_Watch(f, rows_of(f.sysids + f.others)) for f in faults]  # a partition hits all
        self._rows_of = rows_of
        self.phase_changes: list[dict[str, Any]] = []
        """Every companion phase change of the run: t_s, sysid, from, to."""
        self.exits: list[dict[str, Any]] = []
        """Every companion that ended: t_s, sysid, status, killed."""
        self._phases: list[int | None] | None = None
        self._last_sp_t = np.zeros(len(sysids))
        self._sp_count = np.zeros(len(sysids), dtype=np.int64)
        self.max_setpoint_gap_s = np.zeros(len(sysids))
        """Each vehicle's longest setpoint gap over the whole flight [s]."""
        self.min_separation_m = math.inf
        """The smallest distance between any two flying vehicles over the whole flight [m]."""

    def phases(self, t_s: float, phases: Sequence[int | None]) -> None:
        """The companions' phases at ``t_s`` (None: not running or not heard); changes are kept."""
        if self._phases is not None:
            for k, (old, new) in enumerate(zip(self._phases, phases, strict=True)):
                if old != new:
                    self.phase_changes.append({"t_s": round(t_s, 3), "sysid": self._sysid[k],
                                               "from": phase_name(old), "to": phase_name(new)})
        self._phases = list(phases)

    def exited(self, t_s: float, sysid: int, status: str, killed: bool) -> None:
        """A companion process ended at ``t_s``."""
        self.exits.append({"t_s": round(t_s, 3), "sysid": sysid, "status": status, "killed": killed})

    def tick(self, t_s: float, pos: np.ndarray, vel: np.ndarray, active: np.ndarray,
             setpoints: Sequence[int]) -> None:
        """One flown tick: positions, velocities, who flew, each vehicle's setpoints received so far."""
        counts = np.asarray(setpoints, dtype=np.int64)
        self._last_sp_t[counts != self._sp_count] = t_s
        self._sp_count = counts
        gap = t_s - self._last_sp_t
        np.maximum(self.max_setpoint_gap_s, gap, out=self.max_setpoint_gap_s)
        md, _ = nearest_distances(pos, active)
        finite = md[np.isfinite(md)]
        if len(finite):
            self.min_separation_m = min(self.min_separation_m, float(finite.min()))
        for w in self._watches:
            f = w.fault
            if t_s + 1e-9 >= f.start_s:
                self._after_start(w, t_s, md, vel)
            if not f.start_s - WINDOW_BEFORE_S <= t_s + 1e-9 <= f.end_s + WINDOW_AFTER_S:
                continue
            finite = md[np.isfinite(md)]
            if len(finite):
                w.min_sep_m = min(w.min_sep_m, float(finite.min()))
            mine = md[w.rows]
            mine = mine[np.isfinite(mine)]
            if len(mine):
                w.min_sep_affected_m = min(w.min_sep_affected_m, float(mine.min()))
            if t_s + 1e-9 >= f.start_s:
                for k in w.rows:
                    w.gap_s[k] = max(w.gap_s.get(k, 0.0), float(gap[k]))
            self._moments(w, t_s, vel)

    def _after_start(self, w: _Watch, t_s: float, md: np.ndarray, vel: np.ndarray) -> None:
        """From the fault's start to the run's end: the hit vehicles' nearest distance; and, while a
        lasting fault lasts (one without a duration: to the end), since when each has hovered."""
        mine = md[w.rows]
        mine = mine[np.isfinite(mine)]
        if len(mine):
            w.min_sep_hit_after_m = min(w.min_sep_hit_after_m, float(mine.min()))
        if w.fault.duration_s is not None and t_s > w.fault.end_s + 1e-9:
            return
        for k in w.rows:
            since = w.still_since.get(k)
            w.still_since[k] = (t_s if since is None else since) if np.hypot(*vel[k]) < HOVER_MPS else None

    def _moments(self, w: _Watch, t_s: float, vel: np.ndarray) -> None:
        """Speeds and radio counts at the fault's start and end."""
        f = w.fault
        if "before" not in w.pairs:  # the window's first tick
            w.pairs["before"] = self._net.delivered_pairs.copy()
        for name, at in (("start", f.start_s), ("end", f.end_s)):
            if name not in w.speeds and t_s + 1e-9 >= at:
                w.speeds[name] = [round(float(np.hypot(*vel[k])), 3) for k in w.rows]
                w.pairs[name] = self._net.delivered_pairs.copy()
        w.pairs["last"] = self._net.delivered_pairs.copy()

    def report(self) -> list[dict[str, Any]]:
        """One entry per fault for ``result.json``."""
        return [self._entry(w) for w in self._watches]

    def _entry(self, w: _Watch) -> dict[str, Any]:
        f = w.fault
        lo, hi = f.start_s - WINDOW_BEFORE_S, f.end_s + WINDOW_AFTER_S
        hit = set(f.sysids) if f.kind != "partition" else set(self._sysid)
        entry: dict[str, Any] = {
            "fault": f.text, "kind": f.kind, "start_s": f.start_s, "end_s": f.end_s if f.duration_s else None,
            "sysids": list(f.sysids), "window_s": [lo, hi],
            "phase_changes": [c for c in self.phase_changes if c["sysid"] in hit and lo <= c["t_s"] <= hi],
            "min_separation_m": _finite_or_none(w.min_sep_m),
            "min_separation_of_hit_m": _finite_or_none(w.min_sep_affected_m),
            "max_setpoint_gap_s": {str(self._sysid[k]): round(g, 3) for k, g in w.gap_s.items()},
            "speed_at_start_mps": w.speeds.get("start"), "speed_at_end_mps": w.speeds.get("end"),
            "min_separation_of_hit_after_m": _finite_or_none(w.min_sep_hit_after_m),
            "time_to_hover_s": {str(self._sysid[k]): None if t is None else round(max(0.0, t - f.start_s), 3)
                                for k, t in w.still_since.items()},
        }
        if f.mode:
            entry["mode"] = f.mode
        entry.update(self._figures(f))
        if f.kind in ("flood", "forge"):
            entry["sent"] = self._sent.get(f.text, {"datagrams": 0, "bytes": 0, "by_kind": {}})
            entry["heard_by_hit"] = self._heard_by(w)
        if f.kind == "partition":
            entry["others"] = list(f.others)
            entry["heard"] = self._heard(w)
        else:
            entry["heard_from_hit"] = self._heard_from(w)
        return entry

    def _heard_from(self, w: _Watch) -> dict[str, int]:
        """Radio deliveries from the hit vehicles to the others while the fault lasted and after it
        (to the end of its window): a dead companion is silent, a restarted one heard again."""
        rest = [k for k in range(len(self._sysid)) if k not in w.rows]
        p = w.pairs
        zero = np.zeros_like(self._net.delivered_pairs)
        start, end, last = p.get("start", zero), p.get("end", p.get("last", zero)), p.get("last", zero)
        return {"during": int((end - start)[np.ix_(w.rows, rest)].sum()),
                "after": int((last - end)[np.ix_(w.rows, rest)].sum())}

    @staticmethod
    def _figures(f: Fault) -> dict[str, Any]:
        """A flood's, forge's or GPS fault's own figures, as the fault gave them."""
        if f.kind == "flood":
            return {"rate_hz": f.rate_hz, "size_b": list(f.size_b) if f.size_b else "junk"}
        if f.kind == "forge":
            return {"rate_hz": f.rate_hz}
        if f.kind == "gps-jump":
            return {"offset_north_m": f.amount}
        if f.kind == "gps-drift":
            return {"drift_north_mps": f.amount}
        return {}

    def _heard_by(self, w: _Watch) -> dict[str, int]:
        """Radio deliveries from the genuine peers to the hit vehicles before the fault (from its
        window's start), while it lasted and after it: an attack on a receiver leaves these alone,
        what the companion made of them its log's counters tell."""
        rest = [k for k in range(len(self._sysid)) if k not in w.rows]
        p = w.pairs
        zero = np.zeros_like(self._net.delivered_pairs)
        last = p.get("last", zero)
        start, end = p.get("start", last), p.get("end", last)

        def to_hit(m: np.ndarray) -> int:
            return int(m[np.ix_(rest, w.rows)].sum())

        return {"before": to_hit(start - p.get("before", zero)), "during": to_hit(end - start),
                "after": to_hit(last - end)}

    def _heard(self, w: _Watch) -> dict[str, int]:
        """Radio deliveries within and across the groups during the split and after it."""
        a, b = self._rows_of(w.fault.sysids), self._rows_of(w.fault.others)

        def between(m: np.ndarray) -> dict[str, int]:
            within = int(m[np.ix_(a, a)].sum() + m[np.ix_(b, b)].sum())
            return {"within": within, "across": int(m[np.ix_(a, b)].sum() + m[np.ix_(b, a)].sum())}

        p = w.pairs
        zero = np.zeros_like(self._net.delivered_pairs)
        during = between(p.get("end", p.get("last", zero)) - p.get("start", zero))
        after = between(p.get("last", zero) - p.get("end", p.get("last", zero)))
        return {"within_during": during["within"], "across_during": during["across"],
                "within_after": after["within"], "across_after": after["across"]}


def _finite_or_none(x: float) -> float | None:
    return round(x, 3) if math.isfinite(x) else None
