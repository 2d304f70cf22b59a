"""What every state estimator shares: the config, the protocol, the measurement update, the step loop.

The pendulum state is `x = [theta1, theta2, omega1, omega2]` (float64); only the angles are
measured, so the measurement model is the selector `H = [I 0]` and every filter (UKF, EKF, jUKF)
uses the same exact Kalman update for it (`position_update`). Filters differ only in how they
predict. One step is: predict over the last period with the torque that was applied during it,
then update with the angles measured at its end:

    x_k = est.step(u_{k-1}, y_k)       # the pendulum state (4,); est.x holds the whole estimate

A NaN measurement is not absorbed: the update is skipped (the prediction stands), a
`MeasurementRejected` warning is issued and `skipped` counts it. A step whose result is not finite
(a model that blew up on wild sigma points) is rolled back to the previous estimate with the
covariance inflated by Q; `recovered` counts those.
"""

from __future__ import annotations

import contextlib
import copy
import math
import re
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import torch

from sim.conventions import wrap_angle
from sim.errors import ConfigError

DTYPE = torch.float64
STATE_DIM = 4
MEAS_DIM = 2
KINDS = ("ukf", "ekf", "jukf")
SIGMA_POINTS = ("merwe", "julier")
JACOBIANS = ("auto", "analytic", "autograd", "fd")
#: Tokens of `EstimatorConfig.adapt` (DOF: an index or a joint name; UNIT: a hidden-unit index or range a-b).
ADAPT_FORMS = ("all", "biases", "weights", "bias:DOF", "weight:DOF", "weight:DOF:UNIT")
_ADAPT_TOKEN = re.compile(r"^(all|biases|weights|bias:[A-Za-z0-9_]+|weight:[A-Za-z0-9_]+(:\d+(-\d+)?)?)$")


class MeasurementRejected(RuntimeWarning):
    """A measurement was not finite; the update was skipped."""


def _matrix(name: str, value: Any, n: int) -> tuple[tuple[float, ...], ...]:
    """Validate a covariance given as n variances (diagonal) or an n x n nested sequence; return it full."""
    try:
        rows = [list(r) for r in value] if value and isinstance(value[0], Sequence) else None
        if rows is None:
            flat = [float(v) for v in value]
    except TypeError:
        raise ConfigError(f"EstimatorConfig.{name} must be {n} variances or an {n}x{n} matrix, got {value!r}") from None
    if rows is None:
        if len(flat) != n:
            raise ConfigError(f"EstimatorConfig.{name} must have {n} variances (one per entry), got {len(flat)}")
        if not all(math.isfinite(v) and v > 0 for v in flat):
            raise ConfigError(f"EstimatorConfig.{name} variances must be finite and > 0, got {flat}")
        return tuple(tuple(flat[i] if i == j else 0.0 for j in range(n)) for i in range(n))
    if len(rows) != n or any(len(r) != n for r in rows):
        shape = f"{len(rows)}x{'/'.join(str(len(r)) for r in rows)}"
        raise ConfigError(f"EstimatorConfig.{name} must be a square {n}x{n} matrix, got {shape}")
    m = torch.tensor(rows, dtype=DTYPE)
    if not torch.isfinite(m).all():
        raise ConfigError(f"EstimatorConfig.{name} must be finite")
    if not torch.allclose(m, m.T, rtol=1e-12, atol=1e-15 * float(m.abs().max())):
        raise ConfigError(f"EstimatorConfig.{name} must be symmetric")
    if float(torch.linalg.eigvalsh(m).min()) <= 0:
        raise ConfigError(
            f"EstimatorConfig.{name} must be positive definite (smallest eigenvalue {float(torch.linalg.eigvalsh(m).min()):.3g})"
        )
    return tuple(tuple(float(v) for v in r) for r in rows)


