"""What `tnctl tune-estimator` differentiates through: the learnable noises and sigma points (`Parameters`, each
kept valid by its parametrisation) and the filter over a batch of windows that reads them (`BatchedFilter`: the
UKF's or EKF's prediction, the shared Kalman update). The tuning loop, the windows and the loss are
`tnctl.learning.tune_estimator`.
"""

from __future__ import annotations

import math
from typing import Any

import torch

from tnctl.estimation.base import float64_model, position_mask
from tnctl.estimation.config import DTYPE, EstimatorConfig
from tnctl.estimation.config_file import VALUES_OF
from tnctl.estimation.disturbance import DisturbedModel, stationary_variance
from tnctl.estimation.sigma_points import MerweScaledSigmaPoints
from tnctl.estimation.unscented import make_space, unscented_transform
from tnctl.estimation.update import position_update, speed_noise
from tnctl.sim.jacobian import autograd_jacobian

#: Where a learned `q_speed` starts when the base config has none, per (rad/s)^2: 1e-3 (rad/s)^2 at 10 rad/s.
Q_SPEED_START = 1e-5
#: Where a learned disturbance state starts when the base config has none: innovation variance per step,
#: (rad/s)^2 (a std of 3e-4 rad/s per step), correlation per step (forgotten over 20 steps, 0.2 s), and the
#: speed-scaled part of the variance per (rad/s)^2 (at 3 rad/s it is 90x the variance at rest).
DISTURBANCE_START = (1e-7, 0.95, 1e-6)
#: The largest learnable correlation per step (a memory of 10^4 steps): `rho = RHO_MAX sigmoid(r)` stays below 1 in float64.
RHO_MAX = 0.9999


# -- the parameters -----------------------------------------------------------------------------------
def _log_cholesky(C: torch.Tensor) -> torch.Tensor:
    """The raw parameter of an SPD matrix `C = L L'`, `L = diag(exp(d)) (I + N)`, N strictly lower triangular:
    `d` on the diagonal and `N` below it, in one square. Scale-free: `N` is relative to its row's scale (an
    absolute off-diagonal entry of L would be a step of the same size for a variance of 1e-8 as for 1)."""
    L = torch.linalg.cholesky(C)
    dL = torch.diagonal(L)
    return torch.tril(L / dL[:, None], -1) + torch.diag(torch.log(dL))


def _from_log_cholesky(raw: torch.Tensor) -> torch.Tensor:
    eye = torch.eye(raw.shape[-1], dtype=raw.dtype)
    L = torch.exp(torch.diagonal(raw))[:, None] * (eye + torch.tril(raw, -1))
    C = L @ L.mT
    return 0.5 * (C + C.mT)


