"""The autopilot clock's rate from its time_boot_ms stamps: a sped-up SITL is told from jitter."""

from __future__ import annotations

import numpy as np
import pytest

from fcs_companion.mavlink.clockrate import ClockRate


def _feed(rate: ClockRate, speed: float, seconds: float, jitter_s: float = 0.0, start_ms: int = 1000,
          t0: float = 0.0, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    for k in range(int(seconds * 10)):
        sim_s = k * 0.1
        wall = t0 + sim_s / speed + float(rng.uniform(0.0, jitter_s))  # late by up to the jitter
        rate.on_stamp(start_ms + round(sim_s * 1000.0), wall)


def test_no_verdict_before_the_window_is_covered():
    r = ClockRate(window_s=5.0)
    assert r.rate is None and not r.mismatched
    _feed(r, 3.0, 12.0)  # 12 s of autopilot time = 4 s of wall time at 3x
    assert r.rate is None and not r.mismatched


@pytest.mark.parametrize("speed", [1.0, 0.95, 1.1])
def test_a_real_time_autopilot_with_jitter_matches(speed):
    r = ClockRate()
    _feed(r, speed, 30.0, jitter_s=0.05)
    assert r.rate == pytest.approx(speed, rel=0.03) and not r.mismatched


@pytest.mark.parametrize("speed", [3.0, 2.0, 0.5])
def test_a_sped_up_or_slowed_simulator_is_refused(speed):
    r = ClockRate()
    _feed(r, speed, 40.0, jitter_s=0.05)
    assert r.rate == pytest.approx(speed, rel=0.03) and r.mismatched


def test_a_reboot_restarts_the_estimate():
    r = ClockRate()
    _feed(r, 3.0, 30.0)
    assert r.mismatched
    _feed(r, 1.0, 3.0, start_ms=0, t0=100.0)  # the clock went back: start again
    assert r.restarts == 1 and r.rate is None and not r.mismatched
    _feed(r, 1.0, 10.0, start_ms=3100, t0=103.1)
    assert r.rate == pytest.approx(1.0, rel=0.01) and not r.mismatched


def test_bad_settings_are_refused():
    with pytest.raises(ValueError):
        ClockRate(window_s=0.0)
    with pytest.raises(ValueError):
        ClockRate(tolerance=1.0)


def test_a_daemon_holds_a_vehicle_whose_autopilot_runs_three_times_faster():
    """On the wall clock, an autopilot whose time_boot_ms runs 3x ours (a sped-up SITL): the daemon
    stops navigating (brakes and holds), says so, and navigates again once the clocks agree."""
    from test_autopilots import Rig, _engage

    from fcs_companion.mavlink.daemon import Phase

    rig = Rig()
    try:
        _engage(rig)
        rig.step(n=60)
        assert rig.daemon.phase == Phase.NAVIGATE and not rig.daemon.clock_rate.mismatched
        for _ in range(70):  # 7 s of ours, 21 s of the autopilot's
            rig.tb += 200
            rig.step()
        assert rig.daemon.clock_rate.mismatched and "holding" in rig.daemon.status_line()
        texts = [m.text for m in rig.ap_rx if m.get_type() == "STATUSTEXT"]
        said = [t for t in texts if t.startswith("FCS autopilot clock") and t.endswith("x ours: holding")]
        assert said, texts
        assert rig.daemon.clock_rate.rate == pytest.approx(3.0, rel=0.05)
        held = rig.setpoints(rig.step(n=20))
        assert held and all(abs(m.afx) < 1e-6 and abs(m.vx) < 0.05 for m in held)  # a hover, no path
        rig.step(n=80)  # the clocks agree again for longer than the window
        assert not rig.daemon.clock_rate.mismatched
        resumed = rig.setpoints(rig.step(n=20))
        assert resumed[-1].afx > 1.0  # navigating along the path again (this fake vehicle never moves)
    finally:
        rig.close()
