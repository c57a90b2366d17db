"""Fuzzing one companion (``fcs-sitl fuzz``): random and hostile MAVLink into a live daemon.

A real :class:`~fcs_companion.mavlink.daemon.Daemon` flies an emulated PX4 in process, on simulated
time, with five genuine peers reporting around it. Its swarm link is a real UDP socket on loopback;
the fuzzer writes datagrams to it, and line noise to its autopilot link. Every input is one of:

- ``bytes``: random bytes, now and then a datagram as large as UDP allows;
- ``magic``: random bytes behind a MAVLink 1 or 2 start byte;
- ``message``: a well-formed frame of a random message of the common dialect with random fields
  (NaN, infinities and the ends of every integer range included), from a random or a mission sysid;
- ``raw_frame``: a MAVLink 2 frame of a known message id with a valid checksum but a random payload of
  random length, so the decoders, not the checksum, must refuse it;
- ``mutation``: a genuine frame with bytes flipped, cut, repeated or joined to another;
- ``position``: a GLOBAL_POSITION_INT from a mission sysid with hostile values near the vehicle;
- ``task``: a ground station's PARAM_SET / PARAM_REQUEST_* to the companion with hostile values.

With a signing key, a share of the inputs is signed with it (an insider with the key, or a broken
peer), so the code behind the signature check is fuzzed as well; the rest is unsigned or signed with
a wrong key. Line noise on the autopilot link is byte-level only: random bytes and corrupt frames.

What it measures: exceptions out of the daemon (a crash), a service call that does not return within
``hang_s`` (a hang, interrupted by an alarm), the process's memory growth, and every FCM call whose
inputs hold a non-finite number or whose output does. A run repeats exactly for a seed.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import logging
import math
import random
import resource
import signal
import socket
import struct
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
from fastcrc import crc16

import fcs_companion.mavlink.daemon as daemon_module
from fcs_companion.cli_args import add_json, fraction, positive_float, positive_int, seed
from fcs_companion.clock import ManualClock
from fcs_companion.mavlink.daemon import Daemon, DaemonConfig, Phase
from fcs_companion.mavlink.link import Channel, mavlink, memory_pair, open_link
from fcs_companion.mavlink.packets import AUTOPILOT_COMPID, COMPANION_COMPID, encode_global_position
from fcs_companion.mavlink.params import PARAM_NAMES
from fcs_companion.mavlink.signing import signing_timestamp
from fcs_companion.mission import Mission, resolve
from sitl_harness.emulator.invariants import Allowances
from sitl_harness.emulator.personalities import personality_by_name
from sitl_harness.emulator.state import SpawnState
from sitl_harness.emulator.vehicle import EmulatedVehicle
from sitl_harness.progress import progress_bar

__all__ = ["KINDS", "FuzzHangError", "FuzzInputs", "FuzzReport", "FuzzRig", "fuzz_mission", "run_fuzz"]

KINDS = ("bytes", "magic", "message", "raw_frame", "mutation", "position", "task")
_WEIGHTS = (10, 10, 25, 20, 15, 12, 8)
OWN_SYSID = 1
PEER_SYSIDS = (2, 3, 4, 5, 6)
GCS_SYSID = 255
_ORIGIN = (47.397742, 8.545594, 488.0)
_ALT_M = 20.0
_UDP_MAX = 65507
_HOSTILE_FLOATS = (math.nan, math.inf, -math.inf, 0.0, -0.0, 1e-45, -1e-45, 3.4e38, -3.4e38, 1e6, -1e6)
_INT_RANGES = {"int8_t": (-2**7, 2**7 - 1), "uint8_t": (0, 2**8 - 1), "int16_t": (-2**15, 2**15 - 1),
               "uint16_t": (0, 2**16 - 1), "int32_t": (-2**31, 2**31 - 1), "uint32_t": (0, 2**32 - 1),
               "int64_t": (-2**63, 2**63 - 1), "uint64_t": (0, 2**64 - 1)}
_MESSAGES = sorted(mavlink.mavlink_map.items())


def fuzz_mission() -> dict[str, Any]:
    """The mission of the fuzzed vehicle (sysid 1) and its five genuine peers: a 3 km path north."""
    doc: dict[str, Any] = {
        "version": 1, "name": "fuzz", "description": "fcs-sitl fuzz: one companion under random input",
        "origin": {"lat_deg": _ORIGIN[0], "lon_deg": _ORIGIN[1], "alt_m": _ORIGIN[2]},
        "rate_hz": 10, "closed_swarm": True,
        "guide_paths": [{"name": "north", "points_ne_m": [[0.0, 0.0], [3000.0, 0.0]],
                         "trigger_spacing_m": 10.0}],
        "formations": [{"name": "alpha", "altitude_m": _ALT_M, "guide_path": "north", "end_action": "hold",
                        "vehicles": {"count": 1 + len(PEER_SYSIDS), "vmax_mps": 6.0, "amax_mps2": 4.0},
                        "spawn": {"center_ne_m": [0.0, 0.0], "radius_m": 15.0}}],
        "sim": {"duration_s": 3600.0, "warmup_s": 0.0, "seed": 1},
        # The emulated vehicle is flying when the companion comes up: let it engage.
        "companion": {"reengage_after_restart": True},
    }
    Mission.model_validate(doc)  # a bad mission here is a bug in this module: fail loudly
    return doc


# ---------------------------------------------------------------------- framing


def _crc(header_after_magic: bytes, payload: bytes, crc_extra: int) -> bytes:
    return struct.pack("<H", crc16.mcrf4xx(bytes([crc_extra]), crc16.mcrf4xx(header_after_magic + payload)))


def _sign(frame: bytes, key: bytes, link_id: int, timestamp: int) -> bytes:
    block = bytes([link_id]) + timestamp.to_bytes(6, "little")
    return frame + block + hashlib.sha256(key + frame + block).digest()[:6]


def frame_v2(msgid: int, payload: bytes, sysid: int, compid: int, seq: int, *, crc_extra: int,
             key: bytes | None = None, link_id: int = 0, timestamp: int = 0) -> bytes:
    """A MAVLink 2 frame with a valid checksum (and signature when ``key`` is given)."""
    flags = 0x01 if key is not None else 0x00
    head = bytes([len(payload), flags, 0, seq & 0xFF, sysid & 0xFF, compid & 0xFF])
    head += msgid.to_bytes(3, "little")
    frame = b"\xfd" + head + payload + _crc(head, payload, crc_extra)
    return _sign(frame, key, link_id, timestamp) if key is not None else frame


# ---------------------------------------------------------------------- inputs


class FuzzInputs:
    """A seeded stream of fuzz inputs (kind, datagram).

    Args:
        rng: the random stream; the inputs repeat for its seed.
        key: the swarm's signing key, or None for an unsigned swarm.
        frame: the mission frame (for positions near the vehicle).
        now_s: wall time for signing timestamps [s since 1970].
    """

    def __init__(self, rng: random.Random, key: bytes | None, frame: Any, now_s: Callable[[], float]) -> None:
        self.rng = rng
        self.key = key
        self.frame = frame
        self.now_s = now_s
        self._seq = 0
        self._ts = 0
        self._genuine: list[bytes] = []
        """Recent well-formed frames, the material of mutations."""

    # -- helpers
    def _sysid(self) -> int:
        r = self.rng.random()
        if r < 0.5:
            return self.rng.choice(PEER_SYSIDS)
        if r < 0.6:
            return OWN_SYSID
        if r < 0.7:
            return GCS_SYSID
        return self.rng.randrange(256)

    def _signing(self) -> tuple[bytes | None, int]:
        """(key, timestamp) to sign with: the swarm key, a wrong key, or none."""
        if self.key is None:
            return None, 0
        r = self.rng.random()
        self._ts = max(self._ts + 1, signing_timestamp(self.now_s()))
        if r < 0.6:
            return self.key, self._ts
        if r < 0.8:
            return self.rng.randbytes(32), self._ts + self.rng.choice((0, 10**9, 10**13))
        return None, 0

    def _float(self) -> float:
        r = self.rng.random()
        if r < 0.4:
            return self.rng.choice(_HOSTILE_FLOATS)
        if r < 0.7:
            return self.rng.uniform(-100.0, 100.0)
        return struct.unpack("<f", self.rng.randbytes(4))[0]  # any bit pattern, NaNs included

    def _int(self, ctype: str) -> int:
        lo, hi = _INT_RANGES[ctype]
        return self.rng.choice((lo, hi, 0, 1, self.rng.randint(lo, hi), self.rng.randint(lo, hi)))

    def _field(self, ctype: str, length: int) -> Any:
        if ctype == "char":
            return self.rng.randbytes(self.rng.randint(0, max(length, 1)))
        one = self._float if ctype in ("float", "double") else (lambda: self._int(ctype))
        if length:
            return [one() for _ in range(length)]
        return one()

    def _pack(self, msg: Any, sysid: int, compid: int) -> bytes:
        key, ts = self._signing()
        mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        mav.seq = self._seq & 0xFF
        self._seq += 1
        if key is not None:
            mav.signing.secret_key = key
            mav.signing.sign_outgoing = True
            mav.signing.link_id = self.rng.choice((0, 1))
            mav.signing.timestamp = ts
        data = bytes(msg.pack(mav, force_mavlink1=self.rng.random() < 0.1 and msg.id < 256))
        self._genuine = [*self._genuine[-31:], data]
        return data

    # -- the kinds
    def bytes_(self) -> bytes:
        if self.rng.random() < 0.01:
            return self.rng.randbytes(self.rng.randint(2000, _UDP_MAX))
        return self.rng.randbytes(self.rng.randint(0, 300))

    def magic(self) -> bytes:
        return self.rng.choice((b"\xfd", b"\xfe")) + self.rng.randbytes(self.rng.randint(0, 280))

    def message(self) -> bytes:
        _, cls = self.rng.choice(_MESSAGES)
        lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
        values = [self._field(t, lengths[n]) for n, t in zip(cls.fieldnames, cls.fieldtypes, strict=True)]
        try:
            msg = cls(*values)
            return self._pack(msg, self._sysid(), self.rng.randrange(256))
        except (struct.error, TypeError, ValueError, OverflowError):
            return self.raw_frame()  # a field pymavlink itself cannot pack: the raw form says the same

    def raw_frame(self) -> bytes:
        msgid, cls = self.rng.choice(_MESSAGES)
        payload = self.rng.randbytes(self.rng.randint(0, 255))
        key, ts = self._signing()
        self._seq += 1
        return frame_v2(msgid, payload, self._sysid(), self.rng.randrange(256), self._seq,
                        crc_extra=cls.crc_extra, key=key, link_id=self.rng.choice((0, 1)), timestamp=ts)

    def mutation(self) -> bytes:
        if not self._genuine:
            return self.position()
        data = bytearray(self.rng.choice(self._genuine))
        op = self.rng.randrange(4)
        if op == 0 and data:
            for _ in range(self.rng.randint(1, 4)):
                data[self.rng.randrange(len(data))] ^= 1 << self.rng.randrange(8)
        elif op == 1:
            data = data[: self.rng.randrange(len(data) + 1)]
        elif op == 2:
            data = data * self.rng.randint(2, 5)
        else:
            data += self.rng.choice(self._genuine)
        return bytes(data)

    def position(self) -> bytes:
        r = self.rng.random()
        pos = (self.rng.uniform(-50.0, 200.0), self.rng.uniform(-50.0, 50.0))
        vel = (self.rng.uniform(-40.0, 40.0), self.rng.uniform(-40.0, 40.0))
        try:
            t_ms, alt_m = self.rng.randrange(2**32), self.rng.uniform(-10.0, 60.0)
            msg = encode_global_position(self.frame, t_ms, pos, alt_m, vel)
        except (struct.error, OverflowError, ValueError):
            msg = None
        if msg is None or r < 0.4:  # the fields at random, of the message's own types
            cls = mavlink.MAVLink_global_position_int_message
            msg = cls(*[self._int(t) for t in cls.fieldtypes])
        compid = self.rng.choice((AUTOPILOT_COMPID, COMPANION_COMPID, 0))
        return self._pack(msg, self.rng.choice((*PEER_SYSIDS, OWN_SYSID)), compid)

    def task(self) -> bytes:
        r = self.rng.random()
        target = self.rng.choice((OWN_SYSID, OWN_SYSID, 0, self.rng.randrange(256)))
        comp = self.rng.choice((COMPANION_COMPID, COMPANION_COMPID, 0, self.rng.randrange(256)))
        if r < 0.7:
            known = self.rng.random() < 0.9
            name = self.rng.choice(PARAM_NAMES) if known else self.rng.randbytes(8).hex()
            msg: Any = mavlink.MAVLink_param_set_message(target, comp, name.encode(), self._float(),
                                                         self.rng.choice((9, 9, 6, 0, 255)))
        elif r < 0.85:
            msg = mavlink.MAVLink_param_request_list_message(target, comp)
        else:
            name = self.rng.choice(PARAM_NAMES)
            index = self._int("int16_t")
            msg = mavlink.MAVLink_param_request_read_message(target, comp, name.encode(), index)
        return self._pack(msg, self.rng.choice((GCS_SYSID, GCS_SYSID, self.rng.randrange(256))),
                          self.rng.randrange(256))

    def next(self) -> tuple[str, bytes]:
        kind = self.rng.choices(KINDS, _WEIGHTS)[0]
        make = {"bytes": self.bytes_, "magic": self.magic, "message": self.message,
                "raw_frame": self.raw_frame, "mutation": self.mutation, "position": self.position,
                "task": self.task}[kind]
        return kind, make()

    def line_noise(self) -> bytes:
        """Byte-level noise for the autopilot link: random bytes or a corrupt frame (no forged messages)."""
        if self._genuine and self.rng.random() < 0.5:
            data = bytearray(self.rng.choice(self._genuine))
            data[self.rng.randrange(len(data))] ^= 0xFF  # the checksum no longer matches
            return bytes(data[: self.rng.randint(1, len(data))])
        return self.rng.randbytes(self.rng.randint(1, 200))


# ---------------------------------------------------------------------- the rig


class FuzzHangError(Exception):
    """A daemon call that did not return in time."""


@dataclasses.dataclass
class FuzzReport:
    """What one fuzz run found."""

    inputs: int = 0
    line_noise: int = 0
    kinds: Counter[str] = dataclasses.field(default_factory=Counter)
    crashes: list[dict[str, str]] = dataclasses.field(default_factory=list)
    caught_errors: int = 0
    """Exceptions the daemon's own safety net caught (its tick_errors and handler_errors): bugs too."""
    hangs: list[dict[str, str]] = dataclasses.field(default_factory=list)
    nonfinite: list[str] = dataclasses.field(default_factory=list)
    fcm_calls: int = 0
    ticks_navigating: int = 0
    phases: Counter[str] = dataclasses.field(default_factory=Counter)
    service_max_ms: float = 0.0
    service_p99_ms: float = 0.0
    rss_start_mb: float = 0.0
    rss_end_mb: float = 0.0
    rss_peak_mb: float = 0.0
    genuine_sent: int = 0
    genuine_fresh_pct: float = 0.0
    daemon_counters: dict[str, int] = dataclasses.field(default_factory=dict)
    rigs: int = 0

    @property
    def failed(self) -> bool:
        return bool(self.crashes or self.caught_errors or self.hangs or self.nonfinite)

    def as_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["kinds"], out["phases"] = dict(self.kinds), dict(self.phases)
        out["failed"] = self.failed
        return out


