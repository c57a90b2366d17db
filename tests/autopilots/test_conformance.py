"""The conformance battery: one set of tests, run against every target of ``autopilot_targets.py``.

The emulator must behave as the real autopilots do wherever a test can tell, so each test has one body
for all targets; a target that cannot do a thing by design is skipped with the reason. What each check
showed on the real autopilots is in docs/sitl.md ("Conformance with real autopilots").
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import AsyncGenerator, Callable
from typing import TypeVar

import pytest
from autopilot_link import (
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_DO_SET_MODE,
    MAV_CMD_NAV_TAKEOFF,
    MAV_CMD_REQUEST_MESSAGE,
    MAV_LANDED_STATE_IN_AIR,
    MAV_RESULT_ACCEPTED,
    MSG_AUTOPILOT_VERSION,
    MSG_EXTENDED_SYS_STATE,
    MSG_GLOBAL_POSITION_INT,
    MSG_HEARTBEAT,
    MSG_HOME_POSITION,
    MSG_SYSTEM_TIME,
    LinkTimeoutError,
)
from autopilot_steps import (
    COPTER_TAKEOFF_ALT_M,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    PX4_AUTO_LOITER,
    PX4_OFFBOARD,
    PX4_POSCTL,
    auto_disarm_delay_s,
    land_and_auto_disarm,
    px4_mode,
    ready_and_armed,
    take_off,
)
from autopilot_targets import ARDUCOPTER_HOME, PX4_TAKEOFF_ALT_M, Target
from pymavlink import mavutil
from response_probe import probe
from response_replay import MAX_TOLERANCE_MPS, RMS_TOLERANCE_MPS, errors_mps

from sitl_harness.emulator import personality_by_name

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]

T = TypeVar("T")

MAV_RESULT_TEMPORARILY_REJECTED = 1
VEL_ONLY = 0x0DC7
#: The home each target is started with (PX4 SIH's built-in home is the emulator's default).
HOMES = {"px4": (47.397742, 8.545594), "ardupilot": tuple(float(x) for x in ARDUCOPTER_HOME.split(",")[:2])}
#: Slack for a fact seen over the link against the autopilot's own timer: message periods and load.
SLACK_S = 3.0
#: How far a measured landing descent may be from the emulated land speed [m/s] (PX4 SIH landed at
#: 0.56 to 0.87 m/s in four flights).
LAND_SPEED_TOLERANCE_MPS = 0.25
#: The response is measured again at the take-off altitudes, without a climb (the stored traces
#: are from 10 m; SITL has no ground effect).
RESPONSE_PROBE_ALT_M = 3.0
#: How far PX4's sink in POSCTL without RC may be from the emulated one [m/s] (it ramps up at first).
SINK_TOLERANCE_MPS = 0.3


def _px4_only(target: Target, why: str) -> None:
    if target.personality != "px4":
        pytest.skip(f"ArduCopter has no OFFBOARD mode: {why}")


# ---------------------------------------------------------------------- the battery
def test_boot_mode_and_what_is_streamed_unasked(target: Target, measured: Callable[[str], None]) -> None:
    """Before anyone asks for anything: the mode the autopilot boots in (PX4: Hold, AUTO.LOITER;
    Copter: STABILIZE), and whether it streams positions (PX4 does; ArduCopter's serial0 does not).
    The first test of the module, so nothing has been requested yet."""
    link = target.link
    personality = personality_by_name(target.personality)
    hb = link.wait("HEARTBEAT", timeout_s=5)
    assert personality.mode_from_custom(int(hb.custom_mode)) == personality.default_mode(airborne=False)
    seen: dict[str, int] = {}
    end = time.monotonic() + 3.0
    while time.monotonic() < end:
        msg = link.poll(0.1)
        if msg is not None:
            seen[msg.get_type()] = seen.get(msg.get_type(), 0) + 1
    measured(f"boot mode {personality.mode_from_custom(int(hb.custom_mode))}; unasked in 3 s: {seen}")
    assert ("GLOBAL_POSITION_INT" in seen) == personality.streams_position_unasked
    assert ("LOCAL_POSITION_NED" in seen) == personality.streams_position_unasked
    assert ("SYSTEM_TIME" in seen) == (personality.system_time_s is not None)


def test_firmware_version(target: Target) -> None:
    """AUTOPILOT_VERSION's flight_sw_version is the emulated personality's (ArduCopter: 4.8.0-dev)."""
    if target.personality == "px4":
        pytest.skip("the PX4 SIH build tested reports v0.0.0 (built without its release tags); the "
                    "emulated PX4 reports a release")
    link = target.link
    assert link.command(MAV_CMD_REQUEST_MESSAGE, MSG_AUTOPILOT_VERSION) == MAV_RESULT_ACCEPTED
    version = link.last.get("AUTOPILOT_VERSION") or link.wait("AUTOPILOT_VERSION", timeout_s=5)
    assert version.flight_sw_version == personality_by_name(target.personality).flight_sw_version


def test_heartbeat_and_global_position(target: Target) -> None:
    link = target.link
    assert link.sysid == target.sysid
    hb = link.wait("HEARTBEAT", timeout_s=5)
    expected = (mavutil.mavlink.MAV_AUTOPILOT_PX4 if target.personality == "px4"
                else mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
    assert (hb.autopilot, hb.type) == (expected, mavutil.mavlink.MAV_TYPE_QUADROTOR)
    assert hb.base_mode & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    # ArduCopter streams positions on serial0 only when asked (as the companion does).
    assert link.set_interval(MSG_GLOBAL_POSITION_INT, 0.1) == MAV_RESULT_ACCEPTED
    first = link.wait("GLOBAL_POSITION_INT", timeout_s=5)
    second = link.wait("GLOBAL_POSITION_INT", lambda m: m.time_boot_ms > first.time_boot_ms, timeout_s=5)
    assert second.time_boot_ms - first.time_boot_ms < 1000, "GLOBAL_POSITION_INT is streamed"


def test_the_emulated_parameters_are_the_autopilots(target: Target) -> None:
    """Every parameter the emulated personality serves exists under that name on the autopilot, and
    the system id parameter holds the sysid (ArduCopter 4.7+: MAV_SYSID, not SYSID_THISMAV)."""
    personality = personality_by_name(target.personality)
    link = target.link
    missing = [spec.name for spec in personality.param_specs if link.param(spec.name) is None]
    assert not missing, f"{target.name} has no parameter {', '.join(missing)}"
    spec = next(p for p in personality.param_specs if p.name == personality.sysid_param)
    wire = link.param(spec.name)
    assert wire is not None and personality.decode_param(spec, wire) == target.sysid


def test_home_position_on_request(target: Target) -> None:
    """MAV_CMD_REQUEST_MESSAGE(HOME_POSITION) is acked ACCEPTED and answered once home is set
    (a real autopilot sets it when its estimator has a position: retried for the target's ready time)."""
    link = target.link
    end = time.monotonic() + target.ready_timeout_s
    home = None
    while home is None and time.monotonic() < end:
        assert link.command(MAV_CMD_REQUEST_MESSAGE, MSG_HOME_POSITION) == MAV_RESULT_ACCEPTED
        with contextlib.suppress(LinkTimeoutError):
            home = link.wait("HOME_POSITION", timeout_s=3)
    assert home is not None, f"no HOME_POSITION answered within {target.ready_timeout_s:g} s"
    lat, lon = HOMES[target.personality]
    assert home.latitude / 1e7 == pytest.approx(lat, abs=1e-4)
    assert home.longitude / 1e7 == pytest.approx(lon, abs=1e-4)


def test_system_time_on_request_carries_utc(target: Target, measured: Callable[[str], None]) -> None:
    """SYSTEM_TIME at 5 Hz on SET_MESSAGE_INTERVAL (the companion asks for 1 Hz): UTC near the host's
    (ArduCopter SITL sends 0 until its GPS is detected, then a UTC up to 1.2 s behind; PX4 SIH the
    host's), paired with the time_boot_ms its positions carry: the UTC of boot moves by little
    (PX4 SIH's boot clock runs 0.5 % slow)."""
    link = target.link
    assert link.set_interval(MSG_SYSTEM_TIME, 0.2) == MAV_RESULT_ACCEPTED
    try:
        first = link.wait("SYSTEM_TIME", lambda m: m.time_unix_usec > 0, timeout_s=target.ready_timeout_s,
                          what="SYSTEM_TIME with UTC")
        offset_s = first.time_unix_usec / 1e6 - time.time()
        later = link.wait("SYSTEM_TIME", lambda m: m.time_boot_ms >= first.time_boot_ms + 2000, timeout_s=5)
        pos = link.wait("GLOBAL_POSITION_INT", timeout_s=5)
        drift_ms = ((later.time_unix_usec - first.time_unix_usec) / 1000
                    - (later.time_boot_ms - first.time_boot_ms))
        measured(f"UTC {offset_s * 1000:+.0f} ms from the host's; boot's UTC moved {drift_ms:+.1f} ms in "
                 f"{(later.time_boot_ms - first.time_boot_ms) / 1000:.1f} s")
        assert -2.0 < offset_s < 0.5
        assert abs(drift_ms) < 50.0
        assert abs(pos.time_boot_ms - link.last["SYSTEM_TIME"].time_boot_ms) < 1000  # one clock
    finally:
        link.set_interval(MSG_SYSTEM_TIME, -1 if target.personality == "ardupilot" else 1.0)


def test_px4_without_rc_does_not_arm_in_posctl(target: Target) -> None:
    """On the ground PX4 takes POSCTL, but without RC arming in it is TEMPORARILY_REJECTED; in Hold it
    arms (the operator's way, which ``ready_and_armed`` follows). After the home-position test, so a
    real PX4 is ready to arm and the refusal is the mode's."""
    _px4_only(target, "POSCTL and its RC rule are PX4's")
    link = target.link
    try:
        assert px4_mode(link, 3) == MAV_RESULT_ACCEPTED
        link.wait_custom_mode(lambda m: m == PX4_POSCTL, timeout_s=5, what="POSCTL")
        assert link.command(MAV_CMD_COMPONENT_ARM_DISARM, 1) == MAV_RESULT_TEMPORARILY_REJECTED
        assert not link.armed()
    finally:
        px4_mode(link, 4, 3)
    link.wait_custom_mode(lambda m: m == PX4_AUTO_LOITER, timeout_s=5, what="AUTO.LOITER")


def test_takeoff_land_auto_disarm(target: Target, measured: Callable[[str], None]) -> None:
    link = target.link
    link.set_interval(MSG_HEARTBEAT, 0.1)  # finer timing where the autopilot allows it
    t0 = time.monotonic()
    alt_m = take_off(target, link)
    took_off_s = time.monotonic() - t0
    delay_s = auto_disarm_delay_s(target, link)
    landing = land_and_auto_disarm(link)
    land_mps = personality_by_name(target.personality).land_speed_mps
    measured(f"armed and climbed to {alt_m:g} m in {took_off_s:.1f} s, landed in {landing.touchdown_s:.1f} s "
             f"descending at {landing.descent_mps} m/s (emulated {land_mps:g}), auto-disarm seen "
             f"{landing.disarm_after_s:.2f} s after ON_GROUND (delay {delay_s:g} s)")
    assert landing.disarm_after_s <= delay_s + SLACK_S, f"auto-disarm {landing.disarm_after_s:.2f} s late"
    assert landing.descent_mps is not None
    assert landing.descent_mps == pytest.approx(land_mps, abs=LAND_SPEED_TOLERANCE_MPS)


def test_a_setpoint_in_guided_ends_copters_take_off(target: Target, measured: Callable[[str], None]) -> None:
    """What the companion must not do while an operator's GUIDED take-off climbs: a single velocity
    setpoint ends the take-off where the vehicle is (so the companion sends none before IN_AIR)."""
    if target.personality != "ardupilot":
        pytest.skip("PX4 takes off in AUTO.TAKEOFF, which takes no setpoint")
    link = target.link
    link.set_interval(MSG_EXTENDED_SYS_STATE, 0.2)
    link.set_interval(MSG_GLOBAL_POSITION_INT, 0.1)
    ready_and_armed(target, link)
    target_m = 2.0 * COPTER_TAKEOFF_ALT_M
    result = link.command(MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, target_m)
    assert result == MAV_RESULT_ACCEPTED, f"NAV_TAKEOFF: result {result}"
    link.wait("GLOBAL_POSITION_INT", lambda m: m.relative_alt > 1000, timeout_s=30, what="a climb above 1 m")
    link.setpoint(0x0C07)  # velocity + acceleration, all zero: what a hold setpoint looks like
    top_m = 0.0
    end = time.monotonic() + 5.0
    while time.monotonic() < end:
        msg = link.poll(0.1)
        if msg is not None and msg.get_type() == "GLOBAL_POSITION_INT":
            top_m = max(top_m, msg.relative_alt / 1000.0)
    state = link.wait("EXTENDED_SYS_STATE", timeout_s=5).landed_state
    measured(f"one setpoint above 1 m of a {target_m:g} m take-off: stopped at {top_m:.2f} m, "
             f"landed_state {state}")
    assert top_m < 0.8 * target_m and state == MAV_LANDED_STATE_IN_AIR
    land_and_auto_disarm(link)


def test_offboard_loss_falls_back_and_acceptance_is_by_recency(target: Target,
                                                               measured: Callable[[str], None]) -> None:
    """PX4 accepts OFFBOARD while its latest setpoint is younger than COM_OF_LOSS_T (one setpoint is
    enough), refuses it (TEMPORARILY_REJECTED) otherwise, and falls back COM_OF_LOSS_T after the
    last setpoint (to POSCTL: COM_OBL_RC_ACT's default)."""
    _px4_only(target, "GUIDED follows targets whenever it is in GUIDED")
    link = target.link
    link.set_interval(MSG_HEARTBEAT, 0.1)
    loss_s = link.param("COM_OF_LOSS_T")
    assert loss_s is not None
    take_off(target, link)
    link.wait_custom_mode(lambda m: m == PX4_AUTO_LOITER, timeout_s=30, what="AUTO.LOITER after take-off")
    assert px4_mode(link, 3) == MAV_RESULT_TEMPORARILY_REJECTED, "POSCTL without RC in the air"

    def offboard() -> int:
        return link.command(MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6)

    assert offboard() == MAV_RESULT_TEMPORARILY_REJECTED, "no setpoint yet"
    link.setpoint(VEL_ONLY)
    link.listen(loss_s + 0.3)  # the setpoint grows older than COM_OF_LOSS_T
    assert offboard() == MAV_RESULT_TEMPORARILY_REJECTED, "the only setpoint is older than COM_OF_LOSS_T"

    link.setpoint(VEL_ONLY)
    t_setpoint = time.monotonic()
    assert offboard() == MAV_RESULT_ACCEPTED, "one fresh setpoint is enough"
    link.wait_custom_mode(lambda m: m == PX4_OFFBOARD, timeout_s=5, what="OFFBOARD")
    t_fallback = link.wait_custom_mode(lambda m: m != PX4_OFFBOARD, timeout_s=loss_s + 10,
                                       what="the fall-back from OFFBOARD")
    waited = t_fallback - t_setpoint
    measured(f"OFFBOARD left {waited:.2f} s after the only setpoint (COM_OF_LOSS_T {loss_s:g} s), "
             f"to custom_mode {link.last['HEARTBEAT'].custom_mode:#x}")
    assert loss_s - 0.05 <= waited <= loss_s + SLACK_S, f"fell back {waited:.2f} s after the setpoint"
    assert link.last["HEARTBEAT"].custom_mode == PX4_POSCTL
    # Without RC, POSCTL sinks to the ground (and the land detector disarms the vehicle there).
    link.listen(0.5)
    high_m, t_high = link.relative_alt_m(), time.monotonic()
    link.listen(1.0)
    low_m, t_low = link.relative_alt_m(), time.monotonic()
    sink_mps = (high_m - low_m) / (t_low - t_high)
    measured(f"in POSCTL without RC: sinking at {sink_mps:.2f} m/s from {high_m:.2f} m "
             f"(emulated {personality_by_name('px4').sink_speed_mps:g})")
    assert sink_mps == pytest.approx(personality_by_name("px4").sink_speed_mps, abs=SINK_TOLERANCE_MPS)
    link.wait_disarmed(timeout_s=30)


async def _first(gen: AsyncGenerator[T, None], predicate: Callable[[T], bool], timeout_s: float) -> T:
    async def scan() -> T:
        async for item in gen:
            if predicate(item):
                return item
        raise AssertionError("stream ended")

    try:
        return await asyncio.wait_for(scan(), timeout_s)
    finally:
        await gen.aclose()


async def _mavsdk_offboard(target: Target) -> None:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw
    from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync

    port = target.address.rsplit(":", 1)[1]
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mavsdk:
        await asyncio.wait_for(mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}"), 15)
        system = await mavsdk.first_autopilot(timeout_s=30.0)
        assert system is not None, "no autopilot heartbeat"
        tel, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
        # Hold first: a PX4 that fell back to POSCTL (no RC) and landed there does not arm.
        await asyncio.wait_for(action.hold(), 15)
        await _first(tel.subscribe_health(), lambda h: h.is_armable and h.is_global_position_ok,
                     target.ready_timeout_s)
        await asyncio.wait_for(action.arm(), 15)
        await asyncio.wait_for(action.takeoff(), 15)
        await _first(tel.subscribe_position(), lambda p: p.relative_altitude_m > 0.8 * PX4_TAKEOFF_ALT_M, 60)
        # Watch the flight mode from before the switch: a subscription made after it may
        # see no change to report.
        seen = asyncio.ensure_future(_first(tel.subscribe_flight_mode(),
                                            lambda m: m == FlightMode.OFFBOARD, 30))
        await asyncio.sleep(0.5)  # the subscription is made before the mode can change
        # MAVSDK's documented sequence: one setpoint, then start (MAVSDK streams it on at 20 Hz).
        await asyncio.wait_for(offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0)), 15)
        await asyncio.wait_for(offboard.start(), 15)
        await seen
        await asyncio.wait_for(offboard.stop(), 15)
        await asyncio.wait_for(action.land(), 15)
        await _first(tel.subscribe_in_air(), lambda in_air: not in_air, 90)
        await _first(tel.subscribe_armed(), lambda armed: not armed, 30)  # auto-disarm


