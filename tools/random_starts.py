"""Regulation from random starts in a box around upright: successes, the positions' extremes, end-stop hits.

    .venv/bin/python tools/random_starts.py --mechanism cart_double_pendulum --model DIR \
        --box cart=0.3,hinge1=0.05,hinge2=0.05 [--starts 10] [--estimator ukf|ekf|jukf|none] [--params changed] \
        [--r 1e-4] [--horizon 5] [--no-state-constraints] [--workers 2]

Each start is at rest, every joint named in `--box` uniform within +-its half-width of upright (the
others at 0), seeded per start. The controller is `tnctl control`'s TN-MPC (`--controller mpc-analytic` for
the MPC on the true model) with the file's joint ranges as state bounds, as on the command line, unless
`--no-state-constraints`. A start succeeds when `control`'s success rule holds (inside the band for the last
second, no end stop reached) with every commanded torque within the limits. Prints each start, the
successes, the largest excursion of each joint, the largest end-stop violation and the median control step
time, and one JSON line.
"""

from __future__ import annotations  # noqa: I001 (tnctl goes first)

import tnctl  # noqa: F401  first: it caps numpy's OpenBLAS threads before numpy loads, as for the CLI

import argparse
import json
from concurrent.futures import ProcessPoolExecutor

import numpy as np


def start(box: dict[int, float], n: int, seed: int) -> tuple[float, ...]:
    """A state at rest, joint `j` uniform within +-`box[j]` (seeded)."""
    rng = np.random.default_rng([seed, 23])
    x = np.zeros(2 * n)
    for j, half in sorted(box.items()):
        x[j] = rng.uniform(-half, half)
    return tuple(float(v) for v in x)


