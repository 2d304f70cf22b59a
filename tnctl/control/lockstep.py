"""Many closed-loop controllers stepped as one (`tnctl.sim.episode.run_episodes`'s `BatchController`).

Each episode keeps its own controller (estimator, MPC, trace), built as for a run alone. Controllers that compute
alike are grouped once, at construction:

- an estimator + MPC (`EstimatorMPC`) without a lead, with a UKF or a jUKF (a Tustin-Net's or a rigid-body
  model's): the group's filters step as one (`tnctl.estimation.batch.UKFBatch`), then the hooks (the jUKF's head or
  physical parameters into its MPC's model, the steady state refreshed on it: all the refreshes in one model call),
  the MPCs' rollouts in one call per horizon step (`tnctl.control.mpc_batch.rollout_batch`: each adaptive MPC's rows
  through its own head or parameters), then each MPC solves its own QP;
- the same with another estimator (the EKF): each estimator steps alone, the rollouts together;
- an MPC on the true state (`FullStateMPC`: the Tustin-Net's or the design model's) without a lead: the rollouts
  together, as above;
- anything else (the LQR, a swing-up's lead, a model of its own): called one at a time, as alone.

Equal keys mean equal models (`tnctl.estimation.batch.model_key`; a Tustin-Net's fast path by its body, the head going
with each MPC; a rigid-body model by its structure, the parameters going with each MPC), so a group's rows can go
through its first member's model. Every episode's numbers equal its run alone to the bit (tests/test_lockstep.py).
"""

from __future__ import annotations

import time
from collections.abc import Hashable, Sequence

import numpy as np
import torch

from tnctl.control.controllers import EstimatorMPC, FullStateMPC, TracedController
from tnctl.control.hooks import PhysicalToModel, PsiToModel, RefreshSteadyState
from tnctl.control.mpc_batch import mpc_key, rollout_batch
from tnctl.estimation.batch import UKFBatch, grouped_step, ukf_key
from tnctl.estimation.jukf import AdaptiveUKF
from tnctl.estimation.physical import PhysicalAdaptiveUKF
from tnctl.estimation.ukf import UKF
from tnctl.models.adapted import AdaptedTN
from tnctl.models.rigid import RigidModel


def _head_hooks(ctrl: EstimatorMPC) -> bool:
    """The hooks leave the MPC's model's body alone: a Tustin-Net fast path's head set from the jUKF, or a rigid-body
    model's parameters from its own (physical) jUKF, then the reference refreshed on it (`tnctl.control.assembly`'s
    adaptive controllers). Its MPC then rolls out with the others on the model, its own head or parameters with it
    (`tnctl.control.mpc_batch.rollout_batch`), and the refreshes go as one model call."""
    model = ctrl.mpc.dynamics
    kinds = tuple(type(h) for h in ctrl.hooks)
    if isinstance(model, AdaptedTN):
        setter: type = PsiToModel
    elif isinstance(model, RigidModel) and isinstance(ctrl.estimator, PhysicalAdaptiveUKF) and ukf_key(ctrl.estimator) is not None:
        setter = PhysicalToModel  # its group's filters share one factor map (`physical_key`); a differentiable one: alone
    else:
        return False
    return (
        kinds in ((setter,), (RefreshSteadyState,), (setter, RefreshSteadyState))
        and all(h.model is model for h in ctrl.hooks if isinstance(h, (PsiToModel, PhysicalToModel)))
        and all(h.estimator is ctrl.estimator for h in ctrl.hooks if isinstance(h, PhysicalToModel))
        and all(h.solver.dynamics is model and h.mpc is ctrl.mpc for h in ctrl.hooks if isinstance(h, RefreshSteadyState))
    )


