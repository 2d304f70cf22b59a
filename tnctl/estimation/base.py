"""What every state estimator shares: the protocols and the step loop (the config is `tnctl.estimation.config`, the
measurement update `tnctl.estimation.update`).

A model with n joints and m <= n actuators (`n_dof`, `n_u` of `tnctl.sim.dynamics.Dynamics`; the double
pendulum has n = m = 2) has the state `x = [theta_1..theta_n, omega_1..omega_n]` (2n, float64),
the torque `u` (m,) and the measurement `y` (n,): only the angles are measured, so the measurement
model is the selector `H = [I 0]` and every filter (UKF, EKF, jUKF) uses the same exact Kalman
update for it (`position_update`). Filters differ only in how they predict. One step is: predict
over the last period with the torque that was applied during it, then update with the angles
measured at its end:

    x_k = est.step(u_{k-1}, y_k)       # the mechanism's state (2n,); est.x holds the whole estimate

Sizes come from the model when a filter is built: the config's covariances are "per entry,
defaulting by size" (`EstimatorConfig`), checked against the model's n there.

A NaN measurement is not absorbed: the update is skipped (the prediction stands), a
`MeasurementRejected` warning is issued and `skipped` counts it. A step whose result is not finite
(a model that blew up on wild sigma points) is rolled back to the previous estimate with the
covariance inflated by Q; `recovered` counts those.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import operator
import warnings
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import torch

from tnctl.estimation.config import DTYPE, STATE_PER_JOINT, EstimatorConfig
from tnctl.estimation.disturbance import DisturbedModel, stationary_variance
from tnctl.estimation.update import position_update
from tnctl.sim.errors import ConfigError

if TYPE_CHECKING:
    pass


class MeasurementRejected(RuntimeWarning):
    """A measurement was not finite; the update was skipped."""


def position_mask(dynamics: Any) -> tuple[bool, ...]:
    """Per joint, whether the model's position is an angle (wraps) or a slide's length (does not).

    A model says so with `angular` (`TustinNet`, `MujocoDynamics`, `RigidBodyModel`'s dynamics: the mechanism's
    `Mechanism.angular`); one without it has hinges only, as every model had before slides were in scope.
    """
    mask = getattr(dynamics, "angular", None)
    n = int(dynamics.n_dof)
    if mask is None:
        return (True,) * n
    mask = tuple(bool(a) for a in mask)
    if len(mask) != n:
        raise ConfigError(f"the model's angular mask has {len(mask)} entries for its {n} joints")
    return mask


def input_dim(dynamics: Any) -> int:
    """The model's number of actuators m (its torque is `(B, m)`).

    The estimators take any `tnctl.sim.dynamics.Dynamics` (the one model protocol), and of it read only `n_dof`,
    `step` and this: a model without `n_u` (nor `dt`, which no filter reads) actuates every joint, m = n. The filters
    call it once, when they are built.
    """
    return getattr(dynamics, "n_u", dynamics.n_dof)


@runtime_checkable
class Estimator(Protocol):
    """A recursive state estimator on a batched model (`step(x[B,2n], u[B,m]) -> x[B,2n]`, n joints, m actuators).

    Its users (the controllers, `tnctl.estimation.replay`) call `reset` and `step` and read the rest;
    the attributes are read-only here since only the estimator itself assigns them.
    """

    @property
    def n(self) -> int:
        """Estimated state size (2n, or 2n + the number of adapted head parameters for the jUKF)."""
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
        """Restart from mean `x0` (`(2n_dof,)`, or `(n,)`) and covariance `P0` (`(n, n)`; default from the config)."""
        ...

    def step(self, u_prev: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Predict with the torque `u_prev` `(m,)` applied over the last period, update with angles `y` `(n_dof,)`;
        return the mechanism's state `(2 n_dof,)` (the whole estimate, psi included for the jUKF, is `x`)."""
        ...

    @property
    def state(self) -> torch.Tensor:
        """The mechanism's state, the first 2 n_dof entries of `x`."""
        ...


@runtime_checkable
class AdaptiveEstimator(Estimator, Protocol):
    """An estimator of the state and of a Tustin-Net's head parameters together (the jUKF).

    Adaptive control reads `psi` every step and copies it into the MPC's model
    (`tnctl.control.hooks.PsiToModel`).
    """

    @property
    def psi(self) -> torch.Tensor:
        """The estimated head parameters as a full psi vector `(n_dof (hidden + 1),)`, as `TustinNet.head_parameters`."""
        ...


