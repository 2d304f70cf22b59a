"""Load the MJCF plant, apply parameter overrides, check the values are physical, compile, export.

Overrides compose in a fixed order: the base model, then the parameter-set file, then each `--set`
in the order given. Every bad input becomes a one-line `ConfigError` naming where it came from.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import logging
import math
import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # headless: dm_control must never ask for a display

import mujoco
import numpy as np
from dm_control import mjcf
from lxml import etree

from tnctl.sim.conventions import CONTROL_PERIOD
from tnctl.sim.errors import ConfigError
from tnctl.sim.mechanism import Mechanism
from tnctl.sim.overrides import (
    ASSETS,
    Override,
    apply_overrides,
    check_file,
    names_a_path,
    parse_set,
    read_params_file,
    resolve_params_path,
)

#: Where the notes about a plant go (`degree_note`): the CLI prints them as `tnctl: note: ...`.
log = logging.getLogger(__name__)

#: The mechanism every command builds unless told otherwise.
DEFAULT_MECHANISM = "double_pendulum"
BASE_XML = ASSETS / f"{DEFAULT_MECHANISM}.xml"


def shipped_mechanisms() -> list[str]:
    """The mechanisms shipped under `assets/` (their MJCF files' stems)."""
    return sorted(p.stem for p in ASSETS.glob("*.xml"))


def resolve_mechanism(mechanism: str) -> tuple[str, Path]:
    """`--mechanism NAME|PATH`: a shipped name (`assets/NAME.xml`) or an MJCF file; returns (name, file).

    A file is anything `names_a_path` says is one; its name is its stem (it gets none of a shipped mechanism's
    parameter sets or models: `shipped_name`). Refused with one line: a file that is not there, a folder, a
    device. (A shipped name typed on the command line with a file of that name beside it is refused by the CLI:
    `check_unambiguous`.)
    """
    if names_a_path(mechanism, shipped_mechanisms()):
        path = check_file(Path(mechanism), f"mechanism {mechanism!r}")
        return path.stem, path
    shipped = ASSETS / f"{mechanism}.xml"
    if not shipped.is_file():
        raise ConfigError(f"unknown mechanism {mechanism!r}; shipped: {', '.join(shipped_mechanisms())} (or give an MJCF file)")
    return mechanism, shipped


def shipped_name(mechanism: str) -> str | None:
    """The shipped mechanism `--mechanism` names, or None for a file (whose stem may well be a shipped name:
    it gets none of the shipped mechanism's parameter sets or models)."""
    return None if names_a_path(mechanism, shipped_mechanisms()) else mechanism


#: The position measurement noise std where the mechanism's file declares none (the paper's), rad (m on a slide).
DEFAULT_MEAS_NOISE = 0.002


@dataclass(frozen=True)
class PlantSpec:
    """Which plant, and how it runs: one validated description that the episodes' settings nest.

    Attributes:
        params: parameter-set name (`assets/params/MECHANISM/NAME.xml`) or path to one; "" for the bare file.
        sets: `--set KIND/NAME/ATTR=VALUE` strings, applied after the file, in order.
        mechanism: a shipped mechanism's name or an MJCF file (`--mechanism`).
        meas_noise: std of the Gaussian noise on measured positions, rad (m on a slide); None: the sensors the
            mechanism's file declares (`Mechanism.sensor_noise`), else `DEFAULT_MEAS_NOISE` (`resolved_meas_noise`).
        torque_noise: std of Gaussian noise on the commanded torque, N m.
        delay: actuation delay, s.
        switches: mid-episode plant changes `(time s, params, sets)`.

    `build` reads the mechanism, the parameter set and the overrides; a run reads the rest (`PlantConfig`).
    """

    params: str = "nominal"
    sets: tuple[str, ...] = ()
    mechanism: str = DEFAULT_MECHANISM
    meas_noise: float | None = None
    torque_noise: float = 0.0
    delay: float = 0.0
    switches: tuple[tuple[float, str, tuple[str, ...]], ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "sets", tuple(self.sets))
        object.__setattr__(self, "switches", tuple((float(t), p, tuple(s)) for t, p, s in self.switches))
        for name in ("meas_noise", "torque_noise", "delay"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"PlantSpec.{name} must be finite and >= 0, got {value}")
        if any(not (math.isfinite(t) and t >= 0) for t, _, _ in self.switches):
            raise ConfigError(f"PlantSpec.switches: a switch time must be finite and >= 0, got {[t for t, _, _ in self.switches]}")

    @property
    def mechanism_name(self) -> str:
        return resolve_mechanism(self.mechanism)[0]

    @property
    def xml(self) -> Path:
        """The base MJCF file."""
        return resolve_mechanism(self.mechanism)[1]

    def overrides(self, field: str = "PlantSpec") -> list[Override]:
        """The parameter file's overrides followed by the `sets` (validated syntax); errors name `field`'s `params`
        and `sets` (`PlantSpec.switches` for a switch's plant)."""
        path = resolve_params_path(self.params, shipped_name(self.mechanism), f"{field}.params") if self.params else None
        out = read_params_file(path) if path is not None else []
        return out + [parse_set(s, f"{field}.sets") for s in self.sets]

    def model(self) -> PlantSpec:
        """The same plant without its running options: what `build` compiles (equal for equal models)."""
        return PlantSpec(params=self.params, sets=self.sets, mechanism=self.mechanism)

    def switch_plants(self) -> list[tuple[float, PlantSpec]]:
        """The switches as `(time s, the plant switched to)`: the parameter set and overrides given, on this mechanism."""
        return [(t, PlantSpec(params=p, sets=s, mechanism=self.mechanism)) for t, p, s in self.switches]

    def resolved_meas_noise(self, default: bool = False) -> float:
        """The measurement noise std the plant has: `meas_noise`, or (None, or with `default`) what the mechanism's
        file declares after the parameter set and overrides, else `DEFAULT_MEAS_NOISE`."""
        if self.meas_noise is not None and not default:
            return self.meas_noise
        declared = _declared_noise(self.model(), _stamp(self.mechanism)) if self.mechanism != DEFAULT_MECHANISM else None
        return DEFAULT_MEAS_NOISE if declared is None else declared


def _stamp(mechanism: str) -> float:
    """A file's modification time (0 for a shipped name): the cache below rebuilds after the file changes."""
    path = Path(mechanism)
    return path.stat().st_mtime if mechanism.endswith(".xml") and path.is_file() else 0.0


@functools.lru_cache(maxsize=64)
def _declared_noise(spec: PlantSpec, stamp: float) -> float | None:
    """The sensor noise the compiled file declares: compiled once per plant (a run asks for it several times)."""
    return build(spec).mechanism.sensor_noise


@dataclass
class PlantModel:
    """A compiled plant: the mjcf tree it came from and the MuJoCo model.

    Attributes:
        spec: what was asked for.
        root: the dm_control mjcf model with all overrides applied.
        model: the compiled `mujoco.MjModel`.
        overrides: the overrides applied, in order.
    """

    spec: PlantSpec
    root: object
    model: mujoco.MjModel
    overrides: list[Override] = field(default_factory=list)

    @cached_property
    def mechanism(self) -> Mechanism:
        """Its joints and actuators (checked in scope when the model was built)."""
        return Mechanism.from_model(self.model, self.spec.mechanism_name)

    @property
    def options(self) -> str:
        """How the plant differs from its mechanism's nominal one, as options: `--params changed --set
        body/link2/mass=0.3` ("" for the nominal plant), for messages about it."""
        parts = [] if self.spec.params in ("nominal", "") else [f"--params {self.spec.params}"]
        return " ".join(parts + [f"--set {s}" for s in self.spec.sets])

    def to_xml(self) -> str:
        """A standalone MJCF string that plain MuJoCo and dm_control both load."""
        return standalone_xml(self.root)

    def xml_hash(self) -> str:
        """sha256 of the merged MJCF (identifies the plant in dataset and model metadata)."""
        return hashlib.sha256(self.to_xml().encode()).hexdigest()


def standalone_xml(root) -> str:
    """mjcf's XML without its scoping artefacts (`<default class="/">`, `class="/"`), which
    dm_control itself refuses to parse back."""
    tree = etree.fromstring(root.to_xml_string().encode())
    for el in tree.iter():
        if el.get("class") == "/" and el.tag != "default":
            del el.attrib["class"]
    for top in tree.findall("default"):
        for scope in top.findall("default[@class='/']"):
            idx = list(top).index(scope)
            for i, child in enumerate(list(scope)):
                top.insert(idx + i, child)
            top.remove(scope)
    return etree.tostring(tree, pretty_print=True).decode()


def load_base(xml: Path = BASE_XML):
    """Parse the base MJCF into a dm_control mjcf model, with one-line errors."""
    try:
        return mjcf.from_path(str(xml))
    except etree.XMLSyntaxError as err:
        raise ConfigError(f"{xml}:{err.lineno}: malformed XML: {err.msg}") from None
    except OSError as err:
        raise ConfigError(f"{xml}: cannot read: {err}") from None
    except (ValueError, AttributeError, KeyError) as err:
        raise ConfigError(f"{xml}: {' '.join(str(err).split())}") from None


def _values(v: object) -> list[float]:
    return [float(x) for x in np.atleast_1d(np.asarray(v, dtype=float))]


def check_physical(root, source: str) -> None:
    """Refuse non-physical values: mass <= 0, negative inertia, damping or armature, bad ranges, and any
    of these (or a position, gear or stiffness) not finite."""
    for body in root.find_all("body"):
        if body.pos is not None and not np.all(np.isfinite(_values(body.pos))):
            raise ConfigError(f"{source}: body {body.name!r} pos must be finite, got {_values(body.pos)}")
        inertial = body.inertial
        if inertial is None:
            continue
        if inertial.mass is None or not (inertial.mass > 0 and np.isfinite(inertial.mass)):
            raise ConfigError(f"{source}: body {body.name!r} mass must be > 0 kg and finite, got {inertial.mass}")
        if inertial.diaginertia is not None and not all(np.isfinite(v) and v >= 0 for v in _values(inertial.diaginertia)):
            raise ConfigError(f"{source}: body {body.name!r} inertia must be >= 0 and finite, got {_values(inertial.diaginertia)}")
        if inertial.pos is not None and not np.all(np.isfinite(_values(inertial.pos))):
            raise ConfigError(f"{source}: body {body.name!r} com must be finite, got {_values(inertial.pos)}")
    for joint in root.find_all("joint"):
        for attr in ("damping", "armature", "frictionloss", "stiffness"):
            val = getattr(joint, attr, None)
            if val is not None and not all(np.isfinite(v) and v >= 0 for v in _values(val)):
                raise ConfigError(f"{source}: joint {joint.name!r} {attr} must be >= 0 and finite, got {_values(val)}")
    for act in root.find_all("actuator"):
        rng = act.ctrlrange
        if rng is not None:
            vals = _values(rng)
            if len(vals) != 2 or not (np.all(np.isfinite(vals)) and vals[0] < vals[1]):
                raise ConfigError(f"{source}: actuator {act.name!r} ctrlrange must be 'lo hi', finite, with lo < hi, got {vals}")
        if act.gear is not None and not np.all(np.isfinite(_values(act.gear))):
            raise ConfigError(f"{source}: actuator {act.name!r} gear must be finite, got {_values(act.gear)}")
    ts = root.option.timestep
    if ts is not None and not ts > 0:
        raise ConfigError(f"{source}: option timestep must be > 0, got {ts}")


def compile_root(root, what: str = "model") -> mujoco.MjModel:
    """Compile an mjcf tree with MuJoCo; a compiler error becomes one line."""
    try:
        return mujoco.MjModel.from_xml_string(root.to_xml_string(), root.get_assets())
    except ValueError as err:
        raise ConfigError(f"{what} does not compile: {' '.join(str(err).split())}") from None


def build(spec: PlantSpec | None = None, field: str = "PlantSpec") -> PlantModel:
    """Base model + parameter file + overrides, checked and compiled (errors name `field`'s `params` and `sets`).

    Compiled once per plant and file contents (`_compiled`: a command builds its plant several times, 20-30 ms each,
    18 % of the fast test suite's CPU): a repeat gets a copy of the compiled `MjModel` (a caller may change its own)
    and shares the mjcf tree, which nothing changes after the build. A file is recompiled when its bytes change (the
    mechanism's and the parameter set's, hashed: a modification time can stay the same across an edit; not the files
    an MJCF `<include>` names)."""
    spec = spec or PlantSpec()
    spec.overrides(field)  # its errors first, in the order an uncompiled build meets them (then the mechanism's)
    cached = _compiled(spec.model(), field, _file_stamps(spec, field))
    return PlantModel(spec=spec, root=cached.root, model=copy.copy(cached.model), overrides=list(cached.overrides))


def _file_stamps(spec: PlantSpec, field: str) -> tuple[tuple[str, str], ...]:
    """(resolved path, sha256 of the bytes) of the files a build of `spec` reads: its mechanism's and its parameter
    set's (a few kB each: microseconds)."""
    params = resolve_params_path(spec.params, shipped_name(spec.mechanism), f"{field}.params") if spec.params else None
    out = []
    for path in (spec.xml, params):
        if path is not None and path.is_file():  # resolved: a relative name from another folder is another file
            out.append((str(path.resolve()), hashlib.sha256(path.read_bytes()).hexdigest()))
    return tuple(out)


@functools.lru_cache(maxsize=64)
def _compiled(spec: PlantSpec, field: str, stamps: tuple) -> PlantModel:
    """`build`'s work for a plant without running options (`PlantSpec.model`) at the file versions `stamps`."""
    overrides = spec.overrides(field)
    root = load_base(spec.xml)
    check_physical(root, str(spec.xml))
    for ov in overrides:
        apply_overrides(root, [ov])
        check_physical(root, f"{ov.source}: {ov.key}={ov.value}")
    model = compile_root(root, f"{spec.xml} after its overrides" if overrides else str(spec.xml))
    try:
        Mechanism.from_model(model, spec.mechanism_name)
    except ConfigError as err:
        raise ConfigError(f"{spec.xml}: {err}") from None
    substeps = CONTROL_PERIOD / model.opt.timestep
    if abs(substeps - round(substeps)) > 1e-9:
        raise ConfigError(f"option timestep {model.opt.timestep} does not divide the control period {CONTROL_PERIOD} s")
    note = degree_note(root, model, spec.xml)
    if note is not None and note not in _NOTED:  # once per process: every command builds its plant several times
        _NOTED.add(note)
        log.warning(note)
    return PlantModel(spec=spec, root=root, model=model, overrides=overrides)


#: Notes already given (`degree_note`).
_NOTED: set[str] = set()
#: Orientation attributes MuJoCo reads in the compiler's angle unit (besides a hinge's range, ref and springref).
ANGLE_ATTRIBUTES = ("euler", "axisangle")


def degree_note(root, model: mujoco.MjModel, xml: Path) -> str | None:
    """A note for a file that relies on MuJoCo's default angle unit, degrees: no `<compiler angle=...>`, and a hinge
    with a range, a ref or a springref, or an orientation attribute (`ANGLE_ATTRIBUTES`). It names each hinge's range in both units (the
    compiled one, `MjModel.jnt_range`, is in rad: what tnctl shows and uses). None for a file that says its unit."""
    tree = etree.fromstring(root.to_xml_string().encode())
    if any(c.get("angle") is not None for c in tree.iter("compiler")):
        return None
    ranges = [
        f"{mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j)}: {np.degrees(lo):g}..{np.degrees(hi):g} deg = {lo:.4g}..{hi:.4g} rad"
        for j, (lo, hi) in enumerate(model.jnt_range)
        if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE and (lo, hi) != (0.0, 0.0)
    ]
    attributes = sorted({a for el in tree.iter() for a in ANGLE_ATTRIBUTES if el.get(a) is not None})
    hinges = [int(model.jnt_qposadr[j]) for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
    attributes += [name for name, values in (("ref", model.qpos0), ("springref", model.qpos_spring)) if np.any(values[hinges])]
    if not ranges and not attributes:
        return None
    what = " and ".join([*(["joint ranges"] if ranges else []), *([f"angles ({', '.join(attributes)})"] if attributes else [])])
    detail = f" ({'; '.join(ranges)})" if ranges else ""
    return f'{xml} has no <compiler angle="radian">: MuJoCo reads its {what} in degrees{detail}'


def export(plant: PlantModel, path: Path) -> None:
    """Write the merged MJCF atomically and check that plain MuJoCo loads it."""
    from tnctl.sim.io import atomic_write_text

    xml = plant.to_xml()
    mujoco.MjModel.from_xml_string(xml)  # never write a file that does not load
    atomic_write_text(path, xml)
