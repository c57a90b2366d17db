"""The control tick's watchdog: its verdicts on tick times, and the daemon's hold when a tick overruns
(in-process daemon on in-memory links, a slow tick injected through the manual clock)."""

from __future__ import annotations

import pytest
from test_autopilots import PX4, Rig

from fcs_companion.mavlink.daemon import Phase
from fcs_companion.mavlink.watchdog import OVERRUN_PERIODS, RECOVER_PERIODS, TickWatchdog, Verdict

DT = 0.1


def _run(wd: TickWatchdog, gaps: list[float], t0: float = 10.0) -> list[Verdict]:
    t, out = t0, []
    for g in gaps:
        t += g
        out.append(wd.on_tick(t))
    return out


def test_ticks_within_five_periods_never_trip():
    wd = TickWatchdog(DT)
    verdicts = _run(wd, [0.0] + [0.1, 0.15, 0.5, 0.3, 0.05] * 20)  # 0.5 s is exactly 5 periods: on the edge
    assert set(verdicts) == {Verdict.NONE} and not wd.tripped and wd.overruns == 0
    assert wd.worst_gap_s == pytest.approx(0.5)


def test_an_overrun_trips_and_only_a_long_on_time_streak_recovers():
    wd = TickWatchdog(DT)
    assert _run(wd, [0.0, 0.1, 0.51]) == [Verdict.NONE, Verdict.NONE, Verdict.TRIPPED]
    assert wd.tripped and wd.overruns == 1 and not wd.on_time(wd._last_tick_s)
    streak = round(RECOVER_PERIODS) - 1
    assert set(_run(wd, [0.1] * streak, t0=wd._last_tick_s)) == {Verdict.NONE} and wd.tripped
    assert wd.on_time(wd._last_tick_s)  # systemd hears WATCHDOG=1 again once the ticks come on time
    # a late (not overrun) tick restarts the streak; a second overrun while holding counts, trips nothing new
    t = wd._last_tick_s
    assert _run(wd, [0.3, 0.6], t0=t) == [Verdict.NONE, Verdict.NONE] and wd.overruns == 2
    t = wd._last_tick_s
    verdicts = _run(wd, [0.1] * round(RECOVER_PERIODS), t0=t)
    assert verdicts[-1] is Verdict.RECOVERED and set(verdicts[:-1]) == {Verdict.NONE} and not wd.tripped


def test_on_time_only_while_the_next_tick_is_not_overdue():
    wd = TickWatchdog(DT)
    _run(wd, [0.0, 0.1])
    last = wd._last_tick_s
    assert wd.on_time(last + OVERRUN_PERIODS * DT)
    assert not wd.on_time(last + OVERRUN_PERIODS * DT + 0.01)  # the loop stalls: pings stop


def test_disabled_in_lockstep_never_trips():
    wd = TickWatchdog(DT, enabled=False)
    assert set(_run(wd, [0.0, 5.0, 100.0])) == {Verdict.NONE} and not wd.tripped and wd.on_time(1e9)


def test_a_slow_tick_sends_the_vehicle_to_hold_until_the_ticks_are_on_time_again():
    rig = Rig(PX4)
    try:
        rig.step(n=25)
        rig.custom = rig.controlled
        nav = rig.setpoints(rig.step(n=5))
        assert rig.daemon.phase == Phase.NAVIGATE and nav[-1].afx > 1.0  # the FCM pulls north
        # one tick takes 0.7 s (seven periods): the next tick starts that late
        fcm = rig.daemon._fcm_setpoint

        def slow(now):
            rig.clock.advance(0.7)
            return fcm(now)

        rig.daemon._fcm_setpoint = slow
        rig.step()
        rig.daemon._fcm_setpoint = fcm
        held = rig.setpoints(rig.step())
        assert held and abs(held[-1].afx) < 1e-6 and abs(held[-1].vx) < 1e-6  # brake and hover (at rest)
        assert rig.daemon.watchdog.tripped and rig.daemon.stats()["tick_overruns"] == 1
        assert any(t == "FCS tick overrun 0.80 s: hold until on time" for t in rig.daemon.statustexts)
        assert rig.daemon.status_line() == "NAVIGATE (tick overrun: holding)"
        still = rig.setpoints(rig.step(n=round(RECOVER_PERIODS) - 2))
        assert all(abs(s.afx) < 1e-6 for s in still) and rig.daemon.watchdog.tripped
        back = rig.setpoints(rig.step(n=3))
        assert not rig.daemon.watchdog.tripped and back[-1].afx > 1.0
        assert "FCS ticks on time again: hold over" in rig.daemon.statustexts
        assert rig.daemon.phase == Phase.NAVIGATE and rig.daemon.status_line() == "NAVIGATE"
    finally:
        rig.close()


def test_no_mode_request_while_holding():
    rig = Rig(PX4)
    try:
        rig.step(n=10)  # on the ground, PRESTREAM
        rig.step(dt=0.8)  # the loop stalled
        assert rig.daemon.watchdog.tripped
        msgs = rig.step(n=15)  # taken off, at altitude, ENGAGE: but the ticks are not on time long enough
        assert rig.daemon.phase == Phase.ENGAGE and rig.mode_requests(msgs) == []
        assert rig.mode_requests(rig.step(n=10))  # on time for 20 periods: the normal start goes on
    finally:
        rig.close()
