"""The firmware personalities on their own: mode numbering, type masks, setpoint decoding, parameters."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl_harness.emulator.personalities import (
    ArduPilotCopter,
    Behaviour,
    HorizontalSetpoint,
    Px4,
    VerticalSetpoint,
    personality_by_name,
)

DT = 0.1


def test_px4_custom_mode_encoding_round_trips() -> None:
    px4 = Px4()
    assert px4.custom_mode("OFFBOARD") == 6 << 16
    assert px4.custom_mode("AUTO.LOITER") == (3 << 24) | (4 << 16)
    assert px4.custom_mode("AUTO.TAKEOFF") == (2 << 24) | (4 << 16)
    assert px4.custom_mode("AUTO.LAND") == (6 << 24) | (4 << 16)
    assert px4.custom_mode("AUTO.RTL") == (5 << 24) | (4 << 16)
    assert px4.custom_mode("POSCTL") == 3 << 16
    for mode in px4.modes:
        assert px4.mode_from_custom(px4.custom_mode(mode)) == mode
    assert px4.mode_from_do_set_mode(129, 6, 0) == "OFFBOARD"
    assert px4.mode_from_do_set_mode(1, 4, 3) == "AUTO.LOITER"
    assert px4.mode_from_do_set_mode(0, 6, 0) is None  # custom-mode flag missing
    assert px4.mode_from_do_set_mode(1, 9, 0) is None
    assert px4.mode_from_do_set_mode(1, math.nan, 0) is None


def test_ardupilot_mode_numbers() -> None:
    ap = ArduPilotCopter()
    assert {m: ap.custom_mode(m) for m in ("STABILIZE", "GUIDED", "LOITER", "RTL", "LAND", "BRAKE")} == {
        "STABILIZE": 0, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9, "BRAKE": 17}
    assert ap.mode_from_do_set_mode(1, 4, 0) == "GUIDED"
    assert ap.mode_from_custom(17) == "BRAKE"
    assert ap.mode_from_custom(99) is None
    assert ap.behaviour("GUIDED") is Behaviour.EXTERNAL
    assert ap.takeoff_mode("STABILIZE") is None and ap.takeoff_mode("GUIDED") == "GUIDED"


@pytest.mark.parametrize(("mask", "px4_ok", "ap_ok"), [
    (0x0C3F, True, True),  # accel only
    (0x0DC7, True, True),  # velocity only
    (0x09C7, True, True),  # velocity only, yaw used (MAVSDK)
    (0x0C07, True, True),  # velocity + accel feed-forward
    (0x0DF8, True, True),  # position only
    (0x0D3B, True, False),  # accel xy + z position held
    (0x0E3F, False, False),  # force bit
    (0x0DFF, False, False),  # nothing horizontal
])
def test_type_mask_acceptance(mask: int, px4_ok: bool, ap_ok: bool) -> None:
    for personality, ok in ((Px4(), px4_ok), (ArduPilotCopter(), ap_ok)):
        cmd = personality.parse_setpoint(mask, 1, (0, 0, -5), (1, 0, 0), (0, 1, 0))
        assert (cmd is not None) == ok, (personality.name, hex(mask))


def test_setpoint_decoding_and_acceleration() -> None:
    px4 = Px4()
    accel = px4.parse_setpoint(0x0C3F, 1, (0, 0, 0), (0, 0, 0), (3.0, 4.0, 0.0))
    assert accel is not None and accel.horizontal is HorizontalSetpoint.ACCELERATION
    assert accel.vertical is VerticalSetpoint.ACCELERATION
    # Saturated to Amax, direction kept.
    a = accel.horizontal_accel(np.zeros(2), np.zeros(2), 2.5, 10.0, DT)
    np.testing.assert_allclose(a, [1.5, 2.0])
    vel = px4.parse_setpoint(0x0DC7, 1, (0, 0, 0), (1.0, -0.5, 0.0), (0, 0, 0))
    assert vel is not None and vel.horizontal is HorizontalSetpoint.VELOCITY
    # A feasible velocity is reached within one tick.
    a = vel.horizontal_accel(np.zeros(2), np.array([0.8, -0.5]), 5.0, 10.0, DT)
    np.testing.assert_allclose(np.array([0.8, -0.5]) + a * DT, [1.0, -0.5])
    held = px4.parse_setpoint(0x0D3B, 1, (0, 0, -7.0), (0, 0, 0), (1.0, 0.0, 0.0))
    assert held is not None and held.vertical is VerticalSetpoint.POSITION and held.z_m == -7.0
    assert px4.parse_setpoint(0x0C3F, 8, (0, 0, 0), (0, 0, 0), (1, 0, 0)) is None  # body frame
    assert px4.parse_setpoint(0x0C3F, 1, (0, 0, 0), (0, 0, 0), (math.nan, 0, 0)) is None
    # Ignored fields may hold anything, NaN included (MAVSDK sends NaN there).
    assert px4.parse_setpoint(0x0C3F, 1, (math.nan,) * 3, (math.nan,) * 3, (1, 0, 0)) is not None


def test_param_encodings() -> None:
    px4, ap = Px4(), ArduPilotCopter()
    spec = next(p for p in px4.param_specs if p.name == "SYS_HITL")
    wire = px4.encode_param(spec, 1)
    assert wire != 1.0 and px4.decode_param(spec, wire) == 1  # bytewise
    spec = next(p for p in ap.param_specs if p.name == "FRAME_CLASS")
    assert ap.encode_param(spec, 1) == 1.0  # C cast
    assert px4.speed_limit_mps(px4.limit_params(7.0, 3.0) | px4.default_params()) == 12.0
    assert ap.speed_limit_mps(ap.default_params() | ap.limit_params(7.0, 3.0)) == 7.0
    assert ap.takeoff_params(5.0) == {"PILOT_TKO_ALT_M": 5.0}
    with pytest.raises(ValueError, match="unknown personality"):
        personality_by_name("inav")
