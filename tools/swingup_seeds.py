"""Swing-up from hanging over seeds of the plant's noise: successes, swing-up times, the plan's cost to make.

    .venv/bin/python tools/swingup_seeds.py --mechanism acrobot [--seeds 10] [--first-seed 100] [--estimator ukf]
        [--controller mpc|mpc-analytic] [--duration 10] [--torque-noise 0] [--plant-set body/link2/mass=0.6] [--params changed]
        [--model DIR] [--swing-time 3] [--workers 2]

Each episode is `tnctl control --task swingup` with the given options and seed `first_seed + k` (the seeds draw the
plant's measurement and torque noise; the default first seed 100 is one no collection or training used). Success is
`control`'s rule (inside the band for the last second). The swing-up time is the first time inside the band. Each
worker plans once (the plan depends on the model and the start, not the seed): the planning time is reported per
plan. Prints every episode, the successes, the median, least and largest swing-up time, the planning time and the
median control step, and one JSON line.
"""

from __future__ import annotations  # noqa: I001 (tnctl goes first)

import tnctl  # noqa: F401  first: it caps numpy's OpenBLAS threads before numpy loads, as for the CLI

import argparse
import json
from concurrent.futures import ProcessPoolExecutor

import numpy as np


def episode(job: dict) -> dict:
    from tnctl.cli.app import build_parser
    from tnctl.cli.control import settings_from_args
    from tnctl.experiments.closed_loop import run_control

    settings = settings_from_args(build_parser("control").parse_args(["control", *job["argv"], "--seed", str(job["seed"])]))
    met = run_control(settings).metrics
    sw = met["swingup"]
    return {
        "seed": job["seed"], "success": met["success"], "swingup_time_s": sw["swingup_time_s"], "planning_s": sw["planning_wall_s"],
        "plan_iterations": sw["plan_iterations"], "step_ms_median": met["step_ms_median"], "reason": met["failure_reason"],
        "max_speed": sw["max_speed"],
    }  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mechanism", default="acrobot")
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--first-seed", type=int, default=100)
    p.add_argument("--controller", default="mpc")
    p.add_argument("--estimator", default="ukf")
    p.add_argument("--duration", default="10")
    p.add_argument("--torque-noise", default=None)
    p.add_argument("--plant-set", action="append", default=[])
    p.add_argument("--params", default=None, help="the plant's parameter set (e.g. changed: the paper's changed plant)")
    p.add_argument("--model", default=None)
    p.add_argument("--swing-time", default=None)
    p.add_argument("--workers", type=int, default=2)
    args = p.parse_args()
    argv = ["--mechanism", args.mechanism, "--task", "swingup", "--controller", args.controller, "--duration", args.duration]
    argv += ["--estimator", args.estimator] if args.controller == "mpc" else []
    argv += ["--torque-noise", args.torque_noise] if args.torque_noise is not None else []
    argv += [x for s in args.plant_set for x in ("--plant-set", s)]
    argv += ["--params", args.params] if args.params else []
    argv += ["--model", args.model] if args.model else []
    argv += ["--swing-time", args.swing_time] if args.swing_time else []
    jobs = [{"argv": argv, "seed": args.first_seed + k} for k in range(args.seeds)]
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        rows = list(pool.map(episode, jobs))
    for r in rows:
        t = f"{r['swingup_time_s']:.2f} s" if r["swingup_time_s"] is not None else "never"
        speeds = ", ".join(f"{k} {v:.1f}" for k, v in r["max_speed"].items())
        print(f"seed {r['seed']}: {'success' if r['success'] else 'FAILED'}, in the band first at {t}, peak speeds {speeds} rad/s"
              + (f"; {r['reason']}" if r["reason"] else ""))  # fmt: skip
    times = [r["swingup_time_s"] for r in rows if r["success"] and r["swingup_time_s"] is not None]
    plans = sorted({round(r["planning_s"], 3) for r in rows})
    summary = {
        "mechanism": args.mechanism, "argv": argv, "episodes": len(rows), "successes": sum(r["success"] for r in rows),
        "swingup_time_median_s": round(float(np.median(times)), 3) if times else None,
        "swingup_time_min_s": round(min(times), 3) if times else None, "swingup_time_max_s": round(max(times), 3) if times else None,
        "planning_s": plans, "plan_iterations": sorted({r["plan_iterations"] for r in rows}),
        "step_ms_median": float(np.median([r["step_ms_median"] for r in rows])),
    }  # fmt: skip
    print(
        f"{summary['successes']}/{len(rows)} swung up and held; swing-up time median {summary['swingup_time_median_s']} s "
        f"(least {summary['swingup_time_min_s']}, largest {summary['swingup_time_max_s']}); planning {plans} s per plan; "
        f"control step {summary['step_ms_median']:.3f} ms median"
    )
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
