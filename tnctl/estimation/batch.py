"""Many filters stepped as one: the UKFs (or jUKFs) of a batch of episodes that share a model, in one call per step.

A lockstep batch of closed-loop episodes (`tnctl.control.lockstep`) steps its estimators together. UKFs on equal
models, with equal sigma points, process noise and wrapping, are one batch: their sigma points go through the model
in one call of `B (2n' + 1)` rows (n' the filter's dimension), the unscented transform and the position update run
on `(B, ...)` tensors, and each filter then takes its own posterior (`FilterBase.accept`: rejected measurements and
roll-backs per filter, as alone). A Tustin-Net's adaptive UKFs adapting the same head entries are one batch the same
way, their structured prediction one call (`AdaptiveUKF.predict_many`), and so are a rigid-body model's adaptive UKFs
adapting the same quantities (`PhysicalAdaptiveUKF.predict_many`: each sigma point its own parameters). Each filter's
numbers equal its own `step` to the bit: products are batched per filter, on operands placed as a filter's own would
be (`tnctl.aligned`).

`model_key` says when two models compute the same step: a torch model by the bytes of its weights (a Tustin-Net's fast
path, `AdaptedTN`, also by its head; `body_key` without it, or without a rigid-body model's parameters), a
disturbance-augmented model by its model's and the correlation, the design models by their parameters or plant spec;
any other model only by identity.
"""

from __future__ import annotations

import hashlib
from collections.abc import Hashable, Sequence
from typing import Any

import numpy as np
import torch

from tnctl.estimation.disturbance import DisturbedModel
from tnctl.estimation.jukf import AdaptiveUKF
from tnctl.estimation.physical import PhysicalAdaptiveUKF
from tnctl.estimation.ukf import UKF
from tnctl.estimation.unscented import unscented_transform
from tnctl.estimation.update import position_update
from tnctl.models.adapted import AdaptedTN
from tnctl.models.rigid import RigidModel
from tnctl.sim.dynamics import AnalyticDynamics, MujocoDynamics


def _digest(*tensors: torch.Tensor) -> str:
    h = hashlib.sha1()
    for t in tensors:
        h.update(repr((tuple(t.shape), t.dtype)).encode())
        h.update(t.detach().contiguous().numpy().tobytes())
    return h.hexdigest()


def grouped_step(model: Any, x: torch.Tensor, u: torch.Tensor, heads: Sequence[Any] | None = None) -> torch.Tensor:
    """`(G, R, 2n), (G, R, m) -> (G, R, 2n)`: G groups of rows through `model` in one call, each as `model.step(x[g],
    u[g])` gives it: the model's own `step_groups` where it has one (a Tustin-Net's fast path, to the bit; with
    `heads`, group g through `heads[g]`, fast paths of one net with heads of their own), else its `step` on the
    stacked rows (a model that computes row by row, as the rigid-body model's numpy path does, gives the same bits;
    one with products over rows, to round-off). With `heads` of rigid-body models (one `body_key`, each its own
    parameters: the adaptive MPCs' copies), group g goes through `heads[g]`'s parameters, row by row as its `step`."""
    if isinstance(model, AdaptedTN):
        return model.step_groups(x, u, heads)
    if heads is not None and isinstance(model, RigidModel):
        g, r = x.shape[:2]
        phi = torch.from_numpy(np.stack([h._phi_np for h in heads]))[:, None, :].expand(g, r, -1)
        return model.step_with_params(x.reshape(g * r, -1), u.reshape(g * r, -1), phi.reshape(g * r, -1)).reshape(g, r, -1)
    groups = getattr(model, "step_groups", None)
    if groups is not None:
        return groups(x, u)
    g, r = x.shape[:2]
    return model.step(x.reshape(g * r, -1), u.reshape(g * r, -1)).reshape(g, r, -1)


def model_key(model: Any) -> Hashable:
    """Equal keys: the two models' `step` gives the same numbers on the same rows. A torch module (a Tustin-Net, a
    rigid-body or residual model) by its type, config and weights; a Tustin-Net's fast path by its net and head; a
    disturbance-augmented model by its model and correlation; the design models by their physical parameters (the
    Lagrangian one) or the plant spec they were compiled from (MuJoCo's); anything else by identity."""
    if isinstance(model, AdaptedTN):
        return ("adapted", model_key(model.tn), _digest(model.psi))
    if isinstance(model, DisturbedModel):
        return ("disturbed", model_key(model.model), _digest(model.rho))
    if isinstance(model, AnalyticDynamics):
        return ("analytic", repr(model.model.params), model.dt, model.substeps)
    if isinstance(model, MujocoDynamics):
        return ("mujoco", repr(model.spec), model.dt)
    if isinstance(model, torch.nn.Module):
        state = model.state_dict()
        return (type(model).__qualname__, repr(getattr(model, "config", None)), tuple(state), _digest(*state.values()))
    return ("object", id(model))


def body_key(model: Any) -> Hashable:
    """`model_key` without a Tustin-Net fast path's head or a rigid-body model's parameters: models that differ at most
    in those (the adaptive MPCs of a batch, each its own jUKF's estimate) step together with `grouped_step(...,
    heads=)`."""
    if isinstance(model, AdaptedTN):
        return ("adapted body", model_key(model.tn))
    if isinstance(model, RigidModel):
        return ("rigid body", repr(model.config))
    return model_key(model)


