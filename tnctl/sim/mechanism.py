"""A mechanism as tnctl sees it: the joints and actuators an MJCF file declares, in file order.

Every part of tnctl is generic in the number of joints `n` and actuators `m <= n`; this is where
they are read, once, from the compiled MuJoCo model, and where files outside the scope are
refused with one line naming the element (docs/plant.md, "Mechanisms"):

* joints: hinges (angles, rad) and slides (lengths, m; ball and free joints are out of scope), each
  its own degree of freedom; the state is `[q_1 .. q_n, v_1 .. v_n]` in the file's joint order.
  `Mechanism.angular` says which positions are angles: only those wrap (`tnctl.sim.conventions.wrap_positions`);
* actuators: `motor`s on one joint each, limited (`ctrlrange`): a torque (N m) on a hinge, a force (N)
  on a slide, the vector in the file's actuator order; under-actuation (fewer actuators than joints)
  is allowed;
* no contacts between bodies, no tendons, no equality constraints.

State fields are named after the joints: `JOINT` (position, rad or m) and `JOINT.vel` (velocity, rad/s or m/s).
`theta1 .. thetan` and `omega1 .. omegan` (the i-th joint's position and velocity) are accepted
as aliases on every mechanism, so the double pendulum's historical names keep working.

Kept as one module: the scope checks and the reading of joints, actuators, sensors and the file's defaults are
one pass over the compiled model.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import mujoco
import numpy as np

from tnctl.sim.errors import ConfigError

#: The joint types tnctl handles.
IN_SCOPE = ("hinge", "slide")
#: Units of a joint's position, velocity and actuator effort, by joint type.
UNITS = {"hinge": ("rad", "rad/s", "N m"), "slide": ("m", "m/s", "N")}


def state_units(angular: tuple[bool, ...]) -> tuple[str, ...]:
    """Per state entry `(2n,)` of a mechanism whose positions are angles where `angular` is True: "rad" or
    "m", then "rad/s" or "m/s" (for plots and tables that have the mask but not the mechanism)."""
    kinds = ["hinge" if a else "slide" for a in angular]
    return tuple(UNITS[k][0] for k in kinds) + tuple(UNITS[k][1] for k in kinds)


_JOINT_TYPES = {int(mujoco.mjtJoint.mjJNT_HINGE): "hinge", int(mujoco.mjtJoint.mjJNT_SLIDE): "slide",
                int(mujoco.mjtJoint.mjJNT_BALL): "ball", int(mujoco.mjtJoint.mjJNT_FREE): "free"}  # fmt: skip


@dataclass(frozen=True)
class Joint:
    """One joint of the mechanism.

    Attributes:
        name: its MJCF name.
        type: "hinge" (its position an angle, rad) or "slide" (a length along its axis, m).
        qpos_adr: its address in `qpos`.
        dof_adr: its address in `qvel`.
        limited: whether the file declares a range.
        range: `(lo, hi)`, rad or m (`(-inf, inf)` when not limited).
        damping: viscous damping, N m s/rad (hinge) or N s/m (slide).
        armature: rotor inertia, kg m^2 (hinge) or added mass, kg (slide).
        frictionloss: dry friction, N m or N.
    """

    name: str
    type: str
    qpos_adr: int
    dof_adr: int
    limited: bool
    range: tuple[float, float]
    damping: float
    armature: float
    frictionloss: float

    @property
    def kind(self) -> str:
        """ "hinge" or "slide" (the same as `type`)."""
        return self.type

    @property
    def angular(self) -> bool:
        """Whether the position is an angle (a hinge), which wraps; a slide's length does not."""
        return self.type == "hinge"

    @property
    def unit(self) -> str:
        """The position's unit: "rad" or "m"."""
        return UNITS[self.type][0]

    @property
    def velocity_unit(self) -> str:
        """ "rad/s" or "m/s"."""
        return UNITS[self.type][1]

    @property
    def effort_unit(self) -> str:
        """What an actuator on it applies: "N m" (a torque) or "N" (a force)."""
        return UNITS[self.type][2]


