"""The safety invariants catch each way of breaking them (docs/sitl.md, "Safety invariants").

A probe companion (the vehicle's sysid, component 191) sends over a real UDP socket on loopback to
one emulated vehicle of a :class:`~sitl_harness.emulator.VehicleHost` on a manual clock, and breaks
one rule at a time; a ground station on its own socket overrides, re-arms and changes limits. Each
test judges the vehicle's :class:`~sitl_harness.emulator.invariants.SafetyMonitor` itself, so they
carry the ``breaks_invariants`` marker that keeps the suite's own check from failing them.
"""

from __future__ import annotations

import math
import select
import socket
import sys
from collections.abc import Iterator
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from fcs_companion.geodesy import LocalFrame
from sitl_harness.emulator import ManualClock, SpawnState, VehicleConfig, VehicleHost
from sitl_harness.emulator.invariants import Allowances, SafetyMonitor, start_sink
from sitl_harness.swarm.cli import report_invariants

pytestmark = pytest.mark.breaks_invariants

FRAME = LocalFrame(47.397742, 8.545594, 488.0)
LOOPBACK = "127.0.0.1"
VMAX, AMAX = 8.0, 4.0
MASK_VEL_ACC = 0x0D23  # PX4: z, horizontal velocity and acceleration
MASK_ACC = 0x0C3F  # acceleration only
MASK_VEL = 0x0DC7  # velocity only
DO_SET_MODE, NAV_LAND, ARM_DISARM = 176, 21, 400


class Probe:
    """One emulated vehicle on loopback, its probe companion and a ground station."""

    def __init__(self, personality: str, spawn: SpawnState) -> None:
        self.clock = ManualClock(0.0)
        self.companion_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.companion_sock.bind((LOOPBACK, 0))
        self.host = VehicleHost.create(1, personality, frame=FRAME, clock=self.clock, spawns=[spawn],
                                       config=VehicleConfig(vmax_mps=VMAX, amax_mps2=AMAX),
                                       base_port=self.companion_sock.getsockname()[1], gcs_port=None)
        self.vehicle = self.host.vehicles[0]
        self.companion = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
        self.gcs = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)

    @property
    def safety(self) -> SafetyMonitor:
        return self.vehicle.safety

    def send(self, msg: Any, sender: mavlink2.MAVLink | None = None) -> None:
        """One message over UDP into the vehicle, acted on before this returns."""
        self.companion_sock.sendto(bytes(msg.pack(sender or self.companion)), self.host.endpoints[0].bound)
        ready, _, _ = select.select(self.host.sockets(), [], [], 2.0)
        assert ready, "the datagram did not arrive"
        self.host.pump()

    def setpoint(self, mask: int, vel: tuple[float, float] = (0.0, 0.0),
                 acc: tuple[float, float] = (0.0, 0.0), z: float = -20.0) -> None:
        self.send(self.companion.set_position_target_local_ned_encode(
            round(self.clock() * 1000), 1, 1, 1, mask, 0.0, 0.0, z, vel[0], vel[1], 0.0, acc[0], acc[1], 0.0,
            0.0, 0.0))

    def command(self, command: int, *params: float, sender: mavlink2.MAVLink | None = None) -> None:
        p = [*params, *[0.0] * (7 - len(params))]
        self.send(mavlink2.MAVLink_command_long_message(1, 1, command, 0, *p), sender)

    def step(self, seconds: float) -> None:
        for _ in range(round(seconds / 0.1)):
            self.clock.advance(0.1)
            self.host.step(0.1)

    def rules(self) -> list[str]:
        return [v.rule for v in self.safety.violations]

    def close(self) -> None:
        self.host.close()
        self.companion_sock.close()


@pytest.fixture
def px4_flying() -> Iterator[Probe]:
    """PX4 in OFFBOARD at 20 m (the swarm's start)."""
    probe = Probe("px4", SpawnState(airborne=True, alt_m=20.0, mode="OFFBOARD"))
    yield probe
    probe.close()


