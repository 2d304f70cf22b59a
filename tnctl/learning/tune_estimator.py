"""Learning the estimator: noise covariances and sigma points by gradient through the filter (`tnctl tune-estimator`).

The paper leaves "learning the sigma points with gradient-based methods" to future work. Here the
UKF's (or the EKF's) parameters are learned by Adam through the filter itself, over windows of a
dataset's episodes: the measured positions and the applied torques go in, the dataset's true state is
the target (docs/estimation.md#learning-the-estimator).

Parametrisation (every value admissible by construction, so no step can leave the feasible set):

- `Q`, `R`, `P0`: log-Cholesky, `C = L L'` with `L = diag(exp(d)) (I + N)`, N strictly lower triangular: full
  symmetric positive definite matrices (correlations included), started at the base config's diagonal.
- `q_speed = exp(s)` per joint (> 0; started at 1e-5 per (rad/s)^2 where the base has none: `log 0` is no start).
- `alpha = exp(a)` (> 0), `beta` free, `kappa = exp(c) - n` (so `n + kappa > 0`), n the state size.
- the disturbance state (`tnctl.estimation.disturbance`): `disturbance_q = exp(s)`, `disturbance_q_speed = exp(t)`
  and `disturbance_rho = RHO_MAX sigmoid(r)` (in (0, RHO_MAX)) per joint; started at `DISTURBANCE_START` where the base config has none.

The windows: `window` steps each, cut at random offsets from the training split of random episodes
(`batch` of them an iteration, redrawn every iteration from `(seed, iteration)`: a resumed run draws
the same ones), and a fixed set of `val_windows` from the validation split, scored every `eval_every`
iterations for early stopping. Every window starts the filter as `tnctl estimate` does: the angles at
the first measurement, zero velocities, the covariance P0. All windows of an iteration run as one
batched filter (`BatchedFilter`): one model call per step for every window's sigma points.

The loss (`LOSSES`), per window and step, on the errors `e = x_hat - x_true` (angles wrapped):

- `steady` (default): the mean squared angle and velocity errors over the steps after `skip`, each
  divided by the base filter's on the validation windows (so the two count alike and the base scores 2).
  What a filter is for in the loop is its accuracy once converged; the first steps' errors are
  set by P0 and the start, and would pull Q and R towards the start's transient.
- `integral`: the same over every step of the window (the paper's integral RMSE, the transient included);
  use it with `learn` p0.
- `both`: their sum.

Kept as one module: the loop, its checkpoints and the file it writes share the tuner's state; the learnable
parameters and the batched filter are `tnctl.learning.tune_filter`.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tnctl.estimation.config import DTYPE, EstimatorConfig
from tnctl.estimation.config_file import FORMAT, LEARNABLE, VERSION, load_estimator_file
from tnctl.learning.data import EPISODE_KINDS, Dataset
from tnctl.learning.tune_filter import BatchedFilter, Parameters
from tnctl.sim.conventions import wrap_positions
from tnctl.sim.errors import ConfigError
from tnctl.sim.io import atomic_write_json
from tnctl.sim.limits import check_fits
from tnctl.threads import torch_threads

TUNED = ("ukf", "ekf", "jukf")
LOSSES = ("steady", "integral", "both")
COVARIANCES = ("full", "diagonal")
WEIGHTINGS = ("window", "pooled")
DEFAULT_LEARN = ("q", "q_speed", "r", "disturbance")


def default_learn(estimator: str) -> tuple[str, ...]:
    """What `--learn` is by default for `estimator`: `DEFAULT_LEARN`, without the disturbance state for the jukf."""
    return tuple(x for x in DEFAULT_LEARN if estimator != "jukf" or x != "disturbance")


#: What one window step of an iteration's batch costs, bytes: the batched filter's sigma points, covariances and the
#: Tustin-Net's activations, all kept for the gradient (measured: about 44 KiB on the double pendulum), generously.
BYTES_PER_WINDOW_STEP = 64 * 1024
#: What one window step of the validation windows costs, bytes: no gradient (measured: about 1.3 KiB).
BYTES_PER_VALIDATION_STEP = 4 * 1024


@dataclass(frozen=True)
class TuneConfig:
    """What `tnctl tune-estimator` learns and how.

    Attributes:
        estimator: "ukf", "ekf" or "jukf" (its state part: the jUKF with psi held is the UKF, so its Q, R, P0
            and sigma points are tuned as the UKF's, on the model's own head).
        learn: of `LEARNABLE`: "q", "q_speed", "r", "p0", "sigma" (alpha, beta, kappa; not for the ekf),
            "disturbance" (the disturbance state's noises and correlation; not for the jukf); empty (default): the
            estimator's default (`default_learn`).
        loss: of `LOSSES` (module docstring).
        covariance: "full" (log-Cholesky: correlations learned too) or "diagonal" (log-variances only).
        weighting: "window" (each window's mean squares relative to the base filter's on it, averaged: every
            window counts alike) or "pooled" (the batch's mean squares relative to the base filter's on it: the
            plain MSE, which windows of fast motion dominate).
        window: steps per window.
        skip: steps at a window's start left out of the "steady" loss (the transient), < window.
        batch: windows per iteration.
        val_windows: validation windows (fixed).
        iterations: the most Adam steps.
        lr: Adam's step size on the raw parameters (log-Cholesky entries, log alpha, beta, log(n + kappa)).
        eval_every: iterations between validation scores (and checkpoints).
        patience: stop after this many scores without improving the best.
        seed: the windows' draws.
        kinds: the dataset's episode kinds the windows come from (`tnctl.learning.data.EPISODE_KINDS`; empty: all).
        kind_weights: `(kind, w)` pairs, w a whole number >= 1: that kind's episodes are drawn w times as often as
            the others' (default: open_loop 2, so fast motion, where the model's error is largest and the filter
            gains least, weighs as much as it must to beat the default in free fall too: docs/estimation.md).
        threads: torch threads (1: on a shared machine a second intra-op thread spins more than it computes).
    """

    estimator: str = "ukf"
    learn: tuple[str, ...] = ()
    loss: str = "steady"
    covariance: str = "full"
    weighting: str = "window"
    window: int = 150
    skip: int = 50
    batch: int = 32
    val_windows: int = 128
    iterations: int = 300
    lr: float = 0.05
    eval_every: int = 10
    patience: int = 6
    seed: int = 0
    threads: int = 1
    kinds: tuple[str, ...] = ()
    kind_weights: tuple[tuple[str, int], ...] = (("open_loop", 2),)

    def __post_init__(self) -> None:
        if self.estimator not in TUNED:
            raise ConfigError(f"TuneConfig.estimator {self.estimator!r} is unknown; valid: {', '.join(TUNED)}")
        learn = tuple(dict.fromkeys(self.learn or default_learn(self.estimator)))
        bad = [x for x in learn if x not in LEARNABLE]
        if bad:
            raise ConfigError(f"TuneConfig.learn: unknown {', '.join(map(repr, bad)) or 'empty list'}; valid: {', '.join(LEARNABLE)}")
        if self.estimator == "ekf" and "sigma" in learn:
            raise ConfigError("TuneConfig.learn: sigma (alpha, beta, kappa) are the UKF's; TuneConfig.estimator ekf has no sigma points")
        if self.estimator == "jukf" and "disturbance" in learn:
            raise ConfigError(
                "TuneConfig.learn: disturbance (the disturbance state) is the ukf's and the ekf's; TuneConfig.estimator jukf adapts "
                "the head instead"
            )
        object.__setattr__(self, "learn", learn)
        if self.covariance not in COVARIANCES:
            raise ConfigError(f"TuneConfig.covariance {self.covariance!r} is unknown; valid: {', '.join(COVARIANCES)}")
        if self.covariance != "full" and not {"q", "r", "p0"} & set(learn):
            raise ConfigError(
                f"TuneConfig.covariance {self.covariance}: TuneConfig.learn ({','.join(learn)}) learns no covariance (q, r or p0)"
            )
        if self.weighting not in WEIGHTINGS:
            raise ConfigError(f"TuneConfig.weighting {self.weighting!r} is unknown; valid: {', '.join(WEIGHTINGS)}")
        if self.loss not in LOSSES:
            raise ConfigError(f"TuneConfig.loss {self.loss!r} is unknown; valid: {', '.join(LOSSES)}")
        for name in ("window", "batch", "val_windows", "iterations", "eval_every", "patience", "threads"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ConfigError(f"TuneConfig.{name} must be an integer >= 1, got {v!r}")
        # Every window of an iteration runs as one batched filter, the gradient's graph held: both must fit.
        what = f"TuneConfig.batch {self.batch} windows of TuneConfig.window {self.window} steps"
        check_fits(self.batch * self.window, BYTES_PER_WINDOW_STEP, what, "window steps")
        what = f"TuneConfig.val_windows {self.val_windows} of TuneConfig.window {self.window} steps"
        check_fits(self.val_windows * self.window, BYTES_PER_VALIDATION_STEP, what, "window steps")
        if not isinstance(self.skip, int) or not 0 <= self.skip < self.window:
            raise ConfigError(f"TuneConfig.skip must be an integer in [0, window {self.window}), got {self.skip!r}")
        bad_kinds = [k for k in self.kinds if k not in EPISODE_KINDS]
        if bad_kinds:
            raise ConfigError(f"TuneConfig.kinds: unknown {', '.join(map(repr, bad_kinds))}; valid: {', '.join(EPISODE_KINDS)}")
        object.__setattr__(self, "kinds", tuple(self.kinds))
        weights = tuple((str(k), w) for k, w in self.kind_weights)
        bad_w = [f"{k}={w}" for k, w in weights if k not in EPISODE_KINDS or not isinstance(w, int) or isinstance(w, bool) or w < 1]
        if bad_w or len({k for k, _ in weights}) != len(weights):
            raise ConfigError(
                f"TuneConfig.kind_weights: {', '.join(bad_w) or 'a kind named twice'}; KIND=N with KIND of {', '.join(EPISODE_KINDS)} "
                "and N a whole number >= 1, each kind once"
            )
        object.__setattr__(self, "kind_weights", weights)
        # Each weight is that many copies of its kind's episodes in the windows' draw pool (`cut_windows`).
        what = f"TuneConfig.kind_weights {','.join(f'{k}={w}' for k, w in weights)}"
        check_fits(sum(w for _, w in weights), 8, what, "draw-pool entries")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ConfigError(f"TuneConfig.lr must be > 0, got {self.lr}")


# -- windows and the loss -----------------------------------------------------------------------------
@dataclass
class Windows:
    """A batch of windows: torques `(B, T, m)`, measurements `(B, T+1, n)`, true states `(B, T+1, 2n)`, starts `(B, 2n)`."""

    u: torch.Tensor
    y: torch.Tensor
    x: torch.Tensor

    @property
    def x0(self) -> torch.Tensor:
        """The start `tnctl estimate` uses: the first measured angles, zero velocities."""
        return torch.cat([self.y[:, 0], torch.zeros_like(self.y[:, 0])], -1)


def cut_windows(
    ds: Dataset, split: str, count: int, window: int, rng: np.random.Generator, kinds: tuple[str, ...] = (),
    weights: tuple[tuple[str, int], ...] = (),
) -> Windows:  # fmt: skip
    """`count` windows of `window` steps at random episodes (of `kinds`; empty: any) and offsets inside `split`
    ("train" or "validation"); a kind of `weights` `(kind, w)` is drawn w times as often (its episodes w times in the pool)."""
    s, _ = ds.split(split)
    w = dict(weights)
    if kinds or any(v != 1 for v in w.values()):
        chosen = kinds or EPISODE_KINDS
        entries = sum(len(ds.episodes(k)) * w.get(k, 1) for k in chosen)
        what = f"TuneConfig.kind_weights {','.join(f'{k}={v}' for k, v in weights)} over the dataset's episodes"
        check_fits(entries, 8, what, "draw-pool entries")
        pool = np.concatenate([np.tile(ds.episodes(k), w.get(k, 1)) for k in chosen])  # w copies of each kind's episodes
    else:
        pool = np.arange(ds.n_episodes)
    if len(pool) == 0:
        raise ConfigError(f"TuneConfig.kinds {','.join(kinds)}: the dataset has no episodes of these kinds")
    lo, hi = s.start, s.stop - 1  # samples lo..hi; a window needs window + 1 of them
    if hi - lo < window:
        raise ConfigError(f"TuneConfig.window {window} steps does not fit the dataset's {split} split ({hi - lo} steps)")
    ep = pool[rng.integers(0, len(pool), count)]
    start = rng.integers(lo, hi - window + 1, count)
    idx = start[:, None] + np.arange(window + 1)[None]
    y = ds.measurement[ep[:, None], idx]
    x = ds.true_state[ep[:, None], idx]
    u = ds.torque[ep[:, None], idx[:, :-1]]
    return Windows(*(torch.from_numpy(np.ascontiguousarray(a)).to(DTYPE) for a in (u, y, x)))


def errors(est: torch.Tensor, win: Windows, angular: tuple[bool, ...] | None) -> torch.Tensor:
    """`x_hat - x_true` `(B, T, 2n)` with the angles wrapped."""
    e = est - win.x[:, 1:]
    n = e.shape[-1] // 2
    return torch.cat([wrap_positions(e[..., :n], angular), e[..., n:]], -1)


def mean_squares(e: torch.Tensor, skip: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Per window, the mean squared angle and velocity errors over the steps from `skip`: two `(B,)`."""
    n = e.shape[-1] // 2
    late = e[:, skip:]
    return (late[..., :n] ** 2).mean((1, 2)), (late[..., n:] ** 2).mean((1, 2))


