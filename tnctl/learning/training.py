"""Multi-step rollout training of the Tustin-Net and the baselines on a dataset's training split.

Loss: the paper's `mean 2 (1 - cos(theta_hat - theta))` over the predicted angles of windows
sampled from the training split, compared with the *measured* angles (the true state is never
used here). It is computed as the identical `4 sin^2((theta_hat - theta) / 2)`, which keeps its
precision in float32 for the sub-milliradian errors the bounds ask for (`1 - cos` of 1e-3 rad
has only a few significant bits left in float32). A slide's position is a length, which has no
period: its term is the squared error in units of the model's `length_scale`, `(d / L)^2`, which is
what `4 sin^2(d / 2)` is for small angle errors (`d^2`), so a 1 mm cart error at L = 1 m weighs as
much as a 1 mrad pole error (`position_error_terms`).

Window start state: the paper's rule (first angle, forward-Euler velocity of the first two
measurements) gives a velocity noise of `0.002 sqrt(2) / 0.01 = 0.28 rad/s` at the default
measurement noise, i.e. errors of several centiradians after 0.2 s that no model can explain.
A centred least-squares fit (`init="ls"`) is far less noisy but looks ahead: with white-noise
torques (the LQR episodes) its velocity already holds part of the effect of the next torques,
and the model learns a torque gain that is too small (measured: the learned torque-to-velocity
gain near upright was 60-75 % of the plant's, and 97-99 % of the one-step velocity error on LQR
data was explained by the torque; a fit of the start state to the window's own first steps was
no better). The default (`init="fit"`) keeps the centred fit only where the torque is
constant over its span (it then cannot see a torque change the model should explain; the
open-loop episodes' piecewise-constant torques, where it is accurate) and elsewhere uses only
the past: a burn-in of `init_fit` samples before the window start, excluded from the loss, over
which the model's own no-grad prediction (driven by the recorded torques) is fitted to the
measurements (Gauss-Newton on the burn-in's first state, finite-difference Jacobian) and then run
to the start. The torques inside the window cannot leak into its start state; where the model
cannot follow the burn-in (RMS residual above `fit_max_residual`) the centred fit is kept. The
fit is treated as data (no gradient through it). The first stage (`bootstrap_stages`) uses the
centred fit, as an untrained model cannot fit anything.

What remains with `fit`: the start state's noise itself biases the fit. Near upright an error in the
start state grows under the unstable dynamics, and the loss can shrink that growth by learning a less
unstable model, which the closed-loop data then pay for with a smaller torque gain (measured:
90-95 % of the plant's torque-to-velocity gain near upright; with the *true* start states, a
diagnostic only, the same schedule learns 97-101 % and `closed_loop_rmse_5` 0.0004 rad instead
of about 0.0011). Tried and measured worse: the start state fitted everywhere (open-loop swings), a
20-sample burn-in, the gradient through the burn-in (`fit_grad`: 80 % gain), fitting the start
state to the whole window (`init="profile"`, variable projection: unstable, 80-140 % gain), and
more torque noise in the data.

`init="smooth"` removes that bias (`tnctl.estimation.smoothing`): every window starts from the RTS-smoothed state
`E[x | all measurements and torques]` of its episode, computed with the model being trained and
recomputed every `smooth_every` iterations. Its error is orthogonal to all the data, the torques
included, so it does not bias the regression. It needs a good model to start from (trained from
scratch with it, the quick schedule reached `closed_loop_rmse_5` 0.0032 rad against `fit`'s 0.0023),
so the shipped model is trained in two steps: the default schedule with `fit`, then the `refine`
preset (`tnctl train --preset refine --from BASE`, 3000 iterations of 10-step windows), which took
`closed_loop_rmse_5` from 0.00106 to 0.00060 rad and `closed_loop_rmse_50` from 0.0060 to 0.0044 rad
on unseen data (seed 4). The paper's rule is available as `init="paper"` and is what
`tnctl evaluate` reports under `measured`. Recurrent baselines get `warmup` measured angles
before the start instead.

Schedule: a window-length curriculum (`stages`: 5 -> 5 -> 20 -> 50 -> 10 steps by default); Adam
with gradient-norm clipping, a cosine learning-rate decay over the planned iterations and a
linear warm-up at the start of each stage; an exponential moving average of the weights is what
is validated and kept. Every `eval_every` iterations a fixed, seeded set of validation windows
(validation split, measured data, same start-state rule; the geometric mean of the per-kind
paper losses, so the small closed-loop errors count) is scored, the best weights are kept, and a
stage ends early after `patience` evaluations without improvement. Everything random comes from one `torch.Generator`
seeded by `seed`; a resumable checkpoint (`ckpt/state.safetensors` + `ckpt/state.json`: weights,
averaged and best weights, Adam moments, generator state, position) is written at every evaluation, and
resuming reproduces the uninterrupted run bit for bit.
"""

