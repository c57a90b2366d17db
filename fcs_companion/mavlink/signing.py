"""MAVLink 2 message signing: key files, the signature check and the table of signing streams.

A signed MAVLink 2 frame ends in a 13-byte block: link id (1), timestamp (6,
little endian, 10 us units since 2015-01-01) and signature (6): the first 48
bits of SHA-256 over key + header + payload + CRC + link id + timestamp. A
receiver keeps the last timestamp of every stream (link id, sysid, compid) and
refuses one that does not move forward, so a recorded frame cannot be replayed.

:class:`SignatureCheck` checks the signature *before* it reads or writes any
stream state, as the MAVLink C library does: a frame signed with the wrong key
never touches the table, so it cannot move a genuine stream's timestamp (or the
receiver's clock) forward and lock the genuine sender out. A genuine frame whose
timestamp is more than the window ahead of the receiver's clock is refused too,
so a sender with a wrong clock cannot do the same; and the receiver's own
timestamps follow its own clock only. The table holds at most ``max_streams``
streams; a stream silent for longer than the window is forgotten first (any
replay of its frames is then older than the window and refused as such).
"""

from __future__ import annotations

import hashlib
import logging
import os
import stat
import time
from collections.abc import Callable
from pathlib import Path

from fcs_companion.errors import LinkError

__all__ = ["SIGNING_EPOCH_S", "SignatureCheck", "load_signing_key", "signing_timestamp"]

log = logging.getLogger(__name__)

SIGNING_EPOCH_S = 1420070400
"""2015-01-01T00:00:00Z, the zero of MAVLink 2 signing timestamps."""
_TICKS_PER_S = 100_000  # timestamps count 10 us units
_WINDOW_S = 60.0  # the MAVLink spec's "one minute" for a new stream; also the limit ahead
_MAX_STREAMS = 1024  # 250 vehicles x 2 components x 2 link ids
_SIG_BLOCK = 13


def signing_timestamp(now_s: float) -> int:
    """The MAVLink 2 signing timestamp of a wall-clock time [s since 1970]."""
    return int(max(now_s - SIGNING_EPOCH_S, 0.0) * _TICKS_PER_S)


def load_signing_key(path: str | Path) -> bytes:
    """A MAVLink 2 signing key: a file of exactly 32 raw bytes, or 64 hex digits (whitespace ignored).

    The file must be readable by its owner only (mode 0600 or 0400, as ssh wants of
    a private key) and the key must not be all zeros.

    Raises:
        LinkError: unreadable file, readable by others, wrong size/format or an all-zero key.
    """
    p = Path(path)
    try:
        with p.open("rb") as f:
            mode = os.fstat(f.fileno()).st_mode
            raw = f.read(4097)
    except OSError as exc:
        raise LinkError(str(p), f"cannot read signing key: {exc.strerror or exc}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise LinkError(str(p), f"signing key is accessible by others (mode {stat.S_IMODE(mode):04o}); "
                                f"chmod 600 {p}")
    key: bytes | None = raw if len(raw) == 32 else None
    if key is None:
        text = raw.decode("ascii", errors="replace").strip()
        if len(text) == 64:
            try:
                key = bytes.fromhex(text)
            except ValueError:
                key = None
    if key is None:
        raise LinkError(str(p), f"a signing key must be 32 raw bytes or 64 hex digits (got {len(raw)} bytes)")
    if not any(key):
        raise LinkError(str(p), "signing key is all zeros")
    return key


class SignatureCheck:
    """The receiving side of MAVLink 2 signing for one channel.

    Args:
        key: the 32-byte secret key.
        name: the link's name, for log lines.
        now: wall-clock time source [s since 1970].
        window_s: a new stream may be this far behind the receiver's clock, and
            any frame this far ahead of it [s].
        max_streams: most streams held at once.
    """

    REASONS = ("bad_signature", "old_timestamp", "future_timestamp", "streams_full")
    """What :meth:`check` refuses a frame for (each a :class:`ChannelStats` counter)."""

    def __init__(self, key: bytes, name: str, now: Callable[[], float] = time.time,
                 window_s: float = _WINDOW_S, max_streams: int = _MAX_STREAMS) -> None:
        if len(key) != 32:
            raise LinkError(name, "signing key must be 32 bytes")
        self._key = bytes(key)
        self.name = name
        self._now = now
        self._window = int(window_s * _TICKS_PER_S)
        self.max_streams = max_streams
        self.streams: dict[tuple[int, int, int], int] = {}
        """(link id, sysid, compid) -> last accepted timestamp."""
        self._log_next_s: dict[str, float] = {}
        self._log_held: dict[str, int] = {}

    def check(self, frame: bytes) -> str | None:
        """None if a whole signed MAVLink 2 frame is genuine and new, else the reason it is refused.

        The signature is checked first; only a genuine frame reads or changes the stream table.
        """
        body = frame[:-6]
        if hashlib.sha256(self._key + body).digest()[:6] != frame[-6:]:
            return self._refuse("bad_signature", frame)
        stamp = int.from_bytes(frame[-12:-6], "little")
        now = signing_timestamp(self._now())
        if stamp > now + self._window:
            return self._refuse("future_timestamp", frame)
        stream = (frame[-13], frame[5], frame[6])
        last = self.streams.get(stream)
        if last is None:
            if stamp < now - self._window:
                return self._refuse("old_timestamp", frame)
            if len(self.streams) >= self.max_streams and not self._forget_silent(now):
                return self._refuse("streams_full", frame)
        elif stamp <= last:
            return self._refuse("old_timestamp", frame)
        self.streams[stream] = stamp
        return None

    def _forget_silent(self, now: int) -> bool:
        """Drop the streams silent for longer than the window; True if room was made."""
        old = [s for s, t in self.streams.items() if t < now - self._window]
        for s in old:
            del self.streams[s]
        return len(self.streams) < self.max_streams

    def _refuse(self, reason: str, frame: bytes) -> str:
        """Log a refusal at most once per 10 s per reason, with the count held back since."""
        mono = time.monotonic()
        if mono >= self._log_next_s.get(reason, 0.0):
            held = self._log_held.pop(reason, 0)
            log.warning("%s: signed frame from %d/%d refused (%s)%s", self.name, frame[5], frame[6], reason,
                        f"; {held} more since the last such line" if held else "")
            self._log_next_s[reason] = mono + 10.0
        else:
            self._log_held[reason] = self._log_held.get(reason, 0) + 1
        return reason
