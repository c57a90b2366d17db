"""The setpoint stream: what is taken, what is refused, and the timing of the pre-stream and the loss
failsafe, on :class:`~sitl_harness.emulator.setpoints.SetpointStream` itself."""

from __future__ import annotations

from typing import Any

from sitl_harness.emulator import SpawnState
from sitl_harness.emulator.personalities import HorizontalSetpoint, VerticalSetpoint

DT = 0.1


def test_a_taken_setpoint_becomes_the_command_and_is_counted(flight: Any) -> None:
    f = flight("px4", spawn=SpawnState(alt_m=10.0, airborne=True))
    f.setpoint(0x0DC7, vel=(1.5, -0.5, 0.25), boot_ms=1234)
    cmd = f.setpoints.command
    assert cmd is not None and cmd.horizontal is HorizontalSetpoint.VELOCITY
    assert cmd.vertical is VerticalSetpoint.VELOCITY and cmd.vel_ne_mps == (1.5, -0.5) and cmd.vz_mps == 0.25
    assert f.setpoints.last_boot_ms == 1234
    assert (f.stats.setpoints, f.stats.rejected_setpoints) == (1, 0)


def test_refused_setpoints_keep_the_last_command_but_stamp_the_time(flight: Any) -> None:
    f = flight("px4", spawn=SpawnState(alt_m=10.0, airborne=True))
    f.setpoint(0x0DC7, vel=(1.0, 0.0, 0.0), boot_ms=1)
    taken = f.setpoints.command
    f.setpoint(0x0E3F, acc=(1.0, 0.0, 0.0), boot_ms=2)  # force bit: refused
    f.setpoint(0x0DC7, vel=(float("nan"), 0.0, 0.0), boot_ms=3)
    assert f.setpoints.command is taken and f.setpoints.last_boot_ms == 3
    assert (f.stats.setpoints, f.stats.rejected_setpoints) == (3, 2)


def test_copter_takes_setpoints_only_in_guided(flight: Any) -> None:
    f = flight("ardupilot", spawn=SpawnState(alt_m=10.0, airborne=True))  # LOITER
    f.setpoint(0x0C3F, acc=(1.0, 0.0, 0.0))
    assert f.setpoints.command is None and f.stats.rejected_setpoints == 1
    f.modes.enter("GUIDED")
    f.setpoint(0x0C3F, acc=(1.0, 0.0, 0.0))
    assert f.setpoints.command is not None and f.stats.rejected_setpoints == 1


def test_a_setpoint_is_fresh_for_the_loss_timeout(flight: Any) -> None:
    f = flight("px4")
    assert not f.setpoints.fresh()  # none yet
    f.setpoint(0x0DC7)
    assert f.setpoints.fresh()  # one is enough
    f.clock.advance(1.0)
    assert f.setpoints.fresh()  # COM_OF_LOSS_T = 1 s: still fresh
    f.clock.advance(0.01)
    assert not f.setpoints.fresh()
    f.setpoint(0x0DC7)
    assert f.setpoints.fresh()


def test_loss_is_due_after_the_timeout_from_the_last_setpoint_or_the_restart(flight: Any) -> None:
    f = flight("px4", spawn=SpawnState(alt_m=10.0, airborne=True))
    f.setpoint(0x0DC7)
    t0 = f.clock()
    assert not f.setpoints.loss_due(t0 + 1.0) and f.setpoints.loss_due(t0 + 1.001)
    f.clock.advance(0.5)
    f.setpoints.restart(keep_command=True)  # entry into OFFBOARD restarts the timer
    assert f.setpoints.command is not None
    assert not f.setpoints.loss_due(t0 + 1.5) and f.setpoints.loss_due(t0 + 1.501)
    f.setpoints.loss_fired = True
    assert not f.setpoints.loss_due(t0 + 10.0)  # once
    f.setpoints.restart(keep_command=False)
    assert f.setpoints.command is None and not f.setpoints.loss_fired


def test_copter_position_targets_never_time_out_and_nothing_held_needs_no_failsafe(flight: Any) -> None:
    f = flight("ardupilot", spawn=SpawnState(alt_m=10.0, airborne=True, mode="GUIDED"))
    assert not f.setpoints.loss_due(f.clock() + 100.0)  # no command: GUIDED already holds
    f.setpoint(0x0DF8, pos=(5.0, 0.0, -10.0))
    assert f.setpoints.command is not None and not f.setpoints.command.times_out
    assert not f.setpoints.loss_due(f.clock() + 100.0)
    f.setpoint(0x0DC7, vel=(1.0, 0.0, 0.0))
    assert f.setpoints.loss_due(f.clock() + f.params["GUID_TIMEOUT"] + 0.01)
