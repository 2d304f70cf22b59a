"""Adaptation on a changed plant: the fixed and the adapting learned models, Tustin-Net and rigid-body, side by side.

    .venv/bin/python tools/compare_adaptation.py --dp-model runs/models/rigid_dp [--seeds 3] [--duration 10]

Scenarios (each `tnctl control`'s closed loop in process, UKF or jUKF from measured angles, the plant `--params
changed`):

* the paper's: the double pendulum tracking 0.7/-1.4 rad (the demo), with the shipped Tustin-Net (the jUKF adapts
  its head) and with a rigid-body model identified from `make model`'s data (`--dp-model`; the jUKF adapts its
  physical quantities, every one not 0);
* the acrobot's: from 0.05 rad off upright at rest, with its shipped rigid-body model; beside it the LQR on the true
  model designed for the nominal plant (`--plant-set`s of the changed one) and for the changed plant itself.

Prints per scenario and controller the successes over `--seeds`, the median cost and, for a physical jUKF, the
adapted factors at the end (on the identified values) against the changed file's (its value over the nominal file's,
the largest entry of a vector); then one JSON line.
"""

from __future__ import annotations  # noqa: I001 (tnctl goes first)

import tnctl  # noqa: F401  first: it caps numpy's OpenBLAS threads before numpy loads, as for the CLI

import argparse
import json
import statistics
from dataclasses import replace
from typing import Any


def acrobot_changed_sets() -> tuple[str, ...]:
    """The acrobot's changed parameter set as `--plant-set`s (the plant changed, the controller's design nominal)."""
    from tnctl.sim.model import PlantSpec

    return tuple(ov.key + "=" + ov.value for ov in PlantSpec(params="changed", mechanism="acrobot").overrides())


def cases(dp_model: str | None) -> dict[str, dict[str, Any]]:
    """name -> ControlSettings fields."""
    from tnctl.control.mpc_config import MPCConfig

    dp = {"params": "changed", "target": (0.7, -1.4)}
    acro = {"mechanism": "acrobot", "init": (0.05, 0.0, 0.0, 0.0), "mpc": MPCConfig.for_mechanism(2, 1)}
    out: dict[str, dict[str, Any]] = {
        "double_pendulum tn ukf": {**dp, "estimator": "ukf"},
        "double_pendulum tn jukf": {**dp, "estimator": "jukf"},
    }
    if dp_model:
        out |= {
            "double_pendulum rigid ukf": {**dp, "estimator": "ukf", "model": dp_model},
            "double_pendulum rigid jukf": {**dp, "estimator": "jukf", "model": dp_model},
        }
    return out | {
        "acrobot rigid ukf": {**acro, "params": "changed", "estimator": "ukf"},
        "acrobot rigid jukf": {**acro, "params": "changed", "estimator": "jukf"},
        "acrobot lqr, nominal design": {**acro, "controller": "lqr", "plant_sets": acrobot_changed_sets()},
        "acrobot lqr, changed design": {**acro, "controller": "lqr", "params": "changed"},
    }


def run(fields: dict[str, Any], seed: int, duration: float) -> dict[str, Any]:
    import torch

    from tnctl.experiments.closed_loop import build_controller, run_control
    from tnctl.experiments.control_settings import ControlSettings

    torch.set_num_threads(1)
    from tnctl.sim.model import PlantSpec

    plant = {k: v for k, v in fields.items() if k in ("params", "sets", "mechanism")}
    rest = {k: v for k, v in fields.items() if k not in plant}
    settings = replace(ControlSettings(plant=PlantSpec(**plant), **rest), seed=seed, duration=duration)
    controller = build_controller(settings, settings.design_plant())
    result = run_control(settings, controller=controller)
    out = {"success": bool(result.metrics["success"]), "cost": result.metrics.get("cost")}
    factors = getattr(getattr(controller[0], "estimator", None), "factors", None)
    if callable(factors):
        out["adapted"] = factors()
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--dp-model", default=None, help="a rigid-body model of the double pendulum (tnctl train --structure rigid)")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--duration", type=float, default=10.0)
    args = p.parse_args()
    from tnctl.sim.model import PlantSpec, build
    from tnctl.sim.scaling import nominal

    table: dict[str, Any] = {}
    for name, fields in cases(args.dp_model).items():
        runs = [run(fields, seed, args.duration) for seed in range(args.seeds)]
        costs = [r["cost"] for r in runs if r["cost"] is not None]
        row: dict[str, Any] = {"successes": sum(r["success"] for r in runs), "runs": len(runs)}
        row["cost_median"] = statistics.median(costs) if costs else None
        if "adapted" in runs[0]:
            mechanism = fields.get("mechanism", "double_pendulum")
            changed, before = build(PlantSpec(params="changed", mechanism=mechanism)), build(PlantSpec(mechanism=mechanism))
            row["adapted"] = {k: statistics.median(r["adapted"][k] for r in runs) for k in runs[0]["adapted"]}
            truth: dict[str, float | None] = {}
            for key in row["adapted"]:
                quantity, _, element = key.partition(":")
                kind = "joint" if quantity in ("damping", "armature", "frictionloss") else "body"
                new, old = (abs(nominal(p, f"{kind}/{element}/{quantity}")).max() for p in (changed, before))
                truth[key] = float(new / old) if old > 0 else None
            row["changed_file"] = truth
        table[name] = row
        cost = "-" if row["cost_median"] is None else f"{row['cost_median']:.1f}"
        print(f"{name:32} {row['successes']}/{row['runs']} succeed, median cost {cost}")
        for key, value in row.get("adapted", {}).items():
            file = row["changed_file"][key]
            print(f"{'':34}{key:22} factor {value:.4g}   changed file {'(0 in the file)' if file is None else f'{file:.4g}'}")
    print(json.dumps({"bench": "compare_adaptation", "seeds": args.seeds, "duration": args.duration, "cases": table}))


if __name__ == "__main__":
    main()
