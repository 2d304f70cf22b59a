"""The adaptive UKF: the mechanism's state and the Tustin-Net's head parameters psi, estimated together.

For a net of n joints the augmented state is `z = [x (2n), p (m)]`, `p` the adapted entries of psi
(all 202 head weights and biases of the default double-pendulum net, only the biases, or any
subset), with random-walk dynamics `p(k+1) = p(k) + v_psi`. It is the UKF on that state, with the
same sigma points, weights and update as `tnctl.estimation.ukf.UKF` (filterpy's conventions; the
tests compare it with filterpy on the augmented system), computed without ever touching the
2(2n + m) + 1 sigma points one by one:

* With the lower Cholesky factor `L = [[L11, 0], [L21, L22]]` of `c P` (state block first), the
  sigma points `z +- L[:, j]` for `j >= 2n` leave the state part at the mean, so only 4n + 1
  distinct states exist (9 for the double pendulum): the net's features are evaluated for those
  in one batched call.
* The head is linear in psi and the Tustin/Euler integration is affine in the head's output, so
  the 2m psi-only points propagate to `g0 +- M H0 L22[:, k]` (`M` the integration's linear map,
  `H0` the head's Jacobian in psi at the mean state's features). Their contributions to the mean
  cancel in pairs and their contributions to the covariance sum to expressions in
  `L22 L22' = c Ppp - L21 L21'`: nothing needs L22 itself, and the cost is O(m^2) per step (no
  m x m Cholesky, no (2m+1) x m sigma-point matrix).

Angles are averaged in the tangent space at the central sigma point (the weighted mean of the
wrapped deviations, added to it): for the 2m psi-only points an exact circular mean would need
every column of L22. It equals the circular mean of `tnctl.estimation.ukf.UKF` to third order in the spread.
"""

from __future__ import annotations

from typing import Any

import torch

from tnctl.aligned import aligned_groups, bmm, copy_groups
from tnctl.estimation.base import FilterBase, check_dynamics, float64_model
from tnctl.estimation.config import DTYPE, STATE_PER_JOINT, EstimatorConfig
from tnctl.estimation.sigma_points import SymmetricSigmaPoints, make_sigma_points
from tnctl.estimation.unscented import make_space
from tnctl.estimation.update import cholesky_robust, speed_noise
from tnctl.sim.errors import ConfigError
from tnctl.sim.params import JOINTS

_TN_METHODS = ("features", "integrate", "head_from_vector", "head_parameters", "step_with_head")


def joint_names(model: Any, n_dof: int) -> tuple[str, ...] | None:
    """The names `adapt` may use for the model's joints besides their indices, or None.

    A model that names its joints (`joint_names`, one per joint) says which mechanism it is; one
    that does not is taken as the double pendulum when it has its two joints (every 2-joint model
    here is: the Tustin-Net of `tnctl train`, the analytic and MuJoCo models), so `bias:elbow` keeps
    working. Any other model's joints are named by index only.
    """
    names = getattr(model, "joint_names", None)
    if names is not None and len(names) == n_dof:
        return tuple(str(name) for name in names)
    return JOINTS if n_dof == len(JOINTS) else None


def adapted_indices(adapt: str, model: Any) -> torch.Tensor:
    """Indices into psi (`model.head_parameters`) named by `adapt` (see `EstimatorConfig.adapt`), sorted.

    Raises:
        ConfigError: a token names a degree of freedom or hidden unit the model does not have.
    """
    n_psi = model.head_parameters.numel()
    w_idx, b_idx = model.head_from_vector(torch.arange(n_psi))
    n_dof, hidden = w_idx.shape
    dof_names = {str(i): i for i in range(n_dof)} | {name: i for i, name in enumerate(joint_names(model, n_dof) or ())}

    def dof(token: str, name: str) -> int:
        if name not in dof_names:
            raise ConfigError(f"adapt {token!r}: the model has no degree of freedom {name!r}; valid: {', '.join(dof_names)}")
        return dof_names[name]

    chosen: list[torch.Tensor] = []
    for token in (t.strip() for t in adapt.split(",")):
        parts = token.split(":")
        if token == "all":
            chosen.append(torch.arange(n_psi))
        elif token == "biases":
            chosen.append(b_idx)
        elif token == "weights":
            chosen.append(w_idx.reshape(-1))
        elif parts[0] == "bias" and len(parts) == 2:
            chosen.append(b_idx[dof(token, parts[1])].reshape(1))
        elif parts[0] == "weight" and len(parts) in (2, 3):
            row = w_idx[dof(token, parts[1])]
            if len(parts) == 2:
                chosen.append(row)
                continue
            lo, _, hi = parts[2].partition("-")
            lo_i, hi_i = int(lo), int(hi or lo)
            if not 0 <= lo_i <= hi_i < hidden:
                raise ConfigError(f"adapt {token!r}: hidden units {lo_i}..{hi_i} do not exist; the model has {hidden} (0-{hidden - 1})")
            chosen.append(row[lo_i : hi_i + 1])
        else:
            raise ConfigError(
                f"adapt {token!r}: not a head-parameter subset; valid forms: all, biases, weights, bias:DOF, weight:DOF[:UNIT[-UNIT]]"
            )
    return torch.unique(torch.cat(chosen))


