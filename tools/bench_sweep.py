"""Episodes per second of `tnctl sweep`'s local backend at 1 and 2 workers (scaling).

    .venv/bin/python tools/bench_sweep.py [--controller mpc] [--episodes 16] [--runs 3]

Runs the same sweep (regulation episodes from the paper start, one per link-2 mass value) into a
fresh table per run, at 1 worker and at 2 workers, timing the whole `run_sweep` call (process
start-up included: that is what a user waits for). Prints medians, the 2-vs-1 ratio, the cores
each run kept busy (CPU time of this process and its workers over wall time: 1.0 and 2.0 when
nothing spins beside the episodes) and one JSON line.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import tempfile
import time
from pathlib import Path

from tnctl.experiments.sweep import SweepSpec, run_sweep
from tnctl.experiments.sweep_control import control_episode, metric_columns


def cpu_seconds() -> float:
    """User + system CPU time of this process and of its finished children, s."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", default="mpc", help="controller of the episodes (default mpc: TN-MPC + UKF)")
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    masses = tuple(round(0.15 + 0.2 * i / max(1, args.episodes - 1), 6) for i in range(args.episodes))
    spec = SweepSpec(axes=(("controller", (args.controller,)), ("duration", (args.duration,)), ("set:body/link2/mass", masses)))
    control_episode(spec.settings()[0])  # warm-up: imports and model loading are not what we measure
    rates: dict[int, list[float]] = {1: [], 2: []}
    cores: dict[int, list[float]] = {1: [], 2: []}
    for _ in range(args.runs):
        for workers in (1, 2):
            with tempfile.TemporaryDirectory() as tmp:
                c0, t0 = cpu_seconds(), time.perf_counter()
                ran, _ = run_sweep(spec, Path(tmp) / "rows.csv", control_episode, metric_columns(spec.settings()), workers=workers)
                wall = time.perf_counter() - t0
                rates[workers].append(ran / wall)
                cores[workers].append((cpu_seconds() - c0) / wall)  # pool workers are joined (and counted) by now
    med = {w: statistics.median(r) for w, r in rates.items()}
    busy = {w: statistics.median(c) for w, c in cores.items()}
    ratio = med[2] / med[1]
    print(f"{'workers':>8}{'episodes/s (median)':>22}{'cores busy':>12}")
    for w in (1, 2):
        print(f"{w:>8}{med[w]:>22.3f}{busy[w]:>12.2f}")
    print(f"2 workers / 1 worker: {ratio:.2f}x ({args.episodes} episodes of {args.duration:g} s, {args.controller}, {args.runs} runs)")
    print(
        json.dumps(
            {
                "bench": "sweep",
                "controller": args.controller,
                "episodes": args.episodes,
                "duration_s": args.duration,
                "runs": args.runs,
                "episodes_per_s_1_worker": med[1],
                "episodes_per_s_2_workers": med[2],
                "scaling_2_over_1": ratio,
                "cores_busy_1_worker": busy[1],
                "cores_busy_2_workers": busy[2],
            }
        )
    )


if __name__ == "__main__":
    main()
