"""Step and ramp responses of an autopilot to the companion's setpoint layouts, measured over MAVLink.

The probe flies a target (real or emulated, see ``autopilot_targets.py``) to the probe altitude, then
streams one profile per setpoint layout the companion uses (PX4 0x0D23 velocity + acceleration with z
position; ArduCopter 0x0C07 velocity + acceleration and 0x0C3F acceleration only) and records
LOCAL_POSITION_NED against the command, then lands and records the descent. The traces, resampled to
10 Hz, are what ``tests/data/autopilot_responses.json`` holds and what the emulator's ``autopilot``
response model is fitted to and checked against.

Rerun (the real binaries found as the conformance battery finds them)::

    PYTHONPATH=. python tests/autopilots/response_probe.py px4-sih arducopter-sitl \\
        --out tests/data/autopilot_responses.json
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from autopilot_link import (
    MAV_CMD_NAV_LAND,
    MAV_CMD_NAV_TAKEOFF,
    MAV_RESULT_ACCEPTED,
    MSG_GLOBAL_POSITION_INT,
    MSG_LOCAL_POSITION_NED,
    Link,
)
from autopilot_steps import PX4_OFFBOARD, px4_mode, ready_and_armed
from autopilot_targets import Target, emulated, real_arducopter, real_px4

from sitl_harness.emulator import personality_by_name

PROBE_ALT_M = 10.0
SEND_PERIOD_S = 0.05
TRACE_PERIOD_S = 0.1
MASK_PX4 = 0x0D23
MASK_COPTER_VEL_ACC = 0x0C07
MASK_COPTER_ACC = 0x0C3F
MASKS = {"px4": (MASK_PX4,), "ardupilot": (MASK_COPTER_VEL_ACC, MASK_COPTER_ACC)}

#: Velocity profile [(until s, velocity m/s, acceleration m/s^2)]: hold, step up, ramp up with its
#: feed-forward, hold, step down to rest.
VELOCITY_PROFILE = ((1.0, 0.0, 0.0), (5.0, 3.0, 0.0), (8.0, None, 1.0), (11.0, 6.0, 0.0), (15.0, 0.0, 0.0))
#: Acceleration profile [(until s, north acceleration m/s^2, down acceleration m/s^2)]: rest, speed
#: up, coast, slow down, rest; then a short upward push, to see whether the climb rate persists.
ACCEL_PROFILE = ((1.0, 0.0, 0.0), (4.0, 1.5, 0.0), (7.0, 0.0, 0.0), (10.0, -1.5, 0.0), (11.0, 0.0, 0.0),
                 (12.0, 0.0, -0.5), (15.0, 0.0, 0.0))


def velocity_command(t_s: float) -> tuple[float, float]:
    """(velocity, acceleration feed-forward) of the velocity profile at ``t_s`` (north; ramps are
    the integral of their feed-forward from the previous segment's end)."""
    start_s, vel = 0.0, 0.0
    for until_s, seg_vel, acc in VELOCITY_PROFILE:
        if t_s < until_s:
            return (vel + acc * (t_s - start_s), acc) if seg_vel is None else (seg_vel, acc)
        vel = vel + acc * (until_s - start_s) if seg_vel is None else seg_vel
        start_s = until_s
    return 0.0, 0.0


def accel_command(t_s: float) -> tuple[float, float]:
    """The acceleration profile at ``t_s`` [m/s^2, north and down]."""
    return next(((acc, acc_z) for until_s, acc, acc_z in ACCEL_PROFILE if t_s < until_s), (0.0, 0.0))


def profile_duration_s(mask: int) -> float:
    return (ACCEL_PROFILE if mask == MASK_COPTER_ACC else VELOCITY_PROFILE)[-1][0]


def command(mask: int, t_s: float) -> tuple[float, float, float]:
    """(velocity north, acceleration north, acceleration down) commanded at ``t_s`` (the velocity
    is NaN in the acceleration-only layout)."""
    if mask == MASK_COPTER_ACC:
        return (float("nan"), *accel_command(t_s))
    return (*velocity_command(t_s), 0.0)


@dataclass
class Recorder:
    """LOCAL_POSITION_NED samples against the probe's own clock."""

    link: Link
    t0: float
    rows: list[tuple[float, float, float, float, float]]

    def poll(self, until: float) -> None:
        while (now := time.monotonic()) < until:
            msg = self.link.poll(until - now)
            if msg is not None and msg.get_type() == "LOCAL_POSITION_NED":
                self.rows.append((time.monotonic() - self.t0, msg.vx, msg.vy, msg.vz, msg.z))


def _send(link: Link, mask: int, cmd: tuple[float, float, float], z_m: float) -> None:
    vel_n, acc_n, acc_d = cmd
    vel = (0.0 if vel_n != vel_n else vel_n, 0.0, 0.0)
    link.setpoint(mask, pos=(0.0, 0.0, z_m), vel=vel, acc=(acc_n, 0.0, acc_d))


def _stream(link: Link, mask: int, duration_s: float, z_m: float, profile: bool) -> list[Any]:
    """Stream ``mask`` for ``duration_s`` (the profile, or rest) and record the response."""
    rec = Recorder(link, time.monotonic(), [])
    end = rec.t0 + duration_s
    while (now := time.monotonic()) < end:
        _send(link, mask, command(mask, now - rec.t0) if profile else (0.0, 0.0, 0.0), z_m)
        rec.poll(min(end, now + SEND_PERIOD_S))
    return rec.rows


def _climb_px4(link: Link, alt_m: float) -> None:
    """OFFBOARD at rest, z position to the probe altitude (PX4 takes off to MIS_TAKEOFF_ALT first)."""
    assert link.command(MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), float("nan"), float("nan"),
                        float("nan")) == MAV_RESULT_ACCEPTED
    link.wait("GLOBAL_POSITION_INT", lambda m: m.relative_alt > 2000, timeout_s=60, what="the take-off")
    _stream(link, MASK_PX4, 1.0, -alt_m, profile=False)

    def rest() -> None:  # the stream goes on while PX4 answers and switches, as an offboard client's does
        _send(link, MASK_PX4, (0.0, 0.0, 0.0), -alt_m)

    assert px4_mode(link, 6, every=rest) == MAV_RESULT_ACCEPTED
    link.wait_custom_mode(lambda m: m == PX4_OFFBOARD, timeout_s=5, what="OFFBOARD", every=rest)
    _settle(link, MASK_PX4, alt_m)


