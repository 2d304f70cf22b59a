"""The unscented transform as a pure, batched function with swappable mean and residual functions.

    mean = mean_fn(sigmas, Wm)
    P    = sum_i Wc[i] r_i r_i' + noise,     r_i = residual_fn(sigmas[i], mean)

(filterpy's `unscented_transform`, noise added after the propagation.) For states whose first
`k` entries are positions, `AngleSpace(angular)` supplies a residual that wraps the angles'
differences into [-pi, pi) and a mean that averages the angles on the circle; a slide's length
(`angular[j]` False) is a plain number in both. `AngleSpace(k)`, an int, is k angles.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

from tnctl.sim.conventions import wrap_angle, wrap_positions

MeanFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
ResidualFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def linear_mean(sigmas: torch.Tensor, Wm: torch.Tensor) -> torch.Tensor:
    """Weighted mean, `(..., S, n), (S,) -> (..., n)`."""
    return Wm @ sigmas


def linear_residual(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """`a - b` (broadcasting)."""
    return a - b


class AngleSpace:
    """Mean and residual for states whose first `k` entries are positions: angles (rad) where `angular` is True,
    lengths (m, a slide's) where it is False; the entries after them are plain.

    The mean of the angles is the circular mean `atan2(sum w sin, sum w cos)`, evaluated relative
    to the first (central) sigma point so the result stays on that point's branch (continuous
    angle estimates, no jump at +-pi); it equals filterpy-style `atan2` means modulo 2 pi. A
    length's mean is the weighted mean.

    Args:
        angular: per position, whether it is an angle (`Mechanism.angular`); an int k is k angles.
    """

    def __init__(self, angular: int | Sequence[bool]) -> None:
        mask = (True,) * angular if isinstance(angular, int) else tuple(bool(a) for a in angular)
        self.k = len(mask)
        # All angles: the contiguous arithmetic the hinge mechanisms always ran (the same bits).
        self.angular: tuple[bool, ...] | None = None if all(mask) else mask
        self._ang = torch.tensor(mask, dtype=torch.bool)

    def residual(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """`a - b` with the angle entries wrapped into [-pi, pi), broadcasting over leading dims."""
        d = a - b
        k = self.k
        return torch.cat([wrap_positions(d[..., :k], self.angular), d[..., k:]], dim=-1)

    def mean(self, sigmas: torch.Tensor, Wm: torch.Tensor) -> torch.Tensor:
        """`(..., S, n), (S,) -> (..., n)`: circular mean of the angles, weighted mean of the rest."""
        k = self.k
        ref = sigmas[..., 0:1, :k]
        r = wrap_angle(sigmas[..., :k] - ref)
        ang = ref.squeeze(-2) + torch.atan2(Wm @ torch.sin(r), Wm @ torch.cos(r))
        if self.angular is not None:  # the slides' lengths: the weighted mean, no circle
            ang = torch.where(self._ang.to(ang.device), ang, Wm @ sigmas[..., :k])
        return torch.cat([ang, Wm @ sigmas[..., k:]], dim=-1)


def unscented_transform(
    sigmas: torch.Tensor,
    Wm: torch.Tensor,
    Wc: torch.Tensor,
    noise_cov: torch.Tensor | None = None,
    mean_fn: MeanFn = linear_mean,
    residual_fn: ResidualFn = linear_residual,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and covariance of transformed sigma points.

    Args:
        sigmas: `(..., S, n)` transformed points.
        Wm, Wc: `(S,)` mean and covariance weights.
        noise_cov: `(n, n)` (or broadcastable) added to the covariance.
        mean_fn: `(sigmas, Wm) -> (..., n)`.
        residual_fn: `(sigmas (..., S, n), mean (..., 1, n)) -> (..., S, n)`.
    Returns:
        mean `(..., n)`, covariance `(..., n, n)`.
    """
    mean = mean_fn(sigmas, Wm)
    r = residual_fn(sigmas, mean.unsqueeze(-2))
    P = r.mT @ (Wc.unsqueeze(-1) * r)
    P = 0.5 * (P + P.mT)  # exactly symmetric: the Joseph update keeps it so
    if noise_cov is not None:
        P = P + noise_cov
    return mean, P


def make_space(wrap: bool, angular: int | Sequence[bool]) -> tuple[MeanFn, ResidualFn]:
    """`(mean_fn, residual_fn)`: angle-aware for the first n entries (the joint positions; `angular` per joint, or
    an int n: all angles) if `wrap` and any is an angle, plain arithmetic otherwise."""
    mask = (True,) * angular if isinstance(angular, int) else tuple(angular)
    if not wrap or not any(mask):
        return linear_mean, linear_residual
    space = AngleSpace(mask)
    return space.mean, space.residual
