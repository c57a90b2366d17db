"""Instructions per batch-engine tick, counted by callgrind: a speed figure that does not depend on
what else the machine runs (docs/performance.md).

    python tests/bench/engine_instructions.py [--horizon H] [--ticks T]

Runs the N = 1,000 bench mission of ``fcs-sitl bench`` (10 formations of 100, metrics on) under
``valgrind --tool=callgrind`` twice, for 1 and for 1 + T ticks, and prints the difference over T: the
start-up (imports, the mission, the first tick) cancels out. Needs valgrind on the PATH.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import fcs_companion

_RUN = """
import sys
from fcs_companion.mission import resolve
from sitl_harness.batch.engine import BatchEngine
from sitl_harness.bench.engine import lanes_mission
engine = BatchEngine(resolve(lanes_mission(10, 100, escape_horizon_s=float(sys.argv[2]))), metrics=True)
for _ in range(int(sys.argv[1])):
    engine.step()
"""


def _instructions(ticks: int, horizon_s: float, workdir: Path) -> int:
    out = workdir / f"callgrind.{ticks}.out"
    subprocess.run(["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}", sys.executable, "-c", _RUN,
                    str(ticks), str(horizon_s)], check=True, capture_output=True)
    match = re.search(r"^(?:summary|totals): (\d+)", out.read_text(), re.MULTILINE)
    if match is None:
        raise SystemExit(f"no instruction total in {out}")
    return int(match.group(1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--horizon", type=float, default=1.0, help="escape horizon [s]")
    ap.add_argument("--ticks", type=int, default=60, help="ticks counted after the first")
    args = ap.parse_args()
    if args.ticks < 1:
        ap.error(f"--ticks must be at least 1, got {args.ticks}")
    if shutil.which("valgrind") is None:
        ap.error("valgrind is not on the PATH (Debian: apt install valgrind)")
    with tempfile.TemporaryDirectory() as tmp:
        print(f"counting 1 and {1 + args.ticks} ticks under callgrind (a few minutes) ...", file=sys.stderr)
        one = _instructions(1, args.horizon, Path(tmp))
        many = _instructions(1 + args.ticks, args.horizon, Path(tmp))
    per_tick = (many - one) / args.ticks
    print(json.dumps({"settings": vars(args), "version": fcs_companion.__version__,
                      "instructions_per_tick": per_tick}))


if __name__ == "__main__":
    main()
