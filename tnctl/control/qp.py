"""The MPC's box-constrained QP: a primal-dual active-set method in numpy (a few variables: numpy's small
solves cost microseconds, torch's tens of them)."""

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
