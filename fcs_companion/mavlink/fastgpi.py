"""A struct-based decoder for GLOBAL_POSITION_INT frames, the bulk of the swarm link's traffic.

pymavlink's generic parser costs about 7 us per message (a Python state machine
fed one frame at a time, a message object with a header object); with every
peer sending GLOBAL_POSITION_INT at the control rate it was most of the
companion's per-peer cost. :func:`split_raw` splits those frames off itself
(MAVLink 2 ``0xFD`` and MAVLink 1 ``0xFE``, CRC-16/MCRF4XX with crc_extra
104, a MAVLink 2 payload with its trailing zeros cut padded back to 28 bytes)
and hands every other byte range - other messages, signed or otherwise flagged
frames, bad CRCs, garbage, incomplete frames - to pymavlink unchanged, so
pymavlink still decides, counts and reports everything that is not a clean
GLOBAL_POSITION_INT. The result is field for field what pymavlink returns
(tests/unit/test_fastgpi.py compares the two).
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from fastcrc import crc16
from numpy.typing import NDArray

__all__ = ["FIELDS", "GLOBAL_POSITION_INT_ID", "PAYLOAD_DTYPE", "GlobalPositionInt", "PositionBatch",
           "pack_payload", "position_batch", "split_raw"]

GLOBAL_POSITION_INT_ID = 33
_CRC_EXTRA = bytes([104])  # crc_extra of GLOBAL_POSITION_INT in the common dialect
_PAYLOAD = struct.Struct("<IiiiihhhH")  # wire order: fields sorted by size, as pymavlink packs them
_PAYLOAD_LEN = _PAYLOAD.size  # 28
PAYLOAD_DTYPE = np.dtype([("time_boot_ms", "<u4"), ("lat", "<i4"), ("lon", "<i4"), ("alt", "<i4"),
                          ("relative_alt", "<i4"), ("vx", "<i2"), ("vy", "<i2"), ("vz", "<i2"),
                          ("hdg", "<u2")])
"""The same payload as a numpy record, to decode many at once with ``np.frombuffer``."""
FIELDS = ("time_boot_ms", "lat", "lon", "alt", "relative_alt", "vx", "vy", "vz")
"""The columns of :attr:`PositionBatch.fields`: what a peer table keeps of a GLOBAL_POSITION_INT."""
_ZEROS = bytes(_PAYLOAD_LEN)
_CRC = struct.Struct("<H")
_V2, _V1 = 0xFD, 0xFE
_V2_HEADER, _V1_HEADER = 10, 6
_mcrf4xx = crc16.mcrf4xx


Header = tuple[int, int, int]
"""(sysid, compid, seq) of a frame."""


class GlobalPositionInt:
    """A decoded GLOBAL_POSITION_INT with the part of pymavlink's message interface the daemon uses."""

    __slots__ = ("_compid", "_seq", "_sysid", "alt", "hdg", "lat", "lon", "relative_alt", "time_boot_ms",
                 "vx", "vy", "vz")

    def __init__(self, header: Header, payload: bytes) -> None:
        self._sysid, self._compid, self._seq = header
        (self.time_boot_ms, self.lat, self.lon, self.alt, self.relative_alt, self.vx, self.vy, self.vz,
         self.hdg) = _PAYLOAD.unpack(payload)

    def get_type(self) -> str:
        return "GLOBAL_POSITION_INT"

    def get_msgId(self) -> int:  # noqa: N802 - pymavlink's name
        return GLOBAL_POSITION_INT_ID

    def get_srcSystem(self) -> int:  # noqa: N802
        return self._sysid

    def get_srcComponent(self) -> int:  # noqa: N802
        return self._compid

    def get_seq(self) -> int:
        return self._seq

    def __repr__(self) -> str:
        return (f"GLOBAL_POSITION_INT(sysid={self._sysid}, compid={self._compid}, "
                f"time_boot_ms={self.time_boot_ms}, lat={self.lat}, lon={self.lon}, alt={self.alt})")