def _rss_mb() -> float:
    with open("/proc/self/statm", encoding="ascii") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def _nonfinite(name: str, value: Any) -> str | None:
    arr = np.asarray(value, dtype=np.float64) if not isinstance(value, np.ndarray) else value
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        return name
    return None


def _note(report: FuzzReport, bad: list[str]) -> None:
    if len(report.nonfinite) < 20:
        report.nonfinite.append(", ".join(bad))


@contextmanager
def watch_fcm(report: FuzzReport) -> Iterator[None]:
    """Route the daemon's FCM calls through a check of every input and output for non-finite numbers.

    It wraps the one FCM function the daemon imports, and restores it on exit."""
    real = daemon_module.compute_accelerations

    def checked(*args: Any, **kwargs: Any) -> Any:
        report.fcm_calls += 1
        params = args[6] if len(args) > 6 else kwargs.get("params")
        named = [("pos", args[0]), ("vel", args[1]), ("vmax", args[3]), ("amax", args[4])]
        if params is not None:
            named += [(f"params.{f.name}", getattr(params, f.name)) for f in dataclasses.fields(params)
                      if isinstance(getattr(params, f.name), float)]
        bad = [n for n, v in named if _nonfinite(n, v)]
        targets = np.asarray(args[5])
        rows = kwargs.get("rows")
        if rows is not None and not np.isfinite(targets[list(rows)]).all():
            bad.append("target")
        if bad:  # recorded before the FCM runs: it refuses non-finite input itself (ParameterError)
            _note(report, bad)
        accel, escaped = real(*args, **kwargs)
        if not np.isfinite(accel).all():
            _note(report, ["accel (output)"])
        return accel, escaped

    daemon_module.compute_accelerations = checked
    try:
        yield
    finally:
        daemon_module.compute_accelerations = real


