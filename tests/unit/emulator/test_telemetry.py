"""The telemetry streams and their messages.

The first tests read a whole vehicle's output through its byte seam; the rest call
:class:`~sitl_harness.emulator.telemetry.Telemetry`'s builders and streams on a given body and mode,
and read the message objects (or the packets queued in the outbox).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sitl_harness.emulator import SpawnState, VehicleConfig
from sitl_harness.emulator.telemetry import MSG_HEARTBEAT

ACCEPTED, UNSUPPORTED = mavlink2.MAV_RESULT_ACCEPTED, mavlink2.MAV_RESULT_UNSUPPORTED
DT = 0.1
GPI, LPN = mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED

# ----------------------------------------------------------------------------- through the vehicle


def test_telemetry_at_start_and_identity(bench: Any) -> None:
    b = bench("px4")
    msgs = b.tick()
    types = [m.get_type() for m in msgs]
    for t in ("HEARTBEAT", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "SYS_STATUS", "EXTENDED_SYS_STATE",
              "HOME_POSITION"):
        assert t in types
    hb = next(m for m in msgs if m.get_type() == "HEARTBEAT")
    assert (hb.type, hb.autopilot, hb.base_mode) == (2, 12, 1)
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    st = next(m for m in msgs if m.get_type() == "SYS_STATUS")
    for bit in (0x01, 0x02, 0x04, 0x20, 0x10000000):
        assert st.onboard_control_sensors_present & st.onboard_control_sensors_enabled & \
            st.onboard_control_sensors_health & bit
    gpi = next(m for m in msgs if m.get_type() == "GLOBAL_POSITION_INT")
    assert (gpi.lat, gpi.lon, gpi.alt, gpi.relative_alt) == (473977420, 85455940, 488000, 0)
    assert next(m for m in msgs if m.get_type() == "EXTENDED_SYS_STATE").landed_state == 1
    assert all(m.get_header().mlen is not None for m in msgs)
    assert b.v.drain_outbox() == []


def test_gps_noise_on_reported_state_only(bench: Any) -> None:
    cfg = VehicleConfig(gps_pos_noise_m=1.0)
    b = bench("px4", config=cfg, spawn=SpawnState(airborne=True, alt_m=10.0))
    msgs = b.tick(20)
    lpn = [m for m in msgs if m.get_type() == "LOCAL_POSITION_NED"]
    xs = np.array([m.x for m in lpn])
    assert xs.std() > 0.3
    np.testing.assert_array_equal(b.v.pos_ne_m, [0.0, 0.0])  # truth untouched


@pytest.mark.parametrize(("personality", "truth", "other"), [("ardupilot", "SIM_STATE", 115),
                                                             ("px4", "HIL_STATE_QUATERNION", 108)])
def test_the_simulator_s_truth_is_sent_once_asked_for_without_the_gps_noise(
        bench: Any, personality: str, truth: str, other: int) -> None:
    """As ArduPilot SITL (SIM_STATE) and PX4 SIH (HIL_STATE_QUATERNION, its ground truth) do: off until a
    SET_MESSAGE_INTERVAL, then the true state at that rate; the other autopilot's message is not had."""
    cfg = VehicleConfig(gps_pos_noise_m=1.0, gps_vel_noise_mps=0.5)
    b = bench(personality, config=cfg, spawn=SpawnState(airborne=True, alt_m=10.0, vel_ne_mps=(2.0, -1.0)))
    assert not any(m.get_type() == truth for m in b.tick(10))
    msg_id = 108 if truth == "SIM_STATE" else 115
    assert b.command(511, msg_id, 200_000) == ACCEPTED
    assert b.command(511, other, 200_000) == UNSUPPORTED
    msgs = [m for m in b.tick(20) if m.get_type() == truth]
    assert len(msgs) == 10
    frame, last = b.v.frame, msgs[-1]
    if truth == "SIM_STATE":
        lat, lon, alt, vel = last.lat_int, last.lon_int, last.alt, (last.vn, last.ve)
    else:
        lat, lon, alt, vel = last.lat, last.lon, last.alt / 1e3, (last.vx / 100.0, last.vy / 100.0)
    ned = frame.to_ned(lat / 1e7, lon / 1e7, alt)
    np.testing.assert_allclose(ned[:2], b.v.pos_ne_m, atol=0.02)  # 1e-7 deg is 1 cm; no 1 m noise
    assert -ned[2] == pytest.approx(10.0, abs=0.01)
    np.testing.assert_allclose(vel, b.v.vel_ne_mps, atol=0.01)


