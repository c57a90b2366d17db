"""A plain pymavlink ground-station script flies emulated ArduPilot and PX4 vehicles.

Real ``fcs-sitl vehicles`` processes over loopback UDP: ArduPilot Copter in
GUIDED (SET_MODE, arming, takeoff, velocity-only 0x0DC7 and accel-only 0x0C3F
targets, the GUID_TIMEOUT brake, landing) and PX4 OFFBOARD (taken while the
latest setpoint is younger than COM_OF_LOSS_T, the fallback to POSCTL); and
ArduPilot's own ports (``--ports ardupilot``: serial0 on TCP, UDP to the ground station).
"""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"

import math
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from pymavlink import mavutil

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

ARDUPILOT_PORT = 24560
PX4_PORT = 24570
VEL_ONLY = 0x0DC7
ACCEL_ONLY = 0x0C3F
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_NAV_LAND = 21
PX4_OFFBOARD = 6 << 16
PX4_POSCTL = 3 << 16
MAV_CMD_SET_MESSAGE_INTERVAL = 511
PX4_LOITER = (3 << 24) | (4 << 16)


def _start(personality: str, port: int) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "sitl_harness.cli", "vehicles", "--count", "1", "--personality", personality,
         "--base-port", str(port), "--gcs-port", "0", "--takeoff-alt", "5", "--seed", "3"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _stop(proc: subprocess.Popen[str]) -> str:
    if proc.poll() is None:
        proc.terminate()
    try:
        out, _ = proc.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate(timeout=10)
    return out


class Gcs:
    """A minimal ground station on pymavlink, every wait bounded."""

    def __init__(self, port: int, conn: str = "udpin") -> None:
        self.conn: Any = mavutil.mavlink_connection(f"{conn}:127.0.0.1:{port}", source_system=245,
                                                    source_component=190)
        self.last: dict[str, Any] = {}
        self.texts: list[tuple[float, str]] = []
        hb = self.wait("HEARTBEAT", lambda m: m.get_srcComponent() == 1, timeout_s=15)
        self.sysid = hb.get_srcSystem()

    def close(self) -> None:
        self.conn.close()

    def _note(self, msg: Any) -> None:
        self.last[msg.get_type()] = msg
        if msg.get_type() == "STATUSTEXT":
            self.texts.append((time.monotonic(), msg.text))

    def poll(self, timeout_s: float) -> Any:
        msg = self.conn.recv_match(blocking=True, timeout=max(timeout_s, 0.0))
        if msg is not None:
            self._note(msg)
        return msg

    def wait(self, msg_type: str, pred: Callable[[Any], bool] = lambda m: True, timeout_s: float = 10.0,
             every: Callable[[], None] | None = None) -> Any:
        """Wait for a ``msg_type`` message satisfying ``pred``; ``every`` runs at 10 Hz meanwhile."""
        end = time.monotonic() + timeout_s
        next_call = time.monotonic()
        while (now := time.monotonic()) < end:
            if every is not None and now >= next_call:
                every()
                next_call += 0.1
            wait_s = min(end, next_call if every is not None else end) - now
            msg = self.poll(min(wait_s, 0.1))
            if msg is not None and msg.get_type() == msg_type and pred(msg):
                return msg
        raise AssertionError(f"no {msg_type} matching within {timeout_s} s")

    def stream(self, duration_s: float, send: Callable[[], None]) -> float:
        """Call ``send`` at 10 Hz for ``duration_s`` while reading everything that arrives.

        Returns the monotonic time of the last call (the last setpoint actually sent).
        """
        end = time.monotonic() + duration_s
        next_call = time.monotonic()
        last = next_call
        while (now := time.monotonic()) < end:
            if now >= next_call:
                send()
                last = time.monotonic()
                next_call += 0.1
            self.poll(min(next_call, end) - time.monotonic())
        return last

    def command(self, command: int, *params: float, every: Callable[[], None] | None = None) -> int:
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(self.sysid, 1, command, 0, *p)
        ack = self.wait("COMMAND_ACK", lambda m: m.command == command, timeout_s=5, every=every)
        return int(ack.result)

    def setpoint(self, type_mask: int, *, vel: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 acc: tuple[float, float, float] = (0.0, 0.0, 0.0), z: float = 0.0) -> None:
        self.conn.mav.set_position_target_local_ned_send(0, self.sysid, 1, 1, type_mask, 0.0, 0.0, z,
                                                         *vel, *acc, 0.0, 0.0)

    def gpi(self, timeout_s: float = 3.0) -> Any:
        return self.wait("GLOBAL_POSITION_INT", timeout_s=timeout_s)

    def arm_and_take_off(self, takeoff_alt_param7: float) -> None:
        # A ground station asks for positions: ArduCopter streams them only once asked for.
        assert self.command(MAV_CMD_SET_MESSAGE_INTERVAL, 33, 100_000) == 0
        assert self.command(MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        self.wait("HEARTBEAT", lambda m: m.base_mode & 128, timeout_s=3)
        assert self.command(MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, takeoff_alt_param7) == 0
        self.wait("GLOBAL_POSITION_INT", lambda m: m.relative_alt > 4800, timeout_s=20)
        self.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == 2, timeout_s=3)