def ukf_key(f: Any) -> Hashable | None:
    """The batch a filter can be stepped in (None: it steps alone): a plain UKF, not differentiable, by its model,
    sigma points, process noise and wrapping; a Tustin-Net's adaptive UKF (`jukf_key`)."""
    if type(f) is AdaptiveUKF:
        return jukf_key(f)
    if type(f) is PhysicalAdaptiveUKF:
        return physical_key(f)
    if type(f) is not UKF or f.differentiable:
        return None
    pts = f.points
    speed = () if f._q_speed is None else (_digest(f._q_speed),)
    return ("ukf", model_key(f.dynamics), f.n, _digest(pts.Wm, pts.Wc, pts.scale, f.Q), *speed, f.wrap, f.angular)


def jukf_key(f: AdaptiveUKF) -> Hashable | None:
    """A Tustin-Net's adaptive UKF by its net, the head entries it adapts and where they start, its sigma points,
    noises and wrapping (None: differentiable, it steps alone)."""
    if f.differentiable:
        return None
    pts = f.points
    speed = () if f._q_speed is None else (_digest(f._q_speed),)
    tensors = _digest(pts.Wm, pts.Wc, pts.scale, f.Q, f.psi0, f.index)
    return ("jukf", model_key(f.model), f.n, tensors, float(f._q_psi), *speed, f.wrap, f.angular)


def physical_key(f: PhysicalAdaptiveUKF) -> Hashable | None:
    """A rigid-body model's adaptive UKF by its model, the quantities it adapts, its sigma points, noises and wrapping
    (None: differentiable, it steps alone)."""
    if f.differentiable:
        return None
    pts = f.points
    speed = () if f._q_speed is None else (_digest(f._q_speed),)
    return ("physical jukf", model_key(f.model), f.params.names, f.n, _digest(pts.Wm, pts.Wc, pts.scale, f.Q), *speed, f.wrap, f.angular)


class UKFBatch:
    """Filters with one `ukf_key` (UKFs, or adaptive UKFs), stepped together.

    Args:
        filters: the filters (equal `ukf_key`); their measurement noises R may differ.
    """

    def __init__(self, filters: Sequence[UKF | AdaptiveUKF | PhysicalAdaptiveUKF]) -> None:
        self.filters = list(filters)
        f = self.filters[0]
        self._f = f
        self._R = torch.stack([g.R for g in self.filters])
        self._last: tuple[tuple[int, ...], torch.Tensor, list[torch.Tensor]] | None = None

    def _predict(self, x: torch.Tensor, P: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The priors `(b, n), (b, n, n)` of the posteriors `x`, `P` under torques `u` `(b, m)`, each as its filter's
        own `predict`."""
        f = self._f
        if isinstance(f, (AdaptiveUKF, PhysicalAdaptiveUKF)):
            return f.predict_many(x, P, u)
        b, s = x.shape[0], f.points.num_sigmas()
        sig = f.points.sigma_points(x, P)  # (b, S, n)
        prop = grouped_step(f.dynamics, sig, u[:, None, :].expand(b, s, u.shape[-1]))
        # UKF.predict, batched: the same transform with each filter's own speed-scaled noise
        return unscented_transform(prop, f.points.Wm, f.points.Wc, f.process_noise(x), f.mean_fn, f.residual_fn)

    def step(self, members: Sequence[int], u: torch.Tensor, y: torch.Tensor) -> None:
        """Step the filters `members` (indices into `filters`) with torques `u` `(b, m)` and angles `y` `(b, n_dof)`,
        as each one's `step(u[i], y[i])`."""
        f = self._f
        fs = [self.filters[i] for i in members]
        with torch.no_grad():
            # The covariances as the last step left them, if it did (a jUKF's are 206 x 206: stacking them is no
            # small part of the step), else stacked.
            last = self._last
            same = last is not None and last[0] == tuple(members) and all(g.P is p for g, p in zip(fs, last[2], strict=True))
            P = last[1] if same and last is not None else None
            if last is not None and not same:  # an episode left: its filter lets go of the batch's covariances
                for i, p in zip(last[0], last[2], strict=True):
                    if self.filters[i].P is p:
                        self.filters[i].P = p.clone()
            xm, Pm = self._predict(torch.stack([g.x for g in fs]), torch.stack([g.P for g in fs]) if P is None else P, u)
            measured = torch.isfinite(y).all(-1)
            R = self._R if len(fs) == len(self.filters) else self._R[list(members)]
            xu, Pu = position_update(xm, Pm, torch.where(measured[:, None], y, 0.0), R, f.wrap, f._wrap_mask, each=True)
            every = bool(measured.all())
            xn = xu if every else torch.where(measured[:, None], xu, xm)
            Pn = Pu if every else torch.where(measured[:, None, None], Pu, Pm)
            finite = torch.isfinite(xn.sum(-1) + Pn.diagonal(dim1=-2, dim2=-1).sum(-1))
            given = list(Pn)
            for g, xi, Pi, mi, fi in zip(fs, xn, given, measured.tolist(), finite.tolist(), strict=True):
                g.accept(xi, Pi, mi, fi)
            self._last = (tuple(members), Pn, given)
