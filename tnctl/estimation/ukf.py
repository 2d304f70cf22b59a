"""The unscented Kalman filter on any batched model (filterpy's `UnscentedKalmanFilter`, in torch).

Predict: sigma points of the posterior, all propagated through the model in one batched call,
the unscented transform with the process noise added after the propagation. Update: the shared
exact update for the position measurement (`tnctl.estimation.update.position_update`), which equals
filterpy's sigma-point update (it redraws points from the prior; for `H = [I 0]` that transform is
exact) to round-off.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from tnctl.estimation.base import FilterBase
from tnctl.estimation.config import EstimatorConfig
from tnctl.estimation.sigma_points import SymmetricSigmaPoints, make_sigma_points
from tnctl.estimation.unscented import make_space, unscented_transform
from tnctl.sim.errors import ConfigError

if TYPE_CHECKING:
    from tnctl.sim.dynamics import Dynamics


class UKF(FilterBase):
    """UKF on `dynamics` (`step(x[B,2n], u[B,m]) -> x[B,2n]`, n = `n_dof` joints, m = `n_u` actuators).

    The 4n + 1 sigma points and their weights are fixed at construction from n; a step propagates
    them in one batched call.

    Args:
        dynamics: the model (TustinNet, AnalyticDynamics, MujocoDynamics, ...).
        config: noises, sigma points, options.
        Q, R: override the config's noise covariances with tensors `(2n, 2n)`, `(n, n)`, e.g. ones that require grad.
        points: override the config's sigma-point strategy (e.g. one with learnable parameters), for the filter's
            dimension (2n, or 3n with the disturbance state, `EstimatorConfig.disturbance_q`).
    """

    kind = "ukf"

    def __init__(
        self,
        dynamics: Dynamics,
        config: EstimatorConfig | None = None,
        *,
        Q: torch.Tensor | None = None,
        R: torch.Tensor | None = None,
        points: SymmetricSigmaPoints | None = None,
    ) -> None:
        config = config or EstimatorConfig()
        super().__init__(config)
        self._init_state_filter(dynamics, Q, R)
        self.points = points if points is not None else make_sigma_points(config, self.n)
        if self.points.n != self.n:
            raise ConfigError(f"ukf: sigma points for {self.points.n} dimensions, the model's state has {self.n}")
        self.mean_fn, self.residual_fn = make_space(config.wrap_angles, self.angular)

    def predict(self, x: torch.Tensor, P: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        sigmas = self.points.sigma_points(x, P)
        propagated = self.dynamics.step(sigmas, u.expand(sigmas.shape[0], -1))
        return unscented_transform(propagated, self.points.Wm, self.points.Wc, self.process_noise(x), self.mean_fn, self.residual_fn)