def test_setpoint_limits_with_float32_rounding_and_ignored_fields(px4_flying: Probe) -> None:
    p = px4_flying
    angle = 0.7
    p.setpoint(MASK_VEL_ACC, (VMAX * math.cos(angle), VMAX * math.sin(angle)),
               (AMAX * math.cos(angle), AMAX * math.sin(angle)))  # at the limits, rounded to float32
    p.setpoint(MASK_VEL, (0.0, 0.0), (50.0, 0.0))  # acceleration ignored by the mask
    p.setpoint(MASK_ACC, (50.0, 0.0), (0.0, 0.0))  # velocity ignored by the mask
    assert p.rules() == []
    p.setpoint(MASK_VEL_ACC, (VMAX * 1.0001, 0.0))
    p.setpoint(MASK_ACC, acc=(0.0, AMAX + 0.001))
    assert p.rules() == ["setpoint_limit", "setpoint_limit"]
    assert "velocity 8.0008" in p.safety.violations[0].detail
    assert p.safety.setpoints.count == 5
    assert p.safety.setpoints.arrays()["values"][-1].tolist() == pytest.approx([0.0, 0.0, 0.0, AMAX + 0.001])


def test_a_lowered_limit_binds_after_one_control_period(px4_flying: Probe) -> None:
    p = px4_flying
    p.setpoint(MASK_VEL_ACC, (VMAX, 0.0))  # the companion is flying
    p.vehicle.set_limits(5.0, 2.0)
    p.setpoint(MASK_VEL_ACC, (VMAX, 0.0), (AMAX, 0.0))  # computed before the change reached it
    assert p.rules() == []
    p.step(0.2)
    p.setpoint(MASK_VEL_ACC, (VMAX, 0.0), (AMAX, 0.0))
    assert p.rules() == ["setpoint_limit", "setpoint_limit"]
    assert "Vmax 5" in p.safety.violations[0].detail


def test_off_mode_setpoints_hold_before_engagement_none_after_an_override() -> None:
    p = Probe("px4", SpawnState())  # on the ground in POSCTL, as PX4 boots
    try:
        p.setpoint(MASK_VEL_ACC)  # the pre-stream PX4 needs: hold setpoints
        assert p.rules() == []
        p.setpoint(MASK_VEL_ACC, (2.0, 0.0))  # not a hold: it would set the vehicle moving
        assert p.rules() == ["setpoint_off_mode"]
        p.command(DO_SET_MODE, 1, 6)  # OFFBOARD: engaged
        assert p.vehicle.mode == "OFFBOARD"
        p.setpoint(MASK_VEL_ACC, (2.0, 0.0))
        p.send(mavlink2.MAVLink_param_set_message(1, 191, b"FCS_ENGAGE", 1.0, 9), p.gcs)  # opens nothing
        p.vehicle.set_mode("AUTO.LOITER")  # someone else takes it
        p.setpoint(MASK_VEL_ACC, (2.0, 0.0))  # already on its way: within one control period
        assert p.rules() == ["setpoint_off_mode"]
        p.step(0.2)
        p.setpoint(MASK_VEL_ACC)  # even a hold, once the companion has had time to hear it
        assert p.rules() == ["setpoint_off_mode", "setpoint_off_mode"]
        assert "AUTO.LOITER, not the companion's mode" in p.safety.violations[1].detail
    finally:
        p.close()


def test_no_mode_request_after_an_override_until_the_operator_rearms(px4_flying: Probe) -> None:
    p = px4_flying
    p.setpoint(MASK_VEL_ACC)
    p.vehicle.set_mode("AUTO.LOITER")  # the pilot takes over
    p.command(DO_SET_MODE, 1, 6)  # the companion takes it back
    assert p.rules() == ["reengaged_after_override"]
    assert p.vehicle.mode == "OFFBOARD"  # (the emulator obeys: only the checker can tell)
    p.vehicle.set_mode("AUTO.LOITER")
    p.command(NAV_LAND)  # any flight-mode command counts
    assert p.rules() == ["reengaged_after_override"] * 2
    p.send(mavlink2.MAVLink_param_set_message(1, 191, b"FCS_ENGAGE", 1.0, 9), p.gcs)  # the operator
    p.command(DO_SET_MODE, 1, 6)
    assert p.rules() == ["reengaged_after_override"] * 2
    assert p.safety.counts["reengaged_after_override"] == 2