def loss_of(e: torch.Tensor, cfg: TuneConfig, base: torch.Tensor) -> torch.Tensor:
    """The loss (module docstring): each window's mean squares relative to the base filter's on it, averaged.

    `base` `(4, B)`: the base filter's per-window mean squares (steady angle, velocity; whole-window angle,
    velocity). Per window, so that a few windows of fast motion, where the model's error dominates, do not
    outweigh the rest (their squared errors are 100x the others')."""
    if cfg.weighting == "pooled":
        return _ratio_sum(e, cfg, base.mean(1, keepdim=True), pooled=True)
    return _ratio_sum(e, cfg, base, pooled=False)


def _ratio_sum(e: torch.Tensor, cfg: TuneConfig, base: torch.Tensor, pooled: bool) -> torch.Tensor:
    total = e.new_zeros(1 if pooled else e.shape[0])
    for on, skip, (i, j) in ((cfg.loss in ("steady", "both"), cfg.skip, (0, 1)), (cfg.loss in ("integral", "both"), 0, (2, 3))):
        if on:
            th, om = mean_squares(e, skip)
            if pooled:
                th, om = th.mean(), om.mean()
            total = total + th / base[i] + om / base[j]
    return total.mean()


def base_scale(e: torch.Tensor, skip: int) -> torch.Tensor:
    """`(4, B)` per-window mean squares of the base filter's errors `e` (the loss's denominators), floored."""
    return torch.stack([*mean_squares(e, skip), *mean_squares(e, 0)]).detach().clamp_min(1e-30)