def _flying(personality: str, port: int) -> Iterator[Gcs]:
    """A ``fcs-sitl vehicles`` process and a ground station on it; stopped cleanly afterwards."""
    proc = _start(personality, port)
    gcs = None
    try:
        gcs = Gcs(port)
        yield gcs
    finally:
        if gcs is not None:
            gcs.close()
        out = _stop(proc)
        assert "Traceback" not in out, out


@pytest.fixture
def ardupilot() -> Iterator[Gcs]:
    yield from _flying("ardupilot", ARDUPILOT_PORT)


@pytest.fixture
def px4() -> Iterator[Gcs]:
    yield from _flying("px4", PX4_PORT)


def test_ardupilot_ports_serial0_over_tcp_and_the_gcs_output() -> None:
    """``--ports ardupilot``: vehicle k serves serial0 on TCP SERIAL0+10k (flown here over TCP:
    GUIDED, arm, take-off) and sends to UDP GCS+10k."""
    serial0, gcs_port = 24760, 24650
    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl_harness.cli", "vehicles", "--count", "2", "--personality", "ardupilot",
         "--ports", "ardupilot", "--serial0-port", str(serial0), "--gcs-port", str(gcs_port),
         "--takeoff-alt", "5"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    ground, gcs = None, None
    try:
        ground = mavutil.mavlink_connection(f"udpin:127.0.0.1:{gcs_port + 10}")
        assert ground.wait_heartbeat(timeout=15).get_srcSystem() == 2
        gcs = Gcs(serial0 + 10, conn="tcp")
        assert gcs.sysid == 2
        gcs.conn.mav.set_mode_send(gcs.sysid, 1, 4)
        assert gcs.wait("COMMAND_ACK", lambda m: m.command == 11).result == 0
        gcs.arm_and_take_off(5.0)
    finally:
        for link in (gcs, ground):
            if link is not None:
                link.close()
        out = _stop(proc)
    assert "Traceback" not in out, out
    for k in range(2):
        assert (f"vehicle sysid={k + 1} personality=ardupilot api=- gcs=127.0.0.1:{gcs_port + 10 * k} "
                f"serial0=tcp:127.0.0.1:{serial0 + 10 * k} ") in out, out


