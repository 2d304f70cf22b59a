"""The analytic Lagrangian model of the double pendulum: MuJoCo's cross-check, and LQR's design model.

Angles as in docs/architecture.md ("Conventions"): theta1 from the upright vertical, theta2 relative to link 1, both about
+y; gravity along -z. With q = (theta1, theta2):

    M(q) qdd + c(q, qd) + g(q) + D qd = u

    M11 = I1 + I2 + m1 lc1^2 + m2 (l1^2 + lc2^2 + 2 l1 lc2 cos q2) + a1
    M12 = I2 + m2 (lc2^2 + l1 lc2 cos q2)
    M22 = I2 + m2 lc2^2 + a2
    c   = h (-(2 qd1 qd2 + qd2^2), qd1^2),          h = m2 l1 lc2 sin q2
    g   = -G (((m1 lc1 + m2 l1) sin q1 + m2 lc2 sin(q1 + q2)), m2 lc2 sin(q1 + q2))

(I about the centre of mass, a the joint armature, D = diag(c1, c2) viscous damping.) The 2x2
solve is written out (Cramer's rule), so one elementwise expression serves numpy, complex-step
differentiation and torch alike.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from tnctl.sim.conventions import CONTROL_PERIOD
from tnctl.sim.params import PhysicalParams


class LagrangianModel:
    """Batched double-pendulum dynamics from `PhysicalParams` (states `[theta1, theta2, omega1, omega2]`)."""

    def __init__(self, params: PhysicalParams) -> None:
        self.params = params
        l1, l2 = params.links
        g = params.gravity
        # Lumped constants, computed once.
        self._m11_0 = l1.inertia + l2.inertia + l1.mass * l1.com**2 + l2.mass * (l1.length**2 + l2.com**2) + l1.armature
        self._m11_c = 2.0 * l2.mass * l1.length * l2.com
        self._m12_0 = l2.inertia + l2.mass * l2.com**2
        self._m12_c = l2.mass * l1.length * l2.com
        self._m22 = l2.inertia + l2.mass * l2.com**2 + l2.armature
        self._h = l2.mass * l1.length * l2.com
        self._g1 = (l1.mass * l1.com + l2.mass * l1.length) * g
        self._g2 = l2.mass * l2.com * g
        self._d1, self._d2 = l1.damping, l2.damping

    # -- elementwise core (numpy, complex numpy or torch; `sin`/`cos` chosen by the caller) --------
    def accel_components(self, th1: Any, th2: Any, w1: Any, w2: Any, u1: Any, u2: Any, sin: Callable, cos: Callable):
        """Angular accelerations (qdd1, qdd2) from the state and torque components, elementwise."""
        c2, s2 = cos(th2), sin(th2)
        s12 = sin(th1 + th2)
        m11 = self._m11_0 + self._m11_c * c2
        m12 = self._m12_0 + self._m12_c * c2
        hs = self._h * s2
        grav2 = self._g2 * s12
        r1 = u1 + hs * (2.0 * w1 * w2 + w2 * w2) + self._g1 * sin(th1) + grav2 - self._d1 * w1
        r2 = u2 - hs * w1 * w1 + grav2 - self._d2 * w2
        inv_det = 1.0 / (m11 * self._m22 - m12 * m12)
        return (self._m22 * r1 - m12 * r2) * inv_det, (m11 * r2 - m12 * r1) * inv_det

    # -- numpy API ---------------------------------------------------------------------------------
    def accelerations(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """qdd, shape `(..., 2)`, from x `(..., 4)` and u `(..., 2)` (real or complex)."""
        a1, a2 = self.accel_components(x[..., 0], x[..., 1], x[..., 2], x[..., 3], u[..., 0], u[..., 1], np.sin, np.cos)
        return np.stack([a1, a2], axis=-1)

    def xdot(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Continuous-time state derivative, shape `(..., 4)`."""
        return np.concatenate([x[..., 2:4], self.accelerations(x, u)], axis=-1)

    def mass_matrix(self, theta2: np.ndarray) -> np.ndarray:
        """M(q), shape `(..., 2, 2)` (depends on the elbow angle only)."""
        c2 = np.cos(theta2)
        m11 = self._m11_0 + self._m11_c * c2
        m12 = self._m12_0 + self._m12_c * c2
        return np.stack([np.stack([m11, m12], -1), np.stack([m12, np.full_like(m11, self._m22)], -1)], -2)

    def gravity_torque(self, theta: np.ndarray) -> np.ndarray:
        """Torque gravity exerts on the joints, shape `(..., 2)`; holding `theta` at rest needs minus this."""
        s12 = self._g2 * np.sin(theta[..., 0] + theta[..., 1])
        return np.stack([self._g1 * np.sin(theta[..., 0]) + s12, s12], axis=-1)

    def holding_torque(self, theta: np.ndarray) -> np.ndarray:
        """Steady-state torque that holds the pendulum at rest at `theta`, shape `(..., 2)`."""
        return -self.gravity_torque(theta)

    def energy(self, x: np.ndarray) -> np.ndarray:
        """Total mechanical energy, zero when hanging at rest, shape `(...)`."""
        w = x[..., 2:4]
        m = self.mass_matrix(x[..., 1])
        kinetic = 0.5 * np.einsum("...i,...ij,...j->...", w, m, w)
        potential = self._g1 * (np.cos(x[..., 0]) + 1.0) + self._g2 * (np.cos(x[..., 0] + x[..., 1]) + 1.0)
        return kinetic + potential

    def linearize(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Continuous-time Jacobians A = d xdot/dx (4x4), B = d xdot/du (4x2) by complex-step (exact)."""
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        h = 1e-30
        a = np.empty((4, 4))
        b = np.empty((4, 2))
        for j in range(4):
            dx = x.astype(complex)
            dx[j] += 1j * h
            a[:, j] = self.xdot(dx, u.astype(complex)).imag / h
        for j in range(2):
            du = u.astype(complex)
            du[j] += 1j * h
            b[:, j] = self.xdot(x.astype(complex), du).imag / h
        return a, b

    def simulate_rk45(
        self, x0: np.ndarray, u: np.ndarray, dt: float = CONTROL_PERIOD, rtol: float = 1e-10, atol: float = 1e-12
    ) -> np.ndarray:
        """Integrate with scipy's Dormand-Prince (RK45), torque held over each `dt` (zero-order hold).

        Args:
            x0: initial state, shape `(4,)`.
            u: torques, shape `(T, 2)`, one per interval.
        Returns:
            states, shape `(T + 1, 4)`, starting with `x0`.
        """
        from scipy.integrate import solve_ivp  # here: scipy.integrate costs every command 0.5-0.9 s of start-up

        out = np.empty((len(u) + 1, 4))
        out[0] = x0
        for k, uk in enumerate(np.asarray(u, dtype=float)):
            # One solve per interval: the torque jumps at interval boundaries, RK45 must not step over them.
            sol = solve_ivp(lambda _t, x, uk=uk: self.xdot(x, uk), (0.0, dt), out[k], method="RK45", rtol=rtol, atol=atol)
            out[k + 1] = sol.y[:, -1]
        return out
