"""A struct-based decoder for GLOBAL_POSITION_INT frames, the bulk of the swarm link's traffic.

pymavlink's generic parser costs about 7 us per message (a Python state machine
fed one frame at a time, a message object with a header object); with every
peer sending GLOBAL_POSITION_INT at the control rate it was most of the
companion's per-peer cost. :func:`split_frames` decodes those frames itself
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

from fastcrc import crc16

__all__ = ["GLOBAL_POSITION_INT_ID", "GlobalPositionInt", "split_frames"]

GLOBAL_POSITION_INT_ID = 33
_CRC_EXTRA = bytes([104])  # crc_extra of GLOBAL_POSITION_INT in the common dialect
_PAYLOAD = struct.Struct("<IiiiihhhH")  # wire order: fields sorted by size, as pymavlink packs them
_PAYLOAD_LEN = _PAYLOAD.size  # 28
_ZEROS = bytes(_PAYLOAD_LEN)
_CRC = struct.Struct("<H")
_V2, _V1 = 0xFD, 0xFE
_V2_HEADER, _V1_HEADER = 10, 6
_mcrf4xx = crc16.mcrf4xx


class GlobalPositionInt:
    """A decoded GLOBAL_POSITION_INT with the part of pymavlink's message interface the daemon uses."""

    __slots__ = ("_compid", "_seq", "_sysid", "alt", "hdg", "lat", "lon", "relative_alt", "time_boot_ms",
                 "vx", "vy", "vz")

    def __init__(self, sysid: int, compid: int, seq: int, payload: bytes) -> None:
        self._sysid, self._compid, self._seq = sysid, compid, seq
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


def _frame_at(data: bytes, o: int) -> tuple[int, GlobalPositionInt | None]:
    """(length, message) of the frame starting at ``o``: message None when it is not a clean,
    unsigned GLOBAL_POSITION_INT; length 0 when no whole frame can be delimited there."""
    n = len(data)
    magic = data[o]
    if magic == _V2:
        if o + _V2_HEADER > n:
            return 0, None
        plen, flags = data[o + 1], data[o + 2]
        length = _V2_HEADER + plen + 2 + (13 if flags & 0x01 else 0)
        if o + length > n:
            return 0, None
        msgid = data[o + 7] | data[o + 8] << 8 | data[o + 9] << 16
        if msgid != GLOBAL_POSITION_INT_ID or flags != 0 or plen > _PAYLOAD_LEN:
            return length, None
        header = _V2_HEADER
    elif magic == _V1:
        if o + _V1_HEADER > n:
            return 0, None
        plen = data[o + 1]
        length = _V1_HEADER + plen + 2
        if o + length > n:
            return 0, None
        if data[o + 5] != GLOBAL_POSITION_INT_ID or plen != _PAYLOAD_LEN:
            return length, None
        header = _V1_HEADER
    else:
        return 0, None
    end = o + header + plen
    if _mcrf4xx(_CRC_EXTRA, _mcrf4xx(data[o + 1:end])) != _CRC.unpack_from(data, end)[0]:
        return length, None  # pymavlink reports the bad CRC
    payload = data[o + header:end]
    if plen < _PAYLOAD_LEN:  # MAVLink 2 cuts trailing zero bytes
        payload += _ZEROS[plen:]
    seq, sysid, compid = (data[o + 4], data[o + 5], data[o + 6]) if magic == _V2 else (
        data[o + 2], data[o + 3], data[o + 4])
    return length, GlobalPositionInt(sysid, compid, seq, payload)


def split_frames(data: bytes) -> Iterator[GlobalPositionInt | bytes]:
    """The frames of one chunk that starts on a frame boundary, in order.

    Yields a :class:`GlobalPositionInt` for every clean one and, for everything
    else, the bytes for pymavlink: one whole frame at a time while frames can
    be delimited, then the rest of the chunk in one piece (garbage, a frame cut
    off at the end of the chunk).
    """
    o, n = 0, len(data)
    while o < n:
        length, msg = _frame_at(data, o)
        if length == 0:
            yield data[o:]
            return
        yield msg if msg is not None else data[o:o + length]
        o += length