@dataclass(frozen=True)
class Actuator:
    """One motor: a torque on a hinge, a force on a slide (tnctl calls both "torque").

    Attributes:
        name: its MJCF name.
        joint: the name of the joint it drives.
        joint_index: that joint's index in the mechanism's joint order.
        gear: torque (or force) per unit of control.
        torque_min: lower limit (gear times ctrlrange), N m (or N on a slide).
        torque_max: upper limit, N m (or N).
    """

    name: str
    joint: str
    joint_index: int
    gear: float
    torque_min: float
    torque_max: float


@dataclass(frozen=True)
class Mechanism:
    """The joints and actuators of a compiled model, in file order.

    Attributes:
        name: the mechanism's name: its file's stem (`tnctl.sim.model.resolve_mechanism`; `<mujoco model>` when
            read from a bare compiled model).
        joints: `n` joints.
        actuators: `m <= n` actuators.
        start: the default initial state `(2n,)`: the file's keyframe named "start" if it has one, else
            0.1 rad on the first hinge and -0.1 rad on the second (the paper's start on the double pendulum),
            0 on every slide (a track's centre, where a range is usually symmetric) and velocity.
        sensor_noise: the position measurement noise std the file declares (rad or m): the largest `noise` of
            its `<jointpos>` sensors when every joint has one with `noise > 0`, else None (MuJoCo itself does
            not apply it; the plant does, as the command line's default `--meas-noise`).
        q_weights, r_weights: the controllers' default state and torque weights `(2n,)`, `(m,)` (`weights`): the
            file's `<custom><numeric name="control_q"|"control_r">` (2n or 2 numbers, m or 1), else 10 per
            position, 1 per velocity and 1 per actuator. A force of hundreds of N wants a weight far below a
            torque of one N m's (the cart declares `control_r` 1e-4).
        swingup_v_max: the swing-up planner's soft speed bound, rad/s or m/s (`tnctl.control.swingup.SwingUpConfig.v_max`):
            the file's `<custom><numeric name="swingup_v_max">` (one number > 0), else None (no bound).
        swingup_seconds: the swing-up's length, s (`SwingUpConfig.seconds`): the file's `<numeric name="swingup_seconds">`,
            else None (`tnctl.control.swingup.DEFAULT_SECONDS`).
    """

    name: str
    joints: tuple[Joint, ...]
    actuators: tuple[Actuator, ...]
    start: tuple[float, ...] = ()
    sensor_noise: float | None = None
    q_weights: tuple[float, ...] = ()
    r_weights: tuple[float, ...] = ()
    swingup_v_max: float | None = None
    swingup_seconds: float | None = None

    @property
    def n(self) -> int:
        """Joints (degrees of freedom)."""
        return len(self.joints)

    @property
    def m(self) -> int:
        """Actuators."""
        return len(self.actuators)

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    @property
    def actuator_names(self) -> tuple[str, ...]:
        return tuple(a.name for a in self.actuators)

    @property
    def angular(self) -> tuple[bool, ...]:
        """Per joint, whether its position is an angle (a hinge: wraps into [-pi, pi)); False for a slide."""
        return tuple(j.angular for j in self.joints)

    @property
    def all_angular(self) -> bool:
        """Every joint a hinge: every position wraps (the double pendulum, the acrobot)."""
        return all(self.angular)

    @property
    def position_units(self) -> tuple[str, ...]:
        """Per joint, "rad" or "m"."""
        return tuple(j.unit for j in self.joints)

    @property
    def velocity_units(self) -> tuple[str, ...]:
        """Per joint, "rad/s" or "m/s"."""
        return tuple(j.velocity_unit for j in self.joints)

    @property
    def state_units(self) -> tuple[str, ...]:
        """Per state entry `(2n,)`: the positions' units, then the velocities'."""
        return state_units(self.angular)

    @property
    def effort_units(self) -> tuple[str, ...]:
        """Per actuator, "N m" (on a hinge) or "N" (on a slide)."""
        return tuple(self.joints[a.joint_index].effort_unit for a in self.actuators)

    @property
    def state_fields(self) -> tuple[str, ...]:
        """`(JOINT..., JOINT.vel...)`: the state vector's entries by name."""
        return self.joint_names + tuple(f"{j}.vel" for j in self.joint_names)

    @cached_property
    def aliases(self) -> dict[str, int]:
        """Every accepted name of a state entry and its index: joint names and `theta<i>` / `omega<i>`."""
        out = {name: i for i, name in enumerate(self.state_fields)}
        for i in range(self.n):
            out.setdefault(f"theta{i + 1}", i)
            out.setdefault(f"omega{i + 1}", self.n + i)
        return out

    @property
    def qpos_adr(self) -> np.ndarray:
        return np.array([j.qpos_adr for j in self.joints], dtype=int)

    @property
    def dof_adr(self) -> np.ndarray:
        return np.array([j.dof_adr for j in self.joints], dtype=int)

    @property
    def actuated(self) -> np.ndarray:
        """The joint index each actuator drives, `(m,)`."""
        return np.array([a.joint_index for a in self.actuators], dtype=int)

    @property
    def actuation(self) -> np.ndarray:
        """`B` `(n, m)`: joint torques = `B @ u` (a one per actuated joint: torques are in N m after the gear)."""
        b = np.zeros((self.n, self.m))
        b[self.actuated, np.arange(self.m)] = 1.0
        return b

    @property
    def ranges(self) -> tuple[tuple[float, float], ...]:
        """Each joint's `(lo, hi)`, `(-inf, inf)` where the file declares none."""
        return tuple(j.range for j in self.joints)

    @property
    def gear(self) -> np.ndarray:
        """Torque per unit of control, `(m,)`."""
        return np.array([a.gear for a in self.actuators])

    @property
    def torque_min(self) -> np.ndarray:
        return np.array([a.torque_min for a in self.actuators])

    @property
    def torque_max(self) -> np.ndarray:
        return np.array([a.torque_max for a in self.actuators])

    @property
    def fully_actuated(self) -> bool:
        return self.m == self.n

    def record(self, xml_sha256: str = "", source: str = "") -> dict:
        """What a dataset or model folder records of the mechanism it was made on (`source`: the `--mechanism`
        it was built from, a shipped name or a file, so that evaluation can rebuild the plant; `angular`, per
        joint, only on a mechanism with slides)."""
        rec: dict = {"name": self.name, "xml_sha256": xml_sha256, "joints": list(self.joint_names), "actuators": list(self.actuator_names)}
        if not self.all_angular:  # which positions are lengths: a model built from the data needs it (hinge records unchanged)
            rec["angular"] = list(self.angular)
        return {**rec, "source": source} if source else rec

    def weights(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """The controllers' default weights `(q (2n,), r (m,))`: the file's (`q_weights`, `r_weights`), else 10 per
        position, 1 per velocity, 1 per actuator."""
        q = self.q_weights or (10.0,) * self.n + (1.0,) * self.n
        r = self.r_weights or (1.0,) * self.m
        return q, r

    def describe(self) -> str:
        """`double_pendulum (joints shoulder, elbow; actuators shoulder, elbow)`."""
        return f"{self.name} (joints {', '.join(self.joint_names)}; actuators {', '.join(self.actuator_names) or 'none'})"

    @classmethod
    def from_model(cls, model: mujoco.MjModel, name: str = "") -> Mechanism:
        """Read joints and actuators from a compiled model; a model outside the scope raises `ConfigError`."""
        check_scope(model)
        joints = []
        for j in range(model.njnt):
            dof = int(model.jnt_dofadr[j])
            limited = bool(model.jnt_limited[j])
            rng = (float(model.jnt_range[j, 0]), float(model.jnt_range[j, 1])) if limited else (-np.inf, np.inf)
            joints.append(
                Joint(
                    name=_name(model, mujoco.mjtObj.mjOBJ_JOINT, j),
                    type=_JOINT_TYPES[int(model.jnt_type[j])],
                    qpos_adr=int(model.jnt_qposadr[j]),
                    dof_adr=dof,
                    limited=limited,
                    range=rng,
                    damping=float(model.dof_damping[dof]),
                    armature=float(model.dof_armature[dof]),
                    frictionloss=float(model.dof_frictionloss[dof]),
                )
            )
        actuators = []
        for a in range(model.nu):
            j = int(model.actuator_trnid[a, 0])
            gear = float(model.actuator_gear[a, 0])
            lo, hi = sorted(gear * np.asarray(model.actuator_ctrlrange[a], dtype=float))
            actuators.append(Actuator(_name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a), joints[j].name, j, gear, float(lo), float(hi)))
        return cls(
            name=name or model_name(model), joints=tuple(joints), actuators=tuple(actuators), start=_start(model),
            sensor_noise=_sensor_noise(model), q_weights=_weights(model, "control_q", len(joints), 2),
            r_weights=_weights(model, "control_r", len(actuators), 1),
            swingup_v_max=(_weights(model, "swingup_v_max", 1, 1) or (None,))[0],
            swingup_seconds=(_weights(model, "swingup_seconds", 1, 1) or (None,))[0],
        )  # fmt: skip


