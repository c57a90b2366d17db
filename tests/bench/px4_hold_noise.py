"""PX4's own Hold at rest: the ground speed PX4 SIH reports in AUTO.LOITER with no companion.

The yardstick for the companion's hold on PX4 (docs/mavlink.md, "Hold"): a real PX4 SIH (the build
the conformance battery finds, ``$PX4_SITL`` first) is armed, taken off to
MIS_TAKEOFF_ALT and left in Hold; after the take-off settles, every GLOBAL_POSITION_INT for
``--seconds`` is recorded. Prints the speed's median, 95th percentile and maximum, the share of reports
at or above 0.3 m/s, and the mean gap between GLOBAL_POSITION_INT's relative altitude and
LOCAL_POSITION_NED's height; ``--out FILE`` writes them as JSON with the settings and the
fcs-companion version.

    .venv/bin/python tests/bench/px4_hold_noise.py --seconds 30 --out runs/px4_hold_noise.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "autopilots"))
from autopilot_link import MSG_LOCAL_POSITION_NED
from autopilot_steps import take_off
from autopilot_targets import real_px4

import fcs_companion

SETTLE_S = 8.0
"""After the take-off, before recording: PX4 ends AUTO.TAKEOFF in Hold and the climb's overshoot dies out."""


def measure(seconds: float) -> dict[str, float | int | str]:
    with tempfile.TemporaryDirectory() as tmp:
        target = real_px4(Path(tmp))
        try:
            link = target.link
            link.set_interval(MSG_LOCAL_POSITION_NED, 0.1)
            alt_m = take_off(target, link)
            print(f"took off to {alt_m:g} m; settling {SETTLE_S:g} s, then recording {seconds:g} s",
                  file=sys.stderr, flush=True)
            link.listen(SETTLE_S)
            rows: list[tuple[float, float, float]] = []
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                msg = link.poll(0.1)
                if msg is not None and msg.get_type() == "GLOBAL_POSITION_INT":
                    local = link.last.get("LOCAL_POSITION_NED")
                    rows.append((math.hypot(msg.vx, msg.vy) / 100.0, msg.relative_alt / 1000.0,
                                 -local.z if local is not None else math.nan))
            mode = int(link.last["HEARTBEAT"].custom_mode)
        finally:
            target.stop()
    a = np.array(rows)
    return {"takeoff_alt_m": alt_m, "recorded_s": seconds, "reports": len(a), "custom_mode": f"{mode:#x}",
            "speed_p50_mps": float(np.median(a[:, 0])), "speed_p95_mps": float(np.percentile(a[:, 0], 95)),
            "speed_max_mps": float(a[:, 0].max()), "share_at_or_above_0_3": float((a[:, 0] >= 0.3).mean()),
            "relative_alt_minus_local_height_m": float(np.nanmean(a[:, 1] - a[:, 2]))}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=30.0, help="how long to record in Hold [s]")
    parser.add_argument("--out", type=Path, help="write the figures and settings as JSON here")
    args = parser.parse_args(argv)
    figures = measure(args.seconds)
    for key, value in figures.items():
        print(f"{key:>36}: {value:.3f}" if isinstance(value, float) else f"{key:>36}: {value}")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"settings": {"seconds": args.seconds, "settle_s": SETTLE_S},
                                        "version": fcs_companion.__version__, "figures": figures}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
