"""Smoke test of ``fcs-sitl bench-daemon``: a short run with 5 peers produces sane figures.

It starts the real companion and the fake swarm over loopback UDP (about 6 s);
the figures themselves are not checked against the goals (a benchmark, not a
timing test).
"""

from __future__ import annotations

import argparse
import io
import math

import pytest

from sitl_harness.bench import daemon as bench_daemon

pytestmark = [pytest.mark.slow, pytest.mark.integration]


def test_short_run_gives_sane_figures() -> None:
    rows = bench_daemon.run_cases([5], duration_s=2.0, warmup_s=0.5, lockstep=True)
    assert [r["mode"] for r in rows] == ["wall", "lockstep"]
    for r in rows:
        assert r["peers"] == 5
        assert 1.5 < r["duration_s"] < 3.0
        assert r["cpu_pct_one_core"] > 0
        assert r["setpoint_rate_hz"] > 5
        assert r["latency_samples"] > 10
        for key in ("latency_p50_ms", "latency_p99_ms", "latency_max_ms"):
            assert math.isfinite(r[key]) and r[key] > 0
        assert r["latency_p50_ms"] <= r["latency_p99_ms"] <= r["latency_max_ms"]
        assert r["peer_table"] == 5
        assert r["peers_rejected"] == 0
        assert r["tick_errors"] == 0
        assert 0 < r["latency_kernel_p50_ms"] <= r["latency_p50_ms"]
    wall = rows[0]
    # the daemon's own part of the round trip, from its log line
    assert 0 < wall["daemon_latency_p50_ms"] <= wall["daemon_latency_p99_ms"] <= wall["daemon_latency_max_ms"]
    assert wall["daemon_latency_p50_ms"] <= wall["latency_kernel_p50_ms"]
    # its CPU time over that span cannot exceed the wall time (one thread)
    assert 0 < wall["daemon_latency_cpu_p50_ms"] <= wall["daemon_latency_p50_ms"] * 1.05 + 0.05
    assert 0 <= wall["tick_lateness_p50_ms"] <= wall["tick_lateness_max_ms"] < 100
    assert wall["inproc_tick_p50_ms"] > 0 and wall["inproc_peer_message_us"] > 0
    assert wall["inproc_cold_tick_p50_ms"] > 0 and wall["inproc_cold_peer_message_us"] > 0
    out = io.StringIO()
    bench_daemon.print_table(rows, file=out)
    assert "lockstep" in out.getvalue() and "in-process" in out.getvalue()


def test_the_io_floor_answers_every_position() -> None:
    (row,) = bench_daemon.run_cases([5], duration_s=2.0, warmup_s=0.5, lockstep=False, inprocess=False,
                                    floor=True)[1:]
    assert row["mode"] == "floor" and row["cpu_pct_one_core"] > 0
    assert row["setpoint_rate_hz"] > 5 and row["latency_samples"] > 10
    assert 0 < row["latency_p50_ms"] <= row["latency_p99_ms"]


def test_junk_on_the_swarm_link_is_counted_and_the_ticks_go_on() -> None:
    (row,) = bench_daemon.run_cases([5], duration_s=2.0, warmup_s=0.5, lockstep=False, inprocess=False,
                                    junk_hz=2000.0)
    assert row["junk_hz"] == 2000.0
    assert row["swarm_bad_data"] > 2000  # it arrived (about 2,000 a second for the whole run) and was dropped
    assert row["setpoint_rate_hz"] > 5 and row["peer_table"] == 5 and row["peers_rejected"] == 0
    assert row["rss_start_mb"] > 0 and math.isfinite(row["rss_end_mb"])
    pool = bench_daemon.junk_datagrams(64)
    assert len(pool) == 64 and all(2 <= len(d) <= 1024 for d in pool)


def test_signed_peers_are_accepted_and_unsigned_junk_is_not() -> None:
    """With --signed the companion demands signing: every peer's signed report is taken, and
    the junk (never signed) is dropped without a peer lost."""
    (row,) = bench_daemon.run_cases([5], duration_s=2.0, warmup_s=0.5, lockstep=False, inprocess=False,
                                    junk_hz=500.0, signed=True)
    assert row["signed"] is True
    assert row["peer_table"] == 5 and row["peers_accepted"] > 5 * 10  # 10 Hz each for over a second
    assert row["setpoint_rate_hz"] > 5 and row["tick_errors"] == 0
    assert row["swarm_bad_data"] > 0


def test_echo_round_trip_measures_a_real_echo() -> None:
    echo = bench_daemon.echo_round_trip(1.0, period_s=0.05)
    assert 15 <= echo["samples"] <= 21
    assert 0 < echo["p50_ms"] <= echo["p99_ms"] <= echo["max_ms"]


def test_tick_lateness_follows_a_grid_reset() -> None:
    # ticks 2 ms late, one tick 88 ms late skips the next and restarts the grid from itself
    stamps = [100 * k + 2 for k in range(1, 11)] + [1190 + 100 * k for k in range(10)]
    late, resets = bench_daemon.tick_lateness(stamps, 100)
    assert resets == 1
    assert [round(x * 1000) for x in late[:10]] == [2] * 10
    assert all(round(x * 1000) == 2 for x in late[11:])


def test_register_adds_the_subcommand() -> None:
    parser = argparse.ArgumentParser()
    bench_daemon.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["bench-daemon", "--peers", "10,100", "--duration", "5", "--json", "x.json"])
    assert args.peers == [10, 100] and args.duration == 5.0 and args.func is not None
    with pytest.raises(SystemExit):
        parser.parse_args(["bench-daemon", "--peers", "0"])
