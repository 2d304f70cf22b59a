"""The extended Kalman filter on any batched model (filterpy's `ExtendedKalmanFilter`, in torch).

Predict: `x = f(x, u)`, `P = F P F' + Q` with `F` the model's Jacobian at the posterior: the
model's own `step_jacobian` where it has one (the Tustin-Net: forward-mode written out, cheaper
than autograd at batch 1: docs/benchmarks.md), else autograd (one batched forward of `n` copies and one
backward) or, for models that are not differentiable (the MuJoCo step), central differences in
one batched call. Update: the shared exact position update in Joseph's form, as filterpy's
`update`.
"""

from __future__ import annotations

from typing import Any

import torch

from tnctl.estimation.base import FilterBase, StateModel
from tnctl.estimation.config import DTYPE, EstimatorConfig
from tnctl.estimation.disturbance import DisturbedModel
from tnctl.sim.errors import ConfigError


def _differentiable(dynamics: Any, n_state: int, n_u: int) -> bool:
    """Whether `dynamics.step` on `(1, n_state), (1, n_u)` zeros carries a graph back to the state."""
    x = torch.zeros(1, n_state, dtype=DTYPE, requires_grad=True)
    with torch.enable_grad():
        out = dynamics.step(x, torch.zeros(1, n_u, dtype=DTYPE))
    return bool(out.requires_grad)


class EKF(FilterBase):
    """EKF on `dynamics` (`step(x[B,2n], u[B,m]) -> x[B,2n]`); `Q` `(2n, 2n)`, `R` `(n, n)` override the config's noises."""

    kind = "ekf"

    def __init__(
        self, dynamics: StateModel, config: EstimatorConfig | None = None, *, Q: torch.Tensor | None = None, R: torch.Tensor | None = None
    ) -> None:
        config = config or EstimatorConfig()
        super().__init__(config)
        self._init_state_filter(dynamics, Q, R)
        mode = config.jacobian
        has_own = callable(getattr(self.dynamics, "step_jacobian", None))
        if mode == "analytic" and not has_own:
            raise ConfigError(
                f"EstimatorConfig.jacobian 'analytic': the model {type(dynamics).__name__} has no step_jacobian; use 'autograd' or 'fd'"
            )
        if mode == "auto" and has_own:
            mode = "analytic"
        if mode not in ("fd", "analytic"):
            # The disturbance's part of the step is linear and always carries a graph: ask the model itself.
            inner = self.dynamics.model if isinstance(self.dynamics, DisturbedModel) else self.dynamics
            ok = _differentiable(inner, self.n_state, self.n_u)
            if mode == "autograd" and not ok:
                raise ConfigError(
                    f"EstimatorConfig.jacobian 'autograd': the model {type(dynamics).__name__} is not differentiable; use 'fd'"
                )
            mode = "autograd" if ok else "fd"
        self.jacobian_mode = mode
        self._eye = torch.eye(self.n, dtype=DTYPE)

    def jacobian(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """`f(x, u)` `(2n,)` and its Jacobian `df/dx` `(2n, 2n)` at `x` `(2n,)`, `u` `(m,)`."""
        if self.jacobian_mode == "analytic":
            fx, J = self.dynamics.step_jacobian(x[None], u[None])
            return fx[0], J[0]
        return self._jac_autograd(x, u) if self.jacobian_mode == "autograd" else self._jac_fd(x, u)

    def _jac_autograd(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        n = self.n
        keep = self.differentiable and x.requires_grad
        with torch.enable_grad():
            # Row i of the batch only feeds output row i, so backpropagating the identity yields J row by row.
            xb = x.expand(n, n).clone() if keep else x.detach().expand(n, n).clone().requires_grad_(True)
            out = self.dynamics.step(xb, u.expand(n, -1))
            (J,) = torch.autograd.grad(out, xb, grad_outputs=self._eye, create_graph=self.differentiable)
        fx = out[0] if self.differentiable else out[0].detach()
        return fx, J

    def _jac_fd(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        n = self.n
        h = self.config.fd_step * torch.clamp(x.detach().abs(), min=1.0)
        d = torch.diag(h)
        pts = torch.cat([x.unsqueeze(0), x + d, x - d])
        out = self.dynamics.step(pts, u.expand(2 * n + 1, -1))
        J = (out[1 : n + 1] - out[n + 1 :]).mT / (2.0 * h)
        return out[0], J

    def predict(self, x: torch.Tensor, P: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        fx, F = self.jacobian(x, u)
        P = F @ P @ F.mT
        return fx, 0.5 * (P + P.mT) + self.process_noise(x)
