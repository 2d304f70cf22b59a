"""`tnctl sweep`: a grid (or random sample) of closed-loop episodes into a resumable CSV table."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from tnctl.cli.commands import COMMANDS
from tnctl.cli.guards import check_batch, check_workers
from tnctl.cli.options import add_estimator_config_arg, add_parallel_args, name_fields
from tnctl.cli.progress import Progress
from tnctl.experiments.metrics import success_window
from tnctl.experiments.sweep import FIELDS, Batching, SweepSpec, parse_axis, run_sweep
from tnctl.experiments.sweep_control import (
    DEFAULTS,
    batch_group,
    control_episode,
    control_episodes,
    longest_episode,
    metric_columns,
    stamp_estimator_file,
    stamp_models,
    validate_settings,
)
from tnctl.sim.errors import ConfigError
from tnctl.sim.io import check_writable


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sweep", help=COMMANDS["sweep"])
    p.add_argument("--out", required=True, metavar="FILE.csv", help="the table; rows already in it are not run again")
    p.add_argument(
        "--grid", action="append", default=[], metavar="AXIS=v1,v2|lo:hi:n",
        help=f"one axis of the grid (repeatable; one value = fixed). Axes: {', '.join(FIELDS)}, "
        "init.FIELD and target.JOINT (the mechanism's names: init.theta1, init.elbow.vel, ...), set:KIND/NAME/ATTR, "
        "plant:KIND/NAME/ATTR, scale:KIND/NAME/ATTR",
    )  # fmt: skip
    p.add_argument("--sample", type=int, default=0, metavar="N", help="draw N settings at random from the grid instead of all")
    p.add_argument("--seed", type=int, default=0, help="seeds the sample and every episode without a seed axis (default 0)")
    add_estimator_config_arg(p)
    add_parallel_args(p)
    # A setting's errors name the grid axis it came from, not the config field behind it.
    axes = {f"ControlSettings.{a}": f"axis {a}" for a in ("controller", "estimator", "duration", "seed", "init", "target")}
    axes |= {"PlantConfig.meas_noise_std": "axis meas_noise", "PlantConfig.torque_noise_std": "axis torque_noise"}
    axes |= {f"PlantSpec.{a}": f"axis {a}" for a in ("meas_noise", "torque_noise", "delay")} | {"SweepSpec.sample": "--sample"}
    axes |= {"ControlSettings.estimator_config_file": "--estimator-config", "SweepSpec.seed": "--seed"}
    name_fields(p, axes | {"PlantConfig.delay": "axis delay", "PlantSpec.sets": "a set:/plant: axis"})
    p.set_defaults(func=run)


def spec_from_args(args: argparse.Namespace) -> SweepSpec:
    if not args.grid:
        raise ConfigError("the sweep is empty: give at least one --grid AXIS=VALUES")
    axes = tuple((a, tuple(v)) for a, v in (parse_axis(g) for g in args.grid))
    names = [a for a, _ in axes]
    dup = {a for a in names if names.count(a) > 1}
    if dup:
        raise ConfigError(f"grid axis given twice: {', '.join(sorted(dup))}")
    return SweepSpec(axes=axes, sample=args.sample, seed=args.seed)


def draws_at_random(setting: dict[str, Any]) -> bool:
    """Whether an episode of this setting draws random numbers its metrics depend on: the measurement noise, if the
    Tustin-Net MPC's estimator reads it (the LQR and the MPC on the design model or the true state read the true state),
    or a torque noise."""
    s = {**DEFAULTS, **setting}
    reads_noise = s["controller"] == "mpc" and s["estimator"] != "none" and float(s.get("meas_noise", 1.0)) != 0  # absent: the sensors'
    return reads_noise or float(s.get("torque_noise", 0.0)) > 0


#: What an option that no episode reads is told: why it is not.
NO_RANDOM = (
    "no episode draws anything at random (the LQR and the MPC on the design model or the true state read the true state, "
    "and no torque noise is applied)"
)


def refuse_unread(settings: list[dict[str, Any]], estimator_config: str | None, what: str) -> None:
    """One line for an `--estimator-config` that no episode of `what` ("this sweep") reads."""
    if estimator_config is not None and not any("estimator_config" in s for s in settings):
        raise ConfigError(f"--estimator-config: no episode of {what} runs an estimator (controller mpc with estimator ukf, ekf or jukf)")


def run(args: argparse.Namespace) -> int:
    spec = spec_from_args(args)
    if args.backend not in ("local", "ray"):
        raise ConfigError(f"unknown --backend {args.backend!r}; valid: local, ray")
    check_workers(args.workers, args.backend, args.address)
    settings = stamp_estimator_file(stamp_models(spec.settings()), args.estimator_config_file)
    refuse_unread(settings, args.estimator_config_file, "this sweep")
    if args.seed != 0 and not args.sample and not any(map(draws_at_random, settings)):
        raise ConfigError(f"--seed {args.seed}: {NO_RANDOM}")
    validate_settings(settings)
    check_batch(args.batch, args.workers, len(settings), longest_episode(settings))  # the durations are checked now
    check_writable(args.out, "--out", ".csv")
    short = sorted({d for d in (float({**DEFAULTS, **x}["duration"]) for x in settings) if success_window(d)})
    if short:
        print(f"note: duration {', '.join(f'{d:g}' for d in short)} s: {success_window(short[0])}", file=sys.stderr)
    ran, rows, ok = run_with_progress(settings, args.out, "sweep", args.workers, args.backend, args.address, args.batch)
    print(f"ran {ran} episode{'' if ran == 1 else 's'} ({ok} succeeded); {rows} of {len(settings)} rows in {args.out}")
    return 0


def run_with_progress(
    settings: list[dict[str, Any]], out: Any, desc: str, workers: int, backend: str, address: str | None, batch: int = 1
) -> tuple[int, int, int]:
    """`run_sweep` of control episodes with progress on stderr, `batch` episodes per worker task in lockstep; returns
    (episodes run now, rows in the table, successes)."""
    ok = [0, 0]
    with Progress(len(settings), desc, "episode") as bar:

        def progress(ran: int, success: int) -> None:
            ok[0] += success
            ok[1] += 1
            bar.set_postfix({"success": f"{ok[0]}/{ok[1]}"})
            bar.update(1)

        ran, rows = run_sweep(
            settings, out, control_episode, metric_columns(settings), workers=workers, backend=backend, address=address,
            progress=progress, batching=Batching(control_episodes, batch_group, batch),
        )  # fmt: skip
    return ran, rows, ok[0]
