"""`tnctl estimate`: UKF vs EKF (and jUKF) on one MuJoCo episode, against the true state.

The episode runs first (LQR on the true state near upright, or a free fall); the estimators then
see exactly what a controller would have seen, step by step: the torque applied over the last
period and the noisy angles measured at its end. They start from a wrong estimate (zero
velocity; angles at the first measurement or at zero). Reported per estimator: RMSE of the angles
and of the velocities after the first `--skip` seconds, the convergence time of the velocity
error, the share of steps inside the +-2 sigma band, and the update time.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from sim.analytic import LagrangianModel
from sim.controllers import FullStateLQR, ZeroController
from sim.conventions import CONTROL_PERIOD, STATE_FIELDS, format_state, wrap_angle
from sim.dynamics import AnalyticDynamics, MujocoDynamics
from sim.episode import Episode, run_episode
from sim.errors import ConfigError
from sim.io import atomic_write_json, check_writable
from sim.lqr import LQRController
from sim.model import ModelSpec, build
from sim.params import PhysicalParams
from sim.plant import Plant
from tnctl.cli.commands import COMMANDS
from tnctl.cli.options import (
    Progress,
    add_plant_args,
    add_seed_arg,
    check_duration,
    model_spec,
    name_fields,
    parse_init,
    plant_config,
    positive,
)
from tnctl.estimation.base import KINDS, EstimatorConfig
from tnctl.estimation.factory import make_estimator

if TYPE_CHECKING:
    import rerun.blueprint as rrb

SCENARIOS = ("lqr", "free-fall")
DYNAMICS = ("tn", "analytic", "mujoco")
INIT_ESTIMATES = ("measured", "zero")
#: Substeps of RK4 for `--dynamics analytic` (one-step error against MuJoCo ~2e-5, sim/dynamics.py).
ANALYTIC_SUBSTEPS = 2
COLORS = {"ukf": (230, 120, 30), "ekf": (150, 60, 200), "jukf": (40, 170, 90)}
#: What one step of the episode costs per estimator replaying it (estimate, covariance, timing, copies), bytes, generously.
BYTES_PER_STEP = 2048


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("estimate", help=COMMANDS["estimate"])
    p.add_argument("--scenario", default="lqr", help="lqr (full-state LQR near upright, default) or free-fall (no torque)")
    p.add_argument(
        "--init", default="theta1=0.1,theta2=-0.1", metavar="theta1=..,theta2=..,omega1=..,omega2=..",
        help="plant's initial state; unnamed fields are 0 (default theta1=0.1,theta2=-0.1)",
    )  # fmt: skip
    p.add_argument("--duration", type=float, default=5.0, metavar="S", help="episode length in s (default 5)")
    p.add_argument("--estimators", default="ukf,ekf", metavar="K1,K2", help=f"comma-separated, of {', '.join(KINDS)} (default ukf,ekf)")
    p.add_argument(
        "--dynamics", default="tn", help="the estimators' model: tn (the Tustin-Net of --model, default), analytic (Lagrangian, "
        "RK4) or mujoco (MuJoCo's own step); analytic and mujoco use --model-params",
    )  # fmt: skip
    p.add_argument("--model", metavar="MODELDIR", help="Tustin-Net folder (default: the shipped assets/models/tn_nominal)")
    p.add_argument(
        "--model-params", default="nominal", metavar="NAME|PATH", help="parameter set of --dynamics analytic|mujoco (default nominal)"
    )
    p.add_argument(
        "--init-estimate", default="measured", help="the estimators' initial angles: measured (the first measurement, default) or zero; "
        "velocities start at zero",
    )  # fmt: skip
    add_plant_args(p)
    add_seed_arg(p)
    d = EstimatorConfig()
    e = p.add_argument_group("estimators")
    e.add_argument("--sigma-points", default=d.sigma_points, help=f"merwe or julier (default {d.sigma_points})")
    e.add_argument("--alpha", type=float, default=d.alpha, help=f"Merwe's spread alpha > 0 (default {d.alpha:g})")
    e.add_argument("--beta", type=float, default=d.beta, help=f"Merwe's beta (default {d.beta:g})")
    e.add_argument("--kappa", type=float, default=d.kappa, help=f"kappa (Merwe's secondary scaling, Julier's kappa; default {d.kappa:g})")
    e.add_argument(
        "--q-theta",
        type=float,
        default=d.Q[0][0],
        metavar="VAR",
        help=f"process noise variance per step of the angles (default {d.Q[0][0]:g})",
    )
    e.add_argument(
        "--q-omega",
        type=float,
        default=d.Q[2][2],
        metavar="VAR",
        help=f"process noise variance per step of the velocities (default {d.Q[2][2]:g})",
    )
    e.add_argument(
        "--p0-theta", type=float, default=d.P0[0][0], metavar="VAR", help=f"initial variance of the angles (default {d.P0[0][0]:g})"
    )
    e.add_argument(
        "--p0-omega", type=float, default=d.P0[2][2], metavar="VAR", help=f"initial variance of the velocities (default {d.P0[2][2]:g})"
    )
    e.add_argument("--adapt", default=d.adapt, help=f"jUKF: head parameters to adapt (default {d.adapt}; e.g. biases, weight:elbow)")
    e.add_argument(
        "--psi-q", type=float, default=d.psi_Q, metavar="VAR", help=f"jUKF: random-walk variance of psi per step (default {d.psi_Q:g})"
    )
    e.add_argument("--psi-p0", type=float, default=d.psi_P0, metavar="VAR", help=f"jUKF: initial variance of psi (default {d.psi_P0:g})")
    m = p.add_argument_group("metrics")
    m.add_argument("--skip", type=float, default=0.5, metavar="S", help="RMSEs are over the episode after this time (default 0.5 s)")
    m.add_argument(
        "--conv-tol", type=float, default=0.1, metavar="RAD_S",
        help="convergence: the first time after which the velocity error's 2-norm (moving RMS over 0.1 s) stays below this "
        "(default 0.1 rad/s)",
    )  # fmt: skip
    out = p.add_argument_group("outputs")
    out.add_argument("--json", metavar="FILE", help="metrics per estimator (keys ukf, ekf, ...) and settings as JSON")
    out.add_argument("--rrd", metavar="FILE.rrd", help="rerun recording: truth, measurements, estimates with +-2 sigma bands")
    out.add_argument("--plots", metavar="DIR", help="figures, PNG and PDF: estimation error per state and its 2-norm over time")
    name_fields(
        p,
        {
            "EstimatorConfig.sigma_points": "--sigma-points", "EstimatorConfig.alpha": "--alpha", "EstimatorConfig.beta": "--beta",
            "EstimatorConfig.kappa": "--kappa", "EstimatorConfig.psi_Q": "--psi-q", "EstimatorConfig.psi_P0": "--psi-p0",
            "EstimatorConfig.adapt": "--adapt", "MerweScaledSigmaPoints.alpha": "--alpha", "MerweScaledSigmaPoints.kappa": "--kappa",
            "JulierSigmaPoints.kappa": "--kappa",
        },
    )  # fmt: skip
    p.set_defaults(func=run)


# -- replay and metrics ------------------------------------------------------------------------------
@dataclass
class Trace:
    """One estimator's run over an episode.

    Attributes:
        kind: "ukf", "ekf" or "jukf".
        estimate: `(T+1, 4)` pendulum state estimate at each measurement time.
        std: `(T+1, 4)` its standard deviations.
        cov: `(T+1, 4, 4)` the covariance of the pendulum state.
        update_s: `(T,)` wall time of each `step`, s.
        skipped: measurements the estimator rejected.
        extra: `(T+1, k)` further estimated entries (the jUKF's psi), else empty.
    """

    kind: str
    estimate: np.ndarray
    std: np.ndarray
    cov: np.ndarray
    update_s: np.ndarray
    skipped: int = 0
    extra: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))


def replay(kind: str, estimator: Any, ep: Episode, x0: np.ndarray) -> Trace:
    """Run `estimator` over `ep`'s measurements and applied torques from the initial estimate `x0` `(4,)`."""
    n = len(ep.torque)
    est = np.empty((n + 1, 4))
    std = np.empty((n + 1, 4))
    cov = np.empty((n + 1, 4, 4))
    upd = np.empty(n)
    extra: list[np.ndarray] = []
    estimator.reset(torch.as_tensor(x0, dtype=torch.float64))

    def record(k: int) -> None:
        est[k] = estimator.x[:4].numpy()
        cov[k] = estimator.P[:4, :4].numpy()
        std[k] = np.sqrt(np.clip(np.diagonal(cov[k]), 0.0, None))
        if estimator.n > 4:
            extra.append(estimator.x[4:].numpy().copy())

    record(0)
    us, ys = torch.from_numpy(ep.torque), torch.from_numpy(ep.measurement)
    for k in range(n):
        t0 = time.perf_counter()
        estimator.step(us[k], ys[k + 1])
        upd[k] = time.perf_counter() - t0
        record(k + 1)
    return Trace(kind, est, std, cov, upd, estimator.skipped, np.asarray(extra) if extra else np.zeros((0, 0)))


def state_error(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """`estimate - truth` `(..., 4)` with the angle part wrapped."""
    e = estimate - truth
    e[..., :2] = wrap_angle(e[..., :2])
    return e


#: Samples of the moving RMS the convergence time is judged on (0.1 s): one noise spike is not divergence.
CONV_WINDOW = 10


def convergence_time(t: np.ndarray, norm: np.ndarray, tol: float, window: int = CONV_WINDOW) -> float | None:
    """The first time after which the moving RMS of `norm` over `window` samples stays below `tol` (None if it ends above)."""
    sq = np.concatenate([[0.0], np.cumsum(norm**2)])
    idx = np.arange(len(norm))
    lo = np.maximum(idx - window + 1, 0)
    rms = np.sqrt((sq[idx + 1] - sq[lo]) / (idx + 1 - lo))
    above = np.flatnonzero(rms >= tol)
    if len(above) == 0:
        return float(t[0])
    return None if above[-1] == len(norm) - 1 else float(t[above[-1] + 1])


def metrics(trace: Trace, ep: Episode, skip: float, conv_tol: float) -> dict:
    """RMSEs after `skip` s, convergence time, +-2 sigma coverage, update times."""
    t = ep.time
    err = state_error(trace.estimate, ep.true_state)
    late = t >= skip - 1e-9
    if not late.any():
        raise ConfigError(f"--skip {skip} s leaves no samples of the {t[-1]:g} s episode")
    e = err[late]
    inside = np.abs(e) <= 2.0 * trace.std[late]
    ms = trace.update_s * 1e3
    return {
        "rmse_theta": float(np.sqrt(np.mean(e[:, :2] ** 2))),
        "rmse_omega": float(np.sqrt(np.mean(e[:, 2:] ** 2))),
        "rmse": dict(zip(STATE_FIELDS, np.sqrt(np.mean(e**2, axis=0)).tolist(), strict=True)),
        "max_abs_error": dict(zip(STATE_FIELDS, np.abs(e).max(axis=0).tolist(), strict=True)),
        "convergence_time_s": convergence_time(t, np.linalg.norm(err[:, 2:], axis=1), conv_tol),
        "coverage_2sigma": dict(zip(STATE_FIELDS, inside.mean(axis=0).tolist(), strict=True)),
        "update_ms_median": float(np.median(ms)),
        "update_ms_mean": float(np.mean(ms)),
        "skipped_measurements": trace.skipped,
    }


def linearization_gap(model: Any, config: EstimatorConfig, trace: Trace, ep: Episode) -> dict:
    """How far the UKF's unscented prediction is from the EKF's linearised one, along the UKF's own posteriors.

    Returns medians and maxima over the episode of `|P_ut - F P F'| / |F P F'|` (Frobenius) and of
    the largest mean difference in prior standard deviations. Near zero, the two filters cannot differ.
    """
    from tnctl.estimation.ekf import EKF
    from tnctl.estimation.ukf import UKF

    ukf, ekf = UKF(model, config), EKF(model, config)
    cov, mean = [], []
    with torch.no_grad():
        for k in range(len(ep.torque)):
            x, P, u = torch.from_numpy(trace.estimate[k]), torch.from_numpy(trace.cov[k]), torch.from_numpy(ep.torque[k])
            xu, Pu = ukf.predict(x, P, u)
            xe, Pe = ekf.predict(x, P, u)
            cov.append(float((Pu - Pe).norm() / Pe.norm()))
            mean.append(float(((xu - xe) / Pe.diagonal().sqrt()).abs().max()))
    return {
        "cov_rel_median": float(np.median(cov)), "cov_rel_max": float(np.max(cov)),
        "mean_sigmas_median": float(np.median(mean)), "mean_sigmas_max": float(np.max(mean)),
    }  # fmt: skip


# -- models and settings ------------------------------------------------------------------------------
def load_dynamics(kind: str, model_dir: str | None, model_params: str) -> tuple[Any, dict]:
    """The estimators' model and a description of it for the JSON."""
    if kind == "tn":
        from tnctl.models.checkpoint import DEFAULT_MODEL_DIR, load_model

        path = Path(model_dir) if model_dir else DEFAULT_MODEL_DIR
        if model_dir is None and not path.exists():
            raise ConfigError(f"no shipped Tustin-Net at {path}; pass --model MODELDIR or --dynamics analytic|mujoco")
        return load_model(path), {"dynamics": "tn", "model": str(path)}
    spec = ModelSpec(params=model_params)
    pm = build(spec)
    if kind == "analytic":
        return AnalyticDynamics(LagrangianModel(PhysicalParams.from_model(pm.model)), substeps=ANALYTIC_SUBSTEPS), {
            "dynamics": "analytic",
            "model_params": model_params,
            "substeps": ANALYTIC_SUBSTEPS,
        }
    return MujocoDynamics(pm), {"dynamics": "mujoco", "model_params": model_params}


def _model_identity(model_info: dict) -> dict | None:
    """Folder and weights sha256 of a Tustin-Net (None for the analytic and MuJoCo models: their parameter set is in the settings)."""
    if model_info["dynamics"] != "tn":
        return None
    from tnctl.models.checkpoint import read_config

    return {"path": model_info["model"], "weights_sha256": read_config(model_info["model"])["weights_sha256"]}


def estimator_config(args: argparse.Namespace, meas_std: float) -> EstimatorConfig:
    r = max(meas_std, 1e-6) ** 2  # a noise-free plant still needs R > 0
    for name in ("q_theta", "q_omega", "p0_theta", "p0_omega"):
        positive("--" + name.replace("_", "-"), getattr(args, name))
    return EstimatorConfig(
        Q=(args.q_theta, args.q_theta, args.q_omega, args.q_omega),
        R=(r, r),
        P0=(args.p0_theta, args.p0_theta, args.p0_omega, args.p0_omega),
        sigma_points=args.sigma_points,
        alpha=args.alpha,
        beta=args.beta,
        kappa=args.kappa,
        psi_Q=args.psi_q,
        psi_P0=args.psi_p0,
        adapt=args.adapt,
    )


def parse_kinds(text: str, dynamics: str) -> list[str]:
    kinds = [k.strip() for k in text.split(",") if k.strip()]
    bad = [k for k in kinds if k not in KINDS]
    if bad or not kinds:
        raise ConfigError(f"--estimators {text!r}: unknown {', '.join(map(repr, bad)) or 'empty list'}; valid: {', '.join(KINDS)}")
    if len(set(kinds)) != len(kinds):
        raise ConfigError(f"--estimators {text!r}: an estimator is named twice")
    if "jukf" in kinds and dynamics != "tn":
        raise ConfigError("--estimators jukf adapts the Tustin-Net's head: it needs --dynamics tn")
    return kinds


# -- outputs -------------------------------------------------------------------------------------------
def _band_paths(kind: str, name: str) -> tuple[str, str, str]:
    base = f"/estimate/{kind}/{name}"
    return base, base + "_upper", base + "_lower"


def estimate_blueprint(kinds: list[str], psi_kinds: tuple[str, ...] | list[str] = (), target: bool = False) -> rrb.Blueprint:
    """One plot per state (truth, measurement, each estimator with its +-2 sigma band), the error 2-norms,
    the torques with their limits, the jUKF's head change, beside the 3D view and the events."""
    import rerun.blueprint as rrb

    from tnctl.viz.recording import torque_view

    views = []
    for i, name in enumerate(STATE_FIELDS):
        contents = [f"+ /state/{name}"]
        if i < 2:  # angles: also measured, and the set point
            contents += [f"+ /measurement/{name}"] + ([f"+ /target/{name}"] if target else [])
        for kind in kinds:
            contents += [f"+ {p}" for p in _band_paths(kind, name)]
        unit = "rad" if i < 2 else "rad/s"
        views.append(rrb.TimeSeriesView(name=f"{name} ({unit})", origin="/", contents=contents))
    # One rule per estimator: a `*` inside a path is no wildcard in rerun's queries.
    norms = [f"+ /estimate/{k}/error_norm" for k in kinds]
    views += [rrb.TimeSeriesView(name="estimation error 2-norm", origin="/estimate", contents=norms), torque_view()]
    if psi_kinds:
        psi = [f"+ /estimate/{k}/psi_change_norm" for k in psi_kinds]
        views.append(rrb.TimeSeriesView(name="|psi - psi0|", origin="/estimate", contents=psi))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.Spatial3DView(name="pendulum", origin="/world"), rrb.TextLogView(name="events", origin="/events")),
            rrb.Grid(*views),
            column_shares=[1, 3],
        ),
        collapse_panels=True,
    )