from __future__ import annotations

import copy
import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, NotRequired, TypedDict

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from sim.conventions import wrap_positions
from sim.errors import ConfigError
from sim.io import atomic_path
from sim.limits import check_fits
from tnctl.estimation.smoothing import SmootherConfig, rts_smooth
from tnctl.learning.data import EPISODE_KINDS, Dataset
from tnctl.models.baselines import ESNConfig, ESNModel, LSTMConfig, LSTMModel, MLPConfig, NextStateMLP
from tnctl.models.checkpoint import ARCHS, MECHANISM_ATTR, AnyModel, MechanismRecord, arch_of, mechanism_of
from tnctl.models.residual import ResidualConfig, ResidualTN
from tnctl.models.rigid import RigidModel
from tnctl.models.tustin import TustinConfig, TustinNet
from tnctl.threads import torch_threads

#: Schedules of `tnctl train --preset`: overrides of `TrainConfig`'s defaults.
PRESETS: dict[str, dict] = {
    # the shipped model's schedule (tools/train_default.sh): 9500 iterations (its time: docs/benchmarks.md)
    "default": {},
    # the second step of the shipped model (tools/train_default.sh, `--from` the default's result): 3000 iterations
    # of 10-step windows from RTS-smoothed start states, re-smoothed every 250 iterations with the model being trained
    "refine": {
        "stages": ((10, 3000),),
        "lr": 1e-3,
        "init": "smooth",
        "bootstrap_stages": 0,
        "stage_warmup": 100,
        "smooth_every": 250,
    },
    # about a minute: a usable but less accurate model
    "quick": {"stages": ((5, 500), (5, 500), (20, 800), (50, 500), (10, 300))},
}

INITS = ("smooth", "profile", "fit", "ls", "paper")
#: The width `TrainConfig.hidden` 0 stands for, per architecture (`new_model`).
DEFAULT_HIDDEN = {"tn": 100, "mlp": 100, "lstm": 100, "esn": 400}
#: Weights per squared hidden width: the state models' hidden-to-hidden layer, an LSTM's four gates, the ESN's reservoir.
WEIGHTS_PER_HIDDEN_SQUARED = {"tn": 1, "mlp": 1, "lstm": 4, "esn": 1}
#: What one weight costs while training, bytes: float32 weights, gradients, Adam's two moments, the averaged and the
#: best copies, the checkpoint's clones (the ESN: float64 and its Gram matrix), generously.
BYTES_PER_WEIGHT = 48
#: What one window step of a training batch costs at width 100, bytes: inputs, activations and their gradients (generous).
BYTES_PER_WINDOW_STEP = 8 * 1024
#: What one window step of the validation windows costs at width 100, bytes: no gradients.
BYTES_PER_VALIDATION_STEP = 2 * 1024
#: What one validation record of the history costs (kept, and written into the model's config.json), bytes.
BYTES_PER_RECORD = 1024
COMBINES = ("geometric", "mean")
STATE_ARCHS = ("tn", "mlp")