def _climb_copter(link: Link, alt_m: float) -> None:
    assert link.command(MAV_CMD_NAV_TAKEOFF, 0, 0, 0, float("nan"), float("nan"), float("nan"),
                        alt_m) == MAV_RESULT_ACCEPTED
    link.wait("GLOBAL_POSITION_INT", lambda m: m.relative_alt > 950 * alt_m, timeout_s=60,
              what="the take-off")
    _settle(link, MASK_COPTER_VEL_ACC, alt_m)


def _settle(link: Link, mask: int, alt_m: float) -> None:
    """Rest at the probe altitude until the vehicle is still (at most 25 s)."""
    for _ in range(25):
        rows = _stream(link, mask, 1.0, -alt_m, profile=False)
        if rows and all(abs(r[1]) < 0.15 and abs(r[3]) < 0.15 and abs(r[4] + alt_m) < 0.5
                        for r in rows[-5:]):
            return


def _resample(rows: list[Any], duration_s: float, mask: int) -> dict[str, list[float]]:
    data = np.asarray(rows, dtype=np.float64)
    t = np.arange(0.0, duration_s, TRACE_PERIOD_S)
    cmd = [command(mask, float(x)) for x in t]

    def col(k: int) -> list[float]:
        return [round(float(v), 3) for v in np.interp(t, data[:, 0], data[:, k])]

    trace = {"t_s": [round(float(x), 2) for x in t], "vx_mps": col(1), "vy_mps": col(2),
             "vz_down_mps": col(3), "z_down_m": col(4), "cmd_accel_mps2": [c[1] for c in cmd]}
    if mask == MASK_COPTER_ACC:
        trace["cmd_accel_down_mps2"] = [c[2] for c in cmd]
    else:
        trace["cmd_vel_mps"] = [round(c[0], 3) for c in cmd]
    return trace


def _descent(link: Link) -> dict[str, Any]:
    """NAV_LAND from the probe altitude; the descent rate between 6 m and 1 m [m/s]."""
    rec = Recorder(link, time.monotonic(), [])
    assert link.command(MAV_CMD_NAV_LAND) == MAV_RESULT_ACCEPTED
    end = rec.t0 + 60.0
    while time.monotonic() < end and (not rec.rows or rec.rows[-1][4] < -0.3):
        rec.poll(time.monotonic() + 0.5)
    rates = [r[3] for r in rec.rows if -6.0 < r[4] < -1.0]
    return {"descent_mps_median": round(float(np.median(rates)), 3) if rates else None,
            "samples": len(rates)}


def probe(target: Target, land: bool = True, alt_m: float = PROBE_ALT_M) -> dict[str, Any]:
    """Every layout's response at ``alt_m`` and, with ``land``, the landing descent of one target
    (on the ground, disarmed). Without ``land`` the vehicle is left in the air, still."""
    link = target.link
    specs = personality_by_name(target.personality).param_specs
    params = {spec.name: link.param(spec.name) for spec in specs}
    link.set_interval(MSG_LOCAL_POSITION_NED, SEND_PERIOD_S)
    link.set_interval(MSG_GLOBAL_POSITION_INT, 0.1)
    ready_and_armed(target, link)
    (_climb_px4 if target.personality == "px4" else _climb_copter)(link, alt_m)
    rest = MASK_PX4 if target.personality == "px4" else MASK_COPTER_VEL_ACC
    traces = {}
    for k, mask in enumerate(MASKS[target.personality]):
        if k:
            _settle(link, rest, alt_m)
        duration_s = profile_duration_s(mask)
        rows = _stream(link, mask, duration_s + 0.5, -alt_m, profile=True)
        traces[f"0x{mask:04X}"] = _resample(rows, duration_s, mask)
    result = {"personality": target.personality, "params": params, "probe_alt_m": alt_m, "traces": traces,
              "land": None}
    if land:
        _settle(link, rest, alt_m)
        result["land"] = _descent(link)
    return result


def start(name: str, tmp: Path) -> Target:
    if name == "px4-sih":
        return real_px4(tmp)
    if name == "arducopter-sitl":
        return real_arducopter(tmp)
    return emulated(name.removeprefix("emulated-"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("targets", nargs="+", choices=("px4-sih", "arducopter-sitl", "emulated-px4",
                                                       "emulated-ardupilot"))
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    results: dict[str, Any] = {"command": "PYTHONPATH=. python tests/autopilots/response_probe.py "
                               + " ".join(args.targets) + f" --out {args.out}"}
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.targets:
            target = start(name, Path(tmp) / name)
            try:
                print(f"{name}: probing", file=sys.stderr, flush=True)
                results[name] = probe(target)
            finally:
                target.stop()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, separators=(",", ":")) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
