"""`tnctl collect --out DIR`: the identification dataset (open-loop falls, LQR around upright and around targets)."""

from __future__ import annotations

import argparse

from tnctl.cli.commands import COMMANDS
from tnctl.cli.guards import check_fits
from tnctl.cli.options import add_force_arg, add_plant_args, add_seed_arg, model_spec, name_fields, parse_floats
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


def register(sub: argparse._SubParsersAction) -> None:
    d = CollectConfig()
    p = sub.add_parser("collect", help=COMMANDS["collect"])
    p.add_argument("--out", required=True, metavar="DIR", help="dataset folder (written atomically; an existing dataset only with --force)")
    g = p.add_argument_group("episodes")
    g.add_argument("--open-loop", type=int, default=d.n_open_loop, metavar="N", help=f"random-torque falls (default {d.n_open_loop})")
    g.add_argument("--lqr", type=int, default=d.n_lqr, metavar="N", help=f"LQR episodes around upright (default {d.n_lqr})")
    g.add_argument(
        "--lqr-target", type=int, default=d.n_lqr_target, metavar="N",
        help=f"LQR episodes around random non-equilibrium targets, extending the paper (default {d.n_lqr_target}; 0 = the paper's mix)",
    )  # fmt: skip
    g.add_argument("--duration", type=float, default=d.duration, metavar="S", help=f"episode length (default {d.duration:g} s)")
    g.add_argument(
        "--split", type=float, default=d.train_seconds, metavar="S",
        help=f"first S seconds of each episode train, the rest validates (default {d.train_seconds:g})",
    )  # fmt: skip
    g.add_argument(
        "--meas-noise", type=float, default=None, metavar="RAD",
        help=f"position measurement noise std, rad or m (default: what the file's <jointpos> sensors declare, else {DEFAULT_MEAS_NOISE})",
    )  # fmt: skip
    g.add_argument(
        "--lqr-torque-noise", type=float, default=d.lqr_torque_noise, metavar="NM",
        help=f"std of the white noise added to the LQR torques (default {d.lqr_torque_noise})",
    )  # fmt: skip
    g.add_argument(
        "--lqr-r", type=float, default=d.lqr_r, metavar="R",
        help=f"the collecting LQR's torque weight: larger is gentler (default {d.lqr_r:g})",
    )  # fmt: skip
    g.add_argument(
        "--open-loop-angle", type=float, default=d.open_loop_angle, metavar="RAD",
        help="open-loop episodes start with angles uniform within +-this of upright (default pi: anywhere)",
    )  # fmt: skip
    g.add_argument(
        "--open-loop-pump", type=float, default=d.open_loop_pump, metavar="F",
        help="fraction of the open-loop episodes that swing instead: from near hanging, the energy pumped until the release "
        "towards a random level 0.3-1.2 of the way from hanging's to upright's (default 0)",
    )  # fmt: skip
    g.add_argument(
        "--lqr-init-angle", type=float, default=d.lqr_init_angle, metavar="RAD",
        help=f"LQR episodes start with angles uniform within +-this of the target (default {d.lqr_init_angle})",
    )  # fmt: skip
    g.add_argument(
        "--lqr-init-speed", type=float, default=d.lqr_init_speed, metavar="RAD/S",
        help=f"and velocities uniform within +-this (default {d.lqr_init_speed})",
    )  # fmt: skip
    g.add_argument(
        "--hold", default=f"{d.hold[0]:g},{d.hold[1]:g}", metavar="MIN,MAX", help="open-loop torque hold times, s (default %(default)s)"
    )
    g.add_argument(
        "--release", default=f"{d.release[0]:g},{d.release[1]:g}", metavar="MIN,MAX",
        help="open-loop release time range, s: zero torque afterwards, a free fall (default %(default)s)",
    )  # fmt: skip
    g.add_argument(
        "--slide-fraction", type=float, default=d.slide_fraction, metavar="F",
        help=f"slide joints (a cart): open-loop starts and set points and random targets within this fraction of the "
        f"range (default {d.slide_fraction:g})",
    )  # fmt: skip
    g.add_argument(
        "--fall-angle", type=float, default=d.fall_angle, metavar="RAD",
        help=f"closed-loop episodes whose position error exceeds this (rad, or m on a slide) are replaced (default {d.fall_angle})",
    )  # fmt: skip
    add_plant_args(p, noise=False)  # the episodes group has its own --meas-noise (part of the dataset config)
    add_seed_arg(p)
    add_force_arg(p, "dataset folder")
    name_fields(
        p,
        {
            "CollectConfig.n_open_loop": "--open-loop", "CollectConfig.n_lqr_target": "--lqr-target", "CollectConfig.n_lqr": "--lqr",
            "CollectConfig.duration": "--duration", "CollectConfig.train_seconds": "--split", "CollectConfig.meas_noise": "--meas-noise",
            "CollectConfig.lqr_torque_noise": "--lqr-torque-noise", "CollectConfig.hold": "--hold", "CollectConfig.release": "--release",
            "CollectConfig.fall_angle": "--fall-angle", "CollectConfig.lqr_init_angle": "--lqr-init-angle",
            "CollectConfig.lqr_init_speed": "--lqr-init-speed", "CollectConfig.open_loop_angle": "--open-loop-angle",
            "CollectConfig.open_loop_pump": "--open-loop-pump",
            "CollectConfig.lqr_r": "--lqr-r", "CollectConfig.slide_fraction": "--slide-fraction",
        },
    )  # fmt: skip
    p.set_defaults(func=run)


