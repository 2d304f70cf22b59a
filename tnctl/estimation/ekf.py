"""The extended Kalman filter on any batched model (filterpy's `ExtendedKalmanFilter`, in torch).

Predict: `x = f(x, u)`, `P = F P F' + Q` with `F` the model's Jacobian at the posterior: the
model's own `step_jacobian` where it has one (the Tustin-Net: forward-mode written out, cheaper
than autograd at batch 1: docs/benchmarks.md), else autograd (one batched forward of `n` copies and one
backward) or, for models that are not differentiable (the MuJoCo step), central differences in
one batched call. Update: the shared exact position update in Joseph's form, as filterpy's
`update`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from tnctl.estimation.base import FilterBase
from tnctl.estimation.config import EstimatorConfig
from tnctl.estimation.disturbance import DisturbedModel
from tnctl.sim.jacobian import jacobian_method, step_jacobian

if TYPE_CHECKING:
    from tnctl.sim.dynamics import Dynamics


class EKF(FilterBase):
    """EKF on `dynamics` (`step(x[B,2n], u[B,m]) -> x[B,2n]`); `Q` `(2n, 2n)`, `R` `(n, n)` override the config's noises."""

    kind = "ekf"

    def __init__(
        self, dynamics: Dynamics, config: EstimatorConfig | None = None, *, Q: torch.Tensor | None = None, R: torch.Tensor | None = None
    ) -> None:
        config = config or EstimatorConfig()
        super().__init__(config)
        self._init_state_filter(dynamics, Q, R)
        # The disturbance's part of the step is linear and always carries a graph: its inner model decides.
        inner = self.dynamics.model if isinstance(self.dynamics, DisturbedModel) else self.dynamics
        name = type(dynamics).__name__
        self.jacobian_mode = jacobian_method(self.dynamics, config.jacobian, self.n_state, self.n_u, graph_of=inner, name=name)

    def jacobian(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """`f(x, u)` `(2n,)` and its Jacobian `df/dx` `(2n, 2n)` at `x` `(2n,)`, `u` `(m,)` (`tnctl.sim.jacobian`)."""
        fx, J = step_jacobian(
            self.dynamics, x[None], u[None], self.jacobian_mode, fd_step=self.config.fd_step, create_graph=self.differentiable
        )
        return fx[0], J[0]

    def predict(self, x: torch.Tensor, P: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        fx, F = self.jacobian(x, u)
        P = F @ P @ F.mT
        return fx, 0.5 * (P + P.mT) + self.process_noise(x)