@dataclass(frozen=True)
class EstimatorConfig:
    """Noises, sigma points and options of the UKF, EKF and jUKF (states `[theta1, theta2, omega1, omega2]`).

    Covariances are given as one variance per entry (a diagonal) or as a full symmetric positive
    definite matrix (nested sequence); they are stored full.

    Attributes:
        Q: process noise covariance per step, 4 states (rad^2, rad^2/s^2), added after the prediction.
        R: measurement noise covariance, 2 angles, rad^2 (default: std 0.002 rad).
        P0: initial covariance of the estimate, 4 states.
        sigma_points: "merwe" (scaled, alpha/beta/kappa) or "julier" (kappa only).
        alpha: spread of Merwe's points around the mean, > 0.
        beta: Merwe's prior-knowledge term (2 is optimal for Gaussians).
        kappa: secondary scaling (Merwe) or Julier's kappa; n + kappa must be > 0.
        wrap_angles: wrap angle differences into [-pi, pi) and average angles on the circle.
        jacobian: EKF Jacobian: "analytic" (the model's own `step_jacobian`: the Tustin-Net's, written
            out), "autograd", "fd" (central differences, one batched call) or "auto" (analytic if the
            model has one, else autograd if it is differentiable, else fd).
        fd_step: relative step of the finite-difference Jacobian.
        differentiable: keep the autograd graph through the filter (for learning noises or sigma
            points); off, every step runs under `torch.no_grad` (the fast path).
        psi_Q: jUKF: random-walk variance per step of each adapted head parameter.
        psi_P0: jUKF: initial variance of each adapted head parameter.
        adapt: jUKF: which head parameters to adapt, comma-separated tokens of `ADAPT_FORMS`:
            "all" (default), "biases", "weights", "bias:elbow", "weight:0", "weight:shoulder:0-9".
    """

    Q: Any = (1e-8, 1e-8, 1e-3, 1e-3)
    R: Any = (4e-6, 4e-6)
    P0: Any = (1e-4, 1e-4, 1.0, 1.0)
    sigma_points: str = "merwe"
    alpha: float = 1.0
    beta: float = 2.0
    kappa: float = 0.0
    wrap_angles: bool = True
    jacobian: str = "auto"
    fd_step: float = 1e-6
    differentiable: bool = False
    psi_Q: float = 1e-10
    psi_P0: float = 1e-6
    adapt: str = "all"

    def __post_init__(self) -> None:
        object.__setattr__(self, "Q", _matrix("Q", self.Q, STATE_DIM))
        object.__setattr__(self, "R", _matrix("R", self.R, MEAS_DIM))
        object.__setattr__(self, "P0", _matrix("P0", self.P0, STATE_DIM))
        if self.sigma_points not in SIGMA_POINTS:
            raise ConfigError(f"EstimatorConfig.sigma_points {self.sigma_points!r} is unknown; valid: {', '.join(SIGMA_POINTS)}")
        for name in ("alpha", "beta", "kappa", "fd_step", "psi_Q", "psi_P0"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"EstimatorConfig.{name} must be a finite number, got {v!r}")
        if not self.alpha > 0:
            raise ConfigError(f"EstimatorConfig.alpha must be > 0, got {self.alpha}")
        if not STATE_DIM + self.kappa > 0:
            raise ConfigError(f"EstimatorConfig.kappa must satisfy n + kappa > 0 (n = {STATE_DIM}), got {self.kappa}")
        if self.jacobian not in JACOBIANS:
            raise ConfigError(f"EstimatorConfig.jacobian {self.jacobian!r} is unknown; valid: {', '.join(JACOBIANS)}")
        if not self.fd_step > 0:
            raise ConfigError(f"EstimatorConfig.fd_step must be > 0, got {self.fd_step}")
        if not self.psi_Q >= 0:
            raise ConfigError(f"EstimatorConfig.psi_Q must be >= 0, got {self.psi_Q}")
        if not self.psi_P0 > 0:
            raise ConfigError(f"EstimatorConfig.psi_P0 must be > 0, got {self.psi_P0}")
        tokens = [t.strip() for t in str(self.adapt).split(",")]
        bad = [t for t in tokens if not _ADAPT_TOKEN.match(t)]
        if bad or not tokens:
            what = ", ".join(map(repr, bad)) or repr(self.adapt)
            raise ConfigError(f"EstimatorConfig.adapt: cannot parse {what}; valid forms: {', '.join(ADAPT_FORMS)}")

    def tensor(self, name: str) -> torch.Tensor:
        """`Q`, `R` or `P0` as a float64 tensor."""
        return torch.tensor(getattr(self, name), dtype=DTYPE)


