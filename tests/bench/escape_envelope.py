"""Search for pairs of vehicles that touch, inside an envelope of the escape system's authority.

    python tests/bench/escape_envelope.py [--authority Q] [--horizon H] [--pairs N] [--seed S]

Each pair is the encounter of tests/unit/core/test_escape_properties.py (two vehicles on a
collision course, guided far beyond the meeting point, starting Re + H (Vmax_i + Vmax_j) apart),
drawn with ``Amax >= Q * Vmax / H`` each and the side margin of docs/algorithm.md, and biased to
the hard cases: a third of them overtaking (0 degrees), half with one vehicle of Vmax 1-3 m/s,
one vehicle at full speed or the other at rest. Prints every pair that touched as a JSON line,
with progress on stderr, then a summary line with the settings, the count and the closest
approach: the figures docs/algorithm.md quotes come from Q = 0.5, 0.3 and 0.2.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import random
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "unit" / "core"))
import test_escape_properties as pair  # the encounter and the envelope the test uses

import fcs_companion
from fcs_companion.core import PAIR_AUTHORITY
from fcs_companion.errors import ParameterError


def _draw(rng: random.Random, authority: float) -> tuple[float, tuple[float, float], tuple[float, float],
                                                          tuple[float, float], float]:
    angle = 0.0 if rng.random() < 0.3 else rng.uniform(0.0, 180.0)
    vmax = (rng.uniform(1.0, 15.0), rng.uniform(1.0, 15.0) if rng.random() < 0.5 else rng.uniform(1.0, 3.0))
    least = [authority * v / pair.H for v in vmax]
    amax = tuple(rng.uniform(a, max(10.0, 1.5 * a)) if rng.random() < 0.7 else a for a in least)
    frac = (rng.choice([1.0, rng.uniform(0.0, 1.0)]), rng.choice([0.0, rng.uniform(0.0, 1.0)]))
    extra = rng.choice([0.0, rng.uniform(0.0, 30.0)])
    if rng.random() < 0.5:
        vmax, amax, frac = vmax[::-1], amax[::-1], frac[::-1]
    return angle, frac, vmax, (amax[0], amax[1]), extra


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--authority", type=float, default=PAIR_AUTHORITY,
                    help="Q: Amax >= Q Vmax / H for each vehicle (default: the envelope's)")
    ap.add_argument("--horizon", type=float, default=pair.H, help="escape horizon H [s]")
    ap.add_argument("--pairs", type=int, default=2000, help="encounters to fly inside the envelope")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    if not (args.authority > 0.0 and args.pairs >= 1):
        ap.error(f"--authority must be above 0 and --pairs at least 1 (got {args.authority:g}, {args.pairs})")
    # The test module's encounter and envelope read its parameters: fly them at this horizon.
    try:
        pair.P = dataclasses.replace(pair.P, escape_horizon_s=args.horizon)
    except ParameterError as exc:
        ap.error(str(exc))
    pair.H = pair.P.escape_horizon_s
    rng = random.Random(args.seed)
    flown, touched, closest = 0, 0, (math.inf, {})
    while flown < args.pairs:
        angle, frac, vmax, amax, extra = _draw(rng, args.authority)
        speeds = (frac[0] * vmax[0], frac[1] * vmax[1])
        if pair._closing_speed(angle, speeds) < 0.5 or pair._side_margin(vmax, amax) < 1.25:
            continue  # no collision course, or too little room to move aside (the side margin)
        flown += 1
        gap = pair._pair(angle, speeds, vmax, amax, extra, params=pair.P)[0]
        case = {"angle": angle, "frac": frac, "vmax": vmax, "amax": amax, "extra_m": extra, "closest_m": gap}
        if gap < closest[0]:
            closest = (gap, case)
        if gap <= pair.CONTACT_M:
            touched += 1
            print(json.dumps(case), flush=True)
        if flown % 200 == 0:
            print(f"{flown}/{args.pairs} pairs, {touched} touched", file=sys.stderr, flush=True)
    print(json.dumps({"settings": vars(args), "version": fcs_companion.__version__, "pairs": flown,
                      "touched": touched, "closest": closest[1]}))


if __name__ == "__main__":
    main()