def write_rrd(
    path: str,
    ep: Episode,
    params: PhysicalParams,
    traces: list[Trace],
    *,
    target: tuple[float, float] | None = None,
    properties: dict | None = None,
) -> None:
    """Truth and measurements (tnctl/recording.py paths) plus `/estimate/<kind>/...` per estimator.

    Args:
        target: the LQR's set point, drawn beside the angles (None: no set point, e.g. a free fall).
        properties: recording properties (`tnctl.viz.recording.run_properties`).
    """
    from tnctl.viz.recording import Recording, log_episode

    blueprint = estimate_blueprint([tr.kind for tr in traces], [tr.kind for tr in traces if tr.extra.size], target is not None)
    with Recording(path, blueprint, properties=properties) as rec:
        log_episode(rec, ep, params, target=target)
        for tr in traces:
            color = COLORS[tr.kind]
            faint = tuple(int(0.5 * c + 0.5 * 255) for c in color)
            for i, name in enumerate(STATE_FIELDS):
                mean, upper, lower = _band_paths(tr.kind, name)
                rec.series_style(mean, f"{name} {tr.kind}", color)
                rec.scalars(mean, ep.time, tr.estimate[:, i])
                rec.series_style(upper, f"{name} {tr.kind} +2 sigma", faint, width=0.8)
                rec.scalars(upper, ep.time, tr.estimate[:, i] + 2.0 * tr.std[:, i])
                rec.series_style(lower, f"{name} {tr.kind} -2 sigma", faint, width=0.8)
                rec.scalars(lower, ep.time, tr.estimate[:, i] - 2.0 * tr.std[:, i])
            norm_path = f"/estimate/{tr.kind}/error_norm"
            rec.series_style(norm_path, f"{tr.kind} |x_hat - x|", color)
            rec.scalars(norm_path, ep.time, np.linalg.norm(state_error(tr.estimate, ep.true_state), axis=1))
            if tr.extra.size:
                psi_path = f"/estimate/{tr.kind}/psi_change_norm"
                rec.series_style(psi_path, f"{tr.kind} |psi - psi0|", color)
                rec.scalars(psi_path, ep.time, np.linalg.norm(tr.extra - tr.extra[0], axis=1))


