"""Discrete LQR on the analytic model's linearisation, at upright or any reachable target."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import expm, solve_discrete_are

from sim.analytic import LagrangianModel
from sim.conventions import CONTROL_PERIOD, state_error
from sim.errors import ConfigError


def discretize_zoh(a: np.ndarray, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of (A, B) over `dt`."""
    n, m = b.shape
    big = np.zeros((n + m, n + m))
    big[:n, :n] = a
    big[:n, n:] = b
    e = expm(big * dt)
    return e[:n, :n], e[:n, n:]


def dlqr(ad: np.ndarray, bd: np.ndarray, q: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gain K (u = -K x) and the Riccati solution P of the discrete LQR."""
    p = solve_discrete_are(ad, bd, q, r)
    k = np.linalg.solve(r + bd.T @ p @ bd, bd.T @ p @ ad)
    return k, p


@dataclass(frozen=True)
class LQRConfig:
    """Weights of the discrete LQR (states `[theta1, theta2, omega1, omega2]`, torques per joint).

    Attributes:
        q: state weights (diagonal), >= 0.
        r: torque weights (diagonal), > 0.
        dt: control period, s.
    """

    # Any length as typed, 4 and 2 as checked below: callers pass on the MPC's weights, whose length is the model's.
    q: tuple[float, ...] = (10.0, 10.0, 1.0, 1.0)
    r: tuple[float, ...] = (1.0, 1.0)
    dt: float = CONTROL_PERIOD

    def __post_init__(self) -> None:
        if len(self.q) != 4 or min(self.q) < 0:
            raise ConfigError(f"LQRConfig.q must be 4 weights >= 0, got {self.q}")
        if len(self.r) != 2 or min(self.r) <= 0:
            raise ConfigError(f"LQRConfig.r must be 2 weights > 0, got {self.r}")
        if not self.dt > 0:
            raise ConfigError(f"LQRConfig.dt must be > 0, got {self.dt}")


@dataclass
class LQRController:
    """Saturated full-state LQR around `target` (angles; at rest), holding torque included.

    Attributes:
        model: the analytic model it is designed on.
        target: target angles `(theta1, theta2)`, rad.
        config: weights.
    """

    model: LagrangianModel
    target: np.ndarray = field(default_factory=lambda: np.zeros(2))
    config: LQRConfig = field(default_factory=LQRConfig)

    def __post_init__(self) -> None:
        p = self.model.params
        self.target = np.asarray(self.target, dtype=float)
        self.x_target = np.concatenate([self.target, np.zeros(2)])
        self.u_ss = self.model.holding_torque(self.target)
        if np.any(self.u_ss < p.torque_min) or np.any(self.u_ss > p.torque_max):
            raise ConfigError(
                f"target theta1={self.target[0]:g}, theta2={self.target[1]:g} is unreachable: holding it needs "
                f"torques {np.round(self.u_ss, 4).tolist()} N m, limits are {p.torque_min.tolist()}..{p.torque_max.tolist()}"
            )
        a, b = self.model.linearize(self.x_target, self.u_ss)
        self.ad, self.bd = discretize_zoh(a, b, self.config.dt)
        self.gain, self.riccati = dlqr(self.ad, self.bd, np.diag(self.config.q), np.diag(self.config.r))
        self._lo, self._hi = p.torque_min, p.torque_max

    def error(self, x: np.ndarray) -> np.ndarray:
        """State error with the angle part wrapped, shape `(..., 4)`."""
        return state_error(x, self.x_target)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Saturated torque for state(s) `x`, shape `(..., 4) -> (..., 2)`."""
        u = self.u_ss - self.error(x) @ self.gain.T
        return np.clip(u, self._lo, self._hi)