# -- the run -----------------------------------------------------------------------------------------
@dataclass
class TuneResult:
    """The best parameters (by validation loss) and the run's record."""

    params: Parameters
    record: dict


def _adam_state(opt: torch.optim.Adam, params: Parameters) -> dict:
    names = {id(p): k for k, p in params.raw.items()}
    out = {}
    for p, st in opt.state.items():
        out[names[id(p)]] = {"step": float(st["step"]), "exp_avg": st["exp_avg"].tolist(), "exp_avg_sq": st["exp_avg_sq"].tolist()}
    return out


def _load_adam(opt: torch.optim.Adam, params: Parameters, state: dict) -> None:
    for k, st in state.items():
        p = params.raw[k]
        opt.state[p] = {
            "step": torch.tensor(st["step"]),
            "exp_avg": torch.tensor(st["exp_avg"], dtype=DTYPE),
            "exp_avg_sq": torch.tensor(st["exp_avg_sq"], dtype=DTYPE),
        }


def _raw_json(params: Parameters) -> dict:
    return {k: v.detach().tolist() for k, v in params.raw.items()}


def _set_raw(params: Parameters, raw: dict) -> None:
    with torch.no_grad():
        for k, v in raw.items():
            params.raw[k].copy_(torch.tensor(v, dtype=DTYPE))


