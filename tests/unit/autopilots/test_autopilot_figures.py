"""The figures of a companion-in-the-loop flight (sitl_harness/autopilots/figures.py) on made-up
recordings whose answers are known, and the command line's refusals."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sitl_harness.autopilots.figures import (
    altitude_deviation_m,
    batch_reference,
    flight_figures,
    min_separation_m,
    takeoffs_aborted,
)
from sitl_harness.autopilots.flight import FlightRecord, FlightSettings, Track, VehicleRecord, flight_mission
from sitl_harness.autopilots.instances import TARGETS
from sitl_harness.cli import build_parser

SETTINGS = FlightSettings(path_length_m=60.0, altitude_m=20.0, hold_s=10.0)


def _vehicle(sysid: int, east_m: float, speed_mps: float = 5.0, stop_after_s: float = 2.0,
             alt_m: float = 20.0) -> VehicleRecord:
    """Climb 0-10 s, navigate north at ``speed_mps`` 10-20 s, brake to rest within ``stop_after_s``,
    hold to 30 s; 10 Hz."""
    t = np.arange(0.0, 30.0, 0.1)
    braking = (t >= 20) & (t < 20 + stop_after_s)
    speed = np.where((t >= 10) & (t < 20), speed_mps,
                     np.where(braking, speed_mps * (1 - (t - 20) / stop_after_s), 0.0))
    north = np.concatenate([[0.0], np.cumsum(speed[:-1] * 0.1)])
    alt = np.where(t < 10, alt_m * t / 10, alt_m)
    return VehicleRecord(sysid, (0.0, east_m), t, np.column_stack([north, np.full_like(t, east_m)]), alt,
                         np.column_stack([speed, np.zeros_like(t)]),
                         [(1.0, "ENGAGE"), (10.0, "NAVIGATE"), (20.0, "FINISHED")], [], [], 0.5)


def _record(vehicles: list[VehicleRecord]) -> FlightRecord:
    mission = flight_mission(SETTINGS, TARGETS["emulated-px4"], [v.sysid for v in vehicles])
    return FlightRecord("emulated-px4", "px4", False, mission, SETTINGS, vehicles)


def test_a_clean_flight_meets_every_target() -> None:
    rec = _record([_vehicle(1, -8.0), _vehicle(2, 0.0), _vehicle(3, 8.0)])
    figures = {f.name: f for f in flight_figures(rec, batch_reference(rec))}
    assert figures["cruise speed"].value == pytest.approx(5.0)
    assert figures["stop after finishing"].value == pytest.approx(2.0, abs=0.11)
    assert figures["separation"].value == pytest.approx(8.0)
    assert figures["take-offs aborted"].value == 0
    assert figures["altitude deviation"].value == pytest.approx(0.0)
    for name in ("cruise speed", "stop after finishing", "separation", "take-offs aborted",
                 "altitude deviation"):
        assert figures[name].ok is True, figures[name]


def test_misses_are_reported_as_misses() -> None:
    fast = _vehicle(1, 0.0, speed_mps=7.0, stop_after_s=8.0, alt_m=22.0)
    rec = _record([fast, _vehicle(2, 2.0)])
    figures = {f.name: f for f in flight_figures(rec, batch_reference(rec))}
    assert figures["cruise speed"].ok is False  # 7 m/s against Vmax 6 + 5 %
    assert figures["stop after finishing"].ok is False  # 8 s
    assert figures["separation"].ok is False and figures["separation"].value == pytest.approx(2.0)
    assert figures["altitude deviation"].ok is False  # never within 1 m of 20 m
    assert altitude_deviation_m(fast, 20.0) == (None, pytest.approx(2.0))


def test_the_batch_reference_starts_each_vehicle_when_and_where_its_companion_engaged() -> None:
    early, late = _vehicle(1, -8.0), _vehicle(2, 8.0)
    late.phases = [(1.0, "ENGAGE"), (13.0, "NAVIGATE"), (20.0, "FINISHED")]  # 3 s after the other
    ref = batch_reference(_record([early, late]))
    joined = [float(ref.t_s[np.flatnonzero(ref.active[:, k])[0]]) for k in range(2)]
    assert joined[0] == pytest.approx(0.0, abs=0.11) and joined[1] == pytest.approx(3.0, abs=0.11)
    # It joins where it was at its NAVIGATE: 3 s into the made-up cruise north at 5 m/s.
    first = np.flatnonzero(ref.active[:, 1])[0]
    assert ref.pos_ne_m[first, 1] == pytest.approx([15.0, 8.0], abs=1.0)


def test_a_formation_s_cross_track_is_the_companions_own_and_one_vehicle_s_the_guide_path_s() -> None:
    left, right = _vehicle(1, -8.0), _vehicle(2, 8.0)
    left.cross_track_m, right.cross_track_m = 0.4, 2.3
    rec = _record([left, right])
    cross = next(f for f in flight_figures(rec, batch_reference(rec)) if f.name == "cross-track")
    assert cross.value == pytest.approx(2.3) and cross.ok is False
    assert "batch engine's track, no target" in cross.note
    right.cross_track_m = None  # never finished: the companion logged no figure
    cross = next(f for f in flight_figures(rec, batch_reference(rec)) if f.name == "cross-track")
    assert cross.ok is False and "never finished" in cross.note
    alone = _vehicle(1, 1.5)
    alone.cross_track_m = 0.1  # alone, the guide path is the reference, whatever the companion logged
    rec = _record([alone])
    cross = next(f for f in flight_figures(rec, batch_reference(rec)) if f.name == "cross-track")
    assert cross.value == pytest.approx(1.5) and cross.ok is True


def _with_truth(v: VehicleRecord, truth: VehicleRecord) -> VehicleRecord:
    return dataclasses.replace(v, truth=Track(truth.t_s, truth.pos_ne_m, truth.alt_m, truth.vel_ne_mps))


def test_figures_are_judged_on_the_true_track_with_the_estimate_beside_them() -> None:
    # The estimate says both stopped within 2 s; the simulator's truth says one took 8 s, and flew at
    # 7 m/s: the figures are the vehicle's, the estimate's value in the note.
    est = [_vehicle(1, -8.0), _vehicle(2, 8.0)]
    true = [_vehicle(1, -8.0), _vehicle(2, 8.0, speed_mps=7.0, stop_after_s=8.0)]
    rec = _record([_with_truth(e, t) for e, t in zip(est, true, strict=True)])
    figures = {f.name: f for f in flight_figures(rec, batch_reference(rec))}
    assert figures["stop after finishing"].value == pytest.approx(8.0 * (1 - 0.3 / 7.0), abs=0.11)
    assert figures["stop after finishing"].ok is False
    assert "estimate 1.9 s" in figures["stop after finishing"].note  # 2 s less the last 0.1 s tick
    assert figures["cruise speed"].ok is False and "estimate 5 m/s" in figures["cruise speed"].note
    assert figures["separation"].note == ""  # the same on both tracks: nothing beside it


def test_without_a_true_track_for_every_vehicle_the_estimate_is_judged_and_said_to_be() -> None:
    fast = _vehicle(2, 8.0, speed_mps=7.0)
    rec = _record([_with_truth(_vehicle(1, -8.0), fast), _vehicle(2, 8.0)])
    figures = {f.name: f for f in flight_figures(rec, batch_reference(rec))}
    assert figures["cruise speed"].ok is True  # the estimate's 5 m/s: vehicle 2 has no truth
    assert all("on the autopilot's estimate: no true track" in f.note for f in figures.values())


def test_a_take_off_that_never_reached_the_altitude_is_aborted() -> None:
    grounded = _vehicle(2, 8.0, alt_m=0.1)
    rec = _record([_vehicle(1, 0.0), grounded])
    assert takeoffs_aborted(rec) == 1
    grounded.takeoff_s = None
    assert takeoffs_aborted(rec) == 1


def test_separation_interpolates_tracks_on_a_common_grid() -> None:
    a, b = _vehicle(1, 0.0), _vehicle(2, 5.0)
    b.t_s = b.t_s + 0.05  # sampled half a period later
    assert min_separation_m([a, b]) == pytest.approx(5.0, abs=1e-6)
    assert min_separation_m([a]) is None


def test_a_vehicle_still_moving_at_the_end_misses_the_stop() -> None:
    rec = _record([_vehicle(1, 0.0, stop_after_s=20.0)])
    stop = next(f for f in flight_figures(rec, batch_reference(rec)) if f.name == "stop after finishing")
    assert stop.ok is False and stop.value is None and "end of the hold" in stop.note


@pytest.mark.parametrize(("argv", "message"), [
    (["autopilots", "--targets", "px4"], "choose from"),
    (["autopilots", "--vehicles", "0"], "vehicle counts 1..5"),
    (["autopilots", "--vehicles", "a"], "vehicle counts 1..5"),
])
def test_bad_options_are_refused_with_one_line(argv: list[str], message: str,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(argv)
    assert exc.value.code == 2 and message in capsys.readouterr().err


def test_the_version_text_reads_both_autopilots_git_hashes() -> None:
    """ArduPilot sends its hash's first eight hex digits as text; PX4 (as PX4 SIH answered) the
    hash's leading bits as a little-endian number, which an untagged build sends with 0.0.0."""
    from types import SimpleNamespace

    from sitl_harness.autopilots.operator import _version_text

    px4 = SimpleNamespace(flight_sw_version=0xFF, flight_custom_version=bytes.fromhex("0000001216446e5b"))
    assert _version_text(px4) == "untagged build (version 0.0.0) git 5b6e441612"
    copter = SimpleNamespace(flight_sw_version=(4 << 24) | (8 << 16), flight_custom_version=b"531699d6")
    assert _version_text(copter) == "4.8.0-dev git 531699d6"
    bare = SimpleNamespace(flight_sw_version=(1 << 24) | (15 << 16) | (2 << 8) | 255,
                           flight_custom_version=bytes(8))
    assert _version_text(bare) == "1.15.2"
