"""What the swarm link's reader does with hostile traffic: datagram boundaries reset the parser,
every drop has its own counter, a read is bounded by bytes and time, each source by a rate."""

from __future__ import annotations

import os
import struct
import time

import numpy as np
import pytest
from fastcrc import crc16

from fcs_companion.geodesy import LocalFrame
from fcs_companion.mavlink.fastgpi import PositionBatch
from fcs_companion.mavlink.limits import SourceBuckets
from fcs_companion.mavlink.link import Channel, mavlink, memory_pair
from fcs_companion.mavlink.packets import encode_global_position
from fcs_companion.mavlink.peers import PeerTable

FRAME = LocalFrame(47.397742, 8.545594, 488.0)


def _gpi(sysid: int, t_ms: int) -> bytes:
    return bytes(encode_global_position(FRAME, t_ms, (10.0 * sysid, 0.0), 20.0, (1.0, 0.0))
                 .pack(mavlink.MAVLink(None, sysid, 1)))


@pytest.fixture
def pair():
    tx, rx = memory_pair()
    yield tx, Channel(rx, 250, 191)
    tx.close(), rx.close()


def _read(tx, ch, datagrams, **bounds):
    for d in datagrams:
        tx.write(d)
    batch, others = ch.receive_batch(**bounds)
    return batch, others


def test_a_two_byte_datagram_swallows_no_report(pair):
    tx, ch = pair
    batch, _ = _read(tx, ch, [b"\xfd\xff", *[_gpi(s, 100) for s in range(2, 8)]])
    assert batch.sysid.tolist() == [2, 3, 4, 5, 6, 7]
    assert ch.stats.truncated == 1 and ch.stats.bad_data == 1


def test_a_kilobyte_a_second_of_such_junk_costs_no_report(pair):
    tx, ch = pair
    sent = accepted = 0
    for tick in range(50):  # 5 s at 10 Hz, 20 peers; a 2-byte junk datagram every 2 ms of traffic
        datagrams = []
        for s in range(2, 22):
            datagrams += [_gpi(s, 100 * tick + 1), b"\xfd\xff" if s % 4 == 0 else b"\xfe"]
        sent += 20
        batch, _ = _read(tx, ch, datagrams)
        accepted += len(batch)
    assert accepted == sent


def _v2(msgid: int, payload: bytes, flags: int = 0, crc_extra: int = 0) -> bytes:
    head = bytes([0xFD, len(payload), flags, 0, 0, 9, 1]) + msgid.to_bytes(3, "little")
    crc = crc16.mcrf4xx(bytes([crc_extra]), crc16.mcrf4xx(head[1:] + payload))
    return head + payload + struct.pack("<H", crc)


def test_every_drop_has_its_own_counter(pair):
    tx, ch = pair
    good = _gpi(2, 100)
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    extra = mavlink.MAVLink_global_position_int_message.crc_extra
    drops = [b"hello", bytes(bad_crc), _v2(33, good[10:-2], flags=0x02, crc_extra=extra),
             good[:-3], _v2(0xABCDE, b"\x01\x02")]
    batch, _ = _read(tx, ch, [*drops, good])
    s = ch.stats
    assert len(batch) == 1
    assert (s.bad_prefix, s.bad_crc, s.bad_flags, s.truncated, s.unknown_message) == (1, 1, 1, 1, 1)
    assert s.bad_data == 4


def test_a_read_is_bounded_by_bytes_and_the_rest_waits(pair):
    tx, ch = pair
    junk = [os.urandom(60_000) for _ in range(12)]
    batch, _ = _read(tx, ch, [*junk, _gpi(3, 100)], max_bytes=200_000)
    assert ch.stats.read_cut == 1 and len(batch) == 0
    batch, _ = ch.receive_batch(max_bytes=1 << 20)
    assert batch.sysid.tolist() == [3]


def test_a_read_is_bounded_by_time_and_positions_still_pass(pair):
    tx, ch = pair
    hb = bytes(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(mavlink.MAVLink(None, 5, 1)))
    per = 60_000 // len(hb)
    for k in range(40):  # 40 datagrams of 60 KB of valid frames, each ending in a peer's position
        tx.write(hb * per + _gpi(2 + k, 100))
    t0 = time.perf_counter()
    batch, others = ch.receive_batch(budget_s=0.02)
    spent = time.perf_counter() - t0
    assert ch.stats.read_cut == 1 and ch.stats.shed > 0 and len(others) < 40 * per
    assert len(batch) >= 1 and len(others) + ch.stats.shed == len(batch) * per
    assert spent < 0.25  # not the ~3 s that decoding all of it takes


def test_positions_are_rate_limited_per_sysid():
    t = PeerTable(FRAME, 1, {1: 0, 2: 0, 9: 0}, closed=True, n_formations=1, max_speed_mps=20.0,
                  buckets=SourceBuckets(40.0, 40.0))
    flood = np.full(200, 9)
    rows = np.r_[flood, [2]]
    fields = np.zeros((len(rows), 8), dtype=np.int64)
    fields[:, 0] = np.arange(len(rows)) + 1  # increasing time_boot_ms
    fields[:, 1], fields[:, 2], fields[:, 3] = 473977420, 85455940, 508000
    ok = t.offer(PositionBatch(rows, np.ones(len(rows), dtype=np.int64), fields), now_s=0.0)
    assert ok[:40].all() and not ok[40:200].any() and ok[-1] and t.rejected["rate_limited"] == 160
    # a second later the flooder has 40 tokens again, and the genuine peer never ran short
    more = np.r_[np.full(50, 9), [2]]
    f2 = np.zeros((len(more), 8), dtype=np.int64)
    f2[:, 0] = 1000 + np.arange(len(more))
    f2[:, 1], f2[:, 2], f2[:, 3] = 473977420, 85455940, 508000
    ok2 = t.offer(PositionBatch(more, np.ones(len(more), dtype=np.int64), f2), now_s=1.0)
    assert ok2[-1] and t.rejected["rate_limited"] == 170


def test_source_buckets_judge_a_batch_as_one_message_at_a_time():
    rng = np.random.default_rng(3)
    a, b = SourceBuckets(5.0, 3.0), SourceBuckets(5.0, 3.0)
    for step in range(20):
        ids = rng.integers(0, 6, rng.integers(0, 12))
        now = 0.13 * step
        together = a.take(ids.astype(np.int64), now)
        alone = [b.take_one(int(i), now) for i in ids]
        assert together.tolist() == alone
