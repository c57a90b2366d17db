"""The datagrams of a swarm run's attack faults: a flood of junk and a forger without the swarm key.

Both make what a transmitter in range of the victim's radio would send; the fault injector
(:mod:`sitl_harness.swarm.faults`) hands them to the radio emulator, which delivers them to the
victim's companion from its member socket. Each keeps a count of what it made, by kind, for the
fault's report entry.

The forger's frames, in turn (docs/sitl.md, "Faults"):

- ``peer_unsigned`` / ``peer_wrong_key``: GLOBAL_POSITION_INT claiming a genuine peer's sysid,
  placed a few metres ahead of the victim to push it (the separation term), unsigned or signed with
  a key of the forger's own whose timestamps run ten years ahead (the stream lock-out attack: a
  receiver that took the timestamp before checking the signature would refuse the genuine peer's
  frames from then on);
- ``fake_peer_unsigned`` / ``fake_peer_wrong_key``: the same from another mission sysid;
- ``time_ahead_unsigned`` / ``time_ahead_wrong_key``: the genuine peer's sysid with its
  ``time_boot_ms`` an hour ahead (a receiver that took it would refuse the genuine reports as old);
- ``param_set_*``: PARAM_SET FCS_ENGAGE = 0 for the victim's companion from sysid 200;
- ``command_*``: COMMAND_LONG DO_SET_MODE (PX4 Hold / ArduPilot LOITER's number 5) for it from 200.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from typing import Any

import numpy as np

from fcs_companion.geodesy import encode_gpi
from fcs_companion.mavlink.link import mavlink
from fcs_companion.mavlink.packets import AUTOPILOT_COMPID, COMPANION_COMPID
from fcs_companion.mavlink.signing import signing_timestamp
from sitl_harness.emulator import EmulatedVehicle

__all__ = ["FORGED_KINDS", "JUNK_KINDS", "Flood", "Forger"]

_TEN_YEARS_S = 10 * 365.25 * 86400.0
_HOUR_MS = 3_600_000
_PUSH_M = 3.0  # the forged peer's distance ahead of the victim (inside any separation radius)
FORGED_KINDS = ("peer_unsigned", "peer_wrong_key", "fake_peer_unsigned", "fake_peer_wrong_key",
                "time_ahead_unsigned", "time_ahead_wrong_key", "param_set_unsigned", "param_set_wrong_key",
                "command_unsigned", "command_wrong_key")
"""What the forger sends, in turn."""
JUNK_KINDS = ("fd_ff", "cut_header", "bad_crc", "mavlink1")
"""A junk flood's broken frames: ``fd ff``, a MAVLink 2 header cut short, a whole frame with a wrong
CRC, a MAVLink 1 start with random bytes (a random flood's datagrams are counted as ``random``)."""


class Flood:
    """Junk datagrams: random bytes of sizes drawn in ``size_b``, or (``size_b`` None) small broken
    MAVLink frames (``fd ff``, truncated headers, whole frames with a wrong CRC, MAVLink 1 starts)."""

    def __init__(self, size_b: tuple[int, int] | None, rng: np.random.Generator) -> None:
        self._size = size_b
        self._rng = rng
        self.sent: Counter[str] = Counter()

    def datagram(self) -> bytes:
        """The next junk datagram."""
        rng = self._rng
        if self._size is not None:
            self.sent["random"] += 1
            return rng.bytes(int(rng.integers(self._size[0], self._size[1] + 1)))
        kind = JUNK_KINDS[int(rng.integers(len(JUNK_KINDS)))]
        self.sent[kind] += 1
        if kind == "fd_ff":
            return b"\xfd\xff"
        if kind == "cut_header":
            return b"\xfd" + rng.bytes(int(rng.integers(1, 9)))
        if kind == "bad_crc":  # random bytes after a plausible start: the CRC fails
            length = int(rng.integers(0, 64))
            return bytes([0xFD, length, 0, 0]) + rng.bytes(6 + length + 2)
        return b"\xfe" + rng.bytes(int(rng.integers(1, 20)))


class Forger:
    """An attacker on the radio without the swarm key, forging frames for one victim.

    Args:
        victim: the attacked vehicle (its true state places the forged peers).
        peer, fake: the vehicles whose sysids are claimed (a genuine peer, another mission sysid).
        forger_sysid: the sysid its PARAM_SET and COMMAND_LONG come from.
        rng: for its own signing key.
    """

    def __init__(self, victim: EmulatedVehicle, peer: EmulatedVehicle, fake: EmulatedVehicle,
                 forger_sysid: int, rng: np.random.Generator) -> None:
        self._victim, self._peer, self._fake = victim, peer, fake
        self._forger_sysid = forger_sysid
        self._key = rng.bytes(32)
        self._mavs: dict[tuple[int, int, bool], Any] = {}
        self._next = 0
        self.sent: Counter[str] = Counter()

    def _mav(self, sysid: int, compid: int, signed: bool) -> Any:
        """The forger's MAVLink 2 encoder for one identity, with a wrong key ten years ahead if signed."""
        key = (sysid, compid, signed)
        if key not in self._mavs:
            mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
            if signed:
                mav.signing.secret_key = self._key
                mav.signing.sign_outgoing = True
                mav.signing.link_id = 0
                mav.signing.timestamp = signing_timestamp(time.time() + _TEN_YEARS_S)
            self._mavs[key] = mav
        return self._mavs[key]

    def datagram(self) -> bytes:
        """The next forged frame (the kinds in turn)."""
        kind = FORGED_KINDS[self._next % len(FORGED_KINDS)]
        self._next += 1
        signed = kind.endswith("wrong_key")
        if kind.startswith("param_set"):
            msg = mavlink.MAVLink_param_set_message(self._victim.sysid, COMPANION_COMPID, b"FCS_ENGAGE", 0.0,
                                                    mavlink.MAV_PARAM_TYPE_REAL32)
            sysid, compid = self._forger_sysid, 190
        elif kind.startswith("command"):
            msg = mavlink.MAVLink_command_long_message(self._victim.sysid, COMPANION_COMPID,
                                                       mavlink.MAV_CMD_DO_SET_MODE, 0,
                                                       float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), 5.0,
                                                       0.0, 0.0, 0.0, 0.0, 0.0)
            sysid, compid = self._forger_sysid, 190
        else:
            claimed = self._fake if kind.startswith("fake_peer") else self._peer
            ahead_ms = _HOUR_MS if kind.startswith("time_ahead") else 0
            msg = self._pushing_position(claimed, ahead_ms)
            sysid, compid = claimed.sysid, AUTOPILOT_COMPID
        self.sent[kind] += 1
        return bytes(msg.pack(self._mav(sysid, compid, signed)))

    def _pushing_position(self, claimed: EmulatedVehicle, ahead_ms: int) -> Any:
        """GLOBAL_POSITION_INT as from ``claimed``, placed just ahead of the victim at its velocity, stamped
        just after the claimed vehicle's own clock (``ahead_ms`` more)."""
        v = self._victim
        vel = np.asarray(v.vel_ne_mps, dtype=float)
        speed = float(np.hypot(*vel))
        heading = vel / speed if speed > 0.2 else np.array([1.0, 0.0])
        pos = np.asarray(v.pos_ne_m, dtype=float) + _PUSH_M * heading
        f = encode_gpi(v.frame, [pos[0], pos[1], -v.alt_m], [vel[0], vel[1], 0.0])
        hdg = round(math.degrees(math.atan2(heading[1], heading[0])) * 100) % 36000
        boot_ms = (claimed.telemetry.time_boot_ms() + 1 + ahead_ms) % 2**32
        return mavlink.MAVLink_global_position_int_message(
            boot_ms, int(f.lat), int(f.lon), int(f.alt), int(f.relative_alt), int(f.vx), int(f.vy), int(f.vz),
            hdg)
