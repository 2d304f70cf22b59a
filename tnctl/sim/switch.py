"""What a parameter switch of a running simulation can carry out, and the check that refuses the rest.

A switch (`tnctl.sim.plant.Plant.switch`) copies `SWITCHABLE_FIELDS` (and gravity) of a freshly compiled
model into the running one and recomputes the derived constants. An override of anything else
(joint stiffness, the timestep, ...) would be dropped silently, so `check_switch` compares every
dynamics field and option of the result with the compiled model and refuses a switch that differs.
"""

from __future__ import annotations

import copy

import mujoco
import numpy as np

from tnctl.sim.errors import ConfigError
from tnctl.sim.model import DEFAULT_MECHANISM, PlantModel, PlantSpec, build
from tnctl.sim.stages import SKIPPABLE

#: Model fields a parameter switch copies into a running simulation.
SWITCHABLE_FIELDS = (
    "body_mass", "body_inertia", "body_ipos", "body_iquat", "body_pos", "body_quat", "site_pos",
    "dof_damping", "dof_armature", "dof_frictionloss", "actuator_ctrlrange", "actuator_gear",
)  # fmt: skip

#: Model fields outside the dynamics, which a switch need not reproduce: names, drawing, cameras,
#: sensors and the geoms (visual only here: contype 0), except what would matter if contacts were on.
_NOT_DYNAMICS = (
    "name", "geom_", "site_", "mat_", "tex_", "cam_", "light_", "skin_", "mesh_", "hfield_", "text_", "tuple_", "key_",
    "numeric_", "bvh_", "oct_", "flex", "sensor_", "plugin", "paths", "dof_length", "body_bvh",
)  # fmt: skip
_GEOM_CONTACT = (
    "geom_contype", "geom_conaffinity", "geom_condim", "geom_friction", "geom_solref", "geom_solimp", "geom_margin", "geom_gap",
    "geom_priority", "geom_solmix",
)  # fmt: skip


def untransferable(current: mujoco.MjModel, new: mujoco.MjModel) -> list[str]:
    """The dynamics fields in which `new` differs from what a switch would make of `current`.

    A switch copies only `SWITCHABLE_FIELDS` (and gravity) and recomputes the derived constants; an
    override of anything else (joint stiffness, the timestep, ...) would be silently dropped, so it
    is refused instead. Empty when the switch reproduces `new` exactly.
    """
    trial = copy.copy(current)
    for name in SWITCHABLE_FIELDS:
        src, dst = getattr(new, name), getattr(trial, name)
        if src.shape != dst.shape:
            return [f"{name} (model structure)"]
        dst[...] = src
    trial.opt.gravity[:] = new.opt.gravity
    mujoco.mj_setConst(trial, mujoco.MjData(trial))
    out = []
    for name in dir(new):
        a = getattr(new, name)
        if name.startswith("_") or not isinstance(a, np.ndarray) or (name.startswith(_NOT_DYNAMICS) and name not in _GEOM_CONTACT):
            continue
        b = getattr(trial, name)
        if a.shape != b.shape or not np.array_equal(a, b):
            out.append(name)
    for name in dir(new.opt):  # every option: solver settings and flags change the dynamics too
        a, b = getattr(new.opt, name), getattr(trial.opt, name)
        if name == "disableflags":  # but for the stages a running plant skips where they cannot act (`tnctl.sim.stages`)
            a, b = int(a) & ~SKIPPABLE, int(b) & ~SKIPPABLE
        if not name.startswith("_") and not callable(a) and not np.array_equal(a, b):
            out.append(f"option {name}")
    return out


def check_switch(current: mujoco.MjModel, spec: PlantSpec) -> PlantModel:
    """Build `spec` and refuse it (one line) if a switch of the running `current` cannot carry it out."""
    new = build(spec, "PlantSpec.switches")
    bad = untransferable(current, new.model)
    if bad:
        raise ConfigError(f"switch to {_label(spec)}: {', '.join(bad)} cannot change in a running simulation; {_SWITCH_CAN}")
    return new


def switch_spec(
    params: str,
    sets: tuple[str, ...],
    plant_sets: tuple[str, ...],
    switch_params: str | None,
    switch_sets: tuple[str, ...],
    mechanism: str = DEFAULT_MECHANISM,
) -> PlantSpec:
    """What a mid-episode switch changes the plant to (`tnctl control --switch-params/--switch-set`).

    Without `switch_params` the plant keeps everything it had (parameter set and overrides) and the
    switch's overrides go on top; with it, the switch starts from that set instead. The result is
    checked now, not mid-episode: it must build and be one a running simulation can carry out.
    """
    if switch_params is None:
        spec = PlantSpec(params=params, sets=(*sets, *plant_sets, *switch_sets), mechanism=mechanism)
    else:
        spec = PlantSpec(params=switch_params, sets=tuple(switch_sets), mechanism=mechanism)
    check_switch(build(PlantSpec(params=params, sets=(*sets, *plant_sets), mechanism=mechanism)).model, spec)
    return spec


_SWITCH_CAN = (
    "a switch changes masses, inertias, centres of mass, link lengths, damping, armature, friction loss, actuator ranges and gears, gravity"
)


def _label(spec: PlantSpec) -> str:
    return " ".join([spec.params or "base", *spec.sets])
