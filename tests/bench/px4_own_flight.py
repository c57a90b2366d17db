"""PX4 SIH flying a straight line by itself: the yardstick for the companion's figures on PX4.

A real PX4 SIH (the build the conformance battery finds, ``$PX4_SITL`` first), with no companion, is
armed, taken off, climbed to ``--alt`` metres and sent ``--length`` metres north at ``--speed`` m/s
with MAV_CMD_DO_REPOSITION (PX4's own position controller and trajectory generator fly it, in Hold),
then left holding the point for ``--hold`` seconds. Its true state (HIL_STATE_QUATERNION, from SIH's
ground-truth topics) and its estimate (GLOBAL_POSITION_INT) are recorded throughout, and the figures
of docs/real-autopilots.md are computed on both, the same way as far as they apply:

- cruise speed: 95th percentile of the ground speed on the line;
- cross-track: largest distance east of the line's start;
- altitude deviation: largest distance from ``--alt`` from the start of the line to the end of the hold;
- stop: from coming within 15 m of the point (the companion's trigger radius) until the speed stays
  below 0.3 m/s for the rest of the hold.

    .venv/bin/python tests/bench/px4_own_flight.py --out runs/px4_own_flight.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "autopilots"))
from autopilot_link import MAV_RESULT_ACCEPTED, Link
from autopilot_steps import take_off
from autopilot_targets import real_px4

import fcs_companion
from fcs_companion.geodesy import LocalFrame
from sitl_harness.autopilots.figures import STOP_SPEED_MPS
from sitl_harness.autopilots.operator import state_sample

MAV_CMD_DO_REPOSITION = 192
MAV_FRAME_GLOBAL = 0
MSG_HIL_STATE_QUATERNION = 115
ARRIVED_M = 15.0
"""The stop is timed from coming this close to the point: the companion's trigger radius (Rtp)."""


def _record(link: Link, frame: LocalFrame, seconds: float, until: Any = None) -> dict[str, list[tuple]]:
    """(t, north, east, altitude, vn, ve) of the truth and of the estimate for ``seconds``, or until
    ``until(truth_row)`` holds."""
    rows: dict[str, list[tuple]] = {"truth": [], "estimate": []}
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        msg = link.poll(0.1)
        mtype = None if msg is None else msg.get_type()
        if mtype not in ("HIL_STATE_QUATERNION", "GLOBAL_POSITION_INT"):
            continue
        s = state_sample(msg, mtype, frame, time.monotonic())
        if s is None:  # no position yet
            continue
        row = (s.t_s, *s.pos_ne_m, s.alt_m, *s.vel_ne_mps)
        key = "truth" if mtype == "HIL_STATE_QUATERNION" else "estimate"
        rows[key].append(row)
        if until is not None and key == "truth" and until(row):
            break
    return rows


def _reposition(link: Link, frame: LocalFrame, north_m: float, alt_m: float, speed_mps: float) -> None:
    """DO_REPOSITION as COMMAND_INT: degE7 integers, since float32 degrees are 0.4 m coarse here."""
    lat, lon, amsl = (float(x) for x in frame.to_geodetic([north_m, 0.0, -alt_m]))
    link.conn.mav.command_int_send(link.sysid, 1, MAV_FRAME_GLOBAL, MAV_CMD_DO_REPOSITION, 0, 0,
                                   speed_mps, 1, 0, math.nan, round(lat * 1e7), round(lon * 1e7), amsl)
    ack = link.wait("COMMAND_ACK", lambda m: m.command == MAV_CMD_DO_REPOSITION, timeout_s=10,
                    what="COMMAND_ACK for DO_REPOSITION")
    assert ack.result == MAV_RESULT_ACCEPTED, f"DO_REPOSITION: result {ack.result}"


