"""How far from upright each controller still balances a mechanism: success out of N random starts per radius.

    .venv/bin/python tools/region_of_attraction.py --mechanism acrobot --model assets/models/tn_acrobot \
        [--radii 0.005,0.01,0.02,0.03] [--starts 10] [--controllers mpc,lqr] [--params nominal] [--workers 2]

Each start is at rest, its joint angles a random direction scaled to the radius (the 2-norm of the
angle vector, rad), seeded per start. A start succeeds when `tnctl control`'s success rule holds
(inside the band for the last second) and at the end every angle is within `--angle-tol` of upright
(0.02 rad by default) and every velocity within 0.1 rad/s, with every commanded torque within the
limits. `mpc` is the MPC on `--model` (a Tustin-Net or a rigid-body model) with the UKF from measured positions
only (`--estimator` to change it),
`lqr` the full-state LQR on the true model, `mpc-analytic` the MPC on the true model. Prints a table of
successes per radius and controller, the largest radius with every start a success, the median control
step time, and one JSON line.
"""

from __future__ import annotations  # noqa: I001 (tnctl goes first)

import tnctl  # noqa: F401  first: it caps numpy's OpenBLAS threads before numpy loads, as for the CLI

import argparse
import json
from concurrent.futures import ProcessPoolExecutor

import numpy as np


def start(n: int, radius: float, seed: int) -> tuple[float, ...]:
    """A state at rest whose angle vector has 2-norm `radius`, in a seeded random direction."""
    d = np.random.default_rng([seed, 17]).standard_normal(n)
    return tuple(float(v) for v in np.concatenate([radius * d / np.linalg.norm(d), np.zeros(n)]))


def settings(job: tuple):  # -> ControlSettings (imported late: the pool's workers import it themselves)
    """The `ControlSettings` of one start: `job` is (controller, estimator, mechanism, params, model, x0, seed,
    duration, angle_tol)."""
    from tnctl.control.mpc_config import MPCConfig
    from tnctl.experiments.control_settings import ControlSettings
    from tnctl.sim.model import PlantSpec, build

    controller, estimator, mechanism, params, model, x0, seed, duration, _ = job
    n = len(x0) // 2
    m = build(PlantSpec(mechanism=mechanism)).mechanism.m
    return ControlSettings(
        controller=controller, estimator=estimator if controller == "mpc" else "ukf", model=model if controller == "mpc" else None,
        plant=PlantSpec(params=params, mechanism=mechanism), init=x0, target=(0.0,) * n, duration=duration, seed=seed,
        mpc=MPCConfig.for_mechanism(n, m),
    )  # fmt: skip


def judged(met: dict, angle_tol: float) -> dict:
    """One start's row from its episode's metrics (the rule in the module's docstring)."""
    final = np.array(list(met["final_error"].values()))
    ok = bool(met["success"] and np.all(np.abs(final) <= angle_tol) and met["torques_within_limits"])
    return {"success": ok, "step_ms": met["step_ms_median"], "final": final.tolist(), "reason": met["failure_reason"]}


def episode(job: tuple) -> dict:
    """One start's row, its episode run alone (what `main` maps over its workers: the step time is the episode's own)."""
    import torch

    from tnctl.experiments.closed_loop import run_control

    torch.set_num_threads(1)
    return judged(run_control(settings(job)).metrics, job[-1])


def episodes(jobs: list[tuple]) -> list[dict]:
    """The rows of `jobs`, their episodes run as one lockstep batch (`run_controls`: each equals its episode run
    alone, tests/test_lockstep.py); 10 pendubot starts on a rigid-body model took 13.9 s one by one, 4.1 s batched."""
    import torch

    from tnctl.experiments.closed_loop import run_controls

    torch.set_num_threads(1)
    results = run_controls([settings(j) for j in jobs])
    return [judged(r.metrics, j[-1]) for r, j in zip(results, jobs, strict=True)]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--mechanism", default="acrobot")
    p.add_argument("--params", default="nominal")
    p.add_argument("--model", default=None, help="Tustin-Net folder for the mpc controller")
    p.add_argument("--controllers", default="mpc,lqr")
    p.add_argument("--estimator", default="ukf")
    p.add_argument("--radii", default="0.005,0.01,0.02,0.03")
    p.add_argument("--starts", type=int, default=10)
    p.add_argument("--duration", type=float, default=5.0)
    p.add_argument("--angle-tol", type=float, default=0.02)
    p.add_argument("--workers", type=int, default=2)
    args = p.parse_args()
    from tnctl.sim.model import PlantSpec, build

    n = build(PlantSpec(mechanism=args.mechanism)).mechanism.n
    radii = [float(r) for r in args.radii.split(",")]
    controllers = args.controllers.split(",")
    cells = [(c, r, k) for c in controllers for r in radii for k in range(args.starts)]
    jobs = [
        (c, args.estimator, args.mechanism, args.params, args.model, start(n, r, k), k, args.duration, args.angle_tol) for c, r, k in cells
    ]
    with ProcessPoolExecutor(args.workers) as pool:
        results = list(pool.map(episode, jobs))
    successes = {(c, r): 0 for c in controllers for r in radii}
    steps: dict[str, list[float]] = {c: [] for c in controllers}
    for (c, r, _k), res in zip(cells, results, strict=True):
        successes[(c, r)] += int(res["success"])
        steps[c].append(res["step_ms"])
    label = {"mpc": f"MPC on --model + {args.estimator.upper()}", "lqr": "LQR (true model)", "mpc-analytic": "MPC (true model)"}
    print(f"{args.mechanism} ({args.params}): successes of {args.starts} starts at rest per angle radius (rad); "
          f"success = band for 1 s and every angle within {args.angle_tol:g} rad at the end")  # fmt: skip
    print(f"{'controller':22}" + "".join(f"{r:>9g}" for r in radii) + f"{'largest':>10}{'step ms':>10}")
    out: dict[str, dict] = {}
    for c in controllers:
        counts = [successes[(c, r)] for r in radii]
        full = [r for r, k in zip(radii, counts, strict=True) if k == args.starts]
        largest = max(full) if full else None
        step = float(np.median(steps[c]))
        print(f"{label.get(c, c):22}" + "".join(f"{k:>9d}" for k in counts) + f"{largest if largest is not None else '-':>10}{step:>10.3f}")
        out[c] = {"successes": dict(zip(map(str, radii), counts, strict=True)), "largest_radius_all": largest, "step_ms_median": step}
    print(json.dumps({"mechanism": args.mechanism, "params": args.params, "model": args.model, "starts": args.starts, "controllers": out}))


if __name__ == "__main__":
    main()
