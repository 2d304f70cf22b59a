"""The control step against the number of joints: planar chains of 1 to 4 links, every joint driven.

    .venv/bin/python tools/bench_joints.py [--links 1,2,3,4] [--runs 3] [--duration 3]

For each chain (`tools/example_files.chain`: links of 0.3 m and 0.3 kg down to 0.15 m and 0.15 kg, motors of 4 N m
down to 1 N m, encoders of 0.002 rad), from 0.05 rad off upright at rest, `--runs` closed-loop episodes of
`--duration` s on its MuJoCo plant for each controller:

- `design MPC`: the MPC on the design model (MuJoCo's own step, finite differences: `--controller mpc-analytic`),
  true state;
- `rigid MPC + UKF`: the MPC on the rigid-body model with the file's parameters (the structure `train --structure
  rigid` identifies), the UKF from the encoders;
- `TN-MPC + UKF`: the MPC on a Tustin-Net of the chain's size (hidden 100, as the shipped net; untrained, so the
  episode replays the rigid run's measurements open loop: the step's operations are a trained net's).

Prints the median control step (estimator + MPC, ms; the median over runs of each episode's median) per chain and
controller, and one JSON line. The control period is 10 ms.
"""

from __future__ import annotations  # noqa: I001 (tnctl goes first)

import tnctl  # noqa: F401  first: it caps numpy's OpenBLAS threads before numpy loads, as for the CLI

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import example_files

CONTROLLERS = ("design MPC", "rigid MPC + UKF", "TN-MPC + UKF")


def chain_file(links: int, folder: Path) -> Path:
    scale = [1.0, 0.8, 0.65, 0.5][:links]
    spec = [(0.3 * s, 0.3 * s, 0.15 * s, 0.002 * s**3) for s in scale]
    path = folder / f"chain{links}.xml"
    path.write_text(example_files.chain(f"chain{links}", spec, list(range(links)), [4.0 * s for s in scale], noise=0.002))
    return path


def step_ms(trace) -> float:
    from tnctl.control.controllers import TIMING_PARTS

    timing = trace.arrays()["timing"]
    return float(np.median(timing[:, TIMING_PARTS.index("step")])) * 1e3


def run(links: int, folder: Path, duration: float, seed: int) -> dict[str, float]:
    from tnctl.control.assembly import assemble
    from tnctl.models.rigid import RigidConfig, RigidModel
    from tnctl.models.rigid_terms import file_parameters
    from tnctl.models.tustin import TustinConfig, TustinNet
    from tnctl.sim.design import design_dynamics
    from tnctl.sim.episode import run_episode
    from tnctl.sim.model import PlantSpec, build
    from tnctl.sim.plant import Plant, PlantConfig

    torch.manual_seed(seed)
    pm = build(PlantSpec(mechanism=str(chain_file(links, folder))))
    mech = pm.mechanism
    x0 = np.zeros(2 * links)
    x0[0] = 0.05
    out = {}
    plant = Plant(pm, PlantConfig(meas_noise_std=0.0), np.random.default_rng(seed))
    design, _ = assemble(design_dynamics(pm), mech, np.zeros(links), "none")  # true state
    run_episode(plant, design, x0, duration)
    out["design MPC"] = step_ms(design.trace)
    rigid = RigidModel(RigidConfig.for_model(pm.model, mech), file_parameters(pm.model))
    ctrl, _ = assemble(rigid, mech, np.zeros(links), "ukf")
    plant = Plant(pm, PlantConfig(), np.random.default_rng(seed))
    ep = run_episode(plant, ctrl, x0, duration)
    out["rigid MPC + UKF"] = step_ms(ctrl.trace)
    scale = tuple(float(v) for v in mech.torque_max)
    net = TustinNet(TustinConfig(n_dof=links, n_u=links, hidden=100, torque_scale=scale)).double().eval()
    with torch.no_grad():  # its head shifted so that upright at rest holds with zero torque: a target to balance
        up = torch.zeros(1, 2 * links, dtype=torch.float64)
        net.head.bias -= net.head(net.features(up, torch.zeros(1, links, dtype=torch.float64)))[0]
    ctrl, _ = assemble(net, mech, np.zeros(links), "ukf")
    ctrl.reset()
    for k in range(len(ep.torque)):  # the rigid run's measurements, open loop: an untrained net's plan is no matter here
        ctrl(k * 0.01, ep.measurement[k], ep.true_state[k])
    out["TN-MPC + UKF"] = step_ms(ctrl.trace)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--links", default="1,2,3,4")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--duration", type=float, default=3.0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    table: dict[int, dict[str, float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for links in (int(v) for v in args.links.split(",")):
            runs = [run(links, Path(tmp), args.duration, seed) for seed in range(args.runs)]
            table[links] = {c: round(statistics.median(r[c] for r in runs), 3) for c in CONTROLLERS}
            print(f"{links} link{'s' if links > 1 else ''}: " + ", ".join(f"{c} {v:.2f} ms" for c, v in table[links].items()), flush=True)
    print(f"\n{'links':>5} " + " ".join(f"{c:>16}" for c in CONTROLLERS))
    for links, row in table.items():
        print(f"{links:>5} " + " ".join(f"{row[c]:>13.2f} ms" for c in CONTROLLERS))
    print(json.dumps({"step_ms_median": table, "runs": args.runs, "duration_s": args.duration}))


if __name__ == "__main__":
    main()
