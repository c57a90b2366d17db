"""``fcs-sitl fuzz`` at CI size, and the fuzzer's own checks shown to fire.

A live daemon (real UDP swarm link, emulated PX4 in process) takes a few thousand random and hostile
inputs, signed and unsigned; hypothesis then drives one navigating daemon with datagrams of its own
choosing. Nothing may crash, hang, leak or bring a non-finite number to the FCM, and the genuine peers
must stay visible throughout. The long run is ``fcs-sitl fuzz --inputs 100000``.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import fcs_companion.mavlink.daemon as daemon_module
from fcs_companion.core.params import FcsParams
from fcs_companion.errors import ParameterError
from fcs_companion.mavlink.daemon import Phase
from sitl_harness.bench.fuzz import (
    KINDS,
    PEER_SYSIDS,
    FuzzHangError,
    FuzzReport,
    FuzzRig,
    _alarm,
    run_fuzz,
    watch_fcm,
)

_DROP_COUNTERS = ("swarm_bad_crc", "swarm_bad_prefix", "swarm_truncated", "swarm_unknown_message",
                  "swarm_bad_flags", "rejected_bad_component", "rejected_own_sysid", "rejected_bad_field",
                  "tc_refused", "tc_foreign")


@pytest.mark.parametrize("signed", [True, False], ids=["signed", "unsigned"])
def test_thousands_of_inputs_find_no_crash_hang_or_nonfinite_number(signed):
    report = run_fuzz(3000, seed=11, signed=signed)
    assert report.crashes == [] and report.hangs == [] and report.nonfinite == []
    assert report.caught_errors == 0  # nothing the daemon's own safety net had to catch either
    assert not report.failed
    # The run reached what it claims to test: every kind sent, a navigating daemon calling its FCM,
    # and the inputs refused by many different checks, not by one gate in front of everything.
    assert set(report.kinds) == set(KINDS) and min(report.kinds.values()) > 50
    assert report.ticks_navigating > 100 and report.fcm_calls >= report.ticks_navigating
    refused_by = [k for k in _DROP_COUNTERS if report.daemon_counters.get(k, 0) > 0]
    assert len(refused_by) >= 7, report.daemon_counters
    if signed:
        assert report.daemon_counters["swarm_bad_signature"] > 0
        assert report.daemon_counters["swarm_unsigned_rejected"] > 0
    assert report.genuine_fresh_pct == pytest.approx(100.0)  # the genuine peers were never blinded
    assert report.rss_end_mb - report.rss_start_mb < 64.0


def test_a_run_repeats_for_its_seed():
    a, b = run_fuzz(600, seed=5, signed=False), run_fuzz(600, seed=5, signed=False)
    assert a.kinds == b.kinds and a.daemon_counters == b.daemon_counters and a.fcm_calls == b.fcm_calls
    assert run_fuzz(600, seed=6, signed=False).kinds != a.kinds


def _fcm_args(pos):
    n = len(pos)
    targets = np.full((n, 2), np.nan)  # as the daemon gives them: its own row's only
    targets[0] = (100.0, 0.0)
    return (np.asarray(pos, dtype=np.float64), np.zeros((n, 2)), np.zeros(n, dtype=np.int64), np.full(n, 5.0),
            np.full(n, 3.0), targets, FcsParams())


def test_the_fcm_watch_reports_a_nonfinite_input_and_lets_finite_ones_pass():
    report = FuzzReport()
    with watch_fcm(report):
        daemon_module.compute_accelerations(*_fcm_args([[0.0, 0.0], [30.0, 0.0]]), rows=[0])
        assert report.nonfinite == []
        with pytest.raises(ParameterError):  # the FCM refuses it as well, after the watch saw it
            daemon_module.compute_accelerations(*_fcm_args([[0.0, 0.0], [math.nan, 0.0]]), rows=[0])
    assert report.fcm_calls == 2 and report.nonfinite and "pos" in report.nonfinite[0]
    assert daemon_module.compute_accelerations.__name__ == "compute_accelerations"  # restored


def test_a_call_that_does_not_return_is_interrupted_as_a_hang():
    with pytest.raises(FuzzHangError), _alarm(0.05):
        while True:
            time.sleep(0.001)


@pytest.fixture(scope="module")
def navigating_rig():
    rig = FuzzRig(key=None, seed=3)
    for _ in range(60):
        rig.tick()
        rig.serve()
    assert rig.daemon.phase == Phase.NAVIGATE
    yield rig
    rig.close()


_frames = st.sampled_from([b"\xfd", b"\xfe"]).flatmap(
    lambda magic: st.binary(max_size=280).map(lambda tail: magic + tail))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(datagrams=st.lists(st.binary(max_size=300) | _frames, max_size=12),
       to_autopilot=st.lists(st.binary(min_size=1, max_size=120), max_size=2))
def test_datagrams_of_hypothesis_choosing_leave_a_navigating_daemon_flying(navigating_rig, datagrams,
                                                                           to_autopilot):
    rig = navigating_rig
    report = FuzzReport()
    with watch_fcm(report):
        rig.tick()
        for d in datagrams:
            rig.send_swarm(d)
        for d in to_autopilot:
            rig.send_autopilot(d)
        rig.serve()
    assert report.nonfinite == []
    assert rig.daemon.phase == Phase.NAVIGATE and report.fcm_calls == 1
    assert rig.fresh_genuine() == len(PEER_SYSIDS)
