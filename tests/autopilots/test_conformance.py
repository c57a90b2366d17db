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
    MAV_CMD_NAV_LAND,
    MAV_CMD_NAV_TAKEOFF,
    MAV_CMD_REQUEST_MESSAGE,
    MAV_LANDED_STATE_IN_AIR,
    MAV_LANDED_STATE_ON_GROUND,
    MAV_RESULT_ACCEPTED,
    MSG_EXTENDED_SYS_STATE,
    MSG_GLOBAL_POSITION_INT,
    MSG_HEARTBEAT,
    MSG_HOME_POSITION,
    Link,
    LinkTimeoutError,
)
from autopilot_targets import ARDUCOPTER_HOME, PX4_TAKEOFF_ALT_M, Target
from pymavlink import mavutil

from sitl_harness.emulator import personality_by_name

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]

T = TypeVar("T")

MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
PX4_POSCTL = 3 << 16
PX4_OFFBOARD = 6 << 16
PX4_AUTO_LOITER = (3 << 24) | (4 << 16)
COPTER_GUIDED = 4
COPTER_TAKEOFF_ALT_M = 3.0
VEL_ONLY = 0x0DC7
#: The home each target is started with (PX4 SIH's built-in home is the emulator's default).
HOMES = {"px4": (47.397742, 8.545594), "ardupilot": tuple(float(x) for x in ARDUCOPTER_HOME.split(",")[:2])}
#: Slack for a fact seen over the link against the autopilot's own timer: message periods and load.
SLACK_S = 3.0


def _px4_only(target: Target, why: str) -> None:
    if target.personality != "px4":
        pytest.skip(f"ArduCopter has no OFFBOARD mode: {why}")


# ---------------------------------------------------------------------- steps shared by the tests
def _ready_and_armed(target: Target, link: Link) -> None:
    """Arm, in the mode the personality takes off from, retrying while the autopilot is not ready
    (EKF, pre-arm checks) for at most the target's ready time."""
    end = time.monotonic() + target.ready_timeout_s
    result = None
    while time.monotonic() < end:
        # Copter takes off by command only in GUIDED, which it enters once it has a position estimate.
        if target.personality == "ardupilot" and link.command(
                MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, COPTER_GUIDED) != MAV_RESULT_ACCEPTED:
            link.wait("HEARTBEAT", timeout_s=5)
            continue
        result = link.command(MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if result == MAV_RESULT_ACCEPTED:
            link.wait("HEARTBEAT", lambda m: m.base_mode & 128, timeout_s=10, what="an armed HEARTBEAT")
            return
        link.wait("HEARTBEAT", timeout_s=5)
    raise AssertionError(f"{target.name}: not armable within {target.ready_timeout_s:g} s "
                         f"(last result {result}, texts {link.texts[-5:]})")


def _takeoff_alt_m(target: Target, link: Link) -> float:
    if target.personality == "px4":
        value = link.param("MIS_TAKEOFF_ALT")
        assert value is not None, "PX4 has MIS_TAKEOFF_ALT"
        return value
    return COPTER_TAKEOFF_ALT_M


def _take_off(target: Target, link: Link) -> float:
    """Arm and take off the personality's way; returns the take-off altitude [m above home]."""
    alt_m = _takeoff_alt_m(target, link)
    link.set_interval(MSG_EXTENDED_SYS_STATE, 0.2)
    link.set_interval(MSG_GLOBAL_POSITION_INT, 0.1)
    _ready_and_armed(target, link)
    # PX4: param7 NaN climbs to MIS_TAKEOFF_ALT (AUTO.TAKEOFF); Copter: param7 is metres above home.
    param7 = math.nan if target.personality == "px4" else alt_m
    result = link.command(MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, param7)
    assert result == MAV_RESULT_ACCEPTED, f"NAV_TAKEOFF: result {result}"
    link.wait("GLOBAL_POSITION_INT", lambda m: m.relative_alt > 800 * alt_m, timeout_s=60,
              what=f"a climb above 80 % of {alt_m:g} m")
    link.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == MAV_LANDED_STATE_IN_AIR, timeout_s=30,
              what="landed_state IN_AIR")
    return alt_m


def _auto_disarm_delay_s(target: Target, link: Link) -> float:
    """How long after touchdown the autopilot disarms by itself, by its documentation."""
    if target.personality == "px4":
        value = link.param("COM_DISARM_LAND")
        assert value is not None, "PX4 has COM_DISARM_LAND"
        return value
    return 1.0  # Copter's LAND mode disarms once the land detector is sure (about 1 s)


def _land_and_auto_disarm(target: Target, link: Link) -> tuple[float, float]:
    """NAV_LAND, then wait for touchdown and the disarm nobody asked for: (touchdown seen [s since
    the command], disarm seen after touchdown [s])."""
    t0 = time.monotonic()
    assert link.command(MAV_CMD_NAV_LAND) == MAV_RESULT_ACCEPTED
    link.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == MAV_LANDED_STATE_ON_GROUND, timeout_s=90,
              what="landed_state ON_GROUND")
    t_ground = time.monotonic()
    t_disarm = link.wait_disarmed(timeout_s=30)
    return t_ground - t0, t_disarm - t_ground


# ---------------------------------------------------------------------- the battery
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


def test_takeoff_land_auto_disarm(target: Target, measured: Callable[[str], None]) -> None:
    link = target.link
    link.set_interval(MSG_HEARTBEAT, 0.1)  # finer timing where the autopilot allows it
    t0 = time.monotonic()
    alt_m = _take_off(target, link)
    took_off_s = time.monotonic() - t0
    delay_s = _auto_disarm_delay_s(target, link)
    landed_s, disarm_after_s = _land_and_auto_disarm(target, link)
    measured(f"armed and climbed to {alt_m:g} m in {took_off_s:.1f} s, landed in {landed_s:.1f} s, "
             f"auto-disarm seen {disarm_after_s:.2f} s after ON_GROUND (delay {delay_s:g} s)")
    assert disarm_after_s <= delay_s + SLACK_S, f"auto-disarm {disarm_after_s:.2f} s after touchdown"


def test_a_setpoint_in_guided_ends_copters_take_off(target: Target, measured: Callable[[str], None]) -> None:
    """What the companion must not do while an operator's GUIDED take-off climbs: a single velocity
    setpoint ends the take-off where the vehicle is (so the companion sends none before IN_AIR)."""
    if target.personality != "ardupilot":
        pytest.skip("PX4 takes off in AUTO.TAKEOFF, which takes no setpoint")
    link = target.link
    link.set_interval(MSG_EXTENDED_SYS_STATE, 0.2)
    link.set_interval(MSG_GLOBAL_POSITION_INT, 0.1)
    _ready_and_armed(target, link)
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
    _land_and_auto_disarm(target, link)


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
    _take_off(target, link)
    link.wait_custom_mode(lambda m: m == PX4_AUTO_LOITER, timeout_s=30, what="AUTO.LOITER after take-off")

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
    _land_and_auto_disarm(target, link)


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
