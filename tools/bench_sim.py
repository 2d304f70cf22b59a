"""Real-time factor of the plant models on a 12 s episode (median of several runs).

    .venv/bin/python tools/bench_sim.py [--runs 5]

Measures MuJoCo stepping through `tnctl.sim.plant.Plant` (10 RK4 substeps of 1 ms per 10 ms control
step, random piecewise-constant torques), the same through the batched `MujocoDynamics`
(`mujoco.rollout`, 256 episodes at once), and the analytic model integrated with scipy's RK45
(rtol 1e-10, one solve per control interval). Prints a table and one JSON line.
"""

from __future__ import annotations  # noqa: I001 (tnctl goes first)

import tnctl  # noqa: F401  first: it caps numpy's OpenBLAS threads before numpy loads, as for the CLI

import argparse
import json
import statistics
import time

import numpy as np
import torch

from tnctl.sim.analytic import LagrangianModel
from tnctl.sim.dynamics import MujocoDynamics
from tnctl.sim.episode import run_episode
from tnctl.sim.controllers import RandomTorque
from tnctl.sim.model import build
from tnctl.sim.plant import Plant, PlantConfig

EPISODE_S = 12.0


def bench_plant(torques: np.ndarray) -> float:
    plant = Plant(build(), PlantConfig(meas_noise_std=0.002), np.random.default_rng(0))
    it = iter(torques)
    t0 = time.perf_counter()
    run_episode(
        plant, type("C", (), {"reset": lambda s: None, "__call__": lambda s, t, y, x: next(it)})(), np.array([2.0, 0.5, 0, 0]), EPISODE_S
    )
    return time.perf_counter() - t0


def bench_batched(torques: np.ndarray, batch: int) -> float:
    dyn = MujocoDynamics(build())
    x = torch.zeros(batch, 4, dtype=torch.float64)
    x[:, 0] = 2.0
    u = torch.as_tensor(torques, dtype=torch.float64)
    t0 = time.perf_counter()
    for k in range(len(torques)):
        x = dyn.step(x, u[k].expand(batch, 2))
    return (time.perf_counter() - t0) / batch


def bench_rk45(torques: np.ndarray) -> float:
    from tnctl.sim.params import PhysicalParams

    lm = LagrangianModel(PhysicalParams.from_model(build().model))
    t0 = time.perf_counter()
    lm.simulate_rk45(np.array([2.0, 0.5, 0, 0]), torques)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--batch", type=int, default=256)
    args = ap.parse_args()
    n = int(EPISODE_S / 0.01)
    plant = build()
    lo, hi = plant.model.actuator_ctrlrange.T
    ctrl = RandomTorque(lo, hi, np.random.default_rng(1))
    torques = np.array([ctrl(k * 0.01, None, None) for k in range(n)])
    results = {}
    for name, fn in (
        ("mujoco_plant", lambda: bench_plant(torques)),
        ("mujoco_rollout_batched", lambda: bench_batched(torques, args.batch)),
        ("analytic_rk45", lambda: bench_rk45(torques)),
    ):
        times = [fn() for _ in range(args.runs)]
        med = statistics.median(times)
        results[name] = {"seconds_per_episode_median": med, "real_time_factor": EPISODE_S / med, "runs": args.runs}
    print(f"{'model':28}{'s / 12 s episode':>18}{'real-time factor':>18}")
    for name, r in results.items():
        print(f"{name:28}{r['seconds_per_episode_median']:>18.4f}{r['real_time_factor']:>18.1f}")
    ratio = results["mujoco_plant"]["real_time_factor"] / results["analytic_rk45"]["real_time_factor"]
    print(f"MuJoCo plant is {ratio:.1f}x faster than analytic RK45 (same run)")
    print(json.dumps({"bench": "sim", "episode_s": EPISODE_S, **results, "mujoco_over_rk45": ratio}))


if __name__ == "__main__":
    main()
