"""Discrete LQR on the design model's linearisation (`tnctl.sim.design`), at upright or any holdable target."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import solve_discrete_are

from tnctl.sim.conventions import CONTROL_PERIOD, state_error
from tnctl.sim.design import DesignModel, angular, discrete_linearization, discretize_zoh, names, torque_limits
from tnctl.sim.errors import ConfigError

__all__ = ["LQRConfig", "LQRController", "diagonal_weights", "discretize_zoh", "dlqr"]


def dlqr(ad: np.ndarray, bd: np.ndarray, q: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gain K (u = -K x) and the Riccati solution P of the discrete LQR."""
    p = solve_discrete_are(ad, bd, q, r)
    k = np.linalg.solve(r + bd.T @ p @ bd, bd.T @ p @ ad)
    return k, p


@dataclass(frozen=True)
class LQRConfig:
    """Weights of the discrete LQR (states `[q..., v...]`, torques per actuator).

    Attributes:
        q: state weights (diagonal), >= 0: 2n of them, or 2 (one per position, one per velocity, repeated
            over the joints). The default is 10 per position, 1 per velocity.
        r: torque weights (diagonal), > 0: m of them, or 1 (repeated).
        dt: control period, s.
    """

    q: tuple[float, ...] = (10.0, 1.0)
    r: tuple[float, ...] = (1.0,)
    dt: float = CONTROL_PERIOD

    def __post_init__(self) -> None:
        if not self.q or min(self.q) < 0:
            raise ConfigError(f"LQRConfig.q must be weights >= 0, got {self.q}")
        if not self.r or min(self.r) <= 0:
            raise ConfigError(f"LQRConfig.r must be weights > 0, got {self.r}")
        if not self.dt > 0:
            raise ConfigError(f"LQRConfig.dt must be > 0, got {self.dt}")

    def weights(self, n: int, m: int) -> tuple[np.ndarray, np.ndarray]:
        """`Q (2n, 2n)`, `R (m, m)` for a mechanism of n joints and m actuators."""
        q, r = diagonal_weights(self.q, self.r, n, m, "LQRConfig")
        return np.diag(q), np.diag(r)


def diagonal_weights(q: tuple[float, ...], r: tuple[float, ...], n: int, m: int, owner: str) -> tuple[np.ndarray, np.ndarray]:
    """State and torque weights `(2n,)`, `(m,)` as given, or expanded: two state weights are one per position
    and one per velocity, repeated over the n joints; one torque weight is repeated over the m actuators.

    `owner` names the config in the one-line error of a size that fits neither.
    """
    qa, ra = np.asarray(q, dtype=float), np.asarray(r, dtype=float)
    if qa.size == 2 and n != 1:
        qa = np.repeat(qa, n)
    if ra.size == 1:
        ra = np.full(m, ra[0])
    if qa.size != 2 * n:
        raise ConfigError(f"{owner}.q has {qa.size} weights; the mechanism has {n} joints, so the state has {2 * n}")
    if ra.size != m:
        raise ConfigError(f"{owner}.r has {ra.size} weights; the mechanism has {m} actuators")
    return qa, ra


@dataclass
class LQRController:
    """Saturated full-state LQR around `target` (positions; at rest), holding torque included.

    Attributes:
        model: the design model (`tnctl.sim.design.design_model`: the Lagrangian model or MuJoCo's equations).
        target: target positions `(n,)`, rad (m on a slide); default all zeros (upright, a slide at 0).
        config: weights.
        plant: how the plant the design model came from was set (`tnctl.sim.model.PlantModel.options`, e.g.
            `--set body/link2/mass=1e30`), named when no LQR exists for it; "" for the nominal plant.
    """

    model: DesignModel
    target: np.ndarray | None = None
    config: LQRConfig = field(default_factory=LQRConfig)
    plant: str = ""

    def __post_init__(self) -> None:
        joints = names(self.model)
        n = len(joints)
        lo, hi = torque_limits(self.model)
        self.target = np.zeros(n) if self.target is None else np.asarray(self.target, dtype=float)
        self.x_target = np.concatenate([self.target, np.zeros(n)])
        self.angular = angular(self.model)
        self.u_ss = self.model.holding_torque(self.target)
        if np.any(self.u_ss < lo) or np.any(self.u_ss > hi):
            where = ", ".join(f"{name}={v:g}" for name, v in zip(joints, self.target, strict=True))
            raise ConfigError(
                f"target {where} is unreachable: holding it needs "
                f"torques {np.round(self.u_ss, 4).tolist()} N m, limits are {lo.tolist()}..{hi.tolist()}"
            )
        self.ad, self.bd = discrete_linearization(self.model, self.x_target, self.u_ss, self.config.dt)
        q, r = self.config.weights(n, len(lo))
        where = f"LQR at target {self.target.tolist()}" + (f" on the plant with {self.plant}" if self.plant else "")
        try:
            self.gain, self.riccati = dlqr(self.ad, self.bd, q, r)
        except (ValueError, np.linalg.LinAlgError) as err:
            raise ConfigError(f"{where}: no stabilising solution ({' '.join(str(err).split())})") from None
        # scipy may return a meaningless solution for a pair it cannot stabilise instead of failing.
        rho = float(np.max(np.abs(np.linalg.eigvals(self.ad - self.bd @ self.gain))))
        if not (np.all(np.isfinite(self.gain)) and rho < 1.0):
            raise ConfigError(
                f"{where}: the actuators cannot stabilise the linearisation there (closed-loop spectral radius {rho:.6g} >= 1)"
            )
        self._lo, self._hi = lo, hi

    def error(self, x: np.ndarray) -> np.ndarray:
        """State error with the angles wrapped (a slide's length is not), shape `(..., 2n)`."""
        return state_error(x, self.x_target, self.angular)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Saturated torque for state(s) `x`, shape `(..., 2n) -> (..., m)`."""
        u = self.u_ss - self.error(x) @ self.gain.T
        return np.clip(u, self._lo, self._hi)
