"""The rigid-body equations of motion of an MJCF kinematic tree, batched, linear in the inertial parameters.

    M(q; phi) qdd + b(q, v; phi) = S u - d v - f tanh(v / v_f) - k (q - q_spring)

for a tree of bodies, each moved by at most one hinge or slide joint (`tnctl.sim.mechanism` scope). The
inertial parameters of body `i` are its standard ten, about its own frame's origin and in its frame:

    phi_i = [m, h_x, h_y, h_z, I_xx, I_yy, I_zz, I_xy, I_xz, I_yz]     h = m c (first moment), I = I_c + m (|c|^2 1 - c c')

The equations are linear in them (the basis of least-squares identification, `tnctl.models.rigid`).
They are the Newton-Euler equations of each body about its frame's origin, projected on the joints by
the bodies' Jacobians (no recursion over forces: with a handful of joints the batched Jacobian form costs
fewer tensor operations than a recursive Newton-Euler pass):

    f_i = m (a_i - g) + alpha_i x h_w + omega_i x (omega_i x h_w)              force at the origin o_i
    n_i = I_w alpha_i + omega_i x (I_w omega_i) + h_w x (a_i - g)               moment about o_i
    tau = sum_i J_o,i' f_i + J_w,i' n_i

`J_o,i` `(3, n)` and `J_w,i` are the Jacobians of the origin's velocity and of the body's angular
velocity; `h_w = R_i h`, `I_w = R_i I R_i'`. The mass matrix is the part linear in `qdd`, the bias `b`
the rest at `qdd = 0` (Coriolis, centrifugal and gravity).

Every function is written once against a small array namespace (`NUMPY` or `TORCH`): the control loop's
calls (no gradient needed) run in numpy, several times cheaper per operation on these tiny arrays, and
identification and estimator tuning, which differentiate, run the same code in torch.

Kept as one module: the equations are one recursion over the tree, written once for numpy and torch; the planar
case is `tnctl.models.rigid_planar`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np
import torch

from tnctl.sim.errors import ConfigError

#: Inertial parameters per body, in this order.
INERTIAL_FIELDS = ("mass", "hx", "hy", "hz", "ixx", "iyy", "izz", "ixy", "ixz", "iyz")
#: Joint parameters per joint, in this order.
JOINT_FIELDS = ("damping", "armature", "frictionloss")
#: The speed below which dry friction fades out, rad/s (or m/s): `f tanh(v / FRICTION_SPEED)`. MuJoCo's friction
#: loss is a constraint with exact sticking; the smooth form is what a differentiable model can carry.
FRICTION_SPEED = 0.01


# -- the array namespace ------------------------------------------------------------------------------------
_P1, _P2 = np.array([1, 2, 0]), np.array([2, 0, 1])


class _Numpy:
    """The operations the equations need, on numpy arrays."""

    def cross(self, a: Any, b: Any) -> Any:
        # Two permuted products: four small array operations where np.cross takes a dozen.
        return a[..., _P1] * b[..., _P2] - a[..., _P2] * b[..., _P1]

    einsum = staticmethod(np.einsum)
    sin, cos, tanh = staticmethod(np.sin), staticmethod(np.cos), staticmethod(np.tanh)

    def stack(self, xs: list[Any], axis: int) -> Any:
        return np.stack(xs, axis=axis)

    def cat(self, xs: list[Any], axis: int) -> Any:
        return np.concatenate(xs, axis=axis)

    def solve(self, a: Any, b: Any) -> Any:
        return np.linalg.solve(a, b[..., None])[..., 0]


class _Torch:
    """The same operations on torch tensors (differentiable)."""

    def cross(self, a: Any, b: Any) -> Any:
        a, b = torch.broadcast_tensors(a, b)
        return torch.linalg.cross(a, b, dim=-1)

    einsum = staticmethod(torch.einsum)
    sin, cos, tanh = staticmethod(torch.sin), staticmethod(torch.cos), staticmethod(torch.tanh)

    def stack(self, xs: list[Any], axis: int) -> Any:
        return torch.stack(xs, dim=axis)

    def cat(self, xs: list[Any], axis: int) -> Any:
        return torch.cat(xs, dim=axis)

    def solve(self, a: Any, b: Any) -> Any:
        return torch.linalg.solve(a, b)


NUMPY, TORCH = _Numpy(), _Torch()


# -- the tree ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Tree:
    """A mechanism's kinematic tree, actuation and gravity: every number of the file but the inertial ones.

    Bodies are the moving bodies in MuJoCo's order (parents first), joints the mechanism's in the file's
    order. Saved with a model (`to_dict`), so that a model folder needs no MJCF file to run.

    Attributes:
        body_names: `(nb,)`.
        parent: per body, the index of its parent body, -1 for the world.
        body_pos: `(nb, 3)` the body frame's origin in its parent's frame at `q = q0`.
        body_rot: `(nb, 3, 3)` the body frame's orientation in its parent's frame at `q = q0`.
        joint_body: per joint, the index of the body it moves.
        body_joint: per body, the index of its joint, -1 for a body welded to its parent.
        hinge: per joint, True for a hinge, False for a slide.
        axis: `(n, 3)` each joint's unit axis in its body's frame.
        anchor: `(n, 3)` a hinge's point in its body's frame (0 for a slide).
        q0: `(n,)` the joint positions at which the body frames are `body_pos`, `body_rot` (MuJoCo's qpos0).
        actuated: per actuator, the joint index it drives.
        gear: per actuator, its gear (joint torque per unit of the torque the models take, which is after it: 1
            for every motor tnctl's torques address, kept for the record).
        gravity: `(3,)` m/s^2.
        stiffness: `(n,)` joint springs, N m/rad (or N/m), fixed from the file (not identified).
        spring_ref: `(n,)` the springs' rest positions.
    """

    body_names: tuple[str, ...]
    parent: tuple[int, ...]
    body_pos: np.ndarray
    body_rot: np.ndarray
    joint_body: tuple[int, ...]
    body_joint: tuple[int, ...]
    hinge: tuple[bool, ...]
    axis: np.ndarray
    anchor: np.ndarray
    q0: np.ndarray
    actuated: tuple[int, ...]
    gravity: np.ndarray
    stiffness: np.ndarray
    spring_ref: np.ndarray

    @property
    def n(self) -> int:
        return len(self.joint_body)

    @property
    def nb(self) -> int:
        return len(self.body_names)

    @property
    def m(self) -> int:
        return len(self.actuated)

    @property
    def n_params(self) -> int:
        """Inertial parameters, 10 per body, then joint parameters, 3 per joint."""
        return 10 * self.nb + 3 * self.n

    def ancestry(self) -> np.ndarray:
        """`(nb, n)`: 1 where joint j moves body i (its body is i or an ancestor of i)."""
        anc = np.zeros((self.nb, self.n))
        for i in range(self.nb):
            b = i
            while b >= 0:
                j = self.body_joint[b]
                if j >= 0:
                    anc[i, j] = 1.0
                b = self.parent[b]
        return anc

    def to_dict(self) -> dict:
        return {
            "body_names": list(self.body_names), "parent": list(self.parent), "body_pos": self.body_pos.tolist(),
            "body_rot": self.body_rot.tolist(), "joint_body": list(self.joint_body), "body_joint": list(self.body_joint),
            "hinge": list(self.hinge), "axis": self.axis.tolist(), "anchor": self.anchor.tolist(), "q0": self.q0.tolist(),
            "actuated": list(self.actuated), "gravity": self.gravity.tolist(), "stiffness": self.stiffness.tolist(),
            "spring_ref": self.spring_ref.tolist(),
        }  # fmt: skip

    @classmethod
    def from_dict(cls, d: dict) -> Tree:
        try:
            return cls(
                body_names=tuple(d["body_names"]), parent=tuple(int(v) for v in d["parent"]), body_pos=np.array(d["body_pos"], float),
                body_rot=np.array(d["body_rot"], float), joint_body=tuple(int(v) for v in d["joint_body"]),
                body_joint=tuple(int(v) for v in d["body_joint"]), hinge=tuple(bool(v) for v in d["hinge"]),
                axis=np.array(d["axis"], float), anchor=np.array(d["anchor"], float), q0=np.array(d["q0"], float),
                actuated=tuple(int(v) for v in d["actuated"]), gravity=np.array(d["gravity"], float),
                stiffness=np.array(d["stiffness"], float), spring_ref=np.array(d["spring_ref"], float),
            )  # fmt: skip
        except (KeyError, TypeError, ValueError) as err:
            raise ConfigError(f"the rigid-body tree is incomplete or malformed: {err}") from None

    @classmethod
    def from_model(cls, model: mujoco.MjModel) -> Tree:
        """Read the tree of a compiled model inside `tnctl.sim.mechanism`'s scope; a body with two joints is refused."""
        bodies = list(range(1, model.nbody))
        index = {b: i for i, b in enumerate(bodies)}
        body_joint = [-1] * len(bodies)
        for j in range(model.njnt):
            i = index[int(model.jnt_bodyid[j])]
            if body_joint[i] >= 0:
                name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, bodies[i])
                raise ConfigError(f"body {name!r} has two joints; the rigid-body model takes at most one joint per body")
            body_joint[i] = j
        rot = np.empty((len(bodies), 9))
        for i, b in enumerate(bodies):
            mujoco.mju_quat2Mat(rot[i], model.body_quat[b])
        hinge = tuple(bool(model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE) for j in range(model.njnt))
        anchor = np.array([model.jnt_pos[j] if hinge[j] else np.zeros(3) for j in range(model.njnt)], float).reshape(-1, 3)
        return cls(
            body_names=tuple(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or f"body{b}" for b in bodies),
            parent=tuple(index.get(int(model.body_parentid[b]), -1) for b in bodies),
            body_pos=np.array(model.body_pos[1:], float), body_rot=rot.reshape(-1, 3, 3),
            joint_body=tuple(index[int(model.jnt_bodyid[j])] for j in range(model.njnt)), body_joint=tuple(body_joint), hinge=hinge,
            axis=np.array(model.jnt_axis, float).reshape(-1, 3), anchor=anchor,
            q0=np.array([model.qpos0[model.jnt_qposadr[j]] for j in range(model.njnt)], float),
            actuated=tuple(int(model.actuator_trnid[a, 0]) for a in range(model.nu)), gravity=np.array(model.opt.gravity, float),
            stiffness=np.array(model.jnt_stiffness, float),
            spring_ref=np.array([model.qpos_spring[model.jnt_qposadr[j]] for j in range(model.njnt)], float),
        )  # fmt: skip


def file_parameters(model: mujoco.MjModel) -> np.ndarray:
    """The file's own parameters `(10 nb + 3 n,)` in the model's layout (what MuJoCo simulates)."""
    phi = []
    for b in range(1, model.nbody):
        m, c = float(model.body_mass[b]), np.array(model.body_ipos[b], float)
        r = np.empty(9)
        mujoco.mju_quat2Mat(r, model.body_iquat[b])
        rr = r.reshape(3, 3)
        ic = rr @ np.diag(model.body_inertia[b]) @ rr.T
        io = ic + m * (c @ c * np.eye(3) - np.outer(c, c))
        h = m * c
        phi.append([m, *h, io[0, 0], io[1, 1], io[2, 2], io[0, 1], io[0, 2], io[1, 2]])
    joints = [[model.dof_damping[model.jnt_dofadr[j]], model.dof_armature[model.jnt_dofadr[j]],
               model.dof_frictionloss[model.jnt_dofadr[j]]] for j in range(model.njnt)]  # fmt: skip
    return np.concatenate([np.ravel(phi), np.ravel(joints)]) if joints else np.ravel(phi)


# -- the equations ------------------------------------------------------------------------------------------
class Terms:
    """The tree's constants as arrays of one namespace (numpy float64 or torch of a dtype), built once."""

    def __init__(self, tree: Tree, xp: Any, dtype: torch.dtype = torch.float64) -> None:
        def arr(a: Any) -> Any:
            a = np.asarray(a, dtype=float)
            return torch.as_tensor(a, dtype=dtype) if xp is TORCH else a

        self.tree, self.xp = tree, xp
        n, nb = tree.n, tree.nb
        axis = tree.axis
        skew = np.zeros((n, 3, 3))
        for j in range(n):
            if tree.hinge[j]:
                a = axis[j]
                skew[j] = [[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]]
        self.K, self.K2 = arr(skew), arr(skew @ skew)
        self.eye3 = arr(np.eye(3))
        self.slide_axis = arr(axis * (~np.array(tree.hinge, dtype=bool))[:, None])  # (n, 3): a slide's travel direction
        self.anchor = arr(tree.anchor)
        self.axis = arr(axis)
        self.q0 = arr(tree.q0)
        self.body_pos, self.body_rot = arr(tree.body_pos), arr(tree.body_rot)
        anc = tree.ancestry()
        hinge = np.array(tree.hinge, dtype=float)
        self.anc_h = arr((anc * hinge)[:, :, None])  # (nb, n, 1)
        self.anc_s = arr((anc * (1 - hinge))[:, :, None])
        self.joint_body = list(tree.joint_body)
        sel = np.zeros((tree.m, n))
        sel[np.arange(tree.m), list(tree.actuated)] = 1.0
        self.select = arr(sel)  # (m, n): joint torques = u @ select
        self.gravity = arr(tree.gravity)
        self.stiffness, self.spring_ref = arr(tree.stiffness), arr(tree.spring_ref)
        self.has_spring = bool(np.any(tree.stiffness != 0))
        # The symmetric inertia matrix from its six entries [xx, yy, zz, xy, xz, yz] as one gather.
        self.sym_index = [0, 3, 4, 3, 1, 5, 4, 5, 2]
        self.n, self.nb = n, nb
        basis = np.zeros((6, 3, 3))
        for k, (i, j) in enumerate([(0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)]):
            basis[k, i, j] = basis[k, j, i] = 1.0
        self.inertia_basis = arr(basis)  # the unit inertia matrices of [xx, yy, zz, xy, xz, yz]
        self.eye_n = arr(np.eye(n))

    # The kinematics: body rotations and origins, joint axes and anchors in the world, per batch row.
    def kinematics(self, q: Any) -> tuple[Any, Any, Any, Any]:
        """`q (B, n)` -> body rotations `(B, nb, 3, 3)`, origins `(B, nb, 3)`, joint axes and anchors `(B, n, 3)`."""
        xp, tree = self.xp, self.tree
        d = q - self.q0
        s, c = xp.sin(d)[..., None, None], xp.cos(d)[..., None, None]
        rj = self.eye3 + s * self.K + (1 - c) * self.K2  # (B, n, 3, 3) each joint's rotation (I for a slide)
        # A hinge turns about its anchor; a slide translates along its axis.
        tj = self.anchor - xp.einsum("bnij,nj->bni", rj, self.anchor) + self.slide_axis * d[..., None]  # (B, n, 3)
        rots: list[Any] = []
        origins: list[Any] = []
        for i in range(self.nb):
            p, j = tree.parent[i], tree.body_joint[i]
            if p < 0:
                base_r, base_o = self.body_rot[i], self.body_pos[i]
            else:
                base_r = rots[p] @ self.body_rot[i]
                base_o = origins[p] + xp.einsum("bij,j->bi", rots[p], self.body_pos[i])
            if j < 0:
                r, o = (base_r if p >= 0 else base_r + 0 * q[:, :1, None]), base_o + 0 * q[:, :1]
            else:
                r = base_r @ rj[:, j]
                o = base_o + (base_r @ tj[:, j, :, None])[..., 0]
            rots.append(r)
            origins.append(o)
        R, o = xp.stack(rots, 1), xp.stack(origins, 1)
        rb = R[:, self.joint_body]  # (B, n, 3, 3)
        axes = xp.einsum("bnij,nj->bni", rb, self.axis)
        anchors = o[:, self.joint_body] + xp.einsum("bnij,nj->bni", rb, self.anchor)
        return R, o, axes, anchors

    def jacobians(self, o: Any, axes: Any, anchors: Any) -> tuple[Any, Any, Any]:
        """Origin and angular Jacobians `(B, nb, n, 3)` (column j of body i along the last axes) and the offsets
        `o_i - anchor_j` `(B, nb, n, 3)`."""
        xp = self.xp
        dist = o[:, :, None, :] - anchors[:, None, :, :]
        ax = axes[:, None, :, :]
        jo = self.anc_h * xp.cross(ax, dist) + self.anc_s * ax
        jw = self.anc_h * ax
        return jo, jw, dist

    def inertias(self, phi: Any) -> tuple[Any, Any, Any]:
        """Body parameters `(..., 10 nb [+ 3 n])` -> masses `(..., nb)`, first moments `(..., nb, 3)`, inertias
        `(..., nb, 3, 3)`, in the body frames."""
        body = phi[..., : 10 * self.nb].reshape(*phi.shape[:-1], self.nb, 10)
        inertia = body[..., 4:][..., self.sym_index].reshape(*body.shape[:-1], 3, 3)
        return body[..., 0], body[..., 1:4], inertia

    def motion(self, q: Any, v: Any, qdd: Any | None = None) -> dict[str, Any]:
        """What the equations read of the bodies' motion, none of it depending on the parameters.

        Args:
            q, v: positions and velocities `(B, n)`; qdd: accelerations `(B, n)`, None for the velocity-product
                terms alone (`qdd = 0`).
        Returns:
            `R` `(B, nb, 3, 3)` rotations, `jo`, `jw` `(B, nb, n, 3)` Jacobians, and `(B, nb, 3)` each: `w` angular
            velocity, `al` angular acceleration, `lin` the origin's acceleration minus gravity.
        """
        xp = self.xp
        R, o, axes, anchors = self.kinematics(q)
        jo, jw, dist = self.jacobians(o, axes, anchors)
        vo = xp.einsum("bknd,bn->bkd", jo, v)
        w = xp.einsum("bknd,bn->bkd", jw, v)
        wj = w[:, self.joint_body]  # (B, n, 3) angular velocity of each joint's body
        v_anchor = vo[:, self.joint_body] + xp.cross(wj, anchors - o[:, self.joint_body])  # a hinge's point moves with its body
        wa = xp.cross(wj, axes)  # d/dt of each joint's world axis
        # The velocity-product accelerations Jdot v of each origin and body.
        hinge_term = xp.cross(wa[:, None], dist) + xp.cross(axes[:, None], vo[:, :, None, :] - v_anchor[:, None, :, :])
        ao = xp.einsum("bknd,bn->bkd", self.anc_h * hinge_term + self.anc_s * wa[:, None], v)
        al = xp.einsum("bknd,bn->bkd", self.anc_h * wa[:, None], v)
        if qdd is not None:
            ao = ao + xp.einsum("bknd,bn->bkd", jo, qdd)
            al = al + xp.einsum("bknd,bn->bkd", jw, qdd)
        return {"R": R, "jo": jo, "jw": jw, "w": w, "al": al, "lin": ao - self.gravity}

    def mass_and_bias(self, q: Any, v: Any, phi: Any) -> tuple[Any, Any]:
        """`M (B, n, n)` (armature included) and the bias `b (B, n)` (Coriolis, centrifugal, gravity; no damping)."""
        xp = self.xp
        mo = self.motion(q, v)
        R, jo, jw, w, al0, lin = mo["R"], mo["jo"], mo["jw"], mo["w"], mo["al"], mo["lin"]
        m, h, inertia = self.inertias(phi)
        hw = (R @ h[..., None])[..., 0]  # (B, nb, 3); h (nb, 3) or per row (B, nb, 3)
        iw = R @ inertia @ _transpose(xp, R)
        mk = m[..., None]
        f0 = mk * lin + xp.cross(al0, hw) + xp.cross(w, xp.cross(w, hw))
        n0 = xp.einsum("bkij,bkj->bki", iw, al0) + xp.cross(w, xp.einsum("bkij,bkj->bki", iw, w)) + xp.cross(hw, lin)
        bias = xp.einsum("bknd,bkd->bn", jo, f0) + xp.einsum("bknd,bkd->bn", jw, n0)
        # M = sum_i J_o' (m J_o - h_w x J_w) + J_w' (h_w x J_o + I_w J_w), its columns along n.
        hw_n = hw[:, :, None, :]
        fcol = mk[..., None] * jo + xp.cross(jw, hw_n)
        ncol = xp.cross(hw_n, jo) + xp.einsum("bkij,bknj->bkni", iw, jw)
        mass = xp.einsum("bkid,bkjd->bij", jo, fcol) + xp.einsum("bkid,bkjd->bij", jw, ncol)
        return mass + _diag(xp, phi[..., 10 * self.nb + 1 :: 3], self.n), bias

    def regressor(self, q: Any, v: Any, qdd: Any) -> Any:
        """`Y (B, n, 10 nb + 3 n)` with `Y phi = M qdd + b + d v + f tanh(v / v_f)`: the inverse dynamics, column by
        column of the parameters (the joint torques every unit parameter would need)."""
        xp = self.xp
        mo = self.motion(q, v, qdd)
        R, jo, jw, w, al, lin = mo["R"], mo["jo"], mo["jw"], mo["w"], mo["al"], mo["lin"]
        b = q.shape[0]
        cols_m = xp.einsum("bknd,bkd->bkn", jo, lin)[..., None]  # (B, nb, n, 1)
        # A unit first moment along body axis k is R's column k in the world: force al x r + w x (w x r), moment r x lin.
        rk = _transpose(xp, R)  # (B, nb, 3 (k), 3)
        f_h = xp.cross(al[:, :, None], rk) + xp.cross(w[:, :, None], xp.cross(w[:, :, None], rk))
        n_h = xp.cross(rk, lin[:, :, None])
        cols_h = xp.einsum("bknd,bkjd->bknj", jo, f_h) + xp.einsum("bknd,bkjd->bknj", jw, n_h)  # (B, nb, n, 3)
        # A unit inertia entry E: moment R (E al_b + w_b x E w_b), al_b and w_b in the body frame.
        al_b = xp.einsum("bkji,bkj->bki", R, al)
        w_b = xp.einsum("bkji,bkj->bki", R, w)
        e_al = xp.einsum("eij,bkj->bkei", self.inertia_basis, al_b)  # (B, nb, 6, 3)
        e_w = xp.einsum("eij,bkj->bkei", self.inertia_basis, w_b)
        n_i = xp.einsum("bkij,bkej->bkei", R, e_al + xp.cross(w_b[:, :, None], e_w))
        cols_i = xp.einsum("bknd,bked->bkne", jw, n_i)  # (B, nb, n, 6)
        body = xp.cat([cols_m, cols_h, cols_i], -1)  # (B, nb, n, 10)
        body = _transpose(xp, body.reshape(b, self.nb, self.n, 10), (0, 2, 1, 3)).reshape(b, self.n, 10 * self.nb)
        zero = 0 * v
        joint = xp.stack([v, qdd, xp.tanh(v * (1.0 / FRICTION_SPEED))], -1)  # (B, n, 3): damping, armature, friction
        eye = self.eye_n
        joint_cols = (joint[:, :, None, :] * eye[None, :, :, None] + zero[..., None, None]).reshape(b, self.n, 3 * self.n)
        return xp.cat([body, joint_cols], -1)

    def joint_force(self, q: Any, v: Any, u: Any, phi: Any) -> Any:
        """`S u - d v - f tanh(v / v_f) - k (q - q_spring)` `(B, n)`: actuators, damping, friction, springs."""
        p = phi[..., 10 * self.nb :]
        damping, friction = p[..., 0::3], p[..., 2::3]
        out = u @ self.select - damping * v - friction * self.xp.tanh(v * (1.0 / FRICTION_SPEED))
        if self.has_spring:
            out = out - self.stiffness * (q - self.spring_ref)
        return out

    def acceleration(self, q: Any, v: Any, u: Any, phi: Any) -> Any:
        """Forward dynamics `qdd (B, n)` at positions and velocities `(B, n)` under joint-space torques `u (B, m)`."""
        mass, bias = self.mass_and_bias(q, v, phi)
        return self.xp.solve(mass, self.joint_force(q, v, u, phi) - bias)


def _transpose(xp: Any, a: Any, axes: tuple[int, ...] | None = None) -> Any:
    """Swap the last two axes, or permute to `axes`, in either namespace."""
    if axes is None:
        return a.transpose(-1, -2) if xp is TORCH else np.swapaxes(a, -1, -2)
    return a.permute(*axes) if xp is TORCH else np.transpose(a, axes)


def _diag(xp: Any, d: Any, n: int) -> Any:
    """`(..., n)` -> `(..., n, n)` diagonal matrices (one expression in either namespace)."""
    eye = np.eye(n) if xp is NUMPY else torch.eye(n, dtype=d.dtype)
    return d[..., None] * eye
