"""`tnctl experiment paper --out DIR`: every experiment of the paper from the shipped model."""

from __future__ import annotations

import argparse
import sys

from sim.errors import ConfigError

EXPERIMENTS = ("paper",)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("experiment", help="reproduce the paper's experiments: metrics.json, report.md, figures, recordings")
    p.add_argument("name", help=f"which experiment set: {', '.join(EXPERIMENTS)}")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (one subfolder per experiment)")
    p.add_argument("--quick", action="store_true", help="shortened episodes and a tiny dataset (what the test suite runs)")
    p.add_argument("--seed", type=int, default=0, help="seed of every episode (default 0)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.name not in EXPERIMENTS:
        raise ConfigError(f"unknown experiment {args.name!r}; valid: {', '.join(EXPERIMENTS)}")
    from tnctl.experiments import claims, run_paper

    metrics = run_paper(args.out, quick=args.quick, seed=args.seed, log=lambda s: print(s, file=sys.stderr))
    print(f"\nwrote {args.out}/metrics.json and {args.out}/report.md")
    held = claims(metrics)
    for claim, measured, ok in held:
        print(f"[{'holds' if ok else 'DOES NOT HOLD'}] {claim}: {measured}")
    return 0
