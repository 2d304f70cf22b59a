"""Rauch-Tung-Striebel smoothing of measured episodes with a state model: start states for training.

Why a smoother: a training window's start state is estimated from noisy angles, and a regression
on an estimated regressor is biased unless the regressor's error is uncorrelated with everything
else the regression sees (the Berkson case). Under LQR feedback the recorded torques depend on the
true state, so an estimate from past measurements alone (or a local fit that ignores the torques)
has an error that the torques "know" about, and the model pays for it with a low torque gain. The
smoothed state `E[x_k | all measurements and torques]` has an error orthogonal to all of the data,
torques included, which removes that bias to first order. It needs a model, so it is recomputed
with the model being trained (an EM-like alternation).

The smoother is an extended RTS smoother: the model's Jacobians by central finite differences of one
batched `step`, all episodes in parallel, float64 throughout. The torques are known inputs, so the
process noise only stands for model error.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from tnctl.estimation.update import position_update
from tnctl.sim.errors import ConfigError
from tnctl.sim.jacobian import central_differences


@dataclass(frozen=True)
class SmootherConfig:
    """Noise model of the RTS smoother, as standard deviations (the `_std` names; the estimators' `Q` and `P0` are
    variances).

    Attributes:
        meas_std: std of the angle measurement noise, rad.
        q_theta_std: std of the per-step model error on each angle, rad.
        q_omega_std: std of the per-step model error on each velocity, rad/s.
        p0_theta_std: initial angle std around the first measurement, rad.
        p0_omega_std: initial velocity std around zero, rad/s.
        eps: finite-difference step of the Jacobians (angles rad, velocities rad/s).
    """

    meas_std: float = 0.002
    q_theta_std: float = 1e-5
    q_omega_std: float = 1e-2
    p0_theta_std: float = 0.01
    p0_omega_std: float = 1.0
    eps: float = 1e-5

    def __post_init__(self) -> None:
        for name in ("meas_std", "q_theta_std", "q_omega_std", "p0_theta_std", "p0_omega_std", "eps"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"smoother {name} must be > 0, got {getattr(self, name)}")


def rts_smooth(step, y: torch.Tensor, u: torch.Tensor, cfg: SmootherConfig) -> torch.Tensor:
    """Smoothed states of measured episodes.

    Args:
        step: batched model step `(B, 2n), (B, m) -> (B, 2n)` (n joints, m <= n actuators; physical units,
            float64 in and out).
        y: `(E, T + 1, n)` measured angles.
        u: `(E, T, m)` torques; `u[:, k]` acts between samples k and k + 1.
        cfg: noise model.
    Returns:
        `(E, T + 1, 2n)` float64: `E[x_k | y_0..T, u]`, NaN rows of an episode whose filter diverged.
    """
    y, u = y.to(torch.float64), u.to(torch.float64)
    e, t1, n = y.shape
    d = 2 * n
    x = torch.cat([y[:, 0], torch.zeros(e, n, dtype=torch.float64)], dim=1)  # first angles, at rest
    p = torch.diag(torch.tensor([cfg.p0_theta_std**2] * n + [cfg.p0_omega_std**2] * n, dtype=torch.float64)).expand(e, d, d).clone()
    q = torch.diag(torch.tensor([cfg.q_theta_std**2] * n + [cfg.q_omega_std**2] * n, dtype=torch.float64))
    r = cfg.meas_std**2 * torch.eye(n, dtype=torch.float64)

    def update(x: torch.Tensor, p: torch.Tensor, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # The filters' one update (Joseph's form); the innovation unwrapped: the angles are continuous here.
        return position_update(x, p, z, r, wrap=False)

    xf = torch.empty(e, t1, d, dtype=torch.float64)
    pf = torch.empty(e, t1, d, d, dtype=torch.float64)
    xp = torch.empty(e, t1, d, dtype=torch.float64)
    pp = torch.empty(e, t1, d, d, dtype=torch.float64)
    jac = torch.empty(e, t1, d, d, dtype=torch.float64)
    x, p = update(x, p, y[:, 0])
    xf[:, 0], pf[:, 0] = x, p
    for k in range(t1 - 1):
        x_pred, f, _ = central_differences(step, x, u[:, k], cfg.eps, center=True)
        assert x_pred is not None  # center=True returns the step itself
        p_pred = f @ p @ f.transpose(1, 2) + q
        jac[:, k], xp[:, k + 1], pp[:, k + 1] = f, x_pred, p_pred
        x, p = update(x_pred, p_pred, y[:, k + 1])
        xf[:, k + 1], pf[:, k + 1] = x, p
    xs = torch.empty_like(xf)
    xs[:, -1] = xf[:, -1]
    for k in range(t1 - 2, -1, -1):
        # C = P_f F' P_pred^-1, solved rather than inverted; a singular P_pred (a filter that blew up: the process
        # noise lost beside huge entries) makes that episode's rows NaN instead of stopping the others
        c, info = torch.linalg.solve_ex(pp[:, k + 1], (pf[:, k] @ jac[:, k].transpose(1, 2)).transpose(1, 2))
        c = c.transpose(1, 2)
        if bool(info.any()):
            c[info != 0] = float("nan")
        xs[:, k] = xf[:, k] + (c @ (xs[:, k + 1] - xp[:, k + 1])[..., None])[..., 0]
    bad = ~torch.isfinite(xs).all(dim=(1, 2))
    xs[bad] = float("nan")
    return xs
