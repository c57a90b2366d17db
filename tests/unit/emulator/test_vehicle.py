"""The emulated vehicle as a whole: validation of what it is built from, its true-state snapshot,
and that its parts are joined (each message type reaches its part, a tick runs them in order)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from fcs_companion.errors import ParameterError
from fcs_companion.geodesy import LocalFrame
from sitl_harness.emulator import EmulatedVehicle, LandedState, SpawnState, VehicleConfig
from sitl_harness.emulator.personalities import ArduPilotCopter, Px4

FRAME = LocalFrame(47.397742, 8.545594, 488.0)


def test_config_and_spawn_validation() -> None:
    with pytest.raises(ParameterError):
        VehicleConfig(vmax_mps=-1.0)
    with pytest.raises(ParameterError):
        VehicleConfig(disturbance=math.nan)
    with pytest.raises(ParameterError):
        EmulatedVehicle(1, Px4(), FRAME, spawn=SpawnState(mode="GUIDED"))
    with pytest.raises(ParameterError):
        EmulatedVehicle(0, Px4(), FRAME)
    with pytest.raises(ParameterError):
        EmulatedVehicle(1, Px4(), FRAME, config=VehicleConfig(vmax_mps=99.0))  # MPC_XY_VEL_MAX <= 30
    v = EmulatedVehicle(1, ArduPilotCopter(), FRAME)
    v.set_limits(7.5, 3.0)
    assert (v.vmax_mps, v.amax_mps2, v.params["WP_SPD"]) == (7.5, 3.0, 7.5)
    with pytest.raises(ParameterError):
        v.set_limits(math.inf, 3.0)


def test_an_airborne_spawn_must_be_armed_and_gets_the_takeoff_altitude() -> None:
    with pytest.raises(ParameterError, match=r"spawn\.armed"):
        EmulatedVehicle(1, Px4(), FRAME, spawn=SpawnState(airborne=True, armed=False))
    v = EmulatedVehicle(1, Px4(), FRAME, config=VehicleConfig(takeoff_alt_m=7.0),
                        spawn=SpawnState(pos_ne_m=(5.0, 6.0), vel_ne_mps=(1.0, 0.0), airborne=True))
    assert (v.alt_m, v.armed, v.mode, v.landed_state) == (7.0, True, "AUTO.LOITER", LandedState.IN_AIR)
    assert v.home_ne_m.tolist() == [5.0, 6.0] and v.vel_ne_mps.tolist() == [1.0, 0.0]


def test_the_state_snapshot_is_a_copy_of_the_truth(bench: Any) -> None:
    b = bench("px4", spawn=SpawnState(pos_ne_m=(1.0, 2.0), vel_ne_mps=(0.5, 0.0), alt_m=4.0, airborne=True))
    b.tick()
    s = b.v.state()
    assert (s.time_s, s.alt_m, s.armed, s.mode, s.landed_state) == (b.clock(), b.v.alt_m, True, "AUTO.LOITER",
                                                                    LandedState.IN_AIR)
    np.testing.assert_array_equal(s.pos_ne_m, b.v.pos_ne_m)
    s.pos_ne_m[0] = 99.0
    assert b.v.pos_ne_m[0] != 99.0


def test_a_tick_needs_a_positive_finite_step(bench: Any) -> None:
    b = bench("px4")
    for dt in (0.0, -0.1, math.nan, math.inf):
        with pytest.raises(ParameterError, match="dt_s"):
            b.v.step(dt)


def test_every_routed_message_reaches_its_part(bench: Any) -> None:
    from pymavlink.dialects.v20 import common as mavlink2

    b = bench("ardupilot")
    own = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    b.v.handle_datagram(bytes(mavlink2.MAVLink_heartbeat_message(18, 8, 0, 4, 4, 3).pack(own)))
    assert b.v.companion_phase == 4  # HEARTBEAT -> companion
    b.send(b.gcs.set_mode_encode(1, 1, 4))
    assert b.v.mode == "GUIDED"  # SET_MODE -> commands -> modes
    b.send(b.gcs.set_position_target_local_ned_encode(321, 1, 1, 1, 0x0DC7, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0))
    assert b.v.last_setpoint_boot_ms == 321 and b.v.setpoints.command is not None  # -> setpoints
    assert [m.get_type() for m in b.send(b.gcs.param_request_read_encode(1, 1, b"GUID_TIMEOUT", -1))] == [
        "PARAM_VALUE"]  # -> parameters
    assert [m.get_type() for m in b.send(b.gcs.mission_request_list_encode(1, 1, 0))] == ["MISSION_COUNT"]
    assert b.v.stats.messages == 5 and b.v.stats.bad_packets == 0


def test_send_forward_and_system_time_go_through_the_outbox(bench: Any) -> None:
    b = bench("px4")
    b.v.send(b.v.system_time(4200))
    b.v.forward(bytes(b.gcs.system_time_encode(0, 1).pack(b.gcs)))
    msgs = b.out()
    assert [(m.get_type(), m.get_srcSystem()) for m in msgs] == [("SYSTEM_TIME", 1), ("SYSTEM_TIME", 245)]
    assert msgs[0].time_boot_ms == 4200


def test_limits_and_mode_overrides(bench: Any) -> None:
    b = bench("ardupilot", spawn=SpawnState(alt_m=5.0, airborne=True))
    b.v.set_limits(4.0, 2.0)
    assert (b.v.vmax_mps, b.v.amax_mps2) == (4.0, 2.0)
    b.v.set_mode("GUIDED")
    assert b.v.mode == "GUIDED" and ArduPilotCopter().behaviour(b.v.mode).value == "external"
