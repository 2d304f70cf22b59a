"""Training windows and the loss: the model built for a dataset, the split as tensors, sampled windows, their start
states and the paper's loss.

A window is `window` steps of one episode's measured angles and torques; its start state follows
`TrainConfig.init` (the rules and their measured trade-offs: `tnctl.learning.training`'s docstring).

Kept as one module: every function here turns a dataset into one window's loss, and they share its tensors.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any, NotRequired, TypedDict

import numpy as np
import torch

from tnctl.estimation.smoothing import SmootherConfig, rts_smooth
from tnctl.learning.data import Dataset
from tnctl.learning.train_config import DEFAULT_HIDDEN, TrainConfig
from tnctl.models.baselines import ESNConfig, ESNModel, LSTMConfig, LSTMModel, MLPConfig, NextStateMLP
from tnctl.models.checkpoint import AnyModel, arch_of
from tnctl.models.residual import ResidualConfig, ResidualTN
from tnctl.models.rigid import RigidModel
from tnctl.models.tustin import TustinConfig, TustinNet
from tnctl.sim.errors import ConfigError


# -- model construction -----------------------------------------------------------------------------
class _PlantFields(TypedDict):
    """The config fields every architecture takes from the dataset's plant."""

    n_dof: int
    n_u: int
    dt: float
    torque_scale: tuple[float, ...]
    angular: tuple[bool, ...] | None


def dataset_angular(ds: Dataset) -> tuple[bool, ...] | None:
    """Which of the dataset's positions are angles (its mechanism record's `angular`); None: every one, as on
    every mechanism of hinges and every dataset from before slides were in scope."""
    mask = ds.mechanism.get("angular")
    return None if mask is None else tuple(bool(a) for a in mask)


def dataset_sizes(ds: Dataset) -> tuple[int, int]:
    """(joints n, actuators m) of a dataset, from its arrays: measurements `(E, T+1, n)`, torques `(E, T, m)`."""
    return int(ds.measurement.shape[-1]), int(ds.torque.shape[-1])


def torque_limits(ds: Dataset) -> tuple[float, ...]:
    """The dataset's torque normalisation, one value per torque column (`ConfigError` if its plant gives another count)."""
    limits = tuple(ds.torque_scale())
    m = dataset_sizes(ds)[1]
    if len(limits) != m:
        raise ConfigError(f"dataset has {m} torque columns but its plant gives {len(limits)} torque limits {list(limits)}")
    return limits


def new_model(cfg: TrainConfig, ds: Dataset, prior: RigidModel | None = None) -> AnyModel:
    """A freshly initialised model of `cfg.arch` for the dataset's plant (joints, actuators, torque limits, dt), seeded;
    with a `prior` (an identified rigid-body model), the residual model: a Tustin-Net correcting it."""
    torch.manual_seed(cfg.seed)  # nn.Module init draws from the global generator; reseed right before
    n, m = dataset_sizes(ds)
    common: _PlantFields = {"n_dof": n, "n_u": m, "dt": ds.dt, "torque_scale": torque_limits(ds), "angular": dataset_angular(ds)}
    model: AnyModel
    hidden = cfg.hidden or DEFAULT_HIDDEN[cfg.arch]
    if prior is not None:
        if cfg.arch != "tn":
            raise ConfigError(
                f"a residual model corrects the rigid-body model with a Tustin-Net (TrainConfig.arch tn), not TrainConfig.arch {cfg.arch}"
            )
        model = ResidualTN(ResidualConfig(hidden=hidden, **common, prior=prior.config.to_dict()), copy.deepcopy(prior))
    elif cfg.arch == "tn":
        model = TustinNet(TustinConfig(hidden=hidden, **common))
    elif cfg.arch == "mlp":
        model = NextStateMLP(MLPConfig(hidden=hidden, **common))
    elif cfg.arch == "lstm":
        model = LSTMModel(LSTMConfig(hidden=hidden, warmup=cfg.warmup, **common))
    else:
        model = ESNModel(ESNConfig(hidden=hidden, warmup=cfg.warmup, seed=cfg.seed, **common))
    return model


