"""What a ground-station operator does with a conformance target, step by step: arm where the
autopilot allows it, take off its way, land and wait for the auto-disarm.

Shared by the conformance battery and the response probe, so both fly every target the same way.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from autopilot_link import (
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_DO_SET_MODE,
    MAV_CMD_NAV_LAND,
    MAV_CMD_NAV_TAKEOFF,
    MAV_LANDED_STATE_IN_AIR,
    MAV_LANDED_STATE_ON_GROUND,
    MAV_RESULT_ACCEPTED,
    MSG_EXTENDED_SYS_STATE,
    MSG_GLOBAL_POSITION_INT,
    Link,
)
from autopilot_targets import Target

MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
PX4_POSCTL = 3 << 16
PX4_OFFBOARD = 6 << 16
PX4_AUTO_LOITER = (3 << 24) | (4 << 16)
COPTER_GUIDED = 4
COPTER_TAKEOFF_ALT_M = 3.0


def px4_mode(link: Link, main: int, sub: int = 0, every: Callable[[], None] | None = None) -> int:
    """DO_SET_MODE to PX4's (main, sub) mode; the result. ``every`` runs meanwhile (a setpoint stream)."""
    return link.command(MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub, every=every)


def ready_and_armed(target: Target, link: Link) -> None:
    """Arm in the mode the personality takes off from, retrying while the autopilot is not ready
    (EKF, pre-arm checks) for at most the target's ready time.

    PX4 without RC arms only in an autonomous mode, so the operator selects Hold (AUTO.LOITER) first;
    Copter takes off by command only in GUIDED, which it enters once it has a position estimate."""
    end = time.monotonic() + target.ready_timeout_s
    result = None
    while time.monotonic() < end:
        if target.personality == "ardupilot":
            mode_result = link.command(MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, COPTER_GUIDED)
        else:
            mode_result = px4_mode(link, 4, 3)
        if mode_result != MAV_RESULT_ACCEPTED:
            link.wait("HEARTBEAT", timeout_s=5)
            continue
        result = link.command(MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if result == MAV_RESULT_ACCEPTED:
            link.wait("HEARTBEAT", lambda m: m.base_mode & 128, timeout_s=10, what="an armed HEARTBEAT")
            return
        link.wait("HEARTBEAT", timeout_s=5)
    raise AssertionError(f"{target.name}: not armable within {target.ready_timeout_s:g} s "
                         f"(last result {result}, texts {link.texts[-5:]})")


def takeoff_alt_m(target: Target, link: Link) -> float:
    """The altitude the personality's take-off climbs to [m above home]."""
    if target.personality == "px4":
        value = link.param("MIS_TAKEOFF_ALT")
        assert value is not None, "PX4 has MIS_TAKEOFF_ALT"
        return value
    return COPTER_TAKEOFF_ALT_M


def take_off(target: Target, link: Link) -> float:
    """Arm and take off the personality's way; returns the take-off altitude [m above home]."""
    alt_m = takeoff_alt_m(target, link)
    link.set_interval(MSG_EXTENDED_SYS_STATE, 0.2)
    link.set_interval(MSG_GLOBAL_POSITION_INT, 0.1)
    ready_and_armed(target, link)
    # PX4: param7 NaN climbs to MIS_TAKEOFF_ALT (AUTO.TAKEOFF); Copter: param7 is metres above home.
    param7 = math.nan if target.personality == "px4" else alt_m
    result = link.command(MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, param7)
    assert result == MAV_RESULT_ACCEPTED, f"NAV_TAKEOFF: result {result}"
    link.wait("GLOBAL_POSITION_INT", lambda m: m.relative_alt > 800 * alt_m, timeout_s=60,
              what=f"a climb above 80 % of {alt_m:g} m")
    link.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == MAV_LANDED_STATE_IN_AIR, timeout_s=30,
              what="landed_state IN_AIR")
    return alt_m


def auto_disarm_delay_s(target: Target, link: Link) -> float:
    """How long after touchdown the autopilot disarms by itself, by its documentation."""
    if target.personality == "px4":
        value = link.param("COM_DISARM_LAND")
        assert value is not None, "PX4 has COM_DISARM_LAND"
        return value
    return 1.0  # Copter's LAND mode disarms once the land detector is sure (about 1 s)


LAND_CRAWL_ABOVE_M = 1.2
"""The descent rate is measured above this height: PX4's land crawl below about 1 m is not emulated."""


@dataclass
class Landing:
    """What a landing showed: touchdown seen [s after NAV_LAND], the auto-disarm seen [s after
    touchdown], and the median descent rate [m/s] while more than 0.5 m below where the descent
    began and more than 1.2 m above the ground (None: no such GLOBAL_POSITION_INT). Lower down PX4
    crawls (MPC_LAND_CRWL, 0.3 m/s below MPC_LAND_ALT3, 1 m), which the emulator does not model."""

    touchdown_s: float
    disarm_after_s: float
    descent_mps: float | None


def land_and_auto_disarm(link: Link) -> Landing:
    """NAV_LAND, then wait for touchdown and the disarm nobody asked for."""
    t0 = time.monotonic()
    assert link.command(MAV_CMD_NAV_LAND) == MAV_RESULT_ACCEPTED
    start_m = link.relative_alt_m()
    rates: list[float] = []

    def on_ground(msg: Any) -> bool:
        return bool(msg.landed_state == MAV_LANDED_STATE_ON_GROUND)

    end = t0 + 90.0
    while time.monotonic() < end:
        msg = link.poll(0.1)
        if msg is None:
            continue
        alt_m = msg.relative_alt / 1000 if msg.get_type() == "GLOBAL_POSITION_INT" else None
        if alt_m is not None and LAND_CRAWL_ABOVE_M < alt_m < start_m - 0.5:
            rates.append(msg.vz / 100.0)
        if msg.get_type() == "EXTENDED_SYS_STATE" and on_ground(msg):
            break
    else:
        raise AssertionError(f"{link.address}: no landed_state ON_GROUND within 90 s of NAV_LAND")
    t_ground = time.monotonic()
    t_disarm = link.wait_disarmed(timeout_s=30)
    return Landing(t_ground - t0, t_disarm - t_ground, statistics.median(rates) if rates else None)