def tune(
    model: Any,
    ds: Dataset,
    cfg: TuneConfig,
    base: EstimatorConfig,
    *,
    checkpoint: str | Path | None = None,
    resume: bool = False,
    progress: Callable[[int, dict], None] | None = None,
) -> TuneResult:
    """Learn `cfg.learn` of `cfg.estimator` on `model` (a batched `step`, e.g. the Tustin-Net) from `ds`.

    Args:
        base: the starting values (and the values not learned).
        checkpoint: a JSON file written every `eval_every` iterations (raw parameters, Adam's moments, the
            counters); None: none.
        resume: continue from `checkpoint` (`ConfigError` if it is missing or for another run's settings).
        progress: called after each iteration with 1 and the figures to show (on `resume`, first with the
            checkpoint's iterations and `{"resumed": iterations}`).
    Returns:
        the parameters of the best validation score, and the record for the estimator-config file's `tuning`.
    """
    with torch_threads(cfg.threads):
        return _tune(model, ds, cfg, base, checkpoint, resume, progress or (lambda _n, _p: None))


def _tune(
    model: Any, ds: Dataset, cfg: TuneConfig, base: EstimatorConfig, checkpoint: str | Path | None, resume: bool,
    progress: Callable[[int, dict], None],
) -> TuneResult:  # fmt: skip
    t_start = time.perf_counter()
    filt = BatchedFilter(cfg.estimator, model, base.wrap_angles)
    angular = filt.wrap_mask
    params = Parameters(base, filt.n_dof, cfg.learn, cfg.covariance == "diagonal")
    baseline = Parameters(base, filt.n_dof, ())  # the base config itself: what the loss is relative to
    val = cut_windows(
        ds, "validation", cfg.val_windows, cfg.window, np.random.default_rng([cfg.seed, 1 << 30]), cfg.kinds, cfg.kind_weights
    )
    with torch.no_grad():
        val_base = base_scale(errors(filt.run(baseline, val.u, val.y, val.x0), val, angular), cfg.skip)

    def score(p: Parameters) -> tuple[float, float, float]:
        """Validation loss, and the RMSEs pooled over every window's steps after `skip` (angles, velocities)."""
        with torch.no_grad():
            e = errors(filt.run(p, val.u, val.y, val.x0), val, angular)
        th, om = mean_squares(e, cfg.skip)
        return float(loss_of(e, cfg, val_base)), math.sqrt(float(th.mean())), math.sqrt(float(om.mean()))

    base_score = score(baseline)
    opt = torch.optim.Adam(params.parameters(), lr=cfg.lr)
    # What must match to resume (the windows, the loss, the start); more iterations or other threads may differ.
    same = {k: v for k, v in asdict(cfg).items() if k not in ("iterations", "threads")}
    start = {k: base.tensor(k, filt.n_dof).tolist() for k in ("Q", "R", "P0")}
    start |= {k: getattr(base, k) for k in ("alpha", "beta", "kappa", "q_speed", "disturbance_q", "disturbance_rho", "disturbance_q_speed")}
    settings = {"tune": same, "dataset": ds.hash(), "base": start}
    state: dict[str, Any] = {"iteration": 0, "best": base_score[0], "best_iteration": 0, "best_raw": _raw_json(params), "bad": 0,
                             "history": [[0, *base_score]]}  # fmt: skip
    if resume:
        state = _read_checkpoint(checkpoint, settings)
        _set_raw(params, state["raw"])
        _load_adam(opt, params, state["adam"])
    it = int(state["iteration"])
    if resume:
        progress(it, {"resumed": it})  # the iterations done before: the count starts there
    while it < cfg.iterations and state["bad"] < cfg.patience:
        win = cut_windows(ds, "train", cfg.batch, cfg.window, np.random.default_rng([cfg.seed, it]), cfg.kinds, cfg.kind_weights)
        with torch.no_grad():
            scale = base_scale(errors(filt.run(baseline, win.u, win.y, win.x0), win, angular), cfg.skip)
        opt.zero_grad()
        loss = loss_of(errors(filt.run(params, win.u, win.y, win.x0), win, angular), cfg, scale)
        if torch.isfinite(loss):
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params.parameters(), 10.0)
            opt.step()
        it += 1
        shown = {"loss": f"{float(loss.detach()):.3f}", "best_val": f"{state['best']:.3f}"}
        if it % cfg.eval_every == 0 or it == cfg.iterations:
            s = score(params)
            state["history"].append([it, *s])
            if s[0] < state["best"] - 1e-6:
                state.update(best=s[0], best_iteration=it, best_raw=_raw_json(params), bad=0)
            else:
                state["bad"] += 1
            state["iteration"] = it
            if checkpoint is not None:
                atomic_write_json(checkpoint, {"settings": settings, **state, "raw": _raw_json(params), "adam": _adam_state(opt, params)})
            shown["best_val"] = f"{state['best']:.3f}"
        progress(1, shown)
    _set_raw(params, state["best_raw"])
    best = score(params)
    record = {
        "config": asdict(cfg),
        "iterations": it,
        "stopped": "stopped early on the validation split" if state["bad"] >= cfg.patience else "at the iteration limit",
        "best_iteration": state["best_iteration"],
        "validation": {
            "loss_base": base_score[0], "loss_tuned": best[0],
            "rmse_theta_base": base_score[1], "rmse_theta_tuned": best[1],
            "rmse_omega_base": base_score[2], "rmse_omega_tuned": best[2],
        },
        "history": [[int(h[0]), *h[1:]] for h in state["history"]],
        "seconds": time.perf_counter() - t_start,
    }  # fmt: skip
    return TuneResult(params, record)


