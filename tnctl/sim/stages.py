"""MuJoCo's pipeline stages that cannot act in a model, switched off where it steps many times.

A pendulum's geoms collide with nothing and most of its joints have no limit, yet every `mj_step` runs collision
detection and builds the (empty) constraint problem: on the shipped acrobot a fifth to a quarter of a step's time
(docs/plant.md, "Skipped stages"). `unused_stages(model)` gives the disable bits of

- contacts (`mjDSBL_CONTACT`) when no two geoms can ever collide: no explicit `<pair>`, no flex, and no two geoms
  `i`, `j` with `contype_i & conaffinity_j` (MuJoCo's type filter) non-zero (or the file disables contacts itself);
- the constraint stage (`mjDSBL_CONSTRAINT`) when, besides, nothing else makes a constraint: no joint or tendon
  limit, no equality, no friction loss.

What they skip computes nothing that is ever non-zero there, so every step gives the same numbers, to the bit
(tests/test_plant.py). The bits follow the model's content: a plant switch (which may add a friction loss) sets them
again from the file's own flags. Contacts and limits, where a model has them, are left on.
"""

from __future__ import annotations

import mujoco
import numpy as np

#: Every disable bit `unused_stages` may set: a running model may differ from its file's in these alone.
SKIPPABLE = int(mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)


def can_collide(model: mujoco.MjModel) -> bool:
    """Whether any contact can arise: contacts not disabled by the file, and an explicit pair, a flex, or two geoms
    whose types pass MuJoCo's filter (`contype` of one and `conaffinity` of the other share a bit). Conservative:
    MuJoCo's further filters (a body and its parent, `<exclude>`) are not applied, so such a pair keeps the stages on."""
    if model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT:
        return False
    if model.npair > 0 or model.nflex > 0:
        return True
    ct, ca = model.geom_contype.astype(np.int64), model.geom_conaffinity.astype(np.int64)
    passes = ((ct[:, None] & ca[None, :]) | (ca[:, None] & ct[None, :])) != 0
    return bool(np.any(np.triu(passes, k=1)))  # two different geoms


def has_constraints(model: mujoco.MjModel) -> bool:
    """Whether anything but contacts makes a constraint: a joint or tendon limit, an equality, a friction loss."""
    return bool(
        model.neq > 0
        or np.any(model.jnt_limited)
        or np.any(model.dof_frictionloss != 0)
        or (model.ntendon > 0 and (np.any(model.tendon_limited) or np.any(model.tendon_frictionloss != 0)))
    )


def unused_stages(model: mujoco.MjModel) -> int:
    """The disable bits (of `SKIPPABLE`) of the stages that cannot act in `model` now."""
    if can_collide(model):
        return 0
    flags = int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    if not has_constraints(model):
        flags |= int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
    return flags
