"""`tnctl collect --out DIR`: the identification dataset (open-loop falls, LQR around upright and around targets)."""

from __future__ import annotations

import argparse

from tnctl.cli.binding import Option, add_options, field_flags, field_values, flag_of
from tnctl.cli.commands import COMMANDS
from tnctl.cli.guards import check_fits
from tnctl.cli.options import add_force_arg, add_plant_args, add_seed_arg, model_spec, name_fields
from tnctl.cli.progress import Progress
from tnctl.learning.collect_config import CollectConfig
from tnctl.learning.collection import collect
from tnctl.learning.data import META_FILE
from tnctl.sim.errors import ConfigError
from tnctl.sim.io import check_replaceable
from tnctl.sim.mechanism import Mechanism
from tnctl.sim.model import DEFAULT_MEAS_NOISE, build

#: What one simulated control step of one episode costs while collecting, bytes: the arrays kept
#: (state, measurement, torque, float64) and the batch's working copies (generous).
_BYTES_PER_STEP = 512


#: The collection's options, one per `CollectConfig` field (`tnctl.cli.binding`).
OPTIONS = (
    Option("n_open_loop", "--open-loop", "random-torque falls (default {default})", "int", "N"),
    Option("n_lqr", "--lqr", "LQR episodes around upright (default {default})", "int", "N"),
    Option("n_lqr_target", "--lqr-target", "LQR episodes around random non-equilibrium targets, extending the paper (default "
           "{default}; 0 = the paper's mix)", "int", "N"),
    Option("duration", "--duration", "episode length (default {default} s)", metavar="S"),
    Option("train_seconds", "--split", "first S seconds of each episode train, the rest validates (default {default})", metavar="S"),
    Option("meas_noise", "--meas-noise", "position measurement noise std, rad or m (default: what the file's <jointpos> sensors "
           f"declare, else {DEFAULT_MEAS_NOISE})", metavar="RAD"),
    Option("lqr_torque_noise", "--lqr-torque-noise", "std of the white noise added to the LQR torques (default {default})", metavar="NM"),
    Option("lqr_r", "--lqr-r", "the collecting LQR's torque weight: larger is gentler (default {default})", metavar="R"),
    Option("open_loop_angle", "--open-loop-angle", "open-loop episodes start with angles uniform within +-this of upright "
           "(default pi: anywhere)", metavar="RAD"),
    Option("open_loop_pump", "--open-loop-pump", "fraction of the open-loop episodes that swing instead: from near hanging, the "
           "energy pumped until the release towards a random level 0.3-1.2 of the way from hanging's to upright's (default 0)",
           metavar="F"),
    Option("lqr_init_angle", "--lqr-init-angle", "LQR episodes start with angles uniform within +-this of the target (default "
           "{default})", metavar="RAD"),
    Option("lqr_init_speed", "--lqr-init-speed", "and velocities uniform within +-this (default {default})", metavar="RAD/S"),
    Option("hold", "--hold", "open-loop torque hold times, s (default {default})", "floats", "MIN,MAX", 2),
    Option("release", "--release", "open-loop release time range, s: zero torque afterwards, a free fall (default {default})",
           "floats", "MIN,MAX", 2),
    Option("slide_fraction", "--slide-fraction", "slide joints (a cart): open-loop starts and set points and random targets within "
           "this fraction of the range (default {default})", metavar="F"),
    Option("fall_angle", "--fall-angle", "closed-loop episodes whose position error exceeds this (rad, or m on a slide) are replaced "
           "(default {default})", metavar="RAD"),
)  # fmt: skip


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("collect", help=COMMANDS["collect"])
    p.add_argument("--out", required=True, metavar="DIR", help="dataset folder (written atomically; an existing dataset only with --force)")
    add_options(p.add_argument_group("episodes"), OPTIONS, CollectConfig())
    add_plant_args(p, noise=False)  # the episodes group has its own --meas-noise (part of the dataset config)
    add_seed_arg(p)
    add_force_arg(p, "dataset folder")
    name_fields(p, field_flags(OPTIONS, CollectConfig))
    p.set_defaults(func=run)


def config_from_args(args: argparse.Namespace) -> CollectConfig:
    """The collection's config; a `--meas-noise` left out stays None: `collect` takes the file's sensors."""
    return CollectConfig(**field_values(args, OPTIONS))


#: The fields of the open-loop episodes and of the LQR ones (upright and around targets).
_OPEN_LOOP_FIELDS = ("open_loop_angle", "hold", "release", "open_loop_pump")
_LQR_FIELDS = ("lqr_torque_noise", "lqr_r", "lqr_init_angle", "lqr_init_speed", "fall_angle")


def refuse_unused(config: CollectConfig, mechanism: Mechanism) -> None:
    """Refuse (one line) an option given for episodes the collection has none of: an open-loop one with `--open-loop 0`,
    an LQR one with `--lqr 0 --lqr-target 0`, `--slide-fraction` without a slide joint (or with neither the open-loop
    episodes nor the targets it places)."""
    d = CollectConfig()
    for options, none, what in (
        (_OPEN_LOOP_FIELDS, config.n_open_loop == 0, "the open-loop episodes, and --open-loop 0 collects none"),
        (_LQR_FIELDS, config.n_lqr + config.n_lqr_target == 0, "the LQR episodes, and --lqr 0 --lqr-target 0 collect none"),
    ):
        given = [flag_of(OPTIONS, name) for name in options if getattr(config, name) != getattr(d, name)]
        if none and given:
            raise ConfigError(f"{', '.join(given)} {'shapes' if len(given) == 1 else 'shape'} {what}")
    if config.slide_fraction != d.slide_fraction:
        if mechanism.all_angular:
            raise ConfigError(f"--slide-fraction places slide joints; the mechanism {mechanism.name} has none (its joints are hinges)")
        if config.n_open_loop + config.n_lqr_target == 0:
            raise ConfigError(
                "--slide-fraction places the slides of the open-loop episodes and the random targets; "
                "--open-loop 0 --lqr-target 0 collect neither"
            )


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    total = (config.n_open_loop + config.n_lqr + config.n_lqr_target) * config.n_steps
    check_fits(total, _BYTES_PER_STEP, "--open-loop/--lqr/--lqr-target episodes of --duration", "episode steps")
    plant = build(model_spec(args))
    refuse_unused(config, plant.mechanism)
    check_replaceable(args.out, META_FILE, "dataset folder", args.force)
    redrawn = 0
    with Progress(total, "collect", "episode step") as bar:

        def progress(steps: int, info: dict[str, int]) -> None:
            nonlocal redrawn
            if "redrawn" in info:  # their steps are taken back (they run again): the count stays the dataset's
                redrawn += info["redrawn"]
                bar.set_postfix({"redrawn": f"{redrawn} episode{'s' * (redrawn != 1)}"})
            bar.update(steps)

        ds = collect(plant, config, args.seed, progress=progress)
    ds.save(args.out, overwrite=args.force)
    c, r = ds.meta["counts"], ds.meta["replaced"]
    print(
        f"{ds.n_episodes} episodes of {config.duration:g} s ({c['open_loop']} open-loop, {c['lqr']} LQR upright, "
        f"{c['lqr_target']} LQR target); replaced after falling: {r['lqr']} upright, {r['lqr_target']} target"
    )
    print(f"wrote {args.out} (episodes.npz, meta.json)")
    return 0