def _copy_for(init_from: AnyModel, cfg: TrainConfig, ds: Dataset) -> AnyModel:
    """A trainable copy of `init_from`, refused (`ConfigError`) where it does not fit `cfg` and the dataset."""
    arch = arch_of(init_from)
    if isinstance(init_from, RigidModel):
        raise ConfigError(
            "the model to start from is an identified rigid-body model; its parameters come from identification, not training"
        )
    c = init_from.config
    if arch != cfg.arch and not (arch == "residual" and cfg.arch == "tn"):  # a residual model's net is a Tustin-Net
        raise ConfigError(f"the model to start from is a {arch!r} model, not TrainConfig.arch {cfg.arch!r}")
    n, m = dataset_sizes(ds)
    if c.n_dof != n or not math.isclose(c.dt, ds.dt):
        raise ConfigError(f"the model to start from has {c.n_dof} DOF at dt {c.dt}, the dataset {n} DOF at dt {ds.dt}")
    if init_from.n_u != m:
        raise ConfigError(f"the model to start from has {init_from.n_u} actuators, the dataset {m} torque columns")
    if (c.angular or None) != dataset_angular(ds):
        raise ConfigError(f"the model to start from: its joint kinds (angular {c.angular}) are not the dataset's ({dataset_angular(ds)})")
    if not np.allclose(c.torque_scale, torque_limits(ds)):
        raise ConfigError(
            f"the model to start from: its torque limits {list(c.torque_scale)} are not the dataset's {list(torque_limits(ds))}"
        )
    if cfg.hidden and cfg.hidden != c.hidden:
        raise ConfigError(f"the model to start from has hidden width {c.hidden}, not TrainConfig.hidden {cfg.hidden}")
    model = copy.deepcopy(init_from).float()
    model.train()
    for p in model.parameters():
        p.requires_grad_(True)
    return model


# -- windows ----------------------------------------------------------------------------------------
def ls_initial_state(theta: torch.Tensor, dt: float, half: int) -> torch.Tensor:
    """Angle and velocity at every sample from a local quadratic least-squares fit.

    Args:
        theta: `(..., T, n)` measured angles.
        dt: sampling time, s.
        half: the fit uses the `2 half + 1` samples centred on each sample.
    Returns:
        `(..., T - 2 half, 2n)`: the states at samples `half .. T - half - 1`.
    """
    j = torch.arange(-half, half + 1, dtype=torch.float64)
    # Savitzky-Golay weights for a quadratic: value and first derivative at the centre.
    vand = torch.stack([torch.ones_like(j), j, j * j], dim=1)
    pinv = torch.linalg.pinv(vand)
    c0, c1 = pinv[0].to(theta.dtype), (pinv[1] / dt).to(theta.dtype)
    win = theta.unfold(-2, 2 * half + 1, 1)  # (..., T - 2 half, n, 2 half + 1)
    return torch.cat([win @ c0, win @ c1], dim=-1)


#: A smoothed position this far from its measurement (rad, or m on a slide; the measurement noise is a few mrad)
#: says the smoother diverged: a model far outside its data (a fast swing) can blow up while staying finite.
SMOOTH_TOL = 0.1


@dataclass
class SplitTensors:
    """One split's measured data as tensors, and its start states for the chosen rule.

    Attributes:
        y: `(E, S + 1, n)` measured angles.
        u: `(E, S, m)` applied torques (m actuators).
        x0: `(E, S + 1, 2n)` start state at each sample (NaN where the rule cannot be applied).
        kind: `(E,)` episode kind.
    """

    y: torch.Tensor
    u: torch.Tensor
    x0: torch.Tensor
    kind: torch.Tensor

    @classmethod
    def from_dataset(cls, ds: Dataset, which: str, cfg: TrainConfig, dtype: torch.dtype) -> SplitTensors:
        s_y, s_u = ds.split(which)
        y = torch.as_tensor(ds.measurement[:, s_y], dtype=torch.float64)
        u = torch.as_tensor(ds.torque[:, s_u], dtype=torch.float64)
        x0 = torch.full((*y.shape[:2], 2 * y.shape[-1]), float("nan"), dtype=torch.float64)
        if cfg.init in ("ls", "fit", "smooth"):
            h = cfg.init_half
            x0[:, h : y.shape[1] - h] = ls_initial_state(y, ds.dt, h)
        else:
            x0[:, :-1] = torch.cat([y[:, :-1], (y[:, 1:] - y[:, :-1]) / ds.dt], dim=-1)
        return cls(y.to(dtype), u.to(dtype), x0.to(dtype), torch.as_tensor(ds.kind))

    @torch.no_grad()
    def smooth(self, model: TustinNet, cfg: SmootherConfig) -> int:
        """Replace `x0` by the model's RTS-smoothed states; an episode whose smoother diverged (a non-finite state, or
        a position `SMOOTH_TOL` or more from its measurement anywhere) keeps its previous start states. Returns how
        many did."""
        step = copy.deepcopy(model).double().step
        xs = rts_smooth(step, self.y, self.u, cfg).to(self.x0.dtype)
        n = self.y.shape[-1]
        # NaN compares False: a non-finite episode fails this too
        ok = ((xs[..., :n] - self.y.to(xs.dtype)).abs() < SMOOTH_TOL).all(dim=2).all(dim=1) & torch.isfinite(xs).all(dim=2).all(dim=1)
        self.x0[ok] = xs[ok]
        return int((~ok).sum())

    def valid_starts(self, window: int, past: int, behind: int = 0) -> tuple[int, int]:
        """[lo, hi] of window starts whose window, `past` samples, and start-state guess `behind` samples earlier lie in the split."""
        ok = torch.isfinite(self.x0[0, :, 0]).nonzero().flatten()
        lo = max(int(ok.min()) + behind, past)
        hi = min(int(ok.max()) + behind, self.u.shape[1] - window)
        if hi < lo:
            raise ConfigError(f"split of {self.u.shape[1]} steps is too short for windows of {window} steps (+{past} before)")
        return lo, hi


