"""The Kalman update every filter shares (`position_update`: H = [I 0], Joseph's form, one estimate or a batch),
the speed-scaled process noise and a Cholesky factor that never fails.
"""

from __future__ import annotations

import torch

from tnctl.aligned import aligned_groups, empty_groups
from tnctl.sim.conventions import wrap_positions


def position_update(
    x: torch.Tensor, P: torch.Tensor, y: torch.Tensor, R: torch.Tensor, wrap: bool, angular: tuple[bool, ...] | None = None,
    each: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """The Kalman update for a measurement of the first `m` entries of the state (`H = [I 0]`): the one update of
    every filter here (the UKF, EKF and jUKF one estimate at a time; `tune-estimator`'s batched filter and the RTS
    smoother's forward pass a batch of them).

    For this linear measurement the unscented transform is exact (S = H P H' + R, Pxz = P H'). The covariance
    uses Joseph's form, which stays positive semidefinite under round-off, evaluated in O(n^2 m) using H's
    structure.

    Args:
        x: `(..., n)` prior means (one, or a batch).
        P: `(..., n, n)` prior covariances.
        y: `(..., m)` measured angles.
        R: `(m, m)` measurement noise covariance.
        wrap: wrap the innovation into [-pi, pi) ...
        angular: ... where the measured position is an angle (None: every one); a slide's is not wrapped.
        each: for a batch `(b, n)`, each estimate's covariance as one estimate alone gives it, to the bit (one fused
            product per estimate: a lockstep batch of episodes, `tnctl.estimation.batch`); else one batched product.
    Returns:
        posterior `(..., n)`, `(..., n, n)`.
    """
    m = y.shape[-1]
    HP = P[..., :m, :]  # (..., m, n) = H P
    S = HP[..., :m] + R
    S = 0.5 * (S + S.mT)
    L = cholesky_robust(S)
    KT = torch.cholesky_solve(HP, L)  # (..., m, n) = K'  (K = P H' S^-1)
    innov = y - x[..., :m]
    if wrap:
        innov = wrap_positions(innov, angular)
    # Joseph: P - K H P - (K H P)' + K S K' = P + sym(K (S K' - 2 H P)), one rank-2m product, symmetric by construction.
    K = KT.mT
    D = S @ KT - 2.0 * HP
    if x.dim() == 1:  # one estimate, the control loop's: the fewest operations (addmm fuses the product and the sum)
        return x + innov @ KT, torch.addmm(P, torch.cat([K, D.mT], 1), torch.cat([D, KT], 0), alpha=0.5)
    x = x + (innov.unsqueeze(-2) @ KT).squeeze(-2)
    left, right = torch.cat([K, D.mT], -1), torch.cat([D, KT], -2)
    if each and x.dim() == 2:  # into groups on 64-byte boundaries, from operands on them, as alone (`tnctl.aligned`)
        out = empty_groups(P.shape, P)
        for p, a, b, o in zip(P, aligned_groups(left), aligned_groups(right), out, strict=True):
            torch.addmm(p, a, b, alpha=0.5, out=o)
        return x, out
    return x, P + 0.5 * (left @ right)


def speed_noise(c: torch.Tensor | None, x: torch.Tensor, n_dof: int, size: int, c_dist: torch.Tensor | None = None) -> torch.Tensor:
    """The speed-scaled process noise `(..., size, size)`: `c_i v_i^2` on velocity i's diagonal entry (entry n + i,
    `EstimatorConfig.q_speed`) and `c_dist_i v_i^2` on disturbance i's (entry 2n + i, `disturbance_q_speed`), zero
    elsewhere; `c`, `c_dist` `(n,)` or None, `x` `(..., >= 2n)` the estimates the step starts from."""
    v = x[..., n_dof : 2 * n_dof]
    lead = x.shape[:-1]
    zero = x.new_zeros(*lead, n_dof)
    parts = [zero, zero if c is None else c * v * v]
    if c_dist is not None:
        parts.append(c_dist * v * v)
    used = n_dof * len(parts)
    diag = torch.cat([*parts, x.new_zeros(*lead, size - used)], -1)
    return torch.diag_embed(diag)


def cholesky_robust(A: torch.Tensor, rel_floor: float = 1e-13) -> torch.Tensor:
    """A square root `L` with `L L' = A` that never fails on "not positive definite".

    Cholesky first; if it fails, the symmetric part's eigenvalues are clipped to
    `rel_floor * max|eigenvalue|` (or the smallest normal float) and Cholesky is retried; if that
    still fails, the eigen square root made triangular by a QR. The result is always lower triangular. In a batch,
    only the matrices that fail are repaired, so each root is the one it would have alone.

    Args:
        A: `(..., k, k)` symmetric (nearly) positive semidefinite.
    """
    L, info = torch.linalg.cholesky_ex(A)
    if not bool(info.any()):
        return L
    if A.dim() > 2:  # a batch: only the matrices that failed are repaired, each as it would be alone
        flat, out = A.reshape(-1, *A.shape[-2:]), L.reshape(-1, *A.shape[-2:]).clone()
        for i in torch.nonzero(info.reshape(-1)).reshape(-1).tolist():
            out[i] = cholesky_robust(flat[i], rel_floor)
        return out.reshape(A.shape)
    S = 0.5 * (A + A.mT)
    S = torch.where(torch.isfinite(S), S, torch.zeros_like(S))
    evals, evecs = torch.linalg.eigh(S)
    floor = (rel_floor * evals.abs().amax(dim=-1, keepdim=True)).clamp_min(torch.finfo(A.dtype).tiny ** 0.5)
    evals = torch.maximum(evals, floor)
    root = evecs * evals.sqrt().unsqueeze(-2)
    fixed = root @ root.mT
    L, info = torch.linalg.cholesky_ex(0.5 * (fixed + fixed.mT))
    if not bool(info.any()):
        return L
    # root root' = A; with root' = Q R, R' is a lower-triangular root (callers rely on triangularity).
    return torch.linalg.qr(root.mT).R.mT
