"""Print docs/experiments.md's Experiment 1 comparison with the paper's Table 4.

Usage, after `fcs-sitl experiment exp1 --out runs/experiments/exp1` (30 repetitions):

    python tests/bench/exp1_table.py runs/experiments/exp1/results.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from sitl_harness.experiments.paper import TABLE4

PATHS = {"exp1_straight": "straight", "exp1_folded": "folded", "exp1_sine": "sine"}


def main(results: Path) -> None:
    cells = json.loads(results.read_text())["cells"]
    print("| path | N | AMD (m), ours | paper | ratio | AVIR, ours | paper | collisions per run | "
          "max deviation (m) | ART (s/km) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for cell in cells:
        path, n = PATHS[cell["mission"]], cell["n_vehicles"]
        m = cell["metrics"]
        amd_p, avir_p = TABLE4[path]["AMD"][n], TABLE4[path]["AVIR"][n]
        amd, avir = m["AMD"], m["AVIR"]
        ratio = amd["mean"] / amd_p
        avir_mean = round(avir["mean"], 4) + 0.0  # -0.0000 from rounding reads as 0.0000
        print(f"| {path} | {n} | {amd['mean']:.2f} ± {amd['std']:.2f} | {amd_p:.2f} | {ratio:.2f} | "
              f"{avir_mean:.4f} ± {avir['std']:.4f} | {avir_p:.4f} | {m['collisions']['mean']:.2f} | "
              f"{m['max_path_deviation_m']['mean']:.1f} | {m['ART_s_per_km']['mean']:.1f} |")


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "docs/results/one-tick/exp1/results.json"))
