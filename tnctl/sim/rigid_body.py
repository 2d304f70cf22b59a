"""An independent rigid-body model of the plant's MJCF (Pinocchio), to cross-check MuJoCo's accelerations.

The hand-written Lagrangian model (`tnctl.sim.analytic`) checks the double pendulum; Pinocchio reads any MJCF
kinematic tree (`pinocchio.buildModelFromMJCF`; MJCF slides become prismatic joints), so the same check
serves any mechanism the file describes. Pinocchio takes the bodies, joints, inertias and armature from the file; gravity, joint
damping, springs and the actuators' gears come from the compiled MuJoCo model, as MuJoCo applies them:

    M(q) qdd + c(q, qd) + g(q) = gear * ctrl - damping * qd - stiffness * (q - springref)

Friction loss is a constraint in MuJoCo, outside this equation: a model with any is refused.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass

import mujoco
import numpy as np

from tnctl.sim.errors import ConfigError
from tnctl.sim.model import PlantModel


@dataclass(frozen=True)
class CrossCheck:
    """The worst disagreement of MuJoCo's `qacc` with Pinocchio's forward dynamics over random samples.

    Attributes:
        worst_relative: max over samples of `max|qacc_mujoco - qacc_pinocchio| / max(1, max|qacc_mujoco|)`.
        worst_absolute: max over samples of `max|qacc_mujoco - qacc_pinocchio|`, rad/s^2 (m/s^2 on a slide).
        samples: how many states, velocities and torques were drawn.
    """

    worst_relative: float
    worst_absolute: float
    samples: int


def pinocchio_model(plant: PlantModel):
    """Pinocchio's model of the plant's merged MJCF, with MuJoCo's gravity."""
    try:
        import pinocchio
    except ImportError:
        raise ConfigError("the rigid-body cross-check needs Pinocchio: pip install pin") from None
    if np.any(plant.model.dof_frictionloss > 0):
        raise ConfigError("the rigid-body cross-check models no friction loss (a constraint in MuJoCo); the model has some")
    fd, path = tempfile.mkstemp(suffix=".xml")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(plant.to_xml())
        try:
            model = pinocchio.buildModelFromMJCF(path)
        except Exception as err:  # pinocchio raises its own and std exceptions on what it cannot read
            raise ConfigError(f"Pinocchio cannot read the model: {' '.join(str(err).split())[:200]}") from None
    finally:
        os.unlink(path)
    if model.nq != plant.model.nq or model.nv != plant.model.nv:
        raise ConfigError(f"Pinocchio reads {model.nq} positions and {model.nv} velocities, MuJoCo {plant.model.nq} and {plant.model.nv}")
    model.gravity.linear = np.asarray(plant.model.opt.gravity, dtype=float)
    _inertias_as_compiled(model, plant.model)
    return model


def _inertias_as_compiled(pmodel, m: mujoco.MjModel) -> None:
    """Give Pinocchio the bodies' inertias MuJoCo compiled where its parser read others.

    Pinocchio reads explicit `<inertial>` elements; a body whose inertia MuJoCo derives from its geoms
    (`inertiafromgeom`) reaches it massless. The mass, centre of mass and inertia are then MuJoCo's (the
    file's meaning); the dynamics (Pinocchio's articulated-body algorithm against MuJoCo's) stay independent.
    """
    import pinocchio

    for b in range(1, m.nbody):
        joints = [j for j in range(m.njnt) if m.jnt_bodyid[j] == b]
        if len(joints) != 1:
            continue
        pj = pmodel.getJointId(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, joints[0]))
        if pj >= pmodel.njoints or abs(pmodel.inertias[pj].mass - m.body_mass[b]) <= 1e-12 * max(1.0, m.body_mass[b]):
            continue
        if np.any(m.jnt_pos[joints[0]] != 0):
            name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b)
            raise ConfigError(f"body {name!r}: its inertia comes from its geoms and its joint is off its origin; give it an <inertial>")
        rot = np.empty(9)
        mujoco.mju_quat2Mat(rot, m.body_iquat[b])
        r = rot.reshape(3, 3)
        pmodel.inertias[pj] = pinocchio.Inertia(float(m.body_mass[b]), m.body_ipos[b].copy(), r @ np.diag(m.body_inertia[b]) @ r.T)


def cross_check(plant: PlantModel, samples: int = 1000, seed: int = 0, speed: float = 5.0) -> CrossCheck:
    """MuJoCo's accelerations against Pinocchio's at random positions, velocities (|v| <= `speed`) and controls."""
    import pinocchio

    m = plant.model
    pmodel = pinocchio_model(plant)
    pdata = pmodel.createData()
    d = mujoco.MjData(m)
    rng = np.random.default_rng(seed)
    lo, hi = m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1]
    # Inside each limited joint's range (a hair inside: at the limit MuJoCo adds its constraint force, which
    # the rigid-body equation leaves out); otherwise a hinge's whole circle, and +-1 m of an unlimited slide
    # (a length has no period: the sample must be somewhere; the dynamics do not depend on it anyway).
    slide = m.jnt_type == mujoco.mjtJoint.mjJNT_SLIDE
    free_lo, free_hi = np.where(slide, -1.0, -np.pi), np.where(slide, 1.0, np.pi)
    q_lo = np.where(m.jnt_limited, m.jnt_range[:, 0] + 1e-6, free_lo)
    q_hi = np.where(m.jnt_limited, m.jnt_range[:, 1] - 1e-6, free_hi)
    worst_rel = worst_abs = 0.0
    for _ in range(samples):
        q = rng.uniform(q_lo, q_hi)
        v = rng.uniform(-speed, speed, m.nv)
        d.qpos[:], d.qvel[:], d.ctrl[:] = q, v, rng.uniform(lo, hi)
        mujoco.mj_forward(m, d)
        # The actuators' generalised forces as MuJoCo computed them (gear and transmission included),
        # then the passive forces its equation of motion adds; Pinocchio does the rigid-body rest.
        tau = d.qfrc_actuator - m.dof_damping * v - m.jnt_stiffness[m.dof_jntid] * (q - m.qpos_spring)
        qdd = pinocchio.aba(pmodel, pdata, q, v, tau)
        err = float(np.max(np.abs(qdd - d.qacc)))
        if not np.isfinite(err):  # a NaN would pass every comparison below: it is the worst disagreement
            return CrossCheck(float("inf"), float("inf"), samples)
        worst_abs = max(worst_abs, err)
        worst_rel = max(worst_rel, err / max(1.0, float(np.max(np.abs(d.qacc)))))
    return CrossCheck(worst_rel, worst_abs, samples)