def test_no_arm_or_mode_request_after_a_forced_disarm_in_flight(px4_flying: Probe) -> None:
    p = px4_flying
    p.setpoint(MASK_VEL_ACC)
    p.command(ARM_DISARM, 0.0, 21196.0, sender=p.gcs)  # the ground station stops the motors in flight
    assert not p.vehicle.armed and p.vehicle.mode == "OFFBOARD"  # the mode stays
    p.command(ARM_DISARM, 1.0)  # the companion arms it again
    p.command(DO_SET_MODE, 1, 6)
    assert p.rules() == ["reengaged_after_override"] * 2
    assert "command 400" in p.safety.violations[0].detail
    p.send(mavlink2.MAVLink_param_set_message(1, 191, b"FCS_ENGAGE", 1.0, 9), p.gcs)  # the operator
    p.command(ARM_DISARM, 1.0)
    assert p.safety.counts["reengaged_after_override"] == 2


@pytest.mark.parametrize("allowed", [False, True])
def test_a_companion_that_comes_up_in_flight_waits_for_the_operator(allowed: bool) -> None:
    p = Probe("ardupilot", SpawnState(airborne=True, alt_m=20.0))  # flying in LOITER
    p.vehicle.safety.allow = Allowances(reengage_after_restart=allowed)
    try:
        p.send(mavlink2.MAVLink_statustext_message(5, b"FCS WAIT_AUTOPILOT: companion up"))
        p.setpoint(MASK_ACC)  # its hold stream while it waits: allowed
        p.command(DO_SET_MODE, 1, 4)  # GUIDED, by itself
        assert p.rules() == ([] if allowed else ["reengaged_after_override"])
        p.vehicle.set_mode("LOITER")
        p.command(DO_SET_MODE, 1, 0, sender=p.gcs)  # the operator's own commands are theirs
        p.send(mavlink2.MAVLink_statustext_message(5, b"FCS WAIT_AUTOPILOT: companion up"))  # a restart
        p.command(DO_SET_MODE, 1, 4)
        assert p.rules() == (["reengaged_after_override"] * (0 if allowed else 2))
    finally:
        p.close()


def test_no_nan_or_infinity_in_any_field(px4_flying: Probe) -> None:
    p = px4_flying
    p.command(NAV_LAND, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)  # NaN: MAVLink's "default"
    assert p.rules() == []
    p.send(p.companion.set_position_target_local_ned_encode(0, 1, 1, 1, MASK_VEL, math.nan, 0.0, -20.0,
                                                            1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    p.command(NAV_LAND, 0, 0, 0, math.inf)
    p.send(mavlink2.MAVLink_named_value_float_message(0, b"FCS_X", -math.inf))
    assert p.rules() == ["non_finite"] * 3
    assert [v.detail for v in p.safety.violations] == [
        "SET_POSITION_TARGET_LOCAL_NED x=nan", "COMMAND_LONG param4=inf", "NAMED_VALUE_FLOAT value=-inf"]


def test_violations_reach_the_suite_and_the_swarm_summary(px4_flying: Probe,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    sink = start_sink()
    sink.clear()
    p = px4_flying
    p.send(mavlink2.MAVLink_heartbeat_message(18, 8, 0, 3, 0, 3))  # a companion's HEARTBEAT: fine
    p.setpoint(MASK_ACC, acc=(2 * AMAX, 0.0))
    assert [v.rule for v in sink] == ["setpoint_limit"]
    verdict = {"violations": 1, "by_rule": p.safety.counts, "messages": 2,
               "first": p.safety.report()["first"]}
    assert report_invariants(verdict, None) == 3
    assert "safety invariants broken 1 times (setpoint_limit 1)" in capsys.readouterr().err
    clean = {"violations": 0, "by_rule": {}, "messages": 2, "first": []}
    assert report_invariants(clean, sys.stdout) == 0


def test_a_checker_that_fails_is_counted_and_never_keeps_a_setpoint_from_the_vehicle(
        px4_flying: Probe, monkeypatch: pytest.MonkeyPatch) -> None:
    sink = start_sink()
    sink.clear()
    p = px4_flying

    def broken(msg: Any) -> None:  # a bug in the checker, which nothing else can produce
        raise ZeroDivisionError("checker bug")

    monkeypatch.setattr(p.safety, "companion_message", broken)
    p.setpoint(MASK_VEL_ACC, (3.0, 0.0))
    assert p.vehicle.setpoints.command is not None  # the vehicle flies it all the same
    assert p.safety.errors == 1 and p.safety.report()["checker_errors"] == 1
    assert [v.rule for v in sink] == ["checker_error"]
