"""The struct-based GLOBAL_POSITION_INT decoder gives exactly what pymavlink gives.

Every test feeds the same bytes to a :class:`Channel` (fast decoder + pymavlink
for the rest) and to pymavlink alone (the channel's own fallback path on a
second channel), and compares the messages field by field and the counters.
"""

from __future__ import annotations

import struct

from hypothesis import given, settings
from hypothesis import strategies as st

from fcs_companion.mavlink.fastgpi import FIELDS, GlobalPositionInt, split_raw
from fcs_companion.mavlink.link import _CRC_EXTRAS, Channel, NullLink, mavlink, memory_pair

_GPI_FIELDS = ("time_boot_ms", "lat", "lon", "alt", "relative_alt", "vx", "vy", "vz", "hdg")
_I32 = st.integers(-(2**31), 2**31 - 1)
_I16 = st.integers(-(2**15), 2**15 - 1)

gpi_messages = st.builds(
    mavlink.MAVLink_global_position_int_message,
    st.integers(0, 2**32 - 1), _I32, _I32, _I32, _I32, _I16, _I16, _I16, st.integers(0, 65535))


def _encoder(sysid: int, compid: int, seq: int) -> mavlink.MAVLink:
    enc = mavlink.MAVLink(None, sysid, compid)
    enc.seq = seq
    return enc


def _pack(msg, sysid=7, compid=1, seq=0, v1=False) -> bytes:
    return bytes(msg.pack(_encoder(sysid, compid, seq), force_mavlink1=v1))


def _view(msgs) -> list[tuple]:
    out = []
    for m in msgs:
        head = (m.get_type(), m.get_srcSystem(), m.get_srcComponent(), m.get_seq())
        if m.get_type() == "GLOBAL_POSITION_INT":
            out.append((*head, *(getattr(m, f) for f in _GPI_FIELDS)))
        else:
            out.append((*head, tuple(sorted(m.to_dict().items()))))
    return out


def _counters(ch: Channel) -> tuple:
    s = ch.stats
    return (s.rx_packets, s.bad_data, s.unknown_message, s.unsigned_rejected, s.bad_signature,
            sorted(s.by_type.items()))


def _both(chunks: list[bytes]) -> tuple[Channel, Channel, list, list]:
    fast, ref = Channel(NullLink(), 250, 190), Channel(NullLink(), 250, 190)
    got, want = [], []
    for c in chunks:
        got.extend(fast.parse(c))
        want.extend(ref._parse_pymavlink(c))
    return fast, ref, got, want


def _assert_same(chunks: list[bytes]) -> list:
    fast, ref, got, want = _both(chunks)
    assert _view(got) == _view(want)
    assert _counters(fast) == _counters(ref)
    return got


def _frame_v2(payload: bytes, sysid=9, compid=1, seq=3, msgid=33, flags=0, crc_extra=104) -> bytes:
    """A MAVLink 2 frame built by hand (any payload length), CRC computed as the spec says."""
    from fastcrc import crc16

    head = bytes([0xFD, len(payload), flags, 0, seq, sysid, compid]) + msgid.to_bytes(3, "little")
    crc = crc16.mcrf4xx(bytes([crc_extra]), crc16.mcrf4xx(head[1:] + payload))
    return head + payload + struct.pack("<H", crc)


@settings(max_examples=400, deadline=None)
@given(msg=gpi_messages, sysid=st.integers(1, 255), compid=st.integers(0, 255), seq=st.integers(0, 255),
       v1=st.booleans())
def test_random_messages_decode_as_pymavlink_does(msg, sysid, compid, seq, v1):
    got = _assert_same([_pack(msg, sysid, compid, seq, v1)])
    assert len(got) == 1 and isinstance(got[0], GlobalPositionInt)  # the fast path took it


@settings(max_examples=200, deadline=None)
@given(msg=gpi_messages, cut=st.integers(0, 28))
def test_truncated_payload_is_zero_padded(msg, cut):
    payload = bytes(msg.pack(_encoder(1, 1, 0), force_mavlink1=True))[6:34]
    _assert_same([_frame_v2(payload[:cut])])


def test_trailing_zero_fields_are_cut_by_the_sender_and_restored():
    msg = mavlink.MAVLink_global_position_int_message(5, 473977420, 85455940, 508000, 20000, 0, 0, 0, 0)
    data = _pack(msg)
    assert data[1] < 28  # pymavlink really cuts them
    (m,) = _assert_same([data])
    assert isinstance(m, GlobalPositionInt) and (m.vx, m.vy, m.vz, m.hdg) == (0, 0, 0, 0)


@settings(max_examples=200, deadline=None)
@given(msg=gpi_messages, v1=st.booleans(), where=st.integers(0, 200), flip=st.integers(1, 255))
def test_corrupt_bytes_are_counted_as_pymavlink_counts_them(msg, v1, where, flip):
    data = bytearray(_pack(msg, v1=v1))
    data[where % len(data)] ^= flip
    _assert_same([bytes(data)])


def test_bad_crc_is_dropped_and_counted():
    data = bytearray(_pack(mavlink.MAVLink_global_position_int_message(1, 2, 3, 4, 5, 6, 7, 8, 9)))
    data[-1] ^= 0xFF
    fast, _, got, _ = _both([bytes(data)])
    assert got == [] and fast.stats.bad_data == 1 and fast.stats.rx_packets == 0
    _assert_same([bytes(data)])


