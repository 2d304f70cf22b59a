"""One declaration per option: the flag, the settings field it sets, how its text parses and prints, and its help.

A command declares its plain options (one option, one field's value) as a table of `Option`s, and the table gives
all four directions, so that they cannot drift apart:

- `add_options`: the argparse arguments (type, default from the settings class, help with that default);
- `field_values`: the settings fields of parsed arguments (`{"n_open_loop": 450, ...}`);
- `argv_of`: the command line that gives a settings object back (defaults left out; `tnctl.cli.argv`);
- `field_flags`: which option feeds which field, for the errors the library raises (`CollectConfig.n_open_loop`
  becomes `--open-loop`: `tnctl.cli.options.name_fields`).

The library's settings know no option: the table lives here, in the CLI. Options whose text is not one field's value
(a state by joint names, a switch, a bound per joint, a value the mechanism resolves) keep their own code beside it.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any, Literal, overload

from tnctl.sim.conventions import format_number
from tnctl.sim.errors import ConfigError


@overload
def parse_floats(text: str, what: str, n: Literal[2]) -> tuple[float, float]: ...
@overload
def parse_floats(text: str, what: str, n: Literal[3]) -> tuple[float, float, float]: ...
@overload
def parse_floats(text: str, what: str, n: Literal[4]) -> tuple[float, float, float, float]: ...
@overload
def parse_floats(text: str, what: str, n: int | None = None) -> tuple[float, ...]: ...
def parse_floats(text: str, what: str, n: int | None = None) -> tuple[float, ...]:
    """`1,2.5,-3` -> (1.0, 2.5, -3.0); with `n`, exactly that many (and so typed, for the small `n` in use)."""
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"{what} {text!r}: expected comma-separated numbers") from None
    if n is not None and len(vals) != n:
        raise ConfigError(f"{what} {text!r}: expected {n} comma-separated numbers, got {len(vals)}")
    return vals


#: How an option's text becomes its field's value: a number, a word, comma-separated numbers or words (a tuple), a word given
#: once per use ("append": `--set A --set B` is `sets=("A", "B")`), or no text at all (a switch that sets its field to
#: True, "on": `--realtime`; or to False, "off": `--no-terminal` is `terminal=False`).
Kind = Literal["int", "float", "str", "floats", "words", "on", "off", "append"]


@dataclass(frozen=True)
class Option:
    """An option bound to one settings field.

    Attributes:
        field: the settings field it sets (`n_open_loop`); the parsed arguments keep the value under this name.
        flag: the option (`--open-loop`).
        help: its help; `{default}` is replaced by the default's text.
        kind: how its text parses (`Kind`).
        metavar: its value's name in the usage (None: argparse's).
        count: "floats" only: how many numbers (None: any).
        action: an argparse action of its own for a word (`tnctl.cli.options.TypedName`), None: argparse's store.
        required: the command needs it (no default: `plant serve --port`).
    """

    field: str
    flag: str
    help: str
    kind: Kind = "float"
    metavar: str | None = None
    count: int | None = None
    action: type[argparse.Action] | None = None
    required: bool = False

    def text(self, value: Any) -> str:
        """The option's text for a value of its field (`1,2` for a tuple, `0.1` for a float: exactly, read back)."""
        if self.kind in ("floats", "words"):
            return ",".join(map(format_number, value)) if self.kind == "floats" else ",".join(value)
        return format_number(value) if self.kind == "float" else str(value)

    def parse(self, value: Any) -> Any:
        """The field's value from what argparse stored (a "floats" option keeps its text until here)."""
        if self.kind == "floats" and isinstance(value, str):
            return parse_floats(value, self.flag, self.count)
        if self.kind == "words" and isinstance(value, str):
            return tuple(word.strip() for word in value.split(",") if word.strip())
        return tuple(value) if self.kind == "append" else value

    def argv(self, value: Any) -> list[str]:
        """The command-line words that set the field to `value`."""
        if self.kind == "append":
            return [word for item in value for word in (self.flag, item)]
        return [self.flag] if self.kind in ("on", "off") else [self.flag, self.text(value)]


_TYPES: dict[str, Any] = {"int": int, "float": float, "str": str, "floats": str, "words": str}


def add_options(group: argparse._ActionsContainer, options: Sequence[Option], defaults: object | None, shown: object | None = None) -> None:
    """Add each option to `group` (a parser or an argument group), its default the field's in `defaults`; None: no
    default (None: the option was not given, and something else decides, e.g. `train`'s preset), the help's
    `{default}` then the field's in `shown`."""
    for opt in options:
        default = None if defaults is None else getattr(defaults, opt.field)
        said = default if shown is None else getattr(shown, opt.field)
        if opt.kind in ("on", "off"):
            action = "store_true" if opt.kind == "on" else "store_false"
            group.add_argument(opt.flag, dest=opt.field, action=action, default=default, help=opt.help)
            continue
        if opt.kind == "append":  # argparse appends to the default: a fresh list each parse
            group.add_argument(opt.flag, dest=opt.field, action="append", default=[], metavar=opt.metavar, help=opt.help)
            continue
        helps = opt.help.replace("{default}", "none" if said is None else opt.text(said))
        if opt.action is not None:
            group.add_argument(opt.flag, dest=opt.field, action=opt.action, default=default, metavar=opt.metavar, help=helps)
            continue
        if opt.required:
            group.add_argument(opt.flag, dest=opt.field, type=_TYPES[opt.kind], metavar=opt.metavar, help=helps, required=True)
            continue
        group.add_argument(
            opt.flag, dest=opt.field, type=_TYPES[opt.kind], metavar=opt.metavar, help=helps,
            default=opt.text(default) if opt.kind in ("floats", "words") and default is not None else default,
        )  # fmt: skip


def field_values(args: argparse.Namespace, options: Sequence[Option], missing_ok: bool = False) -> dict[str, Any]:
    """The fields the options set, from parsed arguments: `{field: value}` (a "floats" option checked and split);
    with `missing_ok`, the options a command does not have are left out (their fields keep the class's default)."""
    return {opt.field: opt.parse(getattr(args, opt.field)) for opt in options if not missing_ok or hasattr(args, opt.field)}


def argv_of(settings: object, options: Sequence[Option], defaults: object) -> list[str]:
    """The options that give `settings` its fields, those equal to `defaults` left out (in the table's order)."""
    out: list[str] = []
    for opt in options:
        value = getattr(settings, opt.field)
        if value != getattr(defaults, opt.field):
            out += opt.argv(value)
    return out


def field_flags(options: Sequence[Option], owner: type, *also: type) -> dict[str, str]:
    """`{"Owner.field": flag}` for `name_fields`, for `owner` and each class in `also` that has the field (a config
    the settings build, whose errors name its own class). Raises TypeError on a field `owner` does not have (a
    table's typo)."""
    known = {f.name for f in fields(owner)}
    unknown = [opt.field for opt in options if opt.field not in known]
    if unknown:
        raise TypeError(f"{owner.__name__} has no field {', '.join(unknown)}")
    out = {f"{owner.__name__}.{opt.field}": opt.flag for opt in options}
    for cls in also:
        names = {f.name for f in fields(cls)}
        out |= {f"{cls.__name__}.{opt.field}": opt.flag for opt in options if opt.field in names}
    return out


def flag_of(options: Sequence[Option], field: str) -> str:
    """The option that sets `field` (KeyError if none does)."""
    for opt in options:
        if opt.field == field:
            return opt.flag
    raise KeyError(field)
