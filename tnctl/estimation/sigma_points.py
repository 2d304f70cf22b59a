"""Sigma-point strategies: small objects with their weights computed once (filterpy's conventions).

Both strategies place `2n + 1` points symmetrically, in filterpy's order:

    X[0] = x,   X[1..n] = x + cols of sqrt(c P),   X[n+1..2n] = x - cols of sqrt(c P)

with `sqrt` the lower Cholesky factor (filterpy takes rows of scipy's upper factor: the same
vectors) and `c` the strategy's scale. The parameters may be tensors that require grad: the
weights and the spread are then differentiable functions of them (the door to learned sigma
points the paper leaves open).
"""

from __future__ import annotations

import torch

from tnctl.estimation.config import DTYPE, EstimatorConfig
from tnctl.estimation.update import cholesky_robust
from tnctl.sim.errors import ConfigError

Number = float | torch.Tensor


def _t(v: Number) -> torch.Tensor:
    return v if isinstance(v, torch.Tensor) else torch.tensor(float(v), dtype=DTYPE)


def _f(v: torch.Tensor) -> float:
    return float(v.detach())


class SymmetricSigmaPoints:
    """`2n + 1` points `x`, `x +- cols(sqrt(scale P))` with weights `Wm` (mean) and `Wc` (covariance).

    Attributes:
        n: state dimension.
        scale: `c` in `sqrt(c P)` (a 0-d tensor).
        Wm, Wc: `(2n + 1,)` weights; `Wm[1:]` and `Wc[1:]` are all equal.
    """

    def __init__(self, n: int, scale: torch.Tensor, w0_mean: torch.Tensor, w0_cov: torch.Tensor) -> None:
        self.n = n
        self.scale = scale
        wi = (0.5 / scale).reshape(1).expand(2 * n)
        self.Wm = torch.cat([w0_mean.reshape(1), wi])
        self.Wc = torch.cat([w0_cov.reshape(1), wi])

    def num_sigmas(self) -> int:
        return 2 * self.n + 1

    def offsets(self, P: torch.Tensor) -> torch.Tensor:
        """`(..., n, n)` rows = the columns of `sqrt(scale P)`, from `P` `(..., n, n)`."""
        return cholesky_robust(self.scale * P).mT

    def sigma_points(self, x: torch.Tensor, P: torch.Tensor) -> torch.Tensor:
        """`(..., 2n + 1, n)` points from the mean `(..., n)` and covariance `(..., n, n)`."""
        if x.shape[-1] != self.n:
            raise ValueError(f"expected a state of size {self.n}, got {x.shape[-1]}")
        d = self.offsets(P)
        x = x.unsqueeze(-2)
        return torch.cat([x, x + d, x - d], dim=-2)


class MerweScaledSigmaPoints(SymmetricSigmaPoints):
    """Van der Merwe's scaled points: `lambda = alpha^2 (n + kappa) - n`, scale `n + lambda`.

    `Wm[0] = lambda / (n + lambda)`, `Wc[0] = Wm[0] + 1 - alpha^2 + beta`, others `1 / (2 (n + lambda))`.
    """

    def __init__(self, n: int, alpha: Number, beta: Number = 2.0, kappa: Number = 0.0) -> None:
        alpha, beta, kappa = _t(alpha), _t(beta), _t(kappa)
        if n < 1:
            raise ConfigError(f"sigma points need n >= 1, got {n}")
        if not _f(alpha) > 0:
            raise ConfigError(f"MerweScaledSigmaPoints.alpha must be > 0, got {_f(alpha)}")
        if not n + _f(kappa) > 0:
            raise ConfigError(f"MerweScaledSigmaPoints.kappa must satisfy n + kappa > 0 (n = {n}), got {_f(kappa)}")
        self.alpha, self.beta, self.kappa = alpha, beta, kappa
        lam = alpha**2 * (n + kappa) - n
        scale = n + lam
        w0 = lam / scale
        super().__init__(n, scale, w0, w0 + (1.0 - alpha**2 + beta))


class JulierSigmaPoints(SymmetricSigmaPoints):
    """Julier and Uhlmann's points: scale `n + kappa`, `W[0] = kappa / (n + kappa)`, others `1 / (2 (n + kappa))`."""

    def __init__(self, n: int, kappa: Number = 0.0) -> None:
        kappa = _t(kappa)
        if n < 1:
            raise ConfigError(f"sigma points need n >= 1, got {n}")
        if not n + _f(kappa) > 0:
            raise ConfigError(f"JulierSigmaPoints.kappa must satisfy n + kappa > 0 (n = {n}), got {_f(kappa)}")
        self.kappa = kappa
        scale = n + kappa
        w0 = kappa / scale
        super().__init__(n, scale, w0, w0)


def make_sigma_points(config: EstimatorConfig, n: int) -> SymmetricSigmaPoints:
    """The strategy the config names, for an `n`-dimensional state."""
    if config.sigma_points == "merwe":
        return MerweScaledSigmaPoints(n, config.alpha, config.beta, config.kappa)
    return JulierSigmaPoints(n, config.kappa)
