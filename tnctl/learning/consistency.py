"""Physical consistency of identified inertial parameters: each body's pseudo-inertia must be positive
semi-definite (a mass >= 0, a centre of mass and an inertia some matter could have). `inconsistency` says why a
set is not; the fits reach the nearest consistent set through a Cholesky parametrisation of the pseudo-inertias
(`tnctl.learning.identify` calls them).
"""

from __future__ import annotations

import numpy as np
import torch

from tnctl.models.rigid_terms import Tree

#: Samples per regressor chunk: bounds the memory of the normal equations' pass.
CHUNK = 20000


# -- physical consistency ---------------------------------------------------------------------------------
def pseudo_inertia(phi_body: np.ndarray) -> np.ndarray:
    """The 4x4 pseudo-inertia `[[Sigma, h], [h', m]]`, `Sigma = tr(I)/2 - I`, of one body's ten parameters
    (positive definite exactly when a positive density can have them: Wensing, Kim, Slotine 2017)."""
    m, h = phi_body[0], phi_body[1:4]
    ixx, iyy, izz, ixy, ixz, iyz = phi_body[4:]
    inertia = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
    out = np.zeros((4, 4))
    out[:3, :3] = 0.5 * np.trace(inertia) * np.eye(3) - inertia
    out[:3, 3] = out[3, :3] = h
    out[3, 3] = m
    return out


def inconsistency(phi: np.ndarray, tree: Tree, names: list[str]) -> str | None:
    """What is not physical in `phi` (the first body whose pseudo-inertia is not positive semidefinite, or a
    negative joint parameter), in words, or None."""
    for i, body in enumerate(tree.body_names):
        pb = phi[10 * i : 10 * i + 10]
        lowest = float(np.linalg.eigvalsh(pseudo_inertia(pb))[0])
        if pb[0] <= 0:
            return f"body {body!r} gets mass {pb[0]:.4g} kg"
        if lowest < -1e-12 * max(1.0, abs(pb[0])):
            return f"body {body!r} gets an inertia no positive density has (pseudo-inertia eigenvalue {lowest:.3g}: {_describe(pb)})"
    for k in range(10 * tree.nb, len(phi)):
        if phi[k] < 0:
            return f"{names[k]} is {phi[k]:.4g} < 0"
    return None


def _describe(pb: np.ndarray) -> str:
    m, h = pb[0], pb[1:4]
    com = h / m if m > 0 else h * np.nan
    return f"mass {m:.4g} kg, com {np.round(com, 4).tolist()} m, inertia about the joint frame diag {np.round(pb[4:7], 6).tolist()}"


def _cholesky_params(phi: np.ndarray, tree: Tree) -> np.ndarray:
    """Unconstrained parameters of a consistent `phi`: per body the log-diagonal and lower part of the pseudo-inertia's
    Cholesky factor, per joint parameter its square root."""
    out = []
    for i in range(tree.nb):
        J = pseudo_inertia(phi[10 * i : 10 * i + 10])
        w, V = np.linalg.eigh(J)
        J = (V * np.maximum(w, 1e-9 * max(1e-12, w.max()))) @ V.T  # a hair inside, so the logarithm exists
        L = np.linalg.cholesky(J)
        out += [*np.log(np.diag(L)), *L[np.tril_indices(4, -1)]]
    out += list(np.sqrt(np.maximum(phi[10 * tree.nb :], 0.0)))
    return np.array(out)


def _from_cholesky(theta: torch.Tensor, tree: Tree) -> torch.Tensor:
    """`phi` of the unconstrained parameters of `_cholesky_params` (differentiable)."""
    parts = []
    rows, cols = np.tril_indices(4, -1)
    for i in range(tree.nb):
        t = theta[10 * i : 10 * i + 10]
        L = torch.diag(torch.exp(t[:4]))
        L = L.index_put((torch.as_tensor(rows), torch.as_tensor(cols)), t[4:])
        J = L @ L.T
        sigma, h, m = J[:3, :3], J[:3, 3], J[3, 3]
        inertia = torch.trace(sigma) * torch.eye(3, dtype=theta.dtype) - sigma
        parts.append(
            torch.stack([m, h[0], h[1], h[2], inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1], inertia[0, 2], inertia[1, 2]])
        )
    parts.append(theta[10 * tree.nb :] ** 2)
    return torch.cat(parts)