class Parameters(torch.nn.Module):
    """The learnable set and the fixed rest, as the filter reads them.

    Args:
        base: the config whose values start the learned ones and fix the others.
        n_dof: joints n (state 2n).
        learn: items of `LEARNABLE`.
        diagonal: learn the covariances' diagonals only (log-variances; the base's off-diagonal entries dropped).
    """

    def __init__(self, base: EstimatorConfig, n_dof: int, learn: tuple[str, ...], diagonal: bool = False) -> None:
        super().__init__()
        self.n_dof, self.n, self.learn = n_dof, 2 * n_dof, tuple(learn)
        self.base = base
        self.raw = torch.nn.ParameterDict()
        for name in ("Q", "R", "P0"):
            C = base.tensor(name, n_dof)
            if name.lower() in learn:
                self.raw[name] = torch.nn.Parameter(torch.log(torch.diagonal(C)) if diagonal else _log_cholesky(C))
            else:
                self.register_buffer(f"fixed_{name}", C)
        speed = base.speed_tensor(n_dof)
        if "q_speed" in learn:
            start = torch.full((n_dof,), Q_SPEED_START, dtype=DTYPE) if speed is None else speed.clamp_min(Q_SPEED_START)
            self.raw["q_speed"] = torch.nn.Parameter(torch.log(start))
        else:
            self.register_buffer("fixed_q_speed", speed)
        dist = base.disturbance_tensors(n_dof)
        if "disturbance" in learn:
            full = lambda v: torch.full((n_dof,), v, dtype=DTYPE)  # noqa: E731
            q0, rho0, c0 = dist if dist is not None else (full(DISTURBANCE_START[0]), full(DISTURBANCE_START[1]), None)
            rho0 = rho0.clamp(1e-3 * RHO_MAX, (1 - 1e-3) * RHO_MAX)
            self.raw["disturbance_q"] = torch.nn.Parameter(torch.log(q0.clamp_min(1e-12)))
            self.raw["disturbance_rho"] = torch.nn.Parameter(torch.log(rho0 / (RHO_MAX - rho0)))
            c0 = full(DISTURBANCE_START[2]) if c0 is None else c0.clamp_min(1e-12)
            self.raw["disturbance_q_speed"] = torch.nn.Parameter(torch.log(c0))
        else:
            for i, name in enumerate(("fixed_dist_q", "fixed_dist_rho", "fixed_dist_speed")):
                self.register_buffer(name, None if dist is None else dist[i])
        if "sigma" in learn:
            self.raw["alpha"] = torch.nn.Parameter(torch.tensor(math.log(base.alpha), dtype=DTYPE))
            self.raw["beta"] = torch.nn.Parameter(torch.tensor(float(base.beta), dtype=DTYPE))
            self.raw["kappa"] = torch.nn.Parameter(torch.tensor(math.log(self.n + base.kappa), dtype=DTYPE))

    def cov(self, name: str) -> torch.Tensor:
        """`Q` `(2n, 2n)`, `R` `(n, n)` or `P0` `(2n, 2n)`."""
        if name not in self.raw:
            return getattr(self, f"fixed_{name}")
        raw = self.raw[name]
        return torch.diag(raw.exp()) if raw.dim() == 1 else _from_log_cholesky(raw)

    def q_speed(self) -> torch.Tensor | None:
        """`(n,)` the speed-scaled process noise per joint (`EstimatorConfig.q_speed`), None if none."""
        if "q_speed" in self.raw:
            return self.raw["q_speed"].exp()
        fixed = getattr(self, "fixed_q_speed", None)
        return fixed if isinstance(fixed, torch.Tensor) else None

    def disturbance(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None] | None:
        """`(disturbance_q, disturbance_rho, disturbance_q_speed or None)` `(n,)` each, or None without a disturbance state."""
        if "disturbance_q" in self.raw:
            raw = self.raw
            return raw["disturbance_q"].exp(), RHO_MAX * torch.sigmoid(raw["disturbance_rho"]), raw["disturbance_q_speed"].exp()
        q, rho, c = (getattr(self, name, None) for name in ("fixed_dist_q", "fixed_dist_rho", "fixed_dist_speed"))
        if not (isinstance(q, torch.Tensor) and isinstance(rho, torch.Tensor)):
            return None
        return q, rho, c if isinstance(c, torch.Tensor) else None

    def sigma(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if "alpha" in self.raw:
            return self.raw["alpha"].exp(), self.raw["beta"], self.raw["kappa"].exp() - self.n
        t = lambda v: torch.tensor(float(v), dtype=DTYPE)  # noqa: E731
        return t(self.base.alpha), t(self.base.beta), t(self.base.kappa)

    def values(self) -> dict[str, Any]:
        """The learned values as the estimator-config file holds them (plain floats and nested lists)."""
        out: dict[str, Any] = {}
        with torch.no_grad():
            for item in self.learn:
                if item == "sigma":
                    a, b, k = self.sigma()
                    out |= {"alpha": float(a), "beta": float(b), "kappa": float(k)}
                elif item == "q_speed":
                    out["q_speed"] = self.raw["q_speed"].exp().tolist()
                elif item == "disturbance":
                    q, rho, c = self.disturbance() or (None, None, None)
                    assert q is not None and rho is not None and c is not None
                    out |= {"disturbance_q": q.tolist(), "disturbance_rho": rho.tolist(), "disturbance_q_speed": c.tolist()}
                else:
                    (name,) = VALUES_OF[item]
                    out[name] = self.cov(name).tolist()
        return out

    def config(self) -> EstimatorConfig:
        """The base config with the learned values."""
        import dataclasses

        v: dict[str, Any] = {
            k: (tuple(tuple(r) if isinstance(r, list) else r for r in x) if isinstance(x, list) else x) for k, x in self.values().items()
        }
        return dataclasses.replace(self.base, **v)


# -- the batched filter ---------------------------------------------------------------------------------
class BatchedFilter:
    """The UKF or EKF of `tnctl.estimation` over a batch of B independent windows at once, differentiable.

    Each window's filter is the same as `UKF`/`EKF` (same sigma points, unscented transform, exact position
    update in Joseph's form: `tests/test_tune_estimator.py` checks it against them); the batch runs every
    window's sigma points through the model in one call per step.

    Args:
        kind: "ukf" (and "jukf": its state part) or "ekf".
        model: batched `step(x[B,2n], u[B,m])` (and `step_jacobian` for the ekf, else autograd).
        wrap: wrap angle residuals (`EstimatorConfig.wrap_angles`).
    """

    def __init__(self, kind: str, model: Any, wrap: bool = True) -> None:
        self.kind = "ekf" if kind == "ekf" else "ukf"
        self.model = float64_model(model)
        self.n_dof = int(model.n_dof)
        self.n = 2 * self.n_dof
        angular = position_mask(model)
        self.wrap_mask = None if all(angular) else angular
        self.wrap = wrap
        self.mean_fn, self.residual_fn = make_space(wrap, angular)

    def run(self, params: Parameters, u: torch.Tensor, y: torch.Tensor, x0: torch.Tensor) -> torch.Tensor:
        """Posterior means after each step: `u` `(B, T, m)`, `y` `(B, T + 1, n)` (y[:, 0] unused), `x0` `(B, 2n)` -> `(B, T, 2n)`."""
        B, T, _ = u.shape
        Q, R, P0, speed = params.cov("Q"), params.cov("R"), params.cov("P0"), params.q_speed()
        model, N, c_dist = self.model, self.n, None
        dist = params.disturbance()
        if dist is not None:  # z = [x, d] (tnctl.estimation.disturbance), as the UKF and EKF build it
            q, rho, c_dist = dist
            model, N = DisturbedModel(self.model, rho), self.n + self.n_dof
            Q = torch.block_diag(Q, torch.diag(q))
            P0 = torch.block_diag(P0, torch.diag(stationary_variance(q, rho)))
            x0 = torch.cat([x0, x0.new_zeros(B, self.n_dof)], -1)
        points = MerweScaledSigmaPoints(N, *params.sigma()) if self.kind == "ukf" else None
        x, P = x0, P0.expand(B, N, N)
        out = []
        for k in range(T):
            Qk = Q if speed is None and c_dist is None else Q + speed_noise(speed, x, self.n_dof, N, c_dist)  # (B, N, N)
            x, P = self._predict(model, x, P, u[:, k], Qk, points)
            x, P = self._update(x, P, y[:, k + 1], R)
            out.append(x[:, : self.n])
        return torch.stack(out, 1)

    def _predict(
        self, model: Any, x: torch.Tensor, P: torch.Tensor, u: torch.Tensor, Q: torch.Tensor, points: MerweScaledSigmaPoints | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        B, n = x.shape
        if points is not None:
            sig = points.sigma_points(x, P)  # (B, S, n)
            S = sig.shape[1]
            prop = model.step(sig.reshape(B * S, n), u.repeat_interleave(S, 0)).reshape(B, S, n)
            return unscented_transform(prop, points.Wm, points.Wc, Q, self.mean_fn, self.residual_fn)
        # The Jacobian enters the backward pass as a constant: its own change with the estimate (second
        # derivatives of the model) is left out, which costs the gradient little (the estimate moves F by
        # the model's curvature times the estimate's change) and the run a lot (a backward pass through
        # the Jacobian's computation every step is what made the EKF's tuning 50x slower).
        inner = model.model if isinstance(model, DisturbedModel) else model
        xi = x[:, : self.n].detach()
        with torch.no_grad():
            if callable(getattr(inner, "step_jacobian", None)):
                _, F = inner.step_jacobian(xi, u)
            else:
                _, F = autograd_jacobian(inner.step, xi, u)
        if isinstance(model, DisturbedModel):
            F = model.bordered(F)  # the disturbance's rows carry rho's graph: a first-order dependence, kept
        fx = model.step(x, u)
        P = F @ P @ F.mT
        return fx, 0.5 * (P + P.mT) + Q

    def _update(self, x: torch.Tensor, P: torch.Tensor, y: torch.Tensor, R: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The filters' one update (`tnctl.estimation.update.position_update`) on the batch: `(B, n), (B, n, n), (B, m)`."""
        return position_update(x, P, y, R, self.wrap, self.wrap_mask)
