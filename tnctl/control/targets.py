"""Control targets: a position held at rest, and the steady-state torque a given model needs for it.

A target is any angle vector `theta` `(n,)` (upright is all zeros). Holding it at rest on a model
means finding the torque `u_ss` `(m,)` with `step([theta, 0], u_ss) = [theta, 0]`: `2n` equations in
`m <= n` unknowns, solved on the model itself as least squares (Gauss-Newton with batched finite
differences), so the MPC's effort term and the terminal cost refer to what *its* model needs, not
to the plant's textbook value. With fewer actuators than joints (an acrobot) most positions cannot
be held at all: the least-squares torque leaves a drift, and such a target is refused. A target is
reachable when its torque lies within the torque limits.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from tnctl.control.sizes import mechanism_sizes
from tnctl.sim.dynamics import Dynamics
from tnctl.sim.errors import ConfigError

#: A model "holds" a target when one step from rest moves it by less than this (max abs, rad or rad/s).
EQUILIBRIUM_TOL = 1e-7


@dataclass(frozen=True)
class Target:
    """A position held at rest and the torque that holds it on one model.

    Attributes:
        theta: target angles `(n,)`, rad.
        x: target state `(2n,)` = `[theta, 0]`.
        u: steady-state torque `(m,)`, N m, on the model the target was solved for.
        residual: max abs of `step(x, u) - x` on that model (how well it holds).
        names: joint names for messages (None: `theta1`, `theta2`, ...).
    """

    theta: np.ndarray
    x: np.ndarray
    u: np.ndarray
    residual: float
    names: tuple[str, ...] | None = None

    def describe(self) -> str:
        return describe_angles(self.theta, self.names)


def describe_angles(theta: np.ndarray, names: Sequence[str] | None = None) -> str:
    """`theta1=0.7, theta2=-1.4`, or with joint `names` `shoulder=0.7, elbow=-1.4`."""
    values = np.asarray(theta).reshape(-1)
    labels = [f"theta{i + 1}" for i in range(values.shape[0])] if names is None else list(names)
    return ", ".join(f"{k}={v:g}" for k, v in zip(labels, values, strict=True))


def _call(dynamics: Dynamics, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    with torch.inference_mode():
        out = dynamics.step(torch.from_numpy(np.ascontiguousarray(x)), torch.from_numpy(np.ascontiguousarray(u)))
    return out.detach().cpu().numpy().astype(float)


class SteadyStateSolver:
    """Gauss-Newton iterations for the torque that holds `theta` at rest on `dynamics`.

    Each `iterate` is one batched model call (the torque and one forward difference per torque
    component, into preallocated buffers) and a normal-equations solve of size `m`: cheap enough to
    refresh the steady state of an adapting model every control step. The residual has `2n`
    entries, so with `m < n` this is least squares proper (Gauss-Newton on the normal equations).

    Args:
        dynamics: any model with the batched step (`n` joints, `m` actuators).
        theta: angles `(n,)`.
        eps: finite-difference step on the torque, N m.
    Attributes:
        n, m: joints and actuators of `dynamics`.
        x: the target state `(2n,)` = `[theta, 0]`.
    """

    def __init__(self, dynamics: Dynamics, theta: np.ndarray, eps: float = 1e-6) -> None:
        n, m = self.n, self.m = mechanism_sizes(dynamics)
        self.dynamics = dynamics
        self.x = np.concatenate([np.asarray(theta, dtype=float).reshape(n), np.zeros(n)])
        self.eps = eps
        self._xb = torch.from_numpy(np.tile(self.x, (1 + m, 1)))
        self._ub = torch.zeros(1 + m, m, dtype=torch.float64)
        self._ub_np = self._ub.numpy()
        self._pert = np.vstack([np.zeros(m), eps * np.eye(m)])

    def iterate(self, u: np.ndarray) -> tuple[np.ndarray, float]:
        """One Gauss-Newton step from `u` `(m,)`: `(new u (m,), max abs one-step drift at the old u)`."""
        xb, ub = self.rows(u)
        with torch.inference_mode():
            out = self.dynamics.step(xb, ub).detach().cpu().numpy()
        return self.step_from(u, out)

    def rows(self, u: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """The model call's rows `(1 + m, 2n), (1 + m, m)` of the step from `u` (the solver's buffers): `iterate`'s
        first half, and what a lockstep batch stacks (`tnctl.control.lockstep`)."""
        self._ub_np[:] = u + self._pert
        return self._xb, self._ub

    def step_from(self, u: np.ndarray, out: np.ndarray) -> tuple[np.ndarray, float]:
        """`iterate`'s second half: the step from `u` given the model's next states `out` `(1 + m, 2n)` of `rows(u)`."""
        r = out[0] - self.x
        jac = (out[1:] - out[0]).T / self.eps  # (2n, m)
        try:
            du = np.linalg.solve(jac.T @ jac, -(jac.T @ r))
        except np.linalg.LinAlgError:  # the torque moves nothing (an adapted model gone degenerate): no step, said by NaN
            du = np.full(self.m, np.nan)
        return u + du, float(np.max(np.abs(r)))

    def residual(self, u: np.ndarray) -> np.ndarray:
        """`step([theta, 0], u) - [theta, 0]` `(2n,)`: positions first, then velocities."""
        return _call(self.dynamics, self.x[None], np.asarray(u, dtype=float)[None])[0] - self.x

    def drift(self, u: np.ndarray) -> float:
        """Max abs of `step([theta, 0], u) - [theta, 0]`."""
        return float(np.max(np.abs(self.residual(u))))


def steady_state_torque(
    dynamics: Dynamics, theta: np.ndarray, u0: np.ndarray | None = None, iterations: int = 20, eps: float = 1e-6, tol: float = 1e-13
) -> tuple[np.ndarray, float]:
    """The torque holding `theta` at rest on `dynamics`: least squares on `step([theta, 0], u) - [theta, 0]`.

    Args:
        dynamics: any model with the batched step (`n` joints, `m` actuators).
        theta: angles `(n,)`.
        u0: initial guess `(m,)` (zeros if None).
        iterations: upper bound on Gauss-Newton iterations (`SteadyStateSolver.iterate`).
        eps: finite-difference step on the torque, N m.
        tol: stop when the torque update is below this (max abs, N m).
    Returns:
        `(u_ss (m,), residual)` with residual the max abs one-step drift at `u_ss` (with `m < n` the
        least-squares torque of a position that cannot be held leaves a drift above `EQUILIBRIUM_TOL`).
    """
    solver = SteadyStateSolver(dynamics, theta, eps)
    u = _converge(solver, u0, iterations, tol)
    return u, solver.drift(u)


def _converge(solver: SteadyStateSolver, u0: np.ndarray | None, iterations: int, tol: float) -> np.ndarray:
    """Gauss-Newton from `u0` `(m,)` (zeros if None) until the update is below `tol` or it fails: `u (m,)`."""
    u = np.zeros(solver.m) if u0 is None else np.asarray(u0, dtype=float).reshape(solver.m).copy()
    for _ in range(iterations):
        new, _ = solver.iterate(u)
        if not np.all(np.isfinite(new)):
            break
        step, u = np.max(np.abs(new - u)), new
        if step < tol:
            break
    return u


def make_target(
    dynamics: Dynamics,
    theta: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    what: str = "target",
    names: Sequence[str] | None = None,
    actuators: Sequence[str] | None = None,
    tolerance: float = EQUILIBRIUM_TOL,
) -> Target:
    """Solve the steady-state torque of `theta` on `dynamics` and check it is reachable.

    Args:
        dynamics: the model the controller predicts with (`n` joints, `m` actuators).
        theta: target angles `(n,)`.
        lo, hi: torque limits `(m,)`, N m.
        what: how the target is named in error messages (e.g. "--target").
        names: joint names `(n,)` for messages (None: `theta1`, ...).
        actuators: actuator names `(m,)` for messages (None: `u1`, ...).
        tolerance: the largest one-step drift accepted at the least-squares torque. A learned model of
            an under-actuated mechanism holds no position exactly (its residual is model error, which
            the plant's own check and the estimator's adaptation deal with): its callers pass a looser one.
    Raises:
        ConfigError: the model cannot hold `theta` at rest (with `m < n`: not with the actuators it
            has), or holding it needs torques outside the limits.
    """
    n, m = mechanism_sizes(dynamics)
    theta = np.asarray(theta, dtype=float).reshape(-1)
    if theta.shape != (n,):
        raise ConfigError(f"{what}: expected {n} angles, got {theta.shape[0]}")
    if not np.all(np.isfinite(theta)):
        raise ConfigError(f"{what}: angles must be finite, got {theta.tolist()}")
    for label, given, want in (("joint names", names, n), ("actuator names", actuators, m)):
        if given is not None and len(given) != want:
            raise ConfigError(f"{what}: expected {want} {label}, got {len(given)}")
    joints = None if names is None else tuple(names)
    solver = SteadyStateSolver(dynamics, theta)
    u = _converge(solver, None, 20, 1e-13)  # steady_state_torque's defaults, keeping the residual per state
    res = solver.residual(u)
    residual = float(np.max(np.abs(res))) if np.all(np.isfinite(res)) else float("inf")
    name = describe_angles(theta, joints)
    if not np.all(np.isfinite(u)) or not residual <= tolerance:
        if m == n:
            raise ConfigError(f"{what} {name}: the model cannot hold it at rest with any torque (one-step drift {residual:.3g})")
        # Under-actuated: the usual reason is that gravity pulls on a joint no actuator drives.
        acts = [f"u{i + 1}" for i in range(m)] if actuators is None else list(actuators)
        pos, vel = np.max(np.abs(res[:n])), np.max(np.abs(res[n:]))
        raise ConfigError(
            f"{what} {name} cannot be held at rest: with only actuators {acts} ({m} of {n} joints) the model drifts by "
            f"{pos:.3g} rad and {vel:.3g} rad/s per step"
        )
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    check_reachable(theta, u, lo, hi, what, joints)
    return Target(theta=theta, x=np.concatenate([theta, np.zeros_like(theta)]), u=u, residual=residual, names=joints)


def check_reachable(
    theta: np.ndarray, u_ss: np.ndarray, lo: np.ndarray, hi: np.ndarray, what: str = "target", names: Sequence[str] | None = None
) -> None:
    """Refuse a target whose holding torque `u_ss` `(m,)` lies outside `[lo, hi]` (one line naming the torque)."""
    if np.any(u_ss < lo) or np.any(u_ss > hi):
        name = describe_angles(theta, names)
        raise ConfigError(
            f"{what} {name} is unreachable: holding it needs torques {np.round(u_ss, 4).tolist()} N m, "
            f"limits are {np.asarray(lo).tolist()}..{np.asarray(hi).tolist()}"
        )
