"""The estimation experiment of `tnctl estimate`: UKF vs EKF (and jUKF) on one MuJoCo episode, against the
true state.

The episode runs first (LQR on the true state near upright, or a free fall); the estimators then see
exactly what a controller would have seen, step by step: the torque applied over the last period and
the noisy angles measured at its end. They start from a wrong estimate (zero velocity; angles at the
first measurement or at zero). Reported per estimator: RMSE of the angles and of the velocities after
the first `skip` seconds, the convergence time of the velocity error, the share of steps inside the
+-2 sigma band, and the update time (docs/estimation.md).

Kept as one module: the settings, the run, its metrics and its outputs describe one experiment, as
`tnctl.experiments.closed_loop` does for control.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from tnctl.estimation.config import FILTER_KINDS, EstimatorConfig, PerJoint, per_joint
from tnctl.estimation.config_file import load_estimator_file
from tnctl.estimation.ekf import EKF
from tnctl.estimation.factory import make_estimator
from tnctl.estimation.replay import EstimationTrace, replay
from tnctl.estimation.ukf import UKF
from tnctl.sim.controllers import FullStateLQR, ZeroController
from tnctl.sim.conventions import PAPER_START, STATE_FIELDS, format_state, index_fields, state_error
from tnctl.sim.design import design_dynamics, design_model
from tnctl.sim.dynamics import Dynamics, MujocoDynamics
from tnctl.sim.episode import Episode, Switch, run_episode
from tnctl.sim.errors import ConfigError
from tnctl.sim.lqr import LQRController
from tnctl.sim.mechanism import Mechanism
from tnctl.sim.model import DEFAULT_MECHANISM, PlantSpec, build, shipped_name
from tnctl.sim.plant import Plant, PlantConfig, check_initial_state
from tnctl.sim.switch import check_switch
from tnctl.threads import on_one_thread

if TYPE_CHECKING:
    from tnctl.viz.live import LiveStream

SCENARIOS = ("lqr", "free-fall")
#: `EstimatorConfig`'s numbers per joint (tuples of floats, not matrices): reported as they are.
PER_JOINT_NUMBERS = ("q_speed", "disturbance_q", "disturbance_rho", "disturbance_q_speed")
DYNAMICS = ("tn", "analytic", "mujoco")
INIT_ESTIMATES = ("measured", "zero")
#: Substeps of RK4 for `dynamics="analytic"` (one-step error against MuJoCo ~2e-5: `tnctl.sim.dynamics.AnalyticDynamics`).
ANALYTIC_SUBSTEPS = 2
_EST = EstimatorConfig()


@dataclass(frozen=True)
class EstimationSettings:
    """One estimation run, everything that determines it (the `--json` "settings").

    Attributes:
        scenario: "lqr" (full-state LQR near upright) or "free-fall" (no torque: a plant delay there needs torque noise).
        init: the plant's initial state `[q..., v...]` `(2n,)`.
        duration: s.
        estimators: of "ukf", "ekf", "jukf".
        dynamics: the estimators' model: "tn" (the Tustin-Net of `model`), "analytic" or "mujoco" (of `model_params`).
        model: Tustin-Net folder (None: the shipped one).
        model_params: parameter set of the analytic or MuJoCo model.
        init_estimate: the estimators' initial angles: "measured" (the first measurement) or "zero"; velocities 0.
        plant: the plant (`PlantSpec`: mechanism, parameter set, overrides, noises, delay); its mechanism is the
            analytic or MuJoCo model's too, and its measurement noise the estimators' R.
        seed: every random draw.
        sigma_points, alpha, beta, kappa: the sigma points (`EstimatorConfig`) of the UKF and jUKF (refused where neither
            runs; alpha and beta are Merwe's, refused with julier).
        q_theta, q_omega: process noise variance per step of the angles and of the velocities (the smoother's
            `SmootherConfig` takes standard deviations, named `_std`).
        p0_theta, p0_omega: initial variances.
        adapt, psi_q, psi_p0: the jUKF's adapted head parameters, their random walk and initial variance (psi_q and psi_p0
            refused on a rigid-body model, whose physical quantities the jUKF adapts).
        skip: the RMSEs are over the episode after this time, s.
        conv_tol: convergence: the velocity error's 2-norm (moving RMS over 0.1 s) stays below this, rad/s.
        estimator_config_file: an estimator-config file (`tnctl.estimation.config_file`): its learned values replace
            the ones above (the others stay); it needs dynamics "tn" with the model it was tuned with.
    """

    scenario: str = "lqr"
    init: tuple[float, ...] = PAPER_START
    duration: float = 5.0
    estimators: tuple[str, ...] = ("ukf", "ekf")
    dynamics: str = "tn"
    model: str | None = None
    model_params: str = "nominal"
    init_estimate: str = "measured"
    plant: PlantSpec = field(default_factory=PlantSpec)
    seed: int = 0
    sigma_points: str = _EST.sigma_points
    alpha: float = _EST.alpha
    beta: float = _EST.beta
    kappa: float = _EST.kappa
    q_theta: float = _EST.Q[0][0]
    q_omega: float = _EST.Q[2][2]
    p0_theta: float = _EST.P0[0][0]
    p0_omega: float = _EST.P0[2][2]
    adapt: str = _EST.adapt
    psi_q: float = _EST.psi_Q
    psi_p0: float = _EST.psi_P0
    skip: float = 0.5
    conv_tol: float = 0.1
    estimator_config_file: str | None = None

    def __post_init__(self) -> None:
        for name, valid in (("scenario", SCENARIOS), ("dynamics", DYNAMICS), ("init_estimate", INIT_ESTIMATES)):
            if getattr(self, name) not in valid:
                raise ConfigError(f"EstimationSettings.{name} {getattr(self, name)!r} is unknown; valid: {', '.join(valid)}")
        kinds = tuple(self.estimators)
        bad = [k for k in kinds if k not in FILTER_KINDS]
        if bad or not kinds:
            raise ConfigError(
                f"EstimationSettings.estimators: unknown {', '.join(map(repr, bad)) or 'empty list'}; valid: {', '.join(FILTER_KINDS)}"
            )
        if len(set(kinds)) != len(kinds):
            raise ConfigError(f"EstimationSettings.estimators {','.join(kinds)}: an estimator is named twice")
        self._refuse_what_does_nothing(kinds)
        if "jukf" in kinds and self.dynamics != "tn":
            raise ConfigError("EstimationSettings.estimators: jukf adapts the Tustin-Net's head: it needs EstimationSettings.dynamics tn")
        if self.dynamics == "tn" and self.model_params != "nominal":
            raise ConfigError(
                "EstimationSettings.model_params sets the analytic or MuJoCo model: it needs EstimationSettings.dynamics analytic|mujoco"
            )
        if self.dynamics != "tn" and self.model is not None:
            raise ConfigError("EstimationSettings.model is a Tustin-Net folder: it needs EstimationSettings.dynamics tn")
        object.__setattr__(self, "estimators", kinds)
        object.__setattr__(self, "init", tuple(float(v) for v in self.init))
        check_initial_state(np.asarray(self.init), PlantConfig().max_speed, "EstimationSettings.init", index_fields(len(self.init) // 2))
        for name in ("duration", "conv_tol", "q_theta", "q_omega", "p0_theta", "p0_omega"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ConfigError(f"EstimationSettings.{name} must be > 0, got {getattr(self, name)}")
        if not 0 <= self.skip < self.duration:
            raise ConfigError(f"EstimationSettings.skip {self.skip} s must be in [0, duration {self.duration}) s")
        if self.estimator_config_file is not None and self.dynamics != "tn":
            what = f"EstimationSettings.estimator_config_file {self.estimator_config_file}"
            raise ConfigError(f"{what} was tuned on a Tustin-Net: it needs EstimationSettings.dynamics tn")

    def _refuse_what_does_nothing(self, kinds: tuple[str, ...]) -> None:
        """Refuse (one line) a value that would change nothing in this run: a jUKF setting without the jUKF, sigma points
        without the UKF or jUKF (Merwe's alpha and beta with Julier's points), a delay of no torque."""
        if "jukf" not in kinds:
            for name, default in (("adapt", _EST.adapt), ("psi_q", _EST.psi_Q), ("psi_p0", _EST.psi_P0)):
                if getattr(self, name) != default:
                    raise ConfigError(
                        f"EstimationSettings.{name} configures the jUKF, which EstimationSettings.estimators "
                        f"({','.join(kinds)}) does not run: add jukf"
                    )
        if not {"ukf", "jukf"} & set(kinds):  # the EKF linearises: it has no sigma points
            for name in ("sigma_points", "alpha", "beta", "kappa"):
                if getattr(self, name) != getattr(_EST, name):
                    raise ConfigError(
                        f"EstimationSettings.{name} shapes the sigma points of the UKF and the jUKF, which EstimationSettings.estimators "
                        f"({','.join(kinds)}) does not run: the EKF has none"
                    )
        elif self.sigma_points == "julier":
            for name in ("alpha", "beta"):
                if getattr(self, name) != getattr(_EST, name):
                    raise ConfigError(f"EstimationSettings.{name} is Merwe's: EstimationSettings.sigma_points julier takes kappa only")
        if self.scenario == "free-fall" and self.plant.delay > 0 and self.plant.torque_noise == 0:
            raise ConfigError(
                "PlantSpec.delay delays the torques, and EstimationSettings.scenario free-fall applies none (PlantSpec.torque_noise 0): "
                "the delay changes nothing"
            )

    def estimator_config(self) -> EstimatorConfig:
        r = max(self.plant.resolved_meas_noise(), 1e-6) ** 2  # a noise-free plant still needs R > 0
        config = EstimatorConfig(
            Q=per_joint(self.q_theta, self.q_omega),
            R=per_joint(r),
            P0=per_joint(self.p0_theta, self.p0_omega),
            sigma_points=self.sigma_points,
            alpha=self.alpha,
            beta=self.beta,
            kappa=self.kappa,
            psi_Q=self.psi_q,
            psi_P0=self.psi_p0,
            adapt=self.adapt,
        )
        return config if self.estimator_config_file is None else load_estimator_file(self.estimator_config_file).apply(config)


@dataclass
class EstimationResult:
    """An episode, each estimator's trace over it, the metrics (with the settings) and the model used."""

    episode: Episode
    traces: list[EstimationTrace]
    metrics: dict
    plant: Plant
    model_info: dict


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