@contextmanager
def _alarm(seconds: float) -> Iterator[None]:
    def ring(_signum: int, _frame: object) -> None:
        raise FuzzHangError(f"no return within {seconds:g} s")

    old = signal.signal(signal.SIGALRM, ring)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, old)


class FuzzRig:
    """A live daemon between an in-process emulated PX4 (in-memory link) and a UDP swarm link.

    Time is simulated: one :meth:`tick` moves the vehicle and the genuine peers by one control period
    and lets the daemon serve. ``key``: the swarm's signing key (None: ``--unsigned``)."""

    def __init__(self, key: bytes | None, seed: int) -> None:
        self.resolved = resolve(Mission.model_validate(fuzz_mission()), 1)
        self.dt_s = self.resolved.params.dt_s
        self.key = key
        self.clock = ManualClock(1000.0)
        spec = self.resolved.vehicle(OWN_SYSID)
        self.vehicle = EmulatedVehicle(OWN_SYSID, personality_by_name("px4"), self.resolved.frame,
                                       spawn=SpawnState(pos_ne_m=spec.spawn_pos_ne_m, alt_m=_ALT_M,
                                                        airborne=True),
                                       rng=np.random.default_rng(seed), clock=self.clock)
        # The mission lets the companion engage a vehicle already flying; the safety checker knows.
        self.vehicle.safety.allow = Allowances(reengage_after_restart=True)
        ap_daemon, self._ap = memory_pair("autopilot", "vehicle")
        probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        probe.bind(("127.0.0.1", 0))
        self.swarm_port = probe.getsockname()[1]
        probe.close()  # the daemon's link binds it again at once; loopback ports are not taken in between
        swarm_link = open_link(f"udpin:127.0.0.1:{self.swarm_port}")
        config = DaemonConfig(sysid=OWN_SYSID, gcs_sysids=(GCS_SYSID,))
        self.daemon = Daemon(self.resolved, config, Channel(ap_daemon, OWN_SYSID, COMPANION_COMPID),
                             Channel(swarm_link, OWN_SYSID, AUTOPILOT_COMPID, signing_key=key, link_id=1),
                             self.clock, self.clock)
        self.sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sender.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 22)
        # Companions speak on the swarm link as their vehicle's autopilot component.
        self._peers = {s: mavlink.MAVLink(None, srcSystem=s, srcComponent=AUTOPILOT_COMPID)
                       for s in PEER_SYSIDS}
        if key is not None:
            for mav in self._peers.values():
                mav.signing.secret_key, mav.signing.sign_outgoing, mav.signing.link_id = key, True, 1
        self.genuine_sent = 0
        self.daemon.start()

    def close(self) -> None:
        self.daemon.shutdown("fuzz rig closed")
        for ch in (self.daemon.autopilot, self.daemon.swarm):
            ch.close()
        self._ap.close()
        self.sender.close()

    def send_swarm(self, data: bytes) -> None:
        # A datagram over the loopback's limit is not sent: nothing to judge.
        with contextlib.suppress(OSError):
            self.sender.sendto(data, ("127.0.0.1", self.swarm_port))

    def send_autopilot(self, data: bytes) -> None:
        self._ap.write(data)

    def _genuine_peers(self, t_s: float) -> None:
        """The five genuine peers: a loose ring about the vehicle's position, all flying north."""
        own = self.vehicle.pos_ne_m
        for i, mav in enumerate(self._peers.values()):
            a = 2.0 * math.pi * i / len(self._peers)
            pos = (float(own[0]) + 12.0 * math.cos(a), float(own[1]) + 12.0 * math.sin(a))
            if self.key is not None:
                mav.signing.timestamp = max(mav.signing.timestamp + 1, signing_timestamp(time.time()))
            msg = encode_global_position(self.resolved.frame, round(t_s * 1000), pos, _ALT_M, (3.0, 0.0))
            self.send_swarm(bytes(msg.pack(mav)))
            self.genuine_sent += 1

    def tick(self) -> None:
        """One control period: the vehicle moves and reports, the peers report, the daemon serves."""
        self.clock.advance(self.dt_s)
        self.vehicle.step(self.dt_s)
        for packet in self.vehicle.drain_outbox():
            self._ap.write(packet)
        self._genuine_peers(self.clock.monotonic() - 1000.0)

    def serve(self) -> None:
        """Let the daemon serve, then hand what it sent to the vehicle."""
        self.daemon.service()
        for data in self._ap.read():
            self.vehicle.handle_datagram(data)

    def fresh_genuine(self) -> int:
        return int(np.isin(self.daemon.peers.fresh(self.clock.monotonic()).sysid, PEER_SYSIDS).sum())


