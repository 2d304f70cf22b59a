"""The closed loop: controllers that combine an estimator with the MPC, their trace, and the metrics.

    plant (MuJoCo) -> noisy angles y_k -> estimator.step(u_{k-1}, y_k) -> x_hat_k (+ psi)
                   -> [hooks: psi into the MPC's model, steady-state torque refresh]
                   -> mpc.solve(x_hat_k, u_{k-1}) -> u_k (within the bounds) -> plant

Every controller here follows `sim.episode.Controller` (`reset()`, `__call__(t, y, x_true) -> u`)
and records, per control step, the estimate, the MPC's solution (plan, predicted states, cost
parts, iterations, fallback) and the wall time of each part in a `Trace`. Estimator-based
controllers read `y` only; the full-state ones (the references) read `x_true`.

For adaptation (the joint UKF, issue 6) the MPC predicts with an `AdaptedTN` whose psi tensor is
overwritten in place every step by a hook (`PsiToModel`); `RefreshSteadyState` keeps the target's
steady-state torque that of the adapted model (what removes the tracking offset). Mid-episode
plant switches are `sim.episode.Switch`es passed to `run_control`; controllers are not told.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import rerun.blueprint as rrb
import torch

from sim.analytic import LagrangianModel
from sim.controllers import FullStateLQR
from sim.conventions import STATE_FIELDS, wrap_angle
from sim.dynamics import AnalyticDynamics, Dynamics
from sim.episode import Controller, Episode, Switch, run_episode
from sim.errors import ConfigError
from sim.lqr import LQRConfig, LQRController
from sim.model import ModelSpec, build
from sim.params import ACTUATORS, PhysicalParams
from sim.plant import OK, Plant, PlantConfig, check_initial_state
from sim.switch import check_switch
from tnctl.control.mpc import COST_PARTS, MPC, AdaptedTN, MPCConfig, MPCSolution
from tnctl.control.targets import SteadyStateSolver, Target, check_reachable, make_target
from tnctl.estimation.base import Estimator, EstimatorConfig
from tnctl.estimation.factory import make_estimator
from tnctl.models.checkpoint import DEFAULT_MODEL_DIR, load_model, read_config
from tnctl.models.tustin import TustinNet
from tnctl.viz.events import outcome_events
from tnctl.viz.recording import COLORS, Recording, log_episode, pendulum_points, run_properties, torque_view

CONTROLLERS = ("mpc", "mpc-analytic", "lqr")
ESTIMATORS = ("ukf", "ekf", "jukf", "none")
#: Time parts of one control step, in `Trace.timing` column order, s: wall time of the estimator, the
#: hooks, the MPC (of which the rollout + Jacobian and the QPs), the whole step, and the whole step's
#: CPU time of this thread (`step_cpu`: what the step costs even when a busy machine preempts it).
TIMING_PARTS = ("estimator", "hooks", "mpc", "rollout", "qp", "step", "step_cpu")
_STEP, _STEP_CPU = TIMING_PARTS.index("step"), TIMING_PARTS.index("step_cpu")


# -- the trace ------------------------------------------------------------------------------------------
class Trace:
    """What a controller did at each control step (appended in the hot loop, stacked on demand)."""

    def __init__(self) -> None:
        self.time: list[float] = []
        self.estimate: list[np.ndarray] = []
        self.solutions: list[MPCSolution] = []
        self.timing: list[tuple[float, ...]] = []

    def add(self, t: float, estimate: np.ndarray, solution: MPCSolution | None, timing: tuple[float, ...]) -> None:
        self.time.append(t)
        self.estimate.append(estimate)
        if solution is not None:
            self.solutions.append(solution)
        self.timing.append(timing)

    def __len__(self) -> int:
        return len(self.time)

    def arrays(self) -> dict[str, np.ndarray]:
        """`time (T,)`, `estimate (T, n)`, `timing (T, len(TIMING_PARTS))` s, and for MPC controllers
        `plan (T, N, m)`, `predicted (T, N + 1, 2m)`, `cost (T, len(COST_PARTS) + 1)` (parts, total),
        `iterations`, `qp_iterations`, `qp_converged`, `fallback` `(T,)`."""
        out = {
            "time": np.asarray(self.time, dtype=float),
            "estimate": np.asarray(self.estimate, dtype=float),
            "timing": np.asarray(self.timing, dtype=float).reshape(len(self.time), len(TIMING_PARTS)),
        }
        if self.solutions:
            s = self.solutions
            out["plan"] = np.stack([v.plan for v in s])
            out["predicted"] = np.stack([v.predicted for v in s])
            out["cost"] = np.array([[v.cost[p] for p in (*COST_PARTS, "total")] for v in s])
            out["iterations"] = np.array([v.iterations for v in s])
            out["qp_iterations"] = np.array([v.qp_iterations for v in s])
            out["qp_converged"] = np.array([v.qp_converged for v in s])
            out["fallback"] = np.array([v.fallback for v in s])
        return out


# -- controllers ----------------------------------------------------------------------------------------
class EstimatorMPC:
    """Output feedback: the estimator turns measured angles into a state, the MPC into a torque.

    Args:
        estimator: `reset(x0, P0)`, `step(u_prev, y) -> x (n,)` (the first 4 entries the pendulum state).
        mpc: the MPC (its model may be an `AdaptedTN` that a hook updates).
        x0: the estimator's initial mean `(n,)` or state `(4,)` (the paper: zeros).
        P0: its initial covariance (None: the estimator's configured one).
        hooks: callables run every step after the estimator, before the MPC (e.g. `PsiToModel`,
            `RefreshSteadyState`); timed together as "hooks".
    """

    def __init__(
        self,
        estimator: Estimator,
        mpc: MPC,
        x0: np.ndarray | None = None,
        P0: np.ndarray | None = None,
        hooks: Sequence[Callable[[], None]] = (),
    ) -> None:
        self.estimator, self.mpc, self.hooks = estimator, mpc, tuple(hooks)
        self.x0 = np.zeros(mpc.n_state) if x0 is None else np.asarray(x0, dtype=float)
        self.P0 = P0
        self.n_state = mpc.n_state
        self.reset()

    def reset(self) -> None:
        self.estimator.reset(torch.as_tensor(self.x0, dtype=torch.float64), None if self.P0 is None else torch.as_tensor(self.P0))
        self.mpc.reset()
        self._u_prev = np.zeros(self.mpc.n_input)
        self.trace = Trace()

    def __call__(self, t: float, y: np.ndarray, x: np.ndarray) -> np.ndarray:
        c0, t0 = time.thread_time(), time.perf_counter()
        self.estimator.step(torch.from_numpy(self._u_prev), torch.from_numpy(np.asarray(y, dtype=np.float64)))
        est = self.estimator.x.detach().numpy().copy()  # the full estimate: the jUKF's psi follows the state
        t1 = time.perf_counter()
        for hook in self.hooks:
            hook()
        t2 = time.perf_counter()
        sol = self.mpc.solve(est[: self.n_state], self._u_prev)
        t3 = time.perf_counter()
        self._u_prev = sol.u
        self.trace.add(t, est, sol, (t1 - t0, t2 - t1, t3 - t2, sol.rollout_s, sol.qp_s, t3 - t0, time.thread_time() - c0))
        return sol.u


class FullStateMPC:
    """The MPC fed with the true state (a reference: no estimation error)."""

    def __init__(self, mpc: MPC) -> None:
        self.mpc = mpc
        self.reset()

    def reset(self) -> None:
        self.mpc.reset()
        self._u_prev = np.zeros(self.mpc.n_input)
        self.trace = Trace()

    def __call__(self, t: float, y: np.ndarray, x: np.ndarray) -> np.ndarray:
        c0, t0 = time.thread_time(), time.perf_counter()
        sol = self.mpc.solve(x, self._u_prev)
        t1 = time.perf_counter()
        self._u_prev = sol.u
        self.trace.add(t, np.array(x, dtype=float), sol, (0.0, 0.0, t1 - t0, sol.rollout_s, sol.qp_s, t1 - t0, time.thread_time() - c0))
        return sol.u


class TracedLQR(FullStateLQR):
    """`sim.controllers.FullStateLQR` (the analytic-model LQR on the true state, the reference) with a trace."""

    def __init__(self, lqr: LQRController) -> None:
        super().__init__(lqr)
        self.reset()

    def reset(self) -> None:
        super().reset()
        self.trace = Trace()

    def __call__(self, t: float, y: np.ndarray, x: np.ndarray) -> np.ndarray:
        c0, t0 = time.thread_time(), time.perf_counter()
        u = super().__call__(t, y, x)
        t1 = time.perf_counter()
        self.trace.add(t, np.array(x, dtype=float), None, (0.0, 0.0, t1 - t0, 0.0, 0.0, t1 - t0, time.thread_time() - c0))
        return u


# -- hooks for adaptation -----------------------------------------------------------------------------
class PsiToModel:
    """Copy the estimator's head parameters (`estimator.psi`) into the MPC's `AdaptedTN` in place."""

    def __init__(self, estimator: Estimator, model: AdaptedTN) -> None:
        self.estimator, self.model = estimator, model

    def __call__(self) -> None:
        self.model.set_psi(self.estimator.psi)


class RefreshSteadyState:
    """Re-solve the target's steady-state torque on the (changing) prediction model, warm-started.

    One Gauss-Newton iteration per call (`tnctl.control.targets.SteadyStateSolver`: one batched model call
    of `1 + n_dof` rows), clipped to the torque limits, then the MPC's reference is moved in place.
    With a fixed model it has converged after the first call and stays.
    """

    def __init__(self, mpc: MPC, dynamics: Dynamics, target: Target) -> None:
        self.mpc, self.target = mpc, target
        self.solver = SteadyStateSolver(dynamics, target.theta)
        self.u_ss = np.array(target.u, dtype=float)

    def __call__(self) -> None:
        u, _ = self.solver.iterate(self.u_ss)
        if np.all(np.isfinite(u)):
            self.u_ss = np.clip(u, self.mpc.lo, self.mpc.hi)
            self.mpc.set_reference(self.target.x, self.u_ss)


# -- metrics ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class MetricsConfig:
    """How an episode is judged.

    Attributes:
        angle_tol: success: |angle error| <= this for the last `hold_s`, rad.
        velocity_tol: success: |velocity| error <= this for the last `hold_s`, rad/s.
        hold_s: length of the final window that must stay within tolerance, s.
        q: state weights of the episode cost (the MPC's and LQR's default Q).
        r: torque weights of the episode cost on `u - u_ss` (the default R).
    """

    angle_tol: float = 0.05
    velocity_tol: float = 0.1
    hold_s: float = 1.0
    q: tuple[float, float, float, float] = (10.0, 10.0, 1.0, 1.0)
    r: tuple[float, float] = (1.0, 1.0)

    def __post_init__(self) -> None:
        if not (self.angle_tol > 0 and self.velocity_tol > 0 and self.hold_s > 0):
            raise ConfigError("MetricsConfig tolerances and hold_s must be > 0")
        if len(self.q) != 4 or len(self.r) != 2 or min(self.q) < 0 or min(self.r) < 0:
            raise ConfigError("MetricsConfig.q needs 4 and r 2 weights >= 0")


def state_error(x: np.ndarray, target_x: np.ndarray) -> np.ndarray:
    """`x - target` with the angle part wrapped, `(..., 4)`."""
    e = np.asarray(x, dtype=float) - target_x
    e[..., :2] = wrap_angle(e[..., :2])
    return e


def episode_cost(ep: Episode, target_x: np.ndarray, u_ss: np.ndarray, config: MetricsConfig = MetricsConfig()) -> float:
    """`sum_k e_k' Q e_k + (u_k - u_ss)' R (u_k - u_ss)` over the episode's control steps (true state, applied torque)."""
    e = state_error(ep.true_state[: len(ep.torque)], target_x)
    du = ep.torque - u_ss
    return float(np.sum(e * e * np.asarray(config.q)) + np.sum(du * du * np.asarray(config.r)))


def control_metrics(
    ep: Episode, trace: Trace, target_x: np.ndarray, u_ss: np.ndarray, params: PhysicalParams, config: MetricsConfig = MetricsConfig()
) -> dict:
    """The `tnctl control --json` numbers of one episode (see the README's Control section)."""
    dt = float(ep.time[1] - ep.time[0]) if len(ep.time) > 1 else 0.01
    e = state_error(ep.true_state, target_x)
    inside = np.all(np.abs(e[:, :2]) <= config.angle_tol, axis=1) & np.all(np.abs(e[:, 2:]) <= config.velocity_tol, axis=1)
    hold = int(round(config.hold_s / dt))
    success = bool(ep.status == OK and len(inside) > hold and inside[-(hold + 1) :].all())
    outside = np.flatnonzero(~inside)
    settle = None if not inside[-1] else (0.0 if len(outside) == 0 else float(ep.time[outside[-1] + 1]))
    reason = None if success else failure_reason(ep, settle, config)
    window = e[-(hold + 1) :]
    lo, hi = params.torque_min, params.torque_max
    sat = np.any((ep.torque <= lo + 1e-9) | (ep.torque >= hi - 1e-9), axis=1) if len(ep.torque) else np.zeros(0, bool)
    arr = trace.arrays()
    timing = arr["timing"] * 1e3
    est_err = state_error(arr["estimate"][:, :4], target_x) - state_error(ep.true_state[: len(trace)], target_x)
    out = {
        "success": success,
        "failure_reason": reason,
        "status": ep.status,
        "settle_time_s": settle,
        "final_error": dict(zip(("theta1", "theta2"), e[-1, :2].tolist(), strict=True)),
        "steady_offset": dict(zip(("theta1", "theta2"), window[:, :2].mean(axis=0).tolist(), strict=True)),
        "cost": episode_cost(ep, target_x, u_ss, config),
        "torque_saturation_fraction": float(sat.mean()) if len(sat) else 0.0,
        "max_abs_torque": dict(zip(ACTUATORS, np.abs(ep.commanded).max(axis=0, initial=0.0).tolist(), strict=True)),
        "torques_within_limits": bool(np.all(ep.commanded >= lo - 1e-12) and np.all(ep.commanded <= hi + 1e-12)),
        "fallbacks": int(arr["fallback"].sum()) if "fallback" in arr else 0,
        "step_ms_median": float(np.median(timing[:, _STEP])) if len(timing) else 0.0,
        "step_ms_p95": float(np.percentile(timing[:, _STEP], 95)) if len(timing) else 0.0,
        "step_cpu_ms_median": float(np.median(timing[:, _STEP_CPU])) if len(timing) else 0.0,
        "step_cpu_ms_p95": float(np.percentile(timing[:, _STEP_CPU], 95)) if len(timing) else 0.0,
        "timing_ms_median": {p: float(np.median(timing[:, i])) for i, p in enumerate(TIMING_PARTS)} if len(timing) else {},
        "estimate_bias": dict(zip(STATE_FIELDS, est_err[-(hold + 1) :].mean(axis=0).tolist(), strict=True)),
        "duration_s": float(ep.time[-1]),
        "steps": int(len(ep.torque)),
        "events": [{"time": t, "event": s} for t, s in ep.events],
    }
    if arr["estimate"].shape[1] > 4:  # a joint estimator: how far the adapted head moved, and that it stayed finite
        psi = arr["estimate"][:, 4:]
        change = np.linalg.norm(psi - psi[0], axis=1)
        out["psi"] = {
            "n": int(psi.shape[1]),
            "finite": bool(np.all(np.isfinite(psi))),
            "max_abs": float(np.abs(psi).max()),
            "change_norm_final": float(change[-1]),
            "change_norm_max": float(change.max()),
        }
    if "iterations" in arr:
        out["mpc"] = {
            "iterations_mean": float(arr["iterations"].mean()),
            "qp_iterations_mean": float(arr["qp_iterations"].mean()),
            "qp_iterations_max": int(arr["qp_iterations"].max()),
            "qp_unconverged": int((~arr["qp_converged"]).sum()),
        }
    return out


def failure_reason(ep: Episode, settle: float | None, config: MetricsConfig = MetricsConfig()) -> str:
    """Why an episode is not a success, in words (the success rule: `MetricsConfig`)."""
    band = f"|angle error| <= {config.angle_tol:g} rad and |velocity| <= {config.velocity_tol:g} rad/s"
    if ep.status != OK:
        what = next((e for t, e in ep.events if e.startswith("diverged")), "diverged")
        return f"{what} at {ep.time[-1]:.2f} s"
    if ep.time[-1] <= config.hold_s + 1e-9:
        return f"the episode ({ep.time[-1]:g} s) is not longer than the last {config.hold_s:g} s that success needs inside the band"
    if settle is None:
        return f"outside the band ({band}) at the end"
    return f"inside the band only from {settle:.2f} s; success needs the last {config.hold_s:g} s inside it ({band})"


def success_window(duration: float, config: MetricsConfig = MetricsConfig()) -> str | None:
    """A note if an episode of `duration` s cannot be judged a success at all, else None."""
    if duration <= config.hold_s + 1e-9:
        return (
            f"an episode of {duration:g} s cannot succeed: success needs the state inside the band for the last "
            f"{config.hold_s:g} s of a longer episode"
        )
    return None


# -- assembling and running an episode -----------------------------------------------------------------
def closed_loop_estimator_config() -> EstimatorConfig:
    """The estimator settings of the closed loop (README "Control" and "Adaptive MPC", measured there).

    - The estimate starts from zero, so its angle variance is that of the start (std 0.1 rad rather
      than the 0.01 rad of an estimate initialised at a measurement; from the paper's start this cuts
      the episode cost from 26.0 to 9.2: the first update no longer turns the 0.1 rad jump into a
      large velocity that saturates the torques).
    - The velocity process noise is 3e-4 (rad/s)^2 per step instead of 1e-3, which keeps the velocity
      estimate quiet enough for the 0.1 rad/s success band at twice the default measurement noise
      also on a less accurate net, at a small cost in tracking bias.
    - jUKF: psi starts with variance 3e-7 and random-walks with 1e-11 per step (the estimation
      defaults are 1e-6 and 1e-10). Adapting during the first transient, while the state estimate
      is still converging from zero, costs on an unchanged plant: with 1e-6 / 1e-10 the nominal
      regulation episode cost 1.067x the fixed model's; with 3e-7 / 1e-11 it costs 1.011-1.033x
      (seeds 0-2), the paper's changed plant 1.08-1.16x the nominal fixed cost, and the heavier
      change (`heavy`) is still held in all three seeds (smaller psi_P0 such as 3e-8 loses it).
    """
    return EstimatorConfig(P0=(1e-2, 1e-2, 1.0, 1.0), Q=(1e-8, 1e-8, 3e-4, 3e-4), psi_Q=1e-11, psi_P0=3e-7)


@dataclass(frozen=True)
class ControlSettings:
    """One closed-loop episode, everything that determines it (the `--json` "settings").

    Attributes:
        controller: "mpc" (TN-MPC + estimator), "mpc-analytic" (the MPC on the analytic model,
            full state) or "lqr" (full-state LQR on the analytic model).
        estimator: "ukf", "ekf", "jukf" (the joint UKF adapting the TN's head: the adaptive MPC) or
            "none" (the true state: isolates the cost of learning) for "mpc".
        model: Tustin-Net folder for "mpc" (None: the shipped `assets/models/tn_nominal`).
        params, sets: the plant's parameter set and `--set` overrides (the controller is designed for them).
        plant_sets: overrides of the plant alone (`--plant-set`): the plant has them from the first
            step, the controller is designed without them (a model that is wrong from the start).
        init: plant's initial state `[theta1, theta2, omega1, omega2]`.
        target: target angles `(theta1, theta2)`, held at rest.
        duration: s.
        seed: every random draw (plant noise).
        meas_noise, torque_noise, delay: plant noise std (rad, N m) and actuation delay (s).
        mpc: the MPC's options.
        estimator_config: the estimator's options (default `closed_loop_estimator_config()`).
        analytic_substeps: RK4 substeps of the analytic model the "mpc-analytic" MPC predicts with.
        switches: mid-episode plant changes `(time s, params, sets)`; the controller is not told.
    """

    controller: str = "mpc"
    estimator: str = "ukf"
    model: str | None = None
    params: str = "nominal"
    sets: tuple[str, ...] = ()
    plant_sets: tuple[str, ...] = ()
    init: tuple[float, float, float, float] = (0.1, -0.1, 0.0, 0.0)
    target: tuple[float, float] = (0.0, 0.0)
    duration: float = 5.0
    seed: int = 0
    meas_noise: float = 0.002
    torque_noise: float = 0.0
    delay: float = 0.0
    mpc: MPCConfig = field(default_factory=MPCConfig)
    estimator_config: EstimatorConfig = field(default_factory=closed_loop_estimator_config)
    analytic_substeps: int = 2
    switches: tuple[tuple[float, str, tuple[str, ...]], ...] = ()

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLERS:
            raise ConfigError(f"unknown controller {self.controller!r}; valid: {', '.join(CONTROLLERS)}")
        if self.estimator not in ESTIMATORS:
            raise ConfigError(f"unknown estimator {self.estimator!r}; valid: {', '.join(ESTIMATORS)}")
        if not (math.isfinite(self.duration) and self.duration > 0):
            raise ConfigError(f"ControlSettings.duration must be > 0 s, got {self.duration}")
        if len(self.init) != 4 or len(self.target) != 2:
            raise ConfigError("ControlSettings.init needs 4 numbers (theta1, theta2, omega1, omega2), target 2 (theta1, theta2)")
        check_initial_state(np.asarray(self.init, dtype=float), PlantConfig().max_speed, "ControlSettings.init")
        if not all(math.isfinite(v) for v in self.target):
            raise ConfigError(f"ControlSettings.target must be 2 finite angles, got {list(self.target)}")
        if self.analytic_substeps < 1:
            raise ConfigError(f"ControlSettings.analytic_substeps must be >= 1, got {self.analytic_substeps}")
        object.__setattr__(self, "init", tuple(float(v) for v in self.init))
        object.__setattr__(self, "target", tuple(float(v) for v in self.target))
        object.__setattr__(self, "sets", tuple(self.sets))
        object.__setattr__(self, "plant_sets", tuple(self.plant_sets))

    def label(self) -> str:
        """What runs, in a few words: `mpc + ukf`, `mpc + jukf`, `mpc (true state)`, `lqr`."""
        if self.controller != "mpc":
            return self.controller
        return "mpc (true state)" if self.estimator == "none" else f"mpc + {self.estimator}"

    def design_params(self) -> PhysicalParams:
        """The physical parameters the controller is designed for: `params` + `sets`, without `plant_sets`."""
        return PhysicalParams.from_model(build(ModelSpec(params=self.params, sets=self.sets)).model)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["init"] = dict(zip(STATE_FIELDS, self.init, strict=True))
        d["target"] = dict(zip(STATE_FIELDS[:2], self.target, strict=True))
        keep_psi = self.estimator == "jukf"
        d["estimator_config"] = {
            k: v for k, v in asdict(self.estimator_config).items() if keep_psi or (not k.startswith("psi") and k != "adapt")
        }
        return d


@dataclass
class ControlResult:
    """An episode, the controller's trace and the metrics (with the settings that produced them)."""

    episode: Episode
    trace: Trace
    metrics: dict
    plant: Plant
    target: Target
    settings: ControlSettings


def load_tn(model_dir: str | Path | None, n_dof: int = 2) -> TustinNet:
    """The Tustin-Net to control with (`tnctl.models.checkpoint.load_model`, float64, frozen)."""
    return load_model(DEFAULT_MODEL_DIR if model_dir is None else model_dir, n_dof=n_dof)


def model_identity(model_dir: str | Path | None) -> dict:
    """Which model a result came from: folder and weights sha256 (from its config.json)."""
    path = DEFAULT_MODEL_DIR if model_dir is None else Path(model_dir)
    return {"path": str(path), "weights_sha256": read_config(path)["weights_sha256"]}


def build_controller(
    settings: ControlSettings, params: PhysicalParams, tn: TustinNet | Dynamics | None = None
) -> tuple[Controller, Target]:
    """The controller of `settings` for a plant with `params`; returns `(controller, target on its model)`.

    Args:
        tn: a model to use instead of loading `settings.model` (tests, benchmarks): a Tustin-Net,
            or any batched `Dynamics` (then the estimator and the MPC both use it as is).
    Raises:
        ConfigError: unreachable target, bad MPC options, a model that does not fit the plant.
    """
    lo, hi = params.torque_min, params.torque_max
    theta = np.asarray(settings.target)
    lagrange = LagrangianModel(params)
    check_reachable(theta, lagrange.holding_torque(theta), lo, hi, "--target")  # the plant's own need first
    if settings.controller == "lqr":
        lqr = LQRController(lagrange, theta, LQRConfig(q=settings.mpc.q, r=settings.mpc.r, dt=0.01))
        return TracedLQR(lqr), Target(theta=theta, x=lqr.x_target, u=lqr.u_ss, residual=0.0)
    if settings.controller == "mpc-analytic":
        model = AnalyticDynamics(lagrange, substeps=settings.analytic_substeps)
        target = make_target(model, theta, lo, hi, "--target")
        return FullStateMPC(MPC(model, lo, hi, target, settings.mpc)), target
    net = tn if tn is not None else load_tn(settings.model)
    if net.n_dof != 2:
        raise ConfigError(f"model has {net.n_dof} DOF, the plant has 2")
    # A Tustin-Net predicts through the adaptable head (the same path the jUKF feeds); any other model as is.
    model = AdaptedTN(net) if isinstance(net, TustinNet) else net
    target = make_target(model, theta, lo, hi, "--target")
    if settings.estimator == "none":
        return FullStateMPC(MPC(model, lo, hi, target, settings.mpc)), target
    if settings.estimator == "jukf":
        if not isinstance(net, TustinNet):
            raise ConfigError("--estimator jukf adapts a Tustin-Net's head: it needs a Tustin-Net model")
        # The jUKF evaluates its own features; each step its psi goes into the MPC's model and the
        # target's steady-state torque follows the adapted model (what removes the tracking offset).
        estimator = make_estimator("jukf", net, settings.estimator_config)
        mpc = MPC(model, lo, hi, target, settings.mpc)
        return EstimatorMPC(estimator, mpc, hooks=[PsiToModel(estimator, model), RefreshSteadyState(mpc, model, target)]), target
    # The estimator gets its own copy of the fast path (same numbers as the net to 1e-15, ~20 % faster UKF updates).
    estimator = make_estimator(settings.estimator, AdaptedTN(net) if isinstance(net, TustinNet) else net, settings.estimator_config)
    return EstimatorMPC(estimator, MPC(model, lo, hi, target, settings.mpc)), target


def run_control(
    settings: ControlSettings,
    tn: TustinNet | Dynamics | None = None,
    controller: tuple[Controller, Target] | None = None,
    progress: Callable[[int], None] | None = None,
) -> ControlResult:
    """Build the plant and the controller of `settings`, run the episode, compute the metrics.

    Args:
        tn: a Tustin-Net to use instead of loading `settings.model`.
        controller: a ready controller `(controller, target)` pair to use instead of building one
            (e.g. the adaptive one of issue 6); it must have a `trace`.
        progress: called with 1 after every control step.
    """
    rng = np.random.default_rng(settings.seed)
    cfg = PlantConfig(meas_noise_std=settings.meas_noise, torque_noise_std=settings.torque_noise, delay=settings.delay)
    plant = Plant.from_spec(ModelSpec(params=settings.params, sets=settings.sets + settings.plant_sets), cfg, rng)
    design = settings.design_params() if settings.plant_sets else plant.params
    ctrl, target = controller if controller is not None else build_controller(settings, design, tn)
    switches = [Switch(t, ModelSpec(params=p, sets=tuple(s))) for t, p, s in settings.switches]
    for sw in switches:  # a switch the running model cannot take is refused now, not mid-episode
        check_switch(plant.model, sw.spec)
    ep = run_episode(plant, ctrl, np.asarray(settings.init), settings.duration, switches=switches, progress=progress)
    # The episode cost measures effort against what the (final) plant itself needs to hold the target.
    u_ss = LagrangianModel(plant.params).holding_torque(np.asarray(settings.target))
    metrics = control_metrics(ep, ctrl.trace, target.x, u_ss, plant.params)
    metrics["model_steady_state_torque"] = target.u.tolist()
    metrics["plant_steady_state_torque"] = u_ss.tolist()
    metrics["settings"] = settings.to_dict()
    if settings.controller == "mpc" and tn is None and controller is None:
        metrics["model"] = model_identity(settings.model)
    return ControlResult(episode=ep, trace=ctrl.trace, metrics=metrics, plant=plant, target=target, settings=settings)


# -- recording ------------------------------------------------------------------------------------------
def log_control(rec: Recording, result: ControlResult) -> None:
    """The episode (`log_episode`, with the set point and the outcome events) plus estimates, MPC
    predictions, solver statistics, cost parts, adaptation and timing (README paths)."""
    ep, params = result.episode, result.plant.params
    log_episode(rec, ep, params, target=result.settings.target, extra_events=outcome_events(result.metrics, float(ep.time[-1])))
    arr = result.trace.arrays()
    t = arr["time"]
    if len(t) == 0:
        return
    est = arr["estimate"][:, :4]
    for i, name in enumerate(STATE_FIELDS):
        rec.series_style(f"/estimate/{name}", f"{name} estimate", COLORS["estimate"])
        rec.scalars(f"/estimate/{name}", t, est[:, i])
    rec.strips("/world/estimate", t, pendulum_points(est[:, :2], params), COLORS["estimate"], radius=0.006)
    for i, part in enumerate(TIMING_PARTS):
        rec.scalars(f"/timing/{part}_ms", t, arr["timing"][:, i] * 1e3)
    if arr["estimate"].shape[1] > 4:  # joint estimator: how far the adapted head has moved, and its biases
        psi = arr["estimate"][:, 4:]
        rec.scalars("/adaptation/psi_change_norm", t, np.linalg.norm(psi - psi[0], axis=1))
    if "predicted" not in arr:
        return
    pred = arr["predicted"]  # (T, N + 1, 4)
    horizon = pred.shape[1] - 1
    dt = float(t[1] - t[0]) if len(t) > 1 else 0.01
    for i, name in enumerate(STATE_FIELDS[:2]):
        # Where the MPC expected the angle to be at the end of its horizon, drawn at that time.
        rec.series_style(f"/prediction/{name}", f"{name} predicted {horizon} steps ahead", COLORS["prediction"])
        rec.scalars(f"/prediction/{name}", t + horizon * dt, pred[:, -1, i])
    pts = pendulum_points(pred[:, 1:, :2], params)  # (T, N, 3, 3)
    rec.strips("/world/prediction/pendulum", t, pts, COLORS["prediction"], radius=0.004)
    rec.strips("/world/prediction/tip", t, pendulum_points(pred[:, :, :2], params)[:, :, 2, :], COLORS["prediction"], radius=0.003)
    for i, part in enumerate((*COST_PARTS, "total")):
        rec.scalars(f"/mpc/cost/{part}", t, arr["cost"][:, i])
    rec.scalars("/mpc/iterations", t, arr["iterations"])
    rec.scalars("/mpc/qp_iterations", t, arr["qp_iterations"])
    rec.scalars("/mpc/fallback", t, arr["fallback"].astype(float))


def control_properties(result: ControlResult, command: str = "control") -> dict[str, dict]:
    """The recording properties of a closed-loop run: the command, its settings, the model and the outcome."""
    m = result.metrics
    outcome = {k: m[k] for k in ("success", "status", "settle_time_s", "failure_reason", "cost", "steady_offset") if k in m}
    return run_properties(command, m.get("settings", result.settings.to_dict()), model=m.get("model"), outcome=outcome)


def control_blueprint(adaptation: bool = True) -> rrb.Blueprint:
    """3D view (true, estimated and predicted pendulums) and events beside angle (with the set point), velocity and
    torque (with the limits) plots, and tabs for the MPC's cost and solver statistics, the time per step and, with
    `adaptation`, the jUKF's head change."""
    angles = ["+ /state/theta1", "+ /state/theta2", "+ /measurement/**", "+ /estimate/theta1", "+ /estimate/theta2", "+ /prediction/**"]
    angles.append("+ /target/**")
    velocities = ["+ /state/omega1", "+ /state/omega2", "+ /estimate/omega1", "+ /estimate/omega2"]
    tabs = [
        rrb.TimeSeriesView(name="MPC cost", origin="/mpc/cost"),
        rrb.TimeSeriesView(name="MPC iterations, QP iterations, fallback", origin="/mpc", contents=["+ $origin/**", "- /mpc/cost/**"]),
        rrb.TimeSeriesView(name="time per step (ms)", origin="/timing"),
    ]
    if adaptation:
        tabs.append(rrb.TimeSeriesView(name="adaptation |psi - psi0|", origin="/adaptation"))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(name="pendulum", origin="/world"),
                rrb.TextLogView(name="events", origin="/events"),
                row_shares=[4, 1],
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(name="angles (rad)", origin="/", contents=angles),
                rrb.TimeSeriesView(name="velocities (rad/s)", origin="/", contents=velocities),
                torque_view(),
                rrb.Tabs(*tabs),
            ),
            column_shares=[2, 3],
        ),
        collapse_panels=True,
    )