class AdaptiveUKF(FilterBase):
    """Adaptive UKF of the state and (a subset of) the Tustin-Net's head parameters psi.

    `x` is `[theta_1..theta_n, omega_1..omega_n, p...]` (`(2n + m,)`); `psi` is the full head vector
    with the adapted entries taken from `x`, ready for `TustinNet.step_with_head(x, u, psi.expand(B, -1))`.

    Args:
        model: the Tustin-Net of n joints (its head at construction is the initial psi).
        config: noises (`Q`, `P0` for the state, sized by n; `psi_Q`, `psi_P0` for psi), sigma points, `adapt`.
        points: override the sigma-point strategy (dimension `2n + m`).
    """

    kind = "jukf"

    def __init__(self, model: Any, config: EstimatorConfig | None = None, *, points: SymmetricSigmaPoints | None = None) -> None:
        config = config or EstimatorConfig()
        super().__init__(config)
        missing = [m for m in _TN_METHODS if not hasattr(model, m)]
        if missing:
            raise ConfigError(f"jukf adapts a Tustin-Net's head; {type(model).__name__} has no {', '.join(missing)}")
        n_dof, n_u = check_dynamics(self.kind, model)
        # A disturbance state (EstimatorConfig.disturbance_q) is the UKF's and EKF's: the jUKF corrects the model by
        # adapting its head instead, and ignores it, as the EKF ignores sigma points (one file serves every filter).
        k = STATE_PER_JOINT * n_dof
        self.model = float64_model(model)
        with torch.no_grad():
            self.psi0 = self.model.head_parameters.detach().to(DTYPE).clone()
            self.index = adapted_indices(config.adapt, self.model)
            self.m = int(self.index.numel())
            self._set_sizes(n_dof, n_u, k + self.m)
            self._set_angular(model)
            n_psi = self.psi0.numel()
            # The head's output for each unit psi vector, restricted to the adapted entries: df = (Wb @ features + bb) . p
            w_basis, b_basis = self.model.head_from_vector(torch.eye(n_psi, dtype=DTYPE)[self.index])
            self._w_basis = w_basis.reshape(-1, w_basis.shape[-1])  # (m n_dof, hidden)
            self._b_basis = b_basis  # (m, n_dof)
            # The integration is affine in the head's output (n_dof,): its linear part M (2n, n), column by column.
            zeros = torch.zeros(n_dof, k, dtype=DTYPE)
            self._M = (
                self.model.integrate(zeros, torch.eye(n_dof, dtype=DTYPE))
                - self.model.integrate(zeros, torch.zeros(n_dof, n_dof, dtype=DTYPE))
            ).mT
        self.Q = torch.block_diag(config.tensor("Q", n_dof), torch.eye(self.m, dtype=DTYPE) * config.psi_Q)
        self.R = config.tensor("R", n_dof)
        self._P0 = torch.block_diag(config.tensor("P0", n_dof), torch.eye(self.m, dtype=DTYPE) * config.psi_P0)
        self._q_psi = config.psi_Q
        self._q_speed = config.speed_tensor(n_dof)
        self.points = points if points is not None else make_sigma_points(config, self.n)
        if self.points.n != self.n:
            raise ConfigError(f"jukf: sigma points for {self.points.n} dimensions, the augmented state has {self.n}")
        _, self.residual_fn = make_space(config.wrap_angles, self.angular)
        pts = self.points  # weights are fixed: pick them apart once
        self._c, self._wm, self._w = pts.scale, pts.Wm[1], pts.Wc[1]
        # Covariance weights of the 2k + 1 distinct state points (the central one, then the +- state columns).
        self._wc_state = torch.cat([pts.Wc[0].reshape(1), pts.Wc[1].expand(2 * k)]).unsqueeze(1)  # (2k + 1, 1)
        self.x = torch.cat([torch.zeros(k, dtype=DTYPE), self.psi0[self.index]])
        self.P = self._P0.clone()
        self._prior = getattr(self.model, "prior_increment", None)  # a residual model's rigid-body part

    # -- what the MPC reads --------------------------------------------------------------------------
    @property
    def psi(self) -> torch.Tensor:
        """The adapted head parameters as a full psi vector `(n_dof (hidden + 1),)`."""
        return self._full_psi(self.x[self.n_state :].unsqueeze(0))[0]

    def _full_psi(self, p: torch.Tensor) -> torch.Tensor:
        """`(B, m)` adapted entries -> `(B, n_psi)` full head vectors (the others fixed at psi0)."""
        full = self.psi0.expand(p.shape[0], -1).clone()
        full[:, self.index] = p
        return full

    def _full_x0(self, x0: torch.Tensor) -> torch.Tensor:
        return torch.cat([x0, self.psi0[self.index]]) if x0.shape == (self.n_state,) else x0

    def _full_P0(self, P0: torch.Tensor) -> torch.Tensor:
        k = self.n_state
        if P0.shape == (k, k):
            return torch.block_diag(P0, self._P0[k:, k:])
        return P0

    # -- the structured prediction --------------------------------------------------------------------
    def predict(self, z: torch.Tensor, P: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        k = self.n_state  # 2n; the shapes below are for n joints, m adapted parameters, S = 2k + 1 state points
        c, wm, w = self._c, self._wm, self._w  # sum(Wm) = 1 carries Wm[0]
        x, p = z[:k], z[k:]
        Pxx, Pxp, Ppp = P[:k, :k], P[:k, k:], P[k:, k:]
        L11 = cholesky_robust(c * Pxx)  # (k, k): the state columns of chol(c P)
        L21 = torch.linalg.solve_triangular(L11, c * Pxp, upper=False).mT  # (m, k): L21 L11' = c Ppx
        d, e = L11.mT, L21.mT  # rows j: state and psi parts of sigma offset j < k
        xs = torch.cat([x.unsqueeze(0), x + d, x - d])  # (S, k) the distinct states
        ps = torch.cat([p.unsqueeze(0), p + e, p - e])  # (S, m)
        feats = self.model.features(xs, u.expand(xs.shape[0], -1))  # (S, hidden), one batched call
        wf, bf = self.model.head_from_vector(self._full_psi(ps))
        inc = (wf @ feats.unsqueeze(-1)).squeeze(-1) + bf
        if self._prior is not None:  # a residual model: the rigid-body model's increment, independent of psi
            inc = inc + self._prior(xs, u.expand(xs.shape[0], -1))
        g = self.model.integrate(xs, inc)  # (S, k)
        # Deviations from the central point (angles wrapped), then the mean: the psi-only pairs cancel.
        r = self.residual_fn(g, g[0])  # (S, k), r[0] = 0
        mu = g[0] + wm * r[1:].sum(0)
        c0 = r[0] - (mu - g[0])  # g0 - mu
        D = r + c0  # (S, k) deviations from the mean of the S state points
        B = 0.5 * (r[1 : k + 1] - r[k + 1 :])  # (k, k) rows b_j
        # The psi-only points: state deviations c0 +- M H0 l_k, with sum_k l_k l_k' = c Ppp - L21 L21'.
        H0 = ((self._w_basis @ feats[0]).reshape(self._b_basis.shape) + self._b_basis).mT  # (n, m)
        H0Lam = c * (H0 @ Ppp) - (H0 @ L21) @ L21.mT  # (n, m)
        G = self._M @ H0Lam  # (k, m) = M H0 Lambda
        Pxx_new = D.mT @ (self._wc_state * D) + (2 * self.m * w) * torch.outer(c0, c0) + (2 * w) * (G @ H0.mT @ self._M.mT)
        Pxp_new = (2 * w) * (B.mT @ L21.mT + G)
        Pxx_new = 0.5 * (Pxx_new + Pxx_new.mT) + self.Q[:k, :k]
        if self._q_speed is not None:
            Pxx_new = Pxx_new + speed_noise(self._q_speed, x, self.n_dof, k)
        P_new = P.clone()  # Ppp is carried over: the random walk only adds its noise
        P_new[:k, :k] = Pxx_new
        P_new[:k, k:] = Pxp_new
        P_new[k:, :k] = Pxp_new.mT
        if self._q_psi:
            P_new.diagonal()[k:] += self._q_psi
        return torch.cat([mu, p]), P_new

    def predict_many(self, z: torch.Tensor, P: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """`predict` of B posteriors at once, `(B, n), (B, n, n), (B, m) -> (B, n), (B, n, n)`: a lockstep batch's
        jUKFs in one call (`tnctl.estimation.batch.UKFBatch`). Each equals `predict` alone to the bit: the same
        operations, batched as one product per filter (the net's body through `TustinNet.features_groups`), on
        operands placed as a filter's own would be (`tnctl.aligned`); tests/test_lockstep.py checks it. `predict`
        stays the one filter's own path: at B = 1 this costs about 15 % more (its batched helpers' operations)."""
        k = self.n_state  # 2n; the shapes below are for n joints, m adapted parameters, S = 2k + 1 state points
        c, wm, w = self._c, self._wm, self._w  # sum(Wm) = 1 carries Wm[0]
        b = z.shape[0]
        # Our own copy, each group on its own boundary as every batched operand below (`tnctl.aligned`): read, then
        # written as the prior.
        P = copy_groups(P)
        x, p = z[:, :k], z[:, k:]
        Pxx, Pxp, Ppp = P[:, :k, :k], P[:, :k, k:], P[:, k:, k:]
        L11 = cholesky_robust(c * Pxx)  # (B, k, k): the state columns of chol(c P)
        L21 = aligned_groups(torch.linalg.solve_triangular(L11, c * Pxp, upper=False)).mT  # (B, m, k): L21 L11' = c Ppx
        d, e = L11.mT, L21.mT  # rows j: state and psi parts of sigma offset j < k
        xs = torch.cat([x.unsqueeze(1), x.unsqueeze(1) + d, x.unsqueeze(1) - d], dim=1)  # (B, S, k) the distinct states
        ps = torch.cat([p.unsqueeze(1), p.unsqueeze(1) + e, p.unsqueeze(1) - e], dim=1)  # (B, S, m)
        us = u.unsqueeze(1).expand(b, xs.shape[1], -1)
        feats = aligned_groups(self.model.features_groups(xs, us))  # (B, S, hidden), one batched call
        psis = aligned_groups(self._full_psi(ps.reshape(-1, self.m)).reshape(b, xs.shape[1], -1))
        wf, bf = self.model.head_from_vector(psis)
        inc = (wf @ feats.unsqueeze(-1)).squeeze(-1) + bf
        if self._prior is not None:  # a residual model: the rigid-body model's increment, independent of psi
            inc = inc + self._prior(xs.reshape(-1, k), us.reshape(-1, us.shape[-1])).reshape(inc.shape)
        g = self.model.integrate(xs, inc)  # (B, S, k)
        # Deviations from the central point (angles wrapped), then the mean: the psi-only pairs cancel.
        g0 = g[:, 0]
        r = self.residual_fn(g, g0.unsqueeze(1))  # (B, S, k), r[:, 0] = 0
        mu = g0 + wm * r[:, 1:].sum(1)
        c0 = r[:, 0] - (mu - g0)  # g0 - mu
        D = aligned_groups(r + c0.unsqueeze(1))  # (B, S, k) deviations from the mean of the S state points
        bj = aligned_groups(0.5 * (r[:, 1 : k + 1] - r[:, k + 1 :]))  # (B, k, k) rows b_j
        # The psi-only points: state deviations c0 +- M H0 l_k, with sum_k l_k l_k' = c Ppp - L21 L21'.
        # The head's Jacobian one episode at a time: a matrix-vector product takes another kernel batched.
        H0 = torch.stack([self._w_basis @ f for f in feats[:, 0]]).reshape(b, *self._b_basis.shape) + self._b_basis
        H0 = aligned_groups(H0).mT  # (B, n, m)
        H0Lam = aligned_groups(c * bmm(H0, Ppp) - bmm(bmm(H0, L21), L21.mT))  # (B, n, m)
        G = bmm(self._M, H0Lam)  # (B, k, m) = M H0 Lambda
        outer = c0.unsqueeze(-1) * c0.unsqueeze(-2)
        Pxx_new = bmm(D.mT, aligned_groups(self._wc_state * D)) + (2 * self.m * w) * outer + (2 * w) * bmm(bmm(G, H0.mT), self._M.mT)
        Pxp_new = (2 * w) * (bmm(bj.mT, L21.mT) + G)
        Pxx_new = 0.5 * (Pxx_new + Pxx_new.mT) + self.Q[:k, :k]
        if self._q_speed is not None:
            Pxx_new = Pxx_new + speed_noise(self._q_speed, x, self.n_dof, k)
        P_new = P  # Ppp is carried over: the random walk only adds its noise
        P_new[:, :k, :k] = Pxx_new
        P_new[:, :k, k:] = Pxp_new
        P_new[:, k:, :k] = Pxp_new.mT
        if self._q_psi:
            P_new.diagonal(dim1=-2, dim2=-1)[:, k:] += self._q_psi
        return torch.cat([mu, p], dim=-1), P_new