def _frame_at(data: bytes, o: int) -> tuple[int, Header | None, bytes]:
    """(length, header, 28-byte payload) of the frame starting at ``o``: header None when it is not
    a clean, unsigned GLOBAL_POSITION_INT; length 0 when no whole frame can be delimited there."""
    n = len(data)
    magic = data[o]
    if magic == _V2:
        if o + _V2_HEADER > n:
            return 0, None, b""
        plen, flags = data[o + 1], data[o + 2]
        length = _V2_HEADER + plen + 2 + (13 if flags & 0x01 else 0)
        if o + length > n:
            return 0, None, b""
        msgid = data[o + 7] | data[o + 8] << 8 | data[o + 9] << 16
        if msgid != GLOBAL_POSITION_INT_ID or flags != 0 or plen > _PAYLOAD_LEN:
            return length, None, b""
        header = _V2_HEADER
    elif magic == _V1:
        if o + _V1_HEADER > n:
            return 0, None, b""
        plen = data[o + 1]
        length = _V1_HEADER + plen + 2
        if o + length > n:
            return 0, None, b""
        if data[o + 5] != GLOBAL_POSITION_INT_ID or plen != _PAYLOAD_LEN:
            return length, None, b""
        header = _V1_HEADER
    else:
        return 0, None, b""
    end = o + header + plen
    if _mcrf4xx(_CRC_EXTRA, _mcrf4xx(data[o + 1:end])) != _CRC.unpack_from(data, end)[0]:
        return length, None, b""  # pymavlink reports the bad CRC
    payload = data[o + header:end]
    if plen < _PAYLOAD_LEN:  # MAVLink 2 cuts trailing zero bytes
        payload += _ZEROS[plen:]
    if magic == _V2:
        head = (data[o + 5], data[o + 6], data[o + 4])
    else:
        head = (data[o + 3], data[o + 4], data[o + 2])
    return length, head, payload


def split_raw(data: bytes) -> Iterator[tuple[Header, bytes] | bytes]:
    """The frames of one chunk that starts on a frame boundary, in order.

    Yields ``(header, payload)`` for every clean GLOBAL_POSITION_INT and, for
    everything else, the bytes for pymavlink: one whole frame at a time while
    frames can be delimited, then the rest of the chunk in one piece (garbage,
    a frame cut off at the end of the chunk).
    """
    o, n = 0, len(data)
    while o < n:
        length, head, payload = _frame_at(data, o)
        if length == 0:
            yield data[o:]
            return
        yield (head, payload) if head is not None else data[o:o + length]
        o += length


def pack_payload(msg: Any) -> bytes:
    """The 28-byte wire payload of a decoded GLOBAL_POSITION_INT (pymavlink's or ours)."""
    return _PAYLOAD.pack(msg.time_boot_ms, msg.lat, msg.lon, msg.alt, msg.relative_alt, msg.vx, msg.vy,
                         msg.vz, msg.hdg)


@dataclass(frozen=True, slots=True)
class PositionBatch:
    """Many received GLOBAL_POSITION_INTs as arrays, in arrival order."""

    sysid: NDArray[np.int64]
    compid: NDArray[np.int64]
    fields: NDArray[np.int64]
    """(M, 8) wire integers, columns :data:`FIELDS`."""

    def __len__(self) -> int:
        return len(self.sysid)


def position_batch(headers: list[tuple[int, int]], payloads: list[bytes]) -> PositionBatch:
    """One batch from each message's (sysid, compid) and 28-byte payload: one ``np.frombuffer`` for all."""
    if not payloads:  # most reads of a quiet link: skip the array work
        return _EMPTY
    rec = np.frombuffer(b"".join(payloads), dtype=PAYLOAD_DTYPE)
    head = np.array(headers, dtype=np.int64).reshape(-1, 2)
    fields = np.empty((len(rec), len(FIELDS)), dtype=np.int64)
    for k, name in enumerate(FIELDS):
        fields[:, k] = rec[name]
    return PositionBatch(head[:, 0], head[:, 1], fields)


_EMPTY = PositionBatch(np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64),
                       np.zeros((0, len(FIELDS)), dtype=np.int64))
for _a in (_EMPTY.sysid, _EMPTY.compid, _EMPTY.fields):
    _a.setflags(write=False)  # shared by every empty read
