"""Parameter overrides: parameter-set XML files and `--set KIND/NAME/ATTR=VALUE`, applied by name.

A parameter set is a small XML file whose children name a model element and the attributes to
change::

    <params name="changed" description="...">
      <joint name="shoulder" damping="0.01"/>
      <body name="link2" mass="0.3" inertia="0.00625"/>
    </params>

Both forms become the same list of `Override`s, applied in order onto the `dm_control.mjcf` model.
On a body, `mass`, `com` and `inertia` address the body's `<inertial>`: `com` is the distance of
the centre of mass along the link (one number) or its position (three), `inertia` is the inertia
about the axes perpendicular to the link, hinge axis included (one number), or the diagonal
inertia (three). `option/ATTR=VALUE` addresses the singleton `<option>`.
"""

from __future__ import annotations

import os
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from lxml import etree

from tnctl.sim.errors import ConfigError


def _assets() -> Path:
    """The assets folder: `tnctl/sim/assets` in an installed package (package data), else the source tree's `assets/`."""
    here = Path(__file__).resolve().parent
    installed = here / "assets"
    return installed if (installed / "double_pendulum.xml").is_file() else here.parent.parent / "assets"


ASSETS = _assets()
PARAMS_DIR = ASSETS / "params"

#: Element kinds an override may address (MJCF tags); `option` has no name.
ELEMENT_KINDS = ("body", "joint", "actuator", "geom", "site", "option")
#: Body-level aliases mapped onto the body's <inertial>.
BODY_INERTIAL_ALIASES = ("mass", "com", "inertia")


@dataclass(frozen=True)
class Override:
    """One attribute change on one named element.

    Attributes:
        kind: MJCF element tag, one of `ELEMENT_KINDS`.
        name: element name ("" for `option`).
        attr: attribute name (or a body alias of `BODY_INERTIAL_ALIASES`).
        value: the value as written (MJCF text; arrays space-separated).
        source: where it came from, for error messages (`PlantSpec.sets`, "changed.xml:4").
    """

    kind: str
    name: str
    attr: str
    value: str
    source: str

    @property
    def key(self) -> str:
        """`KIND/NAME/ATTR` as typed on the command line."""
        return f"{self.kind}/{self.attr}" if self.kind == "option" else f"{self.kind}/{self.name}/{self.attr}"


def parse_set(text: str, source: str = "PlantSpec.sets") -> Override:
    """Parse one `KIND/NAME/ATTR=VALUE` (or `option/ATTR=VALUE`); `source` names where it was given, in errors."""
    key, sep, value = text.partition("=")
    parts = key.strip().split("/")
    if not sep or not value.strip():
        raise ConfigError(f"{source} {text!r}: expected KIND/NAME/ATTR=VALUE, e.g. joint/shoulder/damping=0.01")
    kind = parts[0]
    if kind not in ELEMENT_KINDS:
        raise ConfigError(f"{source} {text!r}: unknown element kind {kind!r}; valid kinds: {', '.join(ELEMENT_KINDS)}")
    if kind == "option":
        if len(parts) != 2 or not parts[1]:
            raise ConfigError(f"{source} {text!r}: expected option/ATTR=VALUE, e.g. option/timestep=0.001")
        return Override("option", "", parts[1], value.strip(), source)
    if len(parts) != 3 or not all(parts):
        raise ConfigError(f"{source} {text!r}: expected KIND/NAME/ATTR=VALUE, e.g. joint/shoulder/damping=0.01")
    return Override(kind, parts[1], parts[2], value.strip(), source)


def names_a_path(text: str, names: Collection[str]) -> bool:
    """Whether an option taking a shipped NAME or a PATH (`--mechanism`, `--params`) was given a path: text with a
    folder part (`./x`, `a/x`: the raw text, since `Path("./x").parent` is `.`), ending in `.xml`, or naming an
    existing file or folder that is none of the shipped `names` (a shipped name typed with a file of that name
    beside it is ambiguous: `check_unambiguous`)."""
    separators = [sep for sep in ("/", os.sep, os.altsep) if sep]
    if any(sep in text for sep in separators) or Path(text).suffix == ".xml":
        return True
    return text not in names and os.path.lexists(text)


def check_file(path: Path, what: str) -> Path:
    """`path` if it is a regular file, else one line saying what it is (`what`: "mechanism 'x'")."""
    if path.is_dir():
        raise ConfigError(f"{what} is a folder, not an XML file")
    if not path.exists():
        raise ConfigError(f"{what}: no such file")
    if not path.is_file():
        raise ConfigError(f"{what} is not a regular file (an XML file is)")
    return path


def check_unambiguous(name: str, shipped: Path, option: str) -> None:
    """Refuse a shipped `name` that is also a file in the working folder: which one was meant cannot be told (for
    a name the user typed; a default is no choice of theirs)."""
    if os.path.lexists(name) and not os.path.isdir(name):
        raise ConfigError(
            f"{option} {name!r} is ambiguous: the shipped one ({shipped}) or the file ./{name} in this folder; give "
            f"{option} ./{name} for the file, or run from another folder (or rename the file) for the shipped one"
        )


