"""Wall time of `tnctl tune-estimator` with its default settings (the budget: 10 minutes on 2 cores).

    .venv/bin/python tools/bench_tune_estimator.py --data runs/data/DIR [--estimator ukf] [--learn q,q_speed,r] [--runs 3]
    .venv/bin/python tools/bench_tune_estimator.py --update-cost FILE.json [--runs 7]

Runs the whole tuning (`tnctl.learning.tune_estimator.tune`, default `TuneConfig`: every iteration to
early stopping or the last, validation included) on the shipped Tustin-Net, `--runs` times, and prints the
median and the extremes of the wall time, the iterations run, the seconds per iteration, the validation
rmse_omega before and after, and one JSON line. The windows are drawn from the dataset, so its size
does not matter; `tnctl collect --out DIR` makes one.

`--update-cost FILE`: instead, what a tuned file costs the control step: the median over `--runs` of
1000 UKF updates on the shipped model (its fast path, as `tnctl control` runs it) with the default
config and with the file's values (a learned `q_speed` adds a diagonal to Q every step).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

from tnctl.estimation.config import EstimatorConfig, per_joint
from tnctl.learning.data import Dataset
from tnctl.learning.tune_estimator import DEFAULT_LEARN, TuneConfig, default_learn, tune
from tnctl.models.checkpoint import load_model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", help="dataset folder (tnctl collect)")
    ap.add_argument("--update-cost", metavar="FILE", help="time UKF updates with this estimator-config file instead")
    ap.add_argument("--estimator", default="ukf")
    ap.add_argument("--learn", default=None, help=f"default: tune-estimator's ({','.join(DEFAULT_LEARN)}; the jukf's without disturbance)")
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    if args.update_cost:
        update_cost(args.update_cost, args.runs)
        return
    if not args.data:
        ap.error("--data is required (or --update-cost FILE)")
    ds = Dataset.load(args.data)
    net = load_model()
    base = EstimatorConfig(R=per_joint(float(ds.meta.get("meas_noise", 0.002)) ** 2))
    cfg = TuneConfig(estimator=args.estimator, learn=default_learn(args.estimator) if args.learn is None else tuple(args.learn.split(",")))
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


def update_cost(path: str, runs: int) -> None:
    import torch

    from tnctl.estimation.config_file import load_estimator_file
    from tnctl.estimation.factory import make_estimator
    from tnctl.models.adapted import AdaptedTN

    torch.set_num_threads(1)
    net = AdaptedTN(load_model())
    configs = {"default": EstimatorConfig(), "file": load_estimator_file(path).apply(EstimatorConfig())}
    u, y = torch.zeros(2, dtype=torch.float64), torch.tensor([0.1, -0.1], dtype=torch.float64)
    ms: dict[str, list[float]] = {k: [] for k in configs}
    for _ in range(runs):
        for name, config in configs.items():  # alternated, so that a busy spell hits both alike
            est = make_estimator("ukf", net, config)
            est.reset(torch.tensor([0.1, -0.1, 0.0, 0.0], dtype=torch.float64))
            t0 = time.perf_counter()
            for _ in range(1000):
                est.step(u, y)
            ms[name].append(time.perf_counter() - t0)  # s per 1000 = ms per update
    med = {k: statistics.median(v) for k, v in ms.items()}
    print(f"UKF update, median of {runs} x 1000: default {med['default']:.4f} ms, {path} {med['file']:.4f} ms")
    print(json.dumps({"bench": "tune_estimator_update", "file": path, "runs": runs, "ms_default": med["default"], "ms_file": med["file"]}))


if __name__ == "__main__":
    main()
