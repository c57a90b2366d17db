"""The peer table: staleness, dropping, every plausibility reason counted, and no input that raises."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fcs_companion.geodesy import LocalFrame
from fcs_companion.mavlink.fastgpi import PositionBatch
from fcs_companion.mavlink.link import Channel, NullLink, mavlink, memory_pair
from fcs_companion.mavlink.packets import encode_global_position, fields_of, formation_message
from fcs_companion.mavlink.peers import (
    NO_PHASE,
    PHASE_TIMEOUT_S,
    REJECT_REASONS,
    UNKNOWN_FORMATION,
    PeerTable,
)

FRAME = LocalFrame(47.397742, 8.545594, 488.0)
OWN = 1


def _table(closed=True, timeout=1.0):
    return PeerTable(FRAME, OWN, {1: 0, 2: 0, 3: 1, 4: 1}, closed=closed, n_formations=2,
                     max_speed_mps=20.0, timeout_s=timeout)


def _gpi(sysid, tb_ms, pos=(0.0, 0.0), vel=(0.0, 0.0), alt=20.0, compid=1):
    """A GLOBAL_POSITION_INT as received from ``sysid``."""
    msg = encode_global_position(FRAME, tb_ms, pos, alt, vel)
    rx = mavlink.MAVLink(None, 99, 99)
    return rx.parse_buffer(msg.pack(mavlink.MAVLink(None, sysid, compid)))[0]


def test_fresh_then_stale_then_dropped():
    t = _table()
    assert t.on_global_position(_gpi(2, 1000, (10.0, 5.0), (1.0, 0.0)), now_s=0.0)
    fresh = t.fresh(0.5)
    assert list(fresh.sysid) == [2] and fresh.formation[0] == 0
    # moved on by 1 m/s over the 0.5 s since it was received
    assert abs(fresh.pos_ne_m[0, 0] - 10.5) < 0.02 and fresh.vel_ne_mps[0, 0] == 1.0
    assert abs(fresh.pos_ne_m[0, 1] - 5.0) < 0.02
    still = PeerTable(FRAME, OWN, {2: 0}, closed=True, n_formations=1, max_speed_mps=20.0, move_on=False)
    still.on_global_position(_gpi(2, 1000, (10.0, 5.0), (1.0, 0.0)), now_s=0.0)
    assert abs(still.fresh(0.5).pos_ne_m[0, 0] - 10.0) < 0.02  # lock-step: as it came
    assert len(t.fresh(1.01)) == 0  # stale: not used by the FCM ...
    assert 2 in t.entries  # ... but still held
    t.prune(9.9)
    assert 2 in t.entries
    t.prune(10.01)
    assert 2 not in t.entries and t.dropped == 1


def test_a_peer_s_companion_phase_is_known_for_a_while_and_forgotten_with_the_peer():
    t = _table()
    t.on_global_position(_gpi(2, 1000), 0.0)
    t.on_global_position(_gpi(3, 1000, (50.0, 0.0)), 0.0)
    assert list(t.fresh(0.1).phase) == [NO_PHASE, NO_PHASE]  # no companion HEARTBEAT yet
    assert t.on_peer_phase(2, 3, 0.0)
    assert list(t.fresh(0.1).phase) == [3, NO_PHASE]
    t.on_global_position(_gpi(2, 1000 + round(1000 * PHASE_TIMEOUT_S)), PHASE_TIMEOUT_S)
    assert list(t.fresh(PHASE_TIMEOUT_S + 0.05).phase[:1]) == [NO_PHASE]  # three HEARTBEATs missed
    assert not t.on_peer_phase(2, 99, 0.2, valid=False) and t.rejected["bad_phase"] == 1
    assert not t.on_peer_phase(77, 3, 0.2) and t.rejected["unknown_sysid"] == 1
    t.on_peer_phase(3, 4, 19.0)
    t.prune(20.0)  # peer 3 forgotten (no position for 20 s), its phase with it: the safe side
    t.on_global_position(_gpi(3, 90_000), 20.1)
    assert list(t.fresh(20.2).phase) == [NO_PHASE]


def test_every_rejection_reason_is_counted():
    t = _table()
    t.on_global_position(_gpi(2, 1000, (0.0, 0.0)), 0.0)
    bad_lat = _gpi(2, 1100)
    bad_lat.lat = 1_000_000_000
    cases = {
        "bad_field": bad_lat,
        "jump": _gpi(2, 1200, (500.0, 0.0)),  # 500 m in 0.2 s
        "unknown_sysid": _gpi(77, 1000),
        "own_sysid": _gpi(OWN, 1000),
        "out_of_order": _gpi(2, 900),
        "duplicate": _gpi(2, 1000, (1.0, 0.0)),  # the held time with other fields (a copy is no rejection)
        "bad_component": _gpi(3, 1000, compid=191),
    }
    for reason, msg in cases.items():
        before = t.rejected[reason]
        assert not t.on_global_position(msg, 0.1), reason
        assert t.rejected[reason] == before + 1, reason
    assert not t.on_formation(3, 7, 0.1)
    assert t.rejected["bad_formation"] == 1
    assert not t.on_peer_phase(3, 42, 0.1, valid=False)
    assert set(REJECT_REASONS) <= set(t.rejected)
    assert t.accepted == 1  # nothing rejected reached the table
    assert t.entries[2].state.time_boot_ms == 1000


def test_fast_but_physical_move_accepted():
    t = _table()
    assert t.on_global_position(_gpi(2, 1000, (0.0, 0.0)), 0.0)
    assert t.on_global_position(_gpi(2, 1100, (1.9, 0.0)), 0.1)  # 19 m/s < 20 m/s
    assert t.on_global_position(_gpi(2, 2100, (25.0, 0.0)), 1.1)


def test_stale_entry_accepts_a_restart():
    t = _table()
    t.on_global_position(_gpi(2, 50_000, (0.0, 0.0)), 0.0)
    # the peer rebooted (time_boot_ms restarts) and was unheard for longer than the timeout,
    # flying as far as it can at 20 m/s in the 2 s
    assert t.on_global_position(_gpi(2, 100, (40.0, 0.0)), 2.0)
    assert t.entries[2].state.time_boot_ms == 100


def test_a_far_jump_stays_rejected_after_the_held_report_goes_stale():
    """A 1 km jump (a GPS glitch, a forger) is rejected from the first report on, and still once the
    held report is stale: only a position the peer could have reached since it was last heard is taken,
    or any position once the entry is forgotten."""
    t = _table()
    for k in range(10):
        assert t.on_global_position(_gpi(2, 1000 + 100 * k, (float(k), 0.0)), 0.1 * k)
    for k in range(10, 60):  # 5 s of reports 1 km north
        assert not t.on_global_position(_gpi(2, 1000 + 100 * k, (1000.0 + k, 0.0)), 0.1 * k)
    assert t.rejected["jump"] == 50 and len(t.fresh(5.9)) == 0
    assert t.on_global_position(_gpi(2, 7000, (60.0, 0.0)), 6.0)  # back where it can be: taken
    t.prune(20.0)
    assert 2 not in t.entries
    assert t.on_global_position(_gpi(2, 20_000, (1000.0, 0.0)), 20.0)  # forgotten: a fresh start


def test_formation_membership_updates_and_pending():
    t = _table()
    assert t.on_formation(4, 0, 0.0)  # before its position: remembered
    t.on_global_position(_gpi(4, 10), 0.1)
    assert t.entries[4].formation == 0
    t.on_global_position(_gpi(3, 10), 0.1)
    assert t.entries[3].formation == 1  # from the mission until told otherwise
    assert t.on_formation(3, 0, 0.2)
    assert t.fresh(0.3).formation.tolist() == [0, 0]


def test_open_swarm_accepts_strangers_with_unknown_formation():
    t = _table(closed=False)
    assert t.on_global_position(_gpi(77, 10), 0.0)
    assert t.entries[77].formation == UNKNOWN_FORMATION
    assert not t.on_global_position(_gpi(OWN, 10), 0.0)


def test_timeout_must_be_positive():
    with pytest.raises(ValueError):
        PeerTable(FRAME, 1, {}, closed=False, n_formations=1, max_speed_mps=10.0, timeout_s=0.0)


_i32 = st.integers(-(2**31), 2**31 - 1)
_i16 = st.integers(-(2**15), 2**15 - 1)


@settings(max_examples=200, deadline=None)
@given(sysid=st.integers(0, 255), compid=st.integers(0, 255), tb=st.integers(0, 2**32 - 1), lat=_i32,
       lon=_i32, alt=_i32, rel=_i32, vx=_i16, vy=_i16, vz=_i16, now=st.floats(0, 1e6))
def test_hostile_fields_never_raise(sysid, compid, tb, lat, lon, alt, rel, vx, vy, vz, now):
    t = _table(closed=False)
    msg = mavlink.MAVLink_global_position_int_message(tb, lat, lon, alt, rel, vx, vy, vz, 0)
    buf = msg.pack(mavlink.MAVLink(None, sysid, compid))
    parsed = mavlink.MAVLink(None, 1, 1).parse_buffer(buf)[0]
    ok = t.on_global_position(parsed, now)
    assert ok == (len(t.entries) == 1)
    if ok:
        e = next(iter(t.entries.values()))
        assert all(abs(v) < 2e6 for v in e.state.approx_ne_m)
        fresh = t.fresh(now)  # the exact conversion, as the FCM gets it: finite, or left out and counted
        assert np.all(np.isfinite(fresh.pos_ne_m)) and np.all(np.abs(fresh.pos_ne_m) < 2.1e6)
        assert len(fresh) == 1 or t.rejected["bad_field"] == 1


@settings(max_examples=200, deadline=None)
@given(data=st.binary(max_size=400), prefix=st.booleans())
def test_random_bytes_through_decoder_into_table_never_raise(data, prefix):
    t = _table()
    ch = Channel(NullLink(), OWN, 191)
    good = _gpi(2, 1000).pack(mavlink.MAVLink(None, 2, 1)) + formation_message(5, 1).pack(
        mavlink.MAVLink(None, 3, 191))
    for msg in ch.parse((data + good) if prefix else (good + data)):
        if msg.get_type() == "GLOBAL_POSITION_INT":
            t.on_global_position(msg, 0.0)
        elif msg.get_type() == "NAMED_VALUE_INT":
            t.on_formation(msg.get_srcSystem(), int(msg.value), 0.0)
    if not prefix:  # the good frames come first in the chunk: whatever follows cannot undo them
        assert t.accepted >= 1 and t.entries[2].formation == 0


@settings(max_examples=200, deadline=None)
@given(datagrams=st.lists(st.binary(max_size=120), max_size=8))
def test_hostile_datagrams_through_a_batch_read_never_raise(datagrams):
    """Garbage datagrams around good ones, read as the daemon reads the swarm link: every
    position in the batch is accepted or counted as rejected, nothing raises."""
    a, b = memory_pair()
    try:
        t = _table()
        good = bytes(_gpi(2, 1000).pack(mavlink.MAVLink(None, 2, 1)))
        for d in [good, *datagrams, bytes(_gpi(3, 1000).pack(mavlink.MAVLink(None, 3, 1)))]:
            a.write(d)
        batch, _others = Channel(b, OWN, 191).receive_batch()
        accepted = t.offer(batch, 0.0)
        assert accepted.sum() == t.accepted and t.accepted + sum(t.rejected.values()) == len(batch)
        assert 2 in t.entries  # the good datagram before the garbage
        assert np.all(np.isfinite(t.fresh(0.0).pos_ne_m))
    finally:
        a.close()
        b.close()


_offers = st.lists(st.tuples(st.sampled_from([1, 2, 3, 4, 77]), st.sampled_from([1, 1, 1, 191]),
                             st.integers(0, 3000), st.floats(-600.0, 600.0), st.booleans()),
                   max_size=40)


@settings(max_examples=150, deadline=None)
@given(first=_offers, second=_offers)
def test_a_batch_is_judged_as_its_messages_one_at_a_time(first, second):
    """offer() of a whole drain (repeats, rejections, a jump, a bad field) ends in the same table
    and counters as on_global_position() message by message, drain after drain."""
    one, many = _table(), _table()
    for k, drain in enumerate((first, second)):
        now = 0.5 * k
        msgs = []
        for sysid, compid, tb, north, bad in drain:
            m = _gpi(sysid, tb, (north, 0.0), compid=compid)
            if bad:
                m.lat = 0
                m.lon = 0
            msgs.append(m)
        accepted = [one.on_global_position(m, now) for m in msgs]
        batch = PositionBatch(np.array([m.get_srcSystem() for m in msgs], dtype=np.int64),
                              np.array([m.get_srcComponent() for m in msgs], dtype=np.int64),
                              np.concatenate([fields_of(m) for m in msgs]) if msgs
                              else np.zeros((0, 8), dtype=np.int64))
        assert many.offer(batch, now).tolist() == accepted
        assert many.counters() == one.counters()
        assert many.entries == one.entries
    assert np.array_equal(many.fresh(0.6).pos_ne_m, one.fresh(0.6).pos_ne_m)


def test_a_forged_later_time_boot_ms_does_not_take_a_peers_slot():
    t = _table()
    assert t.on_global_position(_gpi(2, 10_000, (0.0, 0.0)), now_s=0.0)
    # a forger claims sysid 2 with a time far ahead and a position 74 m away
    assert not t.on_global_position(_gpi(2, 10_000_000, (74.0, 0.0)), now_s=0.05)
    assert t.rejected["time_ahead"] == 1
    assert t.on_global_position(_gpi(2, 10_100, (0.5, 0.0)), now_s=0.1)  # the genuine peer goes on
    assert abs(t.entries[2].state.approx_ne_m[0] - 0.5) < 0.1
