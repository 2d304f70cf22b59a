"""Control targets: a position held at rest, and the steady-state torque a given model needs for it.

A target is any angle vector `theta` (upright is all zeros). Holding it at rest on a model means
finding the torque `u_ss` with `step([theta, 0], u_ss) = [theta, 0]`; it is solved on the model
itself (Gauss-Newton with batched finite differences), so the MPC's effort term and the terminal
cost refer to what *its* model needs, not to the plant's textbook value. A target is reachable
when that torque lies within the torque limits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from sim.dynamics import Dynamics
from sim.errors import ConfigError

#: A model "holds" a target when one step from rest moves it by less than this (max abs, rad or rad/s).
EQUILIBRIUM_TOL = 1e-7


@dataclass(frozen=True)
class Target:
    """A position held at rest and the torque that holds it on one model.

    Attributes:
        theta: target angles `(n_dof,)`, rad.
        x: target state `(2 n_dof,)` = `[theta, 0]`.
        u: steady-state torque `(n_dof,)`, N m, on the model the target was solved for.
        residual: max abs of `step(x, u) - x` on that model (how well it holds).
    """

    theta: np.ndarray
    x: np.ndarray
    u: np.ndarray
    residual: float

    def describe(self) -> str:
        return describe_angles(self.theta)


def describe_angles(theta: np.ndarray) -> str:
    """`theta1=0.7, theta2=-1.4`."""
    return ", ".join(f"theta{i + 1}={v:g}" for i, v in enumerate(np.asarray(theta).reshape(-1)))


def _call(dynamics: Dynamics, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    with torch.inference_mode():
        out = dynamics.step(torch.from_numpy(np.ascontiguousarray(x)), torch.from_numpy(np.ascontiguousarray(u)))
    return out.detach().cpu().numpy().astype(float)


class SteadyStateSolver:
    """Gauss-Newton iterations for the torque that holds `theta` at rest on `dynamics`.

    Each `iterate` is one batched model call (the torque and one forward difference per torque
    component, into preallocated buffers) and a normal-equations solve of size `n_dof`: cheap
    enough to refresh the steady state of an adapting model every control step.

    Args:
        dynamics: any model with the batched step.
        theta: angles `(n_dof,)`.
        eps: finite-difference step on the torque, N m.
    """

    def __init__(self, dynamics: Dynamics, theta: np.ndarray, eps: float = 1e-6) -> None:
        m = self.n = int(dynamics.n_dof)
        self.dynamics = dynamics
        self.x = np.concatenate([np.asarray(theta, dtype=float).reshape(m), np.zeros(m)])
        self.eps = eps
        self._xb = torch.from_numpy(np.tile(self.x, (1 + m, 1)))
        self._ub = torch.zeros(1 + m, m, dtype=torch.float64)
        self._ub_np = self._ub.numpy()
        self._pert = np.vstack([np.zeros(m), eps * np.eye(m)])

    def iterate(self, u: np.ndarray) -> tuple[np.ndarray, float]:
        """One Gauss-Newton step from `u` `(n_dof,)`: `(new u, max abs one-step drift at the old u)`."""
        self._ub_np[:] = u + self._pert
        with torch.inference_mode():
            out = self.dynamics.step(self._xb, self._ub).detach().cpu().numpy()
        r = out[0] - self.x
        jac = (out[1:] - out[0]).T / self.eps  # (2m, m)
        du = np.linalg.solve(jac.T @ jac, -(jac.T @ r))
        return u + du, float(np.max(np.abs(r)))

    def drift(self, u: np.ndarray) -> float:
        """Max abs of `step([theta, 0], u) - [theta, 0]`."""
        return float(np.max(np.abs(_call(self.dynamics, self.x[None], np.asarray(u, dtype=float)[None])[0] - self.x)))


def steady_state_torque(
    dynamics: Dynamics, theta: np.ndarray, u0: np.ndarray | None = None, iterations: int = 20, eps: float = 1e-6, tol: float = 1e-13
) -> tuple[np.ndarray, float]:
    """The torque holding `theta` at rest on `dynamics`: least squares on `step([theta, 0], u) - [theta, 0]`.

    Args:
        dynamics: any model with the batched step.
        theta: angles `(n_dof,)`.
        u0: initial guess `(n_dof,)` (zeros if None).
        iterations: upper bound on Gauss-Newton iterations (`SteadyStateSolver.iterate`).
        eps: finite-difference step on the torque, N m.
        tol: stop when the torque update is below this (max abs, N m).
    Returns:
        `(u_ss (n_dof,), residual)` with residual the max abs one-step drift at `u_ss`.
    """
    solver = SteadyStateSolver(dynamics, theta, eps)
    u = np.zeros(solver.n) if u0 is None else np.asarray(u0, dtype=float).reshape(solver.n).copy()
    for _ in range(iterations):
        try:
            new, _ = solver.iterate(u)
        except np.linalg.LinAlgError:
            break
        if not np.all(np.isfinite(new)):
            break
        step, u = np.max(np.abs(new - u)), new
        if step < tol:
            break
    return u, solver.drift(u)


def make_target(dynamics: Dynamics, theta: np.ndarray, lo: np.ndarray, hi: np.ndarray, what: str = "target") -> Target:
    """Solve the steady-state torque of `theta` on `dynamics` and check it is reachable.

    Args:
        dynamics: the model the controller predicts with.
        theta: target angles `(n_dof,)`.
        lo, hi: torque limits `(n_dof,)`, N m.
        what: how the target is named in error messages (e.g. "--target").
    Raises:
        ConfigError: the model cannot hold `theta` at rest, or holding it needs torques outside the limits.
    """
    theta = np.asarray(theta, dtype=float).reshape(-1)
    if theta.shape != (dynamics.n_dof,):
        raise ConfigError(f"{what}: expected {dynamics.n_dof} angles, got {theta.shape[0]}")
    if not np.all(np.isfinite(theta)):
        raise ConfigError(f"{what}: angles must be finite, got {theta.tolist()}")
    u, residual = steady_state_torque(dynamics, theta)
    name = describe_angles(theta)
    if not np.all(np.isfinite(u)) or residual > EQUILIBRIUM_TOL:
        raise ConfigError(f"{what} {name}: the model cannot hold it at rest with any torque (one-step drift {residual:.3g})")
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    check_reachable(theta, u, lo, hi, what)
    return Target(theta=theta, x=np.concatenate([theta, np.zeros_like(theta)]), u=u, residual=residual)


def check_reachable(theta: np.ndarray, u_ss: np.ndarray, lo: np.ndarray, hi: np.ndarray, what: str = "target") -> None:
    """Refuse a target whose holding torque `u_ss` lies outside `[lo, hi]` (one line naming the torque)."""
    if np.any(u_ss < lo) or np.any(u_ss > hi):
        name = describe_angles(theta)
        raise ConfigError(
            f"{what} {name} is unreachable: holding it needs torques {np.round(u_ss, 4).tolist()} N m, "
            f"limits are {np.asarray(lo).tolist()}..{np.asarray(hi).tolist()}"
        )