def sample_windows(
    split: SplitTensors, n: int, window: int, past: int, weights: tuple[float, ...], gen: torch.Generator, behind: int = 0
) -> tuple[torch.Tensor, torch.Tensor]:
    """`n` (episode, start) pairs: a kind by weight (among kinds present), an episode, a start, all uniform."""
    lo, hi = split.valid_starts(window, past, behind)
    present = torch.tensor([float(w) if bool((split.kind == i).any()) else 0.0 for i, w in enumerate(weights)], dtype=torch.float64)
    if present.sum() <= 0:
        present = torch.tensor([1.0 if bool((split.kind == i).any()) else 0.0 for i in range(len(weights))], dtype=torch.float64)
    kinds = torch.multinomial(present, n, replacement=True, generator=gen)
    ep = torch.empty(n, dtype=torch.long)
    for i in range(len(weights)):
        mask = kinds == i
        if mask.any():
            members = (split.kind == i).nonzero().flatten()
            ep[mask] = members[torch.randint(len(members), (int(mask.sum()),), generator=gen)]
    start = torch.randint(lo, hi + 1, (n,), generator=gen)
    return ep, start


def _torque_constant(u: torch.Tensor, ep: torch.Tensor, start: torch.Tensor, half: int) -> torch.Tensor:
    """`(B,)` True where the torque is the same over the `2 half` steps around the start (the centred fit's span)."""
    idx = (start[:, None] + torch.arange(-half, half)).clamp(0, u.shape[1] - 1)
    span = u[ep[:, None], idx]
    return (span == span[:, :1]).all(dim=2).all(dim=1)


class WindowBatch(TypedDict):
    """A batch of windows (`gather`; `start_states` may move the start and add a burn-in of `skip` steps)."""

    x_guess: torch.Tensor
    smooth: torch.Tensor
    smooth_guess: torch.Tensor
    y_fit: torch.Tensor
    u_fit: torch.Tensor
    x0: torch.Tensor
    theta_past: torch.Tensor
    u_past: torch.Tensor
    u: torch.Tensor
    target: torch.Tensor
    kind: torch.Tensor
    skip: NotRequired[int]


def gather(
    split: SplitTensors, ep: torch.Tensor, start: torch.Tensor, window: int, past: int, behind: int = 0, half: int = 3
) -> WindowBatch:
    """Window tensors: `x0 (B, 2n)`, `theta_past (B, past+1, n)`, `u_past (B, past, m)`, `u (B, L, m)`, `target (B, L, n)`,
    and for the start-state fit `x_guess (B, 2n)` `behind` samples before the start, `y_fit (B, behind+1, n)`,
    `u_fit (B, behind, m)` (the measurements and torques from there to the start), and `smooth (B,)`: the torque is
    constant over the `2 half` steps around the start."""
    steps = torch.arange(window)
    pidx = torch.arange(-past, 1)
    fidx = torch.arange(-behind, 1)
    return {
        "x_guess": split.x0[ep, start - behind],
        "smooth": _torque_constant(split.u, ep, start, half),
        "smooth_guess": _torque_constant(split.u, ep, start - behind, half),
        "y_fit": split.y[ep[:, None], start[:, None] + fidx],
        "u_fit": split.u[ep[:, None], start[:, None] + fidx[:-1]],
        "x0": split.x0[ep, start],
        "theta_past": split.y[ep[:, None], start[:, None] + pidx],
        "u_past": split.u[ep[:, None], start[:, None] + pidx[:-1]] if past else split.u[:, :0][ep],
        "u": split.u[ep[:, None], start[:, None] + steps],
        "target": split.y[ep[:, None], start[:, None] + steps + 1],
        "kind": split.kind[ep],
    }


