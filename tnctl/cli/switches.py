"""`--switch-at` with `--switch-params`/`--switch-set`: the plant change of `control` and `plant serve` (docs/plant.md,
"Switches"). A module of its own so that `plant serve` does not import the controllers (and torch) with `control`."""

from __future__ import annotations

import argparse

import numpy as np

from tnctl.sim.errors import ConfigError
from tnctl.sim.switch import switch_spec


def switches_from_args(args: argparse.Namespace, duration: float | None = None) -> tuple[tuple[float, str, tuple[str, ...]], ...]:
    """`--switch-at T` with `--switch-params` and/or `--switch-set`: one plant change within `[0, duration)` s (None:
    `--duration`; `plant serve` has no episode length of its own), checked up front."""
    if args.switch_at is None:
        if args.switch_params is not None or args.switch_set:
            raise ConfigError("--switch-params/--switch-set need --switch-at T (the time of the switch)")
        return ()
    duration = args.duration if duration is None else duration
    if not (np.isfinite(args.switch_at) and 0 <= args.switch_at < duration):
        raise ConfigError(f"--switch-at {args.switch_at:g} s is outside the episode [0, {duration:g}) s")
    if args.switch_params is None and not args.switch_set:
        raise ConfigError("--switch-at needs --switch-params NAME and/or --switch-set KIND/NAME/ATTR=VALUE")
    spec = switch_spec(
        args.params, tuple(args.sets), tuple(getattr(args, "plant_sets", ())), args.switch_params, tuple(args.switch_set), args.mechanism
    )
    return ((float(args.switch_at), spec.params, spec.sets),)
