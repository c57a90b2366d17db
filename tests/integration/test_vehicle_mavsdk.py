"""The real MAVSDK client (mavsdk 4.x, native library) flies an emulated PX4 vehicle.

Starts ``fcs-sitl vehicles`` as a real process with two PX4 vehicles and
connects MAVSDK to the second one (sysid 2, API port base + 1), so the port
mapping of the multi-vehicle host is exercised too. Every await has a timeout;
the process is killed in a fixture whatever happens.
"""

from __future__ import annotations

import asyncio
import math
import subprocess
import sys
import time
from collections.abc import AsyncGenerator, Awaitable, Callable, Iterator
from typing import Any, TypeVar

import pytest

mavsdk_asyncio = pytest.importorskip("mavsdk.asyncio")

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import AccelerationNed, OffboardAsync, VelocityNedYaw  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync  # noqa: E402

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

BASE_PORT = 24540
T = TypeVar("T")


@pytest.fixture
def vehicles() -> Iterator[subprocess.Popen[str]]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl_harness.cli", "vehicles", "--count", "2", "--personality", "px4",
         "--base-port", str(BASE_PORT), "--gcs-port", "0", "--takeoff-alt", "5"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.terminate()
        try:
            proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate(timeout=10)


async def _first(gen: AsyncGenerator[T, None], predicate: Callable[[T], bool], timeout_s: float) -> T:
    """The first item of a telemetry stream that satisfies ``predicate``, within ``timeout_s``."""

    async def _scan() -> T:
        async for item in gen:
            if predicate(item):
                return item
        raise AssertionError("stream ended")

    try:
        return await asyncio.wait_for(_scan(), timeout_s)
    finally:
        await gen.aclose()


async def _within(aw: Awaitable[T], timeout_s: float = 15.0) -> T:
    return await asyncio.wait_for(aw, timeout_s)


async def _mean_velocity(tel: TelemetryAsync, duration_s: float) -> tuple[float, float, list[Any]]:
    """Mean north/east velocity over ``duration_s`` of telemetry, plus the samples."""
    samples: list[Any] = []
    gen = tel.subscribe_velocity_ned()
    end = time.monotonic() + duration_s

    async def _collect() -> None:
        async for v in gen:
            samples.append(v)
            if time.monotonic() >= end:
                return

    try:
        await asyncio.wait_for(_collect(), duration_s + 5.0)
    finally:
        await gen.aclose()
    assert samples, "no velocity telemetry"
    n = sum(s.north_m_s for s in samples) / len(samples)
    e = sum(s.east_m_s for s in samples) / len(samples)
    return n, e, samples


async def _fly(vehicle_proc: subprocess.Popen[str]) -> None:
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mavsdk:
        await _within(mavsdk.add_any_connection(f"udpin://127.0.0.1:{BASE_PORT + 1}"))
        system = await mavsdk.first_autopilot(timeout_s=15.0)
        assert system is not None, "no autopilot heartbeat"
        assert await system.get_system_id() == 2
        tel, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)

        health = await _first(
            tel.subscribe_health(),
            lambda h: h.is_global_position_ok and h.is_home_position_ok and h.is_armable, 15)
        assert health.is_gyrometer_calibration_ok and health.is_accelerometer_calibration_ok
        home = await _first(tel.subscribe_home(), lambda h: True, 10)
        assert math.isclose(home.latitude_deg, 47.397742, abs_tol=1e-4)

        await _within(action.set_takeoff_altitude(5.0))
        await _within(action.arm())
        await _first(tel.subscribe_armed(), bool, 5)
        await _within(action.takeoff())
        await _first(tel.subscribe_in_air(), bool, 10)
        pos = await _first(tel.subscribe_position(), lambda p: p.relative_altitude_m > 4.7, 20)
        assert pos.relative_altitude_m < 5.5

        # Offboard velocity, MAVSDK's way: one setpoint, then start (MAVSDK streams it on at 20 Hz);
        # PX4 takes OFFBOARD while the latest setpoint is younger than COM_OF_LOSS_T.
        await _within(offboard.set_velocity_ned(VelocityNedYaw(2.0, -1.0, 0.0, 0.0)))
        await _within(offboard.start())
        await _first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD, 5)
        await asyncio.sleep(0.5)
        n, e, _ = await _mean_velocity(tel, 2.0)
        assert n == pytest.approx(2.0, abs=0.1) and e == pytest.approx(-1.0, abs=0.1)

        # Offboard acceleration (type_mask 0x0C3F): east velocity ramps at 1 m/s^2, north held.
        await _within(offboard.set_acceleration_ned(AccelerationNed(0.0, 1.0, 0.0)))
        v0 = await _within(tel.velocity_ned())
        t0 = time.monotonic()
        await asyncio.sleep(2.0)
        v1 = await _within(tel.velocity_ned())
        dt = time.monotonic() - t0
        assert (v1.east_m_s - v0.east_m_s) / dt == pytest.approx(1.0, abs=0.3)
        assert v1.north_m_s == pytest.approx(2.0, abs=0.15)
        assert (await _within(tel.position())).relative_altitude_m == pytest.approx(5.0, abs=0.5)

        # Stop offboard (MAVSDK switches to Hold), land, disarm.
        await _within(offboard.stop())
        await _first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 5)
        await _within(action.land())
        await _first(tel.subscribe_in_air(), lambda in_air: not in_air, 30)
        await _within(action.disarm())
        await _first(tel.subscribe_armed(), lambda armed: not armed, 5)
    assert vehicle_proc.poll() is None, "vehicle process died"


def test_mavsdk_flies_px4_vehicle(vehicles: subprocess.Popen[str]) -> None:
    asyncio.run(asyncio.wait_for(_fly(vehicles), 100))
    vehicles.terminate()
    out, _ = vehicles.communicate(timeout=10)
    assert vehicles.returncode == 0, out
    assert "vehicle sysid=1 personality=px4 api=127.0.0.1:24540" in out
    assert "vehicle sysid=2 personality=px4 api=127.0.0.1:24541" in out
    assert "Traceback" not in out
