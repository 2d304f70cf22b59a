"""A learned model's linearisation at a target against the true model's: what a balancing controller designs on.

    .venv/bin/python tools/compare_linearization.py --model DIR [--mechanism acrobot] [--target shoulder=0,elbow=0]

Central differences of one control period of the model (a Tustin-Net as `AdaptedTN`, the MPC's model, or a
rigid-body model) and of the
design model (`tnctl.sim.design`: MuJoCo's equations, or the double pendulum's Lagrangian model) at the target
at rest with its holding torque. Prints both `(Ad, Bd)`, the one-step drift of the net there, the
eigenvalue magnitudes of each `Ad`, and the spectral radius of the true plant's linearisation under the
LQR designed on the net's (below 1: that LQR would balance the true plant near the target); one JSON line.
"""

from __future__ import annotations  # noqa: I001 (tnctl goes first)

import tnctl  # noqa: F401  first: it caps numpy's OpenBLAS threads before numpy loads, as for the CLI

import argparse
import json

import numpy as np
import torch

from tnctl.sim.design import design_model, discrete_linearization
from tnctl.sim.lqr import LQRConfig, dlqr
from tnctl.sim.model import PlantSpec, build
from tnctl.cli.options import parse_target
from tnctl.models.adapted import AdaptedTN
from tnctl.models.checkpoint import check_mechanism, load_model, read_config
from tnctl.models.tustin import TustinNet


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", required=True)
    p.add_argument("--mechanism", default="acrobot")
    p.add_argument("--params", default="nominal")
    p.add_argument("--target", default="")
    p.add_argument("--eps", type=float, default=1e-5)
    args = p.parse_args()
    pm = build(PlantSpec(params=args.params, mechanism=args.mechanism))
    mech = pm.mechanism
    check_mechanism(read_config(args.model), mech.record(), f"model {args.model}")
    loaded = load_model(args.model, n_dof=mech.n, n_u=mech.m)
    net = AdaptedTN(loaded) if isinstance(loaded, TustinNet) else loaded  # a rigid-body model as the MPC takes it
    theta = np.array(parse_target(args.target, mech))
    truth = design_model(pm)
    u_ss = truth.holding_torque(theta)
    x0 = np.concatenate([theta, np.zeros(mech.n)])
    ad, bd = discrete_linearization(truth, x0, u_ss, 0.01)

    def step(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return net.step(torch.from_numpy(x)[None], torch.from_numpy(u)[None])[0].numpy()

    h = args.eps
    a = np.stack([(step(x0 + h * e, u_ss) - step(x0 - h * e, u_ss)) / (2 * h) for e in np.eye(2 * mech.n)], axis=1)
    b = np.stack([(step(x0, u_ss + h * e) - step(x0, u_ss - h * e)) / (2 * h) for e in np.eye(mech.m)], axis=1)
    q, r = LQRConfig().weights(mech.n, mech.m)
    gain, _ = dlqr(a, b, q, r)
    rho = float(np.max(np.abs(np.linalg.eigvals(ad - bd @ gain))))
    drift = step(x0, u_ss) - x0
    np.set_printoptions(precision=5, suppress=True, linewidth=120)
    print(f"{mech.describe()} at {args.target or 'upright'} (holding torque {u_ss.tolist()} N m)")
    print("true Ad\n", ad, "\nnet Ad\n", a)
    print("true Bd\n", bd.T, "\nnet Bd\n", b.T)
    print("net one-step drift at the target:", drift)
    print("|eig| true:", np.sort(np.abs(np.linalg.eigvals(ad)))[::-1], " net:", np.sort(np.abs(np.linalg.eigvals(a)))[::-1])
    print(f"true plant under the LQR designed on the net: spectral radius {rho:.4f} ({'stable' if rho < 1 else 'UNSTABLE'})")
    print(json.dumps({"model": args.model, "mechanism": mech.name, "bd_true": bd.tolist(), "bd_net": b.tolist(),
                      "drift": drift.tolist(), "lqr_on_net_rho_true": rho}))  # fmt: skip


if __name__ == "__main__":
    main()
