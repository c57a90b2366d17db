"""``fcs-sitl bench``: speed and memory of the batch engine, printed as figures.

Cases: N = 100 (one formation), 1,000 (10 formations of 100 on
parallel lanes 500 m apart) and 10,000 (100 such formations). Each case runs
in a fresh process so its peak memory is its own. The same run is repeated
with a plain per-vehicle loop over the same core function (one
``compute_accelerations(rows=[i])`` call per vehicle), for a few ticks, so the
speed-up is a ratio measured on the same machine in the same run.

Every case runs at each escape horizon asked for (default: the FCM's 1 s and
the one-tick reading, 0.1 s), so the cost of looking further ahead is a ratio
of the same run too.

Figures: vehicle-steps per second, real-time factor (simulated seconds per
wall second at the mission rate) and peak resident memory. A shared machine's
speed drifts by tens of per cent within minutes, so every case runs
``--repeats`` rounds, interleaved with the others, and the table gives each
case's median with its range.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from typing import Any, TextIO

import numpy as np

from fcs_companion.cli_args import (
    add_json,
    nonneg_int,
    positive_float,
    positive_float_list,
    positive_int,
    positive_int_list,
    report_stream,
)
from fcs_companion.core import compute_accelerations
from fcs_companion.mission import resolve
from fcs_companion.mission.model import Mission
from sitl_harness.allocator import keep_freed_memory
from sitl_harness.batch.engine import BatchEngine
from sitl_harness.records import versions, write_json

__all__ = ["lanes_mission", "register", "run_case"]

LANE_SPACING_M = 500.0


def lanes_mission(formations: int, per_formation: int = 100, length_m: float = 1000.0,
                  escape_horizon_s: float = 1.0) -> Mission:
    """``formations`` formations of ``per_formation`` vehicles on parallel lanes 500 m apart."""
    return Mission.model_validate({
        "fcs": {"escape_horizon_s": escape_horizon_s},
        "name": f"lanes-{formations}x{per_formation}",
        "origin": {"lat_deg": 47.397742, "lon_deg": 8.545594, "alt_m": 488.0},
        "guide_paths": [{"name": f"lane{k}", "points_ne_m": [[0, LANE_SPACING_M * k],
                                                            [length_m, LANE_SPACING_M * k]]}
                        for k in range(formations)],
        "formations": [{"name": f"f{k}", "guide_path": f"lane{k}", "vehicles": {"count": per_formation},
                        "spawn": {"center_ne_m": [0, LANE_SPACING_M * k], "radius_m": 40}}
                       for k in range(formations)],
        "sim": {"duration_s": 3600, "warmup_s": 0, "seed": 1, "window": "all"},
    })


class _PerVehicleLoop(BatchEngine):
    """The baseline: the same engine, but the FCM called once per vehicle."""

    def _accelerations(self, obs_pos: Any, obs_vel: Any, target: Any) -> Any:
        act = np.flatnonzero(self.active)
        accel = np.zeros((self.n, 2))
        escaped = np.zeros(self.n, dtype=bool)
        sub = (obs_pos[act], obs_vel[act], self.formation[act], self.vmax[act], self.amax[act], target[act])
        for k in range(len(act)):
            a, e = compute_accelerations(*sub, self.param_sets[self.param_group[act[k]]], rows=[k])
            accel[act[k]], escaped[act[k]] = a[0], e[0]
        return accel, escaped


def _time_ticks(engine: BatchEngine, ticks: int) -> float:
    t0 = time.perf_counter()
    for _ in range(ticks):
        engine.step()
    return time.perf_counter() - t0


def run_case(n: int, sim_s: float, loop_ticks: int, metrics: bool,
             escape_horizon_s: float = 1.0) -> dict[str, Any]:
    """Measure one size in this process (call it in a fresh process for peak memory)."""
    formations = max(1, n // 100)
    mission = lanes_mission(formations, n // formations, escape_horizon_s=escape_horizon_s)
    resolved = resolve(mission)
    engine = BatchEngine(resolved, metrics=metrics)
    dt = engine.dt
    engine.step()  # warm caches and imports outside the timing
    ticks = max(1, round(sim_s / dt))
    wall = _time_ticks(engine, ticks)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    out: dict[str, Any] = {
        "n": n, "formations": formations, "ticks": ticks, "sim_s": ticks * dt, "wall_s": wall,
        "vehicle_steps_per_s": n * ticks / wall, "real_time_factor": ticks * dt / wall,
        "peak_rss_mb": peak_mb, "metrics": metrics, "escape_horizon_s": escape_horizon_s,
        "escapes": engine.acc.escapes if engine.acc is not None else None,
    }
    if loop_ticks > 0:
        base = _PerVehicleLoop(resolved, metrics=metrics)
        base.step()
        lwall = _time_ticks(base, loop_ticks)
        out.update({"loop_ticks": loop_ticks, "loop_wall_s": lwall,
                    "loop_vehicle_steps_per_s": n * loop_ticks / lwall,
                    "loop_real_time_factor": loop_ticks * dt / lwall,
                    "speedup": (n * ticks / wall) / (n * loop_ticks / lwall)})
    return out


def swarm_case(n: int, sim_s: float, personality: str = "ardupilot") -> dict[str, Any]:
    """Real-time factor of the lock-step MAVLink swarm: one companion process per vehicle."""
    import tempfile
    from pathlib import Path

    from fcs_companion.mission import load_mission, with_count
    from fcs_companion.shipped import shipped_dir
    from sitl_harness.swarm.run import SwarmOptions, run_swarm

    mission = with_count(load_mission(shipped_dir() / "exp1_straight.yaml"), n)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        res = run_swarm(mission, Path(tmp), duration_s=sim_s, options=SwarmOptions(personality=personality),
                        record=False)
        wall = time.perf_counter() - t0
    startup_s = float(res.settings["startup_s"])  # simulated; wall time includes starting the processes
    return {"n": n, "sim_s": sim_s, "wall_s": wall, "startup_sim_s": startup_s,
            "real_time_factor": (sim_s + startup_s) / wall,
            "missed_setpoints": res.settings["missed_setpoints"]}


def _median_case(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """One size and horizon over its repeats: the run of the median wall time, with the spread."""
    ordered = sorted(runs, key=lambda r: r["wall_s"])
    out = dict(ordered[(len(ordered) - 1) // 2])
    out.update({"repeats": len(runs), "rtf_min": ordered[-1]["real_time_factor"],
                "rtf_max": ordered[0]["real_time_factor"],
                "peak_rss_mb": max(r["peak_rss_mb"] for r in runs)})
    loops = [r for r in runs if "speedup" in r]
    if loops:  # the baseline ran once per size, in the first repeat
        out.update({k: loops[0][k] for k in ("loop_ticks", "loop_wall_s", "loop_vehicle_steps_per_s",
                                             "loop_real_time_factor")})
        out["speedup"] = out["vehicle_steps_per_s"] / out["loop_vehicle_steps_per_s"]
    return out


def _print_table(rows: list[dict[str, Any]], file: TextIO) -> None:
    print(f"{'N':>7} {'H s':>5} {'ticks':>6} {'veh-steps/s':>12} {'RTF':>8} {'RTF range':>14} {'peak MB':>8} "
          f"{'loop veh-steps/s':>17} {'loop RTF':>9} {'speed-up':>9}", file=file)
    for r in rows:
        loop = (f"{r['loop_vehicle_steps_per_s']:>17.0f} {r['loop_real_time_factor']:>9.3f} "
                f"{r['speedup']:>8.1f}x") if "speedup" in r else f"{'-':>17} {'-':>9} {'-':>9}"
        spread = f"{r['rtf_min']:.2f}-{r['rtf_max']:.2f}"
        print(f"{r['n']:>7} {r['escape_horizon_s']:>5g} {r['ticks']:>6} {r['vehicle_steps_per_s']:>12.0f} "
              f"{r['real_time_factor']:>8.2f} {spread:>14} "
              f"{r['peak_rss_mb']:>8.0f} {loop}", file=file)


def _run_cases(args: argparse.Namespace) -> list[dict[str, Any]]:
    """Every size at every horizon, ``--repeats`` rounds, interleaved, so that the machine's
    drift over the run falls on every case alike; each case in a fresh process."""
    runs: dict[tuple[int, float], list[dict[str, Any]]] = {}
    for rep in range(args.repeats):
        for n in args.sizes:
            for k, horizon in enumerate(args.escape_horizons):
                # The per-vehicle baseline once per size: it compares neither horizons nor repeats.
                loop_ticks = args.loop_ticks if n <= args.loop_max_n and k == 0 and rep == 0 else 0
                sim_s = args.duration if n < 10000 else min(args.duration, 10.0)
                print(f"round {rep + 1}/{args.repeats}: N={n}, escape horizon {horizon:g} s: "
                      f"{sim_s:.0f} simulated s, per-vehicle loop {loop_ticks} ticks ...",
                      file=sys.stderr, flush=True)
                cmd = [sys.executable, "-m", "sitl_harness.bench.engine", "--case", str(n),
                       "--duration", str(sim_s), "--loop-ticks", str(loop_ticks),
                       "--escape-horizons", str(horizon)]
                cmd += ["--no-metrics"] if args.no_metrics else []
                proc = subprocess.run(cmd, check=True, capture_output=True, text=True)
                runs.setdefault((n, horizon), []).append(json.loads(proc.stdout.strip().splitlines()[-1]))
    return [_median_case(r) | {"runs": r} for r in runs.values()]


def _cmd_bench(args: argparse.Namespace) -> int:
    report = report_stream(args.json)
    rows = _run_cases(args)
    _print_table(rows, report)
    swarm_rows = []
    for n in args.swarm_sizes:
        print(f"running the lock-step MAVLink swarm, N={n}: {args.swarm_duration:.0f} simulated s ...",
              file=sys.stderr, flush=True)
        swarm_rows.append(swarm_case(n, args.swarm_duration))
    if swarm_rows:
        print(f"\n{'swarm N':>7} {'sim s':>6} {'wall s':>7} {'RTF':>6} {'missed setpoints':>17}", file=report)
        for r in swarm_rows:
            print(f"{r['n']:>7} {r['sim_s'] + r['startup_sim_s']:>6.1f} {r['wall_s']:>7.1f} "
                  f"{r['real_time_factor']:>6.2f} {r['missed_setpoints']:>17}", file=report)
    if args.json:
        write_json(args.json, {"settings": vars(args) | {"func": None, "versions": versions()},
                               "results": rows, "swarm": swarm_rows})
    return 0


def _swarm_sizes(text: str) -> list[int]:
    return positive_int_list(text) if text.strip() else []


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sizes", type=positive_int_list, default=[100, 1000, 10000], metavar="N,N,...",
                   help="comma-separated vehicle counts")
    p.add_argument("--duration", type=positive_float, default=30.0, metavar="S",
                   help="simulated seconds per case (10,000 vehicles: at most 10)")
    p.add_argument("--loop-ticks", type=nonneg_int, default=20, metavar="T",
                   help="ticks of the per-vehicle-loop baseline")
    p.add_argument("--loop-max-n", type=nonneg_int, default=1000, metavar="N",
                   help="largest N that also runs the baseline")
    p.add_argument("--repeats", type=positive_int, default=3, metavar="R",
                   help="rounds of every case, interleaved; the table gives each case's median and range")
    p.add_argument("--no-metrics", action="store_true", help="time the engine without the metrics")
    p.add_argument("--escape-horizons", type=positive_float_list, default=[1.0, 0.1], metavar="H,H,...",
                   help="escape horizons to time each size at [s], comma-separated (0.1 = one tick)")
    p.add_argument("--swarm-sizes", type=_swarm_sizes, default=[], metavar="N,N,...",
                   help="also time the lock-step MAVLink swarm at these sizes, e.g. 10,25,50 (default: none)")
    p.add_argument("--swarm-duration", type=positive_float, default=20.0, metavar="S",
                   help="simulated seconds per swarm case")
    add_json(p, "the figures")


def register(sub: Any) -> None:
    """Add ``fcs-sitl bench``."""
    p = sub.add_parser("bench", help="batch-engine speed and memory for N = 100, 1,000, 10,000",
                       description="Measure the batch engine's speed (vehicle-steps per second, real-time "
                                   "factor) and peak memory, each size in a fresh process, against a plain "
                                   "per-vehicle loop over the same code.")
    _add_arguments(p)
    p.set_defaults(func=_cmd_bench)


if __name__ == "__main__":  # one case in a fresh process (used by `fcs-sitl bench`)
    parser = argparse.ArgumentParser()
    parser.add_argument("--case", type=int, required=True)
    _add_arguments(parser)
    a = parser.parse_args()
    keep_freed_memory()  # as every fcs-sitl command does
    print(json.dumps(run_case(a.case, a.duration, a.loop_ticks, not a.no_metrics, a.escape_horizons[0])))
