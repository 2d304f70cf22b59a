"""Physical parameters of the double pendulum, read by name from a compiled MuJoCo model.

This is the only place the analytic model, LQR and the reports learn masses, lengths and
damping: they are never typed twice.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import mujoco
import numpy as np

from tnctl.sim.errors import ConfigError

BODIES = ("link1", "link2")
JOINTS = ("shoulder", "elbow")
ACTUATORS = ("shoulder", "elbow")
TIP_SITE = "tip"


@dataclass(frozen=True)
class LinkParams:
    """One link, SI units.

    Attributes:
        mass: kg.
        length: joint to next joint (link 1) or to the tip site (link 2), m.
        com: centre of mass from the joint, along the link, m.
        inertia: inertia about the centre of mass, about the hinge axis (+y), kg m^2.
        damping: viscous joint damping, N m s/rad.
        armature: rotor inertia added on the joint, kg m^2.
        torque_min: lower actuator limit (gear * ctrlrange), N m.
        torque_max: upper actuator limit, N m.
    """

    mass: float
    length: float
    com: float
    inertia: float
    damping: float
    armature: float
    torque_min: float
    torque_max: float


@dataclass(frozen=True)
class PhysicalParams:
    """The whole plant: two links, gravity (m/s^2, acting along -z) and the physics timestep (s)."""

    link1: LinkParams
    link2: LinkParams
    gravity: float
    timestep: float

    @property
    def links(self) -> tuple[LinkParams, LinkParams]:
        return (self.link1, self.link2)

    @property
    def torque_min(self) -> np.ndarray:
        return np.array([self.link1.torque_min, self.link2.torque_min])

    @property
    def torque_max(self) -> np.ndarray:
        return np.array([self.link1.torque_max, self.link2.torque_max])

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_model(cls, model: mujoco.MjModel) -> PhysicalParams:
        """Read the parameters by element name; refuse models the planar analytic model cannot describe."""
        grav = np.asarray(model.opt.gravity, dtype=float)
        if abs(grav[0]) > 0 or abs(grav[1]) > 0:
            raise ConfigError(f"gravity must act along -z for the planar model, got {grav.tolist()}")
        links = []
        for i, (body, joint, act) in enumerate(zip(BODIES, JOINTS, ACTUATORS, strict=True)):
            bid = _id(model, mujoco.mjtObj.mjOBJ_BODY, body)
            jid = _id(model, mujoco.mjtObj.mjOBJ_JOINT, joint)
            aid = _id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, act)
            ipos = np.asarray(model.body_ipos[bid], dtype=float)
            if abs(ipos[0]) > 1e-12 or abs(ipos[1]) > 1e-12:
                raise ConfigError(f"body {body!r}: centre of mass must lie on the link axis (x = y = 0), got {ipos.tolist()}")
            axis = np.asarray(model.jnt_axis[jid], dtype=float)
            if not np.allclose(axis, [0.0, 1.0, 0.0]):
                raise ConfigError(f"joint {joint!r}: axis must be +y for the planar model, got {axis.tolist()}")
            # Inertia about the hinge axis (+y) from the principal inertia and its frame.
            rot: np.ndarray = np.empty(9)  # flat for MuJoCo, then reshaped
            mujoco.mju_quat2Mat(rot, model.body_iquat[bid])
            rot = rot.reshape(3, 3)
            inertia_y = float((rot @ np.diag(model.body_inertia[bid]) @ rot.T)[1, 1])
            if i == 0:
                child = _id(model, mujoco.mjtObj.mjOBJ_BODY, BODIES[1])
                end = np.asarray(model.body_pos[child], dtype=float)
            else:
                end = np.asarray(model.site_pos[_id(model, mujoco.mjtObj.mjOBJ_SITE, TIP_SITE)], dtype=float)
            if abs(end[0]) > 1e-12 or abs(end[1]) > 1e-12:
                raise ConfigError(f"link {i + 1} must point along its z axis, end at {end.tolist()}")
            gear = float(model.actuator_gear[aid, 0])
            lo, hi = sorted(gear * np.asarray(model.actuator_ctrlrange[aid], dtype=float))
            links.append(
                LinkParams(
                    mass=float(model.body_mass[bid]),
                    length=float(end[2]),
                    com=float(ipos[2]),
                    inertia=inertia_y,
                    damping=float(model.dof_damping[model.jnt_dofadr[jid]]),
                    armature=float(model.dof_armature[model.jnt_dofadr[jid]]),
                    torque_min=float(lo),
                    torque_max=float(hi),
                )
            )
        return cls(link1=links[0], link2=links[1], gravity=float(-grav[2]), timestep=float(model.opt.timestep))


def _id(model: mujoco.MjModel, kind: mujoco.mjtObj, name: str) -> int:
    idx = mujoco.mj_name2id(model, kind, name)
    if idx < 0:
        raise ConfigError(f"model has no {kind.name.removeprefix('mjOBJ_').lower()} named {name!r}")
    return idx


def planar_params(model: mujoco.MjModel) -> PhysicalParams | None:
    """The double pendulum's parameters when `model` has its layout (the analytic model's domain), else None."""
    joints = tuple(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(model.njnt))
    actuators = tuple(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a) for a in range(model.nu))
    # The analytic model's torque vector is (shoulder, elbow) in that order, each on its own joint.
    drives = tuple(int(model.actuator_trnid[a, 0]) for a in range(model.nu))
    if joints != JOINTS or actuators != ACTUATORS or drives != (0, 1):
        return None
    try:
        return PhysicalParams.from_model(model)
    except ConfigError:
        return None
