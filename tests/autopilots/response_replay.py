"""The emulator flown through a measured response trace, and how far it lands from the real vehicle.

A trace of ``response_probe.py`` holds the command each 0.1 s and the real vehicle's velocity. The
replay gives the same commands, as SET_POSITION_TARGET_LOCAL_NED through the byte seam, to one
:class:`~sitl_harness.emulator.EmulatedVehicle` on a manual clock at the trace's rate, spawned in the
external mode at the trace's first velocity, and returns the emulated velocity at the trace's times.

``python tests/autopilots/response_replay.py tests/data/autopilot_responses.json`` fits each
personality's velocity loop to the stored traces and prints it with the errors it leaves.
"""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from fcs_companion.clock import ManualClock
from fcs_companion.geodesy import LocalFrame
from sitl_harness.emulator import EmulatedVehicle, SpawnState, VehicleConfig, personality_by_name
from sitl_harness.emulator.personalities import Personality
from sitl_harness.emulator.response import VelocityLoop

DATA = Path(__file__).resolve().parents[1] / "data" / "autopilot_responses.json"
REAL_OF = {"px4": "px4-sih", "ardupilot": "arducopter-sitl"}
EXTERNAL = {"px4": "OFFBOARD", "ardupilot": "GUIDED"}
#: What the model must meet on every stored trace: RMS and largest error of the north velocity [m/s].
RMS_TOLERANCE_MPS = 0.25
MAX_TOLERANCE_MPS = 0.8


def load(path: Path = DATA) -> dict[str, Any]:
    return dict(json.loads(path.read_text()))


def replay(personality: Personality, mask: int, trace: dict[str, list[float]], response: str) -> np.ndarray:
    """The emulated north velocity at the trace's times [m/s], flown with the personality's
    parameters at their firmware defaults (the real autopilot's)."""
    t = np.asarray(trace["t_s"])
    dt = float(t[1] - t[0])
    defaults = personality.default_params()
    config = VehicleConfig(vmax_mps=defaults[personality.speed_param],
                           amax_mps2=defaults[personality.accel_param], rate_hz=1.0 / dt, response=response)
    spawn = SpawnState(airborne=True, alt_m=10.0, mode=EXTERNAL[personality.name],
                       vel_ne_mps=(trace["vx_mps"][0], trace["vy_mps"][0]))
    clock = ManualClock(100.0)
    vehicle = EmulatedVehicle(1, personality, LocalFrame(47.4, 8.5, 488.0), config=config, spawn=spawn,
                              rng=np.random.default_rng(0), clock=clock)
    gcs = mavlink2.MAVLink(None, srcSystem=245, srcComponent=190)
    vel_cmd = trace.get("cmd_vel_mps", [0.0] * len(t))
    acc_down = trace.get("cmd_accel_down_mps2", [0.0] * len(t))
    out = [trace["vx_mps"][0]]
    for k in range(1, len(t)):
        msg = gcs.set_position_target_local_ned_encode(0, 1, 1, 1, mask, 0.0, 0.0, -10.0, vel_cmd[k - 1],
                                                       0.0, 0.0, trace["cmd_accel_mps2"][k - 1], 0.0,
                                                       acc_down[k - 1], 0.0, 0.0)
        vehicle.handle_datagram(bytes(msg.pack(gcs)))
        clock.advance(dt)
        vehicle.step(dt)
        vehicle.drain_outbox()
        out.append(float(vehicle.vel_ne_mps[0]))
    return np.asarray(out)


def errors_mps(personality: Personality, mask: int, trace: dict[str, list[float]],
               response: str = "autopilot") -> tuple[float, float]:
    """(RMS, largest) difference between the emulated and the measured north velocity [m/s]."""
    diff = replay(personality, mask, trace, response) - np.asarray(trace["vx_mps"])
    return float(np.sqrt(np.mean(diff**2))), float(np.abs(diff).max())


def _fit(name: str, data: dict[str, Any]) -> VelocityLoop:
    from scipy.optimize import least_squares

    traces = {int(k, 16): v for k, v in data[REAL_OF[name]]["traces"].items()}

    def residual(x: np.ndarray) -> np.ndarray:
        p = personality_by_name(name)
        p.velocity_loop = VelocityLoop(*(float(v) for v in x))  # type: ignore[misc]
        return np.concatenate([replay(p, mask, tr, "autopilot") - np.asarray(tr["vx_mps"])
                               for mask, tr in traces.items()])

    start = personality_by_name(name).velocity_loop
    x0 = [start.kp_per_s, start.ki_per_s2, start.ff_gain, start.drag_per_s, max(start.lag_s, 0.15)]
    fit = least_squares(residual, x0, bounds=([0.1, 0.0, 0.0, 0.0, 0.0], [20.0, 10.0, 2.0, 5.0, 2.0]))
    return VelocityLoop(*(round(float(v), 3) for v in fit.x))


def main(argv: list[str]) -> int:
    data = load(Path(argv[0]) if argv else DATA)
    for name in REAL_OF:
        if REAL_OF[name] not in data:
            continue
        loop = _fit(name, data)
        p = personality_by_name(name)
        p.velocity_loop = loop  # type: ignore[misc]
        print(f"{name}: {loop}")
        for key, trace in data[REAL_OF[name]]["traces"].items():
            fitted = errors_mps(p, int(key, 16), trace)
            plant = errors_mps(p, int(key, 16), trace, "plant")
            print(f"  {key}: autopilot rms {fitted[0]:.3f} max {fitted[1]:.3f}; "
                  f"plant rms {plant[0]:.3f} max {plant[1]:.3f} [m/s]")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
