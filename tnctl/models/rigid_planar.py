"""The rigid-body equations of `tnctl.models.rigid_terms.Terms` for a planar mechanism, in complex numbers: the
shipped chains, the cart, the acrobot and the pendubot take this form (`planar_frame` says whether a tree does).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from tnctl.models.rigid_terms import _P1, _P2, FRICTION_SPEED, NUMPY, Terms, Tree  # the same package's helpers
from tnctl.sim.errors import ConfigError


class PlanarTerms:
    """The equations of `Terms` for a planar mechanism, in numpy with the plane as the complex numbers.

    A mechanism is planar when every hinge turns about one world axis `e` and every slide moves across it (the
    shipped chains, the cart, the acrobot and pendubot): each body then moves in the plane normal to `e`, its
    angular velocity along `e`. Positions become complex numbers, a rotation a complex factor, a cross product
    with `e` a multiplication by `i`, and the angular Jacobian a constant; the equations shrink from 3-vectors
    and 3x3 matrices to complex scalars per body and joint: about a third of `Terms`' numpy operations, which is
    what a control step spends (docs/benchmarks.md). Only the parameters that move a planar body enter (mass, the
    first moment's in-plane part, the inertia about `e` through the body's origin); `regressor` stays `Terms`'.

    Raises:
        ConfigError: a mechanism that is not planar (`is_planar` says which without raising).
    """

    def __init__(self, tree: Tree) -> None:
        info = planar_frame(tree)
        if info is None:
            raise ConfigError("the mechanism is not planar: its hinges turn about different axes, or a slide moves along one")
        e, b1, b2 = info
        self.tree = tree
        n, nb = tree.n, tree.nb
        zero = Terms(tree, NUMPY)
        R0, o0, axes0, anchors0 = (a[0] for a in zero.kinematics(np.asarray(tree.q0, dtype=float)[None]))

        def c(vec: np.ndarray) -> np.ndarray:
            return vec @ b1 + 1j * (vec @ b2)

        hinge = np.array(tree.hinge, dtype=bool)
        self.sign = np.where(hinge, np.sign(axes0 @ e), 0.0)  # a hinge's rotation sign about e
        anc = tree.ancestry()
        self.anc_h = anc * hinge  # (nb, n)
        self.anc_s = anc * (~hinge)
        self.jw = self.anc_h * self.sign  # (nb, n): the angular Jacobian, constant
        self.o0, self.anchor0 = c(o0), c(anchors0)  # (nb,), (n,) at q0
        self.slide0 = np.where(~hinge, c(axes0), 0.0)  # (n,) a slide's direction at q0
        self.parent, self.body_joint, self.joint_body = tree.parent, tree.body_joint, list(tree.joint_body)
        self.q0 = np.asarray(tree.q0, dtype=float)
        self.hinge = hinge
        # A body's first moment and inertia about e at q0, linear in its parameters: h_c = ch . h, I_e = ci . six.
        self.ch = np.stack([c(R0[i].T.T) for i in range(nb)])  # (nb, 3): column k of R0 in the plane
        ci = np.zeros((nb, 6))
        for i in range(nb):
            w = R0[i].T @ e  # e in body i's frame: I_e = w' I w
            ci[i] = [w[0] ** 2, w[1] ** 2, w[2] ** 2, 2 * w[0] * w[1], 2 * w[0] * w[2], 2 * w[1] * w[2]]
        self.ci = ci
        self.gravity = c(np.asarray(tree.gravity, dtype=float))
        sel = np.zeros((tree.m, n))
        sel[np.arange(tree.m), list(tree.actuated)] = 1.0
        self.select = sel
        self.stiffness, self.spring_ref = np.asarray(tree.stiffness, float), np.asarray(tree.spring_ref, float)
        self.has_spring = bool(np.any(self.stiffness != 0))
        self.n, self.nb = n, nb
        self.eye_n = np.eye(n)
        self._i_anc = self.anc_h * (1j * self.sign)  # (nb, n): a hinge's column of the origin Jacobian is i s (o - a)
        # Each body's origin and each hinge's anchor relative to the parent's origin at q0 (the world's: 0).
        parent_o = np.array([self.o0[p] if p >= 0 else 0.0 for p in tree.parent])
        rel_o = self.o0 - parent_o
        rel_a = np.array([self.anchor0[j] - parent_o[tree.joint_body[j]] for j in range(n)], dtype=complex).reshape(n)
        # The kinematics as constant matrices (column 0: the world, column i + 1: body i), so that a step runs no loop
        # over bodies. A body turns by the sum of its hinges' angles, rot = exp(i d @ jw'), and its origin is linear
        # in the rotations of the bodies on its path: o = rot_ext @ A (+ each slide's travel, rotated by the slide's
        # parent: (rot_parent * d) @ S).
        self._jw_ext = np.vstack([np.zeros((1, n)), self.jw]).T.copy()  # (n, nb + 1)
        a_ext = np.zeros((nb + 1, nb + 1), dtype=complex)
        s_ext = np.zeros((n, nb + 1), dtype=complex)
        for i in range(nb):  # parents first: a body's column is its parent's plus its own joint's part
            p, j = tree.parent[i] + 1, tree.body_joint[i]
            a_ext[:, i + 1], s_ext[:, i + 1] = a_ext[:, p], s_ext[:, p]
            if j >= 0 and hinge[j]:
                a_ext[p, i + 1] += rel_a[j]
                a_ext[i + 1, i + 1] += rel_o[i] - rel_a[j]
            else:
                a_ext[p, i + 1] += rel_o[i]
                if j >= 0:
                    s_ext[j, i + 1] += self.slide0[j]
        self._a_ext, self._s_ext = a_ext, s_ext
        # Index arrays for `take` (a fifth of the cost of indexing with a list on these tiny arrays).
        self._joint_parent = np.array([tree.parent[b] + 1 for b in tree.joint_body], dtype=np.intp)  # its body's parent's column
        self._joint_body = np.array(tree.joint_body, dtype=np.intp)
        self._joint_body1 = self._joint_body + 1
        self._jw_t = self.jw.T.copy()
        self._rel_a = rel_a
        self._has_slide = bool((~hinge).any())
        self._cached: tuple[np.ndarray, tuple[Any, ...]] | None = None

    def acceleration(self, q: np.ndarray, v: np.ndarray, u: np.ndarray, phi: np.ndarray) -> np.ndarray:
        """Forward dynamics `qdd (B, n)`, as `Terms.acceleration`."""
        par = self.parameters(phi)
        mass, bias = self._mass_and_bias(q, v, par)
        force = u @ self.select - par[4] * v
        if par[6]:  # dry friction anywhere (the smooth tanh form costs two operations more)
            force = force - par[5] * np.tanh(v * (1.0 / FRICTION_SPEED))
        if self.has_spring:
            force = force - self.stiffness * (q - self.spring_ref)
        rhs = force - bias
        if self.n == 2:  # Cramer's rule: a handful of elementwise operations where a batched LAPACK solve costs 10 us
            a, b, c, d = mass[:, 0, 0], mass[:, 0, 1], mass[:, 1, 0], mass[:, 1, 1]
            det = a * d - b * c
            out = np.empty_like(rhs)
            out[:, 0] = (d * rhs[:, 0] - b * rhs[:, 1]) / det
            out[:, 1] = (a * rhs[:, 1] - c * rhs[:, 0]) / det
            return out
        if self.n == 3:  # the adjugate (rows' cross products): a dozen operations where LAPACK's batched solve costs 30 us
            r1, r2 = mass.take(_P1, axis=1), mass.take(_P2, axis=1)  # rows (1, 2, 0) and (2, 0, 1)
            adj = r1.take(_P1, axis=2) * r2.take(_P2, axis=2) - r1.take(_P2, axis=2) * r2.take(_P1, axis=2)  # (B, 3, 3)
            det = (mass[:, 0] * adj[:, 0]).sum(-1)
            return (adj @ rhs[:, :, None])[..., 0] / det[:, None]  # M is symmetric, and so is its adjugate
        return np.linalg.solve(mass, rhs[..., None])[..., 0]

    def parameters(self, phi: np.ndarray) -> tuple[Any, ...]:
        """What the planar equations read of `phi` `(p,)` or `(B, p)`: masses, first moments in the plane at q0 and
        inertias about `e` `(..., nb)`, armature, damping and friction `(..., n)`, and whether any friction is not 0.
        The last `phi` given is kept (a model's own parameters are read once, not every step)."""
        if self._cached is not None and self._cached[0] is phi:
            return self._cached[1]
        body = phi[..., : 10 * self.nb].reshape(*phi.shape[:-1], self.nb, 10)
        joint = phi[..., 10 * self.nb :]
        hc0 = (body[..., 1:4] * self.ch).sum(-1)
        ie = (body[..., 4:] * self.ci).sum(-1)
        friction = joint[..., 2::3]
        out = (body[..., 0], hc0, ie, joint[..., 1::3], joint[..., 0::3], friction, bool(np.any(friction != 0)))
        self._cached = (phi, out)
        return out

    def mass_and_bias(self, q: np.ndarray, v: np.ndarray, phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`M (B, n, n)` (armature included) and the bias `(B, n)`, as `Terms.mass_and_bias`."""
        return self._mass_and_bias(q, v, self.parameters(phi))

    def _mass_and_bias(self, q: np.ndarray, v: np.ndarray, par: tuple[Any, ...]) -> tuple[np.ndarray, np.ndarray]:
        m, hc0, ie, armature = par[:4]
        d = q - self.q0
        rot_ext = np.exp(1j * (d @ self._jw_ext))  # (B, nb + 1) each body's rotation since q0 (the world's: 1)
        rp = rot_ext.take(self._joint_parent, axis=1)  # (B, n) the rotation of each joint's parent body
        o_ext = rot_ext @ self._a_ext
        if self._has_slide:
            slides = self.slide0 * rp  # (B, n) each slide's direction (0 for a hinge)
            o_ext += (rp * d) @ self._s_ext
        rot, o = rot_ext[:, 1:], o_ext[:, 1:]
        anchors = o_ext.take(self._joint_parent, axis=1) + self._rel_a * rp  # (B, n) each hinge's point (a slide's: unused)
        # Jacobians of the origins (complex, (B, nb, n)) and the bodies' angular velocities. The tiny products are
        # elementwise or batched matmuls: einsum's dispatch costs more than its arithmetic here.
        jo = self._i_anc * (o[:, :, None] - anchors[:, None, :])
        if self._has_slide:
            jo += self.anc_s * slides[:, None, :]
        w = v @ self._jw_t  # (B, nb)
        vo = (jo @ v[:, :, None])[..., 0]  # (B, nb)
        wj = w.take(self._joint_body, axis=1)  # (B, n) the angular velocity of each joint's body
        v_anchor = vo.take(self._joint_body, axis=1) + 1j * wj * (anchors - o_ext.take(self._joint_body1, axis=1))
        dj = self._i_anc * (vo[:, :, None] - v_anchor[:, None, :])
        if self._has_slide:
            dj += self.anc_s * (1j * wj * slides)[:, None, :]
        lin = (dj @ v[:, :, None])[..., 0] - self.gravity  # the origins' velocity-product accelerations, less gravity
        hc = hc0 * rot  # (B, nb) first moments in the plane
        f0 = m * lin - w * w * hc
        hcc = np.conj(hc)
        n0 = (hcc * lin).imag
        joc_t = np.conj(jo).transpose(0, 2, 1)  # (B, n, nb)
        bias = (joc_t @ f0[:, :, None])[..., 0].real + n0 @ self.jw
        # M's column k: the force and moment of qdd = e_k, projected on every joint.
        fcol = m[..., None] * jo + (1j * hc)[..., None] * self.jw  # (B, nb, n)
        ncol = ie[..., None] * self.jw + (hcc[..., None] * jo).imag
        mass = (joc_t @ fcol).real + self._jw_t @ ncol
        return mass + armature[..., None] * self.eye_n, bias


def planar_frame(tree: Tree) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """`(e, b1, b2)`: the common hinge axis and an orthonormal basis of the plane across it, or None when the tree is
    not planar (hinges about different axes, a slide with a component along `e`, or no hinge and slides in 3D)."""
    _, _, axes, _ = (a[0] for a in Terms(tree, NUMPY).kinematics(np.asarray(tree.q0, dtype=float)[None]))
    hinge = np.array(tree.hinge, dtype=bool)
    if hinge.any():
        e = axes[int(np.argmax(hinge))]
    else:  # slides only: planar if they span at most a plane
        sv = np.linalg.svd(axes)[1] if len(axes) else np.zeros(1)
        if len(axes) >= 3 and sv[2] > 1e-9:
            return None
        e = np.cross(axes[0], axes[1]) if len(axes) >= 2 and sv[1] > 1e-9 else _normal(axes[0])
    e = e / np.linalg.norm(e)
    for j, a in enumerate(axes):
        if hinge[j] and np.linalg.norm(np.cross(a, e)) > 1e-9:
            return None
        if not hinge[j] and abs(a @ e) > 1e-9:
            return None
    b1 = _normal(e)
    return e, b1, np.cross(e, b1)


def _normal(e: np.ndarray) -> np.ndarray:
    """A unit vector normal to `e`."""
    t = np.eye(3)[int(np.argmin(np.abs(e)))]
    n = np.cross(e, t)
    return n / np.linalg.norm(n)
