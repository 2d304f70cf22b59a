"""`tnctl robustness`: success fractions over 1-D grids per controller, the robustness score, plots."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from tnctl.cli.binding import Option, add_options, field_flags, field_values
from tnctl.cli.commands import COMMANDS
from tnctl.cli.guards import check_batch, check_workers
from tnctl.cli.options import add_estimator_config_arg, add_mechanism_arg, add_model_arg, add_parallel_args, name_fields, parse_target
from tnctl.cli.sweep import NO_RANDOM, draws_at_random, refuse_unread, run_with_progress
from tnctl.experiments.metrics import MetricsConfig
from tnctl.experiments.robustness import (
    COMPARED_CONTROLLERS,
    CRITERIA,
    EXTRA,
    MODEL_SPREAD,
    SCORED,
    RobustnessConfig,
    criteria_for,
    format_table,
    model_parameters,
    score,
)
from tnctl.experiments.sweep import episode_id, read_rows
from tnctl.experiments.sweep_control import longest_episode, stamp_estimator_file, stamp_models, validate_settings
from tnctl.sim.errors import ConfigError
from tnctl.sim.io import atomic_write_json, atomic_write_text, check_writable
from tnctl.sim.model import PlantSpec, build
from tnctl.viz.robustness import plot, plot_model

#: The options that set one `RobustnessConfig` field each (`tnctl.cli.binding`), in the order of `--help`.
MODEL_POINTS_OPTION = Option("model_points", "--model-points", "Model [%%] grid points per parameter (default {default})", "int")
GRID_OPTIONS = (
    Option("points", "--points", "grid points per criterion (default {default})", "int"),
    Option("seeds", "--seeds", "episodes per grid point (default {default})", "int"),
    Option("duration", "--duration", "episode length, s (default {default})"),
)
EPISODE_OPTIONS = (
    Option("seed", "--seed", "base seed (default {default})", "int"),
    Option("task", "--task", "balance (from the mechanism's start, default) or swingup (from hanging at rest, as tnctl control --task "
           "swingup; the controllers default to the MPCs, without lqr; give --duration 10)", "str"),
)  # fmt: skip
OPTIONS = (MODEL_POINTS_OPTION, *GRID_OPTIONS, *EPISODE_OPTIONS)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("robustness", help=COMMANDS["robustness"])
    p.add_argument(
        "--out",
        required=True,
        metavar="DIR",
        help="folder for rows.csv (resumable), score.json, score.txt, a PNG and a PDF per criterion",
    )
    p.add_argument(
        "--controllers",
        default=",".join(COMPARED_CONTROLLERS),
        help=f"comma-separated, from {', '.join(COMPARED_CONTROLLERS)} (default all)",
    )
    p.add_argument(
        "--criteria",
        default=",".join(SCORED),
        help=f"comma-separated, from {', '.join(c.name for c in CRITERIA)} (default: the scored ones; none: only --model-set's)",
    )
    p.add_argument(
        "--model-set",
        default="",
        metavar="all|KIND/NAME/ATTR,..",
        help="also run the Model [%%] set (DFKI's parameter robustness): each physical parameter scaled alone on the plant; "
        "all: every moving body's mass, com and inertia and every joint's damping, armature and friction loss that is not 0",
    )
    p.add_argument("--model-spread", type=float, default=100 * MODEL_SPREAD, metavar="PERCENT",
                   help=f"Model [%%] grid: -PERCENT..+PERCENT of each value (default {100 * MODEL_SPREAD:g})")  # fmt: skip
    d = RobustnessConfig()
    add_options(p, (MODEL_POINTS_OPTION,), d)
    p.add_argument("--extra", action="store_true", help=f"also run the criteria outside the score ({', '.join(EXTRA)})")
    add_options(p, GRID_OPTIONS, d)
    p.add_argument(
        "--target",
        default="",
        metavar="JOINT=..",
        help="the set point held at rest (default upright; the paper's: theta1=0.7,theta2=-1.4)",
    )
    add_options(p, EPISODE_OPTIONS, d)
    add_model_arg(p, "the learned model the tn-mpc controllers predict with: a Tustin-Net, rigid-body or residual folder")
    add_estimator_config_arg(p)
    add_mechanism_arg(p)
    add_parallel_args(p)
    # Its episodes' settings come from these options: their errors name them.
    name_fields(p, {"ControlSettings.duration": "--duration", "ControlSettings.seed": "--seed", "ControlSettings.target": "--target"})
    name_fields(p, field_flags(OPTIONS, RobustnessConfig) | {"RobustnessConfig.target": "--target"})
    name_fields(
        p, {"RobustnessConfig.model": "--model-set", "SweepSpec.sample": "--sample", "RobustnessConfig.controllers": "--controllers"}
    )
    name_fields(p, {"RobustnessConfig.model_spread": "--model-spread", "RobustnessConfig.learned_model": "--model",
                    "RobustnessConfig.criteria": "--criteria"})  # fmt: skip
    name_fields(p, {"ControlSettings.estimator_config_file": "--estimator-config", "ControlSettings.controller": "--controllers"})
    p.set_defaults(func=run)


def _names(text: str) -> tuple[str, ...]:
    return tuple(dict.fromkeys(n.strip() for n in text.split(",") if n.strip()))  # each once, in order


def run(args: argparse.Namespace) -> int:
    check_workers(args.workers, args.backend, args.address)
    if args.batch < 1:  # before any work; its memory check once the episodes are known
        check_batch(args.batch, args.workers, 1, 1)
    crits = criteria_for(args.mechanism)
    # The double pendulum's criterion names serve any two-body chain; others name their last body by number.
    criteria = _names(args.criteria) if args.criteria != ",".join(SCORED) else tuple(c.name for c in crits if c.scored)
    if criteria == ("none",):  # the Model [%] set alone
        criteria = ()
    model = _names(args.model_set)
    if model == ("all",):
        model = model_parameters(args.mechanism)[0]
    if args.extra:
        extra = tuple(c.name for c in crits if not c.scored and c.name not in criteria)
        if not extra:
            raise ConfigError(f"--extra: its criteria ({', '.join(c.name for c in crits if not c.scored)}) are among --criteria already")
        criteria += extra
    mech = build(PlantSpec(mechanism=args.mechanism)).mechanism
    if model and not (math.isfinite(args.model_spread) and 0 < args.model_spread < 100):  # the option is a percentage
        raise ConfigError(f"--model-spread must be a percentage in (0, 100), got {args.model_spread:g}")
    controllers = _names(args.controllers)
    if args.task == "swingup" and args.controllers == ",".join(COMPARED_CONTROLLERS):  # the default: the MPCs, which can plan
        controllers = tuple(c for c in controllers if c != "lqr")
    config = RobustnessConfig(
        controllers=controllers, criteria=criteria, target=parse_target(args.target, mech), mechanism=args.mechanism, model=model,
        model_spread=args.model_spread / 100, learned_model=args.model, **field_values(args, OPTIONS),
    )  # fmt: skip
    settings = stamp_estimator_file(stamp_models(config.settings()), args.estimator_config_file)
    refuse_unread(settings, args.estimator_config_file, "this robustness table")
    if not any(map(draws_at_random, settings)):
        for flag, value, default in (("--seed", args.seed, 0), ("--seeds", args.seeds, 1)):
            if value != default:
                raise ConfigError(f"{flag} {value}: {NO_RANDOM}")
    validate_settings(settings)
    check_batch(args.batch, args.workers, len(settings), longest_episode(settings))  # the durations are checked now
    out = Path(args.out)
    for name in ("rows.csv", "score.json", "score.txt"):
        check_writable(out / name, "--out")
    run_with_progress(settings, out / "rows.csv", "robustness", args.workers, args.backend, args.address, args.batch)
    wanted = {episode_id(s) for s in settings}  # the table may also hold rows of other runs (another model, duration)
    rows = [r for r in read_rows(out / "rows.csv") if r["episode_id"] in wanted]
    result = score(rows, config)
    table = format_table(result)
    atomic_write_json(out / "score.json", result)
    atomic_write_text(out / "score.txt", table + "\n")
    for crit in config.criteria_objs():
        if not crit.model:
            plot(result, crit, out / f"{crit.name}.png")
    if config.model:
        plot_model(result, out / "model.png")
    print(table)
    if rows and not any(r["success"] == "True" for r in rows):  # an all-zero table: say what success asks for
        hold = MetricsConfig().hold_s
        print(
            f"note: no episode succeeded: success is inside the band for the last {hold:g} s of the --duration "
            f"{args.duration:g} s episode ({'too short to settle? ' if args.duration < 3 * hold else ''}`tnctl control` "
            "with one row's settings says why)"
        )
    figures = len(config.criteria) + bool(config.model)
    print(f"wrote {out}/score.json, score.txt, rows.csv and {figures} figure{'s' if figures != 1 else ''} (PNG and PDF)")
    return 0
