"""One closed-loop episode from its settings: the plant (MuJoCo), the controller of `ControlSettings`
(TN-MPC with an estimator, the MPC on the design model, or the LQR), the run and its metrics.

    plant (MuJoCo) -> noisy positions y_k -> estimator.step(u_{k-1}, y_k) -> x_hat_k (+ psi)
                   -> [hooks: psi into the MPC's model, steady-state torque refresh]
                   -> mpc.solve(x_hat_k, u_{k-1}) -> u_k (within the bounds) -> plant

Mid-episode plant switches are `sim.episode.Switch`es; controllers are not told.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from sim.conventions import CONTROL_PERIOD, format_number, format_state, index_fields
from sim.design import design_dynamics, design_model
from sim.dynamics import Dynamics
from sim.episode import Episode, Switch, run_episode
from sim.errors import ConfigError
from sim.limits import check_steps
from sim.lqr import LQRConfig, LQRController
from sim.mechanism import Mechanism
from sim.model import DEFAULT_MECHANISM, ModelSpec, PlantModel, build, shipped_name
from sim.pacing import Pacer
from sim.plant import Plant, PlantConfig, check_initial_state
from sim.plant_client import RemotePlant
from sim.remote import parse_url
from sim.switch import check_switch
from tnctl.control.assembly import ESTIMATORS, assemble, closed_loop_estimator_config
from tnctl.control.controllers import ControlTrace, FullStateMPC, TracedController, TracedLQR
from tnctl.control.mpc import MPC, MPCConfig, state_violation
from tnctl.control.targets import Target, check_reachable, make_target
from tnctl.estimation.config import EstimatorConfig, PerJoint
from tnctl.estimation.config_file import load_estimator_file
from tnctl.experiments.metrics import control_metrics
from tnctl.models.checkpoint import check_mechanism, load_model, no_shipped_model, read_config, shipped_model
from tnctl.models.rigid import RigidModel
from tnctl.models.tustin import TustinNet
from tnctl.threads import on_one_thread

if TYPE_CHECKING:
    from tnctl.viz.live import LiveStream

LOOP_CONTROLLERS = ("mpc", "mpc-analytic", "lqr")
#: The measurement noise std of a mechanism whose file declares no sensors, rad (the paper's).
DEFAULT_MEAS_NOISE = 0.002
#: What one control step costs to keep (the trace: estimate, MPC plan and prediction, timings; the
#: episode's arrays; the recording's copies), bytes, generously.
BYTES_PER_STEP = 8 * 1024


#: `ControlSettings.mpc`'s default: "the mechanism's" (`mechanism_mpc`), replaced when the settings are made.
MECHANISM_MPC = MPCConfig()


@functools.lru_cache(maxsize=64)
def _mechanism_cached(source: str, params: str, sets: tuple[str, ...], stamp: float) -> Mechanism:
    return build(ModelSpec(params=params, sets=sets, mechanism=source)).mechanism


def design_mechanism(source: str, params: str = "nominal", sets: tuple[str, ...] = ()) -> Mechanism:
    """The `Mechanism` of a shipped name or an MJCF file with a parameter set and `--set`s (which may change its
    joint ranges), built once per process for each (again after the file changes)."""
    path = Path(source)
    stamp = path.stat().st_mtime if source.endswith(".xml") and path.is_file() else 0.0
    return _mechanism_cached(source, params, tuple(sets), stamp)


def mechanism_mpc(mech: Mechanism, controller: str = "mpc") -> MPCConfig:
    """The MPC's default options on `mech`: the mechanism's weights (`Mechanism.weights`: the file's, else
    `MPCConfig.for_mechanism`'s), and the MJCF's joint ranges as state bounds (none where the file declares none, and
    none for the LQR, which has no state constraints)."""
    lo = tuple(float(r[0]) for r in mech.ranges)
    hi = tuple(float(r[1]) for r in mech.ranges)
    q, r = mech.weights()
    if controller == "lqr" or not any(math.isfinite(v) for v in lo + hi):
        return MPCConfig.for_mechanism(mech.n, mech.m, q=q, r=r)
    return MPCConfig.for_mechanism(mech.n, mech.m, q=q, r=r, state_lo=lo, state_hi=hi)


@dataclass(frozen=True)
class ControlSettings:
    """One closed-loop episode, everything that determines it (the `--json` "settings").

    Attributes:
        controller: "mpc" (TN-MPC + estimator), "mpc-analytic" (the MPC on the design model, full
            state: `sim.design`) or "lqr" (full-state LQR on the design model).
        estimator: "ukf", "ekf", "jukf" (the joint UKF adapting the TN's head: the adaptive MPC) or
            "none" (the true state: isolates the cost of learning) for "mpc".
        model: Tustin-Net folder for "mpc" (None: the shipped `assets/models/tn_nominal`).
        params, sets: the plant's parameter set and `--set` overrides (the controller is designed for them).
        plant_sets: overrides of the plant alone (`--plant-set`): the plant has them from the first
            step, the controller is designed without them (a model that is wrong from the start).
        init: plant's initial state `[q..., v...]` `(2n,)`; `()` (the default): the mechanism's start
            (`Mechanism.start`, the file's "start" keyframe; the paper's start on the double pendulum).
        target: target positions `(n,)`, held at rest; `()` (the default): upright, all zeros.
        duration: s.
        seed: every random draw (plant noise).
        estimator_noise: the measurement noise std the estimator's R assumes (rad or m, > 0; None: the sensors the
            mechanism's file declares, else 0.002). `tnctl control --meas-noise X` sets it to X as well (as `tnctl
            estimate` does); a robustness criterion raises the plant's noise alone.
        meas_noise, torque_noise, delay: plant noise std (rad, N m) and actuation delay (s); `meas_noise` None is the
            sensors the mechanism's file declares (`Mechanism.sensor_noise`), else `DEFAULT_MEAS_NOISE`, as on the
            command line.
        mpc: the MPC's options; `MECHANISM_MPC` (the default): `mechanism_mpc`'s, sized to the mechanism with the
            MJCF's joint ranges as state bounds, as `tnctl control` gives them. The LQR reads its `q` and `r`.
        estimator_config: the estimator's options (default `closed_loop_estimator_config()`).
        analytic_substeps: RK4 substeps of the analytic model the "mpc-analytic" MPC predicts with.
        switches: mid-episode plant changes `(time s, params, sets)`; the controller is not told.
        mechanism: a shipped mechanism's name or an MJCF file.
        realtime: pace the loop to the control period on the wall clock (`sim.pacing`); the metrics gain
            `realtime` (deadline misses, period jitter, slack). False: as fast as possible.
        plant: `tcp://HOST:PORT` of a plant served in another process (`tnctl plant serve`, docs/remote.md) to run
            on instead of an in-process one; its noise, start, switches and pace are the server's, the metrics gain
            `remote` (the server's counts, reply times and pacing). None: the plant runs in this process.
        estimator_config_file: the estimator-config file `estimator_config` took its learned values from
            (`with_estimator_file`); checked against the mechanism and the model when the controller is built.
    """

    controller: str = "mpc"
    estimator: str = "ukf"
    model: str | None = None
    params: str = "nominal"
    sets: tuple[str, ...] = ()
    plant_sets: tuple[str, ...] = ()
    init: tuple[float, ...] = ()
    target: tuple[float, ...] = ()
    duration: float = 5.0
    seed: int = 0
    meas_noise: float | None = None
    estimator_noise: float | None = None
    torque_noise: float = 0.0
    delay: float = 0.0
    mpc: MPCConfig = MECHANISM_MPC
    estimator_config: EstimatorConfig = field(default_factory=closed_loop_estimator_config)
    analytic_substeps: int = 2
    switches: tuple[tuple[float, str, tuple[str, ...]], ...] = ()
    mechanism: str = DEFAULT_MECHANISM
    realtime: bool = False
    plant: str | None = None
    estimator_config_file: str | None = None

    def __post_init__(self) -> None:
        if self.controller not in LOOP_CONTROLLERS:
            raise ConfigError(f"unknown controller {self.controller!r}; valid: {', '.join(LOOP_CONTROLLERS)}")
        self._resolve_mechanism_defaults()
        if self.estimator_config_file is not None and (self.controller != "mpc" or self.estimator == "none"):
            raise ConfigError(f"--estimator-config {self.estimator_config_file} configures the estimator of --controller mpc")
        if self.estimator not in ESTIMATORS:
            raise ConfigError(f"unknown estimator {self.estimator!r}; valid: {', '.join(ESTIMATORS)}")
        if not (math.isfinite(self.duration) and self.duration > 0):
            raise ConfigError(f"ControlSettings.duration must be > 0 s, got {self.duration}")
        check_steps(self.duration, CONTROL_PERIOD, BYTES_PER_STEP, "ControlSettings.duration")
        n = len(self.target)
        if len(self.init) != 2 * n:
            raise ConfigError(
                f"ControlSettings.init needs 2n numbers (positions, then velocities) for a target of n, got {len(self.init)}, {n}"
            )
        fields = index_fields(n)
        check_initial_state(np.asarray(self.init, dtype=float), PlantConfig().max_speed, "ControlSettings.init", fields)
        if not all(math.isfinite(v) for v in self.target):
            raise ConfigError(f"ControlSettings.target must be {n} finite angles, got {list(self.target)}")
        if self.controller != "mpc" and self.estimator != "ukf":
            raise ConfigError(
                f"ControlSettings.estimator {self.estimator!r} applies to the Tustin-Net MPC (controller mpc) only: "
                f"{self.controller} reads the true state"
            )
        if self.controller != "mpc" and self.model is not None:
            raise ConfigError(f"ControlSettings.model applies to the Tustin-Net MPC (controller mpc) only, not to {self.controller}")
        if self.estimator_noise is not None:
            if not (self.controller == "mpc" and self.estimator != "none"):
                raise ConfigError("ControlSettings.estimator_noise tells the estimator of controller mpc the noise; this run has none")
            if not (math.isfinite(self.estimator_noise) and self.estimator_noise > 0):
                raise ConfigError(f"ControlSettings.estimator_noise must be a std > 0, got {self.estimator_noise}")
        if not (isinstance(self.seed, int) and self.seed >= 0):
            raise ConfigError(f"ControlSettings.seed must be an integer >= 0, got {self.seed!r}")
        if self.analytic_substeps < 1:
            raise ConfigError(f"ControlSettings.analytic_substeps must be >= 1, got {self.analytic_substeps}")
        if self.plant is not None:
            parse_url(self.plant)
            d = ControlSettings()
            theirs = {"plant_sets": "--plant-set", "switches": "--switch-at", "torque_noise": "--torque-noise", "delay": "--delay"}
            for name, option in theirs.items():
                if getattr(self, name) != getattr(d, name):
                    raise ConfigError(f"{option} is the served plant's: give it to tnctl plant serve, not with --plant")
            if self.realtime:
                raise ConfigError("--realtime paces a plant in this process; a served plant (--plant) keeps its own clock")
        object.__setattr__(self, "init", tuple(float(v) for v in self.init))
        object.__setattr__(self, "target", tuple(float(v) for v in self.target))
        object.__setattr__(self, "sets", tuple(self.sets))
        object.__setattr__(self, "plant_sets", tuple(self.plant_sets))

    def _resolve_mechanism_defaults(self) -> None:
        """Fill the fields left to the mechanism (`init`, `target`, `mpc`) from it, once, here: the command line,
        Python, sweeps and robustness tables then build the same episode."""
        if self.init and self.target and self.mpc is not MECHANISM_MPC:
            return
        mech = design_mechanism(self.mechanism, self.params, tuple(self.sets))
        if not self.target:
            object.__setattr__(self, "target", (0.0,) * mech.n)
        if not self.init:
            object.__setattr__(self, "init", tuple(mech.start))
        if self.mpc is MECHANISM_MPC:
            mpc = mechanism_mpc(mech, self.controller)
            if mpc.state_lo is not None and mpc.state_hi is not None and len(self.init) == 2 * mech.n == 2 * len(self.target):
                for i, name in enumerate(mech.joint_names):
                    for what, value in (("the start (init)", self.init[i]), ("the target", self.target[i])):
                        if not mpc.state_lo[i] <= value <= mpc.state_hi[i]:
                            raise ConfigError(
                                f"the MJCF's range [{mpc.state_lo[i]:g}, {mpc.state_hi[i]:g}] of joint {name} excludes {what}: "
                                f"{name}={value:g}"
                            )
            object.__setattr__(self, "mpc", mpc)

    def to_argv(self) -> list[str]:  # noqa: C901 (one option after another)
        """The `tnctl control` options that give these settings (defaults left out).

        Raises:
            ValueError: a setting the command line cannot express (an MPC or estimator option without an
                option of its own, more than one switch).
        """
        base = ControlSettings()
        d = ControlSettings(mechanism=self.mechanism, controller=self.controller, params=self.params, sets=self.sets)  # its defaults
        out: list[str] = []
        for name in ("mechanism", "controller", "estimator", "model", "params", "plant"):
            if getattr(self, name) != getattr(base, name):
                out += [f"--{name}", str(getattr(self, name))]
        out += [x for s in self.sets for x in ("--set", s)] + [x for s in self.plant_sets for x in ("--plant-set", s)]
        n = len(self.target)
        fields = design_mechanism(self.mechanism, self.params, tuple(self.sets)).state_fields  # named by its joints
        if self.init != d.init:
            out += ["--init", format_state(self.init, fields)]
        if self.target != (0.0,) * n:
            out += ["--target", format_state(self.target, fields[:n])]
        for name in ("duration", "seed", "torque_noise", "delay"):
            if getattr(self, name) != getattr(d, name):
                out += [f"--{name.replace('_', '-')}", format_number(getattr(self, name))]
        # The command line's default noise is the mechanism's declared one (`Mechanism.sensor_noise`), as here.
        said_noise = self.meas_noise is not None and self.meas_noise != self.plant_meas_noise(default=True)
        if self.meas_noise is not None and said_noise:
            out += ["--meas-noise", format_number(self.meas_noise)]
        estimates = self.controller == "mpc" and self.estimator != "none"
        implied = self.meas_noise if said_noise and self.meas_noise and estimates else None  # what --meas-noise tells it
        if self.estimator_noise != implied:
            out += ["--estimator-noise", format_number(self.estimator_noise or self.plant_meas_noise(default=True))]
        m, dm = self.mpc, d.mpc
        for name in ("horizon", "iterations"):
            if getattr(m, name) != getattr(dm, name):
                out += [f"--{name}", str(getattr(m, name))]
        for name in ("q", "r", "r_rate"):
            if getattr(m, name) != getattr(dm, name):
                out += [f"--{name.replace('_', '-')}", ",".join(map(format_number, getattr(m, name)))]
        out += ["--no-terminal"] * (not m.terminal) + ["--realtime"] * self.realtime
        out += self._constraint_argv(fields[:n], d.mpc)
        said = {"horizon", "iterations", "q", "r", "r_rate", "terminal", "state_lo", "state_hi", "du_max"}
        rest = {k for k in asdict(m) if asdict(m)[k] != asdict(dm)[k]} - said
        de_cfg = d.estimator_config
        if self.estimator_config_file is not None:
            out += ["--estimator-config", self.estimator_config_file]
            de_cfg = with_estimator_file(de_cfg, self.estimator_config_file)
        e, de = asdict(self.estimator_config), asdict(de_cfg)
        for key, option in (("adapt", "--adapt"), ("psi_Q", "--psi-q"), ("psi_P0", "--psi-p0")):
            if e[key] != de[key]:
                out += [option, e[key] if key == "adapt" else format_number(e[key])]
        rest |= {f"estimator_config.{k}" for k in e if e[k] != de[k] and k not in ("adapt", "psi_Q", "psi_P0")}
        if self.analytic_substeps != d.analytic_substeps:
            rest.add("analytic_substeps")
        if len(self.switches) > 1:
            rest.add("switches (more than one)")
        if rest:
            raise ValueError(f"no tnctl control option for {', '.join(sorted(rest))}")
        for t, params, sets in self.switches:
            out += [
                "--switch-at",
                format_number(t),
                "--switch-params",
                params or "nominal",
                *[x for s in sets for x in ("--switch-set", s)],
            ]
        return out

    def _constraint_argv(self, joints: tuple[str, ...], default: MPCConfig) -> list[str]:
        """Bounds other than the mechanism's (`default`): `--state-bound` for every joint, or `--no-state-constraints`
        where the settings have none but the mechanism declares ranges; and `--du-max`."""
        m, out = self.mpc, []
        if (m.state_lo, m.state_hi) == (default.state_lo, default.state_hi):
            pass
        elif m.state_lo is not None or m.state_hi is not None:
            lo = m.state_lo or (-math.inf,) * len(joints)
            hi = m.state_hi or (math.inf,) * len(joints)
            text = ",".join(f"{j}={_bound(a)}:{_bound(b)}" for j, a, b in zip(joints, lo, hi, strict=True))
            out += ["--state-bound", text]
        else:
            out.append("--no-state-constraints")
        if m.du_max is not None:
            out += ["--du-max", ",".join(map(format_number, m.du_max))]
        return out

    def label(self) -> str:
        """What runs, in a few words: `mpc + ukf`, `mpc + jukf`, `mpc (true state)`, `lqr`."""
        if self.controller != "mpc":
            return self.controller
        return "mpc (true state)" if self.estimator == "none" else f"mpc + {self.estimator}"

    def design_plant(self) -> PlantModel:
        """The plant the controller is designed for: `params` + `sets`, without `plant_sets`."""
        return build(ModelSpec(params=self.params, sets=self.sets, mechanism=self.mechanism))

    def plant_meas_noise(self, default: bool = False) -> float:
        """The plant's measurement noise std: `meas_noise`, or (None, or with `default`) what the mechanism's file
        declares, else `DEFAULT_MEAS_NOISE`."""
        if self.meas_noise is not None and not default:
            return self.meas_noise
        declared = self.design_plant().mechanism.sensor_noise if self.mechanism != DEFAULT_MECHANISM else None
        return DEFAULT_MEAS_NOISE if declared is None else declared

    def to_dict(self, mechanism: Mechanism | None = None) -> dict:
        d = asdict(self)
        d["meas_noise"] = self.plant_meas_noise()  # what the plant had, also when it was the file's
        fields = mechanism.state_fields if mechanism is not None else index_fields(len(self.target))
        d["init"] = dict(zip(fields, self.init, strict=True))
        d["target"] = dict(zip(fields[: len(self.target)], self.target, strict=True))
        if mechanism is not None:
            d["actuators"] = list(mechanism.actuator_names)
        keep_psi = self.estimator == "jukf"
        n = len(self.target)
        d["estimator_config"] = {
            # per-joint covariances as the filter ran them: sized for this mechanism's n joints
            k: (v.expand(n) if isinstance(v, PerJoint) else v)
            for k, v in vars(self.estimator_config).items()
            if keep_psi or (not k.startswith(("psi", "phys")) and k != "adapt")
        }
        return d


def _bound(v: float) -> str:
    """A bound as `--state-bound` writes it: empty when infinite (no bound on that side)."""
    return format_number(v) if math.isfinite(v) else ""


#: A joint beyond its end stop by more than this (rad or m) has run into it: the episode fails. MuJoCo's limit is
#: soft, and a soft-constrained plan may graze it by micrometres; 0.1 mm is no collision a user would see.
END_STOP_TOL = 1e-4


def constraint_metrics(ep: Episode, trace: ControlTrace, mpc: MPCConfig, mechanism: Mechanism) -> dict[str, Any]:
    """How the plant's true positions `(T + 1, n)` kept the bounds.

    `max_constraint_violation`: how far beyond the tighter of the MPC's state bounds and the joint ranges the file
    declares (the end stops, which count even when the MPC is told to ignore them) they went at most (rad or m, 0
    inside); `end_stop_violation`: the same against the end stops alone, with `end_stop_joint` the joint that went
    furthest (None inside); `constraint_active_fraction`: the share of steps whose plan had a bound active
    (`MPCSolution.active`)."""
    n = mechanism.n
    pos = ep.true_state[:, :n]
    ranges = np.array(mechanism.ranges, dtype=float).reshape(n, 2)
    lo = ranges[:, 0] if mpc.state_lo is None else np.maximum(ranges[:, 0], np.asarray(mpc.state_lo, dtype=float))
    hi = ranges[:, 1] if mpc.state_hi is None else np.minimum(ranges[:, 1], np.asarray(mpc.state_hi, dtype=float))
    both = replace(mpc, state_lo=tuple(lo), state_hi=tuple(hi))
    over = np.maximum(np.maximum(ranges[:, 0] - pos, pos - ranges[:, 1]), 0.0).max(axis=0, initial=0.0)  # (n,)
    arr = trace.arrays()
    active = arr.get("constraint_active")
    return {
        "max_constraint_violation": float(np.max(state_violation(pos, both), initial=0.0)),
        "end_stop_violation": float(over.max(initial=0.0)),
        "end_stop_joint": mechanism.joint_names[int(np.argmax(over))] if over.max(initial=0.0) > 0 else None,
        "constraint_active_fraction": float(active.mean()) if active is not None and len(active) else 0.0,
    }


def _reads_true_state(settings: ControlSettings) -> str | None:
    """The option whose controller reads the true state (None: an estimator's, which reads the measurements only)."""
    if settings.controller != "mpc":
        return f"--controller {settings.controller}"
    return "--estimator none" if settings.estimator == "none" else None


def estimated_states(ep: Episode, trace: ControlTrace, n: int) -> np.ndarray:
    """The controller's estimate of the state at each of the episode's times `(T + 1, 2n)`: its estimate after each step
    it answered, held over the steps after it that it did not (skipped observations, the final one); before its first
    answer, its first estimate."""
    dt = float(ep.time[1] - ep.time[0]) if len(ep.time) > 1 else CONTROL_PERIOD
    estimate = trace.arrays()["estimate"][:, : 2 * n]
    latest = np.searchsorted(trace.steps(dt), np.arange(len(ep.time)), side="right") - 1  # the last answered step <= each
    return estimate[np.maximum(latest, 0)]


@dataclass
class ControlResult:
    """An episode, the controller's trace and the metrics (with the settings that produced them)."""

    episode: Episode
    trace: ControlTrace
    metrics: dict
    plant: Plant | RemotePlant
    target: Target
    settings: ControlSettings


def with_estimator_file(config: EstimatorConfig, path: str | None) -> EstimatorConfig:
    """`config` with the learned values of the estimator-config file `path` (None: `config`)."""
    return config if path is None else load_estimator_file(path).apply(config)


def check_estimator_file(settings: ControlSettings, mechanism: Mechanism) -> None:
    """Refuse (one line) an estimator-config file tuned on another mechanism or with another model than the run's."""
    if settings.estimator_config_file is None:
        return
    path = default_model(mechanism, settings.mechanism) if settings.model is None else Path(settings.model)
    load_estimator_file(settings.estimator_config_file).check_for(mechanism.record(), read_config(path)["weights_sha256"])


def load_tn(model_dir: str | Path | None, mechanism: Mechanism | None = None, source: str = DEFAULT_MECHANISM) -> TustinNet | RigidModel:
    """The Tustin-Net to control with (`tnctl.models.checkpoint.load_model`, float64, frozen; None: the mechanism's
    shipped one); with `mechanism`, one trained on another mechanism (other joints or actuators) is refused with one line."""
    path = default_model(mechanism, source) if model_dir is None else Path(model_dir)
    if mechanism is None:
        return load_model(path)
    check_mechanism(read_config(path), mechanism.record(), f"model {path}")
    return load_model(path, n_dof=mechanism.n, n_u=mechanism.m)


def default_model(mechanism: Mechanism | None, source: str = DEFAULT_MECHANISM) -> Path:
    """The shipped Tustin-Net of the mechanism `--mechanism source` names (the double pendulum's if None); one line
    if it ships none (a mechanism from a file never does)."""
    name = shipped_name(source) if mechanism is not None else DEFAULT_MECHANISM
    path = shipped_model(name) if name is not None else None
    if path is None or not (path / "config.json").is_file():
        what = mechanism.name if mechanism is not None else DEFAULT_MECHANISM
        raise no_shipped_model(source, what, "a controller without one: --controller mpc-analytic or lqr")
    return path


def model_identity(model_dir: str | Path | None, mechanism: Mechanism | None = None, source: str = DEFAULT_MECHANISM) -> dict:
    """Which model a result came from: folder and weights sha256 (from its config.json)."""
    path = default_model(mechanism, source) if model_dir is None else Path(model_dir)
    return {"path": str(path), "weights_sha256": read_config(path)["weights_sha256"]}


def build_controller(
    settings: ControlSettings, design: PlantModel, tn: TustinNet | Dynamics | None = None
) -> tuple[TracedController, Target]:
    """The controller of `settings` for the plant `design`; returns `(controller, target on its model)`.

    Args:
        tn: a model to use instead of loading `settings.model` (tests, benchmarks): a Tustin-Net,
            or any batched `Dynamics` (then the estimator and the MPC both use it as is).
    Raises:
        ConfigError: unreachable target, bad MPC options, a model that does not fit the plant.
    """
    mech = design.mechanism
    lo, hi = mech.torque_min, mech.torque_max
    theta = np.asarray(settings.target)
    # A slide's position is a length: the MPC must not wrap it (the settings say so only when given explicitly).
    mpc_cfg = settings.mpc if settings.mpc.angular is not None or all(mech.angular) else replace(settings.mpc, angular=mech.angular)
    rigid = design_model(design)
    check_reachable(theta, rigid.holding_torque(theta), lo, hi, "--target", mech.joint_names)  # the plant's own need first
    if settings.controller == "lqr":
        lqr = LQRController(rigid, theta, LQRConfig(q=settings.mpc.q, r=settings.mpc.r, dt=CONTROL_PERIOD), plant=design.options)
        return TracedLQR(lqr), Target(theta=theta, x=lqr.x_target, u=lqr.u_ss, residual=0.0)
    if settings.controller == "mpc-analytic":
        analytic = design_dynamics(design, substeps=settings.analytic_substeps)
        target = make_target(analytic, theta, lo, hi, "--target", mech.joint_names, mech.actuator_names)
        return FullStateMPC(MPC(analytic, lo, hi, target, mpc_cfg)), target
    net = tn if tn is not None else load_tn(settings.model, mech, settings.mechanism)
    if settings.estimator != "none":
        check_estimator_file(settings, mech)
    return assemble(net, mech, theta, settings.estimator, settings.estimator_config, mpc_cfg, settings.estimator_noise)


@on_one_thread
def run_control(
    settings: ControlSettings,
    tn: TustinNet | Dynamics | None = None,
    controller: tuple[TracedController, Target] | None = None,
    progress: Callable[[int], None] | None = None,
    live: LiveStream | None = None,
) -> ControlResult:
    """Build the plant and the controller of `settings`, run the episode, compute the metrics.

    Args:
        tn: a Tustin-Net to use instead of loading `settings.model`.
        controller: a ready controller `(controller, target)` pair to use instead of building one
            (e.g. a hand-built adaptive one); it must have a `trace`.
        progress: called with 1 after every control step.
        live: a live view to stream the run into as it goes (`tnctl.viz.live.ControlFeed`); the metrics' `live`
            says what it cost (`tnctl.viz.live.feed_summary`; None without). None: nothing is sent during the run.
    """
    rng = np.random.default_rng(settings.seed)
    cfg = PlantConfig(meas_noise_std=settings.plant_meas_noise(), torque_noise_std=settings.torque_noise, delay=settings.delay)
    spec = ModelSpec(params=settings.params, sets=settings.sets + settings.plant_sets, mechanism=settings.mechanism)
    switches = [Switch(t, ModelSpec(params=p, sets=tuple(s), mechanism=settings.mechanism)) for t, p, s in settings.switches]
    plant: Plant | RemotePlant
    if settings.plant is None:
        plant = Plant.from_spec(spec, cfg, rng)
        design = settings.design_plant() if settings.plant_sets else plant.plant_model
        ctrl, target = controller if controller is not None else build_controller(settings, design, tn)
        for sw in switches:  # a switch the running model cannot take is refused now, not mid-episode
            check_switch(plant.model, sw.spec)
    else:  # ready before connecting: the served plant starts its clock at the handshake
        design = settings.design_plant()
        ctrl, target = controller if controller is not None else build_controller(settings, design, tn)
        plant = RemotePlant(settings.plant, design, settings.duration)  # the server checks the mechanism, both ways
        reads_state = _reads_true_state(settings)
        if not plant.reports_true_state and reads_state:
            plant.close()
            raise ConfigError(
                f"the plant at {settings.plant} reports no true state, which {reads_state} reads: "
                "run --controller mpc with an --estimator (ukf, ekf, jukf)"
            )
    pacer = Pacer(plant.dt) if settings.realtime else None
    feed = None
    if live is not None:
        from tnctl.viz.control import control_blueprint
        from tnctl.viz.live import ControlFeed

        blueprint = control_blueprint(plant.mechanism, adaptation=settings.estimator == "jukf")
        feed = ControlFeed(live, plant, plant.dt, ctrl, blueprint, pacer)
    try:
        ep = run_episode(
            plant, ctrl, np.asarray(settings.init), settings.duration, switches=switches, progress=progress, pacer=pacer, on_step=feed
        )
    finally:
        remote = plant.close() if isinstance(plant, RemotePlant) else None
    # The episode cost measures effort against what the (final) plant itself needs to hold the target.
    u_ss = design_model(plant.plant_model).holding_torque(np.asarray(settings.target))
    # A plant that reports no true state (hardware without a state sensor) is judged on what the controller believed.
    on_estimate = not getattr(plant, "reports_true_state", True)
    scored = replace(ep, true_state=estimated_states(ep, ctrl.trace, plant.mechanism.n)) if on_estimate else ep
    metrics = control_metrics(scored, ctrl.trace, target.x, u_ss, plant.mechanism)
    metrics.update(constraint_metrics(scored, ctrl.trace, settings.mpc, plant.mechanism))
    metrics["scored_on"] = "estimate" if on_estimate else "true_state"
    if on_estimate:
        metrics["estimate_bias"] = None  # no truth to compare the estimate with
    if metrics["end_stop_violation"] > END_STOP_TOL:
        joint = plant.mechanism.joints[plant.mechanism.joint_names.index(metrics["end_stop_joint"])]
        metrics["success"] = False
        metrics["failure_reason"] = (
            f"ran into the end stop of joint {joint.name!r} (by {metrics['end_stop_violation']:.4g} {joint.unit}); "
            + (metrics.get("failure_reason") or "it settled afterwards")
        )
    metrics["realtime"] = pacer.summary() if pacer is not None else None
    if isinstance(plant, RemotePlant):  # the server's counts (late, timeouts, ...) and the observations this client skipped
        metrics["remote"] = {"url": settings.plant, "server": remote, "skipped": plant.skipped}
    else:
        metrics["remote"] = None
    metrics["live"] = None
    if live is not None:
        from tnctl.viz.live import feed_summary

        metrics["live"] = feed_summary(live, feed)
    metrics["model_steady_state_torque"] = target.u.tolist()
    metrics["plant_steady_state_torque"] = u_ss.tolist()
    metrics["settings"] = settings.to_dict(plant.mechanism)
    if settings.controller == "mpc" and tn is None and controller is None:
        metrics["model"] = model_identity(settings.model, plant.mechanism, settings.mechanism)
    return ControlResult(episode=ep, trace=ctrl.trace, metrics=metrics, plant=plant, target=target, settings=settings)


def switch_spec(
    params: str,
    sets: tuple[str, ...],
    plant_sets: tuple[str, ...],
    switch_params: str | None,
    switch_sets: tuple[str, ...],
    mechanism: str = DEFAULT_MECHANISM,
) -> ModelSpec:
    """What a mid-episode switch changes the plant to (`tnctl control --switch-params/--switch-set`).

    Without `switch_params` the plant keeps everything it had (parameter set and overrides) and the
    switch's overrides go on top; with it, the switch starts from that set instead. The result is
    checked now, not mid-episode: it must build and be one a running simulation can carry out.
    """
    if switch_params is None:
        spec = ModelSpec(params=params, sets=(*sets, *plant_sets, *switch_sets), mechanism=mechanism)
    else:
        spec = ModelSpec(params=switch_params, sets=tuple(switch_sets), mechanism=mechanism)
    check_switch(build(ModelSpec(params=params, sets=(*sets, *plant_sets), mechanism=mechanism)).model, spec)
    return spec


def write_outputs(
    result: ControlResult,
    *,
    npz: str | Path | None = None,
    rrd: str | Path | None = None,
    json: str | Path | None = None,
    live: LiveStream | None = None,
) -> None:
    """The run's arrays (`time, true_state, measurement, torque, estimate`), recording and metrics, whichever are asked for;
    with `live`, the recording's rows the run has not streamed yet go to the viewer as well (even without `rrd`)."""
    from sim.io import atomic_save_npz, atomic_write_json
    from tnctl.viz.control import control_blueprint, control_properties, log_control
    from tnctl.viz.recording import Recording

    if npz:
        mech = result.plant.mechanism
        names = {"state_fields": np.array(mech.state_fields), "actuators": np.array(mech.actuator_names)}
        atomic_save_npz(npz, **result.episode.arrays(), estimate=result.trace.arrays()["estimate"][:, : 2 * mech.n], **names)
    if rrd or live is not None:
        blueprint = control_blueprint(result.plant.mechanism, adaptation=result.settings.estimator == "jukf")
        name = None if rrd or live is None else live.name
        with Recording(rrd or None, blueprint, properties=control_properties(result), name=name, live=live) as rec:
            log_control(rec, result)
    if json:
        atomic_write_json(json, result.metrics)