def _weights(model: mujoco.MjModel, name: str, count: int, per: int) -> tuple[float, ...]:
    """The file's `<numeric name=NAME>` weights expanded to `per * count` (given once per kind, or all), each > 0;
    `()` without one."""
    k = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_NUMERIC, name)
    if k < 0:
        return ()
    adr, size = int(model.numeric_adr[k]), int(model.numeric_size[k])
    data = [float(v) for v in model.numeric_data[adr : adr + size]]
    if size == per:
        data = [v for v in data for _ in range(count)]
    if len(data) != per * count or not all(np.isfinite(v) and v > 0 for v in data):
        kinds = "a weight per position and one per velocity" if per == 2 else "one weight per actuator"
        raise ConfigError(
            f"<numeric name={name!r}> has data {data}: it needs {per} or {per * count} positive numbers ({kinds}, or each of them)"
        )
    return tuple(data)


def _sensor_noise(model: mujoco.MjModel) -> float | None:
    """The largest `noise` of the `<jointpos>` sensors if every joint has one with `noise > 0`, else None."""
    noise: dict[int, float] = {}
    for s in range(model.nsensor):
        if model.sensor_type[s] == mujoco.mjtSensor.mjSENS_JOINTPOS and model.sensor_noise[s] > 0:
            j = int(model.sensor_objid[s])
            noise[j] = max(noise.get(j, 0.0), float(model.sensor_noise[s]))
    return max(noise.values()) if model.njnt and len(noise) == model.njnt else None