def test_set_message_interval_over_the_wire(bench: Any) -> None:
    b = bench("px4")
    assert b.command(511, 33, 200_000) == ACCEPTED  # GPI at 5 Hz
    assert b.command(511, 32, -1) == ACCEPTED  # LOCAL_POSITION_NED off
    assert b.command(511, 9999, 100_000) == UNSUPPORTED
    msgs = b.tick(20)
    assert sum(m.get_type() == "GLOBAL_POSITION_INT" for m in msgs) == 10
    assert not any(m.get_type() == "LOCAL_POSITION_NED" for m in msgs)
    assert b.command(510, 33) == ACCEPTED
    assert b.received[-1].get_type() == "MESSAGE_INTERVAL" and b.received[-1].interval_us == 200_000


# ----------------------------------------------------------------------------- Telemetry itself


def _queued(f: Any, seconds: float, decoded: Any) -> list[Any]:
    """The messages queued over ``seconds`` of ticks."""
    for _ in range(round(seconds / DT)):
        f.clock.advance(DT)
        f.telemetry.emit_due(f.clock(), DT)
    return decoded(f.outbox.drain())


def _due(f: Any, seconds: float, decoded: Any) -> list[str]:
    """The message types queued over ``seconds`` of ticks."""
    return [m.get_type() for m in _queued(f, seconds, decoded)]


def test_streams_keep_their_rates(flight: Any, decoded: Any) -> None:
    f = flight("px4", config=VehicleConfig(rate_hz=10.0))
    types = _due(f, 10.0, decoded)
    counts = {t: types.count(t) for t in set(types)}
    assert counts == {"HEARTBEAT": 10, "GLOBAL_POSITION_INT": 100, "LOCAL_POSITION_NED": 100,
                      "SYS_STATUS": 10, "EXTENDED_SYS_STATE": 20, "HOME_POSITION": 2, "SYSTEM_TIME": 10}


def test_system_time_is_streamed_as_each_autopilot_does(flight: Any, decoded: Any) -> None:
    """PX4 SIH streams SYSTEM_TIME at 1 Hz on its onboard link unasked; ArduCopter only once asked."""
    f = flight("ardupilot")
    assert "SYSTEM_TIME" not in _due(f, 3.0, decoded)
    f.telemetry.set_interval(mavlink2.MAVLINK_MSG_ID_SYSTEM_TIME, 1e6)
    times = [m for m in _queued(f, 3.0, decoded) if m.get_type() == "SYSTEM_TIME"]
    assert len(times) == 3 and all(m.time_unix_usec > 1_500_000_000 * 10**6 for m in times)


def test_an_interval_can_be_set_switched_off_and_reset(flight: Any, decoded: Any) -> None:
    f = flight("px4")
    f.telemetry.set_interval(GPI, 500_000.0)
    f.telemetry.set_interval(LPN, -1)
    assert (f.telemetry.interval_us(GPI), f.telemetry.interval_us(LPN)) == (500_000, -1)
    types = _due(f, 2.0, decoded)
    assert types.count("GLOBAL_POSITION_INT") == 4 and "LOCAL_POSITION_NED" not in types
    f.telemetry.set_interval(LPN, 0)  # back to the default: the configured rate
    assert f.telemetry.interval_us(LPN) == 100_000
    assert _due(f, 1.0, decoded).count("LOCAL_POSITION_NED") == 10
    version = mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION
    assert f.telemetry.has_stream(GPI) and not f.telemetry.has_stream(version)
    assert f.telemetry.can_send(version) and not f.telemetry.can_send(397)


@pytest.mark.parametrize(("personality", "autopilot", "mode"), [("px4", 12, "OFFBOARD"),
                                                                ("ardupilot", 3, "GUIDED")])
def test_heartbeat_carries_identity_armed_flag_and_mode(flight: Any, personality: str, autopilot: int,
                                                        mode: str) -> None:
    f = flight(personality, spawn=SpawnState(alt_m=10.0, airborne=True, mode=mode))
    hb = f.telemetry.heartbeat()
    assert (hb.type, hb.autopilot) == (2, autopilot)
    assert hb.base_mode == 1 | 128 and hb.system_status == 4  # custom mode, armed; active
    assert hb.custom_mode == f.personality.custom_mode(mode)
    f.modes.disarm(force=True)
    hb = f.telemetry.heartbeat()
    assert hb.base_mode == 1 and hb.system_status == 3  # standby