def test_oversized_payload_and_other_crc_extra_go_to_pymavlink():
    payload = bytes(range(28))
    _assert_same([_frame_v2(payload + b"\x01\x02")])  # longer than the message
    _assert_same([_frame_v2(payload, crc_extra=105)])  # CRC of some other dialect
    _assert_same([_frame_v2(payload, flags=0x02)])  # unknown incompat flag


@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=300))
def test_garbage_never_raises_and_matches_pymavlink(data):
    _assert_same([data])
    _assert_same([b"\xfd" + data])
    _assert_same([b"\xfe" + data])


_OTHERS = [
    mavlink.MAVLink_named_value_int_message(10, b"FCS_FORM", 2),
    mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3),
    mavlink.MAVLink_statustext_message(5, b"hello"),
]


@settings(max_examples=200, deadline=None)
@given(gpis=st.lists(gpi_messages, min_size=0, max_size=6),
       others=st.lists(st.sampled_from(_OTHERS), max_size=4), garbage=st.binary(max_size=20),
       order=st.randoms(use_true_random=False), v1=st.booleans())
def test_many_frames_in_one_datagram(gpis, others, garbage, order, v1):
    frames = [_pack(m, 3 + i, 1, i, v1) for i, m in enumerate(gpis)] + [_pack(m, 40, 191) for m in others]
    order.shuffle(frames)
    frames.insert(order.randint(0, len(frames)), garbage)
    got = _assert_same([b"".join(frames)])
    if not garbage:
        assert len(got) == len(frames) - 1


@settings(max_examples=200, deadline=None)
@given(gpis=st.lists(gpi_messages, min_size=1, max_size=6), cuts=st.lists(st.integers(0, 400), max_size=5))
def test_frames_split_across_chunks(gpis, cuts):
    stream = b"".join(_pack(m, 5, 1, i) for i, m in enumerate(gpis)) + _pack(_OTHERS[0], 5, 191)
    points = sorted({c % (len(stream) + 1) for c in cuts})
    chunks = [stream[a:b] for a, b in zip([0, *points], [*points, len(stream)], strict=True)]
    got = _assert_same(chunks)
    assert len(got) == len(gpis) + 1


def test_signed_frames_are_checked_then_decoded_as_pymavlink_does():
    key = bytes(range(32))
    sender = Channel(NullLink(), 8, 1, signing_key=key)
    msg = mavlink.MAVLink_global_position_int_message(1, 2, 3, 4, 5, 6, 7, 8, 9)
    data = sender.pack(msg)
    assert data[2] & 0x01
    items, end = split_raw(data, _CRC_EXTRAS)
    assert [type(x) for x in items] == [bytes] and end == len(data)  # whole, for the signature check
    _assert_same([data])  # an unsigned channel: pymavlink accepts it, as before
    signed = Channel(NullLink(), 250, 1, signing_key=key)
    (m,) = signed.parse(data)
    assert isinstance(m, GlobalPositionInt) and [getattr(m, f) for f in _GPI_FIELDS] == list(range(1, 10))
    assert (m.get_srcSystem(), m.get_srcComponent()) == (8, 1)
    unsigned_gpi = _pack(mavlink.MAVLink_global_position_int_message(1, 2, 3, 4, 5, 6, 7, 8, 9))
    assert signed.parse(unsigned_gpi) == [] and signed.stats.unsigned_rejected == 1
    other = sender.pack(_OTHERS[0], 191)
    (f,) = signed.parse(other)
    assert _view([f]) == _view(Channel(NullLink(), 250, 1).parse(other))


def test_the_decoded_message_serves_the_peer_table_and_the_relay():
    from fcs_companion.mavlink.packets import relay_global_position

    msg = mavlink.MAVLink_global_position_int_message(7, 473977420, 85455940, 508000, 20000, 300, -4, 1, 900)
    (m,) = Channel(NullLink(), 1, 1).parse(_pack(msg, 12, 1))
    assert isinstance(m, GlobalPositionInt) and m.get_msgId() == 33 and "lat=473977420" in repr(m)
    relayed = relay_global_position(m)
    assert [getattr(relayed, f) for f in _GPI_FIELDS] == [getattr(msg, f) for f in _GPI_FIELDS]


@settings(max_examples=100, deadline=None)
@given(msgs=st.lists(gpi_messages, min_size=0, max_size=6), signed=st.booleans(), v1=st.booleans())
def test_receive_batch_holds_every_position_and_keeps_the_rest_in_order(msgs, signed, v1):
    """receive_batch() gives the GLOBAL_POSITION_INTs that receive() gives, as arrays in arrival
    order, and every other message as receive() gives it - fast path and pymavlink path alike."""
    key = bytes(range(32)) if signed else None
    a, b = memory_pair()
    c, d = memory_pair()
    try:
        senders = [Channel(x, 9, 1, signing_key=key) for x in (a, c)]
        for k, m in enumerate(msgs):
            for s in senders:
                s.link.write(bytes(m.pack(s.mav, force_mavlink1=v1 and not signed)))
                if k % 2:
                    s.send(mavlink.MAVLink_named_value_int_message(k, b"FCS_FORM", k), 191)
        whole = Channel(b, 250, 190, signing_key=key).receive()
        batch, others = Channel(d, 250, 190, signing_key=key).receive_batch()
        positions = [m for m in whole if m.get_type() == "GLOBAL_POSITION_INT"]
        assert batch.sysid.tolist() == [9] * len(positions) and batch.compid.tolist() == [1] * len(positions)
        assert batch.fields.tolist() == [[getattr(m, f) for f in FIELDS] for m in positions]
        assert _view(others) == _view([m for m in whole if m.get_type() != "GLOBAL_POSITION_INT"])
    finally:
        for x in (a, b, c, d):
            x.close()
