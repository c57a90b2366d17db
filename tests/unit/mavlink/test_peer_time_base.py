"""The common time base: peers' reports aged on UTC (relayed SYSTEM_TIME), radio latency included."""

from __future__ import annotations

import numpy as np

from fcs_companion.mavlink.peers import MAX_LINK_AGE_S, PeerTable
from tests.unit.mavlink.test_peers import FRAME, OWN, _gpi

UTC0_US = 1_800_000_000 * 10**6  # some UTC, in 2027
PEER_BOOT_UTC_US = UTC0_US - 3_600 * 10**6  # the peer's autopilot booted an hour before ours


def _table(move_on: bool = True) -> PeerTable:
    return PeerTable(FRAME, OWN, {1: 0, 2: 0}, closed=True, n_formations=1, max_speed_mps=20.0,
                     move_on=move_on)


def _with_clocks(t: PeerTable) -> None:
    """Our UTC is UTC0 at our clock's 0 (told at its 10 s); peer 2's autopilot booted at PEER_BOOT_UTC."""
    assert t.set_own_utc(UTC0_US + 10 * 10**6, 10.0)
    tb_ms = 5_000
    assert t.on_peer_time(2, 1, PEER_BOOT_UTC_US + tb_ms * 1000, tb_ms)


def _sampled_at(own_clock_s: float) -> int:
    """Peer 2's time_boot_ms of a sample taken at our clock's ``own_clock_s``."""
    return round((UTC0_US - PEER_BOOT_UTC_US) / 1000 + own_clock_s * 1000)


def test_a_report_is_moved_on_by_its_time_on_the_radio():
    t = _table()
    _with_clocks(t)
    # Sampled at our clock 10.0, received 200 ms later (latency), read 50 ms after that.
    assert t.on_global_position(_gpi(2, _sampled_at(10.0), (100.0, 0.0), (6.0, 0.0)), now_s=10.2)
    fresh = t.fresh(10.25)
    assert abs(fresh.pos_ne_m[0, 0] - (100.0 + 6.0 * 0.25)) < 0.02  # the whole 250 ms, not 50 ms
    without = _table()
    without.on_global_position(_gpi(2, _sampled_at(10.0), (100.0, 0.0), (6.0, 0.0)), now_s=10.2)
    assert abs(without.fresh(10.25).pos_ne_m[0, 0] - (100.0 + 6.0 * 0.05)) < 0.02  # receipt only
    assert t.counters()["peer_times"] == 1 and t.counters()["time_base_refused"] == 0


def test_the_radio_time_is_capped():
    t = _table()
    _with_clocks(t)
    # A report 3 s old on UTC (a wrong peer clock, a replay): moved on by at most MAX_LINK_AGE_S more.
    t.on_global_position(_gpi(2, _sampled_at(7.0), (100.0, 0.0), (6.0, 0.0)), now_s=10.0)
    assert abs(t.fresh(10.0).pos_ne_m[0, 0] - (100.0 + 6.0 * MAX_LINK_AGE_S)) < 0.02


def test_clocks_that_disagree_fall_back_to_the_receipt():
    t = _table()
    _with_clocks(t)
    # "Sampled" 400 ms after it was received: the peer's UTC runs ahead of ours.
    t.on_global_position(_gpi(2, _sampled_at(10.4), (100.0, 0.0), (6.0, 0.0)), now_s=10.0)
    assert abs(t.fresh(10.1).pos_ne_m[0, 0] - (100.0 + 6.0 * 0.1)) < 0.02
    assert t.counters()["time_base_refused"] == 1


def test_lock_step_states_of_now_keep_their_bits():
    """Lock-step reads a state at the time it holds for: an age of 0 on UTC (within the stamps'
    millisecond) leaves the position bit for bit as received; a delayed one is moved on."""
    t = _table(move_on=False)
    _with_clocks(t)
    pos = (100.123456, -3.25)
    t.on_global_position(_gpi(2, _sampled_at(10.0), pos, (6.0, 1.0)), now_s=9.9)
    plain = _table(move_on=False)
    plain.on_global_position(_gpi(2, _sampled_at(10.0), pos, (6.0, 1.0)), now_s=9.9)
    assert np.array_equal(t.fresh(10.0).pos_ne_m, plain.fresh(10.0).pos_ne_m)
    t.on_global_position(_gpi(2, _sampled_at(10.1), pos, (6.0, 1.0)), now_s=10.1)  # arrived late ...
    assert abs(t.fresh(10.2).pos_ne_m[0, 0] - (pos[0] + 6.0 * 0.1)) < 0.02  # ... 100 ms old at 10.2


def test_no_utc_no_time_base():
    t = _table()
    assert not t.set_own_utc(0, 0.0)  # an autopilot without a time fix sends 0
    assert not t.on_peer_time(2, 1, 123, 5_000)
    assert not t.on_peer_time(2, 190, PEER_BOOT_UTC_US, 0)  # not the autopilot component
    assert t.rejected["bad_component"] == 1
    t.on_global_position(_gpi(2, 1_000, (100.0, 0.0), (6.0, 0.0)), now_s=10.0)
    assert abs(t.fresh(10.1).pos_ne_m[0, 0] - 100.6) < 0.02
