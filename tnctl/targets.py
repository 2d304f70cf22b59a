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


def steady_state_torque(
    dynamics: Dynamics,
    theta: np.ndarray,
    u0: np.ndarray | None = None,
    iterations: int = 20,
    eps: float = 1e-6,
    tol: float = 1e-13,
    check: bool = True,
) -> tuple[np.ndarray, float]:
    """The torque holding `theta` at rest on `dynamics`: least squares on `step([theta, 0], u) - [theta, 0]`.

    Gauss-Newton; each iteration is one batched model call (the nominal torque and one forward
    difference per torque component).

    Args:
        dynamics: any model with the batched step.
        theta: angles `(n_dof,)`.
        u0: initial guess `(n_dof,)` (zeros if None); a warm start makes a re-solve one iteration.
        iterations: upper bound on Gauss-Newton iterations.
        eps: finite-difference step on the torque, N m.
        tol: stop when the torque update is below this (max abs, N m).
        check: evaluate the drift at the returned torque (one more model call); else the residual
            is that of the last iterate before its update (the per-step refresh of adaptation).
    Returns:
        `(u_ss (n_dof,), residual)` with residual the max abs one-step drift at `u_ss`.
    """
    m = dynamics.n_dof
    theta = np.asarray(theta, dtype=float).reshape(m)
    x = np.concatenate([theta, np.zeros(m)])
    u = np.zeros(m) if u0 is None else np.asarray(u0, dtype=float).reshape(m).copy()
    xb = np.tile(x, (1 + m, 1))
    pert = np.vstack([np.zeros(m), eps * np.eye(m)])
    residual = np.inf
    for _ in range(iterations):
        out = _call(dynamics, xb, u + pert)
        r = out[0] - x
        residual = float(np.max(np.abs(r)))
        jac = (out[1:] - out[0]).T / eps  # (2m, m)
        du = np.linalg.lstsq(jac, -r, rcond=None)[0]
        if not np.all(np.isfinite(du)):
            break
        u = u + du
        if np.max(np.abs(du)) < tol:
            break
    if check:
        residual = float(np.max(np.abs(_call(dynamics, x[None], u[None])[0] - x)))
    return u, residual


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