def metrics(
    trace: EstimationTrace,
    ep: Episode,
    skip: float,
    conv_tol: float,
    fields: tuple[str, ...] = STATE_FIELDS,
    angular: tuple[bool, ...] | None = None,
) -> dict:
    """RMSEs after `skip` s, convergence time, +-2 sigma coverage, update times (`fields`: the state's names;
    `angular`: which positions are angles, None every one).

    `rmse_theta` and `rmse_omega` pool the positions and the velocities of every joint: on a mechanism
    with slides they mix rad and m (the per-field `rmse` keeps them apart)."""
    t = ep.time
    n = len(fields) // 2
    err = state_error(trace.estimate, ep.true_state, angular)
    late = t >= skip - 1e-9
    if not late.any():
        raise ConfigError(f"EstimationSettings.skip {skip} s leaves no samples of the {t[-1]:g} s episode")
    e = err[late]
    inside = np.abs(e) <= 2.0 * trace.std[late]
    ms = trace.update_s * 1e3
    return {
        "rmse_theta": float(np.sqrt(np.mean(e[:, :n] ** 2))),
        "rmse_omega": float(np.sqrt(np.mean(e[:, n : 2 * n] ** 2))),
        "rmse": dict(zip(fields, np.sqrt(np.mean(e[:, : 2 * n] ** 2, axis=0)).tolist(), strict=True)),
        "max_abs_error": dict(zip(fields, np.abs(e[:, : 2 * n]).max(axis=0).tolist(), strict=True)),
        "convergence_time_s": convergence_time(t, np.linalg.norm(err[:, n : 2 * n], axis=1), conv_tol),
        "coverage_2sigma": dict(zip(fields, inside[:, : 2 * n].mean(axis=0).tolist(), strict=True)),
        "update_ms_median": float(np.median(ms)),
        "update_ms_mean": float(np.mean(ms)),
        "skipped_measurements": trace.skipped,
    }


