"""Lockstep batches against one episode at a time: a robustness table and a sweep, wall time and equal rows.

    .venv/bin/python tools/bench_batch.py [--what robustness|sweep|memory] [--mechanism double_pendulum]
        [--workers 1,2] [--batch 32] [--episodes 200] [--duration 5] [--runs 1]

- robustness: the mechanism's default table (`tnctl robustness`'s settings: every compared controller over the
  scored criteria, 11 points each) into a fresh table, at `--batch 1` and at `--batch N`, at each worker count;
- sweep: `--episodes` TN-MPC + UKF episodes of `--duration` s (the regulation scenario, one seed each);
- memory: the peak resident memory of one process running `--episodes` episodes as one batch (`run_controls`),
  against the same process before the batch.

Each configuration's wall time (the whole `run_sweep` call, worker start-up included), the median over `--runs`, the
speed-up of the batch against `--batch 1` in the same run, and whether the rows are equal cell for cell. Prints a
table and one JSON line.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any


def robustness_settings(mechanism: str) -> list[dict[str, Any]]:
    from tnctl.experiments.robustness import RobustnessConfig, criteria_for
    from tnctl.experiments.sweep_control import stamp_models
    from tnctl.sim.model import PlantSpec, build

    crits = tuple(c.name for c in criteria_for(mechanism) if c.scored)
    upright = (0.0,) * build(PlantSpec(mechanism=mechanism)).mechanism.n
    return stamp_models(RobustnessConfig(mechanism=mechanism, criteria=crits, target=upright).settings())


def sweep_settings(mechanism: str, episodes: int, duration: float) -> list[dict[str, Any]]:
    from tnctl.experiments.sweep_control import stamp_models

    return stamp_models([{"mechanism": mechanism, "duration": duration, "seed": s} for s in range(episodes)])


def timed(settings: list[dict[str, Any]], workers: int, batch: int, out: Path) -> tuple[float, dict[str, dict[str, str]]]:
    from tnctl.experiments.sweep import Batching, read_rows, run_sweep
    from tnctl.experiments.sweep_control import batch_group, control_episode, control_episodes, metric_columns

    t0 = time.perf_counter()
    run_sweep(settings, out, control_episode, metric_columns(settings), workers=workers,
              batching=Batching(control_episodes, batch_group, batch))  # fmt: skip
    wall = time.perf_counter() - t0
    return wall, {r["episode_id"]: r for r in read_rows(out)}


def memory(mechanism: str, episodes: int, duration: float) -> dict[str, Any]:
    import torch

    from tnctl.experiments.closed_loop import run_controls
    from tnctl.experiments.sweep_control import control_settings

    torch.set_num_threads(1)
    settings = [control_settings(s) for s in sweep_settings(mechanism, episodes, duration)]
    run_controls(settings[:2])  # imports, the model's first load
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # MiB (Linux: KiB)
    t0 = time.perf_counter()
    results = run_controls(settings)
    wall = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    ok = sum(bool(r.metrics["success"]) for r in results)
    return {"episodes": episodes, "duration_s": duration, "wall_s": round(wall, 2), "rss_before_mib": round(before),
            "rss_peak_mib": round(peak), "per_episode_mib": round((peak - before) / episodes, 3), "succeeded": ok}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--what", default="robustness", choices=("robustness", "sweep", "memory"))
    ap.add_argument("--mechanism", default="double_pendulum")
    ap.add_argument("--workers", default="1,2", help="worker counts, comma-separated (default 1,2)")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--episodes", type=int, default=200, help="sweep and memory: episodes (default 200)")
    ap.add_argument("--duration", type=float, default=5.0, help="sweep and memory: episode length, s (default 5)")
    ap.add_argument("--runs", type=int, default=1)
    args = ap.parse_args()
    if args.what == "memory":
        result = memory(args.mechanism, args.episodes, args.duration)
        print(f"{result['episodes']} episodes of {result['duration_s']:g} s in one batch: {result['wall_s']} s, peak RSS "
              f"{result['rss_peak_mib']} MiB ({result['rss_before_mib']} MiB before; {result['per_episode_mib']} MiB each)")  # fmt: skip
        print(json.dumps({"bench": "batch_memory", "mechanism": args.mechanism, **result}))
        return
    settings = (
        robustness_settings(args.mechanism) if args.what == "robustness" else sweep_settings(args.mechanism, args.episodes, args.duration)
    )
    rows = []
    for workers in (int(w) for w in args.workers.split(",")):
        walls: dict[int, list[float]] = {1: [], args.batch: []}
        equal = True
        speedups = []
        for _ in range(args.runs):
            with tempfile.TemporaryDirectory() as tmp:
                one, ref = timed(settings, workers, 1, Path(tmp) / "one.csv")
                many, got = timed(settings, workers, args.batch, Path(tmp) / "batch.csv")
            walls[1].append(one)
            walls[args.batch].append(many)
            speedups.append(one / many)
            equal &= ref == got
        row = {"workers": workers, "episodes": len(settings), "batch1_s": round(statistics.median(walls[1]), 2),
               f"batch{args.batch}_s": round(statistics.median(walls[args.batch]), 2),
               "speedup": round(statistics.median(speedups), 2), "rows_equal": equal}  # fmt: skip
        rows.append(row)
        print(f"{args.what} {args.mechanism}, {len(settings)} episodes, {workers} worker(s): --batch 1 {row['batch1_s']} s, "
              f"--batch {args.batch} {row[f'batch{args.batch}_s']} s, {row['speedup']}x, rows equal: {equal}")  # fmt: skip
    print(json.dumps({"bench": f"batch_{args.what}", "mechanism": args.mechanism, "batch": args.batch, "runs": args.runs, "rows": rows}))


if __name__ == "__main__":
    main()