def test_mavsdk_set_one_setpoint_then_start(target: Target) -> None:
    _px4_only(target, "MAVSDK's Offboard plugin drives PX4's OFFBOARD")
    pytest.importorskip("mavsdk.asyncio")
    target.check_alive()
    target.release_link()  # MAVSDK listens on the port itself
    asyncio.run(asyncio.wait_for(_mavsdk_offboard(target), 280))
    target.check_alive()


def test_setpoint_response_is_the_emulated_one(target: Target, measured: Callable[[str], None]) -> None:
    """The step and ramp responses of every layout the companion uses, measured again on the real
    autopilot, are the emulator's ``autopilot`` response within the tolerance test_response_traces.py
    holds the stored traces to. The last test of the module: it leaves the vehicle in the air."""
    if not target.real:
        pytest.skip("the emulated response is checked against the stored real traces "
                    "(test_response_traces.py); measuring it at 1x as well would only add a minute")
    result = probe(target, land=False, alt_m=RESPONSE_PROBE_ALT_M)
    personality = personality_by_name(target.personality)
    failures = []
    for mask, trace in result["traces"].items():
        rms, worst = errors_mps(personality, int(mask, 16), trace)
        measured(f"{mask}: emulated against measured north velocity: rms {rms:.3f}, max {worst:.3f} m/s")
        if not (rms <= RMS_TOLERANCE_MPS and worst <= MAX_TOLERANCE_MPS):
            failures.append(f"{mask}: rms {rms:.3f}, max {worst:.3f} m/s")
    assert not failures, f"{target.name}: {failures}"
