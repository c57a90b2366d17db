"""The arming and flight-mode state machine.

The first tests fly a whole vehicle through its byte seam; the rest drive
:class:`~sitl_harness.emulator.modes.FlightModes` directly (with the setpoint stream and the motion
it works with), without a parser or sockets, and check what it says and announces.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sitl_harness.emulator import LandedState, SpawnState
from sitl_harness.emulator.link import MAV_SEVERITY_INFO, MAV_SEVERITY_WARNING
from sitl_harness.emulator.modes import Answer

ACCEPTED, DENIED = mavlink2.MAV_RESULT_ACCEPTED, mavlink2.MAV_RESULT_DENIED
AIRBORNE = SpawnState(pos_ne_m=(10.0, 0.0), alt_m=20.0, airborne=True)

# ----------------------------------------------------------------------------- through the vehicle


def test_px4_arm_takeoff_land_auto_disarm(bench: Any) -> None:
    b = bench("px4")
    assert b.command(400, 1) == ACCEPTED
    # The new armed state goes out at once (before the ACK), not at the next 1 Hz heartbeat.
    assert [m.base_mode & 128 for m in b.received if m.get_type() == "HEARTBEAT"] == [128]
    assert b.command(22, 0, 0, 0, 0, 0, 0, 488.0 + 8.0) == ACCEPTED  # PX4 param7 is AMSL
    assert b.v.mode == "AUTO.TAKEOFF"
    b.tick(5)
    assert b.v.landed_state is LandedState.TAKEOFF
    assert b.v.vz_up_mps <= 3.0 + 1e-9
    b.tick(120)
    assert b.v.mode == "AUTO.LOITER" and b.v.alt_m == pytest.approx(8.0, abs=0.2)
    assert b.command(400, 0) == DENIED  # disarm in flight
    assert b.command(22) == DENIED  # already flying
    assert b.command(21) == ACCEPTED
    assert b.v.mode == "AUTO.LAND"
    b.tick(3)
    assert b.v.landed_state is LandedState.LANDING
    b.tick(100)
    assert b.v.landed_state is LandedState.ON_GROUND
    assert not b.v.armed  # COM_DISARM_LAND = 2 s
    assert b.v.mode == "AUTO.LOITER"  # as PX4 SIH: back in Hold, and it arms again
    assert b.command(400, 1) == ACCEPTED


def test_force_disarm_in_flight(bench: Any) -> None:
    b = bench("px4", spawn=SpawnState(pos_ne_m=(10.0, 0.0), alt_m=20.0, airborne=True))
    assert b.v.armed and b.v.mode == "AUTO.LOITER" and b.v.landed_state is LandedState.IN_AIR
    assert b.command(400, 0, 21196) == ACCEPTED
    assert not b.v.armed and b.v.landed_state is LandedState.ON_GROUND


def test_ardupilot_guided_takeoff_needs_guided(bench: Any) -> None:
    b = bench("ardupilot")
    assert b.v.mode == "STABILIZE"
    assert b.command(400, 1) == ACCEPTED
    assert b.command(22, 0, 0, 0, 0, 0, 0, 5.0) == DENIED  # not GUIDED
    b.send(b.gcs.set_mode_encode(1, 1, 4))
    assert b.v.mode == "GUIDED"
    assert b.received[-1].get_type() == "COMMAND_ACK" and b.received[-1].command == 11
    assert b.command(22, 0, 0, 0, 0, 0, 0, 5.0) == ACCEPTED  # Copter param7 is relative
    b.tick(100)
    assert b.v.mode == "GUIDED" and b.v.alt_m == pytest.approx(5.0, abs=0.2)


def test_a_setpoint_ends_copters_guided_takeoff_where_it_is(bench: Any) -> None:
    """As ArduCopter 4.8 SITL does: one setpoint in GUIDED during the take-off climb ends it."""
    b = bench("ardupilot")
    assert b.command(400, 1) == ACCEPTED
    b.send(b.gcs.set_mode_encode(1, 1, 4))
    assert b.command(22, 0, 0, 0, 0, 0, 0, 20.0) == ACCEPTED
    b.tick(30)
    assert b.v.landed_state is LandedState.TAKEOFF and 1.0 < b.v.alt_m < 15.0
    b.setpoint(0x0C07)  # velocity + acceleration, all zero
    stopped_m = b.v.alt_m
    b.tick(50)
    assert b.v.landed_state is LandedState.IN_AIR and b.v.alt_m == pytest.approx(stopped_m, abs=0.5)


def test_px4_offboard_by_setpoint_recency_and_loss(bench: Any) -> None:
    b = bench("px4")
    b.fly()

    def stream() -> None:
        b.setpoint(0x0DC7, vel=(1.0, 0.0, 0.0))

    assert b.command(176, 1, 6) == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED  # no setpoint yet
    stream()
    b.tick(11)
    assert b.command(176, 1, 6) == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED  # 1.1 s old
    stream()
    assert b.command(176, 1, 6) == ACCEPTED  # one fresh setpoint is enough
    b.tick(20, stream)
    assert b.v.mode == "OFFBOARD"
    np.testing.assert_allclose(b.v.vel_ne_mps, [1.0, 0.0])
    b.tick(8)  # 0.9 s since the last setpoint: still OFFBOARD
    assert b.v.mode == "OFFBOARD"
    b.tick(2)  # 1.1 s > COM_OF_LOSS_T
    assert b.v.mode == "POSCTL"
    assert any(m.get_type() == "STATUSTEXT" and "Setpoint loss" in m.text for m in b.received)
    b.tick(20)
    np.testing.assert_allclose(b.v.vel_ne_mps, [0.0, 0.0], atol=1e-9)


def test_ardupilot_guid_timeout_brakes_but_stays_guided(bench: Any) -> None:
    b = bench("ardupilot")
    b.fly()
    b.tick(10, lambda: b.setpoint(0x0C3F, acc=(0.0, 1.0, 0.0)))
    assert b.v.vel_ne_mps[1] == pytest.approx(1.0, abs=1e-9)
    b.tick(29)  # the last target is flown until GUID_TIMEOUT = 3 s has passed ...
    assert b.v.vel_ne_mps[1] == pytest.approx(3.9, abs=1e-9)
    b.tick(1)  # ... then the vehicle brakes at Amax (WP_ACC)
    assert b.v.vel_ne_mps[1] == pytest.approx(3.9 - 0.5, abs=1e-9)
    b.tick(20)
    np.testing.assert_allclose(b.v.vel_ne_mps, [0.0, 0.0], atol=1e-9)
    assert b.v.mode == "GUIDED"
    assert b.v.alt_m == pytest.approx(5.0, abs=0.2)  # Copter holds altitude with accel targets
    # Outside GUIDED, Copter ignores targets.
    assert b.command(176, 1, 5) == ACCEPTED
    before = b.v.stats.rejected_setpoints
    b.setpoint(0x0C3F, acc=(1.0, 0.0, 0.0))
    assert b.v.stats.rejected_setpoints == before + 1


# ----------------------------------------------------------------------------- FlightModes itself


def test_arming_is_said_and_announced_and_refused_while_landing(flight: Any) -> None:
    f = flight("px4")
    assert f.modes.arm(force=False) and f.modes.armed
    assert f.said == [(MAV_SEVERITY_INFO, "Armed")] and f.announced == 1
    assert f.modes.arm(force=False) and f.announced == 1  # already armed: nothing new to tell
    assert f.modes.disarm(force=False) and not f.modes.armed  # on the ground
    f.modes.enter("AUTO.LAND")
    announced = f.announced
    assert not f.modes.arm(force=False) and not f.modes.armed  # in LAND
    assert f.modes.arm(force=True) and f.modes.armed
    assert f.announced == announced + 1


def test_force_disarm_drops_the_vehicle_where_it_is(flight: Any) -> None:
    f = flight("px4", spawn=SpawnState(pos_ne_m=(10.0, 0.0), vel_ne_mps=(3.0, 1.0), alt_m=20.0,
                                       airborne=True))
    assert not f.modes.disarm(force=False) and f.modes.armed
    assert f.modes.disarm(force=True)
    assert not f.modes.armed and f.body.on_ground and f.body.alt_m == 0.0
    np.testing.assert_array_equal(f.body.vel_ne_mps, [0.0, 0.0])
    np.testing.assert_array_equal(f.body.pos_ne_m, [10.0, 0.0])  # falls straight down
    assert f.texts()[-1] == "Force disarm in flight: vehicle dropped"
    assert f.modes.landed_state is LandedState.ON_GROUND


def test_px4_offboard_takes_one_fresh_setpoint(flight: Any) -> None:
    """PX4 accepts OFFBOARD while the latest setpoint is younger than COM_OF_LOSS_T (MAVSDK's
    "set one setpoint, then start"), and refuses it for now otherwise."""
    f = flight("px4", spawn=AIRBORNE)
    assert f.modes.request_mode("OFFBOARD") is Answer.TRY_LATER
    assert f.said[-1] == (MAV_SEVERITY_WARNING, "OFFBOARD refused: no recent setpoint")
    f.setpoint(0x0DC7, vel=(1.0, 0.0, 0.0))
    assert f.modes.request_mode("OFFBOARD") is Answer.ACCEPTED and f.modes.mode == "OFFBOARD"
    assert f.setpoints.command is not None  # PX4 follows the setpoint at once


def test_px4_offboard_is_refused_once_the_latest_setpoint_is_older_than_the_timeout(flight: Any) -> None:
    f = flight("px4", spawn=AIRBORNE)
    f.setpoint(0x0DC7)
    f.move(10)  # 1.0 s: still fresh (COM_OF_LOSS_T = 1 s)
    assert f.setpoints.fresh()
    f.move(1)  # 1.1 s
    assert f.modes.request_mode("OFFBOARD") is Answer.TRY_LATER and f.modes.mode != "OFFBOARD"
    f.params["COM_OF_LOSS_T"] = 2.0  # the timeout is the parameter's
    assert f.modes.request_mode("OFFBOARD") is Answer.ACCEPTED


def test_copter_drops_a_setpoint_streamed_before_guided(flight: Any) -> None:
    f = flight("ardupilot", spawn=AIRBORNE)
    f.modes.enter("GUIDED")
    f.setpoint(0x0C3F, acc=(1.0, 0.0, 0.0))
    assert f.setpoints.command is not None
    f.modes.enter("LOITER")
    f.modes.enter("GUIDED")  # Copter holds until a new target arrives
    assert f.setpoints.command is None


def test_rtl_is_refused_on_the_ground_and_land_always_taken(flight: Any) -> None:
    f = flight("ardupilot")
    assert not f.modes.return_to_launch() and f.modes.request_mode("RTL") is Answer.DENIED
    assert f.modes.mode == "STABILIZE"
    assert f.modes.land() and f.modes.mode == "LAND"


def test_takeoff_rules_and_target(flight: Any) -> None:
    f = flight("px4")
    assert not f.modes.takeoff(math.nan)  # disarmed
    f.modes.arm(force=False)
    assert not f.modes.takeoff(488.1)  # 0.1 m above home (AMSL): below the tolerance
    assert f.modes.takeoff(488.0 + 12.0) and f.modes.mode == "AUTO.TAKEOFF"
    assert f.modes.takeoff_target_m == pytest.approx(12.0)
    assert f.said[-1] == (MAV_SEVERITY_INFO, "Takeoff to 12.0 m")
    f.move(1)
    assert f.modes.landed_state is LandedState.TAKEOFF
    f.modes.takeoff_reached(12.0)
    assert f.modes.mode == "AUTO.LOITER" and f.modes.alt_target_m == 12.0
    assert f.modes.takeoff_target_m is None and f.modes.landed_state is LandedState.IN_AIR


def test_entering_a_takeoff_mode_on_the_ground_aims_at_the_default_altitude(flight: Any) -> None:
    f = flight("px4")
    f.params["MIS_TAKEOFF_ALT"] = 7.5
    f.modes.enter("AUTO.TAKEOFF")
    assert f.modes.takeoff_target_m == 7.5
    assert f.modes.landed_state is LandedState.ON_GROUND  # not armed, not climbing


@pytest.mark.parametrize(("personality", "mode", "after"), [
    ("px4", "OFFBOARD", "POSCTL"),  # COM_OF_LOSS_T: COM_OBL_RC_ACT's default, as PX4 SIH does
    ("ardupilot", "GUIDED", "GUIDED"),  # GUID_TIMEOUT: brake, stay in GUIDED
])
def test_setpoint_loss_failsafe(flight: Any, personality: str, mode: str, after: str) -> None:
    f = flight(personality, spawn=SpawnState(alt_m=10.0, airborne=True, mode=mode))
    f.setpoint(0x0C3F, acc=(1.0, 0.0, 0.0))
    timeout = f.setpoints.timeout_s()
    f.modes.check_setpoint_loss(f.clock() + timeout)  # not yet: exactly the timeout
    assert f.modes.mode == mode and f.setpoints.command is not None
    f.body.alt_m = 11.0
    f.modes.check_setpoint_loss(f.clock() + timeout + 0.01)
    assert f.modes.mode == after and f.setpoints.command is None and f.modes.alt_target_m == 11.0
    severity, text = f.said[-1]
    assert severity == MAV_SEVERITY_WARNING and text.startswith(f"Setpoint loss ({timeout:g} s)")
    said = len(f.said)
    f.modes.check_setpoint_loss(f.clock() + 2 * timeout)
    assert len(f.said) == said  # fires once


def test_auto_disarm_after_the_delay_and_never_with_a_negative_one(flight: Any) -> None:
    f = flight("px4", spawn=SpawnState(alt_m=0.5, airborne=True))
    f.modes.enter("AUTO.LAND")
    for _ in range(20):
        f.move(1)
        if f.body.on_ground:
            break
    assert f.texts().count("Landing detected") == 1 and f.modes.armed
    touchdown = f.modes.landed_since_s
    assert touchdown is not None
    f.modes.auto_disarm(touchdown + 1.99)
    assert f.modes.armed
    f.modes.auto_disarm(touchdown + 2.0)  # COM_DISARM_LAND = 2 s
    assert not f.modes.armed and f.texts()[-1] == "Disarmed by auto disarm on land"
    assert f.modes.mode == "AUTO.LOITER"  # PX4 returns to Hold once disarmed

    c = flight("ardupilot", spawn=SpawnState(alt_m=0.5, airborne=True))
    c.modes.enter("LAND")
    c.move(30)
    assert not c.modes.armed and c.modes.mode == "LAND"  # Copter stays in LAND

    g = flight("px4", spawn=SpawnState(alt_m=0.5, airborne=True))
    g.params["COM_DISARM_LAND"] = -1.0
    g.modes.enter("AUTO.LAND")
    g.move(100)
    assert g.body.on_ground and g.modes.armed


def test_override_mode_checks_only_the_name(flight: Any) -> None:
    from fcs_companion.errors import ParameterError

    f = flight("px4")
    f.modes.override_mode("OFFBOARD")  # no stream needed
    assert f.modes.mode == "OFFBOARD" and f.announced == 1
    with pytest.raises(ParameterError):
        f.modes.override_mode("GUIDED")
