"""Wall time of `tnctl tune-estimator` with its default settings (the budget: 10 minutes on 2 cores).

    .venv/bin/python tools/bench_tune_estimator.py --data runs/data/DIR [--estimator ukf] [--learn q,r,sigma] [--runs 3]

Runs the whole tuning (`tnctl.learning.tune_estimator.tune`, default `TuneConfig`: every iteration to
early stopping or the last, validation included) on the shipped Tustin-Net, `--runs` times, and prints the
median and the extremes of the wall time, the iterations run, the seconds per iteration, the validation
rmse_omega before and after, and one JSON line. The windows are drawn from the dataset, so its size
does not matter; `tnctl collect --out DIR` makes one.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

from tnctl.estimation.base import EstimatorConfig, per_joint
from tnctl.learning.data import Dataset
from tnctl.learning.tune_estimator import DEFAULT_LEARN, TuneConfig, tune
from tnctl.models.checkpoint import load_model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="dataset folder (tnctl collect)")
    ap.add_argument("--estimator", default="ukf")
    ap.add_argument("--learn", default=",".join(DEFAULT_LEARN))
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    ds = Dataset.load(args.data)
    net = load_model()
    base = EstimatorConfig(R=per_joint(float(ds.meta.get("meas_noise", 0.002)) ** 2))
    cfg = TuneConfig(estimator=args.estimator, learn=tuple(args.learn.split(",")))
    walls, its, before, after = [], [], 0.0, 0.0
    for _ in range(args.runs):
        t0 = time.perf_counter()
        result = tune(net, ds, cfg, base)
        walls.append(time.perf_counter() - t0)
        its.append(result.record["iterations"])
        before, after = result.record["validation"]["rmse_omega_base"], result.record["validation"]["rmse_omega_tuned"]
    med = statistics.median(walls)
    per_it = statistics.median(w / i for w, i in zip(walls, its, strict=True))
    print(f"tune-estimator {cfg.estimator} ({','.join(cfg.learn)}), default settings, {cfg.threads} threads, {args.runs} runs:")
    print(f"  wall {med:.1f} s median (min {min(walls):.1f}, max {max(walls):.1f}); iterations {its}; {per_it:.3f} s per iteration")
    print(f"  validation rmse_omega {before:.5f} -> {after:.5f} rad/s; budget 600 s: {'met' if max(walls) <= 600 else 'NOT met'}")
    print(json.dumps({
        "bench": "tune_estimator", "estimator": cfg.estimator, "learn": list(cfg.learn), "runs": args.runs, "threads": cfg.threads,
        "wall_s_median": med, "wall_s_min": min(walls), "wall_s_max": max(walls), "iterations": its, "s_per_iteration": per_it,
        "val_rmse_omega_base": before, "val_rmse_omega_tuned": after,
    }))  # fmt: skip


if __name__ == "__main__":
    main()