#: The default start where a file declares none: the paper's on the double pendulum (on the first two hinges).
DEFAULT_START = (0.1, -0.1)


def _start(model: mujoco.MjModel) -> tuple[float, ...]:
    key = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, "start")
    if key >= 0:
        return tuple(float(v) for v in np.concatenate([model.key_qpos[key], model.key_qvel[key]]))
    q = np.zeros(model.nq)
    # The paper's angles go to the hinges; a slide starts at 0 (an offset of 0.1 m means nothing in general).
    hinges = [int(model.jnt_qposadr[j]) for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
    for adr, v in zip(hinges, DEFAULT_START, strict=False):
        q[adr] = v
    return tuple(float(v) for v in np.concatenate([q, np.zeros(model.nv)]))


def model_name(model: mujoco.MjModel) -> str:
    return mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_MODEL, 0) or "mechanism"


def _name(model: mujoco.MjModel, kind: mujoco.mjtObj, idx: int) -> str:
    name = mujoco.mj_id2name(model, kind, idx)
    if not name or name.startswith("//unnamed"):  # dm_control names the unnamed elements it writes out so
        what = kind.name.removeprefix("mjOBJ_").lower()
        raise ConfigError(f"{what} #{idx} has no name: tnctl names every state and torque after its joint and actuator")
    return name