def _describe(exc: BaseException, data: bytes, kind: str) -> dict[str, str]:
    return {"kind": kind, "error": f"{type(exc).__name__}: {exc}", "input_hex": data[:512].hex()}


class _Campaign:
    """One fuzz run: rigs one after another, each fed ``per_tick`` inputs a control period."""

    def __init__(self, inputs: int, seed: int, signed: bool, per_tick: int, noise_share: float,
                 hang_s: float, progress: bool) -> None:
        self.total, self.seed, self.per_tick = inputs, seed, per_tick
        self.noise_share, self.hang_s = noise_share, hang_s
        self.rng = random.Random(seed)
        self.key = self.rng.randbytes(32) if signed else None
        self.report = FuzzReport()
        self.durations_s: list[float] = []
        self.fresh = self.possible = 0
        self.bar = progress_bar(inputs, "inputs", "fuzz", disable=not progress)

    @property
    def done(self) -> bool:
        return self.report.inputs + self.report.line_noise >= self.total

    def feed(self, rig: FuzzRig, gen: FuzzInputs) -> list[tuple[str, bytes]]:
        """This period's inputs, sent; returns them as (kind, datagram)."""
        sent = []
        for _ in range(self.per_tick):
            if gen.rng.random() < self.noise_share:
                data = gen.line_noise()
                rig.send_autopilot(data)
                self.report.line_noise += 1
                sent.append(("line_noise", data))
            else:
                kind, data = gen.next()
                rig.send_swarm(data)
                self.report.inputs += 1
                self.report.kinds[kind] += 1
                sent.append((kind, data))
        self.bar.update(len(sent))
        return sent

    def serve(self, rig: FuzzRig, sent: list[tuple[str, bytes]]) -> None:
        """Let the daemon serve under the hang alarm; record what escaped it."""
        report = self.report
        t0 = time.perf_counter()
        try:
            with _alarm(self.hang_s):
                rig.serve()
        except FuzzHangError as exc:
            report.hangs.append(_describe(exc, b"".join(d for _, d in sent), "tick"))
        except Exception as exc:  # a crash: what the fuzzer looks for
            if len(report.crashes) < 20:
                kind, data = sent[-1] if sent else ("none", b"")
                report.crashes.append(_describe(exc, data, kind))
        self.durations_s.append(time.perf_counter() - t0)
        phase = rig.daemon.phase
        report.phases[phase.name] += 1
        if phase == Phase.NAVIGATE:
            report.ticks_navigating += 1
            self.fresh += rig.fresh_genuine()
            self.possible += len(PEER_SYSIDS)

    def fly(self, rig_ticks: int) -> None:
        """One rig from start-up on, for ``rig_ticks`` periods or until the inputs are spent."""
        report = self.report
        rig = FuzzRig(self.key, self.seed + report.rigs)
        report.rigs += 1
        gen = FuzzInputs(random.Random(self.rng.random()), self.key, rig.resolved.frame, time.time)
        try:
            for _ in range(rig_ticks):
                if self.done:
                    break
                rig.tick()
                self.serve(rig, self.feed(rig, gen))
        finally:
            report.genuine_sent += rig.genuine_sent
            for k, v in rig.daemon.stats().items():
                if isinstance(v, int) and not k.startswith("latency"):
                    report.daemon_counters[k] = report.daemon_counters.get(k, 0) + v
            rig.close()

    def finish(self) -> FuzzReport:
        report = self.report
        self.bar.close()
        counters = report.daemon_counters
        report.caught_errors = counters.get("tick_errors", 0) + counters.get("handler_errors", 0)
        report.rss_end_mb = _rss_mb()
        report.rss_peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        if self.durations_s:
            ms = np.asarray(self.durations_s) * 1000.0
            report.service_max_ms = float(ms.max())
            report.service_p99_ms = float(np.percentile(ms, 99))
        report.genuine_fresh_pct = 100.0 * self.fresh / self.possible if self.possible else 0.0
        return report


