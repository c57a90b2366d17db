"""The swarm referee's escape tally: per-tick escape events from the companions' FCS_ESC counts."""

from __future__ import annotations

from sitl_harness.swarm.referee import EscapeTally


def test_the_tally_gives_the_increase_since_the_last_tick() -> None:
    tally = EscapeTally(3)
    assert tally.take([0, 0, 0]).tolist() == [0, 0, 0]
    assert tally.take([1, 0, 2]).tolist() == [1, 0, 2]
    assert tally.take([1, 0, 2]).tolist() == [0, 0, 0]
    assert tally.take([2, 1, 2]).tolist() == [1, 1, 0]


def test_a_companion_never_heard_makes_the_tick_unmeasured() -> None:
    tally = EscapeTally(2)
    assert tally.take([3, None]) is None
    assert tally.take([4, 1]).tolist() == [4, 1]  # the first full report counts from 0


def test_a_restarted_companion_counts_from_zero_again() -> None:
    tally = EscapeTally(2)
    tally.take([5, 5])
    assert tally.take([1, 6]).tolist() == [1, 1]
