"""`tnctl experiment paper --out DIR`: every experiment of the paper from the shipped model."""

from __future__ import annotations

import argparse
import sys

from tnctl.cli.commands import COMMANDS
from tnctl.cli.live import live_streams
from tnctl.cli.options import add_force_arg, add_live_args
from tnctl.sim.errors import ConfigError
from tnctl.sim.io import check_replaceable

EXPERIMENTS = ("paper", "demo")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("experiment", help=COMMANDS["experiment"])
    p.add_argument("name", help="paper (every experiment of the paper) or demo (the main job: fixed vs adaptive on the changed plant)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (one subfolder per experiment)")
    p.add_argument("--quick", action="store_true", help="shortened episodes and a tiny dataset (what the test suite runs)")
    p.add_argument("--seed", type=int, default=0, help="seed of every episode (default 0)")
    p.add_argument("-v", "--verbose", action="store_true", help="print each command and its output (to stderr)")
    add_force_arg(p, "output folder (its experiments are run again and their files replaced)")
    add_live_args(p, runs=True)  # each closed-loop and estimation run streams as it goes, one recording each
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.name not in EXPERIMENTS:
        raise ConfigError(f"unknown experiment {args.name!r}; valid: {', '.join(EXPERIMENTS)}")
    from tnctl.cli.argv import experiment_argv
    from tnctl.experiments.paper import claims, run_demo, run_paper

    check_replaceable(args.out, None, "output folder", args.force)
    live = live_streams(args)
    log = (lambda s: print(s, file=sys.stderr)) if args.verbose else (lambda s: print(s, file=sys.stderr) if s.startswith("[") else None)
    if args.name == "demo":
        _, table = run_demo(args.out, seed=args.seed, log=log, duration=3.0 if args.quick else 10.0, live=live, command_of=experiment_argv)
        print(table)
        return 0
    metrics = run_paper(args.out, quick=args.quick, seed=args.seed, log=log, live=live, command_of=experiment_argv)
    print(f"\nwrote {args.out}/metrics.json and {args.out}/report.md")
    for claim, measured, ok in claims(metrics):
        print(f"[{verdict(ok, args.quick)}] {claim}: {measured}")
    return 0


def verdict(ok: bool | None, quick: bool) -> str:
    """How a claim is marked: a quick run's figures are not the reference ones, so it claims nothing."""
    if quick:
        return "quick run, not the reference"
    return "holds" if ok else ("does not hold: copes here" if ok is None else "DOES NOT HOLD")
