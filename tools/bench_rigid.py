"""The control step on an identified rigid-body model against the Tustin-Net's, side by side in one run.

    .venv/bin/python tools/bench_rigid.py [--runs 5] [--duration 3] [--only acrobot,...]

Scenarios: the double pendulum and the cart double pendulum with their shipped Tustin-Nets and with rigid-body models
identified from `make model`'s data recipe (`--dp-model`, `--cart-model`), and the acrobot and the pendubot with
their shipped rigid-body models (no Tustin-Net balances them). Each episode is `tnctl control`'s closed loop (UKF +
MPC from the mechanism's start, in process, one torch thread); the scenarios alternate, run by run, so that a
loaded machine loads them alike. Prints per scenario the median over runs of the episodes' median step time, its
ratio to the double pendulum's Tustin-Net step of the same runs, and one JSON line.
"""

from __future__ import annotations  # noqa: I001 (tnctl goes first)

import tnctl  # noqa: F401  first: it caps numpy's OpenBLAS threads before numpy loads, as for the CLI

import argparse
import json
import statistics


def scenarios(args: argparse.Namespace) -> dict[str, tuple[str, str | None]]:
    """name -> (mechanism, model folder; None: the shipped one)."""
    out = {
        "double_pendulum tn": ("double_pendulum", None),
        "double_pendulum rigid": ("double_pendulum", args.dp_model),
        "cart tn": ("cart_double_pendulum", None),
        "cart rigid": ("cart_double_pendulum", args.cart_model),
        "acrobot rigid": ("acrobot", None),
        "pendubot rigid": ("pendubot", None),
    }
    if args.only:
        keep = args.only.split(",")
        out = {k: v for k, v in out.items() if any(k.startswith(w) for w in keep) or k == "double_pendulum tn"}
    return out


def step_ms(mechanism: str, model: str | None, duration: float, seed: int) -> float:
    import torch

    from tnctl.experiments.closed_loop import run_control
    from tnctl.experiments.control_settings import ControlSettings
    from tnctl.sim.model import PlantSpec

    torch.set_num_threads(1)
    settings = ControlSettings(plant=PlantSpec(mechanism=mechanism), model=model, duration=duration, seed=seed, **start_of(mechanism))
    return float(run_control(settings).metrics["step_ms_median"])


def start_of(mechanism: str) -> dict:
    """The mechanism's default start and upright target, sized to it (as `tnctl control` gives them)."""
    from tnctl.control.mpc_config import MPCConfig
    from tnctl.sim.model import PlantSpec, build

    mech = build(PlantSpec(mechanism=mechanism)).mechanism
    kw = {"init": tuple(mech.start), "target": (0.0,) * mech.n, "mpc": MPCConfig.for_mechanism(mech.n, mech.m)}
    if mechanism == "cart_double_pendulum":  # the docs' cart weights (docs/plant.md)
        kw["mpc"] = MPCConfig.for_mechanism(mech.n, mech.m, r=(1e-4,))
    return kw


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--duration", type=float, default=3.0)
    p.add_argument("--dp-model", default="runs/models/rigid_dp", help="the double pendulum's rigid-body model folder")
    p.add_argument("--cart-model", default="runs/models/rigid_cart", help="the cart double pendulum's rigid-body model folder")
    p.add_argument("--only", help="comma-separated scenario prefixes (the double pendulum's Tustin-Net always runs)")
    args = p.parse_args()
    cases = scenarios(args)
    times: dict[str, list[float]] = {k: [] for k in cases}
    for run in range(args.runs):
        for name, (mechanism, model) in cases.items():
            times[name].append(step_ms(mechanism, model, args.duration, seed=run))
    base = statistics.median(times["double_pendulum tn"])
    print(f"control step (UKF + MPC), median over {args.runs} runs of each episode's median")
    print(f"{'scenario':26s} {'step ms':>9s} {'/ dp tn':>8s}")
    result = {}
    for name, values in times.items():
        med = statistics.median(values)
        result[name] = {"step_ms_median": round(med, 4), "ratio_to_dp_tn": round(med / base, 3), "runs": [round(v, 4) for v in values]}
        print(f"{name:26s} {med:9.3f} {med / base:8.2f}")
    print(json.dumps({"bench": "rigid", "runs": args.runs, "duration": args.duration, "scenarios": result}))


if __name__ == "__main__":
    main()
