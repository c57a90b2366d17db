"""The two responses to a setpoint: the plant (Eq. 2-3, the default) and each firmware's measured loop.

:class:`~sitl_harness.emulator.response.VelocityFollower` is tested on its own; then whole vehicles fly
the ``autopilot`` response through their byte seam. How close each loop comes to the real autopilot's
measured response is tested in tests/autopilots/test_response_traces.py.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from fcs_companion.errors import ParameterError
from sitl_harness.emulator import SpawnState, VehicleConfig, personality_by_name
from sitl_harness.emulator.response import VelocityFollower, VelocityLoop

DT = 0.1
PX4_VEL_ACC_Z = 0x0D23
COPTER_ACC = 0x0C3F
COPTER_VEL_ACC = 0x0C07


def _follow(loop: VelocityLoop, vel_sp: float, ticks: int, amax: float = 5.0) -> list[float]:
    """North speed from rest under a constant velocity target, integrated as the plant step does."""
    follower, vel, out = VelocityFollower(loop), np.zeros(2), []
    for _ in range(ticks):
        vel = vel + follower.velocity(np.array([vel_sp, 0.0]), np.zeros(2), vel, amax, DT) * DT
        out.append(float(vel[0]))
    return out


def test_a_proportional_loop_is_first_order() -> None:
    speeds = _follow(VelocityLoop(kp_per_s=2.0), 1.0, 30)
    expected = [1.0 - (1.0 - 2.0 * DT) ** (k + 1) for k in range(30)]
    np.testing.assert_allclose(speeds, expected, atol=1e-12)


def test_drag_leaves_a_steady_error_that_the_integral_removes() -> None:
    drag_only = _follow(VelocityLoop(kp_per_s=1.0, drag_per_s=1.0), 2.0, 300)
    assert drag_only[-1] == pytest.approx(1.0, abs=1e-6)  # kp / (kp + drag) of the target
    with_integral = _follow(VelocityLoop(kp_per_s=1.0, ki_per_s2=0.5, drag_per_s=1.0), 2.0, 600)
    assert with_integral[-1] == pytest.approx(2.0, abs=0.01)


def test_the_integral_is_limited_and_the_command_saturated() -> None:
    follower = VelocityFollower(VelocityLoop(kp_per_s=1.0, ki_per_s2=1.0))
    for _ in range(100):  # a target the vehicle never gets near
        accel = follower.velocity(np.array([50.0, 0.0]), np.zeros(2), np.zeros(2), 2.0, DT)
    assert float(np.hypot(*follower.integral)) == pytest.approx(2.0)  # ki * integral <= Amax
    np.testing.assert_allclose(accel, [2.0, 0.0])
    follower.reset()
    assert not follower.integral.any() and not follower.flown_accel.any()


def test_the_lag_is_first_order_in_the_flown_acceleration() -> None:
    follower = VelocityFollower(VelocityLoop(kp_per_s=1.0, lag_s=0.4))
    flown = [float(follower.acceleration(np.array([1.0, 0.0]), np.zeros(2), DT)[0]) for _ in range(3)]
    np.testing.assert_allclose(flown, [0.25, 0.4375, 0.578125])


def test_an_unknown_response_is_refused() -> None:
    with pytest.raises(ParameterError, match="response"):
        VehicleConfig(response="kinder")


# ----------------------------------------------------------------------------- whole vehicles


def _airborne(bench: Any, personality: str, response: str) -> Any:
    mode = "OFFBOARD" if personality == "px4" else "GUIDED"
    p = personality_by_name(personality)
    defaults = p.default_params()
    config = VehicleConfig(vmax_mps=defaults[p.speed_param], amax_mps2=defaults[p.accel_param],
                           response=response)
    return bench(personality, config=config, spawn=SpawnState(alt_m=10.0, airborne=True, mode=mode))


def test_px4_autopilot_response_lags_where_the_plant_jumps(bench: Any) -> None:
    """A 3 m/s step: the plant has it as soon as Amax allows; PX4's loop (with SIH's drag) rises over seconds,
    as PX4 SIH does (2.2-2.4 m/s after 2-4 s, tests/data/autopilot_responses.json)."""
    speeds = {}
    for response in ("plant", "autopilot"):
        b = _airborne(bench, "px4", response)
        trace = []
        for _ in range(40):
            b.setpoint(PX4_VEL_ACC_Z, pos=(0.0, 0.0, -10.0), vel=(3.0, 0.0, 0.0))
            b.tick()
            trace.append(float(b.v.vel_ne_mps[0]))
        speeds[response] = trace
        assert b.v.alt_m == pytest.approx(10.0, abs=1e-9)  # z position held either way
    assert speeds["plant"][5] == pytest.approx(3.0)  # at Amax = 5 m/s^2, then exactly
    assert speeds["autopilot"][5] < 2.0
    assert 2.0 < speeds["autopilot"][19] < 2.6 and 2.2 < speeds["autopilot"][39] < 2.8


def test_ardupilot_accel_only_leaves_the_climb_rate_free_with_the_autopilot_response(bench: Any) -> None:
    """As on ArduCopter SITL: an upward acceleration pulse with 0x0C3F leaves a climb that persists;
    the plant response keeps the altitude."""
    climbs = {}
    for response in ("plant", "autopilot"):
        b = _airborne(bench, "ardupilot", response)
        for k in range(40):
            az_down = -0.5 if k < 10 else 0.0
            b.setpoint(COPTER_ACC, acc=(0.0, 0.0, az_down))
            b.tick()
        climbs[response] = (b.v.vz_up_mps, b.v.alt_m)
    assert climbs["plant"] == (0.0, pytest.approx(10.0))
    vz_up, alt_m = climbs["autopilot"]
    assert vz_up == pytest.approx(0.5, abs=1e-6) and alt_m > 11.5


def test_ardupilot_accel_only_flies_up_to_wp_spd_with_the_autopilot_response(bench: Any) -> None:
    b = _airborne(bench, "ardupilot", "autopilot")
    for _ in range(100):  # 2 m/s^2 for 10 s: 20 m/s asked, WP_SPD 10 m/s
        b.setpoint(COPTER_ACC, acc=(2.0, 0.0, 0.0))
        b.tick()
    assert float(np.hypot(*b.v.vel_ne_mps)) == pytest.approx(10.0)


def test_leaving_the_external_mode_resets_the_loop(bench: Any) -> None:
    b = _airborne(bench, "ardupilot", "autopilot")
    for _ in range(10):
        b.setpoint(COPTER_VEL_ACC, vel=(4.0, 0.0, 0.0))
        b.tick()
    assert b.command(176, 1, 5) == 0  # LOITER: brakes with the hold's own law
    b.tick(40)
    np.testing.assert_allclose(b.v.vel_ne_mps, [0.0, 0.0], atol=1e-9)
    assert b.command(176, 1, 4) == 0  # GUIDED again: the loop starts from zero
    b.setpoint(COPTER_VEL_ACC, vel=(0.0, 0.0, 0.0))
    b.tick()
    np.testing.assert_allclose(b.v.vel_ne_mps, [0.0, 0.0], atol=1e-9)
