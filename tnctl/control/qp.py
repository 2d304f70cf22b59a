"""The MPC's QPs: the box-constrained one by a primal-dual active-set method in numpy (a few variables: numpy's
small solves cost microseconds, torch's tens of them), the general one (state bounds, slew limits) by DAQP."""

from __future__ import annotations

import numpy as np

#: Bound violations below this (in the QP's units) count as on the bound: no cycling on round-off.
_QP_TOL = 1e-12


def solve_box_qp(h: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray, max_iter: int = 30) -> tuple[np.ndarray, int, bool]:
    """`min 0.5 z' H z + g' z` subject to `lo <= z <= hi` (H symmetric positive definite, small).

    Primal-dual active set (Hintermueller, Ito & Kunisch 2002): guess which bounds are active
    from the current primal and dual iterates, solve the equality-constrained problem on the free
    variables, repeat until the guess stops changing (then the KKT conditions hold exactly).
    Typically 1-3 solves for MPC-sized problems.

    Args:
        h: `(n, n)`. g, lo, hi: `(n,)`, with `lo <= hi`.
        max_iter: upper bound on linear solves.
    Returns:
        `(z (n,), linear solves, converged)`; if not converged, the last iterate clipped to the box.
    """
    z = np.linalg.solve(h, -g)
    up, low = z > hi, z < lo
    if not (up.any() or low.any()):
        return z, 1, True
    # Per-variable scale of the dual: lam_i / H_ii is how far variable i would move if released.
    dinv = 1.0 / np.diag(h)
    for it in range(2, max_iter + 1):
        free = ~(up | low)
        z = np.where(up, hi, lo)
        if free.any():
            fixed = ~free
            z[free] = np.linalg.solve(h[np.ix_(free, free)], -(g[free] + h[np.ix_(free, fixed)] @ z[fixed]))
        lam = -(h @ z + g)  # multipliers of the active bounds: > 0 at an upper, < 0 at a lower one
        lam[free] = 0.0
        est = z + lam * dinv
        new_up, new_low = est > hi + _QP_TOL, est < lo - _QP_TOL
        if np.array_equal(new_up, up) and np.array_equal(new_low, low):
            return np.clip(z, lo, hi), it, True
        up, low = new_up, new_low
    return np.clip(z, lo, hi), max_iter, False


#: DAQP's settings for the MPC's QPs: primal feasibility to 1e-9 (the default 1e-6 would let a bound on a
#: position, in rad, or a torque increment, in N m, slip by a visible amount); iterations are active-set changes.
DAQP_SETTINGS: dict[str, float | int] = {"primal_tol": 1e-9, "iter_limit": 1000}
#: DAQP's exit flag of an optimal solution (soft optimal, 2, is not used: no constraint is marked soft).
_DAQP_OPTIMAL = 1


def solve_qp(
    h: np.ndarray, g: np.ndarray, lb: np.ndarray, ub: np.ndarray, a: np.ndarray, bl: np.ndarray, bu: np.ndarray
) -> tuple[np.ndarray, int, bool]:
    """`min 0.5 z' H z + g' z` subject to `lb <= z <= ub` and `bl <= A z <= bu` (H symmetric positive definite).

    A dense dual active-set method (DAQP, Arnström, Bemporad & Axehill 2022; chosen over ProxQP on the MPC's
    own QPs, `tools/bench_qp.py`, docs/control.md). Bounds may be infinite (no constraint on that side).

    Args:
        h: `(n, n)`. g, lb, ub: `(n,)` with `lb <= ub`. a: `(p, n)`. bl, bu: `(p,)` with `bl <= bu` (p may be 0).
    Returns:
        `(z (n,), active-set iterations, converged)`. When not converged (infeasible, cycling, iteration limit),
        `z` is whatever the solver left and must not be used: the MPC then falls back to its shifted plan.
    """
    z, _, iterations, ok = solve_qp_duals(h, g, lb, ub, a, bl, bu)
    return z, iterations, ok


def solve_qp_duals(
    h: np.ndarray, g: np.ndarray, lb: np.ndarray, ub: np.ndarray, a: np.ndarray, bl: np.ndarray, bu: np.ndarray
) -> tuple[np.ndarray, np.ndarray, int, bool]:
    """`solve_qp` with the multipliers: `(z (n,), lam (n + p,), iterations, converged)`, `lam` those of the
    bounds then of the rows (> 0 at an upper, < 0 at a lower bound, 0 when inactive), for KKT checks."""
    import daqp  # imported here: the box-only MPC (today's default path) never needs it

    n = h.shape[0]
    # DAQP reads the first n bounds as simple bounds and the rest as rows of A.
    z, _, flag, info = daqp.solve(
        np.ascontiguousarray(h, dtype=float), np.ascontiguousarray(g, dtype=float),
        np.ascontiguousarray(a, dtype=float).reshape(-1, n), np.concatenate([ub, bu]), np.concatenate([lb, bl]),
        **DAQP_SETTINGS,
    )  # fmt: skip
    z = np.asarray(z, dtype=float)
    ok = bool(flag == _DAQP_OPTIMAL and np.all(np.isfinite(z)))
    return z, np.asarray(info["lam"], dtype=float), int(info["iterations"]), ok