def linearization_gap(model: Any, config: EstimatorConfig, trace: EstimationTrace, ep: Episode) -> dict:
    """How far the UKF's unscented prediction is from the EKF's linearised one, along the UKF's own posteriors.

    Returns medians and maxima over the episode of `|P_ut - F P F'| / |F P F'|` (Frobenius) and of
    the largest mean difference in prior standard deviations. Near zero, the two filters cannot differ.
    The trace holds the mechanism's state only, so a disturbance state is left out: it enters the step linearly,
    where the two predictions agree; the gap is the model's nonlinearity.
    """
    config = dataclasses.replace(config, disturbance_q=0.0, disturbance_q_speed=0.0)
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


def load_dynamics(kind: str, model_dir: str | None, model_params: str, mechanism: str = DEFAULT_MECHANISM) -> tuple[Dynamics, dict]:
    """The estimators' model and a description of it for the JSON."""
    if kind == "tn":
        from tnctl.models.checkpoint import check_mechanism, load_model, no_shipped_model, read_config, shipped_model

        mech = build(PlantSpec(params=model_params, mechanism=mechanism)).mechanism
        name = shipped_name(mechanism)
        if model_dir is not None:
            path = Path(model_dir)
        elif name is not None and shipped_model(name).exists():
            path = shipped_model(name)
        else:
            raise no_shipped_model(mechanism, mech.name, "EstimationSettings.dynamics 'analytic' (the design model) or 'mujoco'")
        check_mechanism(read_config(path), mech.record(), f"model {path}")
        return load_model(path, n_dof=mech.n, n_u=mech.m), {"dynamics": "tn", "model": str(path)}
    spec = PlantSpec(params=model_params, mechanism=mechanism)
    pm = build(spec)
    if kind == "analytic":
        # The design model: the Lagrangian double pendulum, or MuJoCo's equations on any other mechanism.
        return design_dynamics(pm, substeps=ANALYTIC_SUBSTEPS), {
            "dynamics": "analytic",
            "model_params": model_params,
            "substeps": ANALYTIC_SUBSTEPS,
        }
    return MujocoDynamics(pm), {"dynamics": "mujoco", "model_params": model_params}


