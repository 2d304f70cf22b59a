"""Held-out accuracy of tuned estimator-config files against the default UKF and a hand-tuned `--q-omega` grid, in one run.

    .venv/bin/python tools/eval_tuned_estimator.py --ukf runs/tuned_ukf.json [--ekf runs/tuned_ekf.json] [--seeds 0-4]

For each scenario ("lqr": LQR near upright, "free-fall") and each seed, one `tnctl estimate` episode (the paper's
start, 5 s; `tnctl.experiments.estimation.run_estimation`, the same as `tnctl estimate --scenario S --seed K`) is run
once and every filter is replayed on it: the default UKF, the UKF at every `--q-omega` of the grid (everything
else default), the UKF of `--ukf` and the EKF of `--ekf`. rmse_omega is after 0.5 s, as `tnctl estimate` reports
it; the table holds its mean over the seeds. Then the transient from 1 rad off (`--init theta1=1,theta2=-1
--init-estimate zero --p0-theta 0.5 --p0-omega 10 --skip 0`, free fall), default and tuned, UKF and EKF. The
seeds must be ones the tuning did not see (its dataset is `tnctl collect --seed 5` in docs/estimation.md).
Prints the tables, whether each of the two requirements holds (tuned UKF at least 10 % below the default and
below the best grid point, per scenario) and one JSON line.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np

from tnctl.estimation.config import EstimatorConfig
from tnctl.estimation.config_file import load_estimator_file
from tnctl.estimation.factory import make_estimator
from tnctl.estimation.replay import replay
from tnctl.experiments.estimation import EstimationSettings, load_dynamics, run_estimation
from tnctl.models.checkpoint import read_config, shipped_model
from tnctl.sim.plant import Plant

GRID = (1e-5, 3e-5, 1e-4, 3e-4, 1e-3, 3e-3)
SCENARIOS = ("lqr", "free-fall")
TRANSIENT = {"init": (1.0, -1.0, 0.0, 0.0), "init_estimate": "zero", "p0_theta": 0.5, "p0_omega": 10.0, "skip": 0.0}


def seeds_of(text: str) -> list[int]:
    lo, _, hi = text.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def rmse_omega(est: np.ndarray, truth: np.ndarray, first: int) -> float:
    n = truth.shape[1] // 2
    return float(np.sqrt(((est[first:, n:] - truth[first:, n:]) ** 2).mean()))


def run(settings: EstimationSettings, filters: dict[str, tuple[str, EstimatorConfig]], dyn: Any) -> dict[str, float]:
    """One episode of `settings`, every filter `{label: (kind, config)}` replayed on it with the model `dyn`: rmse_omega
    after `skip`."""
    result = run_estimation(settings)
    ep = result.episode
    first = round(settings.skip / float(ep.time[1] - ep.time[0]))
    x0 = result.traces[0].estimate[0]
    return {label: rmse_omega(replay(kind, make_estimator(kind, dyn, cfg), ep, x0).estimate, ep.true_state, first)
            for label, (kind, cfg) in filters.items()}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ukf", required=True, help="the tuned UKF's estimator-config file")
    ap.add_argument("--ekf", help="the tuned EKF's estimator-config file")
    ap.add_argument("--seeds", default="0-4", help="held-out seeds, e.g. 0-4 (default)")
    args = ap.parse_args()
    seeds = seeds_of(args.seeds)
    dyn, _ = load_dynamics("tn", None, "nominal")  # the shipped Tustin-Net, loaded once for every replay
    mech = Plant.from_spec().mechanism.record()
    weights = read_config(shipped_model())["weights_sha256"]
    for path in filter(None, (args.ukf, args.ekf)):
        load_estimator_file(path).check_for(mech, weights)  # tuned on this mechanism and the shipped model, or one line
    t0 = time.perf_counter()
    out: dict = {"bench": "eval_tuned_estimator", "ukf_file": args.ukf, "ekf_file": args.ekf, "seeds": seeds}
    for scenario in SCENARIOS:
        base = EstimationSettings(scenario=scenario).estimator_config()
        filters = {"default UKF": ("ukf", base), "default EKF": ("ekf", base)}
        filters |= {f"q_omega {q:g}": ("ukf", EstimationSettings(scenario=scenario, q_omega=q).estimator_config()) for q in GRID}
        filters["tuned UKF"] = ("ukf", load_estimator_file(args.ukf).apply(base))
        if args.ekf:
            filters["tuned EKF"] = ("ekf", load_estimator_file(args.ekf).apply(base))
        rows = [run(EstimationSettings(scenario=scenario, seed=s, estimators=("ukf",)), filters, dyn) for s in seeds]
        mean = {k: float(np.mean([r[k] for r in rows])) for k in filters}
        grid = {k: v for k, v in mean.items() if k.startswith("q_omega")}
        best = min(grid, key=grid.__getitem__)
        tuned, default = mean["tuned UKF"], mean["default UKF"]
        out[scenario] = {
            "mean": mean, "per_seed": {k: [r[k] for r in rows] for k in filters}, "best_grid": best,
            "tuned_over_default": tuned / default, "tuned_over_best_grid": tuned / grid[best],
            "met": tuned <= 0.9 * default and tuned < grid[best],
        }  # fmt: skip
        print(f"{scenario}: rmse_omega after 0.5 s, rad/s, mean over seeds {args.seeds}")
        for k, v in mean.items():
            print(f"  {k:<16} {v:.5f}")
        print(f"  tuned UKF / default {tuned / default:.3f}, / best grid ({best}) {tuned / grid[best]:.3f}: "
              f"{'met' if out[scenario]['met'] else 'NOT met'} (<= 0.9 and < 1)")  # fmt: skip
    base = EstimationSettings(scenario="free-fall", **TRANSIENT).estimator_config()  # type: ignore[arg-type]
    filters = {"default UKF": ("ukf", base), "default EKF": ("ekf", base), "tuned UKF": ("ukf", load_estimator_file(args.ukf).apply(base))}
    if args.ekf:
        filters["tuned EKF"] = ("ekf", load_estimator_file(args.ekf).apply(base))
    rows = [run(EstimationSettings(scenario="free-fall", seed=s, estimators=("ukf",), **TRANSIENT), filters, dyn) for s in seeds]  # type: ignore[arg-type]
    out["transient"] = {k: [r[k] for r in rows] for k in filters}
    print("transient from 1 rad off (free fall, whole episode): rmse_omega per seed, mean")
    for k, v in out["transient"].items():
        print(f"  {k:<16} {' '.join(f'{x:.5f}' for x in v)}  mean {np.mean(v):.5f}")
    out["seconds"] = time.perf_counter() - t0
    print(json.dumps(out))


if __name__ == "__main__":
    main()
