"""Adaptive TN-MPC: jUKF + MPC step latency, and adaptive vs fixed cost over seeds and plants.

    .venv/bin/python tools/bench_adaptive.py [--seeds 3] [--duration 10] [--runs 3]

Latency: per-step wall time (jUKF update + hooks + MPC solve) of the regulation episode on the
changed plant, median and p95 over `--runs` episodes (and the UKF + MPC step of the same episodes
as the baseline measured in the same run). Cost: the episode cost (docs/control.md) of the fixed
(UKF) and the adaptive (jUKF) TN-MPC from the paper's start on the changed plant and on parameter
sets the model never saw, for each seed, against the fixed controller on the nominal plant.
Prints a table and one JSON line.
"""

from __future__ import annotations  # noqa: I001 (tnctl goes first)

import tnctl  # noqa: F401  first: it caps numpy's OpenBLAS threads before numpy loads, as for the CLI

import argparse
import json
import statistics

import numpy as np
import torch

from tnctl.experiments.control_settings import ControlSettings
from tnctl.sim.model import PlantSpec
from tnctl.experiments.closed_loop import run_control

PLANTS: dict[str, tuple[str, tuple[str, ...]]] = {
    "nominal": ("nominal", ()),
    "changed (paper)": ("changed", ()),
    "m2 0.25 kg": ("nominal", ("body/link2/mass=0.25", "body/link2/inertia=0.00520838")),
    "m2 0.35 kg": ("nominal", ("body/link2/mass=0.35", "body/link2/inertia=0.00729173")),
    "c1 0.03": ("nominal", ("joint/shoulder/damping=0.03",)),
    "heavy (c1 0.01, m2 0.5)": ("heavy", ()),
}


def episode(estimator: str, params: str, sets: tuple[str, ...], seed: int, duration: float) -> dict:
    return run_control(ControlSettings(estimator=estimator, plant=PlantSpec(params, sets), seed=seed, duration=duration)).metrics


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--runs", type=int, default=3, help="latency episodes per estimator")
    args = ap.parse_args()
    torch.set_num_threads(1)

    latency = {}
    for est in ("ukf", "jukf"):
        runs = [episode(est, "changed", (), k, args.duration) for k in range(args.runs)]
        latency[est] = {
            "step_ms_median": statistics.median(r["step_ms_median"] for r in runs),
            "step_ms_p95": statistics.median(r["step_ms_p95"] for r in runs),
            "parts_ms_median": {p: statistics.median(r["timing_ms_median"][p] for r in runs) for p in ("estimator", "hooks", "mpc")},
        }
    print(f"{'estimator + MPC':18}{'step ms median':>16}{'p95':>10}{'estimator':>11}{'hooks':>8}{'mpc':>8}")
    for est, r in latency.items():
        p = r["parts_ms_median"]
        print(f"{est:18}{r['step_ms_median']:>16.3f}{r['step_ms_p95']:>10.3f}{p['estimator']:>11.3f}{p['hooks']:>8.3f}{p['mpc']:>8.3f}")
    print(f"jUKF + MPC / UKF + MPC step: {latency['jukf']['step_ms_median'] / latency['ukf']['step_ms_median']:.2f}x")

    nominal_cost = statistics.median(episode("ukf", "nominal", (), k, args.duration)["cost"] for k in range(args.seeds))
    costs = {}
    for name, (params, sets) in PLANTS.items():
        row = {}
        for est in ("ukf", "jukf"):
            ms = [episode(est, params, sets, k, args.duration) for k in range(args.seeds)]
            row[est] = {"cost_median": statistics.median(m["cost"] for m in ms), "success": sum(m["success"] for m in ms)}
        costs[name] = row
    head = f"episode cost, median of {args.seeds} seeds ({args.duration:g} s from theta1=0.1, theta2=-0.1)"
    print(f"\n{head}; fixed on nominal = {nominal_cost:.3f}")
    print(f"{'plant':26}{'fixed':>10}{'ok':>5}{'adaptive':>10}{'ok':>5}{'adaptive/fixed':>16}{'adaptive/nominal':>18}")
    for name, row in costs.items():
        f, a = row["ukf"], row["jukf"]
        print(
            f"{name:26}{f['cost_median']:>10.3f}{f['success']:>3}/{args.seeds}{a['cost_median']:>10.3f}{a['success']:>3}/{args.seeds}"
            f"{a['cost_median'] / f['cost_median']:>16.3f}{a['cost_median'] / nominal_cost:>18.3f}"
        )
    print(
        json.dumps(
            {
                "bench": "adaptive",
                "seeds": args.seeds,
                "duration_s": args.duration,
                "latency": latency,
                "fixed_nominal_cost": nominal_cost,
                "costs": costs,
            },
            default=float,
        )
    )


if __name__ == "__main__":
    np.set_printoptions(precision=4)
    main()
