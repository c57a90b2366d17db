"""The frame splitter of the MAVLink channels, with a struct-based GLOBAL_POSITION_INT decoder.

pymavlink's generic parser costs about 7 us per message (a Python state machine
fed one frame at a time, a message object with a header object) and walks
garbage byte by byte; with every peer sending GLOBAL_POSITION_INT at the control
rate it was most of the companion's per-peer cost, and a flood of junk
datagrams could keep it busy for seconds. :func:`split_raw` delimits every frame
itself (MAVLink 2 ``0xFD`` and MAVLink 1 ``0xFE``), checks its CRC-16/MCRF4XX
with the message's CRC extra, decodes clean GLOBAL_POSITION_INT payloads with
``struct`` (a MAVLink 2 payload with its trailing zeros cut padded back to 28
bytes) and hands only whole frames with a good CRC of other messages (and the
signed frames, whose signature the channel checks) to pymavlink. Messages,
drops and counters are what pymavlink alone gives (tests/unit/mavlink/test_fastgpi.py
compares the two).
"""

from __future__ import annotations

import re
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from fastcrc import crc16
from numpy.typing import NDArray

__all__ = ["BAD_CRC", "BAD_FLAGS", "BAD_PREFIX", "FIELDS", "GLOBAL_POSITION_INT_ID", "PAYLOAD_DTYPE",
           "UNKNOWN_ID", "GlobalPositionInt", "Item", "PositionBatch", "pack_payload", "position_batch",
           "signed_position", "split_raw"]

GLOBAL_POSITION_INT_ID = 33
_GPI_CRC_EXTRA = bytes([104])  # the bulk of the traffic skips the table look-up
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


BAD_PREFIX, BAD_CRC, BAD_FLAGS, UNKNOWN_ID = 1, 2, 3, 4
"""What :func:`split_raw` yields, as an int, for bytes that are no valid frame: a run of bytes
before the next start marker, a frame whose CRC is wrong, a MAVLink 2 frame with an unknown
incompatibility flag, a frame of a message id the dialect does not have."""
_MAGIC = re.compile(rb"[\xfd\xfe]")

Item = tuple[Header, bytes] | bytes | int
"""One thing :func:`split_raw` found: a clean GLOBAL_POSITION_INT as (header, 28-byte payload),
any other whole frame with a good CRC (signed ones included) as its bytes, or a drop code."""


def split_raw(data: bytes, crc_extras: Mapping[int, bytes]) -> tuple[list[Item], int]:
    """The frames of ``data`` (starting on a frame boundary, or garbage), in order.

    Every frame is delimited and its CRC checked here (``crc_extras``: message id ->
    its one-byte CRC extra), so garbage costs a regular-expression search and a
    CRC, never a pass through pymavlink's byte-by-byte parser; pymavlink decodes
    only whole frames with a good CRC. A frame with a bad CRC is skipped whole, as
    pymavlink skips it.

    Returns:
        the items (see :data:`Item`) and the offset of an incomplete frame at the
        end of ``data`` (``len(data)`` when there is none).
    """
    out: list[Item] = []
    o, n = 0, len(data)
    while o < n:
        magic = data[o]
        if magic == _V2:
            if o + _V2_HEADER > n:
                break
            plen, flags = data[o + 1], data[o + 2]
            length = _V2_HEADER + plen + 2 + (13 if flags & 0x01 else 0)
            if o + length > n:
                break
            if flags & ~0x01:
                out.append(BAD_FLAGS)
                o += length
                continue
            msgid = data[o + 7] | data[o + 8] << 8 | data[o + 9] << 16
            header = _V2_HEADER
        elif magic == _V1:
            if o + _V1_HEADER > n:
                break
            plen, flags = data[o + 1], 0
            length = _V1_HEADER + plen + 2
            if o + length > n:
                break
            msgid = data[o + 5]
            header = _V1_HEADER
        else:
            m = _MAGIC.search(data, o)
            out.append(BAD_PREFIX)
            o = m.start() if m is not None else n
            continue
        extra = _GPI_CRC_EXTRA if msgid == GLOBAL_POSITION_INT_ID else crc_extras.get(msgid)
        end = o + header + plen
        if extra is None:
            out.append(UNKNOWN_ID)
        elif _mcrf4xx(extra, _mcrf4xx(data[o + 1:end])) != _CRC.unpack_from(data, end)[0]:
            out.append(BAD_CRC)
        elif msgid == GLOBAL_POSITION_INT_ID and flags == 0 and (
                plen <= _PAYLOAD_LEN if magic == _V2 else plen == _PAYLOAD_LEN):
            payload = data[o + header:end]
            if plen < _PAYLOAD_LEN:  # MAVLink 2 cuts trailing zero bytes
                payload += _ZEROS[plen:]
            head = (data[o + 5], data[o + 6], data[o + 4]) if magic == _V2 else (data[o + 3], data[o + 4],
                                                                                data[o + 2])
            out.append((head, payload))
        else:
            out.append(data[o:o + length])
        o += length
    return out, o


def signed_position(frame: bytes) -> tuple[Header, bytes] | None:
    """(header, 28-byte payload) of a whole signed MAVLink 2 GLOBAL_POSITION_INT frame whose
    signature was checked; None for any other message (or an oversized payload)."""
    plen = frame[1]
    if frame[7] != GLOBAL_POSITION_INT_ID or frame[8] or frame[9] or plen > _PAYLOAD_LEN:
        return None
    payload = frame[_V2_HEADER:_V2_HEADER + plen]
    if plen < _PAYLOAD_LEN:
        payload += _ZEROS[plen:]
    return (frame[5], frame[6], frame[4]), payload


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