@runtime_checkable
class Estimator(Protocol):
    """A recursive state estimator on a batched model (`step(x[B,4], u[B,2]) -> x[B,4]`).

    Its users (the controllers, `tnctl.estimation.replay`) call `reset` and `step` and read the rest;
    the attributes are read-only here since only the estimator itself assigns them.
    """

    @property
    def n(self) -> int:
        """Estimated state size (4, or 4 + the number of adapted head parameters for the jUKF)."""
        ...

    @property
    def x(self) -> torch.Tensor:
        """`(n,)` posterior mean, float64."""
        ...

    @property
    def P(self) -> torch.Tensor:
        """`(n, n)` posterior covariance."""
        ...

    @property
    def skipped(self) -> int:
        """Measurements rejected (non-finite) so far."""
        ...

    def reset(self, x0: torch.Tensor, P0: torch.Tensor | None = None) -> None:
        """Restart from mean `x0` (`(4,)`, or `(n,)`) and covariance `P0` (`(n, n)`; default from the config)."""
        ...

    def step(self, u_prev: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Predict with the torque `u_prev` `(2,)` applied over the last period, update with angles `y` `(2,)`;
        return the pendulum state `(4,)` (the whole estimate, psi included for the jUKF, is `x`)."""
        ...

    @property
    def state(self) -> torch.Tensor:
        """The pendulum state, the first 4 entries of `x`."""
        ...


@runtime_checkable
class JointEstimator(Estimator, Protocol):
    """An estimator of the state and of a Tustin-Net's head parameters together (the jUKF).

    Adaptive control reads `psi` every step and copies it into the MPC's model
    (`tnctl.control.hooks.PsiToModel`).
    """

    @property
    def psi(self) -> torch.Tensor:
        """The estimated head parameters as a full psi vector `(n_dof (hidden + 1),)`, as `TustinNet.head_parameters`."""
        ...


def position_update(x: torch.Tensor, P: torch.Tensor, y: torch.Tensor, R: torch.Tensor, wrap: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """The Kalman update for a measurement of the first `m` entries of the state (`H = [I 0]`).

    For this linear measurement the unscented transform is exact (S = H P H' + R, Pxz = P H'),
    so the UKF, EKF and jUKF share it. The covariance uses Joseph's form, which stays positive
    semidefinite under round-off, evaluated in O(n^2 m) using H's structure.

    Args:
        x: `(n,)` prior mean.
        P: `(n, n)` prior covariance.
        y: `(m,)` measured angles.
        R: `(m, m)` measurement noise covariance.
        wrap: wrap the innovation into [-pi, pi).
    Returns:
        posterior `(n,)`, `(n, n)`.
    """
    m = y.shape[-1]
    HP = P[:m, :]  # (m, n) = H P
    S = HP[:, :m] + R
    S = 0.5 * (S + S.mT)
    L = cholesky_robust(S)
    KT = torch.cholesky_solve(HP, L)  # (m, n) = K'  (K = P H' S^-1)
    innov = y - x[:m]
    if wrap:
        innov = wrap_angle(innov)
    x = x + innov @ KT
    # Joseph: P - K H P - (K H P)' + K S K' = P + sym(K (S K' - 2 H P)), one rank-2m product, symmetric by construction.
    K = KT.mT
    D = S @ KT - 2.0 * HP
    P = torch.addmm(P, torch.cat([K, D.mT], 1), torch.cat([D, KT], 0), alpha=0.5)
    return x, P


def cholesky_robust(A: torch.Tensor, rel_floor: float = 1e-13) -> torch.Tensor:
    """A square root `L` with `L L' = A` that never fails on "not positive definite".

    Cholesky first; if it fails, the symmetric part's eigenvalues are clipped to
    `rel_floor * max|eigenvalue|` (or the smallest normal float) and Cholesky is retried; if that
    still fails, the eigen square root made triangular by a QR. The result is always lower triangular.

    Args:
        A: `(..., k, k)` symmetric (nearly) positive semidefinite.
    """
    L, info = torch.linalg.cholesky_ex(A)
    if not bool(info.any()):
        return L
    S = 0.5 * (A + A.mT)
    S = torch.where(torch.isfinite(S), S, torch.zeros_like(S))
    evals, evecs = torch.linalg.eigh(S)
    floor = (rel_floor * evals.abs().amax(dim=-1, keepdim=True)).clamp_min(torch.finfo(A.dtype).tiny ** 0.5)
    evals = torch.maximum(evals, floor)
    root = evecs * evals.sqrt().unsqueeze(-2)
    fixed = root @ root.mT
    L, info = torch.linalg.cholesky_ex(0.5 * (fixed + fixed.mT))
    if not bool(info.any()):
        return L
    # root root' = A; with root' = Q R, R' is a lower-triangular root (callers rely on triangularity).
    return torch.linalg.qr(root.mT).R.mT


class FilterBase:
    """The step loop shared by the UKF, EKF and jUKF: conversion, NaN rejection, update, roll-back.

    Subclasses set `n`, `Q` (`(n, n)`), `R`, `_P0` and implement `predict(x, P, u) -> (x, P)` (pure: the
    prediction alone, no state change).
    """

    kind = "filter"
    n: int
    Q: torch.Tensor
    R: torch.Tensor
    _P0: torch.Tensor

    def __init__(self, config: EstimatorConfig) -> None:
        self.config = config
        self.wrap = config.wrap_angles
        self.differentiable = config.differentiable
        self.skipped = 0
        self.recovered = 0

    def _init_state_filter(self, dynamics: Any, Q: torch.Tensor | None, R: torch.Tensor | None) -> None:
        """The 4-state filters' common set-up: checked float64 model, noises (config or given), start."""
        check_dynamics(self.kind, dynamics)
        self.dynamics = float64_model(dynamics)
        self.n = STATE_DIM
        self.Q = self.config.tensor("Q") if Q is None else Q
        self.R = self.config.tensor("R") if R is None else R
        self._P0 = self.config.tensor("P0")
        self.x = torch.zeros(self.n, dtype=DTYPE)
        self.P = self._P0.clone()

    def _grad_mode(self) -> contextlib.AbstractContextManager:
        return contextlib.nullcontext() if self.differentiable else torch.no_grad()

    def _full_x0(self, x0: torch.Tensor) -> torch.Tensor:
        return x0

    def _full_P0(self, P0: torch.Tensor) -> torch.Tensor:
        return P0

    def reset(self, x0: torch.Tensor, P0: torch.Tensor | None = None) -> None:
        x0 = torch.as_tensor(x0, dtype=DTYPE)
        x0 = self._full_x0(x0.reshape(-1))
        if x0.shape != (self.n,) or not bool(torch.isfinite(x0).all()):
            raise ConfigError(f"{self.kind}: initial estimate must be {self.n} finite numbers, got shape {tuple(x0.shape)}")
        P0 = self._P0 if P0 is None else self._full_P0(torch.as_tensor(P0, dtype=DTYPE))
        if P0.shape != (self.n, self.n):
            raise ConfigError(f"{self.kind}: initial covariance must be {self.n}x{self.n}, got {tuple(P0.shape)}")
        self.x, self.P = x0.clone(), 0.5 * (P0 + P0.mT)
        self.skipped = 0
        self.recovered = 0

    @property
    def state(self) -> torch.Tensor:
        return self.x[:STATE_DIM]

    def predict(self, x: torch.Tensor, P: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The prior `(n,), (n, n)` one period after the posterior `x`, `P` under torque `u` `(2,)` (no state change)."""
        raise NotImplementedError

    def step(self, u_prev: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        u = torch.as_tensor(u_prev, dtype=DTYPE).reshape(-1)
        y = torch.as_tensor(y, dtype=DTYPE).reshape(-1)
        if u.shape != (MEAS_DIM,) or y.shape != (MEAS_DIM,):
            raise ValueError(f"{self.kind}.step needs a torque (2,) and angles (2,), got {tuple(u.shape)} and {tuple(y.shape)}")
        with self._grad_mode():
            x, P = self.predict(self.x, self.P, u)
            if bool(torch.isfinite(y).all()):
                x, P = position_update(x, P, y, self.R, self.wrap)
            else:
                self.skipped += 1
                # A constant message: Python then shows it once per call site, the count is in `skipped`.
                warnings.warn(f"{self.kind}: non-finite measurement rejected; prediction kept", MeasurementRejected, stacklevel=2)
            if not bool(torch.isfinite(x.sum() + P.diagonal().sum())):
                self.recovered += 1
                warnings.warn(f"{self.kind}: non-finite estimate; rolled back to the previous one", RuntimeWarning, stacklevel=2)
                x, P = self.x, self.P + self.Q
            self.x, self.P = x, P
        return self.x if self.n == STATE_DIM else self.x[:STATE_DIM]  # no slice op for the 4-state filters


def float64_model(dynamics: Any) -> Any:
    """`dynamics` itself, or a float64 copy of it if it is a torch module with other parameter dtypes."""
    if isinstance(dynamics, torch.nn.Module) and any(p.dtype != DTYPE for p in dynamics.parameters()):
        return copy.deepcopy(dynamics).to(DTYPE)
    return dynamics


def check_dynamics(kind: str, dynamics: Any) -> None:
    """One clear line if `dynamics` lacks the batched step interface or has the wrong state size."""
    if not callable(getattr(dynamics, "step", None)):
        raise ConfigError(f"{kind}: the model {type(dynamics).__name__} has no batched step(x[B,4], u[B,2])")
    n_dof = getattr(dynamics, "n_dof", MEAS_DIM)
    if n_dof != MEAS_DIM:
        raise ConfigError(f"{kind}: the model has {n_dof} degrees of freedom; the estimators are for the double pendulum ({MEAS_DIM})")