class FilterBase:
    """The step loop shared by the UKF, EKF and jUKF: conversion, NaN rejection, update, roll-back.

    Subclasses call `_set_sizes` (or `_init_state_filter`), set `n`, `Q` (`(n, n)`), `R`, `_P0` and
    implement `predict(x, P, u) -> (x, P)` (pure: the prediction alone, no state change).

    Attributes:
        n_dof: the model's joints n (measured angles).
        n_u: its actuators m (torque entries).
        n_state: the mechanism's state size 2n (the first entries of `x`).
    """

    kind = "filter"
    n: int
    n_dof: int
    n_u: int
    n_state: int
    Q: torch.Tensor
    R: torch.Tensor
    _P0: torch.Tensor
    _q_speed: torch.Tensor | None = None

    def __init__(self, config: EstimatorConfig) -> None:
        self.config = config
        self.wrap = config.wrap_angles
        self.differentiable = config.differentiable
        self.skipped = 0
        self.recovered = 0

    def _set_sizes(self, n_dof: int, n_u: int, n: int) -> None:
        """Every size `step` checks against, fixed once here so the step itself reads plain attributes."""
        self.n_dof, self.n_u, self.n_state, self.n = n_dof, n_u, STATE_PER_JOINT * n_dof, n
        self._u_shape, self._y_shape = (n_u,), (n_dof,)
        self._whole = n == self.n_state  # the plain filters return `x` itself: no slice op per step

    def _set_angular(self, model: Any) -> None:
        """Which measured positions wrap (`position_mask`): `angular` per joint, `_wrap_mask` None when all do."""
        self.angular = position_mask(model)
        self._wrap_mask = None if all(self.angular) else self.angular

    def _init_state_filter(self, dynamics: Any, Q: torch.Tensor | None, R: torch.Tensor | None) -> None:
        """The state filters' common set-up: checked float64 model, sizes, noises (config or given), start."""
        n_dof, n_u = check_dynamics(self.kind, dynamics)
        self.dynamics = float64_model(dynamics)
        self._set_sizes(n_dof, n_u, STATE_PER_JOINT * n_dof)
        self._set_angular(dynamics)
        self.Q = self.config.tensor("Q", n_dof) if Q is None else Q
        self.R = self.config.tensor("R", n_dof) if R is None else R
        for name, given, size in (("Q", self.Q, self.n), ("R", self.R, n_dof)):
            if tuple(given.shape) != (size, size):
                raise ConfigError(f"{self.kind}: {name} must be {size}x{size} for the model's {n_dof} joints, got {tuple(given.shape)}")
        self._P0 = self.config.tensor("P0", n_dof)
        self._q_speed = self._speed_noise()
        dist = self.config.disturbance_tensors(n_dof)
        if dist is not None:  # z = [x, d]: tnctl.estimation.disturbance
            q, rho, _ = dist
            self.dynamics = DisturbedModel(self.dynamics, rho)
            self._set_sizes(n_dof, n_u, (STATE_PER_JOINT + 1) * n_dof)
            self.Q = torch.block_diag(self.Q, torch.diag(q))
            self._P0 = torch.block_diag(self._P0, torch.diag(stationary_variance(q, rho)))
        self.x = torch.zeros(self.n, dtype=DTYPE)
        self.P = self._P0.clone()

    def _speed_noise(self) -> torch.Tensor | None:
        """`_q_speed` of the config: `q_speed` per velocity, then `disturbance_q_speed` per disturbance entry if set."""
        n_dof = self.n_dof
        c = self.config.speed_tensor(n_dof)
        dist = self.config.disturbance_tensors(n_dof)
        if dist is not None and dist[2] is not None:
            c = torch.cat([torch.zeros(n_dof, dtype=DTYPE) if c is None else c, dist[2]])
        return c

    def set_q_speed(self, q_speed: Any) -> None:
        """Use `q_speed` (as `EstimatorConfig.q_speed`: one number or one per joint) from the next step on: a swing-up
        raises it for the fast motion and drops it again for the balance, where it only adds noise to the velocities."""
        self.config = dataclasses.replace(self.config, q_speed=q_speed)
        self._q_speed = self._speed_noise()

    def process_noise(self, x: torch.Tensor) -> torch.Tensor:
        """The process noise of the step from the posterior `x` `(n,)` (or a batch `(..., n)`: one each): `Q`, plus the
        speed-scaled parts where they are set
        (`q_speed` on the velocities, `disturbance_q_speed` on the disturbance: `_q_speed` holds both, in the state's order)."""
        if self._q_speed is None:
            return self.Q
        n = self.n_dof
        k = self._q_speed.shape[0]  # n, or 2n with a disturbance's speed-scaled part (entries 2n..3n)
        lead = x.shape[:-1]  # () for one posterior; a batch of them gets a batch of noises
        vr = x[..., n : 2 * n].repeat(*(1,) * len(lead), k // n)
        Q = self.Q.expand(*lead, -1, -1).clone()  # a few operations on the control step: no (n, n) diagonal is built
        Q.diagonal(dim1=-2, dim2=-1)[..., n : n + k] += self._q_speed * vr * vr  # (c v) v, as it always was: the same bits
        return Q

    def _grad_mode(self) -> contextlib.AbstractContextManager:
        return contextlib.nullcontext() if self.differentiable else torch.no_grad()

    def _full_x0(self, x0: torch.Tensor) -> torch.Tensor:
        """A start of the mechanism's state `(2n,)` completed with the further entries' own (the disturbance: 0)."""
        if self.n > self.n_state and x0.shape == (self.n_state,):
            return torch.cat([x0, x0.new_zeros(self.n - self.n_state)])
        return x0

    def _full_P0(self, P0: torch.Tensor) -> torch.Tensor:
        """A covariance of the mechanism's state `(2n, 2n)` completed with the config's for the further entries."""
        k = self.n_state
        if self.n > k and P0.shape == (k, k):
            return torch.block_diag(P0, self._P0[k:, k:])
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
        return self.x[: self.n_state]

    def predict(self, x: torch.Tensor, P: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The prior `(n,), (n, n)` one period after the posterior `x`, `P` under torque `u` `(m,)` (no state change)."""
        raise NotImplementedError

    def step(self, u_prev: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        u = torch.as_tensor(u_prev, dtype=DTYPE).reshape(-1)
        y = torch.as_tensor(y, dtype=DTYPE).reshape(-1)
        if u.shape != self._u_shape or y.shape != self._y_shape:
            raise ValueError(
                f"{self.kind}.step needs a torque {self._u_shape} and angles {self._y_shape}, got {tuple(u.shape)} and {tuple(y.shape)}"
            )
        with self._grad_mode():
            x, P = self.predict(self.x, self.P, u)
            measured = bool(torch.isfinite(y).all())
            if measured:
                x, P = position_update(x, P, y, self.R, self.wrap, self._wrap_mask)
            self.accept(x, P, measured, bool(torch.isfinite(x.sum() + P.diagonal().sum())))
        return self.x if self._whole else self.x[: self.n_state]

    def accept(self, x: torch.Tensor, P: torch.Tensor, measured: bool, finite: bool) -> None:
        """Take the step's posterior `(n,), (n, n)`: `measured` False counts a rejected measurement (the prediction
        stood), `finite` False rolls back to the previous estimate with the covariance inflated by Q. The end of
        `step`, and of a batch of filters stepped together (`tnctl.estimation.batch`)."""
        if not measured:
            self.skipped += 1
            # A constant message: Python then shows it once per call site, the count is in `skipped`.
            warnings.warn(f"{self.kind}: non-finite measurement rejected; prediction kept", MeasurementRejected, stacklevel=3)
        if not finite:
            self.recovered += 1
            warnings.warn(f"{self.kind}: non-finite estimate; rolled back to the previous one", RuntimeWarning, stacklevel=3)
            x, P = self.x, self.P + self.Q
        self.x, self.P = x, P


def float64_model(dynamics: Any) -> Any:
    """`dynamics` itself, or a float64 copy of it if it is a torch module with other parameter dtypes."""
    if isinstance(dynamics, torch.nn.Module) and any(p.dtype != DTYPE for p in dynamics.parameters()):
        return copy.deepcopy(dynamics).to(DTYPE)
    return dynamics


def check_dynamics(kind: str, dynamics: Any) -> tuple[int, int]:
    """The model's joints n and actuators m; one clear line if it lacks the batched step interface or its sizes.

    Raises:
        ConfigError: no `step`, no integer `n_dof >= 1`, or not `1 <= n_u <= n_dof`.
    """
    name = type(dynamics).__name__
    if not callable(getattr(dynamics, "step", None)):
        raise ConfigError(f"{kind}: the model {name} has no batched step(x[B,2n], u[B,m])")
    try:
        n_dof = operator.index(dynamics.n_dof)
        n_u = operator.index(input_dim(dynamics))
    except (AttributeError, TypeError):
        raise ConfigError(f"{kind}: the model {name} needs integer n_dof (joints) and n_u (actuators; default n_dof)") from None
    if n_dof < 1 or not 1 <= n_u <= n_dof:
        raise ConfigError(f"{kind}: the model {name} has {n_dof} joints and {n_u} actuators; it needs n_dof >= 1 and 1 <= n_u <= n_dof")
    return n_dof, n_u
