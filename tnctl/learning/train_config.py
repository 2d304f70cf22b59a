"""`tnctl train`'s options: `TrainConfig` (the schedule, the start-state rule, the loss) and the presets.

What the options mean and why the defaults are what they are: `tnctl.learning.training`'s docstring.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from tnctl.learning.data import EPISODE_KINDS
from tnctl.models.checkpoint import ARCHS
from tnctl.sim.errors import ConfigError
from tnctl.sim.limits import check_fits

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
            raise ConfigError(f"unknown TrainConfig.arch {self.arch!r}; valid: {', '.join(ARCHS)}")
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