#: The figures of `--plots DIR` (PNG; a PDF beside each, `tnctl.viz.figures.FORMATS`).
PLOT_FILES = ("estimation_error.png", "estimation_error_norm.png")


def write_plots(folder: str, ep: Episode, traces: list[Trace], *, skip: float = 0.0, scenario: str = "") -> list[Path]:
    """The paper's figure: the estimation error per state and its 2-norm over time, one line per estimator.

    The y-limits fit what follows `skip` (what the RMSEs measure), so the start transient does not
    flatten the rest; the skipped part is shaded and, where it goes off scale, says how far.

    Args:
        skip: s at the start left out of the metrics (`--skip`).
        scenario: the episode, for the titles (e.g. "lqr scenario, nominal plant, tn model").
    Returns:
        The files written (PNG and PDF of each of `PLOT_FILES`).
    """
    from tnctl.viz.figures import pyplot, save_figure

    plt = pyplot()
    out: list[Path] = []
    late = ep.time >= skip - 1e-9
    errors = [state_error(tr.estimate, ep.true_state) for tr in traces]
    suffix = f"\n{scenario}" if scenario else ""
    fig, axes = plt.subplots(4, 1, figsize=(8, 8.5), sharex=True)
    for i, (ax, name) in enumerate(zip(axes, STATE_FIELDS, strict=True)):
        for z, (tr, err) in enumerate(zip(traces, errors, strict=True)):
            ax.plot(ep.time, err[:, i], label=tr.kind.upper(), **_style(z, tr.kind))
        ax.axhline(0.0, color="0.6", lw=0.6)
        ax.set_ylabel(f"{name} error\n({'rad' if i < 2 else 'rad/s'})")
        ax.grid(alpha=0.3)
        if skip > 0:
            peak = max(float(np.abs(e[late, i]).max()) for e in errors)
            _fit_after_skip(ax, skip, max(1.25 * peak, 1e-6), max(float(np.abs(e[:, i]).max()) for e in errors), symmetric=True)
    axes[0].legend(loc="upper right")
    axes[0].set_title("estimation error" + suffix, fontsize=10)
    axes[-1].set_xlabel("time (s)")
    fig.tight_layout()
    out += save_figure(fig, Path(folder) / PLOT_FILES[0])
    fig, ax = plt.subplots(figsize=(8, 3.8))
    norms = [np.linalg.norm(e, axis=1) for e in errors]
    for z, (tr, norm) in enumerate(zip(traces, norms, strict=True)):
        ax.semilogy(ep.time, norm, label=tr.kind.upper(), **_style(z, tr.kind))
    if skip > 0:
        tail = np.concatenate([n[late] for n in norms])
        tail = tail[tail > 0]
        if len(tail):
            ax.set_ylim(0.5 * tail.min(), 2.0 * tail.max())
        _fit_after_skip(ax, skip, None, max(float(n.max()) for n in norms), symmetric=False)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("|x_hat - x|_2")
    ax.set_title("estimation error 2-norm" + suffix, fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.tight_layout()
    out += save_figure(fig, Path(folder) / PLOT_FILES[1])
    return out


def _fit_after_skip(ax: Any, skip: float, limit: float | None, peak: float, symmetric: bool) -> None:
    """Shade `[0, skip]`; with `limit`, y-limits +-limit; say how far the skipped start goes off scale."""
    ax.axvspan(0.0, skip, color="0.85", alpha=0.5, lw=0, zorder=0, label=f"first {skip:g} s: not in the RMSE")
    if limit is not None and symmetric:
        ax.set_ylim(-limit, limit)
    top = ax.get_ylim()[1]
    if peak > top:
        ax.text(skip, top, f" start off scale (|peak| {peak:.3g})", fontsize=7, va="top", ha="left", color="0.3")


def _style(z: int, kind: str) -> dict:
    """Solid (wide), dashed, dotted in the order named, each drawn over the previous: coinciding curves stay visible."""
    return {"color": tuple(c / 255 for c in COLORS[kind]), "lw": 1.8 if z == 0 else 1.0, "ls": ("-", "--", ":")[z % 3], "zorder": 2 + z}


# -- the command ---------------------------------------------------------------------------------------
def run(args: argparse.Namespace) -> int:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # per-step work is a few small tensors: threads only add overhead (and spin on a busy machine)
    try:
        return _run(args)
    finally:
        torch.set_num_threads(threads)


def _run(args: argparse.Namespace) -> int:
    if args.scenario not in SCENARIOS:
        raise ConfigError(f"unknown --scenario {args.scenario!r}; valid: {', '.join(SCENARIOS)}")
    if args.dynamics not in DYNAMICS:
        raise ConfigError(f"unknown --dynamics {args.dynamics!r}; valid: {', '.join(DYNAMICS)}")
    if args.init_estimate not in INIT_ESTIMATES:
        raise ConfigError(f"unknown --init-estimate {args.init_estimate!r}; valid: {', '.join(INIT_ESTIMATES)}")
    kinds = parse_kinds(args.estimators, args.dynamics)
    steps = check_duration(args.duration, CONTROL_PERIOD, BYTES_PER_STEP * (1 + len(kinds)))
    positive("--conv-tol", args.conv_tol)
    if not 0 <= args.skip < args.duration:
        raise ConfigError(f"--skip {args.skip} s must be in [0, --duration {args.duration}) s")
    x0 = parse_init(args.init)
    for path, what, suffix in ((args.json, "--json", None), (args.rrd, "--rrd", ".rrd")):
        if path:
            check_writable(path, what, suffix)
    if args.plots:
        from tnctl.viz.figures import figure_paths

        for name in PLOT_FILES:
            for path in figure_paths(Path(args.plots) / name):
                check_writable(path, "--plots")
    config = estimator_config(args, args.meas_noise)
    dynamics, model_info = load_dynamics(args.dynamics, args.model, args.model_params)
    estimators = {k: make_estimator(k, dynamics, config) for k in kinds}  # config errors before the episode

    rng = np.random.default_rng(args.seed)
    plant = Plant.from_spec(model_spec(args), plant_config(args), rng)
    ctrl = FullStateLQR(LQRController(LagrangianModel(plant.params))) if args.scenario == "lqr" else ZeroController()
    with Progress(steps * (1 + len(kinds)), "estimate") as bar:
        ep = run_episode(plant, ctrl, x0, args.duration, progress=bar.update)
        theta0 = ep.measurement[0] if args.init_estimate == "measured" else np.zeros(2)
        x0_est = np.concatenate([theta0, np.zeros(2)])
        traces = []
        for k in kinds:
            traces.append(replay(k, estimators[k], ep, x0_est))
            bar.update(len(ep.torque))

    if ep.status != "ok" and ep.time[-1] < args.skip:
        print(f"{args.scenario} episode diverged at {ep.time[-1]:.2f} s, before --skip {args.skip:g} s: {ep.events[-1][1]}")
        return 1
    result: dict[str, Any] = {k: metrics(tr, ep, args.skip, args.conv_tol) for k, tr in zip(kinds, traces, strict=True)}
    for k, tr in zip(kinds, traces, strict=True):
        if tr.extra.size:
            result[k]["psi_change_norm_final"] = float(np.linalg.norm(tr.extra[-1] - tr.extra[0]))
            result[k]["psi_finite"] = bool(np.isfinite(tr.extra).all())
    if "ukf" in result and "ekf" in result and result["ekf"]["rmse_omega"] > 0:
        result["rmse_omega_ukf_over_ekf"] = result["ukf"]["rmse_omega"] / result["ekf"]["rmse_omega"]
        result["ut_vs_linearization"] = linearization_gap(dynamics, config, traces[kinds.index("ukf")], ep)
    result["episode"] = {"status": ep.status, "duration_s": float(ep.time[-1]), "steps": len(ep.torque)}
    result["settings"] = {
        "scenario": args.scenario, "init": format_state(x0), "init_estimate": args.init_estimate, "x0_estimate": format_state(x0_est),
        "duration": args.duration, "seed": args.seed, "params": args.params, "sets": list(args.sets), "meas_noise": args.meas_noise,
        "torque_noise": args.torque_noise, "skip": args.skip, "conv_tol": args.conv_tol, **model_info,
        "estimator_config": {k: (list(map(list, v)) if isinstance(v, tuple) else v) for k, v in config.__dict__.items()},
    }  # fmt: skip

    if args.json:
        atomic_write_json(args.json, result)
    if args.rrd:
        from tnctl.viz.recording import run_properties

        props = run_properties("estimate", result["settings"], model=_model_identity(model_info), outcome={k: result[k] for k in kinds})
        write_rrd(args.rrd, ep, plant.params, traces, target=(0.0, 0.0) if args.scenario == "lqr" else None, properties=props)
    scenario = f"{args.scenario} scenario, {args.params} plant, estimators on the {model_info['dynamics']} model" + (
        f" ({Path(model_info['model']).name})" if "model" in model_info else f" ({model_info['model_params']})"
    )
    written = write_plots(args.plots, ep, traces, skip=args.skip, scenario=scenario) if args.plots else []

    print(f"{args.scenario} episode, {ep.time[-1]:.2f} s ({ep.status}), estimators on the {model_info['dynamics']} model:")
    print(
        f"  {'':6} {'rmse_theta':>11} {'rmse_omega':>11} {'conv. time':>11} {'update ms':>10}   (rad, rad/s after {args.skip:g} s; median)"
    )
    for k in kinds:
        r = result[k]
        conv = "never" if r["convergence_time_s"] is None else f"{r['convergence_time_s']:.2f} s"
        print(f"  {k:6} {r['rmse_theta']:11.5f} {r['rmse_omega']:11.5f} {conv:>11} {r['update_ms_median']:10.3f}")
    if "rmse_omega_ukf_over_ekf" in result:
        gap = result["ut_vs_linearization"]
        print(
            f"  rmse_omega UKF / EKF = {result['rmse_omega_ukf_over_ekf']:.3f}; unscented vs linearised prediction along the UKF: "
            f"covariance {gap['cov_rel_median']:.1e} relative (median), mean {gap['mean_sigmas_median']:.1e} sigma"
        )
    for path in [args.json, args.rrd, *map(str, written)]:
        if path:
            print(f"wrote {path}")
    if args.rrd:
        print(f"view with: rerun {args.rrd}")
    for t, event in ep.events:
        if event.startswith("diverged"):
            print(f"  the episode diverged at {t:.2f} s: {event}")
    sys.stdout.flush()
    return 0 if ep.status == "ok" and all(math.isfinite(result[k]["rmse_omega"]) for k in kinds) else 1
