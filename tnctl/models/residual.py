"""The residual model: the identified rigid-body model plus a Tustin-Net that learns what it misses.

`tnctl train --structure residual` identifies the rigid-body model first (`tnctl.learning.identify`), then trains
a Tustin-Net whose velocity increment is added to the rigid-body model's (docs/learning.md, "Structured models"):

    omega(k+1) = omega(k) + [rigid(x(k), u(k)) + f(sin theta, cos theta, omega, u)] * omega_scale
    theta(k+1) = theta(k) + Ts (omega(k+1) + omega(k)) / 2

`rigid(x, u)` is the identified model's normalised velocity increment over one period (its own step, fixed), `f`
the net, trained with the paper's loss on what the rigid-body model leaves (unmodelled friction, actuator
effects, the parameters the data could not separate). It is a `TustinNet` in everything else: the head is still
linear in its parameters and the integration affine in the increment, so the adaptive UKF adapts its head exactly as
a Tustin-Net's (it adds `prior_increment` to the head's output), and every estimator, the MPC and the commands
take it as they take a Tustin-Net.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from tnctl.models.rigid import RigidConfig, RigidModel
from tnctl.models.tustin import TustinConfig, TustinNet, config_dict, known_fields
from tnctl.sim.errors import ConfigError

#: Central-difference step of the rigid-body part's Jacobian (relative to 1 + |x|): the EKF's `F`.
FD_STEP = 1e-6


@dataclass(frozen=True)
class ResidualConfig(TustinConfig):
    """A Tustin-Net's config and the rigid-body model's structure it corrects (`RigidConfig.to_dict`)."""

    prior: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.prior:
            raise ConfigError("ResidualConfig.prior: the residual model needs its rigid-body model's structure")
        rigid = RigidConfig.from_dict(self.prior)
        if (rigid.n_dof, rigid.n_u) != (self.n_dof, self.n_u) or abs(rigid.dt - self.dt) > 1e-12:
            raise ConfigError(
                f"ResidualConfig: the rigid-body model has {rigid.n_dof} joints, {rigid.n_u} actuators at dt {rigid.dt}; "
                f"the net {self.n_dof}, {self.n_u} at dt {self.dt}"
            )

    def to_dict(self) -> dict:
        return config_dict(self)

    @classmethod
    def from_dict(cls, d: dict) -> ResidualConfig:
        return cls(**known_fields(cls, d))


class ResidualTN(TustinNet):
    """The rigid-body model's step corrected by a Tustin-Net: `step(x[B, 2n], u[B, m]) -> x[B, 2n]`.

    Args:
        config: the net's architecture and the rigid-body model's structure.
        prior: the identified rigid-body model (default: one of `config.prior` with zero parameters, which
            `load_state_dict` fills in).
    """

    def __init__(self, config: ResidualConfig, prior: RigidModel | None = None) -> None:
        super().__init__(config)
        self.prior = prior if prior is not None else RigidModel(RigidConfig.from_dict(config.prior))
        if self.prior.n_dof != self.n_dof:
            raise ConfigError(f"the rigid-body model has {self.prior.n_dof} joints, the net {self.n_dof}")

    def prior_increment(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """The rigid-body model's normalised velocity increment over one period, `(B, 2n), (B, m) -> (B, n)`."""
        n = self.n_dof
        nxt = self.prior.step(x, u)
        return (nxt[..., n:] - x[..., n:]) * (1.0 / self.config.omega_scale)

    def prior_jacobian(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """`prior_increment` `(B, n)` and its Jacobian w.r.t. the state `(B, n, 2n)` by central differences, all the
        `4n + 1` evaluations per row in one call."""
        B, k = x.shape
        h = FD_STEP * (1.0 + x.abs())  # (B, k)
        eye = torch.eye(k, dtype=x.dtype)
        pts = torch.cat([x.unsqueeze(1), x.unsqueeze(1) + h.unsqueeze(1) * eye, x.unsqueeze(1) - h.unsqueeze(1) * eye], dim=1)
        inc = self.prior_increment(pts.reshape(-1, k), u.repeat_interleave(2 * k + 1, dim=0)).reshape(B, 2 * k + 1, -1)
        jac = (inc[:, 1 : k + 1] - inc[:, k + 1 :]) / (2 * h).unsqueeze(-1)  # (B, k, n): row j is d/dx_j
        return inc[:, 0], jac.transpose(1, 2)

    def increment(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x, u)) + self.prior_increment(x, u)

    def increment_jacobian(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        f, df = super().increment_jacobian(x, u)
        g, dg = self.prior_jacobian(x, u)
        return f + g, df + dg

    def step_with_head(self, x: torch.Tensor, u: torch.Tensor, psi: torch.Tensor) -> torch.Tensor:
        w, b = self.head_from_vector(psi)
        df = torch.einsum("bh,bnh->bn", self.features(x, u), w) + b + self.prior_increment(x, u)
        return self.integrate(x, df)
