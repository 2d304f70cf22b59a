"""Trajectory optimisation on any `Dynamics`: iLQR within the torque limits (a swing-up's plan and its feedback gains).

Minimises, over the torques `u_0 .. u_{N-1}` within `[lo, hi]` with `x_{k+1} = step(x_k, u_k)` from `x_0`,

    sum_k  1/2 e_k' Q e_k + 1/2 (u_k - u*)' R (u_k - u*) + 1/2 w |max(|v_k| - v_max, 0)|^2   +   1/2 e_N' Qf e_N,

with `e_k = state_error(x_k, x*)` (angles wrapped in the error, so "upright" is every multiple of 2 pi) and the
speed term a soft bound on each velocity `v_k` (zero below `v_max`). Without it the cheapest swing-up on a
wrapped cost often spins a link several turns at 15-40 rad/s (a turn costs nothing), faster than an estimator
from positions follows. Each iteration:

1. the Jacobians `A_k = df/dx`, `B_k = df/du` along the whole trajectory in one batched model call
   (`tnctl.sim.jacobian.central_differences`, N states at once);
2. a backward pass with Levenberg-Marquardt regularisation `mu` on `Quu`; the limits are met per step by the
   box-constrained Newton step: a clamped input gets no feedback, the free ones are solved given it (Tassa, Mansard
   and Todorov, "Control-limited differential dynamic programming", ICRA 2014; exact for one input);
3. a forward pass that rolls every line-search step size out at once (one model call per time step for the whole
   batch of step sizes) and keeps the best that lowers the cost; none: `mu` grows and the backward pass reruns.

The result is a `Plan`: the states, the torques and the time-varying gains `K_k`, which track it
(`Plan.torque(k, x)`: `u_k + K_k (x - x_k)` within the limits).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from tnctl.sim.conventions import state_error
from tnctl.sim.dynamics import Dynamics
from tnctl.sim.errors import ConfigError
from tnctl.sim.jacobian import central_differences

#: Line-search step sizes, largest first: all rolled out in one batch.
ALPHAS = tuple(0.5**i for i in range(10))


@dataclass(frozen=True)
class ILQRConfig:
    """The plan's cost and the solver's stopping rules.

    Attributes:
        q: running state weights `(2n,)`, positions then velocities.
        r: running torque weights on `u - u*` `(m,)`, > 0.
        qf: terminal state weights `(2n,)`.
        iterations: the most iterations (>= 1).
        tol: stop when an accepted step lowers the cost by less than this fraction of it.
        mu0: the first regularisation of `Quu` (> 0); it shrinks after a good step and grows after a failed one.
        mu_max: give up (not converged) when the regularisation grows past this.
        fd_eps: the central differences' step, state units and N m; the plan keeps this far inside the limits so that
            no difference crosses them (a saturating model would halve the torque's effect there).
        v_max: the soft speed bound per velocity `(n,)` (rad/s, or m/s on a slide); None: none.
        w_speed: the weight of the speed bound's squared excess (> 0).
        p_lo, p_hi: soft bounds per position `(n,)` (rad or m; -inf/inf: none on that side), e.g. a cart's track:
            their excess is weighed by `w_bound`; None: none.
        w_bound: the weight of the position bounds' squared excess (> 0).
    """

    q: tuple[float, ...]
    r: tuple[float, ...]
    qf: tuple[float, ...]
    iterations: int = 200
    tol: float = 1e-7
    mu0: float = 1e-6
    mu_max: float = 1e10
    fd_eps: float = 1e-5
    v_max: tuple[float, ...] | None = None
    w_speed: float = 10.0
    p_lo: tuple[float, ...] | None = None
    p_hi: tuple[float, ...] | None = None
    w_bound: float = 1e4

    def __post_init__(self) -> None:
        if len(self.q) != len(self.qf) or len(self.q) % 2:
            raise ConfigError(f"ILQRConfig.q and qf need 2n weights each, got {len(self.q)} and {len(self.qf)}")
        if not all(math.isfinite(w) and w >= 0 for w in (*self.q, *self.qf)):
            raise ConfigError("ILQRConfig.q and qf must be finite and >= 0")
        if not (self.r and all(math.isfinite(w) and w > 0 for w in self.r)):
            raise ConfigError(f"ILQRConfig.r must be finite and > 0, got {list(self.r)}")
        if self.iterations < 1:
            raise ConfigError(f"ILQRConfig.iterations must be >= 1, got {self.iterations}")

        if self.v_max is not None and (len(self.v_max) != len(self.q) // 2 or not all(v > 0 for v in self.v_max)):
            raise ConfigError(f"ILQRConfig.v_max needs one speed > 0 per velocity ({len(self.q) // 2}), got {list(self.v_max)}")
        for name in ("p_lo", "p_hi"):
            bound = getattr(self, name)
            if bound is not None and (len(bound) != len(self.q) // 2 or any(math.isnan(b) for b in bound)):
                raise ConfigError(f"ILQRConfig.{name} needs one bound per position ({len(self.q) // 2}), got {list(bound)}")
        for name in ("tol", "mu0", "mu_max", "fd_eps", "w_speed", "w_bound"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"ILQRConfig.{name} must be > 0, got {getattr(self, name)}")


@dataclass
class Plan:
    """A planned trajectory and its tracking gains.

    Attributes:
        x: states `(N + 1, 2n)` (angles unwrapped: continuous along the motion).
        u: torques `(N, m)`, within the limits.
        K: feedback gains `(N, m, 2n)`: `u_k + K_k (x - x_k)` tracks the plan.
        lo, hi: the limits the torques keep `(m,)`.
        angular: which positions are angles (None: all): a state's deviation from the plan wraps them, so that an
            estimate wrapped into (-pi, pi] tracks a plan whose angles turned past it.
        cost: the plan's cost.
        costs: the cost after every accepted iteration (the first: the initial guess's), non-increasing.
        iterations: iterations run.
        converged: the local model predicts, or the last step gave, a decrease below `tol` of the cost (else the
            iterations ran out, or the regularisation grew past `mu_max`).
        seconds: wall time of the planning.
    """

    x: np.ndarray
    u: np.ndarray
    K: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    angular: tuple[bool, ...] | None
    cost: float
    costs: list[float]
    iterations: int
    converged: bool
    seconds: float

    @property
    def steps(self) -> int:
        return int(self.u.shape[0])

    def torque(self, k: int, x: np.ndarray) -> np.ndarray:
        """The tracking torque at step `k` (`0 <= k < steps`) from state `x` `(2n,)`, within the limits."""
        return np.clip(self.u[k] + self.K[k] @ state_error(x, self.x[k], self.angular), self.lo, self.hi)


def _speed_excess(x: np.ndarray, cfg: ILQRConfig) -> np.ndarray:
    """How far each velocity of states `x (..., 2n)` exceeds `v_max`, signed as the velocity `(..., n)` (0 inside)."""
    v = x[..., x.shape[-1] // 2 :]
    if cfg.v_max is None:
        return np.zeros_like(v)
    return np.sign(v) * np.maximum(np.abs(v) - np.asarray(cfg.v_max), 0.0)


def _bound_excess(x: np.ndarray, cfg: ILQRConfig) -> np.ndarray:
    """How far each position of states `x (..., 2n)` is beyond `[p_lo, p_hi]`, signed (`(..., n)`, 0 inside)."""
    p = x[..., : x.shape[-1] // 2]
    if cfg.p_lo is None and cfg.p_hi is None:
        return np.zeros_like(p)
    lo = np.full(p.shape[-1], -np.inf) if cfg.p_lo is None else np.asarray(cfg.p_lo, dtype=float)
    hi = np.full(p.shape[-1], np.inf) if cfg.p_hi is None else np.asarray(cfg.p_hi, dtype=float)
    return np.maximum(p - hi, 0.0) - np.maximum(lo - p, 0.0)


def _cost(x: np.ndarray, u: np.ndarray, x_target: np.ndarray, u_target: np.ndarray, cfg: ILQRConfig, angular) -> np.ndarray:
    """Costs of a batch of trajectories: `x (S, N + 1, 2n)`, `u (S, N, m)` -> `(S,)`."""
    e = state_error(x, x_target, angular)
    du = u - u_target
    q, qf, r = np.asarray(cfg.q), np.asarray(cfg.qf), np.asarray(cfg.r)
    running = 0.5 * (np.einsum("skd,d,skd->s", e[:, :-1], q, e[:, :-1]) + np.einsum("skm,m,skm->s", du, r, du))
    over, out = _speed_excess(x[:, :-1], cfg), _bound_excess(x[:, :-1], cfg)
    bounds = 0.5 * cfg.w_speed * np.einsum("skn,skn->s", over, over) + 0.5 * cfg.w_bound * np.einsum("skn,skn->s", out, out)
    return running + bounds + 0.5 * np.einsum("sd,d,sd->s", e[:, -1], qf, e[:, -1])


def _rollout(
    dynamics: Dynamics, x0: np.ndarray, u_ref: np.ndarray, x_ref: np.ndarray, k_ff: np.ndarray, K: np.ndarray,
    alphas: np.ndarray, lo: np.ndarray, hi: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Roll out `u_k = clip(u_ref_k + alpha k_ff_k + K_k (x_k - x_ref_k))` for every alpha at once: `(S, N+1, 2n)`, `(S, N, m)`."""
    s, (n_steps, m), d = alphas.shape[0], u_ref.shape, x0.shape[0]
    xs, us = np.empty((s, n_steps + 1, d)), np.empty((s, n_steps, m))
    xs[:, 0] = x0
    with torch.inference_mode():
        for k in range(n_steps):
            u = u_ref[k] + alphas[:, None] * k_ff[k] + (xs[:, k] - x_ref[k]) @ K[k].T
            us[:, k] = np.clip(u, lo, hi)
            xs[:, k + 1] = dynamics.step(torch.from_numpy(xs[:, k].copy()), torch.from_numpy(us[:, k].copy())).numpy()
    return xs, us


def _backward(
    a: np.ndarray, b: np.ndarray, e: np.ndarray, du: np.ndarray, u: np.ndarray, lo: np.ndarray, hi: np.ndarray,
    cfg: ILQRConfig, mu: float, x: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, float] | None:  # fmt: skip
    """Feed-forward steps `(N, m)`, gains `(N, m, 2n)` and the expected decrease; None where `Quu` is not positive.
    `x (N + 1, 2n)` is the trajectory (the speed bound's gradient and Gauss-Newton Hessian)."""
    n_steps, m = u.shape
    q, r, qf = np.asarray(cfg.q), np.diag(cfg.r), np.diag(cfg.qf)
    over, out = _speed_excess(x[:-1], cfg), _bound_excess(x[:-1], cfg)  # (N, n) each
    lx_speed = np.concatenate([cfg.w_bound * out, cfg.w_speed * over], axis=1)
    lxx_speed = np.concatenate([cfg.w_bound * (out != 0), cfg.w_speed * (over != 0)], axis=1)
    vx, vxx = qf @ e[-1], qf.copy()
    k_ff, gains = np.zeros((n_steps, m)), np.zeros((n_steps, m, e.shape[1]))
    expected = 0.0
    eye = np.eye(m)
    for k in range(n_steps - 1, -1, -1):
        ak, bk = a[k], b[k]
        qx = q * e[k] + lx_speed[k] + ak.T @ vx
        qu = r @ du[k] + bk.T @ vx
        vb = vxx @ bk
        qxx = np.diag(q + lxx_speed[k]) + ak.T @ vxx @ ak
        quu = r + bk.T @ vb + mu * eye
        qux = vb.T @ ak
        newton = _box_newton(quu, qu, qux, lo - u[k], hi - u[k])
        if newton is None:
            return None
        step, gain = newton
        k_ff[k], gains[k] = step, gain
        expected += float(step @ qu + 0.5 * step @ quu @ step)
        vx = qx + gain.T @ quu @ step + gain.T @ qu + qux.T @ step
        vxx = qxx + gain.T @ quu @ gain + gain.T @ qux + qux.T @ gain
        vxx = 0.5 * (vxx + vxx.T)
    return k_ff, gains, expected


def _box_newton(quu: np.ndarray, qu: np.ndarray, qux: np.ndarray, dlo: np.ndarray, dhi: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The Newton step `du` within `[dlo, dhi]` and its gain: clamped inputs get none, the free ones are solved given
    the clamped (one pass of the active set: exact with one input)."""
    try:
        np.linalg.cholesky(quu)  # positive definite, else the caller regularises more
    except np.linalg.LinAlgError:
        return None
    step = -np.linalg.solve(quu, qu)
    clamped = (step <= dlo) | (step >= dhi)
    step = np.clip(step, dlo, dhi)
    gain = np.zeros_like(qux)
    free = ~clamped
    if free.any():
        f, c = np.flatnonzero(free), np.flatnonzero(clamped)
        quu_ff = quu[np.ix_(f, f)]
        rhs = qu[f] + (quu[np.ix_(f, c)] @ step[c] if c.size else 0.0)
        step[f] = np.clip(-np.linalg.solve(quu_ff, rhs), dlo[f], dhi[f])
        gain[f] = -np.linalg.solve(quu_ff, qux[f])
    return step, gain


def plan_trajectory(
    dynamics: Dynamics, x0: np.ndarray, x_target: np.ndarray, u_target: np.ndarray, lo: np.ndarray, hi: np.ndarray,
    steps: int, config: ILQRConfig, u_init: np.ndarray | None = None, angular: tuple[bool, ...] | None = None,
) -> Plan:  # fmt: skip
    """An iLQR plan of `steps` control periods from `x0` `(2n,)` towards the target state `x_target` `(2n,)` held by
    `u_target` `(m,)`, torques within `[lo, hi]` `(m,)`; `u_init` `(steps, m)` the first guess (None: `u_target`),
    `angular` which positions wrap (None: all)."""
    t0 = time.perf_counter()
    x0, x_target, u_target = (np.asarray(v, dtype=float) for v in (x0, x_target, u_target))
    d, m = x0.shape[0], u_target.shape[0]
    if len(config.q) != d or len(config.r) != m:
        raise ConfigError(f"ILQRConfig has {len(config.q)} state and {len(config.r)} torque weights for a model of {d} and {m}")
    if steps < 1:
        raise ConfigError(f"the plan needs at least 1 step, got {steps}")
    margin = 2.0 * config.fd_eps
    lo, hi = np.asarray(lo, dtype=float) + margin, np.asarray(hi, dtype=float) - margin
    u0 = np.broadcast_to(u_target, (steps, m)) if u_init is None else np.asarray(u_init, dtype=float)
    if u0.shape != (steps, m):
        raise ConfigError(f"the first guess has shape {u0.shape}, expected ({steps}, {m})")
    zeros_k, zeros_gain = np.zeros((steps, m)), np.zeros((steps, m, d))
    xs, us = _rollout(dynamics, x0, np.clip(u0, lo, hi), np.zeros((steps + 1, d)), zeros_k, zeros_gain, np.ones(1), lo, hi)
    x, u = xs[0], us[0]
    cost = float(_cost(xs, us, x_target, u_target, config, angular)[0])
    costs, mu, converged, it = [cost], config.mu0, False, 0
    gains = zeros_gain
    alphas = np.asarray(ALPHAS)
    while it < config.iterations:
        it += 1
        with torch.inference_mode():
            _, a, b = central_differences(dynamics.step, torch.from_numpy(x[:-1]), torch.from_numpy(u), config.fd_eps, wrt_u=True)
        assert b is not None
        a_np, b_np = a.numpy(), b.numpy()
        e, du = state_error(x, x_target, angular), u - u_target
        accepted = False
        while mu <= config.mu_max:
            back = _backward(a_np, b_np, e, du, u, lo, hi, config, mu, x)
            if back is None:
                mu *= 10.0
                continue
            k_ff, new_gains, expected = back
            if expected > 0:  # the clamped step climbs (the box cut the Newton step badly): regularise more, not "converged"
                mu *= 10.0
                continue
            if -expected < config.tol * max(cost, 1e-12):  # at the optimum of the local model: nothing left to gain
                gains, converged = new_gains, True
                break
            xs, us = _rollout(dynamics, x0, u, x, k_ff, new_gains, alphas, lo, hi)
            trial = _cost(xs, us, x_target, u_target, config, angular)
            best = int(np.nanargmin(np.where(np.isfinite(trial), trial, np.inf)))
            if np.isfinite(trial[best]) and trial[best] < cost:
                decrease = cost - float(trial[best])
                x, u, gains, cost = xs[best], us[best], new_gains, float(trial[best])
                costs.append(cost)
                mu = max(mu / 10.0, 1e-12)
                accepted = True
                converged = decrease < config.tol * max(cost, 1e-12)
                break
            mu *= 10.0
        if not accepted or converged:
            break
    return Plan(x=x, u=u, K=gains, lo=lo, hi=hi, angular=angular, cost=cost, costs=costs, iterations=it, converged=converged,
                seconds=time.perf_counter() - t0)  # fmt: skip