def run_fuzz(inputs: int, *, seed: int = 1, signed: bool = True, per_tick: int = 20,
             noise_share: float = 0.05, hang_s: float = 2.0, rig_ticks: int = 600,
             progress: bool = False) -> FuzzReport:
    """Feed ``inputs`` fuzz inputs to live daemons, ``per_tick`` a control period; returns the findings.

    A new rig (daemon, vehicle, peers) starts every ``rig_ticks`` periods, so every phase from start-up
    to navigation is fuzzed again and again. ``noise_share`` of the inputs go to the autopilot link as
    line noise instead."""
    run = _Campaign(inputs, seed, signed, per_tick, noise_share, hang_s, progress)
    run.report.rss_start_mb = _rss_mb()
    with watch_fcm(run.report):
        while not run.done:
            run.fly(rig_ticks)
    return run.finish()


def print_report(report: FuzzReport, settings: dict[str, Any], file: Any = sys.stdout) -> None:
    print(f"fuzz: {report.inputs} swarm inputs + {report.line_noise} autopilot line noise, "
          f"{report.rigs} daemon(s), seed {settings['seed']}, "
          f"{'signed' if settings['signed'] else 'unsigned'}",
          file=file)
    print("  inputs by kind: " + ", ".join(f"{k} {report.kinds[k]}" for k in KINDS), file=file)
    print(f"  crashes {len(report.crashes)}, errors caught inside the daemon {report.caught_errors}, "
          f"hangs {len(report.hangs)}, non-finite FCM calls {len(report.nonfinite)} of {report.fcm_calls}",
          file=file)
    print(f"  navigating {report.ticks_navigating} ticks; genuine peers fresh "
          f"{report.genuine_fresh_pct:.1f} % of the navigating ticks", file=file)
    print(f"  service time p99 {report.service_p99_ms:.2f} ms, max {report.service_max_ms:.1f} ms", file=file)
    print(f"  memory: resident {report.rss_start_mb:.0f} MB -> {report.rss_end_mb:.0f} MB, "
          f"peak {report.rss_peak_mb:.0f} MB", file=file)
    dropped = {k: v for k, v in sorted(report.daemon_counters.items())
               if v and k.startswith(("swarm_", "rejected", "tc_", "bad", "sign")) and k not in ("swarm_tx",)}
    print("  counted and dropped: " + ", ".join(f"{k} {v}" for k, v in dropped.items()), file=file)
    for what, found in (("crash", report.crashes), ("hang", report.hangs)):
        for item in found[:5]:
            print(f"  {what}: {item['kind']}: {item['error']} (input {item['input_hex'][:80]}...)", file=file)
    for names in report.nonfinite[:5]:
        print(f"  non-finite FCM input: {names}", file=file)