@dataclass(frozen=True)
class TrainConfig:
    """How `tnctl train` fits a model.

    Attributes:
        arch: `tn`, `mlp`, `lstm` or `esn`.
        stages: `(window steps, iterations)` per curriculum stage.
        batch: windows per iteration.
        lr: initial Adam learning rate.
        lr_final: learning rate at the end of the cosine decay.
        grad_clip: max gradient norm.
        stage_warmup: iterations over which each stage's learning rate ramps up linearly (a longer window
            brings larger gradients; without the ramp the first steps of a stage undo much of the last one).
        ema_decay: decay of the exponential moving average of the weights that is validated and kept
            (0: the raw weights); it smooths the step-to-step jitter that made the validation score jump by 2-4x.
        eval_every: iterations between validation scores (and checkpoints).
        patience: evaluations without improvement that end a stage early.
        val_window: steps of each validation window.
        val_windows: validation windows per episode kind.
        init: window start state for state models: `smooth` (RTS smoother with the model being trained), `fit`
            (model-based fit over a burn-in), `ls` (centred least squares), `profile` or `paper`.
        smooth_every: with `init="smooth"`, iterations between recomputations of the smoothed start states.
        smooth_q_omega: the smoother's per-step velocity model-error std, rad/s.
        init_half: half-width of the centred least-squares fit, samples.
        init_fit: burn-in samples the `fit` start state is fitted over.
        fit_max_residual: RMS angle residual (rad) over the burn-in above which the fitted state is not used
            (the centred fit is); 5 times the default measurement noise.
        profile_iterations: Gauss-Newton iterations of the `profile` start-state fit.
        fit_grad: with `init="fit"`, roll the burn-in with the gradient (from its fitted first state) instead of
            treating the window's start state as data.
        bootstrap_stages: with `init="fit"`, the first stages start windows from the centred least-squares
            state instead (an untrained model cannot fit its own start states yet).
        kind_weights: sampling weight of each episode kind (`open_loop`, `lqr`, `lqr_target`).
        combine: how the batch's per-kind paper losses are combined: `geometric` (mean of their logs,
            the validation score's own combination) or `mean` (the plain mean over all windows).
        hidden: hidden width (TN/MLP layers, LSTM units, ESN reservoir).
        warmup: measured warm-up steps of the recurrent baselines.
        esn_ridge: ridge penalties the ESN readout is chosen from (best validation score).
        max_minutes: stop after this wall time (breaks bit-for-bit reproducibility; for benchmarks).
        seed: seed of initialisation and window sampling.
        threads: torch CPU threads.
    """

    arch: str = "tn"
    stages: tuple[tuple[int, int], ...] = ((5, 1500), (5, 1500), (20, 2500), (50, 2500), (10, 1500))
    batch: int = 256
    lr: float = 3e-3
    lr_final: float = 5e-5
    grad_clip: float = 1.0
    stage_warmup: int = 200
    ema_decay: float = 0.998
    eval_every: int = 250
    patience: int = 6
    val_window: int = 50
    val_windows: int = 256
    init: str = "fit"
    smooth_every: int = 250
    smooth_q_omega: float = 3e-2
    init_half: int = 3
    init_fit: int = 10
    fit_max_residual: float = 0.01
    profile_iterations: int = 1
    profile_all: bool = False
    fit_grad: bool = False
    bootstrap_stages: int = 1
    kind_weights: tuple[float, float, float] = (1.0, 1.0, 1.0)
    combine: str = "mean"
    hidden: int = 0
    warmup: int = 10
    esn_ridge: tuple[float, ...] = (1e-8, 1e-6, 1e-4, 1e-2)
    max_minutes: float = 0.0
    seed: int = 0
    threads: int = 1

    def __post_init__(self) -> None:
        if self.arch not in ARCHS:
            raise ConfigError(f"unknown --arch {self.arch!r}; valid: {', '.join(ARCHS)}")
        if not self.stages or any(len(s) != 2 or s[0] < 1 or s[1] < 0 for s in self.stages):
            raise ConfigError(f"TrainConfig.stages must be (window >= 1, iterations >= 0) pairs, got {self.stages}")
        object.__setattr__(self, "stages", tuple((int(w), int(n)) for w, n in self.stages))
        if self.combine not in COMBINES:
            raise ConfigError(f"TrainConfig.combine {self.combine!r} is unknown; valid: {', '.join(COMBINES)}")
        if self.init not in INITS:
            raise ConfigError(f"TrainConfig.init {self.init!r} is unknown; valid: {', '.join(INITS)}")
        for name in (
            "batch",
            "eval_every",
            "patience",
            "val_window",
            "val_windows",
            "smooth_every",
            "init_half",
            "init_fit",
            "warmup",
            "threads",
        ):
            if not getattr(self, name) >= 1:
                raise ConfigError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("hidden", "stage_warmup", "bootstrap_stages", "max_minutes"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"TrainConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("lr", "lr_final", "grad_clip", "smooth_q_omega"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ConfigError(f"TrainConfig.{name} must be > 0, got {getattr(self, name)}")
        if not self.lr_final <= self.lr:
            raise ConfigError(f"TrainConfig.lr must be >= lr_final ({self.lr_final:g}), got {self.lr:g}")
        if not 0 <= self.ema_decay < 1:
            raise ConfigError(f"TrainConfig.ema_decay must be in [0, 1), got {self.ema_decay}")
        if len(self.kind_weights) != len(EPISODE_KINDS) or min(self.kind_weights) < 0 or sum(self.kind_weights) <= 0:
            raise ConfigError(f"TrainConfig.kind_weights needs {len(EPISODE_KINDS)} weights >= 0, not all 0, got {list(self.kind_weights)}")
        object.__setattr__(self, "kind_weights", tuple(float(v) for v in self.kind_weights))
        object.__setattr__(self, "esn_ridge", tuple(float(v) for v in self.esn_ridge))
        self._check_sizes()

    def _check_sizes(self) -> None:
        """Refuse, naming the field, a model, a batch, validation windows or a history that cannot fit in memory."""
        hidden = self.hidden or DEFAULT_HIDDEN[self.arch]
        weights = WEIGHTS_PER_HIDDEN_SQUARED[self.arch] * hidden * hidden + 64 * hidden  # 64: the inputs and outputs, generously
        what = f"TrainConfig.hidden {hidden} ({self.arch})"
        check_fits(weights, BYTES_PER_WEIGHT, what, "weights (with gradients, Adam's moments, copies)")
        wide = max(1.0, hidden / 100)  # a window step's activations grow with the width
        window = max(w for w, _ in self.stages) + self.init_fit + self.warmup
        what = f"TrainConfig.batch {self.batch} with windows of {window} steps"
        check_fits(self.batch * window, BYTES_PER_WINDOW_STEP * wide, what, "window steps")
        windows = len(EPISODE_KINDS) * self.val_windows
        what = f"TrainConfig.val_window {self.val_window} in {windows} validation windows"
        check_fits(windows * (self.val_window + self.init_fit + self.warmup), BYTES_PER_VALIDATION_STEP * wide, what, "window steps")
        what = f"TrainConfig.stages ({self.total_iters} iterations, a score every TrainConfig.eval_every {self.eval_every})"
        check_fits(self.total_iters // self.eval_every + len(self.stages), BYTES_PER_RECORD, what, "validation records")

    @property
    def total_iters(self) -> int:
        return sum(n for _, n in self.stages)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["stages"] = [list(s) for s in self.stages]
        return d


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
            raise ConfigError(f"--structure residual corrects the rigid-body model with a Tustin-Net (--arch tn), not --arch {cfg.arch}")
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
        raise ConfigError("--from: the model is an identified rigid-body model; its parameters come from `--structure rigid`, not training")
    c = init_from.config
    if arch != cfg.arch and not (arch == "residual" and cfg.arch == "tn"):  # a residual model's net is a Tustin-Net
        raise ConfigError(f"--from: the model is a {arch!r} model, not --arch {cfg.arch!r}")
    n, m = dataset_sizes(ds)
    if c.n_dof != n or not math.isclose(c.dt, ds.dt):
        raise ConfigError(f"--from: the model has {c.n_dof} DOF at dt {c.dt}, the dataset {n} DOF at dt {ds.dt}")
    if init_from.n_u != m:
        raise ConfigError(f"--from: the model has {init_from.n_u} actuators, the dataset {m} torque columns")
    if (c.angular or None) != dataset_angular(ds):
        raise ConfigError(f"--from: the model's joint kinds (angular {c.angular}) are not the dataset's ({dataset_angular(ds)})")
    if not np.allclose(c.torque_scale, torque_limits(ds)):
        raise ConfigError(f"--from: the model's torque limits {list(c.torque_scale)} are not the dataset's {list(torque_limits(ds))}")
    if cfg.hidden and cfg.hidden != c.hidden:
        raise ConfigError(f"--from: the model has hidden width {c.hidden}, not --hidden {cfg.hidden}")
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
        """Replace `x0` by the model's RTS-smoothed states; an episode whose smoother diverged keeps its previous
        start states. Returns how many did."""
        step = copy.deepcopy(model).double().step
        xs = rts_smooth(step, self.y, self.u, cfg).to(self.x0.dtype)
        ok = torch.isfinite(xs).all(dim=2).all(dim=1)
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


# -- checkpoints ------------------------------------------------------------------------------------
class _Position(TypedDict):
    """Where a run is: the loop's counters and scores, saved with each checkpoint (`state.json`) and resumed from."""

    stage: int
    stage_iter: int
    iteration: int
    best_val: float
    since_best: int
    history: list[dict[str, Any]]
    seconds: float
    smoothed_at: NotRequired[int]


def _save_state(
    ckpt: Path,
    model: nn.Module,
    ema: nn.Module,
    best: dict,
    opt: torch.optim.Optimizer,
    gen: torch.Generator,
    pos: _Position,
    extra: dict[str, torch.Tensor] | None = None,
) -> None:
    tensors = {f"extra.{k}": v.clone().contiguous() for k, v in (extra or {}).items()}
    tensors.update({f"model.{k}": v.detach().clone().contiguous() for k, v in model.state_dict().items()})
    tensors.update({f"ema.{k}": v.detach().clone().contiguous() for k, v in ema.state_dict().items()})
    tensors.update({f"best.{k}": v.clone().contiguous() for k, v in best.items()})
    osd = opt.state_dict()
    for idx, st in osd["state"].items():
        for name, val in st.items():
            tensors[f"opt.{idx}.{name}"] = torch.as_tensor(val).clone().contiguous()
    tensors["gen"] = gen.get_state()
    ckpt.mkdir(parents=True, exist_ok=True)
    # Written beside and renamed, with the umask's mode (safetensors creates its files 0600); the weights are
    # renamed first, then the position (the inner context ends first), as the position says how far they are.
    with atomic_path(ckpt / "state.json") as tmp_j, atomic_path(ckpt / "state.safetensors") as tmp_w:
        save_file(tensors, str(tmp_w))
        tmp_j.write_text(json.dumps({**pos, "param_groups": osd["param_groups"]}, indent=1))


def _load_state(
    ckpt: Path, model: nn.Module, ema: nn.Module, opt: torch.optim.Optimizer, gen: torch.Generator
) -> tuple[dict, _Position, dict[str, torch.Tensor]]:
    try:
        tensors = load_file(str(ckpt / "state.safetensors"))
        pos = json.loads((ckpt / "state.json").read_text())
    except (OSError, SafetensorError, json.JSONDecodeError) as err:
        raise ConfigError(f"cannot resume from {ckpt}: {str(err).splitlines()[0]}") from None
    try:
        model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
        ema.load_state_dict({k[4:]: v for k, v in tensors.items() if k.startswith("ema.")})
    except RuntimeError as err:
        raise ConfigError(f"cannot resume from {ckpt}: checkpoint is for another model ({str(err).splitlines()[0]})") from None
    best = {k[5:]: v for k, v in tensors.items() if k.startswith("best.")}
    state: dict[int, dict] = {}
    for k, v in tensors.items():
        if k.startswith("opt."):
            _, idx, name = k.split(".", 2)
            state.setdefault(int(idx), {})[name] = v
    opt.load_state_dict({"state": state, "param_groups": pos.pop("param_groups")})
    gen.set_state(tensors["gen"])
    return best, pos, {k[6:]: v for k, v in tensors.items() if k.startswith("extra.")}


def _next_stage(pos: _Position, cfg: TrainConfig) -> None:
    pos.update({"stage": pos["stage"] + 1, "stage_iter": 0, "since_best": 0})
    if pos["stage"] == cfg.bootstrap_stages < len(cfg.stages) and cfg.init in ("fit", "profile"):
        # Scores with the fitted start states are not comparable with the bootstrap's. Only when a fitted
        # stage follows: after the last stage the kept best keeps its score (it used to read inf).
        pos["best_val"] = float("inf")


# -- the loops --------------------------------------------------------------------------------------
@dataclass
class TrainResult:
    """What a training run produced.

    Attributes:
        model: the best model (by validation score), float32 as trained.
        history: one dict per evaluation (`iteration`, `stage`, `window`, `train_loss`, `val_loss`, `val_rmse`, `lr`, `seconds`).
        summary: JSON-able facts for the model's config.json.
    """

    model: AnyModel
    history: list[dict] = field(default_factory=list)
    summary: dict = field(default_factory=dict)


def validation_batches(val: SplitTensors, cfg: TrainConfig, past: int) -> list[WindowBatch]:
    """The fixed validation windows: `val_windows` per kind present, seeded independently of training."""
    gen = torch.Generator().manual_seed(cfg.seed + 7919)
    behind = cfg.init_fit if cfg.init in ("fit", "profile") else 0
    lo, hi = val.valid_starts(cfg.val_window, past, behind)
    out = []
    for i in range(len(EPISODE_KINDS)):
        members = (val.kind == i).nonzero().flatten()
        if len(members) == 0:
            continue
        ep = members[torch.randint(len(members), (cfg.val_windows,), generator=gen)]
        start = torch.randint(lo, hi + 1, (cfg.val_windows,), generator=gen)
        out.append(gather(val, ep, start, cfg.val_window, past, behind, cfg.init_half))
    return out


@torch.no_grad()
def score(model: AnyModel, batches: list[WindowBatch], cfg: TrainConfig, stage: int | None = None) -> tuple[float, float]:
    """(geometric mean over episode kinds of the paper loss, angle RMSE in rad) on the validation windows.

    The geometric mean keeps the small closed-loop losses from being drowned by the free-fall ones.
    """
    losses, sq = [], []
    angular, length = model_positions(model)
    for b in batches:
        b = start_states(model, b, cfg, stage)
        th = predict(model, b)
        losses.append(float(paper_loss(th, b["target"], angular, length)))
        d = wrap_positions(th - b["target"], angular)
        sq.append(float((d**2).mean()))
    loss = float(np.exp(np.mean(np.log(np.maximum(losses, 1e-30)))))
    return (loss if np.isfinite(loss) else float("inf")), float(np.sqrt(np.mean(sq)))


def train(
    ds: Dataset,
    cfg: TrainConfig,
    ckpt_dir: Path | None = None,
    resume: bool = False,
    progress: Callable[[int, dict], None] | None = None,
    init_from: AnyModel | None = None,
    prior: RigidModel | None = None,
) -> TrainResult:
    """Fit `cfg.arch` on `ds` (training split), early-stopped on the validation split.

    Args:
        ds: the dataset.
        cfg: settings.
        ckpt_dir: where the resumable checkpoint goes (None: no checkpoint).
        resume: continue from `ckpt_dir`'s checkpoint (`ConfigError` if there is none or it does not fit).
        progress: called as `progress(iterations_done_since_last_call, info)`; on `resume`, first with the
            checkpoint's iterations and `{"resumed": iterations}`.
        init_from: start from a copy of this trained model instead of a fresh one (fine-tuning; its
            architecture, DOF, sampling time and torque limits must be the dataset's and `cfg`'s).
        prior: an identified rigid-body model: train the residual model (`tnctl.models.residual`), a Tustin-Net
            that learns what it misses.
    """
    with torch_threads(cfg.threads):  # the caller's count back afterwards (tnctl.threads)
        result = _train(ds, cfg, ckpt_dir, resume, progress or (lambda _n, _i: None), init_from, prior)
    setattr(result.model, MECHANISM_ATTR, mechanism_of(ds.meta))  # save_model records it
    return result


def _train(
    ds: Dataset,
    cfg: TrainConfig,
    ckpt_dir: Path | None,
    resume: bool,
    progress: Callable[[int, dict], None],
    init_from: AnyModel | None,
    prior: RigidModel | None,
) -> TrainResult:
    model = new_model(cfg, ds, prior) if init_from is None else _copy_for(init_from, cfg, ds)
    if isinstance(model, ESNModel):  # cfg.arch "esn" (new_model and _copy_for build that arch)
        return fit_esn(model, ds, cfg, progress)
    dtype = torch.float32
    model = model.to(dtype)
    tr = SplitTensors.from_dataset(ds, "train", cfg, dtype)
    val = SplitTensors.from_dataset(ds, "validation", cfg, dtype)
    past = past_steps(model)
    behind = cfg.init_fit if cfg.init in ("fit", "profile") and isinstance(model, TustinNet) else 0
    for w, _ in cfg.stages:
        tr.valid_starts(w, past, behind)
    val_batches = validation_batches(val, cfg, past)
    gen = torch.Generator().manual_seed(cfg.seed)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    ema = copy.deepcopy(model)  # the weights that are validated and kept (== model when ema_decay is 0)
    best = {k: v.detach().clone() for k, v in model.state_dict().items()}
    pos: _Position = {"stage": 0, "stage_iter": 0, "iteration": 0, "best_val": float("inf"), "since_best": 0, "history": [], "seconds": 0.0}
    if resume:
        if ckpt_dir is None or not (ckpt_dir / "state.json").is_file():
            raise ConfigError(f"--resume: no checkpoint in {ckpt_dir}")
        best, pos, extra = _load_state(ckpt_dir, model, ema, opt, gen)
        if "x0_train" in extra:
            tr.x0, val.x0 = extra["x0_train"], extra["x0_val"]
            val_batches = validation_batches(val, cfg, past)
        progress(pos["iteration"], {"resumed": pos["iteration"]})  # the iterations done before: the count starts there
    total = cfg.total_iters
    t_start = time.perf_counter() - pos["seconds"]
    planned_before = [sum(n for _, n in cfg.stages[:i]) for i in range(len(cfg.stages))]
    running: list[float] = []
    stopped_by = "iterations"
    smoothing = cfg.init == "smooth" and isinstance(model, TustinNet)
    smoother = SmootherConfig(meas_std=max(float(ds.meta.get("meas_noise", 0.002)), 1e-4), q_omega=cfg.smooth_q_omega)
    while pos["stage"] < len(cfg.stages):
        window, n_iter = cfg.stages[pos["stage"]]
        if pos["stage_iter"] >= n_iter:
            _next_stage(pos, cfg)
            continue
        due = pos["iteration"] - pos.get("smoothed_at", -cfg.smooth_every) >= cfg.smooth_every
        if smoothing and pos["stage"] >= cfg.bootstrap_stages and due:
            # new start states from the current (averaged) model; the kept best is rescored on them, since
            # validation scores under different start states do not compare
            progress(0, {"smoothing": pos["iteration"]})  # about 10 s on the default data: say so before, not after
            assert isinstance(ema, TustinNet)  # `smoothing` is for state models only
            diverged = tr.smooth(ema, smoother) + val.smooth(ema, smoother)
            val_batches = validation_batches(val, cfg, past)
            ref = copy.deepcopy(ema)
            ref.load_state_dict(best)
            pos["best_val"] = score(ref, val_batches, cfg, pos["stage"])[0] if pos["history"] else float("inf")
            pos["smoothed_at"] = pos["iteration"]
            progress(0, {"smoothed": pos["iteration"], "diverged": diverged})
        t_global = planned_before[pos["stage"]] + pos["stage_iter"]
        lr = cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1 + math.cos(math.pi * t_global / max(total, 1)))
        if cfg.stage_warmup:
            lr *= min(1.0, (pos["stage_iter"] + 1) / cfg.stage_warmup)
        for group in opt.param_groups:
            group["lr"] = lr
        ep, start = sample_windows(tr, cfg.batch, window, past, cfg.kind_weights, gen, behind)
        batch = start_states(model, gather(tr, ep, start, window, past, behind, cfg.init_half), cfg, pos["stage"])
        loss = batch_loss(predict(model, batch), batch, cfg.combine, *model_positions(model))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        with torch.no_grad():
            # the usual (1 + t) / (10 + t) ramp: early on the average must not remember the random start
            d = min(cfg.ema_decay, (1 + pos["iteration"]) / (10 + pos["iteration"]))
            for pe, p in zip(ema.parameters(), model.parameters(), strict=True):
                pe.lerp_(p, 1.0 - d)
        running.append(float(loss.detach().exp() if cfg.combine == "geometric" else loss.detach()))
        pos["stage_iter"] += 1
        pos["iteration"] += 1
        progress(1, {})
        if pos["stage_iter"] % cfg.eval_every == 0 or pos["stage_iter"] == n_iter:
            val_loss, val_rmse = score(ema, val_batches, cfg, pos["stage"])
            improved = val_loss < pos["best_val"]
            if improved:
                best = {k: v.detach().clone() for k, v in ema.state_dict().items()}
                pos["best_val"], pos["since_best"] = val_loss, 0
            else:
                pos["since_best"] += 1
            pos["seconds"] = time.perf_counter() - t_start
            rec = {
                "iteration": pos["iteration"], "stage": pos["stage"], "window": window, "train_loss": float(np.mean(running)),
                "val_loss": val_loss, "val_rmse": val_rmse, "lr": lr, "seconds": pos["seconds"],
            }  # fmt: skip
            running = []
            pos["history"].append(rec)
            progress(0, rec)
            if pos["since_best"] >= cfg.patience:
                _next_stage(pos, cfg)
            if ckpt_dir is not None:
                _save_state(ckpt_dir, model, ema, best, opt, gen, pos, {"x0_train": tr.x0, "x0_val": val.x0} if smoothing else None)
            if cfg.max_minutes and pos["seconds"] > 60 * cfg.max_minutes:
                stopped_by = "max_minutes"
                break
    if stopped_by == "iterations" and pos["iteration"] < total:
        stopped_by = "patience"  # the last stage ended early: no validation gain for `patience` evaluations
    model.load_state_dict(best)
    summary = {
        "arch": arch_of(model),
        "iterations": pos["iteration"],
        "seconds": time.perf_counter() - t_start,
        "best_val_loss": pos["best_val"],
        "stopped_by": stopped_by,
        "n_parameters": sum(p.numel() for p in model.parameters()),
    }
    return TrainResult(model=model, history=pos["history"], summary=summary)


@torch.no_grad()
def fit_esn(model: ESNModel, ds: Dataset, cfg: TrainConfig, progress: Callable[[int, dict], None]) -> TrainResult:
    """Ridge regression of the ESN readout on teacher-forced one-step angle increments (training split).

    The penalty is chosen from `cfg.esn_ridge` by the same validation score the other models use.
    """
    t0 = time.perf_counter()
    model = model.to(torch.float64)
    s_y, s_u = ds.split("train")
    y = torch.as_tensor(ds.measurement[:, s_y], dtype=torch.float64)
    u = torch.as_tensor(ds.torque[:, s_u], dtype=torch.float64)
    samples, features = y.shape[0] * (y.shape[1] - 1), model.config.hidden + 4 * model.n_dof
    # The regressors, their float64 copies and the Gram matrix are held at once.
    check_fits(samples * features, 3 * 8, f"TrainConfig.hidden {model.config.hidden} (esn) over {samples} training samples", "regressors")
    reg = model.teacher_forced_regressors(y, u)[:, cfg.warmup :]  # washout: the zero start state is no data
    target = (y[:, 1:] - y[:, :-1])[:, cfg.warmup :] / (model.dt * model.config.omega_scale)
    phi = reg.reshape(-1, reg.shape[-1])
    tgt = target.reshape(-1, target.shape[-1])
    gram = phi.T @ phi
    rhs = phi.T @ tgt
    val = SplitTensors.from_dataset(ds, "validation", cfg, torch.float64)
    val_batches = validation_batches(val, cfg, model.warmup)
    history: list[dict[str, Any]] = []
    best: tuple[float, torch.Tensor | None, float | None] = (float("inf"), None, None)  # val loss, readout, ridge
    for ridge in cfg.esn_ridge:
        w = torch.linalg.solve(gram + ridge * len(phi) * torch.eye(len(gram), dtype=gram.dtype), rhs)
        model.readout_layer.weight.copy_(w.T)
        val_loss, val_rmse = score(model, val_batches, cfg)
        history.append(
            {"iteration": len(history), "ridge": ridge, "val_loss": val_loss, "val_rmse": val_rmse, "seconds": time.perf_counter() - t0}
        )
        progress(1, history[-1])
        if val_loss < best[0]:
            best = (val_loss, w.clone(), ridge)
    best_w = best[1]
    # An empty grid, or one whose every score is inf (non-finite losses score inf), leaves no readout.
    assert best_w is not None, "ESN: no ridge penalty of esn_ridge gave a finite validation loss"
    model.readout_layer.weight.copy_(best_w.T)
    model = model.float()
    summary = {
        "arch": "esn", "iterations": len(cfg.esn_ridge), "seconds": time.perf_counter() - t0, "best_val_loss": best[0],
        "ridge": best[2], "stopped_by": "ridge grid", "n_parameters": model.readout_layer.weight.numel(),
    }  # fmt: skip
    return TrainResult(model=model, history=history, summary=summary)


def base_model(path: str | Path, n_dof: int) -> tuple[AnyModel, dict]:
    """A trained model to fine-tune (`--from`) and what the new model's config records of it."""
    from tnctl.models.checkpoint import load_any

    base, config = load_any(path, n_dof=n_dof)
    trained = config.get("training", {})
    return base, {
        "path": str(Path(path)),
        "weights_sha256": config["weights_sha256"],
        "training": {k: v for k, v in trained.items() if k != "history"},
    }


def model_metadata(
    cfg: TrainConfig,
    result: TrainResult,
    ds: Dataset,
    data_path: str | Path,
    base_info: dict | None = None,
    mechanism: MechanismRecord | None = None,
) -> dict:
    """What a trained model's config.json records: the training settings, summary and curve, and the data's identity.

    `mechanism`: the mechanism the data came from (`tnctl.models.checkpoint.mechanism_record`), recorded so that
    `check_mechanism` can refuse the model on another one; without it the model counts as the double pendulum's.
    """
    joints, torques = dataset_sizes(ds)
    if mechanism is not None and (len(mechanism["joints"]), len(mechanism["actuators"])) != (joints, torques):
        raise ConfigError(
            f"mechanism {mechanism['name']!r} has {len(mechanism['joints'])} joints and {len(mechanism['actuators'])} actuators, "
            f"the dataset {joints} angles and {torques} torques"
        )
    return {
        **({"mechanism": dict(mechanism)} if mechanism is not None else {}),
        "training": {**cfg.to_dict(), **result.summary, "history": result.history, **({"from": base_info} if base_info else {})},
        "data": {
            "path": str(Path(data_path)),
            "arrays_sha256": ds.hash(),
            "seed": ds.meta.get("seed"),
            "counts": ds.meta.get("counts"),
            "params": ds.meta.get("params"),
            "sets": ds.meta.get("sets"),
            "xml_hash": ds.meta.get("xml_hash"),
            "meas_noise": ds.meta.get("meas_noise"),
            "split": ds.meta["split"],
        },
    }
