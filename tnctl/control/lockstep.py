"""Many closed-loop controllers stepped as one (`tnctl.sim.episode.run_episodes`'s `BatchController`).

Each episode keeps its own controller (estimator, MPC, trace), built as for a run alone. Controllers that compute
alike are grouped once, at construction:

- an estimator + MPC (`EstimatorMPC`) with a UKF, no hooks and no lead: the group's UKFs step in one model call
  (`tnctl.estimation.batch.UKFBatch`), their MPCs' rollouts in one call per horizon step
  (`tnctl.control.mpc_batch.rollout_batch`), then each MPC solves its own QP;
- an MPC on the true state (`FullStateMPC`: the Tustin-Net's or the design model's) without a lead: the rollouts
  together, as above;
- anything else (the LQR, the EKF, the jUKF, a swing-up's lead, a model of its own): called one at a time, as alone.

Equal keys mean equal models (`tnctl.estimation.batch.model_key`), so a group's rows can go through its first
member's model. Every episode's numbers equal its run alone to round-off (tests/test_lockstep.py).
"""

from __future__ import annotations

import time
from collections.abc import Hashable, Sequence

import numpy as np
import torch

from tnctl.control.controllers import EstimatorMPC, FullStateMPC, TracedController
from tnctl.control.mpc_batch import mpc_key, rollout_batch
from tnctl.estimation.batch import UKFBatch, ukf_key
from tnctl.estimation.ukf import UKF


def batch_key(ctrl: TracedController) -> Hashable | None:
    """The group a controller steps in (None: it steps alone)."""
    if isinstance(ctrl, EstimatorMPC):
        if ctrl.hooks or ctrl.lead is not None:
            return None
        ek, mk = ukf_key(ctrl.estimator), mpc_key(ctrl.mpc)
        return None if ek is None or mk is None else ("ukf-mpc", ek, mk)
    if isinstance(ctrl, FullStateMPC):
        mk = mpc_key(ctrl.mpc) if ctrl.lead is None else None
        return None if mk is None else ("mpc", mk)
    return None


class Lockstep:
    """The controllers of a batch of episodes, stepped together where they compute alike (module docstring).

    Args:
        controllers: one per episode, each as `tnctl.experiments.closed_loop.build_controller` makes it.
    Attributes:
        groups: the indices of the controllers stepped together, one list per group of two or more.
    """

    def __init__(self, controllers: Sequence[TracedController]) -> None:
        self.controllers = list(controllers)
        by_key: dict[Hashable, list[int]] = {}
        for i, c in enumerate(self.controllers):
            key = batch_key(c)
            if key is not None:
                by_key.setdefault(key, []).append(i)
        self.groups = [g for g in by_key.values() if len(g) > 1]  # the rest step alone
        self._group_of = {i: gi for gi, g in enumerate(self.groups) for i in g}
        self._ukfs: list[UKFBatch | None] = []
        for g in self.groups:
            first = self.controllers[g[0]]
            filters = [self._mpc_controller(i) for i in g] if isinstance(first, EstimatorMPC) else []
            ukfs = [c.estimator for c in filters if isinstance(c, EstimatorMPC) and isinstance(c.estimator, UKF)]
            self._ukfs.append(UKFBatch(ukfs) if ukfs else None)
        self._slot = {i: j for g in self.groups for j, i in enumerate(g)}

    def _mpc_controller(self, i: int) -> EstimatorMPC | FullStateMPC:
        c = self.controllers[i]
        assert isinstance(c, (EstimatorMPC, FullStateMPC))  # a grouped one (batch_key)
        return c

    def reset(self) -> None:
        for c in self.controllers:
            c.reset()

    def __call__(self, t: float, live: Sequence[int], ys: Sequence[np.ndarray], xs: Sequence[np.ndarray]) -> list[np.ndarray]:
        """The torques `(m,)` of the episodes `live` (indices into `controllers`) at time `t`, from their measured
        positions `ys` and true states `xs`."""
        out: dict[int, np.ndarray] = {}
        parts: dict[int, list[int]] = {}
        row = {i: r for r, i in enumerate(live)}
        for i in live:
            gi = self._group_of.get(i)
            if gi is None:
                out[i] = self.controllers[i](t, ys[row[i]], xs[row[i]])
            else:
                parts.setdefault(gi, []).append(i)
        for gi, members in parts.items():
            c0, t0 = time.thread_time(), time.perf_counter()
            ctrls = [self._mpc_controller(i) for i in members]
            ukf = self._ukfs[gi]
            if ukf is not None:
                est = [c for c in ctrls if isinstance(c, EstimatorMPC)]
                y = torch.stack([c.measured(ys[row[i]]) for c, i in zip(est, members, strict=True)])
                u = torch.from_numpy(np.stack([c._u_prev for c in est]))
                ukf.step([self._slot[i] for i in members], u, y)
                states = [c.estimate() for c in est]
            else:
                states = [np.asarray(xs[row[i]], dtype=float) for i in members]
            x = np.stack([s[: c.mpc.n_state] for s, c in zip(states, ctrls, strict=True)])
            plans = np.stack([c.mpc.warm_start() for c in ctrls])
            xp, jac = rollout_batch([c.mpc for c in ctrls], x, plans)
            for r, (i, c, s) in enumerate(zip(members, ctrls, states, strict=True)):
                out[i] = c.act(t, s, c0, t0, (xp[r], jac[r]))
        return [out[i] for i in live]
