"""Setpoint following and the modes' motions: the plant model of Eq. 2-3, the disturbance, the
altitude loop with take-off and touchdown, RTL and braking.

The first tests fly a whole vehicle through its byte seam; the rest drive
:class:`~sitl_harness.emulator.motion.Motion` with a given body, mode and setpoint.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from fcs_companion.core.plant import hold_accelerations, plant_step, saturate
from sitl_harness.emulator import LandedState, SpawnState, VehicleConfig
from sitl_harness.emulator.motion import RTL_ARRIVAL_M
from sitl_harness.emulator.personalities import TAKEOFF_TOLERANCE_M

DT = 0.1

# ----------------------------------------------------------------------------- through the vehicle


def test_horizontal_motion_is_the_plant_model(bench: Any) -> None:
    """The emulator moves by plant_step exactly: no second physics (Eq. 2-3)."""
    cfg = VehicleConfig(vmax_mps=4.0, amax_mps2=2.0)
    b = bench("px4", config=cfg, spawn=SpawnState(pos_ne_m=(3.0, -2.0), airborne=True, alt_m=10.0,
                                                  mode="OFFBOARD"))
    rng = np.random.default_rng(7)
    accels = rng.uniform(-2.0, 2.0, (40, 2))
    pos, vel = np.array([[3.0, -2.0]]), np.zeros((1, 2))
    for a in accels:
        b.setpoint(0x0C3F, acc=(float(a[0]), float(a[1]), 0.0))
        b.tick()
        # The wire carries float32 and the autopilot limits the command to Amax first.
        a32 = saturate(np.asarray(a, dtype=np.float32).astype(np.float64), 2.0)
        pos, vel = plant_step(pos, vel, a32[None, :], 4.0, DT)
        np.testing.assert_array_equal(b.v.pos_ne_m, pos[0])
        np.testing.assert_array_equal(b.v.vel_ne_mps, vel[0])
    assert b.v.mode == "OFFBOARD"


def test_disturbance_is_bounded_and_seeded(bench: Any) -> None:
    cfg = VehicleConfig(vmax_mps=8.0, amax_mps2=20.0, disturbance=0.1)

    def run(seed: int) -> np.ndarray:
        b = bench("px4", config=cfg, seed=seed, spawn=SpawnState(airborne=True, alt_m=10.0, mode="OFFBOARD"))
        vels = []
        for _ in range(30):
            b.setpoint(0x0DC7, vel=(0.0, 0.0, 0.0))
            b.tick()
            vels.append(b.v.vel_ne_mps.copy())
        return np.array(vels)

    a, again, other = run(5), run(5), run(6)
    np.testing.assert_array_equal(a, again)
    assert not np.array_equal(a, other)
    # Zero velocity commanded: the flown velocity is the disturbance alone, within ±10 % of Vmax.
    assert np.all(np.abs(a) <= 0.8 + 1e-12) and np.abs(a).max() > 0.3


# ----------------------------------------------------------------------------- Motion itself


def test_a_velocity_setpoint_within_amax_is_flown_in_one_tick(flight: Any) -> None:
    f = flight("px4", spawn=SpawnState(alt_m=10.0, airborne=True, mode="OFFBOARD"))
    f.setpoint(0x0DC7, vel=(0.4, -0.3, 0.0))
    f.motion.step_horizontal(DT, np.zeros(2))
    np.testing.assert_allclose(f.body.vel_ne_mps, [0.4, -0.3], atol=1e-12)
    np.testing.assert_allclose(f.body.pos_ne_m, [0.04, -0.03], atol=1e-12)


def test_the_disturbance_is_added_to_the_flown_velocity(flight: Any) -> None:
    f = flight("px4", spawn=SpawnState(alt_m=10.0, airborne=True))  # AUTO.LOITER at rest: holds
    f.motion.step_horizontal(DT, np.array([0.2, -0.1]))
    pos, vel = plant_step(np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 2)), f.motion.vmax_mps, DT,
                          np.array([[0.2, -0.1]]))
    np.testing.assert_array_equal(f.body.vel_ne_mps, vel[0])
    np.testing.assert_array_equal(f.body.pos_ne_m, pos[0])


def test_hold_brakes_at_amax(flight: Any) -> None:
    f = flight("px4", spawn=SpawnState(vel_ne_mps=(4.0, 0.0), alt_m=10.0, airborne=True))
    f.motion.step_horizontal(DT, np.zeros(2))
    expected = np.array([4.0, 0.0]) + hold_accelerations(np.array([4.0, 0.0]), 5.0, DT) * DT
    np.testing.assert_allclose(f.body.vel_ne_mps, expected)
    assert f.body.vel_ne_mps[0] == pytest.approx(3.5)


def test_on_the_ground_nothing_moves(flight: Any) -> None:
    f = flight("px4")
    f.body.vel_ne_mps = np.array([1.0, 1.0])
    f.motion.step_horizontal(DT, np.array([0.5, 0.5]))
    f.motion.step_vertical(DT, f.clock())
    np.testing.assert_array_equal(f.body.vel_ne_mps, [0.0, 0.0])
    np.testing.assert_array_equal(f.body.pos_ne_m, [0.0, 0.0])
    assert f.body.alt_m == 0.0 and f.body.vz_up_mps == 0.0


def test_takeoff_climbs_within_the_limits_lifts_off_and_ends_at_the_target(flight: Any) -> None:
    f = flight("px4", config=VehicleConfig(vz_max_mps=2.0))
    f.modes.arm(force=False)
    assert f.modes.takeoff(488.0 + 6.0)
    f.motion.step_vertical(DT, f.clock())
    assert f.body.vz_up_mps == 2.0 and f.body.alt_m == pytest.approx(0.2)  # vz_max < MPC_Z_VEL_MAX_UP
    assert not f.body.on_ground and f.modes.landed_state is LandedState.TAKEOFF
    while f.modes.mode == "AUTO.TAKEOFF":
        f.move()
    # PX4 ends AUTO.TAKEOFF within NAV_MC_ALT_RAD (0.8 m) of the target, and its Hold climbs on.
    assert f.modes.landed_state is LandedState.IN_AIR and f.modes.mode == "AUTO.LOITER"
    assert 6.0 - 0.8 <= f.body.alt_m < 6.0 - 0.8 + 2.0 * DT
    f.move(100)
    assert f.body.alt_m == pytest.approx(6.0, abs=TAKEOFF_TOLERANCE_M)


def test_arducopter_s_take_off_ends_at_its_target(flight: Any) -> None:
    f = flight("ardupilot", spawn=SpawnState(mode="GUIDED"))
    f.modes.arm(force=False)
    assert f.modes.takeoff(6.0)
    while f.modes.landed_state is not LandedState.IN_AIR:
        f.move()
    assert f.modes.mode == "GUIDED" and f.body.alt_m == pytest.approx(6.0, abs=TAKEOFF_TOLERANCE_M)


def test_landing_descends_at_the_land_speed_and_touches_down(flight: Any) -> None:
    f = flight("ardupilot", spawn=SpawnState(alt_m=1.0, airborne=True),
               config=VehicleConfig(land_speed_mps=0.5))
    f.modes.land()
    f.motion.step_vertical(DT, f.clock())
    assert f.body.vz_up_mps == -0.5 and f.body.alt_m == pytest.approx(0.95)
    assert f.modes.landed_state is LandedState.LANDING
    f.move(25)
    assert f.body.on_ground and f.body.alt_m == 0.0 and "Landing detected" in f.texts()
    assert f.modes.landed_state is LandedState.ON_GROUND


def test_copter_holds_altitude_under_acceleration_targets_and_px4_does_not(flight: Any) -> None:
    for personality, mode, held in (("ardupilot", "GUIDED", True), ("px4", "OFFBOARD", False)):
        f = flight(personality, spawn=SpawnState(alt_m=10.0, airborne=True, mode=mode))
        f.body.vz_up_mps = 0.5
        f.setpoint(0x0C3F, acc=(0.0, 0.0, 1.0))  # 1 m/s^2 down
        f.motion.step_vertical(DT, f.clock())
        if held:
            assert f.body.vz_up_mps == pytest.approx(0.0)  # gain * (target - alt) = 0
        else:
            assert f.body.vz_up_mps == pytest.approx(0.5 - 1.0 * DT)  # open loop


def test_a_vertical_position_setpoint_becomes_the_altitude_target(flight: Any) -> None:
    f = flight("px4", spawn=SpawnState(alt_m=10.0, airborne=True, mode="OFFBOARD"))
    f.setpoint(0x0D3B, pos=(0.0, 0.0, -12.0), acc=(1.0, 0.0, 0.0))
    f.motion.step_vertical(DT, f.clock())
    assert f.modes.alt_target_m == 12.0 and f.body.vz_up_mps == pytest.approx(2.0)


def test_rtl_flies_home_then_lands(flight: Any) -> None:
    f = flight("px4", spawn=SpawnState(pos_ne_m=(0.0, 0.0), alt_m=8.0, airborne=True))
    f.body.pos_ne_m = np.array([30.0, -40.0])  # 50 m from home
    assert f.modes.return_to_launch() and f.modes.mode == "AUTO.RTL"
    f.move(1)
    assert f.body.vel_ne_mps @ np.array([-0.6, 0.8]) == pytest.approx(float(np.hypot(*f.body.vel_ne_mps)))
    assert f.body.alt_m == pytest.approx(8.0) and not f.modes.rtl_landing
    f.move(400)
    assert f.body.on_ground and not f.modes.armed  # landed at home, then disarmed
    assert float(np.hypot(*(f.body.pos_ne_m - f.body.home_ne_m))) < RTL_ARRIVAL_M


def test_the_limits_follow_the_parameters(flight: Any) -> None:
    f = flight("ardupilot")
    f.params["WP_SPD"], f.params["WP_ACC"] = 3.5, 1.25
    assert (f.motion.vmax_mps, f.motion.amax_mps2) == (3.5, 1.25)
    a = saturate(np.array([3.0, 4.0]), 1.25)
    assert float(np.hypot(*a)) == pytest.approx(1.25)
