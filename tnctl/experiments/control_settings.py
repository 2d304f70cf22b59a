"""One closed-loop episode's settings: `ControlSettings` (what determines the episode, the `--json` "settings"),
the mechanism's defaults it resolves once (start, target, the MPC's weights and bounds: `mechanism_mpc`). The run is
`tnctl.experiments.closed_loop`; the command line that gives the settings is the CLI's (`tnctl.cli.argv`).
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from tnctl.control.assembly import ESTIMATORS, closed_loop_estimator_config
from tnctl.control.mpc_config import MPCConfig
from tnctl.control.swingup import DEFAULT_SECONDS, TASKS, SwingUpConfig, hanging
from tnctl.estimation.config import EstimatorConfig, PerJoint
from tnctl.estimation.config_file import load_estimator_file
from tnctl.sim.conventions import CONTROL_PERIOD, index_fields
from tnctl.sim.errors import ConfigError
from tnctl.sim.limits import check_steps
from tnctl.sim.mechanism import Mechanism
from tnctl.sim.model import PlantModel, PlantSpec, build
from tnctl.sim.plant import PlantConfig, check_initial_state
from tnctl.sim.remote import parse_url

LOOP_CONTROLLERS = ("mpc", "mpc-analytic", "lqr")
#: What one control step costs to keep (the trace: estimate, MPC plan and prediction, timings; the
#: episode's arrays; the recording's copies), bytes, generously.
BYTES_PER_STEP = 8 * 1024


#: `ControlSettings.mpc`'s default: "the mechanism's" (`mechanism_mpc`), replaced when the settings are made.
MECHANISM_MPC = MPCConfig()


@functools.lru_cache(maxsize=64)
def _mechanism_cached(source: str, params: str, sets: tuple[str, ...], stamp: float) -> Mechanism:
    return build(PlantSpec(params=params, sets=sets, mechanism=source)).mechanism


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
            state: `tnctl.sim.design`) or "lqr" (full-state LQR on the design model).
        estimator: "ukf", "ekf", "jukf" (the adaptive UKF adapting the TN's head: the adaptive MPC) or
            "none" (the true state: isolates the cost of learning) for "mpc".
        model: Tustin-Net folder for "mpc" (None: the shipped `assets/models/tn_nominal`).
        plant: the plant (`PlantSpec`: mechanism, parameter set, overrides, noises, delay, switches). The controller
            is designed for its mechanism, parameter set and overrides; its `meas_noise` None is the sensors the
            mechanism's file declares, else `DEFAULT_MEAS_NOISE`, as on the command line; its switches change the
            plant mid-episode without telling the controller.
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
        mpc: the MPC's options; `MECHANISM_MPC` (the default): `mechanism_mpc`'s, sized to the mechanism with the
            MJCF's joint ranges as state bounds, as `tnctl control` gives them. The LQR reads its `q` and `r`.
        estimator_config: the estimator's options (default `closed_loop_estimator_config()`).
        analytic_substeps: RK4 substeps of the analytic model the "mpc-analytic" MPC predicts with.
        realtime: pace the loop to the control period on the wall clock (`tnctl.sim.pacing`); the metrics gain
            `realtime` (deadline misses, period jitter, slack). False: as fast as possible.
        plant_url: `tcp://HOST:PORT` of a plant served in another process (`tnctl plant serve`, docs/remote.md) to run
            on instead of an in-process one; its noise, start, switches and pace are the server's, the metrics gain
            `remote` (the server's counts, reply times and pacing). None: the plant runs in this process.
        estimator_config_file: the estimator-config file `estimator_config` took its learned values from
            (`with_estimator_file`); checked against the mechanism and the model when the controller is built.
        task: "balance" (hold the target from `init`, the default) or "swingup" (from hanging at rest by default:
            plan the swing on the controller's model, track it, then balance; `tnctl.control.swingup`).
        swingup: the swing-up's plan and hand-over (task "swingup" only).
    """

    controller: str = "mpc"
    estimator: str = "ukf"
    model: str | None = None
    plant: PlantSpec = field(default_factory=PlantSpec)
    plant_sets: tuple[str, ...] = ()
    init: tuple[float, ...] = ()
    target: tuple[float, ...] = ()
    duration: float = 5.0
    seed: int = 0
    estimator_noise: float | None = None
    mpc: MPCConfig = MECHANISM_MPC
    estimator_config: EstimatorConfig = field(default_factory=closed_loop_estimator_config)
    analytic_substeps: int = 2
    realtime: bool = False
    plant_url: str | None = None
    estimator_config_file: str | None = None
    task: str = "balance"
    swingup: SwingUpConfig = field(default_factory=SwingUpConfig)

    def __post_init__(self) -> None:
        if self.controller not in LOOP_CONTROLLERS:
            raise ConfigError(f"unknown controller {self.controller!r}; valid: {', '.join(LOOP_CONTROLLERS)}")
        self._check_task()
        self._resolve_mechanism_defaults()
        if self.estimator_config_file is not None and (self.controller != "mpc" or self.estimator == "none"):
            what = f"ControlSettings.estimator_config_file {self.estimator_config_file}"
            raise ConfigError(f"{what} configures the estimator of ControlSettings.controller mpc")
        if self.estimator not in ESTIMATORS:
            raise ConfigError(f"unknown estimator {self.estimator!r}; valid: {', '.join(ESTIMATORS)}")
        if not (math.isfinite(self.duration) and self.duration > 0):
            raise ConfigError(f"ControlSettings.duration must be > 0 s, got {self.duration}")
        check_steps(self.duration, CONTROL_PERIOD, BYTES_PER_STEP, "ControlSettings.duration")
        if self.task == "swingup" and not self.swingup.length < self.duration:  # also keeps a huge plan from allocating
            raise ConfigError(
                f"SwingUpConfig.seconds {self.swingup.length:g} s is not shorter than ControlSettings.duration {self.duration:g} s: "
                "the balancing MPC would never take over"
            )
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
        if self.plant_url is not None:
            parse_url(self.plant_url)
            d = PlantSpec()
            theirs = [f"PlantSpec.{k}" for k in ("switches", "torque_noise", "delay") if getattr(self.plant, k) != getattr(d, k)]
            given = ["ControlSettings.plant_sets"] * bool(self.plant_sets) + theirs
            if given:
                raise ConfigError(f"{given[0]} is the served plant's: give it to tnctl plant serve, not with ControlSettings.plant_url")
            if self.realtime:
                raise ConfigError(
                    "ControlSettings.realtime paces a plant in this process; a served plant (ControlSettings.plant_url) keeps its own clock"
                )
        object.__setattr__(self, "init", tuple(float(v) for v in self.init))
        object.__setattr__(self, "target", tuple(float(v) for v in self.target))
        object.__setattr__(self, "plant_sets", tuple(self.plant_sets))

    def _check_task(self) -> None:
        """The task and its options: a swing-up plans on an MPC's model and starts where this process puts the plant."""
        if self.task not in TASKS:
            raise ConfigError(f"unknown ControlSettings.task {self.task!r}; valid: {', '.join(TASKS)}")
        if self.task == "balance" and self.swingup != SwingUpConfig():
            raise ConfigError("ControlSettings.swingup configures ControlSettings.task 'swingup'; this run balances")
        if self.task == "swingup" and self.controller == "lqr":
            raise ConfigError("ControlSettings.task 'swingup' plans on the MPC's model: ControlSettings.controller 'mpc' or 'mpc-analytic'")
        if self.task == "swingup" and self.plant_url is not None:
            raise ConfigError(
                "ControlSettings.task 'swingup' starts the plant hanging at rest; a served plant (ControlSettings.plant_url) "
                "starts where its server puts it"
            )

    def _resolve_mechanism_defaults(self) -> None:
        """Fill the fields left to the mechanism (`init`, `target`, `mpc`, a swing-up's `v_max`) from it, once, here: the command line,
        Python, sweeps and robustness tables then build the same episode."""
        if self.task == "swingup" and (self.swingup.v_max is None or self.swingup.seconds is None):
            mech = design_mechanism(self.plant.mechanism, self.plant.params, self.plant.sets)
            v_max = mech.swingup_v_max if self.swingup.v_max is None else self.swingup.v_max  # the file's, where it has one
            seconds = self.swingup.seconds if self.swingup.seconds is not None else (mech.swingup_seconds or DEFAULT_SECONDS)
            object.__setattr__(self, "swingup", replace(self.swingup, v_max=v_max, seconds=seconds))
        if self.init and self.target and self.mpc is not MECHANISM_MPC:
            return
        mech = design_mechanism(self.plant.mechanism, self.plant.params, self.plant.sets)
        if not self.target:
            object.__setattr__(self, "target", (0.0,) * mech.n)
        if not self.init:
            start = hanging(mech.n, mech.angular) if self.task == "swingup" else mech.start
            object.__setattr__(self, "init", tuple(float(v) for v in start))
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

    def label(self) -> str:
        """What runs, in a few words: `mpc + ukf`, `mpc + jukf`, `mpc (true state)`, `lqr`."""
        if self.controller != "mpc":
            return self.controller
        return "mpc (true state)" if self.estimator == "none" else f"mpc + {self.estimator}"

    def design_plant(self) -> PlantModel:
        """The plant the controller is designed for: the plant's parameter set and overrides, without `plant_sets`."""
        return build(self.plant.model())

    def to_dict(self, mechanism: Mechanism | None = None) -> dict:
        """The `--json` "settings": the fields, the plant's flat among them (`params`, `sets`, `meas_noise`, ...;
        `plant` is the served plant's address)."""
        d = asdict(self)
        spec = d.pop("plant")
        d["plant"] = d.pop("plant_url")
        d |= spec
        d["meas_noise"] = self.plant.resolved_meas_noise()  # what the plant had, also when it was the file's
        fields = mechanism.state_fields if mechanism is not None else index_fields(len(self.target))
        d["init"] = dict(zip(fields, self.init, strict=True))
        d["target"] = dict(zip(fields[: len(self.target)], self.target, strict=True))
        if mechanism is not None:
            d["actuators"] = list(mechanism.actuator_names)
        if self.task == "balance":  # a balancing run's settings are as they were before swing-up existed
            del d["task"], d["swingup"]
        keep_psi = self.estimator == "jukf"
        n = len(self.target)
        d["estimator_config"] = {
            # per-joint covariances as the filter ran them: sized for this mechanism's n joints
            k: (v.expand(n) if isinstance(v, PerJoint) else v)
            for k, v in vars(self.estimator_config).items()
            if keep_psi or (not k.startswith(("psi", "phys")) and k != "adapt")
        }
        return d


def with_estimator_file(config: EstimatorConfig, path: str | None) -> EstimatorConfig:
    """`config` with the learned values of the estimator-config file `path` (None: `config`)."""
    return config if path is None else load_estimator_file(path).apply(config)
