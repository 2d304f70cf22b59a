"""`tnctl control --realtime`: wall time, deadline misses, period jitter and slack of paced episodes.

    .venv/bin/python tools/bench_realtime.py [--duration 10] [--runs 3]

Runs `--runs` paced episodes of `--duration` s for each loop (the TN-MPC with the UKF on the nominal
plant, with the jUKF on the changed one; the double pendulum's shipped model), one after the other with
nothing else of this tool running. Prints per loop the medians over the runs of the wall time (and its
ratio to the duration), the deadline misses (their sum too), the period jitter (median, p99, max) and
the slack (median, min), and one JSON line.
"""

from __future__ import annotations  # noqa: I001 (tnctl goes first)

import tnctl  # noqa: F401  first: it caps numpy's OpenBLAS threads before numpy loads, as for the CLI

import argparse
import json
import statistics
import time
from tnctl.sim.model import PlantSpec

LOOPS = {"ukf": {"estimator": "ukf"}, "jukf": {"estimator": "jukf", "plant": PlantSpec("changed")}}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--runs", type=int, default=3)
    args = p.parse_args()
    import torch

    from tnctl.experiments.closed_loop import run_control
    from tnctl.experiments.control_settings import ControlSettings

    torch.set_num_threads(1)
    out: dict[str, dict] = {}
    for name, opts in LOOPS.items():
        rows = []
        for seed in range(args.runs):
            t0 = time.perf_counter()
            met = run_control(ControlSettings(duration=args.duration, seed=seed, realtime=True, **opts)).metrics
            if not met["realtime"]["steps"]:
                raise SystemExit(f"bench_realtime: the {name} episode (seed {seed}) ran no step")
            rt = dict(met["realtime"], command_s=time.perf_counter() - t0, success=met["success"])
            rows.append(rt)
        med = {k: statistics.median(r[k] for r in rows) for k in rows[0] if k != "success"}
        med["deadline_misses_total"] = sum(r["deadline_misses"] for r in rows)
        med["successes"] = sum(r["success"] for r in rows)
        out[name] = med
        print(f"{name}: wall {med['wall_s']:.3f} s for {args.duration:g} s ({med['wall_s'] / args.duration:.4f}x), misses "
              f"{med['deadline_misses_total']} in {args.runs} runs, jitter {med['period_jitter_ms_median']:.3f} / "
              f"{med['period_jitter_ms_p99']:.3f} / {med['period_jitter_ms_max']:.3f} ms (median / p99 / max), slack "
              f"{med['slack_ms_median']:.3f} ms median, {med['slack_ms_min']:.3f} min; {med['successes']} of {args.runs} succeed "
              f"(medians of {args.runs} runs)")  # fmt: skip
    print(json.dumps({"duration_s": args.duration, "runs": args.runs, "loops": out}))


if __name__ == "__main__":
    main()
