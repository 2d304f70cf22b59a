"""The `tnctl` command: parses options, runs one subcommand, turns bad input into one line and exit 2."""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
import warnings
from collections.abc import Sequence

from tnctl import __version__
from tnctl.cli.commands import COMMANDS
from tnctl.cli.options import Parser, check_typed_names, flag_message
from tnctl.cli.signals import Terminated
from tnctl.sim.errors import ConfigError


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


class _Notes(logging.Handler):
    """The library's notes about the plant (`tnctl.sim.model.log`) as `tnctl: note: ...` lines on stderr (as it is now:
    tests and pipes swap it)."""

    def emit(self, record: logging.LogRecord) -> None:
        print(f"tnctl: note: {record.getMessage()}", file=sys.stderr)


#: Python's own warning format, and where tnctl's modules live: a warning raised in them is tnctl's own.
_PYTHON_FORMAT = warnings.formatwarning
_PACKAGE = os.path.realpath(os.path.dirname(os.path.dirname(__file__))) + os.sep


def _warning_line(message: Warning | str, category: type[Warning], filename: str, lineno: int, line: str | None = None) -> str:
    """A tnctl warning as the command line shows it: one line, `tnctl: warning: ...`, not Python's file, line and
    source; any other package's as Python shows it."""
    if os.path.realpath(filename).startswith(_PACKAGE):
        return f"tnctl: warning: {message}\n"
    return _PYTHON_FORMAT(message, category, filename, lineno, line)


def _quiet_logs() -> None:
    """The library's notes and warnings (an estimator's rolled-back step) as one line each (`main` puts Python's
    warning format back when it returns); absl's warnings (dm_control logs MuJoCo's own warnings through it: 'Inertia
    matrix is too close to singular', 'Nan, Inf or huge value ...') are not shown, since tnctl reports what they mean
    itself (a divergence, a refused plant). Only absl's logger is quietened. A sweep's forked workers inherit both."""
    warnings.formatwarning = _warning_line
    notes = logging.getLogger("tnctl.sim.model")
    if not any(isinstance(h, _Notes) for h in notes.handlers):
        notes.addHandler(_Notes())
        notes.propagate = False
    logging.getLogger("absl").setLevel(logging.ERROR)


def _subcommand(parser: argparse.ArgumentParser, args: argparse.Namespace) -> argparse.ArgumentParser:
    """The parser of the (sub)command `args` were parsed for: `tnctl plant serve`'s for `plant serve ...`."""
    while True:
        sub = next((a for a in parser._actions if isinstance(a, argparse._SubParsersAction)), None)
        name = getattr(args, sub.dest, None) if sub is not None else None
        if sub is None or name not in sub.choices:
            return parser
        parser = sub.choices[name]


def _owners(parser: argparse.ArgumentParser) -> dict[str, list[str]]:
    """Every option string of every (sub)command, with the commands (`prog`) that have it."""
    out: dict[str, list[str]] = {}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in dict.fromkeys(action.choices.values()):  # aliases share a parser
                for option, progs in _owners(sub).items():
                    out.setdefault(option, []).extend(progs)
        for option in action.option_strings:
            out.setdefault(option, []).append(parser.prog)
    return out


def refuse_unknown(parser: argparse.ArgumentParser, args: argparse.Namespace, unknown: list[str]) -> int:
    """Arguments the command does not take. An option of another command is named with its command in one line
    (`--lockstep is an option of 'tnctl plant serve'`, exit 2); anything else gets argparse's usage and `error:`
    line of the command itself (argparse would give the top-level `tnctl`'s)."""
    command = _subcommand(parser, args)
    owners = _owners(build_parser(None))
    for arg in unknown:
        option = arg.split("=", 1)[0]
        elsewhere = [prog for prog in owners.get(option, []) if prog != command.prog] if arg.startswith("-") else []
        if elsewhere:
            where = " and ".join(f"'{prog}'" for prog in dict.fromkeys(elsewhere))
            print(f"tnctl: error: {option} is an option of {where}, not of '{command.prog}'", file=sys.stderr)
            return 2
    command.error(f"unrecognized arguments: {' '.join(unknown)}")  # exits 2


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command `argv` (default: the process's arguments); its exit status."""
    previous = warnings.formatwarning
    try:
        return _main(argv)
    finally:
        warnings.formatwarning = previous


def _main(argv: Sequence[str] | None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    _quiet_logs()
    command = next((a for a in argv if not a.startswith("-")), "")
    parser = build_parser(command if command in COMMANDS else "")
    args, unknown = parser.parse_known_args(argv)
    if unknown:
        return refuse_unknown(parser, args, unknown)
    try:
        if getattr(args, "seed", 0) < 0:  # numpy's generators take no negative seed: say so before any work
            raise ConfigError(f"--seed must be an integer >= 0, got {args.seed}")
        check_typed_names(args)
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