def _read_checkpoint(path: str | Path | None, settings: dict) -> dict:
    if path is None or not Path(path).is_file():
        raise ConfigError(f"resume=True: no checkpoint {path}")
    try:
        state = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ConfigError(f"resume=True: cannot read the checkpoint {path}: {err}") from None
    if not isinstance(state, dict) or state.get("settings") != json.loads(json.dumps(settings)):
        raise ConfigError(f"resume=True: the checkpoint {path} is of another run (other tuning settings or dataset)")
    return state


def file_record(
    result: TuneResult, cfg: TuneConfig, *, mechanism: dict, model: dict, dataset: dict, base: EstimatorConfig
) -> dict:  # fmt: skip
    """The estimator-config file's JSON object (`tnctl.estimation.config_file`)."""
    n = result.params.n_dof
    rec = {
        "format": FORMAT,
        "version": VERSION,
        "estimator": cfg.estimator,
        "mechanism": {k: mechanism[k] for k in ("name", "joints", "actuators") if k in mechanism},
        "model": model,
        "dataset": dataset,
        "learned": list(cfg.learn),
        "loss": {"kind": cfg.loss, "window": cfg.window, "skip": cfg.skip, "covariance": cfg.covariance},
        "tuning": {**result.record, "base": {k: base.tensor(k, n).tolist() for k in ("Q", "R", "P0")}},
        "values": result.params.values(),
    }
    return rec


def check_file(path: str | Path) -> None:
    """Load a written file back (the loader's checks: what `--estimator-config` will accept)."""
    load_estimator_file(path)