def _cmd_fuzz(args: argparse.Namespace) -> int:
    if not args.verbose:  # every refusal is logged, and refusals are what a fuzzer makes
        logging.getLogger("fcs_companion").setLevel(logging.ERROR)
    settings = {"inputs": args.inputs, "seed": args.seed, "signed": not args.unsigned,
                "per_tick": args.per_tick, "hang_s": args.hang, "noise_share": args.noise_share}
    report = run_fuzz(args.inputs, seed=args.seed, signed=not args.unsigned, per_tick=args.per_tick,
                      hang_s=args.hang, noise_share=args.noise_share, progress=True)
    print_report(report, settings)
    if args.json:
        from sitl_harness.records import versions, write_json

        write_json(args.json, {"settings": {**settings, "versions": versions()}, "results": report.as_dict()})
    return 1 if report.failed else 0


def register(sub: Any) -> None:
    """Add ``fcs-sitl fuzz``."""
    p = sub.add_parser(
        "fuzz", help="feed random and hostile MAVLink to a live companion; count crashes and hangs",
        description="Fuzz one real companion daemon in process: random bytes, random messages of the "
                    "common dialect, frames with valid checksums and random payloads, mutated frames, "
                    "hostile positions and task-controller writes on its swarm link (UDP on loopback), "
                    "and line noise on its autopilot link, while it flies an emulated PX4 among five "
                    "genuine peers. Reports crashes, hangs, memory growth and any non-finite number "
                    "reaching the FCM; exits 1 if there is any.")
    p.add_argument("--inputs", type=positive_int, default=100_000, metavar="N", help="number of inputs")
    p.add_argument("--seed", type=seed, default=1, help="seed of the inputs (a run repeats exactly for it)")
    p.add_argument("--unsigned", action="store_true",
                   help="fuzz an unsigned swarm link (default: signed, a share of the inputs with the key)")
    p.add_argument("--per-tick", type=positive_int, default=20, metavar="N",
                   help="inputs per control period of 0.1 s")
    p.add_argument("--noise-share", type=fraction, default=0.05, metavar="F",
                   help="share of the inputs sent to the autopilot link as line noise")
    p.add_argument("--hang", type=positive_float, default=2.0, metavar="S",
                   help="a daemon call longer than this counts as a hang [s]")
    add_json(p, "the findings")
    p.set_defaults(func=_cmd_fuzz)