def check_model_fits(dynamics: Dynamics, mech: Mechanism, model_info: dict) -> None:
    """A model of another size than the mechanism is refused with one line (before any episode runs)."""
    n_u = getattr(dynamics, "n_u", dynamics.n_dof)
    if (dynamics.n_dof, n_u) != (mech.n, mech.m):
        what = model_info.get("model", model_info["dynamics"])
        raise ConfigError(
            f"the model {what} has {dynamics.n_dof} joints and {n_u} actuators; the mechanism {mech.describe()} has {mech.n} and {mech.m}"
        )


def _model_identity(model_info: dict) -> dict | None:
    """Folder and weights sha256 of a Tustin-Net (None for the analytic and MuJoCo models: their parameter set is in the settings)."""
    if model_info["dynamics"] != "tn":
        return None
    from tnctl.models.checkpoint import read_config

    return {"path": model_info["model"], "weights_sha256": read_config(model_info["model"])["weights_sha256"]}


@on_one_thread
def run_estimation(
    settings: EstimationSettings, progress: Callable[[int], None] | None = None, live: LiveStream | None = None
) -> EstimationResult:
    """Build the model and the estimators (config errors first), run the episode, replay each estimator, measure.

    With `live`, the episode (truth, measurements, torques, 3D) streams into it as it runs; the estimates, replayed
    after the episode, follow in the recording's final pass (`write_outputs(live=...)`)."""
    progress = progress or (lambda _n: None)
    config = settings.estimator_config()
    spec = settings.plant
    dynamics, model_info = load_dynamics(settings.dynamics, settings.model, settings.model_params, spec.mechanism)
    plant = Plant.from_spec(spec.model(), PlantConfig.of(spec), np.random.default_rng(settings.seed))
    mech = plant.mechanism
    check_model_fits(dynamics, mech, model_info)
    if "jukf" in settings.estimators and callable(getattr(dynamics, "step_with_params", None)):  # `make_estimator`'s test
        given = [f"EstimationSettings.{n}" for n, d in (("psi_q", _EST.psi_Q), ("psi_p0", _EST.psi_P0)) if getattr(settings, n) != d]
        if given:
            raise ConfigError(
                f"{', '.join(given)}: the jUKF adapts a Tustin-Net's head, and the model {model_info['model']} is a rigid-body model: "
                "the jUKF adapts its physical quantities instead"
            )
    if settings.estimator_config_file is not None:
        tuned = load_estimator_file(settings.estimator_config_file)
        tuned.check_for(mech.record(), (_model_identity(model_info) or {}).get("weights_sha256"))
    estimators = {k: make_estimator(k, dynamics, config) for k in settings.estimators}
    lqr = settings.scenario == "lqr"
    ctrl = FullStateLQR(LQRController(design_model(plant.plant_model), plant=plant.plant_model.options)) if lqr else ZeroController(mech.m)
    feed = None
    if live is not None:
        from tnctl.viz.estimation import estimate_blueprint
        from tnctl.viz.live import EpisodeFeed

        kinds = list(settings.estimators)
        blueprint = estimate_blueprint(mech, kinds, [k for k in kinds if k == "jukf"], settings.scenario == "lqr")
        feed = EpisodeFeed(live, plant, plant.dt, blueprint)
    switches = [Switch(t, to) for t, to in spec.switch_plants()]
    for sw in switches:  # a switch the running model cannot take is refused now, not mid-episode
        check_switch(plant.model, sw.spec)
    ep = run_episode(plant, ctrl, np.asarray(settings.init), settings.duration, switches=switches, progress=progress, on_step=feed)
    theta0 = ep.measurement[0] if settings.init_estimate == "measured" else np.zeros(mech.n)
    x0_est = np.concatenate([theta0, np.zeros(mech.n)])
    traces = []
    for k in settings.estimators:
        traces.append(replay(k, estimators[k], ep, x0_est))
        progress(len(ep.torque))
    result: dict[str, Any] = {}
    if ep.status == "ok" or ep.time[-1] >= settings.skip:
        result = {
            k: metrics(tr, ep, settings.skip, settings.conv_tol, mech.state_fields, mech.angular)
            for k, tr in zip(settings.estimators, traces, strict=True)
        }
        for k, tr in zip(settings.estimators, traces, strict=True):
            if k == "jukf" and tr.extra.size:  # the jUKF's extra entries are psi (the UKF's and EKF's: a disturbance)
                result[k]["psi_change_norm_final"] = float(np.linalg.norm(tr.extra[-1] - tr.extra[0]))
                result[k]["psi_finite"] = bool(np.isfinite(tr.extra).all())
        if "ukf" in result and "ekf" in result and result["ekf"]["rmse_omega"] > 0:
            result["rmse_omega_ukf_over_ekf"] = result["ukf"]["rmse_omega"] / result["ekf"]["rmse_omega"]
            result["ut_vs_linearization"] = linearization_gap(dynamics, config, traces[settings.estimators.index("ukf")], ep)
    result["episode"] = {"status": ep.status, "duration_s": float(ep.time[-1]), "steps": len(ep.torque)}
    s = asdict(settings)
    result["settings"] = {
        "mechanism": spec.mechanism, "scenario": s["scenario"], "init": format_state(settings.init, mech.state_fields),
        "init_estimate": s["init_estimate"], "x0_estimate": format_state(x0_est, mech.state_fields),
        "duration": s["duration"], "seed": s["seed"], "params": spec.params, "sets": list(spec.sets),
        "meas_noise": spec.resolved_meas_noise(), "torque_noise": spec.torque_noise, "skip": s["skip"], "conv_tol": s["conv_tol"],
        **model_info,
        "estimator_config_file": settings.estimator_config_file,
        "estimator_config": {k: _reported(k, v, mech.n) for k, v in config.__dict__.items()},
    }  # fmt: skip
    return EstimationResult(ep, traces, result, plant, model_info)