def figures(line: np.ndarray, hold: np.ndarray, alt_m: float, length_m: float) -> dict[str, float | None]:
    """The figures of one track (rows of :func:`_record`) on the line and in the hold after it."""
    both = np.vstack([line, hold])
    speed = np.hypot(both[:, 4], both[:, 5])
    arrived = np.flatnonzero(np.hypot(both[:, 1] - length_m, both[:, 2]) <= ARRIVED_M)
    stop: float | None = None
    if len(arrived):
        fast = np.flatnonzero(speed >= STOP_SPEED_MPS)
        last_fast = fast[-1] if len(fast) else arrived[0]
        if last_fast < len(both) - 1:
            stop = float(both[max(last_fast + 1, arrived[0]), 0] - both[arrived[0], 0])
    return {"cruise_p95_mps": float(np.percentile(np.hypot(line[:, 4], line[:, 5]), 95)),
            "cross_track_m": float(np.abs(line[:, 2]).max()),
            "altitude_deviation_m": float(np.abs(both[:, 3] - alt_m).max()),
            "stop_after_arrival_s": stop,
            "hold_last_5s_speed_max_mps": float(speed[both[:, 0] >= both[-1, 0] - 5.0].max())}


def measure(alt_m: float, length_m: float, speed_mps: float, hold_s: float) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        target = real_px4(Path(tmp))
        try:
            link = target.link
            take_off(target, link)
            link.set_interval(MSG_HIL_STATE_QUATERNION, 0.1)
            gpi = link.wait("GLOBAL_POSITION_INT", timeout_s=5)
            home_amsl = (gpi.alt - gpi.relative_alt) / 1e3
            frame = LocalFrame(gpi.lat / 1e7, gpi.lon / 1e7, home_amsl)
            _reposition(link, frame, 0.0, alt_m, -1.0)
            print(f"climbing to {alt_m:g} m", file=sys.stderr, flush=True)
            _record(link, frame, 60.0,
                    until=lambda r: abs(r[3] - alt_m) < 0.3 and math.hypot(r[4], r[5]) < 0.2)
            _record(link, frame, 8.0)  # settle
            start = link.wait("HIL_STATE_QUATERNION", timeout_s=5)
            start_ne = frame.to_ned(start.lat / 1e7, start.lon / 1e7, start.alt / 1e3)[:2]
            lat0, lon0, _ = (float(x) for x in frame.to_geodetic([start_ne[0], start_ne[1], 0.0]))
            frame = LocalFrame(lat0, lon0, home_amsl)  # the line starts where the vehicle holds
            print(f"flying {length_m:g} m north at {speed_mps:g} m/s", file=sys.stderr, flush=True)
            _reposition(link, frame, length_m, alt_m, speed_mps)
            line = _record(link, frame, 3.0 * length_m / speed_mps + 30.0,
                           until=lambda r: math.hypot(r[1] - length_m, r[2]) <= ARRIVED_M)
            hold = _record(link, frame, hold_s)
        finally:
            target.stop()
    out: dict[str, Any] = {}
    for key in ("truth", "estimate"):
        out[key] = figures(np.array(line[key]), np.array(hold[key]), alt_m, length_m)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--alt", type=float, default=20.0, help="altitude above home [m]")
    parser.add_argument("--length", type=float, default=300.0, help="the line's length north [m]")
    parser.add_argument("--speed", type=float, default=6.0, help="DO_REPOSITION's ground speed [m/s]")
    parser.add_argument("--hold", type=float, default=10.0,
                        help="how long the hold is judged after arriving [s]")
    parser.add_argument("--out", type=Path, help="write the figures and settings as JSON here")
    args = parser.parse_args(argv)
    result = measure(args.alt, args.length, args.speed, args.hold)
    for key, figs in result.items():
        for name, value in figs.items():
            shown = "never" if value is None else f"{value:.3f}"
            print(f"{key:>9} {name:>28}: {shown}")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"settings": vars(args) | {"out": str(args.out)},
                                        "version": fcs_companion.__version__, "figures": result}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
