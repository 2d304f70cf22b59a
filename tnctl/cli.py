"""The `tnctl` command: parses options, runs one subcommand, turns bad input into one line and exit 2."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from sim.errors import ConfigError
from tnctl import __version__
from tnctl.commands import collect, control, estimate, evaluate, experiment, params, robustness, simulate, sweep, train

COMMANDS = (params, simulate, control, collect, train, evaluate, estimate, sweep, robustness, experiment)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tnctl", description="Tustin-Net adaptive MPC of a MuJoCo double pendulum, headless.")
    parser.add_argument("--version", action="version", version=f"tnctl {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMANDS:
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ConfigError as err:
        print(f"tnctl: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("tnctl: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
