"""How accurate a learned model must be for a balancing controller designed on it to hold the true plant.

    .venv/bin/python tools/model_accuracy.py [--mechanism acrobot] [--target shoulder=0] [--errors 0.01,0.03,0.1]

A controller designed on a learned model sees the model's linearisation at the target, not the
plant's. This measures how much error in that linearisation the design tolerates, independently of
any learning: the true discrete linearisation `(Ad, Bd)` at the target (`tnctl.sim.design`, one control
period) is perturbed entry by entry, `(Ad - I)` and `Bd` each times `(1 + e N(0, 1))`, the LQR is
designed on the perturbed pair (`LQRConfig`'s default weights for the mechanism's size), and the
true linearisation is closed with that gain. Prints, per relative error `e`, the fraction of
`--samples` perturbations whose closed loop is stable (spectral radius below 1); then, for the
largest entries one at a time, the smallest relative error (either sign) that makes it unstable;
and one JSON line. The TN-MPC's terminal cost and its plan near the target are this LQR's
(docs/control.md), so a model needs at least this accuracy at the target to balance the plant.
"""

from __future__ import annotations  # noqa: I001 (tnctl goes first)

import tnctl  # noqa: F401  first: it caps numpy's OpenBLAS threads before numpy loads, as for the CLI

import argparse
import json

import numpy as np

from tnctl.sim.design import design_model, discrete_linearization
from tnctl.sim.errors import ConfigError
from tnctl.sim.lqr import LQRConfig, dlqr
from tnctl.sim.model import PlantSpec, build
from tnctl.cli.options import parse_target


def closed_loop_radius(ad: np.ndarray, bd: np.ndarray, a_design: np.ndarray, b_design: np.ndarray, q: np.ndarray, r: np.ndarray) -> float:
    """Spectral radius of the true `(ad, bd)` under the LQR designed on `(a_design, b_design)` (inf if none exists)."""
    try:
        gain, _ = dlqr(a_design, b_design, q, r)
    except (np.linalg.LinAlgError, ValueError):
        return float("inf")
    return float(np.max(np.abs(np.linalg.eigvals(ad - bd @ gain))))


def single_entry_tolerance(ad: np.ndarray, bd: np.ndarray, q: np.ndarray, r: np.ndarray, which: str, i: int, j: int) -> float | None:
    """Smallest relative error of one entry (of `Ad - I` or of `Bd`) that destabilises, either sign; None above 50 %."""
    for e in np.linspace(0.001, 0.5, 500):
        for sign in (1.0, -1.0):
            a, b = ad.copy(), bd.copy()
            if which == "A":
                a[i, j] += sign * e * (ad[i, j] - float(i == j))
            else:
                b[i, j] *= 1.0 + sign * e
            if closed_loop_radius(ad, bd, a, b, q, r) >= 1.0:
                return float(e)
    return None


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--mechanism", default="acrobot")
    p.add_argument("--params", default="nominal")
    p.add_argument("--target", default="", help="JOINT=value,... (default upright)")
    p.add_argument("--errors", default="0.01,0.03,0.1,0.3", help="relative errors to sample")
    p.add_argument("--samples", type=int, default=500)
    p.add_argument("--entries", type=int, default=6, help="how many of the largest entries to test one at a time")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()

    pm = build(PlantSpec(params=args.params, mechanism=args.mechanism))
    mech = pm.mechanism
    truth = design_model(pm)
    theta = np.array(parse_target(args.target, mech))
    x0 = np.concatenate([theta, np.zeros(mech.n)])
    ad, bd = discrete_linearization(truth, x0, truth.holding_torque(theta), 0.01)
    q, r = LQRConfig().weights(mech.n, mech.m)
    nominal = closed_loop_radius(ad, bd, ad, bd, q, r)
    print(f"{mech.describe()}, at {args.target or 'upright'}: open-loop spectral radius "
          f"{np.max(np.abs(np.linalg.eigvals(ad))):.4f}, under its own LQR {nominal:.4f}")  # fmt: skip

    rng = np.random.default_rng(args.seed)
    stable: dict[str, float] = {}
    print("relative error | stable fraction of the LQR designed on the perturbed model")
    for e in (float(v) for v in args.errors.split(",")):
        ok = 0
        for _ in range(args.samples):
            a = np.eye(2 * mech.n) + (ad - np.eye(2 * mech.n)) * (1.0 + e * rng.standard_normal(ad.shape))
            b = bd * (1.0 + e * rng.standard_normal(bd.shape))
            ok += closed_loop_radius(ad, bd, a, b, q, r) < 1.0
        stable[f"{e:g}"] = ok / args.samples
        print(f"{e:14.3g} | {ok / args.samples:.3f}")

    # The entries that carry the dynamics: the velocity rows of Ad - I (gravity, coupling, damping) and of Bd.
    labels = mech.state_fields
    cands = [("A", i, j, abs(ad[i, j] - float(i == j))) for i in range(mech.n, 2 * mech.n) for j in range(2 * mech.n)]
    cands += [("B", i, j, abs(bd[i, j])) for i in range(mech.n, 2 * mech.n) for j in range(mech.m)]
    cands.sort(key=lambda c: -c[3])
    tolerance = {}
    print("entry (row <- column) | value | smallest destabilising relative error")
    for which, i, j, _ in cands[: args.entries]:
        col = labels[j] if which == "A" else mech.actuator_names[j]
        name = f"{which}[{labels[i]} <- {col}]"
        value = ad[i, j] - float(i == j) if which == "A" else bd[i, j]
        tol = single_entry_tolerance(ad, bd, q, r, which, i, j)
        tolerance[name] = tol
        print(f"{name:40s} | {value:+.4g} | {'> 0.5' if tol is None else f'{tol:.3f}'}")
    print(json.dumps({"mechanism": mech.name, "target": args.target or "upright", "nominal_rho": nominal,
                      "stable_fraction": stable, "single_entry_tolerance": tolerance, "samples": args.samples}))  # fmt: skip


if __name__ == "__main__":
    try:
        main()
    except (ConfigError, ValueError) as err:  # a bad --mechanism, --target or --errors: one line, as the CLI does
        raise SystemExit(f"model_accuracy: {err}") from None
