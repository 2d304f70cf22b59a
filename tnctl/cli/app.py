"""The `tnctl` command: parses options, runs one subcommand, turns bad input into one line and exit 2."""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

from sim.errors import ConfigError
from tnctl import __version__
from tnctl.cli.commands import COMMANDS
from tnctl.cli.options import Parser, flag_message
from tnctl.cli.signals import Terminated


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; only `command`'s module is imported (None: every command, e.g. for docs)."""
    parser = Parser(prog="tnctl", description="Tustin-Net adaptive MPC of a MuJoCo double pendulum, headless.")
    parser.add_argument("--version", action="version", version=f"tnctl {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, help_text in COMMANDS.items():
        if command is None or name == command:
            importlib.import_module(f"tnctl.cli.{name.replace('-', '_')}").register(sub)
        else:
            sub.add_parser(name, help=help_text)  # listed in --help; never parsed in this run
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), "")
    parser = build_parser(command if command in COMMANDS else "")
    args = parser.parse_args(argv)
    try:
        if getattr(args, "seed", 0) < 0:  # numpy's generators take no negative seed: say so before any work
            raise ConfigError(f"--seed must be an integer >= 0, got {args.seed}")
        return int(args.func(args) or 0)
    except ConfigError as err:
        print(f"tnctl: error: {flag_message(str(err), getattr(args, 'field_flags', None) or {})}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `tnctl params show | head -1`: the reader has what it wanted, as with any Unix tool
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error when Python flushes stdout
        return 0
    except OSError as err:  # a write (or read) the system refused, at any time: one line; atomic writes left nothing half-written
        where = f"{err.filename}: " if err.filename else ""
        print(f"tnctl: error: {where}{err.strerror or err}", file=sys.stderr)
        return 2
    except Terminated:  # SIGTERM, within a command that takes it as Ctrl-C (`tnctl.cli.signals.stop_signals`)
        print("tnctl: terminated", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print("tnctl: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
