"""`tnctl simulate`: one headless episode (zero, LQR or random torques) into `.rrd`, `.npz`, JSON."""

from __future__ import annotations

import argparse
import sys

import numpy as np

from sim.analytic import LagrangianModel
from sim.controllers import FullStateLQR, RandomTorque, Released, ZeroController
from sim.conventions import CONTROL_PERIOD, PAPER_START, format_state
from sim.episode import Episode, run_episode
from sim.errors import ConfigError
from sim.io import atomic_save_npz, atomic_write_json, check_writable
from sim.lqr import LQRController
from sim.plant import Plant
from tnctl.cli.commands import COMMANDS
from tnctl.cli.options import Progress, add_plant_args, add_seed_arg, check_duration, model_spec, parse_init, parse_target, plant_config
from tnctl.viz.recording import Recording, episode_blueprint, log_episode, run_properties

CONTROLLERS = ("zero", "lqr", "random")
#: What one simulated control step costs to keep (the episode's arrays and the recording's copies), bytes, generously.
BYTES_PER_STEP = 2048


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help=COMMANDS["simulate"])
    p.add_argument(
        "--controller", default="lqr", help=f"one of {', '.join(CONTROLLERS)} (default lqr: full-state LQR on the analytic model)"
    )
    p.add_argument(
        "--init",
        default=format_state(PAPER_START),
        metavar="theta1=..,theta2=..,omega1=..,omega2=..",
        help="initial state; unnamed fields are 0 (default theta1=0.1,theta2=-0.1)",
    )
    p.add_argument("--target", default="", metavar="theta1=..,theta2=..", help="LQR target angles (default upright)")
    p.add_argument("--duration", type=float, default=5.0, metavar="S", help="episode length in s (default 5)")
    p.add_argument(
        "--release-at", type=float, default=None, metavar="S", help="switch the controller off at this time: the pendulum then falls freely"
    )
    add_plant_args(p)
    add_seed_arg(p)
    out = p.add_argument_group("outputs")
    out.add_argument("--rrd", metavar="FILE.rrd", help="rerun recording (view with: rerun FILE.rrd)")
    out.add_argument("--out", metavar="FILE.npz", help="arrays: time, true_state, measurement, torque")
    out.add_argument("--json", metavar="FILE", help="summary as JSON")
    p.set_defaults(func=run)


def summary(ep: Episode, plant: Plant, settings: dict) -> dict:
    lo, hi = plant.params.torque_min, plant.params.torque_max
    sat = np.any((ep.torque <= lo + 1e-12) | (ep.torque >= hi - 1e-12), axis=1) if len(ep.torque) else np.zeros(0)
    final = ep.true_state[-1]
    return {
        "status": ep.status,
        "duration_s": float(ep.time[-1]),
        "steps": int(len(ep.torque)),
        "final_state": dict(zip(("theta1", "theta2", "omega1", "omega2"), final.tolist(), strict=True)),
        "max_abs_torque": np.abs(ep.torque).max(axis=0).tolist() if len(ep.torque) else [0.0, 0.0],
        "torque_saturation_fraction": float(sat.mean()) if len(sat) else 0.0,
        "events": [{"time": t, "event": e} for t, e in ep.events],
        "settings": settings,
    }


def run(args: argparse.Namespace) -> int:
    if args.controller not in CONTROLLERS:
        raise ConfigError(f"unknown --controller {args.controller!r}; valid: {', '.join(CONTROLLERS)}")
    n = check_duration(args.duration, CONTROL_PERIOD, BYTES_PER_STEP)
    x0 = parse_init(args.init)
    target = np.asarray(parse_target(args.target))
    if args.release_at is not None and not 0 <= args.release_at <= args.duration:
        raise ConfigError(f"--release-at {args.release_at} s is outside the episode [0, {args.duration}] s")
    for path, what, suffix in ((args.rrd, "--rrd", ".rrd"), (args.out, "--out", ".npz"), (args.json, "--json", None)):
        if path:
            check_writable(path, what, suffix)

    rng = np.random.default_rng(args.seed)
    plant = Plant.from_spec(model_spec(args), plant_config(args), rng)
    if args.controller == "zero":
        ctrl = ZeroController()
    elif args.controller == "random":
        ctrl = RandomTorque(plant.params.torque_min, plant.params.torque_max, np.random.default_rng([args.seed, 1]))
    else:
        ctrl = FullStateLQR(LQRController(LagrangianModel(plant.params), target))
    if args.release_at is not None:
        ctrl = Released(ctrl, args.release_at)

    with Progress(n, "simulate") as bar:
        ep = run_episode(plant, ctrl, x0, args.duration, progress=bar.update)
    if args.release_at is not None and args.release_at < ep.time[-1]:
        ep.events.insert(0, (args.release_at, f"{args.controller} controller released: free fall"))

    settings = {
        "controller": args.controller, "init": format_state(x0), "target": {"theta1": float(target[0]), "theta2": float(target[1])},
        "duration": args.duration, "release_at": args.release_at, "seed": args.seed, "params": args.params, "sets": list(args.sets),
        "meas_noise": args.meas_noise, "torque_noise": args.torque_noise,
    }  # fmt: skip
    result = summary(ep, plant, settings)
    if args.rrd:
        props = run_properties("simulate", settings, outcome={"status": ep.status, "duration_s": result["duration_s"]})
        with Recording(args.rrd, episode_blueprint(), properties=props) as rec:
            # Only the LQR has a set point; zero and random torques hold none.
            log_episode(rec, ep, plant.params, target=target[:2] if args.controller == "lqr" else None)
    if args.out:
        atomic_save_npz(args.out, **ep.arrays())
    if args.json:
        atomic_write_json(args.json, result)
    fs = result["final_state"]
    print(
        f"{ep.status}: {result['duration_s']:.2f} s, final theta1={fs['theta1']:+.4f} theta2={fs['theta2']:+.4f} rad, "
        f"max |u|={max(result['max_abs_torque']):.3f} N m",
        file=sys.stdout,
    )
    for t, event in ep.events:
        if event.startswith("diverged"):
            print(f"  at {t:.2f} s: {event}")
    for path in (args.rrd, args.out, args.json):
        if path:
            print(f"wrote {path}")
    if args.rrd:
        print(f"view with: rerun {args.rrd}")
    return 0 if ep.status == "ok" else 1