def episode(job: dict) -> dict:
    import torch

    from tnctl.control.mpc_config import MPCConfig
    from tnctl.experiments.closed_loop import run_control
    from tnctl.experiments.control_settings import ControlSettings
    from tnctl.sim.design import design_dynamics
    from tnctl.sim.model import PlantSpec, build

    torch.set_num_threads(1)
    mech = build(PlantSpec(params=job["params"], mechanism=job["mechanism"])).mechanism
    ranges = np.array(mech.ranges, dtype=float).reshape(mech.n, 2)
    bounded = not job["no_state_constraints"] and bool(np.isfinite(ranges).any())
    mpc = MPCConfig.for_mechanism(
        mech.n, mech.m, horizon=job["horizon"], r=(job["r"],) * mech.m,
        **({"state_lo": tuple(ranges[:, 0]), "state_hi": tuple(ranges[:, 1])} if bounded else {}),
    )  # fmt: skip
    design = job["model"] == "design"
    plant = PlantSpec(params=job["params"], mechanism=job["mechanism"], meas_noise=job["meas_noise"])
    settings = ControlSettings(
        controller=job["controller"], estimator=job["estimator"], model=None if design else job["model"], plant=plant,
        init=job["x0"], target=(0.0,) * mech.n, duration=job["duration"], seed=job["seed"], mpc=mpc,
    )  # fmt: skip
    # `--model design`: the estimator and the MPC on the design model itself (MuJoCo's equations), what learning can at best give.
    result = run_control(
        settings, tn=design_dynamics(build(PlantSpec(params=job["params"], mechanism=job["mechanism"]))) if design else None
    )
    met = result.metrics
    pos = result.episode.true_state[:, : mech.n]
    return {
        "x0": job["x0"][: mech.n], "success": bool(met["success"] and met["torques_within_limits"]),
        "reason": met["failure_reason"], "max_abs": np.abs(pos).max(axis=0).tolist(), "end_stop": met["end_stop_violation"],
        "step_ms": met["step_ms_median"], "settle_s": met["settle_time_s"],
    }  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--mechanism", default="cart_double_pendulum", help="a shipped name or an MJCF file (default %(default)s)")
    p.add_argument("--params", default="nominal")
    p.add_argument("--model", default=None, help="Tustin-Net folder (default: the mechanism's shipped one), or design: the design model")
    p.add_argument(
        "--meas-noise", type=float, default=None, help="position measurement noise std (default: the file's sensors', else 0.002)"
    )
    p.add_argument("--controller", default="mpc", choices=("mpc", "mpc-analytic"))
    p.add_argument("--estimator", default="ukf", choices=("ukf", "ekf", "jukf", "none"))
    p.add_argument("--box", default="cart=0.3,hinge1=0.05,hinge2=0.05", help="JOINT=HALFWIDTH,... (rad or m)")
    p.add_argument("--starts", type=int, default=10)
    p.add_argument("--duration", type=float, default=6.0)
    p.add_argument("--r", type=float, default=1e-4, help="the MPC's torque weight per actuator")
    p.add_argument("--horizon", type=int, default=5)
    p.add_argument("--no-state-constraints", action="store_true")
    p.add_argument("--workers", type=int, default=2)
    args = p.parse_args()
    from tnctl.sim.model import PlantSpec, build

    mech = build(PlantSpec(params=args.params, mechanism=args.mechanism)).mechanism
    if args.meas_noise is None:
        args.meas_noise = 0.002 if mech.sensor_noise is None else mech.sensor_noise
    box: dict[int, float] = {}
    for item in args.box.split(","):
        name, _, value = item.partition("=")
        if name not in mech.joint_names:
            raise SystemExit(f"random_starts: --box names joint {name!r}; the mechanism's joints are {', '.join(mech.joint_names)}")
        try:
            box[mech.joint_names.index(name)] = float(value)
        except ValueError:
            raise SystemExit(f"random_starts: --box {item!r}: expected JOINT=HALFWIDTH with a number") from None
    jobs = [
        {"mechanism": args.mechanism, "params": args.params, "model": args.model, "controller": args.controller,
         "estimator": args.estimator, "x0": start(box, mech.n, k), "seed": k, "duration": args.duration, "r": args.r,
         "horizon": args.horizon, "no_state_constraints": args.no_state_constraints,
         "meas_noise": args.meas_noise}
        for k in range(args.starts)
    ]  # fmt: skip
    with ProcessPoolExecutor(args.workers) as pool:
        results = list(pool.map(episode, jobs))
    units = mech.position_units
    for k, res in enumerate(results):
        x0 = " ".join(f"{j}={v:+.3f}" for j, v in zip(mech.joint_names, res["x0"], strict=True))
        print(f"start {k}: {x0}: {'ok' if res['success'] else 'FAILED: ' + str(res['reason'])}")
    wins = sum(r["success"] for r in results)
    max_abs = np.max([r["max_abs"] for r in results], axis=0)
    end_stop = max(r["end_stop"] for r in results)
    step = float(np.median([r["step_ms"] for r in results]))
    settle = [r["settle_s"] for r in results if r["success"]]  # a failed start's "settle time" settles nothing
    extremes = ", ".join(f"{j} {v:.4f} {u}" for j, v, u in zip(mech.joint_names, max_abs, units, strict=True))
    print(f"{args.mechanism} ({args.params}), {args.controller} + {args.estimator}, state bounds "
          f"{'off' if args.no_state_constraints else 'from the file'}, measurement noise {args.meas_noise:g}: {wins} of {args.starts} "
          f"succeed; largest excursions "
          f"{extremes}; largest end-stop violation {end_stop:.3g}; step {step:.3f} ms median; "
          + (f"the successful starts settled by {max(settle):.2f} s at the latest" if settle else "none settled"))  # fmt: skip
    print(json.dumps({"mechanism": args.mechanism, "params": args.params, "model": args.model, "controller": args.controller,
                      "estimator": args.estimator, "box": args.box, "meas_noise": args.meas_noise, "starts": args.starts, "successes": wins,
                      "max_abs_position": dict(zip(mech.joint_names, max_abs.tolist(), strict=True)),
                      "max_end_stop_violation": end_stop, "step_ms_median": step}))  # fmt: skip


if __name__ == "__main__":
    main()
