"""Real-time factor of the plant models on a 12 s episode (median of several runs).

    .venv/bin/python tools/bench_sim.py [--runs 5]

Measures MuJoCo stepping through `tnctl.sim.plant.Plant` (10 RK4 substeps of 1 ms per 10 ms control
step, random piecewise-constant torques), the same through the batched `MujocoDynamics`
(`mujoco.rollout`, 256 episodes at once), and the analytic model integrated with scipy's RK45
(rtol 1e-10, one solve per control interval). Both MuJoCo paths also run with every pipeline stage on (the stages
`tnctl.sim.stages` skips where they cannot act: collision detection, the constraint stage), interleaved with the
skipping runs, their final states asserted equal to the bit. Prints a table, the ratios and one JSON line.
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
from tnctl.sim.stages import SKIPPABLE

EPISODE_S = 12.0


#: The last final state of each MuJoCo path, with and without the skipped stages (they must be equal).
FINAL: dict[str, np.ndarray] = {}


def bench_plant(torques: np.ndarray, all_stages: bool = False) -> float:
    plant = Plant(build(), PlantConfig(meas_noise_std=0.002), np.random.default_rng(0))
    if all_stages:
        plant.model.opt.disableflags &= ~SKIPPABLE
    it = iter(torques)
    t0 = time.perf_counter()
    ep = run_episode(
        plant, type("C", (), {"reset": lambda s: None, "__call__": lambda s, t, y, x: next(it)})(), np.array([2.0, 0.5, 0, 0]), EPISODE_S
    )
    took = time.perf_counter() - t0
    FINAL[f"plant{all_stages}"] = ep.true_state[-1]
    return took


def bench_batched(torques: np.ndarray, batch: int, all_stages: bool = False) -> float:
    dyn = MujocoDynamics(build())
    if all_stages:
        dyn.model.opt.disableflags &= ~SKIPPABLE
    x = torch.zeros(batch, 4, dtype=torch.float64)
    x[:, 0] = 2.0
    u = torch.as_tensor(torques, dtype=torch.float64)
    t0 = time.perf_counter()
    for k in range(len(torques)):
        x = dyn.step(x, u[k].expand(batch, 2))
    took = (time.perf_counter() - t0) / batch
    FINAL[f"rollout{all_stages}"] = x.numpy()
    return took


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
    benches = {
        "mujoco_plant": lambda: bench_plant(torques),
        "mujoco_plant_all_stages": lambda: bench_plant(torques, all_stages=True),
        "mujoco_rollout_batched": lambda: bench_batched(torques, args.batch),
        "mujoco_rollout_batched_all_stages": lambda: bench_batched(torques, args.batch, all_stages=True),
        "analytic_rk45": lambda: bench_rk45(torques),
    }
    times: dict[str, list[float]] = {name: [] for name in benches}
    for _ in range(args.runs):  # interleaved: the ratios compare runs of the same moment
        for name, fn in benches.items():
            times[name].append(fn())
    for path in ("plant", "rollout"):
        assert np.array_equal(FINAL[f"{path}False"], FINAL[f"{path}True"]), f"{path}: skipping stages changed the numbers"
    results = {}
    for name, ts in times.items():
        med = statistics.median(ts)
        results[name] = {"seconds_per_episode_median": med, "real_time_factor": EPISODE_S / med, "runs": args.runs}
    print(f"{'model':28}{'s / 12 s episode':>18}{'real-time factor':>18}")
    for name, r in results.items():
        print(f"{name:28}{r['seconds_per_episode_median']:>18.4f}{r['real_time_factor']:>18.1f}")
    ratio = results["mujoco_plant"]["real_time_factor"] / results["analytic_rk45"]["real_time_factor"]
    print(f"MuJoCo plant is {ratio:.1f}x faster than analytic RK45 (same run)")
    skipped = {
        path: results[f"mujoco_{path}"]["seconds_per_episode_median"] / results[f"mujoco_{path}_all_stages"]["seconds_per_episode_median"]
        for path in ("plant", "rollout_batched")
    }
    print(f"skipped stages: the plant takes {skipped['plant']:.2f}x, the batched rollout {skipped['rollout_batched']:.2f}x the time of")
    print("every stage on (the final states equal to the bit)")
    print(json.dumps({"bench": "sim", "episode_s": EPISODE_S, **results, "mujoco_over_rk45": ratio, "skipped_over_all_stages": skipped}))


if __name__ == "__main__":
    main()