@torch.no_grad()
def fit_initial_state(
    model: TustinNet,
    x0: torch.Tensor,
    y: torch.Tensor,
    u: torch.Tensor,
    iterations: int = 2,
    eps: float = 1e-3,
    return_start: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The model's estimate of the state at the end of a measured stretch (a moving-horizon fit).

    The state at the stretch's first sample is fitted by Gauss-Newton so that the model's own prediction over
    the stretch, driven by the recorded torques, matches the measured angles in least squares; the Jacobian
    comes from finite differences of the same batched rollout. The fitted state is then predicted to the end.
    (An offset-and-ramp Jacobian is not good enough: the plant's fast damping mode, about -33 1/s near upright,
    forgets a velocity error within a few steps.)

    Args:
        model: a state model (`rollout`).
        x0: `(B, 2n)` first guess of the state at the first sample.
        y: `(B, K+1, n)` measured angles of the stretch.
        u: `(B, K, m)` torques between them.
        return_start: return the fitted state at the first sample instead.
    Returns:
        `(B, 2n)`: the estimated state at the last sample (or the first), and `(B,)` the RMS angle residual.
    """
    b, m = x0.shape  # m = 2n: the fitted state's entries (not the actuators)
    n = model.n_dof
    scale = torch.tensor([eps] * n + [eps * model.config.omega_scale / model.config.theta_scale] * n, dtype=x0.dtype)
    basis = torch.diag(scale)
    u_rep = u.repeat(m + 1, 1, 1)
    ridge = 1e-9 * torch.eye(m, dtype=x0.dtype)
    best_cost = torch.full((b,), float("inf"), dtype=x0.dtype)
    best_end = x0.clone()
    best_start = x0.clone()
    for it in range(iterations + 1):
        last = it == iterations
        xs = x0 if last else torch.cat([x0, *(x0 + basis[i] for i in range(m))])
        states = model.rollout(xs, u if last else u_rep)
        r = y - states[:b, :, :n]
        # Gauss-Newton can overshoot where the model is still poor (fast, chaotic swings): keep each window's best.
        cost = torch.nan_to_num((r * r).sum(dim=(1, 2)), nan=float("inf"))
        better = cost < best_cost
        best_cost = torch.where(better, cost, best_cost)
        best_end = torch.where(better[:, None], states[:b, -1], best_end)
        best_start = torch.where(better[:, None], x0, best_start)
        if last:
            break
        th = states[..., :n].reshape(m + 1, b, -1)  # (m+1, B, (K+1) n)
        jac = ((th[1:] - th[0]) / scale[:, None, None]).permute(1, 2, 0)  # (B, (K+1) n, m)
        jt = jac.transpose(1, 2)
        # A window the model has blown up on (inf or NaN sensitivities) has no step: it keeps its best start.
        sol, info = torch.linalg.solve_ex(jt @ jac + ridge, jt @ r.reshape(b, -1, 1))
        dx = torch.where((info == 0)[:, None], sol[..., 0], torch.zeros_like(x0))
        x0 = x0 + torch.nan_to_num(dx)
    if return_start:
        return best_start, torch.sqrt(best_cost / y[0].numel())
    return best_end, torch.sqrt(best_cost / y[0].numel())


def start_states(model: AnyModel, batch: WindowBatch, cfg: TrainConfig, stage: int | None = None) -> WindowBatch:
    """Replace the batch's `x0` by the model's fitted estimate when `cfg.init == "fit"` (state models only,
    not during the bootstrap stages; `stage=None` means after them)."""
    if stage is not None and stage < cfg.bootstrap_stages:
        return batch
    if cfg.init == "profile" and isinstance(model, TustinNet):
        # the window grows by the burn-in; its first state is fitted to the whole window's measurements
        y_all = torch.cat([batch["y_fit"], batch["target"]], dim=1)
        u_all = torch.cat([batch["u_fit"], batch["u"]], dim=1)
        x0 = batch["x_guess"].clone()
        rows = (~batch["smooth_guess"] | cfg.profile_all).nonzero().flatten()
        if len(rows):
            x0[rows], _ = fit_initial_state(model, x0[rows], y_all[rows], u_all[rows], iterations=cfg.profile_iterations, return_start=True)
        return {**batch, "x0": x0, "u": u_all, "target": y_all[:, 1:]}
    if cfg.init == "fit" and isinstance(model, TustinNet) and cfg.fit_grad:
        # start at the burn-in's first sample, fitted to the burn-in; the burn-in is rolled with the gradient
        # (the window's start state is the model's own prediction) and excluded from the loss via `skip`
        x0 = batch["x_guess"].clone()
        rows = (~batch["smooth_guess"]).nonzero().flatten()
        if len(rows):
            fitted, resid = fit_initial_state(model, x0[rows], batch["y_fit"][rows], batch["u_fit"][rows], return_start=True)
            ok = resid <= cfg.fit_max_residual
            x0[rows[ok]] = fitted[ok]
        u_all = torch.cat([batch["u_fit"], batch["u"]], dim=1)
        return {**batch, "x0": x0, "u": u_all, "skip": batch["u_fit"].shape[1]}
    if cfg.init == "fit" and isinstance(model, TustinNet):
        x0 = batch["x0"].clone()
        rows = (~batch["smooth"]).nonzero().flatten()
        if len(rows):
            fitted, resid = fit_initial_state(model, batch["x_guess"][rows], batch["y_fit"][rows], batch["u_fit"][rows])
            # where the model cannot follow the burn-in (residual far above the measurement noise) its fit is
            # worse than no model: keep the centred fit there (this stops a poor model feeding itself poor starts)
            ok = resid <= cfg.fit_max_residual
            x0[rows[ok]] = fitted[ok]
        batch = {**batch, "x0": x0}
    return batch


def predict(model: AnyModel, batch: WindowBatch) -> torch.Tensor:
    """Predicted angles `(B, L, n)` of any tnctl model on a window batch (after a burn-in of `skip` steps if given)."""
    if isinstance(model, TustinNet | RigidModel):
        return model.rollout(batch["x0"], batch["u"])[:, 1 + int(batch.get("skip", 0)) :, : model.n_dof]
    return model.predict(batch["theta_past"], batch["u_past"], batch["u"])


def position_error_terms(
    theta_hat: torch.Tensor, theta: torch.Tensor, angular: tuple[bool, ...] | None = None, length_scale: float = 1.0
) -> torch.Tensor:
    """Per-entry loss terms `(..., n)`: `4 sin^2(d / 2)` on an angle, `(d / length_scale)^2` on a slide's length
    (`angular`: per joint, None every joint a hinge; the small-error limits agree, see the module docstring)."""
    d = theta_hat - theta
    terms = 4.0 * torch.sin(0.5 * d) ** 2
    if angular is None or all(angular):
        return terms
    mask = torch.tensor(angular, dtype=torch.bool, device=d.device)
    return torch.where(mask, terms, (d * (1.0 / length_scale)) ** 2)


def model_positions(model: Any) -> tuple[tuple[bool, ...] | None, float]:
    """A model's `(angular, length_scale)` from its config (`(None, 1.0)`: every joint a hinge)."""
    cfg = getattr(model, "config", None)
    return getattr(cfg, "angular", None), float(getattr(cfg, "length_scale", 1.0))


def paper_loss(
    theta_hat: torch.Tensor, theta: torch.Tensor, angular: tuple[bool, ...] | None = None, length_scale: float = 1.0
) -> torch.Tensor:
    """`mean 2 (1 - cos(theta_hat - theta))`, evaluated as `mean 4 sin^2(d / 2)` (same value, float32-safe);
    a slide's entries `(d / length_scale)^2` (`position_error_terms`)."""
    return position_error_terms(theta_hat, theta, angular, length_scale).mean()


def batch_loss(
    theta_hat: torch.Tensor, batch: WindowBatch, combine: str, angular: tuple[bool, ...] | None = None, length_scale: float = 1.0
) -> torch.Tensor:
    """The training objective: the paper loss, per episode kind, combined by `combine`.

    `geometric` is `mean_k log L_k` over the kinds present: its gradient is `sum_k grad L_k / L_k`, so
    each kind's relative error counts equally and the sub-milliradian closed-loop windows are not
    drowned by the free-fall ones, whose errors are a hundred times larger.
    """
    if combine == "mean":
        return paper_loss(theta_hat, batch["target"], angular, length_scale)
    per_window = position_error_terms(theta_hat, batch["target"], angular, length_scale).mean(dim=(1, 2))
    logs = [torch.log(per_window[batch["kind"] == k].mean()) for k in torch.unique(batch["kind"])]
    return torch.stack(logs).mean()


def past_steps(model: AnyModel) -> int:
    return 0 if isinstance(model, TustinNet | RigidModel) else int(model.warmup)
