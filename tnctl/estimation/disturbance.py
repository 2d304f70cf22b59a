"""The disturbance state: the model's error as a Gauss-Markov velocity increment, estimated beside the state.

A learned model's one-step error is not white noise: it is set by where the mechanism is, and the mechanism
moves little in one period, so the error of one step is nearly that of the last. White process noise (Q,
`q_speed`) can only widen the filter's trust in the model; it cannot remove a bias that every prediction
repeats, and in fast motion that bias is most of the UKF's velocity error (docs/estimation.md). With
`EstimatorConfig.disturbance_q` set, the UKF and the EKF estimate the error itself: their state becomes
`z = [x (2n), d (n)]`, `d` a velocity increment per step (rad/s, or m/s on a slide), with

    v'     = f_v(x, u) + d
    theta' = f_theta(x, u) + dt/2 d        (d enters as the model's own increment: Euler on v, Tustin on theta)
    d'     = rho d + w,   w ~ N(0, diag(q_d + c_d v^2))

`rho` in [0, 1) per joint is the error's correlation from one step to the next (`disturbance_rho`), `q_d` the
innovation's variance at rest (`disturbance_q`) and `c_d v^2` its growth with the speed (`disturbance_q_speed`: the
model's error changes fastest in fast motion); `d` starts at 0 with its stationary variance at rest,
`q_d / (1 - rho^2)`. The measurement is unchanged (the angles), so `d` is seen only through how the angles move:
it is what the filter learns the model gets wrong, now.
"""

from __future__ import annotations

from typing import Any

import torch

from tnctl.sim.errors import ConfigError


class DisturbedModel:
    """A model `step(x[B, 2n], u[B, m])` made a model of `z = [x, d]` `(B, 3n)`: the module docstring's dynamics.

    It keeps the model's `n_dof`, `n_u`, `angular` and `dt` (the filters measure the first n entries and wrap
    them as before); where the model has `step_jacobian`, so does this.

    Args:
        model: the batched model (float64), with a period `dt` in s.
        rho: `(n,)` the disturbance's correlation per step, in [0, 1) (a tensor: learnable in `tune-estimator`).
    """

    def __init__(self, model: Any, rho: torch.Tensor) -> None:
        dt = getattr(model, "dt", None)
        if not isinstance(dt, (int, float)) or not dt > 0:
            raise ConfigError(f"EstimatorConfig.disturbance_q: the model {type(model).__name__} has no period dt, which it needs")
        self.model, self.rho = model, rho
        self.n_dof = int(model.n_dof)
        self.n_u = int(getattr(model, "n_u", self.n_dof))
        self.angular = getattr(model, "angular", None)
        self.dt = float(dt)
        if callable(getattr(model, "step_jacobian", None)):
            self.step_jacobian = self._step_jacobian

    def _split(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        n2 = 2 * self.n_dof
        return z[..., :n2], z[..., n2:]

    def step(self, z: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """`(B, 3n), (B, m) -> (B, 3n)`."""
        x, d = self._split(z)
        fx = self.model.step(x, u)
        n = self.n_dof
        return torch.cat([fx[..., :n] + (0.5 * self.dt) * d, fx[..., n:] + d, self.rho * d], -1)

    def _step_jacobian(self, z: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The step and its Jacobian `(B, 3n), (B, 3n, 3n)`: the model's, bordered by the disturbance's constant part."""
        x, d = self._split(z)
        fx, F = self.model.step_jacobian(x, u)
        n = self.n_dof
        out = torch.cat([fx[..., :n] + (0.5 * self.dt) * d, fx[..., n:] + d, self.rho * d], -1)
        return out, self.bordered(F)

    def bordered(self, F: torch.Tensor) -> torch.Tensor:
        """`(B, 3n, 3n)`: the model's Jacobian `F` `(B, 2n, 2n)` with the disturbance's rows and columns. `rho` keeps
        its graph here, so a tuning that holds `F` constant still differentiates the covariance in `rho`."""
        n, B = self.n_dof, F.shape[0]
        eye = torch.eye(n, dtype=F.dtype)
        G = torch.cat([(0.5 * self.dt) * eye, eye, torch.diag(self.rho)], 0)  # d(z')/d(d): (3n, n)
        top = torch.cat([F, F.new_zeros(B, n, 2 * n)], 1)  # d(z')/d(x): (B, 3n, 2n)
        return torch.cat([top, G.expand(B, 3 * n, n)], 2)


def stationary_variance(q: torch.Tensor, rho: torch.Tensor) -> torch.Tensor:
    """`(n,)` the disturbance's variance in steady state, `q / (1 - rho^2)`: where its estimate starts."""
    return q / (1.0 - rho * rho)