def config_from_args(args: argparse.Namespace) -> CollectConfig:
    """The collection's config; a `--meas-noise` left out stays None: `collect` takes the file's sensors."""
    return CollectConfig(
        n_open_loop=args.open_loop,
        n_lqr=args.lqr,
        n_lqr_target=args.lqr_target,
        duration=args.duration,
        train_seconds=args.split,
        meas_noise=args.meas_noise,
        lqr_torque_noise=args.lqr_torque_noise,
        lqr_init_angle=args.lqr_init_angle,
        open_loop_angle=args.open_loop_angle,
        open_loop_pump=args.open_loop_pump,
        lqr_r=args.lqr_r,
        lqr_init_speed=args.lqr_init_speed,
        hold=parse_floats(args.hold, "--hold", 2),
        release=parse_floats(args.release, "--release", 2),
        fall_angle=args.fall_angle,
        slide_fraction=args.slide_fraction,
    )


#: The options of the open-loop episodes and of the LQR ones (upright and around targets), with their `CollectConfig` fields.
_OPEN_LOOP_OPTIONS = (
    ("--open-loop-angle", "open_loop_angle"), ("--hold", "hold"), ("--release", "release"), ("--open-loop-pump", "open_loop_pump"),
)  # fmt: skip
_LQR_OPTIONS = (("--lqr-torque-noise", "lqr_torque_noise"), ("--lqr-r", "lqr_r"), ("--lqr-init-angle", "lqr_init_angle"),
                ("--lqr-init-speed", "lqr_init_speed"), ("--fall-angle", "fall_angle"))  # fmt: skip


def refuse_unused(config: CollectConfig, mechanism: Mechanism) -> None:
    """Refuse (one line) an option given for episodes the collection has none of: an open-loop one with `--open-loop 0`,
    an LQR one with `--lqr 0 --lqr-target 0`, `--slide-fraction` without a slide joint (or with neither the open-loop
    episodes nor the targets it places)."""
    d = CollectConfig()
    for options, none, what in (
        (_OPEN_LOOP_OPTIONS, config.n_open_loop == 0, "the open-loop episodes, and --open-loop 0 collects none"),
        (_LQR_OPTIONS, config.n_lqr + config.n_lqr_target == 0, "the LQR episodes, and --lqr 0 --lqr-target 0 collect none"),
    ):
        given = [option for option, name in options if getattr(config, name) != getattr(d, name)]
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