def _contact_pairs(model: mujoco.MjModel) -> tuple[int, int] | None:
    """The first pair of geoms on different bodies that MuJoCo could put in contact, or None."""
    if model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT:
        return None
    excluded = {(int(model.exclude_signature[i]) >> 16, int(model.exclude_signature[i]) & 0xFFFF) for i in range(model.nexclude)}
    filter_parent = not model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_FILTERPARENT
    live = [g for g in range(model.ngeom) if model.geom_contype[g] or model.geom_conaffinity[g]]
    for i, g1 in enumerate(live):
        for g2 in live[i + 1 :]:
            b1, b2 = int(model.geom_bodyid[g1]), int(model.geom_bodyid[g2])
            # MuJoCo compares the bodies geoms are welded to: a joint-less body moves with (and is) its parent.
            w1, w2 = int(model.body_weldid[b1]), int(model.body_weldid[b2])
            if w1 == w2 or not (model.geom_contype[g1] & model.geom_conaffinity[g2] or model.geom_contype[g2] & model.geom_conaffinity[g1]):
                continue
            if (min(b1, b2), max(b1, b2)) in excluded:
                continue
            # MuJoCo skips a body and its parent unless the parent is the world (mj_collision's filter).
            p1, p2 = int(model.body_weldid[model.body_parentid[w1]]), int(model.body_weldid[model.body_parentid[w2]])
            if filter_parent and ((w1 and p2 == w1) or (w2 and p1 == w2)):
                continue
            return g1, g2
    return None


def _geom_label(model: mujoco.MjModel, g: int) -> str:
    """A geom as the file's author finds it: `'upper' (body 'link1')`; an unnamed one by its body, index and type
    (`#2, a capsule, of body 'link1'`: dm_control calls it `//unnamed_geom_2`, a name the file does not have)."""
    name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g)
    b = int(model.geom_bodyid[g])
    body = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b)
    body = repr(body) if body and not body.startswith("//unnamed") else ("the world" if b == 0 else f"#{b}")
    of = f"body {body}" if body != "the world" else body
    if name and not name.startswith("//unnamed"):
        return f"{name!r} ({of})"
    kind = mujoco.mjtGeom(int(model.geom_type[g])).name.removeprefix("mjGEOM_").lower()
    return f"#{g} (a {kind}) of {of}"


def check_scope(model: mujoco.MjModel) -> None:
    """Refuse, with one line naming the element, what tnctl's models do not describe."""
    for j in range(model.njnt):
        kind = _JOINT_TYPES[int(model.jnt_type[j])]
        if kind not in IN_SCOPE:
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or f"#{j}"
            raise ConfigError(f"joint {name!r} is a {kind} joint; tnctl handles {' and '.join(IN_SCOPE)} joints only")
    if model.njnt == 0:
        raise ConfigError("the model has no joints: nothing moves")
    if model.nu == 0:
        raise ConfigError("the model has no actuators: add a <motor> on at least one joint (tnctl controls mechanisms)")
    if model.ntendon:
        raise ConfigError(f"tendon {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_TENDON, 0) or '#0'!r}: tendons are out of scope")
    if model.neq:
        raise ConfigError(
            f"equality {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_EQUALITY, 0) or '#0'!r}: equality constraints are out of scope"
        )
    if model.npair:
        raise ConfigError(f"contact pair {mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_PAIR, 0) or '#0'!r}: contacts are out of scope")
    pair = _contact_pairs(model)
    if pair is not None:
        g1, g2 = (_geom_label(model, g) for g in pair)
        raise ConfigError(
            f'geoms {g1} and {g2} can collide; contacts are out of scope: give them contype="0" conaffinity="0" '
            'or disable contacts with <option><flag contact="disable"/></option>'
        )
    actuated = set()
    for a in range(model.nu):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a) or f"#{a}"
        motor = (
            model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT
            and model.actuator_dyntype[a] == mujoco.mjtDyn.mjDYN_NONE
            and model.actuator_gaintype[a] == mujoco.mjtGain.mjGAIN_FIXED
            and model.actuator_biastype[a] == mujoco.mjtBias.mjBIAS_NONE
            and model.actuator_gainprm[a, 0] == 1.0
        )
        if not motor:
            raise ConfigError(f"actuator {name!r} is not a <motor> on a joint; tnctl handles motors (torque or force) only")
        if not model.actuator_ctrllimited[a]:
            raise ConfigError(
                f'actuator {name!r} has no torque limits; tnctl\'s controllers need them (ctrlrange="lo hi", ctrllimited not false)'
            )
        joint = int(model.actuator_trnid[a, 0])
        if joint in actuated:
            raise ConfigError(f"actuator {name!r} drives a joint another actuator drives; give each joint at most one motor")
        actuated.add(joint)
