"""Print docs/experiments.md's Experiment 1 table from the result files.

Usage (after the sweep in docs/experiments.md has written docs/results/exp1/*.json):

    python tests/bench/exp1_table.py docs/results/exp1
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from sitl_harness.paper import TABLE4


def main(results: Path) -> None:
    print("| path | N | AMD (m), ours | AMD, paper | ratio | AVIR, ours | AVIR, paper | collisions | "
          "max deviation (m) | ART (s/km) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for path in ("straight", "folded", "sine"):
        for n in (10, 20, 50, 100):
            m = json.loads((results / f"{path}_n{n}.json").read_text())["metrics"]
            s = m["std"]
            amd_p, avir_p = TABLE4[path]["AMD"][n], TABLE4[path]["AVIR"][n]
            avir = round(m["AVIR"], 4) + 0.0  # -0.0000 from rounding reads as 0.0000
            ratio = m["AMD"] / amd_p
            print(f"| {path} | {n} | {m['AMD']:.2f} ± {s['AMD']:.2f} | {amd_p:.2f} | {ratio:.2f} | "
                  f"{avir:.4f} ± {s['AVIR']:.4f} | {avir_p:.4f} | {m['collisions']:.1f} | "
                  f"{m['max_path_deviation_m']:.1f} | {m['ART_s_per_km']:.1f} |")


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "docs/results/exp1"))