def test_ardupilot_guided_flight(ardupilot: Gcs) -> None:
    gcs = ardupilot
    hb = gcs.last["HEARTBEAT"]
    assert hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.type == 2

    # GUIDED through the SET_MODE message (Copter acks it as command 11), as pymavlink's set_mode does.
    gcs.conn.mav.set_mode_send(gcs.sysid, 1, 4)
    assert gcs.wait("COMMAND_ACK", lambda m: m.command == 11).result == 0
    gcs.wait("HEARTBEAT", lambda m: m.custom_mode == 4)
    assert gcs.conn.flightmode == "GUIDED"

    gcs.conn.mav.param_request_read_send(gcs.sysid, 1, b"GUID_TIMEOUT", -1)
    assert gcs.wait("PARAM_VALUE", lambda m: m.param_id == "GUID_TIMEOUT").param_value == 3.0

    gcs.arm_and_take_off(5.0)

    # Velocity-only targets (0x0DC7): the vehicle flies 2 m/s north, 1 m/s east.
    gcs.stream(2.0, lambda: gcs.setpoint(VEL_ONLY, vel=(2.0, 1.0, 0.0)))
    m = gcs.gpi()
    assert m.vx == pytest.approx(200, abs=5) and m.vy == pytest.approx(100, abs=5)

    # Accel-only targets (0x0C3F): east velocity ramps at 1 m/s^2, altitude held by the autopilot.
    before = gcs.gpi()
    t0 = time.monotonic()
    last_sent = gcs.stream(2.0, lambda: gcs.setpoint(ACCEL_ONLY, acc=(0.0, 1.0, 0.0)))
    after = gcs.gpi()
    ramp = (after.vy - before.vy) / 100.0 / (time.monotonic() - t0)
    assert ramp == pytest.approx(1.0, abs=0.3)
    assert after.vx == pytest.approx(200, abs=10)
    assert after.relative_alt == pytest.approx(5000, abs=300)

    # No more targets: the last one is flown until GUID_TIMEOUT (3 s), then the vehicle brakes.
    mid = gcs.wait("GLOBAL_POSITION_INT", lambda m: time.monotonic() - last_sent > 2.0, timeout_s=4)
    assert math.hypot(mid.vx, mid.vy) > 300  # still accelerating east, not braking yet
    gcs.wait("STATUSTEXT", lambda m: "Setpoint loss" in m.text, timeout_s=5)
    waited = gcs.texts[-1][0] - last_sent
    assert 2.8 < waited < 3.8, waited
    gcs.wait("GLOBAL_POSITION_INT", lambda m: math.hypot(m.vx, m.vy) < 10, timeout_s=5)
    assert gcs.last["HEARTBEAT"].custom_mode == 4  # Copter stays in GUIDED

    # Land (LAND = 9 through DO_SET_MODE), touch down, auto-disarm.
    assert gcs.command(MAV_CMD_DO_SET_MODE, 1, 9) == 0
    gcs.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == 1, timeout_s=15)
    gcs.wait("HEARTBEAT", lambda m: not m.base_mode & 128, timeout_s=5)


def test_px4_offboard_by_setpoint_recency_and_loss_failsafe(px4: Gcs) -> None:
    gcs = px4
    hb = gcs.last["HEARTBEAT"]
    assert hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4
    assert hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    gcs.arm_and_take_off(math.nan)  # NaN: MIS_TAKEOFF_ALT
    gcs.wait("HEARTBEAT", lambda m: m.custom_mode == PX4_LOITER, timeout_s=3)

    def hold_here() -> None:
        gcs.setpoint(VEL_ONLY, vel=(0.0, 0.0, 0.0))

    # No setpoint yet: OFFBOARD is refused for now.
    assert gcs.command(MAV_CMD_DO_SET_MODE, 129, 6) == 1  # MAV_RESULT_TEMPORARILY_REJECTED
    # One setpoint, then more than COM_OF_LOSS_T without: refused again.
    hold_here()
    gcs.stream(1.3, lambda: None)
    assert gcs.command(MAV_CMD_DO_SET_MODE, 1, 6) == 1
    # One fresh setpoint is enough (MAVSDK's "set one setpoint, then start").
    hold_here()
    assert gcs.command(MAV_CMD_DO_SET_MODE, 1, 6, every=hold_here) == 0
    gcs.wait("HEARTBEAT", lambda m: m.custom_mode == PX4_OFFBOARD, timeout_s=3, every=hold_here)

    # Velocity + feed-forward is followed in OFFBOARD.
    last_sent = gcs.stream(1.5, lambda: gcs.setpoint(0x0C07, vel=(1.5, 0.0, 0.0), acc=(0.0, 0.0, 0.0)))
    assert gcs.gpi().vx == pytest.approx(150, abs=5)

    # Stop streaming: after COM_OF_LOSS_T = 1 s the vehicle falls back to POSCTL, brakes and (no RC) sinks.
    gcs.wait("HEARTBEAT", lambda m: m.custom_mode == PX4_POSCTL, timeout_s=4)
    waited = time.monotonic() - last_sent
    assert 0.9 < waited < 1.7, waited
    gcs.wait("GLOBAL_POSITION_INT", lambda m: math.hypot(m.vx, m.vy) < 10, timeout_s=5)

    assert gcs.command(MAV_CMD_NAV_LAND) == 0
    gcs.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == 1, timeout_s=15)
