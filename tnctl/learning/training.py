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

The module is one `train` call's phases, in the order they run: the loop, its checkpoints and resume, the
ESN's closed-form fit, the model file's metadata (its options are `train_config`, its windows and loss `windows`).
"""

from __future__ import annotations

import copy
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NotRequired, TypedDict

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from tnctl.estimation.smoothing import SmootherConfig
from tnctl.learning.data import EPISODE_KINDS, Dataset
from tnctl.learning.train_config import TrainConfig
from tnctl.learning.windows import (
    SplitTensors,
    WindowBatch,
    _copy_for,
    batch_loss,
    dataset_sizes,
    gather,
    model_positions,
    new_model,
    paper_loss,
    past_steps,
    predict,
    sample_windows,
    start_states,
)
from tnctl.models.baselines import ESNModel
from tnctl.models.checkpoint import MECHANISM_ATTR, AnyModel, MechanismRecord, arch_of, mechanism_of
from tnctl.models.rigid import RigidModel
from tnctl.models.tustin import TustinNet
from tnctl.sim.conventions import wrap_positions
from tnctl.sim.errors import ConfigError
from tnctl.sim.io import atomic_path
from tnctl.sim.limits import check_fits
from tnctl.threads import torch_threads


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
    skipped: NotRequired[int]  # optimiser steps skipped for a non-finite loss (`_update`)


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


def _update(
    model: nn.Module, opt: torch.optim.Optimizer, loss: torch.Tensor, grad_clip: float, pos: _Position, running: list[float],
    geometric: bool,
) -> None:  # fmt: skip
    """One optimiser step on `loss` (its value appended to `running`, the training loss reported), skipped and counted
    in `pos["skipped"]` where the loss is not finite: windows the model blows up on (far outside its data) would fill
    every weight with NaN and end the training silently."""
    if not bool(torch.isfinite(loss)):
        pos["skipped"] = pos.get("skipped", 0) + 1
        return
    running.append(float(loss.detach().exp() if geometric else loss.detach()))
    opt.zero_grad(set_to_none=True)
    loss.backward()
    nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
    opt.step()


def _mean(values: list[float]) -> float:
    return float(np.mean(values)) if values else math.nan  # every batch of the period skipped: no training loss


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
            raise ConfigError(f"resume=True: no checkpoint in {ckpt_dir}")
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
    smoother = SmootherConfig(meas_std=max(float(ds.meta.get("meas_noise", 0.002)), 1e-4), q_omega_std=cfg.smooth_q_omega)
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
        _update(model, opt, loss, cfg.grad_clip, pos, running, cfg.combine == "geometric")
        with torch.no_grad():
            # the usual (1 + t) / (10 + t) ramp: early on the average must not remember the random start
            d = min(cfg.ema_decay, (1 + pos["iteration"]) / (10 + pos["iteration"]))
            for pe, p in zip(ema.parameters(), model.parameters(), strict=True):
                pe.lerp_(p, 1.0 - d)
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
                "iteration": pos["iteration"], "stage": pos["stage"], "window": window, "train_loss": _mean(running),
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
        "skipped_steps": pos.get("skipped", 0),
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
    if best_w is None:  # every score inf (non-finite losses score inf): a reservoir too small or too unstable to fit
        raise ConfigError(
            f"the ESN's predictions diverge on the validation windows for every ridge penalty of TrainConfig.esn_ridge "
            f"{list(cfg.esn_ridge)} (reservoir TrainConfig.hidden {model.config.hidden}; the default is 400)"
        )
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
