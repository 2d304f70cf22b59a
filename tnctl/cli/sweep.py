"""`tnctl sweep`: a grid (or random sample) of closed-loop episodes into a resumable CSV table."""

from __future__ import annotations

import argparse
import os
import sys
from typing import TYPE_CHECKING, Any

from sim.errors import ConfigError
from sim.io import check_writable
from tnctl.cli.commands import COMMANDS
from tnctl.cli.options import Progress
from tnctl.experiments.sweep import FIELDS, PLANT_PREFIX, SET_PREFIX, SweepSpec, parse_axis, run_sweep

if TYPE_CHECKING:
    from tnctl.experiments.closed_loop import ControlSettings

#: Setting fields and their defaults when no axis names them (the regulation scenario of the paper).
DEFAULTS: dict[str, Any] = {"controller": "mpc", "estimator": "ukf", "params": "nominal", "duration": 5.0}


def success_window(duration: float) -> str | None:
    from tnctl.experiments.metrics import success_window as note

    return note(duration)


def control_settings(setting: dict[str, Any]) -> ControlSettings:
    """The `ControlSettings` of a sweep setting (validated)."""
    from tnctl.experiments.closed_loop import ControlSettings  # imported in the worker: spawn-safe

    s = {**DEFAULTS, **setting}
    init = tuple(float(s.get(f"init.{f}", d)) for f, d in zip(("theta1", "theta2", "omega1", "omega2"), (0.1, -0.1, 0.0, 0.0), strict=True))
    target = (float(s.get("target.theta1", 0.0)), float(s.get("target.theta2", 0.0)))

    def overrides(prefix: str) -> tuple[str, ...]:
        return tuple(f"{k[len(prefix) :]}={v!r}" for k, v in sorted(s.items()) if k.startswith(prefix))

    kw = {k: s[k] for k in ("meas_noise", "torque_noise", "delay") if k in s}
    return ControlSettings(
        controller=s["controller"], estimator=s["estimator"], params=s["params"], sets=overrides(SET_PREFIX),
        plant_sets=overrides(PLANT_PREFIX), init=init, target=target, duration=float(s["duration"]), seed=int(s["seed"]),
        model=s.get("model"), **kw,
    )  # fmt: skip


def control_episode(setting: dict[str, Any]) -> dict[str, Any]:
    """One `tnctl control` episode from a sweep setting; returns its `--json` metrics (without settings)."""
    from tnctl.experiments.closed_loop import run_control

    metrics = run_control(control_settings(setting)).metrics
    metrics.pop("settings", None)
    return metrics


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sweep", help=COMMANDS["sweep"])
    p.add_argument("--out", required=True, metavar="FILE.csv", help="the table; rows already in it are not run again")
    p.add_argument(
        "--grid", action="append", default=[], metavar="AXIS=v1,v2|lo:hi:n",
        help=f"one axis of the grid (repeatable; one value = fixed). Axes: {', '.join(FIELDS)}, set:KIND/NAME/ATTR, plant:KIND/NAME/ATTR",
    )  # fmt: skip
    p.add_argument("--sample", type=int, default=0, metavar="N", help="draw N settings at random from the grid instead of all")
    p.add_argument("--seed", type=int, default=0, help="seeds the sample and every episode without a seed axis (default 0)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="parallel episodes (default: all cores)")
    p.add_argument("--backend", default="local", help="local (process pool, default) or ray")
    p.add_argument("--address", default=None, help="Ray cluster address for --backend ray (default: start a local Ray)")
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


def stamp_models(settings: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The settings with the weights hash of the Tustin-Net each episode loads (`model_sha256`).

    It is part of each episode's id: a table resumed after the model changed runs its episodes again
    instead of reusing rows of the old model (`tnctl robustness` then scores only the new ones).
    """
    from tnctl.models.checkpoint import DEFAULT_MODEL_DIR, read_config

    cache: dict[str, str] = {}
    out = []
    for setting in settings:
        path = str(setting.get("model") or DEFAULT_MODEL_DIR)
        if path not in cache:
            cache[path] = read_config(path)["weights_sha256"][:16]
        out.append({**setting, "model_sha256": cache[path]})
    return out


def validate_settings(settings: list[dict[str, Any]]) -> None:
    """Fail on a bad setting before any episode runs, so that no row is written.

    Every setting must convert, every plant (with its plant-only overrides) and plant config must
    build, and every controller must build on its design plant: that is where a target the
    controller's model cannot hold within the torque limits is refused.
    """
    import torch

    from sim.model import ModelSpec, build
    from sim.params import PhysicalParams
    from sim.plant import PlantConfig
    from tnctl.experiments.closed_loop import build_controller, load_tn

    # Single-threaded like the workers; it also leaves no OpenMP pool for forked workers to inherit.
    torch.set_num_threads(1)
    design: dict[tuple[str, tuple[str, ...]], PhysicalParams] = {}
    nets: dict[str | None, Any] = {}
    checked: set[tuple] = set()
    for cs in map(control_settings, settings):
        PlantConfig(meas_noise_std=cs.meas_noise, torque_noise_std=cs.torque_noise, delay=cs.delay)
        if (cs.params, cs.sets) not in design:
            design[(cs.params, cs.sets)] = cs.design_params()
        if cs.plant_sets and (cs.params, cs.sets + cs.plant_sets) not in checked:
            checked.add((cs.params, cs.sets + cs.plant_sets))
            build(ModelSpec(params=cs.params, sets=cs.sets + cs.plant_sets))  # the plant itself must build too
        key = (cs.controller, cs.estimator, cs.model, cs.params, cs.sets, cs.target)
        if key in checked:
            continue
        checked.add(key)
        if cs.controller == "mpc" and cs.model not in nets:
            nets[cs.model] = load_tn(cs.model)
        build_controller(cs, design[(cs.params, cs.sets)], nets.get(cs.model) if cs.controller == "mpc" else None)


def run(args: argparse.Namespace) -> int:
    spec = spec_from_args(args)
    if args.backend not in ("local", "ray"):
        raise ConfigError(f"unknown --backend {args.backend!r}; valid: local, ray")
    if args.workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {args.workers}")
    settings = stamp_models(spec.settings())
    validate_settings(settings)
    check_writable(args.out, "--out", ".csv")
    short = sorted({d for d in (float({**DEFAULTS, **x}["duration"]) for x in settings) if success_window(d)})
    if short:
        print(f"note: duration {', '.join(f'{d:g}' for d in short)} s: {success_window(short[0])}", file=sys.stderr)
    ran, rows, ok = run_with_progress(settings, args.out, "sweep", args.workers, args.backend, args.address)
    print(f"ran {ran} episodes ({ok} succeeded); {rows} of {len(settings)} rows in {args.out}")
    return 0


def run_with_progress(
    settings: list[dict[str, Any]], out: Any, desc: str, workers: int, backend: str, address: str | None
) -> tuple[int, int, int]:
    """`run_sweep` of control episodes with progress on stderr; returns (episodes run now, rows in the table, successes)."""
    ok = [0, 0]
    with Progress(len(settings), desc, "episode") as bar:

        def progress(ran: int, success: int) -> None:
            ok[0] += success
            ok[1] += 1
            bar.set_postfix({"success": f"{ok[0]}/{ok[1]}"})
            bar.update(1)

        ran, rows = run_sweep(settings, out, control_episode, workers=workers, backend=backend, address=address, progress=progress)
    return ran, rows, ok[0]