def _run_hooks(ctrls: Sequence[EstimatorMPC]) -> tuple[float, float]:
    """The hooks of a group's controllers (`_head_hooks`), each controller's in its order: the heads or parameters
    set (a rigid-body model's from all the group's estimates in one call of the factor map), then the steady-state
    refreshes in one model call of all their rows; returns their start and end (wall time, s)."""
    t1 = time.perf_counter()
    refresh: list[RefreshSteadyState] = []
    physical = [h for c in ctrls for h in c.hooks if isinstance(h, PhysicalToModel)]
    if physical:
        f = physical[0].estimator
        with torch.no_grad():
            phis = f.params.phi(torch.stack([h.estimator.x[f.n_state :] for h in physical]))
        for setter, phi in zip(physical, phis, strict=True):
            setter.model.set_parameters(phi)
    for c in ctrls:
        for hook in c.hooks:
            if isinstance(hook, RefreshSteadyState):
                refresh.append(hook)
            elif not isinstance(hook, PhysicalToModel):
                hook()
    if refresh:
        rows = [h.solver.rows(h.u_ss) for h in refresh]
        heads = [h.solver.dynamics for h in refresh]  # one body (`_head_hooks`), each its own head or parameters
        with torch.inference_mode():
            out = grouped_step(heads[0], torch.stack([r[0] for r in rows]), torch.stack([r[1] for r in rows]), heads)
        for h, o in zip(refresh, out.numpy(), strict=True):
            h.take(h.solver.step_from(h.u_ss, o)[0])
    return t1, time.perf_counter()


def batch_key(ctrl: TracedController) -> Hashable | None:
    """The group a controller steps in (None: it steps alone)."""
    if isinstance(ctrl, EstimatorMPC):
        mk = mpc_key(ctrl.mpc) if ctrl.lead is None else None
        if mk is None:
            return None
        if ctrl.hooks and not _head_hooks(ctrl):
            return None  # hooks that change the MPC's model otherwise: alone
        ek = ukf_key(ctrl.estimator)
        return ("filter-mpc", ek, mk) if ek is not None else ("estimator-mpc", mk)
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
            ests = [c for c in map(self._mpc_controller, g) if isinstance(c, EstimatorMPC)]
            batched = isinstance(first, EstimatorMPC) and ukf_key(first.estimator) is not None  # the group's key has it
            filters = [c.estimator for c in ests if isinstance(c.estimator, (UKF, AdaptiveUKF, PhysicalAdaptiveUKF))]  # all (the key)
            self._ukfs.append(UKFBatch(filters) if batched else None)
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
            est = [c for c in ctrls if isinstance(c, EstimatorMPC)]
            hooked: list[tuple[float, float] | None] = [None] * len(ctrls)
            if est:  # the estimators (together, or each its own: the EKF), then the hooks: the MPCs' models are set
                if ukf is not None:
                    y = torch.stack([c.measured(ys[row[i]]) for c, i in zip(est, members, strict=True)])
                    u = torch.from_numpy(np.stack([c._u_prev for c in est]))
                    ukf.step([self._slot[i] for i in members], u, y)
                else:
                    for c, i in zip(est, members, strict=True):
                        c.estimator.step(torch.from_numpy(c._u_prev), c.measured(ys[row[i]]))
                states = [c.estimate() for c in est]
                hooked = [_run_hooks(est)] * len(est)
            else:
                states = [np.asarray(xs[row[i]], dtype=float) for i in members]
            x = np.stack([s[: c.mpc.n_state] for s, c in zip(states, ctrls, strict=True)])
            plans = np.stack([c.mpc.warm_start() for c in ctrls])
            xp, jac = rollout_batch([c.mpc for c in ctrls], x, plans)
            for r, (i, ctrl, s, h) in enumerate(zip(members, ctrls, states, hooked, strict=True)):
                rolled = (xp[r], jac[r])
                out[i] = ctrl.act(t, s, c0, t0, rolled, h) if isinstance(ctrl, EstimatorMPC) else ctrl.act(t, s, c0, t0, rolled)
        return [out[i] for i in live]