def resolve_params_path(params: str, mechanism: str | None = "double_pendulum", source: str = "PlantSpec.params") -> Path | None:
    """A parameter-set name (`assets/params/MECHANISM/NAME.xml`) or a path to an XML file (`names_a_path`).

    None for "nominal" on a mechanism that ships no parameter sets (a file: `mechanism` None): its file as
    written is its nominal.
    """
    folder = PARAMS_DIR / mechanism if mechanism is not None else None
    names = {"nominal"} | ({p.stem for p in folder.glob("*.xml")} if folder is not None else set())
    if names_a_path(params, names):
        return check_file(Path(params), f"parameter file {params!r}")
    if mechanism is None:
        if params == "nominal":
            return None
        raise ConfigError(
            f"{source}: unknown parameter set {params!r}: a mechanism from a file has only nominal (the file as written); give a path"
        )
    assert folder is not None  # a shipped mechanism's
    path = folder / f"{params}.xml"
    if path.is_file():
        return path
    if params == "nominal":
        return None
    sets = sorted(p.stem for p in folder.glob("*.xml")) or ["nominal (the file as written)"]
    raise ConfigError(
        f"{source}: unknown parameter set {params!r} for mechanism {mechanism!r}; its sets: {', '.join(sets)} (or give a path)"
    )


def read_params_file(path: Path) -> list[Override]:
    """Read a parameter-set file into overrides, in document order."""
    try:
        root = etree.parse(str(path)).getroot()
    except etree.XMLSyntaxError as err:
        line = err.lineno if err.lineno is not None else "?"
        raise ConfigError(f"{path}:{line}: malformed XML: {err.msg}") from None
    except OSError as err:
        raise ConfigError(f"{path}: cannot read: {err}") from None
    if root.tag != "params":
        raise ConfigError(f"{path}:{root.sourceline}: root element must be <params>, found <{root.tag}>")
    out: list[Override] = []
    for el in root:
        if not isinstance(el.tag, str):  # comments, processing instructions
            continue
        where = f"{path.name}:{el.sourceline}"
        if el.tag not in ELEMENT_KINDS:
            raise ConfigError(f"{where}: unknown element kind <{el.tag}>; valid kinds: {', '.join(ELEMENT_KINDS)}")
        attrs = dict(el.attrib)
        name = attrs.pop("name", "")
        if el.tag != "option" and not name:
            raise ConfigError(f"{where}: <{el.tag}> needs a name attribute naming the model element")
        if not attrs:
            raise ConfigError(f"{where}: <{el.tag} name={name!r}> changes no attribute")
        out.extend(Override(el.tag, name, a, v, where) for a, v in attrs.items())
    return out


def _floats(ov: Override) -> np.ndarray:
    try:
        return np.array([float(t) for t in ov.value.replace(",", " ").split()], dtype=float)
    except ValueError:
        raise ConfigError(f"{ov.source}: {ov.key}={ov.value!r} is not a number list") from None


def _find(root, ov: Override):
    if ov.kind == "option":
        return root.option
    el = root.find(ov.kind, ov.name)
    if el is None:
        names = [e.name for e in root.find_all(ov.kind) if e.name]
        raise ConfigError(f"{ov.source}: no {ov.kind} named {ov.name!r} in the model; valid {ov.kind} names: {', '.join(names)}")
    return el


def _apply_body_alias(body, ov: Override) -> None:
    inertial = body.inertial
    if inertial is None:
        raise ConfigError(f"{ov.source}: body {ov.name!r} has no <inertial> to set {ov.attr} on")
    vals = _floats(ov)
    if ov.attr == "mass":
        if vals.size != 1:
            raise ConfigError(f"{ov.source}: {ov.key} takes one number, got {ov.value!r}")
        inertial.mass = float(vals[0])
    elif ov.attr == "com":
        if vals.size == 1:
            inertial.pos = np.array([0.0, 0.0, vals[0]])
        elif vals.size == 3:
            inertial.pos = vals
        else:
            raise ConfigError(f"{ov.source}: {ov.key} takes 1 number (along the link) or 3, got {ov.value!r}")
    else:  # inertia
        old = np.asarray(inertial.diaginertia, dtype=float)
        if vals.size == 1:
            inertial.diaginertia = np.array([vals[0], vals[0], old[2]])
        elif vals.size == 3:
            inertial.diaginertia = vals
        else:
            raise ConfigError(f"{ov.source}: {ov.key} takes 1 number (perpendicular axes) or 3, got {ov.value!r}")


def apply_overrides(root, overrides: list[Override]) -> None:
    """Apply `overrides` in order onto the mjcf model `root` (mutates it)."""
    for ov in overrides:
        el = _find(root, ov)
        if ov.kind == "body" and ov.attr in BODY_INERTIAL_ALIASES:
            _apply_body_alias(el, ov)
            continue
        valid = sorted(el.spec.attributes)
        if ov.kind == "body":
            valid = sorted(valid + list(BODY_INERTIAL_ALIASES))
        if ov.attr == "name" or ov.attr not in el.spec.attributes:
            raise ConfigError(
                f"{ov.source}: {ov.kind} has no attribute {ov.attr!r}; valid attributes: {', '.join(a for a in valid if a != 'name')}"
            )
        try:
            el.set_attributes(**{ov.attr: ov.value})
        except (ValueError, TypeError) as err:
            v = ov.value.strip()
            # `--set "a/b/c='-1 1'"`: inside double quotes the shell passes the single quotes on
            quoted = "; drop the quotes around the value" if len(v) > 1 and v[0] == v[-1] and v[0] in "'\"" else ""
            raise ConfigError(f"{ov.source}: {ov.key}={ov.value!r} is not a valid value ({_one_line(err)}){quoted}") from None


def _one_line(err: Exception) -> str:
    return " ".join(str(err).split())
