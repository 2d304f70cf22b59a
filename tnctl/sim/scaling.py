"""Scaled physical parameters: one quantity of a plant times a factor, written as the `--set` that makes it so.

The robustness criteria in DFKI's style change one physical parameter at a time by a percentage of its nominal
value (`tnctl.experiments.robustness`, "Model [%]"). A quantity here is `KIND/NAME/ATTR` of `SCALABLE`:

* `body/NAME/mass`, `body/NAME/com` (the centre of mass's position, all three coordinates), `body/NAME/inertia`
  (the diagonal inertia about the centre of mass, in the `<inertial>`'s frame), read from the body's `<inertial>`;
* `joint/NAME/damping`, `joint/NAME/armature`, `joint/NAME/frictionloss`, read from the compiled model (so a value
  inherited from a default class counts).
"""

from __future__ import annotations

import mujoco
import numpy as np

from tnctl.sim.errors import ConfigError
from tnctl.sim.model import PlantModel
from tnctl.sim.overrides import parse_set

#: The quantities a factor may scale, per element kind.
SCALABLE: dict[str, tuple[str, ...]] = {"body": ("mass", "com", "inertia"), "joint": ("damping", "armature", "frictionloss")}


def _format(values: np.ndarray) -> str:
    return " ".join(f"{float(v):.17g}" for v in values)


def nominal(plant: PlantModel, key: str) -> np.ndarray:
    """The value of quantity `key` (`KIND/NAME/ATTR`) in `plant`, `(1,)` or `(3,)`.

    Raises:
        ConfigError: `key` is no quantity of `SCALABLE`, or names an element the plant lacks.
    """
    ov = parse_set(f"{key}=0")
    if ov.kind not in SCALABLE or ov.attr not in SCALABLE[ov.kind]:
        valid = ", ".join(f"{k}/NAME/{a}" for k, attrs in SCALABLE.items() for a in attrs)
        raise ConfigError(f"{key!r} is no scalable physical parameter; valid: {valid}")
    model = plant.model
    kind = mujoco.mjtObj.mjOBJ_BODY if ov.kind == "body" else mujoco.mjtObj.mjOBJ_JOINT
    index = mujoco.mj_name2id(model, kind, ov.name)
    if index < 0 or (ov.kind == "body" and index == 0):
        ids = range(1, model.nbody) if ov.kind == "body" else range(model.njnt)
        names = [mujoco.mj_id2name(model, kind, i) for i in ids]
        kinds = ov.kind[:-1] + "ies" if ov.kind.endswith("y") else ov.kind + "s"
        raise ConfigError(f"{key}: the plant has no {ov.kind} {ov.name!r}; its {kinds}: {', '.join(n for n in names if n)}")
    if ov.kind == "joint":
        dof = int(model.jnt_dofadr[index])
        return np.array([float(getattr(model, f"dof_{ov.attr}")[dof])])
    inertial = plant.root.find("body", ov.name).inertial  # type: ignore[attr-defined]
    if inertial is None:
        raise ConfigError(f"{key}: body {ov.name!r} has no <inertial> (its inertia comes from its geoms), which a factor cannot scale")
    if ov.attr == "mass":
        return np.array([float(inertial.mass)])
    if ov.attr == "com":
        return np.zeros(3) if inertial.pos is None else np.asarray(inertial.pos, dtype=float)
    if inertial.diaginertia is None:
        raise ConfigError(f"{key}: body {ov.name!r} gives a fullinertia; only a diaginertia is scaled")
    return np.asarray(inertial.diaginertia, dtype=float)


def scaled_set(plant: PlantModel, key: str, factor: float) -> str:
    """The `--set KIND/NAME/ATTR=VALUE` text that makes quantity `key` of `plant` `factor` times its value."""
    if not (np.isfinite(factor) and factor >= 0):
        raise ConfigError(f"{key}: a scale factor must be a finite number >= 0, got {factor}")
    return f"{key}={_format(nominal(plant, key) * factor)}"


def quantities(plant: PlantModel) -> list[tuple[str, bool]]:
    """Every scalable quantity of `plant` (`KIND/NAME/ATTR`) and whether its value is not 0 (a factor then changes it).

    The bodies are those the mechanism's joints move (with an `<inertial>`), the joints the mechanism's, in
    the file's order.
    """
    model = plant.model
    out: list[tuple[str, bool]] = []
    for j in range(model.njnt):
        body = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, int(model.jnt_bodyid[j]))
        el = plant.root.find("body", body) if body else None  # type: ignore[attr-defined]
        if el is not None and el.inertial is not None:
            for attr in SCALABLE["body"]:
                if attr != "inertia" or el.inertial.diaginertia is not None:
                    key = f"body/{body}/{attr}"
                    out.append((key, bool(np.any(nominal(plant, key) != 0))))
    for j in range(model.njnt):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j)
        for attr in SCALABLE["joint"]:
            if name:
                key = f"joint/{name}/{attr}"
                out.append((key, bool(np.any(nominal(plant, key) != 0))))
    return out
