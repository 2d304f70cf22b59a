"""Options shared by commands that build a plant, and their conversion into configs."""

from __future__ import annotations

import argparse
import sys

import numpy as np
from tqdm import tqdm

from sim.episode import parse_state
from sim.errors import ConfigError
from sim.model import ModelSpec
from sim.plant import PlantConfig


def add_plant_args(p: argparse.ArgumentParser, noise: bool = True) -> None:
    g = p.add_argument_group("plant")
    g.add_argument(
        "--params", default="nominal", metavar="NAME|PATH", help="parameter set: a name in assets/params/ or an XML file (default: nominal)"
    )
    g.add_argument(
        "--set", dest="sets", action="append", default=[], metavar="KIND/NAME/ATTR=VALUE",
        help="override one attribute after the parameter set, e.g. joint/shoulder/damping=0.01, body/link2/mass=0.3, "
        "actuator/elbow/ctrlrange='-1 1' (repeatable, applied in order)",
    )  # fmt: skip
    if noise:
        g.add_argument(
            "--meas-noise", type=float, default=0.002, metavar="RAD", help="std of the angle measurement noise (default 0.002 rad)"
        )
        g.add_argument(
            "--torque-noise", type=float, default=0.0, metavar="NM", help="std of noise added to the commanded torque (default 0)"
        )
        g.add_argument("--delay", type=float, default=0.0, metavar="S", help="actuation delay, s, whole 1 ms physics steps (default 0)")


def add_seed_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=0, help="seed of every random draw of the run (default 0)")


def model_spec(args: argparse.Namespace) -> ModelSpec:
    return ModelSpec(params=args.params, sets=tuple(args.sets))


def plant_config(args: argparse.Namespace) -> PlantConfig:
    return PlantConfig(meas_noise_std=args.meas_noise, torque_noise_std=args.torque_noise, delay=args.delay)


def parse_target(text: str) -> tuple[float, float]:
    """`--target theta1=..,theta2=..` (default upright): angles only, since targets are held at rest."""
    target = parse_state(text, "--target")
    if np.any(target[2:] != 0):
        raise ConfigError("--target names angles only (theta1, theta2): targets are held at rest")
    return float(target[0]), float(target[1])


def positive(name: str, value: float) -> float:
    if not np.isfinite(value) or value <= 0:
        raise ConfigError(f"{name} must be > 0, got {value}")
    return value


def progress_bar(total: int, desc: str) -> tqdm:
    """A progress bar on stderr, shown only on a terminal."""
    return tqdm(total=total, desc=desc, unit="step", file=sys.stderr, disable=None, leave=False, dynamic_ncols=True)