def test_positions_are_the_measured_state_about_the_frame_and_home(flight: Any) -> None:
    f = flight("px4", spawn=SpawnState(pos_ne_m=(100.0, -50.0), alt_m=20.0, airborne=True))
    f.body.pos_ne_m = np.array([111.0, -50.0])
    f.body.vel_ne_mps = np.array([0.0, 2.0])
    f.body.vz_up_mps = 0.5
    f.telemetry.report()  # noise-free config
    gpi = f.telemetry.global_position_int()
    lat0, lon0 = 47.397742, 8.545594
    assert gpi.lat == pytest.approx((lat0 + math.degrees(111.0 / 6_378_137.0)) * 1e7, abs=20)
    assert gpi.lon < lon0 * 1e7  # 50 m west of the frame origin
    assert gpi.relative_alt == pytest.approx(20_000, abs=2) and gpi.alt == pytest.approx(508_000, abs=2)
    assert (gpi.vx, gpi.vy, gpi.vz) == (0, 200, -50) and gpi.hdg == 9000  # flying east
    lpn = f.telemetry.local_position_ned()
    assert (lpn.x, lpn.y, lpn.z) == pytest.approx((11.0, 0.0, -20.0))  # about home
    assert (lpn.vx, lpn.vy, lpn.vz) == pytest.approx((0.0, 2.0, -0.5))
    home = f.telemetry.home_position()
    assert home.altitude == pytest.approx(488_000, abs=2)
    assert home.latitude == pytest.approx((lat0 + math.degrees(100.0 / 6_378_137.0)) * 1e7, abs=20)


def test_heading_is_unknown_when_hovering(flight: Any) -> None:
    f = flight("px4", spawn=SpawnState(vel_ne_mps=(0.1, 0.1), alt_m=5.0, airborne=True))
    f.telemetry.report()
    assert f.telemetry.global_position_int().hdg == 65535


def test_reported_velocity_is_zero_on_the_ground_but_noise_stays(flight: Any) -> None:
    f = flight("px4", config=VehicleConfig(gps_vel_noise_mps=0.5))
    f.body.vel_ne_mps = np.array([3.0, 0.0])  # the ground holds the vehicle
    f.telemetry.report()
    lpn = f.telemetry.local_position_ned()
    assert abs(lpn.vx) < 3.0 and (lpn.vx, lpn.vy, lpn.vz) != (0.0, 0.0, 0.0)


def test_extended_sys_state_and_autopilot_version(flight: Any) -> None:
    f = flight("ardupilot", spawn=SpawnState(alt_m=3.0, airborne=True))
    assert f.telemetry.extended_sys_state().landed_state == 2  # IN_AIR
    f.modes.land()
    assert f.telemetry.extended_sys_state().landed_state == 4  # LANDING
    av = f.telemetry.autopilot_version()
    assert av.capabilities & 0x20000 and av.capabilities & 0x2000  # C-cast params, MAVLink 2
    assert av.flight_sw_version >> 24 == 4 and av.uid == 0x4643530000000001


def test_time_boot_and_system_time(flight: Any) -> None:
    f = flight("px4")
    f.clock.advance(12.5)
    assert f.telemetry.global_position_int().time_boot_ms == 12500
    st = f.telemetry.system_time(777)
    boot_utc_us = st.time_unix_usec - 777_000  # the vehicle booted at this UTC
    now = f.telemetry.system_time()
    assert now.time_boot_ms == 12500
    assert now.time_unix_usec - 12_500_000 == pytest.approx(boot_utc_us, abs=1)  # one clock, one UTC
    assert abs(now.time_unix_usec / 1e6 - (time.time() - (time.monotonic() - f.clock()))) < 5.0


def test_emit_queues_at_once_in_the_outbox(flight: Any, decoded: Any) -> None:
    f = flight("px4")
    f.telemetry.emit(MSG_HEARTBEAT)
    f.telemetry.emit(mavlink2.MAVLINK_MSG_ID_HOME_POSITION)
    msgs = decoded(f.outbox.drain())
    assert [m.get_type() for m in msgs] == ["HEARTBEAT", "HOME_POSITION"]
    assert {(m.get_srcSystem(), m.get_srcComponent()) for m in msgs} == {(1, 1)}
