"""The paper's two prediction tests on a dataset's validation split, for any tnctl model.

- Closed-loop test (`lqr` episodes, LQR around upright): open-loop predictions of 5 steps (the
  MPC's horizon) and 50 steps (0.5 s, the paper's figure) started every `stride` steps along the
  validation data, driven by the recorded torques. `closed_loop_rmse_N` is the angle RMSE (rad,
  all n joints, wrapped differences) over all predicted steps 1..N of all windows. The same on
  the `lqr_target` episodes is reported as `target_rmse_N`.
- Free-fall test (`open_loop` episodes, whose validation split is a free fall): `free_fall_rmse_100`
  is the same RMSE over 100-step windows; `free_fall_final_error` is the RMS distance (rad) from the
  hanging equilibrium `theta1 = pi, theta2 = ... = 0` of the last `settle_seconds` of a long prediction:
  from the start of the validation split, through its recorded (zero) torques and on with zero
  torque up to `long_seconds`. The true plant's value for the same prediction (MuJoCo, rebuilt
  from the dataset's parameter set) is reported beside it when the plant can be rebuilt.

Predictions start from the true state of the validation data and are compared with the true
angles: this isolates the model's error. Under `measured` the same figures use the paper's
initial-state rule on the noisy measurements (first angle, forward-Euler velocity of the first two)
instead, still compared with the true angles. Recurrent baselines start from a zero hidden state
warmed up on the `warmup` samples before each window (true or measured angles, respectively).
`measured_fit` gives the state models the same information as that warm-up: the start state is
fitted by the model to the `margin` (10) measured samples before the window (as in training).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch

from tnctl.learning.data import EPISODE_KINDS, Dataset
from tnctl.learning.windows import dataset_sizes, fit_initial_state
from tnctl.models.checkpoint import AnyModel
from tnctl.models.rigid import RigidModel
from tnctl.models.tustin import TustinNet, initial_state
from tnctl.sim.conventions import wrap_positions
from tnctl.sim.errors import ConfigError

HANGING = (math.pi, 0.0)
#: The bounds the shipped model is held to (rad), printed beside the measured figures and checked by `tnctl evaluate --check`.
SHIPPED_MODEL_BOUNDS = {"closed_loop_rmse_5": 0.001, "closed_loop_rmse_50": 0.01, "free_fall_rmse_100": 0.06, "free_fall_final_error": 0.05}
SOURCES = ("true", "measured", "measured_fit")


@dataclass(frozen=True)
class EvalConfig:
    """What `tnctl evaluate` measures.

    Attributes:
        stride: steps between window starts along the validation data.
        short: the MPC-horizon prediction length, steps.
        closed_loop: the closed-loop test's prediction length, steps.
        free_fall: the free-fall test's prediction length, steps.
        long_seconds: length of the long free-fall prediction, s.
        settle_seconds: the final stretch of it compared with the hanging equilibrium, s.
        margin: samples kept before each window (the recurrent baselines' warm-up; the same windows for every model).
        plant_reference_episodes: open-loop episodes the plant's own long free fall is simulated for.
    """

    stride: int = 10
    short: int = 5
    closed_loop: int = 50
    free_fall: int = 100
    long_seconds: float = 30.0
    settle_seconds: float = 1.0
    margin: int = 10
    plant_reference_episodes: int = 16

    def __post_init__(self) -> None:
        for name in ("stride", "short", "closed_loop", "free_fall"):
            if not getattr(self, name) >= 1:
                raise ConfigError(f"EvalConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.margin < 0:
            raise ConfigError(f"EvalConfig.margin must be >= 0, got {self.margin}")
        if not 0 < self.settle_seconds < self.long_seconds:
            raise ConfigError(f"EvalConfig.long_seconds must be above settle_seconds ({self.settle_seconds:g} s), got {self.long_seconds}")

    def to_dict(self) -> dict:
        return asdict(self)


def wrap(a: torch.Tensor, angular: tuple[bool, ...] | None = None) -> torch.Tensor:
    """Position errors `(..., n)` with the angles wrapped; a slide's (`angular` False) as it is."""
    return wrap_positions(a, angular)


def _angular(model: AnyModel) -> tuple[bool, ...] | None:
    """The model's `angular` mask (None: every joint a hinge)."""
    return getattr(getattr(model, "config", None), "angular", None)


def warmup_of(model: AnyModel) -> int:
    return 0 if isinstance(model, TustinNet | RigidModel) else int(model.warmup)


@torch.no_grad()
def predict_from(model: AnyModel, x0: torch.Tensor, theta_past: torch.Tensor, u_past: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Predicted angles `(B, T, n)` at steps 1..T under torques `u (B, T, m)`: state models from `x0 (B, 2n)`,
    recurrent ones from the past window (`theta_past (B, W+1, n)`, `u_past (B, W, m)`)."""
    if isinstance(model, TustinNet | RigidModel):  # state models: rolled out from the start state
        return model.rollout(x0, u)[:, 1:, : model.n_dof]
    return model.predict(theta_past, u_past, u)


def _starts(ds: Dataset, horizon: int, cfg: EvalConfig) -> np.ndarray:
    """Window starts (sample indices) inside the validation split; the paper's rule needs one sample after the start."""
    s, t = ds.train_steps, ds.n_steps
    lo, hi = s + cfg.margin, t - horizon
    if hi < lo:
        raise ConfigError(f"validation split of {t - s} steps is too short for {horizon}-step predictions (+{cfg.margin} before)")
    return np.arange(lo, hi + 1, cfg.stride)


def _inputs(
    ds: Dataset, ep: np.ndarray, start: np.ndarray, horizon: int, past: int, source: str, model: AnyModel | None = None, margin: int = 10
) -> dict[str, torch.Tensor]:
    """Window tensors (float64) for episodes `ep` and starts `start` (same length).

    `measured_fit` (state models): the start state fitted by the model to the `margin` measured samples
    before the start (the information the recurrent baselines' warm-up gets), from the paper's rule there.
    """
    n = dataset_sizes(ds)[0]
    ang = ds.true_state[..., :n] if source == "true" else ds.measurement
    pidx = np.arange(-past, 1)
    steps = np.arange(horizon)
    if source == "true":
        x0 = ds.true_state[ep, start]
    elif source == "measured_fit" and isinstance(model, TustinNet) and margin > 0:
        first = start - margin
        two = torch.as_tensor(ds.measurement[ep[:, None], first[:, None] + np.arange(2)])
        y = torch.as_tensor(ds.measurement[ep[:, None], first[:, None] + np.arange(margin + 1)])
        u = torch.as_tensor(ds.torque[ep[:, None], first[:, None] + np.arange(margin)])
        x0 = fit_initial_state(model, initial_state(two, ds.dt), y, u, iterations=3)[0].numpy()
    else:
        two = ds.measurement[ep[:, None], start[:, None] + np.arange(2)]
        x0 = initial_state(torch.as_tensor(two), ds.dt).numpy()
    t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float64)  # noqa: E731
    return {
        "x0": t(x0),
        "theta_past": t(ang[ep[:, None], start[:, None] + pidx]),
        "u_past": t(ds.torque[ep[:, None], start[:, None] + pidx[:-1]]),
        "u": t(ds.torque[ep[:, None], start[:, None] + steps]),
        "truth": t(ds.true_state[ep[:, None], start[:, None] + steps + 1, :n]),
    }


def window_errors(model: AnyModel, ds: Dataset, kind: str, horizon: int, cfg: EvalConfig, source: str) -> torch.Tensor:
    """Wrapped angle errors `(W, horizon, n)` of all windows on the validation episodes of `kind`."""
    eps = ds.episodes(kind)
    if len(eps) == 0:
        return torch.zeros(0, horizon, dataset_sizes(ds)[0], dtype=torch.float64)
    starts = _starts(ds, horizon, cfg)
    ep = np.repeat(eps, len(starts))
    st = np.tile(starts, len(eps))
    b = _inputs(ds, ep, st, horizon, warmup_of(model), source, model, cfg.margin)
    return wrap(predict_from(model, b["x0"], b["theta_past"], b["u_past"], b["u"]) - b["truth"], _angular(model))


def rmse(err: torch.Tensor) -> float | None:
    if err.numel() == 0:
        return None
    val = float(torch.sqrt((err**2).mean()))
    return val if math.isfinite(val) else None


@torch.no_grad()
def long_free_fall(model: AnyModel, ds: Dataset, cfg: EvalConfig, source: str) -> tuple[torch.Tensor, np.ndarray, np.ndarray]:
    """Long predictions on the open-loop validation episodes: (angles `(E, L, n)`, episodes, torques `(E, L, m)`).

    Starts `margin` steps into the validation split, uses the recorded torques to its end, then zero torque.
    """
    eps = ds.episodes("open_loop")
    start = ds.train_steps + cfg.margin
    length = round(cfg.long_seconds / ds.dt)
    recorded = ds.torque[eps, start:]
    u = np.zeros((len(eps), length, dataset_sizes(ds)[1]))
    u[:, : min(length, recorded.shape[1])] = recorded[:, :length]
    if len(eps) == 0:  # a dataset without free falls (`collect --open-loop 0`): no long prediction to make
        return torch.zeros(0, length, dataset_sizes(ds)[0], dtype=torch.float64), eps, u
    b = _inputs(ds, eps, np.full(len(eps), start), 1, warmup_of(model), source, model, cfg.margin)
    theta = predict_from(model, b["x0"], b["theta_past"], b["u_past"], torch.as_tensor(u))
    return theta, eps, u


def hanging_error(theta: torch.Tensor, settle_steps: int, angular: tuple[bool, ...] | None = None) -> float | None:
    """RMS distance of the last `settle_steps` angles `(E, L, n)` from hanging `(pi, 0, ...)`.

    With slides (`angular`), over the hinges only, the first hinge hanging: a cart comes to rest anywhere
    on its track, so its position says nothing about the free fall's end."""
    if theta.shape[0] == 0:
        return None
    if angular is not None and not all(angular):
        theta = theta[..., [j for j, a in enumerate(angular) if a]]
        if theta.shape[-1] == 0:
            return None
    ref = torch.zeros(theta.shape[-1], dtype=theta.dtype)
    ref[0] = HANGING[0]
    return rmse(wrap(theta[:, -settle_steps:] - ref))


def true_long_free_fall(ds: Dataset, eps: np.ndarray, u: np.ndarray, cfg: EvalConfig) -> torch.Tensor | None:
    """The plant's own angles for `long_free_fall`'s torques (MuJoCo rebuilt from meta.json), or None if it cannot be rebuilt."""
    from tnctl.sim.dynamics import MujocoDynamics
    from tnctl.sim.model import PlantSpec, build

    try:
        source = ds.mechanism.get("source", ds.mechanism["name"])
        plant = build(PlantSpec(params=ds.meta.get("params", "nominal"), sets=tuple(ds.meta.get("sets", ())), mechanism=source))
    except ConfigError:
        return None
    if plant.xml_hash() != ds.meta.get("xml_hash"):
        return None
    dyn = MujocoDynamics(plant, ds.dt)
    x = torch.as_tensor(ds.true_state[eps, ds.train_steps + cfg.margin], dtype=torch.float64)
    out = []
    ut = torch.as_tensor(u)
    for k in range(u.shape[1]):
        x = dyn.step(x, ut[:, k])
        out.append(x[:, : dataset_sizes(ds)[0]])
    return torch.stack(out, dim=1)


def evaluate(model: AnyModel, ds: Dataset, cfg: EvalConfig | None = None, truth_reference: bool = True) -> dict:
    """All figures of the two tests, under `true` (top level) and `measured` initial states."""
    cfg = cfg or EvalConfig()
    n, m = dataset_sizes(ds)
    if model.config.n_dof != n:
        raise ConfigError(f"model has {model.config.n_dof} DOF, dataset has {n}")
    if model.n_u != m:
        raise ConfigError(f"model has {model.n_u} actuators, dataset has {m} torque columns")
    if abs(model.config.dt - ds.dt) > 1e-12:
        raise ConfigError(f"model was trained at dt = {model.config.dt} s, dataset has dt = {ds.dt} s")
    model = model.to(torch.float64).eval()
    settle = round(cfg.settle_seconds / ds.dt)
    result: dict = {}
    for source in SOURCES:
        r: dict = {}
        n_windows: dict = {}
        cl = window_errors(model, ds, "lqr", cfg.closed_loop, cfg, source)
        r["closed_loop_rmse_5"] = rmse(cl[:, : cfg.short])
        r["closed_loop_rmse_50"] = rmse(cl)
        r["closed_loop_final_rmse_50"] = rmse(cl[:, -1])
        n_windows["closed_loop"] = int(cl.shape[0])
        tg = window_errors(model, ds, "lqr_target", cfg.closed_loop, cfg, source)
        r["target_rmse_5"] = rmse(tg[:, : cfg.short])
        r["target_rmse_50"] = rmse(tg)
        n_windows["target"] = int(tg.shape[0])
        ff = window_errors(model, ds, "open_loop", cfg.free_fall, cfg, source)
        r["free_fall_rmse_100"] = rmse(ff)
        n_windows["free_fall"] = int(ff.shape[0])
        theta, eps, u = long_free_fall(model, ds, cfg, source)
        r["free_fall_final_error"] = hanging_error(theta, settle, _angular(model))
        n_windows["free_fall_long"] = len(eps)
        r["n_windows"] = n_windows
        r["rmse_by_step"] = {
            "closed_loop": [rmse(cl[:, k]) for k in range(cl.shape[1])] if cl.shape[0] else [],
            "free_fall": [rmse(ff[:, k]) for k in range(ff.shape[1])] if ff.shape[0] else [],
        }
        result[source] = r
    top = dict(result["true"])
    top["measured"] = result["measured"]
    top["measured_fit"] = result["measured_fit"]
    if truth_reference and len(ds.episodes("open_loop")):
        _, eps, u = long_free_fall(model, ds, cfg, "true")
        k = min(len(eps), cfg.plant_reference_episodes)  # MuJoCo's own long free fall is the slow part: a sample suffices
        truth = true_long_free_fall(ds, eps[:k], u[:k], cfg)
        top["plant_free_fall_final_error"] = hanging_error(truth, settle, _angular(model)) if truth is not None else None
    top["eval_config"] = cfg.to_dict()
    top["kinds"] = {k: len(ds.episodes(k)) for k in EPISODE_KINDS}
    return top


@dataclass
class Trace:
    """One validation episode with predictions, for plots and recordings.

    Attributes:
        name: `free_fall` or `closed_loop`.
        episode: episode index in the dataset.
        time: `(L,)` s from the episode start.
        true: `(L, n)` true angles; `measured`: `(L, n)` measured angles.
        predicted: `(L, n)` predicted angles (NaN where no prediction covers the sample).
        segments: `(start, stop)` sample ranges of the separate open-loop predictions inside `predicted`.
    """

    name: str
    episode: int
    time: np.ndarray
    true: np.ndarray
    measured: np.ndarray
    predicted: np.ndarray
    segments: list[tuple[int, int]]


@torch.no_grad()
def traces(model: AnyModel, ds: Dataset, cfg: EvalConfig | None = None) -> list[Trace]:
    """The first free-fall episode's long prediction over its validation split, and the first LQR episode's
    back-to-back 50-step predictions (each restarted from the true state)."""
    cfg = cfg or EvalConfig()
    model = model.to(torch.float64).eval()
    n, s, t_end = dataset_sizes(ds)[0], ds.train_steps, ds.n_steps
    start = s + cfg.margin
    out = []
    eps = ds.episodes("open_loop")
    if len(eps):
        e = int(eps[0])
        length = t_end - start
        b = _inputs(ds, np.array([e]), np.array([start]), length, warmup_of(model), "true")
        pred = predict_from(model, b["x0"], b["theta_past"], b["u_past"], b["u"])[0].numpy()
        idx = np.arange(start, t_end + 1)
        full = np.vstack([ds.true_state[e, start, :n], pred])
        out.append(Trace("free_fall", e, idx * ds.dt, ds.true_state[e, idx, :n], ds.measurement[e, idx], full, [(0, len(idx))]))
    eps = ds.episodes("lqr")
    if len(eps):
        e = int(eps[0])
        h = cfg.closed_loop
        starts = np.arange(start, t_end - h + 1, h)
        b = _inputs(ds, np.full(len(starts), e), starts, h, warmup_of(model), "true")
        pred = predict_from(model, b["x0"], b["theta_past"], b["u_past"], b["u"]).numpy()
        idx = np.arange(start, t_end + 1)
        full = np.full((len(idx), n), np.nan)
        segs = []
        for i, st in enumerate(starts):
            j = st - start
            full[j] = ds.true_state[e, st, :n]
            full[j + 1 : j + h + 1] = pred[i]
            segs.append((int(j), int(j + h + 1)))
        out.append(Trace("closed_loop", e, idx * ds.dt, ds.true_state[e, idx, :n], ds.measurement[e, idx], full, segs))
    return out
