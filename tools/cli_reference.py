"""Write docs/cli.md, the CLI reference, from the `tnctl` argparse parser.

    python tools/cli_reference.py            # rewrite docs/cli.md
    python tools/cli_reference.py --check    # exit 1 if docs/cli.md is not what the parser says

Every command and subcommand, every option with its metavar, default and help, in the order the
parser declares them. tests/test_docs.py regenerates the page in memory and fails if the file
differs, so the reference cannot drift from the code.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import tnctl  # noqa: E402, F401  first: it sets MUJOCO_GL and OPENBLAS_NUM_THREADS before numpy loads
from tnctl.cli import build_parser  # noqa: E402
from tnctl.cli.commands import COMMANDS  # noqa: E402

OUT = ROOT / "docs" / "cli.md"
#: Defaults that depend on the machine the page is generated on, shown as what they mean.
MACHINE_DEFAULTS = {"workers": "all cores"}

HEADER = """# CLI reference

Generated from the parser by `python tools/cli_reference.py`; `tests/test_docs.py` fails when this
page and the parser disagree. What the commands promise (exit codes, errors, `--force`, progress
lines) is in [reliability.md](reliability.md).

Run a command as `tnctl COMMAND ...` (the `.venv/bin/tnctl` script that `make demo` installs) or
`python -m tnctl COMMAND ...`. `tnctl COMMAND --help` prints the same options.

| command | what it does |
| --- | --- |
"""


def _cell(text: object) -> str:
    """Text for one table cell: one line, pipes and backticks kept legible."""
    return " ".join(str(text).split()).replace("|", "\\|")


def _code(text: str) -> str:
    text = _cell(text)
    return f"``{text}``" if "`" in text else f"`{text}`"


def _expand(action: argparse.Action) -> str:
    """The action's help with argparse's `%(default)s`-style fields filled in."""
    text = action.help or ""
    if "%" in text:  # argparse's own formatting: `%(default)s` fields, `%%` a percent sign
        fields = {k: v for k, v in vars(action).items() if v is not argparse.SUPPRESS}
        fields["default"] = action.default
        text = text % fields
    return text


def _default(action: argparse.Action) -> str:
    if action.dest in MACHINE_DEFAULTS:
        return MACHINE_DEFAULTS[action.dest]
    if isinstance(action, argparse._StoreTrueAction):  # a switch: whether it is on when not given
        return "off" if action.default is False else "on"
    if isinstance(action, argparse._StoreFalseAction):  # `--no-terminal` stores terminal=False: off unless given
        return "off" if action.default is True else "on"
    if action.default is None or action.default is argparse.SUPPRESS:
        return ""
    if action.default == []:
        return ""
    if action.default == "":
        return '`""`'
    if isinstance(action.default, (str, Path)) and str(action.default).startswith(str(ROOT) + "/"):
        return _code(str(action.default)[len(str(ROOT)) + 1 :])  # a path inside the repository: as a clone has it
    return _code(repr(action.default) if not isinstance(action.default, str) else action.default)


def _name(action: argparse.Action) -> str:
    if not action.option_strings:
        return _code(action.metavar or action.dest)
    names = ", ".join(action.option_strings)
    takes_value = action.nargs != 0
    if takes_value:
        metavar = action.metavar or action.dest.upper()
        return _code(f"{names} {metavar}")
    return _code(names)


def _options_table(parser: argparse.ArgumentParser) -> list[str]:
    lines: list[str] = []
    for group in parser._action_groups:
        skip = (argparse._HelpAction, argparse._VersionAction, argparse._SubParsersAction)
        actions = [a for a in group._group_actions if not isinstance(a, skip) and a.help != argparse.SUPPRESS]
        if not actions:
            continue
        title = group.title or "options"
        lines += ["", f"*{title}*", "", "| option | default | what |", "| --- | --- | --- |"]
        for a in actions:
            required = " (required)" if a.required and a.option_strings else ""
            repeat = " (repeatable)" if isinstance(a, argparse._AppendAction) and "repeatable" not in (a.help or "") else ""
            lines.append(f"| {_name(a)} | {_default(a)} | {_cell(_expand(a))}{required}{repeat} |")
    return lines


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            return dict(a.choices)
    return {}


def _helps(parser: argparse.ArgumentParser) -> dict[str, str]:
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            return {c.dest: c.help or "" for c in a._choices_actions}
    return {}


def render() -> str:
    """The whole page, from `tnctl.cli.build_parser(None)` (every command registered)."""
    parser = build_parser(None)
    commands = _subparsers(parser)
    helps = _helps(parser)
    out = [HEADER.rstrip("\n")]
    for name in commands:
        out.append(f"| [`{name}`](#tnctl-{name}) | {_cell(helps.get(name, COMMANDS.get(name, '')))} |")
    out += ["", "Every command also takes `-h`/`--help`; `tnctl --version` prints the version."]
    for name, sub in commands.items():
        out += ["", f"## tnctl {name}", "", _cell(helps.get(name, ""))]
        out += _options_table(sub)
        for sub_name, subsub in _subparsers(sub).items():
            out += ["", f"### tnctl {name} {sub_name}", "", _cell(_helps(sub).get(sub_name, ""))]
            out += _options_table(subsub)
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="compare with docs/cli.md instead of writing it")
    args = ap.parse_args(argv)
    text = render()
    if args.check:
        same = OUT.is_file() and OUT.read_text() == text
        print("docs/cli.md is up to date" if same else "docs/cli.md differs from the parser: run python tools/cli_reference.py")
        return 0 if same else 1
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(text)
    print(f"wrote {OUT.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