def consistent_fit(A: np.ndarray, b: np.ndarray, c: float, start: np.ndarray, prior: np.ndarray, reg: np.ndarray, tree: Tree) -> np.ndarray:
    """Minimise the weighted squared equation error plus the prior's pull over consistent `phi` (L-BFGS)."""
    At, bt, regt, priort = (torch.as_tensor(v, dtype=torch.float64) for v in (A, b, reg, prior))
    theta = torch.tensor(_cholesky_params(start, tree), dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([theta], lr=1.0, max_iter=300, tolerance_grad=1e-14, tolerance_change=1e-16, history_size=50,
                            line_search_fn="strong_wolfe")  # fmt: skip

    def closure() -> torch.Tensor:
        opt.zero_grad()
        phi = _from_cholesky(theta, tree)
        loss = (phi @ At @ phi - 2 * bt @ phi + c) / max(c, 1e-300) + ((phi - priort) ** 2 * regt).sum()
        loss.backward()
        return loss

    with torch.enable_grad():
        for _ in range(2):
            opt.step(closure)
    return _from_cholesky(theta.detach(), tree).numpy()


def repair_dead(phi: np.ndarray, dead: np.ndarray, tree: Tree) -> np.ndarray:
    """`phi` with only its `dead` entries (no data move them) changed, as little as it takes to make every body's
    pseudo-inertia positive semidefinite (a penalty on its lowest eigenvalue, L-BFGS); the others are untouched."""
    body_dead = dead[: 10 * tree.nb]
    if not body_dead.any():
        return phi
    base = torch.tensor(phi[: 10 * tree.nb])
    mask = torch.tensor(body_dead)
    start = base[mask].clone()
    d = start.clone().requires_grad_(True)
    scale = float(max(np.max(np.abs(phi[: 10 * tree.nb])), 1e-12))
    opt = torch.optim.LBFGS([d], lr=1.0, max_iter=500, tolerance_grad=1e-16, tolerance_change=1e-20, line_search_fn="strong_wolfe")
    rows = [torch.as_tensor(_pseudo_map(i)) for i in range(tree.nb)]

    def closure() -> torch.Tensor:
        opt.zero_grad()
        full = base.clone()
        full[mask] = d
        loss = 1e-6 * (((d - start) / scale) ** 2).sum()
        for i, R in enumerate(rows):
            J = (R @ full[10 * i : 10 * i + 10]).reshape(4, 4)
            lowest = torch.linalg.eigvalsh(J)[0]
            loss = loss + torch.relu(1e-9 * scale - lowest) ** 2 / scale**2 * 1e6
        loss.backward()
        return loss

    with torch.enable_grad():
        for _ in range(3):
            opt.step(closure)
    out = phi.copy()
    body = out[: 10 * tree.nb]
    body[body_dead] = d.detach().numpy()
    return out


def _pseudo_map(i: int) -> np.ndarray:
    """The linear map `(16, 10)` from a body's ten parameters to its pseudo-inertia, flattened (`pseudo_inertia`)."""
    return np.stack([pseudo_inertia(e).reshape(-1) for e in np.eye(10)], axis=1)


def nearest_consistent(phi: np.ndarray, tree: Tree) -> np.ndarray:
    """`phi` made consistent for a start: masses at least a gram, pseudo-inertias' eigenvalues floored, joint terms >= 0."""
    out = phi.copy()
    for i in range(tree.nb):
        pb = out[10 * i : 10 * i + 10].copy()
        pb[0] = max(pb[0], 1e-3)
        J = pseudo_inertia(pb)
        w, V = np.linalg.eigh(J)
        J = (V * np.maximum(w, 1e-8)) @ V.T
        sigma, h, m = J[:3, :3], J[:3, 3], J[3, 3]
        inertia = np.trace(sigma) * np.eye(3) - sigma
        out[10 * i : 10 * i + 10] = [m, *h, inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1], inertia[0, 2], inertia[1, 2]]
    out[10 * tree.nb :] = np.maximum(out[10 * tree.nb :], 0.0)
    return out
