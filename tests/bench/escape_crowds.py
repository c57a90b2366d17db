"""Search for crowds that touch inside the escape system's crowd envelope.

    python tests/bench/escape_crowds.py [--crowds N] [--seed S]

Each crowd is the encounter of tests/unit/core/test_escape_properties.py's converging test: 3-12
alike vehicles on a circle, converging on its centre at 0.3-1 Vmax (Vmax 1.25-10 m/s), each guided
far beyond it, with Amax the least of the crowd envelope plus 0-5 m/s^2 (half of the draws 0-0.6,
near the envelope's edge), the circle turned at random and its bearings jittered. Prints every crowd
that touched as a JSON line, then a summary line with the settings, the version, the count and the
crowd that came closest: docs/algorithm.md quotes seeds 1-4.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "unit" / "core"))
import test_escape_properties as crowd  # the encounter and the envelope the test uses

import fcs_companion


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--crowds", type=int, default=1500, help="crowds to fly")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    if args.crowds < 1:
        ap.error(f"--crowds must be at least 1, got {args.crowds}")
    rng = np.random.default_rng(args.seed)
    touched, closest = 0, (math.inf, {})
    for k in range(args.crowds):
        n = int(rng.integers(3, 13))
        vmax, frac = float(rng.uniform(1.25, 10.0)), float(rng.uniform(0.3, 1.0))
        extra = float(rng.uniform(0.0, 5.0)) if rng.random() < 0.5 else float(rng.uniform(0.0, 0.6))
        turn, jitter = float(rng.uniform(0.0, 2.0 * math.pi)), float(rng.uniform(0.0, 0.3))
        gap, _ = crowd._converge(n, vmax, frac, crowd.crowd_amax(vmax, extra), turn, jitter)
        case = {"n": n, "vmax": vmax, "frac": frac, "extra_amax": extra, "turn": turn, "jitter": jitter,
                "closest_m": gap}
        if gap < closest[0]:
            closest = (gap, case)
        if gap <= crowd.CONTACT_M:
            touched += 1
            print(json.dumps(case), flush=True)
        if (k + 1) % 100 == 0:
            print(f"{k + 1}/{args.crowds} crowds, {touched} touched", file=sys.stderr, flush=True)
    print(json.dumps({"settings": vars(args), "version": fcs_companion.__version__, "crowds": args.crowds,
                      "touched": touched, "closest": closest[1]}))


if __name__ == "__main__":
    main()
