"""The emulator's ``autopilot`` response against the responses measured on the real autopilots.

tests/data/autopilot_responses.json holds PX4 SIH's and ArduCopter SITL's step and ramp responses to
each setpoint layout the companion uses, as ``response_probe.py`` measured them (its ``command``
field is how to measure them again). Each trace is replayed through an emulated vehicle
(``response_replay.py``); the emulated north velocity must stay within the stated tolerance of the
real one. The plant response must not (otherwise the check could not tell the two apart). The same
check against a fresh measurement on the real binaries is in test_conformance.py.
"""

from __future__ import annotations

import pytest
from response_replay import MAX_TOLERANCE_MPS, REAL_OF, RMS_TOLERANCE_MPS, errors_mps, load

from sitl_harness.emulator import personality_by_name

DATA = load()
CASES = [(name, key) for name, real in REAL_OF.items() for key in DATA[real]["traces"]]


@pytest.mark.parametrize(("personality", "mask"), CASES)
def test_the_autopilot_response_is_the_measured_one(personality: str, mask: str) -> None:
    trace = DATA[REAL_OF[personality]]["traces"][mask]
    rms, worst = errors_mps(personality_by_name(personality), int(mask, 16), trace)
    assert rms <= RMS_TOLERANCE_MPS and worst <= MAX_TOLERANCE_MPS, (
        f"{personality} {mask}: rms {rms:.3f}, max {worst:.3f} m/s against {REAL_OF[personality]}")


@pytest.mark.parametrize(("personality", "mask"), [("px4", "0x0D23"), ("ardupilot", "0x0C07"),
                                                   ("ardupilot", "0x0C3F")])
def test_the_plant_response_is_not_the_measured_one(personality: str, mask: str) -> None:
    trace = DATA[REAL_OF[personality]]["traces"][mask]
    rms, worst = errors_mps(personality_by_name(personality), int(mask, 16), trace, "plant")
    assert rms > RMS_TOLERANCE_MPS or worst > MAX_TOLERANCE_MPS


def test_the_stored_traces_say_how_they_were_made() -> None:
    assert DATA["command"].startswith("PYTHONPATH=. python tests/autopilots/response_probe.py")
    for personality, real in REAL_OF.items():
        assert DATA[real]["personality"] == personality
        # The landing descent measured on the same flight is the emulated land speed.
        land = DATA[real]["land"]["descent_mps_median"]
        assert land == pytest.approx(personality_by_name(personality).land_speed_mps, abs=0.2)