def _reported(name: str, value: Any, n_dof: int) -> Any:
    """An `EstimatorConfig` value as the JSON reports it: covariances as full nested lists, the rest as they are."""
    if not isinstance(value, tuple) or name in PER_JOINT_NUMBERS:
        return value
    return list(map(list, value.expand(n_dof) if isinstance(value, PerJoint) else value))


def model_identity(model_info: dict) -> dict | None:
    """Folder and weights sha256 of a Tustin-Net (None for the analytic and MuJoCo models: their parameter set is in the settings)."""
    if model_info["dynamics"] != "tn":
        return None
    from tnctl.models.checkpoint import read_config

    return {"path": model_info["model"], "weights_sha256": read_config(model_info["model"])["weights_sha256"]}


def write_outputs(
    result: EstimationResult,
    *,
    json: str | Path | None = None,
    rrd: str | Path | None = None,
    plots: str | Path | None = None,
    live: LiveStream | None = None,
) -> list[Path]:
    """The run's JSON, recording and figures (whichever are asked for); returns the figure files written. With `live`,
    the recording's rows the run has not streamed yet go to the viewer as well (even without `rrd`)."""
    from tnctl.sim.io import atomic_write_json

    s, ep = result.metrics["settings"], result.episode
    kinds = [t.kind for t in result.traces]
    if json:
        atomic_write_json(json, result.metrics)
    if rrd or live is not None:  # rerun imported only here: a run that records nothing does not pay for it
        from tnctl.viz.estimation import write_rrd
        from tnctl.viz.recording import run_properties

        outcome = {k: result.metrics[k] for k in kinds if k in result.metrics}
        props = run_properties("estimate", s, model=model_identity(result.model_info), outcome=outcome)
        upright = (0.0,) * result.plant.mechanism.n
        target = upright if s["scenario"] == "lqr" else None
        write_rrd(rrd or None, ep, result.plant, result.traces, target=target, properties=props, live=live)
    if not plots:
        return []
    from tnctl.viz.estimation import write_plots

    info = result.model_info
    scenario = f"{s['scenario']} scenario, {s['params']} plant, estimators on the {info['dynamics']} model" + (
        f" ({Path(info['model']).name})" if "model" in info else f" ({info['model_params']})"
    )
    mech = result.plant.mechanism
    return write_plots(plots, ep, result.traces, skip=s["skip"], scenario=scenario, fields=mech.state_fields, angular=mech.angular)
