"""Model predictive control on any batched model: Gauss-Newton real-time iterations with a box QP.

The MPC knows nothing of the pendulum. It takes a model with the batched step of
`tnctl.sim.dynamics.Dynamics` (`step(x[B, 2n], u[B, m]) -> x[B, 2n]`: n joints, positions first, and
m <= n actuators, e.g. an acrobot's n = 2, m = 1), torque bounds, a target (state and steady-state
torque, `tnctl.control.targets`) and a frozen `MPCConfig`, and minimises over the torque sequence
`U = (u_0 .. u_{N-1})`, `u_k (m,)`

    J(U) = sum_{k=1}^{N-1} e_k' Q e_k           "state"      e_k = x_k - x_target, angles wrapped
         + e_N' Q_N e_N                          "terminal"   Q_N = P (Riccati) or Q
         + sum_{k=0}^{N-1} (u_k - u_ss)' R (u_k - u_ss)         "effort"
         + sum_{k=0}^{N-1} (u_k - u_{k-1})' S (u_k - u_{k-1})   "increment"  (u_{-1}: last applied torque)

subject to `lo <= u_k <= hi` and, if configured, soft bounds on the predicted positions
(`state_lo <= x_k[:n] <= state_hi`, k = 1..N, an exact L1 penalty on one slack per step and bounded
joint) and a slew limit `|u_k - u_{k-1}| <= du_max` (docs/control.md). `P` is the solution of the discrete algebraic Riccati equation of
the model's own linearisation at the target (finite differences of its step), so for a linear
model and inactive bounds the MPC is the LQR; with m < n it exists as long as the linearisation
is stabilisable (an acrobot's at upright is).

Solver (per control step, all options fixed at construction):

1. warm start: the previous plan shifted by one step (last move repeated), clipped to the bounds;
2. one batched rollout of the nominal plan and `N m` forward-difference perturbations (one
   model call per horizon step, of batch `1 + (k + 1) m` at step k: a perturbation of u_j only
   leaves the nominal path at step j) gives the predicted states and their Jacobian `G = dX/dU`;
3. Gauss-Newton: `H = G' W G + H_u`, `g = G' W e + H_u U - b_u`, and the box QP
   `min 0.5 d' H d + g' d, lo - U <= d <= hi - U` by a primal-dual active-set method in numpy
   (N m variables, 10 for the double pendulum: numpy's small solves cost microseconds, torch's tens of them);
   With state bounds or a slew limit the QP gains the slacks and general rows and is solved by DAQP
   (`tnctl.control.qp.solve_qp`); without them this path is taken unchanged;
4. `U += d` (clipped into the slew limit step by step, if any); repeat 2-4 up to `iterations` times
   (1 = real-time iteration) or until `|d| < tol`.

A non-finite state, rollout or step, or a failing solve, returns the shifted previous plan
instead (counted in `fallbacks`): no non-finite torque ever leaves `solve`.

Kept as one module: the steps of a solve (rollout, linearisation, QP, line search) share one control step's
preallocated buffers; the options and the result are `tnctl.control.mpc_config`.
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch
from scipy.linalg import solve_discrete_are

from tnctl.control.mpc_config import ACTIVE_TOL, COST_PARTS, MPCConfig, MPCSolution
from tnctl.control.qp import solve_box_qp, solve_qp
from tnctl.control.sizes import mechanism_sizes
from tnctl.control.targets import Target
from tnctl.sim.dynamics import Dynamics
from tnctl.sim.errors import ConfigError
from tnctl.sim.jacobian import central_differences


class SolveFailed(RuntimeError):
    """A rollout, Jacobian or QP step that is not finite (handled inside `MPC.solve`)."""


# -- pieces usable on their own -------------------------------------------------------------------
def linearize(dynamics: Dynamics, x: np.ndarray, u: np.ndarray, eps: float = 1e-5) -> tuple[np.ndarray, np.ndarray]:
    """Discrete Jacobians `A = d step/dx (2n, 2n)`, `B = d step/du (2n, m)` of any model at `(x (2n,), u (m,))`.

    Central differences, all `2 (2n + m)` perturbed points in one batched model call.
    """
    xt = torch.as_tensor(np.asarray(x, dtype=float))[None]
    ut = torch.as_tensor(np.asarray(u, dtype=float))[None]
    with torch.inference_mode():
        _, a, b = central_differences(dynamics.step, xt, ut, eps, wrt_u=True)
    assert b is not None
    return a[0].numpy(), b[0].numpy()  # column-major views, as computed: LAPACK rounds by layout


def terminal_weight(dynamics: Dynamics, target: Target, q: tuple[float, ...], r: tuple[float, ...]) -> np.ndarray:
    """The discrete Riccati solution P `(2n, 2n)` of the model's linearisation at the target, for weights
    Q `(2n,)` and R `(m,)`.

    Raises:
        ConfigError: the linearisation is not stabilisable (no stabilising P): with fewer actuators
            than joints, a joint the actuators cannot steer.
    """
    a, b = linearize(dynamics, target.x, target.u)
    where = f"terminal cost at {target.describe()}"
    try:
        p = solve_discrete_are(a, b, np.diag(q), np.diag(r))
    except (np.linalg.LinAlgError, ValueError) as err:
        reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise ConfigError(
            f"{where}: the model's linearisation with its {b.shape[1]} actuator(s) has no Riccati solution ({reason}); "
            "drop the terminal cost (MPCConfig.terminal=False)"
        ) from None
    if not np.all(np.isfinite(p)):
        raise ConfigError(f"{where}: the Riccati solution is not finite; drop the terminal cost (MPCConfig.terminal=False)")
    # scipy may return a huge, non-stabilising "solution" for a pair that is not stabilisable instead of
    # raising (an unstable mode no actuator reaches): the LQR gain of P must make the loop contract.
    rr = np.diag(r)
    k = np.linalg.solve(rr + b.T @ p @ b, b.T @ p @ a)
    rho = float(np.max(np.abs(np.linalg.eigvals(a - b @ k))))
    if not rho < 1.0 - 1e-9:
        raise ConfigError(
            f"{where}: the model's linearisation is not stabilisable with its {b.shape[1]} actuator(s) (LQR closed-loop "
            f"spectral radius {rho:.6g} >= 1); drop the terminal cost (MPCConfig.terminal=False)"
        )
    return 0.5 * (p + p.T)


# -- the controller -----------------------------------------------------------------------------------
class MPC:
    """Box-constrained (and optionally state- and slew-constrained) MPC on any batched model (see the module docstring for cost and solver).

    Args:
        dynamics: the prediction model (`n_dof` = n joints, `n_u` = m actuators, `step`), float64.
        lo, hi: torque bounds `(m,)`, N m.
        target: state `(2n,)` and steady-state torque `(m,)` to regulate to (solved on `dynamics`,
            `tnctl.control.targets`).
        config: options (None: `MPCConfig.for_mechanism(n, m)`, which is `MPCConfig()` for n = m = 2).
    Attributes:
        n_dof, n_state, n_input: n, 2n and m.
    Raises:
        ConfigError: weights or bounds that do not fit the model, an unstabilisable terminal cost.
    """

    def __init__(self, dynamics: Dynamics, lo: np.ndarray, hi: np.ndarray, target: Target, config: MPCConfig | None = None) -> None:
        n_dof, m = mechanism_sizes(dynamics)
        self.config = cfg = config or MPCConfig.for_mechanism(n_dof, m)
        self.dynamics = dynamics
        n, horizon = 2 * n_dof, cfg.horizon  # n: the state's size from here on
        self.n_dof, self.n_state, self.n_input, self.horizon = n_dof, n, m, horizon
        for name, want, per in (("q", n, "state"), ("r", m, "actuator"), ("r_rate", m, "actuator")):
            if len(getattr(cfg, name)) != want:
                raise ConfigError(
                    f"MPCConfig.{name} needs {want} weights (one per {per} of a {n_dof}-joint, {m}-actuator model), got "
                    f"{len(getattr(cfg, name))}; MPCConfig.for_mechanism({n_dof}, {m}) has the defaults"
                )
        lo, hi = np.asarray(lo, dtype=float).reshape(-1), np.asarray(hi, dtype=float).reshape(-1)
        if lo.shape != (m,) or hi.shape != (m,) or not np.all(lo < hi):
            raise ConfigError(f"MPC torque bounds must be {m} pairs with lo < hi, got {lo.tolist()}..{hi.tolist()}")
        self.lo, self.hi = lo, hi
        nv = horizon * m
        self._lo_v, self._hi_v, self._mid_v = np.tile(lo, horizon), np.tile(hi, horizon), np.tile(0.5 * (lo + hi), horizon)

        # Control cost: constant Hessian, a linear term that moves with u_ss and u_prev.
        eye_n = np.eye(horizon)
        self._reff = np.kron(eye_n, np.diag(cfg.r))
        self._s0 = np.diag(cfg.r_rate)
        diff = np.kron(eye_n - np.eye(horizon, k=-1), np.eye(m))  # (D U)_k = u_k - u_{k-1}, u_{-1} enters the offset
        self._diff = diff
        self._s_big = np.kron(eye_n, self._s0)
        self._hu = self._reff + diff.T @ self._s_big @ diff
        self._hu_reg = self._hu + cfg.regularization * np.eye(nv)
        angular = cfg.angular if cfg.angular is not None else (True,) * n_dof
        if len(angular) != n_dof:
            raise ConfigError(f"MPCConfig.angular needs one flag per joint ({n_dof}), got {len(angular)}")
        angle = np.zeros(n)
        # positions are hinge angles unless marked otherwise (a slide's metres), velocities never
        angle[:n_dof] = [1.0 if cfg.wrap_angles and a else 0.0 for a in angular]
        self._angle_v = np.tile(angle, horizon)
        self._setup_constraints()

        # Batched rollout buffers: row 0 the nominal plan, row 1 + j the plan with torque j perturbed.
        # At step k only the nominal row and the perturbations of u_0..u_k have left the nominal path,
        # so step k evaluates 1 + (k + 1) m rows; the next step's input appends m copies of the
        # nominal row (one index_select with a precomputed index).
        self._batch = 1 + nv
        self._rows_per_step = [1 + (k + 1) * m for k in range(horizon)]
        self._rows = np.arange(1, nv + 1)
        self._cols = np.arange(nv)
        self._ub = torch.zeros(self._batch, horizon, m, dtype=torch.float64)
        self._ub_np = self._ub.numpy().reshape(self._batch, nv)
        self._u_views = [self._ub[:rows, k] for k, rows in enumerate(self._rows_per_step)]
        self._grow = [torch.cat([torch.arange(rows), torch.zeros(m, dtype=torch.long)]) for rows in self._rows_per_step]
        self._jac = np.zeros((horizon * n, nv))  # blocks above the diagonal stay zero (causality)
        self._xp = np.zeros((horizon, n))

        self.set_target(target)
        self.fallbacks = 0
        self.reset()

    def _setup_constraints(self) -> None:
        """The constant parts of the general QP (state bounds, slew limit), if any.

        Variables `z = (d (N m), s (N b))`: the torque update and one slack per predicted step and bounded joint
        (b joints with a finite bound), shared by its two sides (a position cannot be below and above at once).
        Rows: `G_kj d + s_kj >= lo_j - xp_kj` (finite lo), `G_kj d - s_kj <= hi_j - xp_kj` (finite hi), and
        `-du_max_i <= (D (U + d))_ki - u_{-1,i} [k = 0] <= du_max_i` (finite du_max); cost
        `constraint_penalty * sum(s) + 0.5 constraint_quadratic * |s|^2` on top of the box QP's.
        """
        cfg, n_dof, m, horizon, n = self.config, self.n_dof, self.n_input, self.horizon, self.n_state
        lo = np.full(n_dof, -np.inf) if cfg.state_lo is None else np.asarray(cfg.state_lo, dtype=float)
        hi = np.full(n_dof, np.inf) if cfg.state_hi is None else np.asarray(cfg.state_hi, dtype=float)
        du = np.full(m, np.inf) if cfg.du_max is None else np.asarray(cfg.du_max, dtype=float)
        for name, vals, want, per in (("state_lo", lo, n_dof, "joint"), ("state_hi", hi, n_dof, "joint"), ("du_max", du, m, "actuator")):
            if vals.shape != (want,):
                raise ConfigError(f"MPCConfig.{name} needs one value per {per} ({want}), got {vals.shape[0]}")
        self.state_lo, self.state_hi, self.du_max = lo, hi, du
        self.constrained = cfg.constrained
        bounded = np.flatnonzero(np.isfinite(lo) | np.isfinite(hi))
        self._has_bounds, self._has_slew = bounded.size > 0, bool(np.isfinite(du).any())
        if not self.constrained:
            return
        nv, ns = horizon * m, horizon * bounded.size
        self._nv, self._ns = nv, ns
        # Row k n + j of the stacked prediction is joint j's position at step k + 1.
        self._pos_rows = (np.arange(horizon)[:, None] * n + bounded[None, :]).reshape(-1)
        lo_rows, hi_rows = np.tile(lo[bounded], horizon), np.tile(hi[bounded], horizon)
        self._low_idx, self._up_idx = np.flatnonzero(np.isfinite(lo_rows)), np.flatnonzero(np.isfinite(hi_rows))
        self._lo_rows, self._hi_rows = lo_rows[self._low_idx], hi_rows[self._up_idx]
        du_v = np.tile(du, horizon)
        self._slew_idx = np.flatnonzero(np.isfinite(du_v))
        self._du_rows = du_v[self._slew_idx]
        r0, r1 = self._low_idx.size, self._low_idx.size + self._up_idx.size
        a = np.zeros((r1 + self._slew_idx.size, nv + ns))
        a[np.arange(r0), nv + self._low_idx] = 1.0
        a[np.arange(r0, r1), nv + self._up_idx] = -1.0
        a[r1:, :nv] = self._diff[self._slew_idx]
        self._a, self._r0, self._r1 = a, r0, r1
        self._h_full = np.zeros((nv + ns, nv + ns))
        self._h_full[nv:, nv:] = cfg.constraint_quadratic * np.eye(ns)
        self._g_slack = np.full(ns, cfg.constraint_penalty)
        self._inf_low, self._inf_up = np.full(r0, np.inf), np.full(r1 - r0, -np.inf)
        self._lb_s, self._ub_s = np.zeros(ns), np.full(ns, np.inf)

    def _general_qp(
        self, h: np.ndarray, g: np.ndarray, u: np.ndarray, u_prev: np.ndarray, xp: np.ndarray, jac: np.ndarray
    ) -> tuple[np.ndarray, int, bool]:
        """The Gauss-Newton step `d (N m,)` under the state bounds and slew limit (`_setup_constraints`), about plan
        `u (N m,)`, prediction `xp (2 N n,)` and Jacobian `jac (2 N n, N m)`; `u_prev (m,)` within the torque box.

        Raises:
            SolveFailed: the QP solver did not reach an optimum (the slacks keep it feasible, so this is numerical).
        """
        nv, r0, r1 = self._nv, self._r0, self._r1
        a = self._a
        gp, xpos = jac[self._pos_rows], xp[self._pos_rows]
        a[:r0, :nv] = gp[self._low_idx]
        a[r0:r1, :nv] = gp[self._up_idx]
        inc = self._diff @ u
        inc[: self.n_input] -= u_prev
        inc = inc[self._slew_idx]
        bl = np.concatenate([self._lo_rows - xpos[self._low_idx], self._inf_up, -self._du_rows - inc])
        bu = np.concatenate([self._inf_low, self._hi_rows - xpos[self._up_idx], self._du_rows - inc])
        hf = self._h_full
        hf[:nv, :nv] = h
        z, its, ok = solve_qp(
            hf, np.concatenate([g, self._g_slack]), np.concatenate([self._lo_v - u, self._lb_s]),
            np.concatenate([self._hi_v - u, self._ub_s]), a, bl, bu,
        )  # fmt: skip
        if not ok:
            raise SolveFailed("the constrained QP did not converge")
        return z[:nv], its, ok

    def _project_slew(self, u: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """Plan `u (N m,)` with every increment clipped into `[-du_max, du_max]` after the box, step by step from
        `u_prev (m,)` (inside the box, so each step's interval meets it): the QP's 1e-9 tolerance removed, the
        applied torques keep the limit to round-off."""
        out = u.reshape(self.horizon, self.n_input).copy()
        prev = u_prev
        for k in range(self.horizon):
            out[k] = np.clip(out[k], np.maximum(self.lo, prev - self.du_max), np.minimum(self.hi, prev + self.du_max))
            prev = out[k]
        return out.reshape(-1)

    def _violation(self, pred: np.ndarray) -> tuple[float, bool]:
        """Largest excess of the predicted positions `pred[1:, :n] ((N, n))` over the state bounds (rad, >= 0) and
        whether any is on or beyond its bound (`ACTIVE_TOL`)."""
        if not self._has_bounds:
            return 0.0, False
        pos = pred[1:, : self.n_dof]
        over = max(0.0, float(np.max(self.state_lo - pos)), float(np.max(pos - self.state_hi)))
        active = bool(np.any(pos <= self.state_lo + ACTIVE_TOL) or np.any(pos >= self.state_hi - ACTIVE_TOL))
        return over, active

    # -- reference --------------------------------------------------------------------------------
    def set_target(self, target: Target) -> None:
        """A new target: reference, and the terminal weight re-solved on the model (milliseconds)."""
        if target.x.shape != (self.n_state,) or target.u.shape != (self.n_input,):
            raise ConfigError(f"target needs a state of {self.n_state} and a torque of {self.n_input} entries")
        cfg = self.config
        self.target = target
        self._xt = np.array(target.x, dtype=float)
        self._xt_v = np.tile(self._xt, self.horizon)
        self._uss_v = np.tile(np.asarray(target.u, dtype=float), self.horizon)
        w = np.tile(np.diag(cfg.q), (self.horizon, 1, 1))
        w[-1] = terminal_weight(self.dynamics, target, cfg.q, cfg.r) if cfg.terminal else np.diag(cfg.q)
        self.stage_weights = w  # (N, n, n)
        nx = self.horizon * self.n_state
        self._w_big = np.zeros((nx, nx))
        for k in range(self.horizon):
            sl = slice(k * self.n_state, (k + 1) * self.n_state)
            self._w_big[sl, sl] = w[k]
        self._b_eff = self._reff @ self._uss_v

    def set_reference(self, x_target: np.ndarray, u_ss: np.ndarray) -> None:
        """Move the reference state `(2n,)` and steady-state torque `(m,)` in place (microseconds; the
        terminal weight is kept). For adaptive use: the adapted model's `u_ss` changes every step."""
        self._xt[:] = x_target
        self._xt_v[:] = np.tile(self._xt, self.horizon)
        self._uss_v[:] = np.tile(u_ss, self.horizon)
        self._b_eff[:] = self._reff @ self._uss_v

    def reset(self, plan: np.ndarray | None = None) -> None:
        """Forget the warm start: the next solve starts from `plan` `(N, m)` (default: u_ss throughout)."""
        self._plan = np.clip(self._uss_v.copy() if plan is None else np.asarray(plan, float).reshape(-1), self._lo_v, self._hi_v)
        self._pred: np.ndarray | None = None

    # -- the hot path -------------------------------------------------------------------------------
    def _rollout(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Predicted states `(2 N n,)` of plan `u` `(N m,)` from `x` `(2n,)` and their Jacobian `(2 N n, N m)`."""
        step = np.where(u > self._mid_v, -self.config.fd_eps, self.config.fd_eps)  # perturb towards the interior
        ub = self._ub_np
        ub[:] = u
        ub[self._rows, self._cols] += step
        n, jac, xp = self.n_state, self._jac, self._xp
        with torch.inference_mode():
            xk = torch.from_numpy(x).expand(1 + self.n_input, n)
            for k, (uk, grow) in enumerate(zip(self._u_views, self._grow, strict=True)):
                out = self.dynamics.step(xk, uk)
                xk = out.index_select(0, grow)
                o = out.numpy()
                xp[k] = o[0]
                cols = o.shape[0] - 1
                jac[k * n : (k + 1) * n, :cols] = ((o[1:] - o[0]) / step[:cols, None]).T
        return xp.reshape(-1).copy(), jac.copy()

    def warm_start(self) -> np.ndarray:
        """The plan the next solve starts from `(N m,)`: the previous one shifted by a step, its last move repeated."""
        m = self.n_input
        warm = np.empty_like(self._plan)
        warm[:-m] = self._plan[m:]
        warm[-m:] = self._plan[-m:]
        return warm

    def solve(self, x: np.ndarray, u_prev: np.ndarray, rolled: tuple[np.ndarray, np.ndarray] | None = None) -> MPCSolution:
        """Optimise from state `x` `(2n,)` given the torque applied last period `u_prev` `(m,)`.

        `rolled`: the first iteration's predicted states `(2 N n,)` and Jacobian `(2 N n, N m)` of the warm start
        (`warm_start()`) from `x`, computed outside (`tnctl.control.mpc_batch`: a batch of episodes' in one model
        call per horizon step); None: rolled out here.

        Never raises on numerical trouble and never returns a non-finite torque, plan or prediction:
        a failure returns the shifted previous plan with `fallback=True` (counted in
        `self.fallbacks`; its cost parts are NaN: no optimised plan to price).
        """
        t0 = time.perf_counter()
        cfg, m, horizon = self.config, self.n_input, self.horizon
        warm = self.warm_start()
        x = np.ascontiguousarray(x, dtype=np.float64)
        u_prev = np.asarray(u_prev, dtype=float)
        b = self._b_eff.copy()
        b[:m] += self._s0 @ u_prev
        # The slew limit starts from a torque inside the box: then the box and the limit always intersect.
        u_prev_box = np.clip(u_prev, self.lo, self.hi) if self.constrained else u_prev
        u = warm
        t_roll = t_qp = 0.0
        qp_its, qp_ok, its = 0, True, 0
        try:
            if not (np.all(np.isfinite(x)) and np.all(np.isfinite(u_prev))):
                raise SolveFailed("non-finite state or previous torque")
            for _ in range(cfg.iterations):
                its += 1
                ta = time.perf_counter()
                xp, jac = rolled if rolled is not None and its == 1 else self._rollout(x, u)
                tb = time.perf_counter()
                err = xp - self._xt_v
                err -= (2.0 * np.pi) * np.floor((err + np.pi) / (2.0 * np.pi)) * self._angle_v
                wj = self._w_big @ jac
                h = jac.T @ wj + self._hu_reg
                g = wj.T @ err + self._hu @ u - b
                if self.constrained:
                    du, k_qp, ok = self._general_qp(h, g, u, u_prev_box, xp, jac)
                else:
                    du, k_qp, ok = solve_box_qp(h, g, self._lo_v - u, self._hi_v - u, cfg.qp_iterations)
                t_roll += tb - ta
                t_qp += time.perf_counter() - tb
                qp_its += k_qp
                qp_ok &= ok
                if not (np.all(np.isfinite(du)) and np.all(np.isfinite(jac)) and np.all(np.isfinite(xp))):
                    raise SolveFailed("non-finite rollout or step")
                u_new = np.clip(u + du, self._lo_v, self._hi_v)
                if self._has_slew:
                    u_new = self._project_slew(u_new, u_prev_box)
                    du = u_new - u
                u = u_new
                lin = jac @ du
                if np.max(np.abs(du)) < cfg.tol:
                    break
            err = (err + lin).reshape(horizon, self.n_state)
            pred = np.vstack([x, (xp + lin).reshape(horizon, self.n_state)])
            quad = np.einsum("ki,kij,kj->k", err, self.stage_weights, err)
            de = u - self._uss_v
            inc = self._diff @ u
            inc[:m] -= u_prev
            cost = {
                "state": float(quad[:-1].sum()),
                "terminal": float(quad[-1]),
                "effort": float(de @ self._reff @ de),
                "increment": float(inc @ self._s_big @ inc),
            }
            cost["total"] = cost["state"] + cost["terminal"] + cost["effort"] + cost["increment"]
            fallback = False
        except (SolveFailed, np.linalg.LinAlgError, RuntimeError, ValueError, FloatingPointError):
            u = np.clip(warm, self._lo_v, self._hi_v)
            if self._has_slew and np.all(np.isfinite(u_prev_box)):
                u = self._project_slew(u, u_prev_box)
            pred = self._shifted_prediction(x)
            cost = dict.fromkeys((*COST_PARTS, "total"), math.nan)
            fallback = True
            self.fallbacks += 1
        self._plan = u
        self._pred = pred
        plan = u.reshape(horizon, m).copy()
        violation, active = self._violation(pred)
        return MPCSolution(
            u=plan[0].copy(), plan=plan, predicted=pred, cost=cost, iterations=its, qp_iterations=qp_its, qp_converged=qp_ok,
            fallback=fallback, rollout_s=t_roll, qp_s=t_qp, total_s=time.perf_counter() - t0, predicted_violation=violation,
            active=active,
        )  # fmt: skip

    def _shifted_prediction(self, x: np.ndarray) -> np.ndarray:
        """The previous prediction shifted by one step (finite), for a failed solve's trace."""
        if self._pred is None or not np.all(np.isfinite(x)):
            base = self._xt if self._pred is None else self._pred[1]
            return np.tile(base, (self.horizon + 1, 1))
        return np.vstack([x, self._pred[2:], self._pred[-1:]])
