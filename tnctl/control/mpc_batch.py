"""The MPCs of a batch of episodes rolled out together: one model call per horizon step for all of them.

`MPC._rollout` evaluates, at horizon step k, the nominal plan and the `(k + 1) m` torque perturbations that have left
it (`1 + (k + 1) m` rows). For MPCs with one `mpc_key` (equal models, horizons, sizes and difference steps) the rows of
B episodes go through the model in one call of `B (1 + (k + 1) m)` rows; each MPC then solves its own Gauss-Newton
step and QP from its part (`MPC.solve(x, u_prev, rolled=...)`). The numbers equal each MPC's own rollout to round-off.
"""

from __future__ import annotations

from collections.abc import Hashable, Sequence

import numpy as np
import torch

from tnctl.control.mpc import MPC
from tnctl.estimation.batch import body_key, grouped_step
from tnctl.models.adapted import AdaptedTN
from tnctl.models.rigid import RigidModel


def mpc_key(mpc: MPC) -> Hashable | None:
    """The batch an MPC's rollout can join (None: it rolls out alone): real-time iteration (one Gauss-Newton
    iteration: later ones start from each episode's own QP step), by its model (a Tustin-Net fast path's body, a
    rigid-body model's structure: the head or the parameters go with each MPC, `body_key`), horizon, sizes and difference step."""
    if mpc.config.iterations != 1:
        return None
    return ("mpc", body_key(mpc.dynamics), mpc.horizon, mpc.n_state, mpc.n_input, mpc.config.fd_eps)


def rollout_batch(mpcs: Sequence[MPC], x: np.ndarray, plans: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Predicted states `(B, 2 N n)` and Jacobians `(B, 2 N n, N m)` of the plans `(B, N m)` from the states `x`
    `(B, 2n)`, for MPCs of one `mpc_key`: each row as its MPC's `_rollout(x[i], plans[i])`, to the bit.

    `MPC._rollout` stays the one episode's own path: this one at B = 1 gives its numbers but costs 405 us against its
    334 us (median of 7, this VM), a fifth of a control step's rollout."""
    ref = mpcs[0]
    b, n, m, horizon = len(mpcs), ref.n_state, ref.n_input, ref.horizon
    nv = horizon * m
    mid = np.stack([c._mid_v for c in mpcs])
    step = np.where(plans > mid, -ref.config.fd_eps, ref.config.fd_eps)  # perturb towards the interior
    ub = np.repeat(plans[:, None, :], 1 + nv, axis=1)  # (B, 1 + N m, N m): row 0 nominal, row 1 + j torque j perturbed
    ub[:, ref._rows, ref._cols] += step
    ut = torch.from_numpy(ub.reshape(b, 1 + nv, horizon, m))
    xp = np.empty((b, horizon, n))
    jac = np.zeros((b, horizon * n, nv))  # blocks above the diagonal stay zero (causality)
    # Fast paths of one net go each with its own head, rigid-body models each with its own parameters (an adaptive
    # MPC's are its jUKF's latest estimate).
    heads = [c.dynamics for c in mpcs] if isinstance(ref.dynamics, (AdaptedTN, RigidModel)) else None
    with torch.inference_mode():
        xk = torch.from_numpy(np.ascontiguousarray(x, dtype=np.float64))[:, None, :].expand(b, 1 + m, n)
        for k, (rows, grow) in enumerate(zip(ref._rows_per_step, ref._grow, strict=True)):
            out = grouped_step(ref.dynamics, xk, ut[:, :rows, k], heads)
            xk = out.index_select(1, grow)
            o = out.numpy()
            xp[:, k] = o[:, 0]
            cols = rows - 1
            jac[:, k * n : (k + 1) * n, :cols] = ((o[:, 1:] - o[:, :1]) / step[:, :cols, None]).transpose(0, 2, 1)
    return xp.reshape(b, horizon * n), jac
