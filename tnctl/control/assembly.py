"""An estimator and an MPC on one model, assembled: what a closed-loop episode controls with.

`assemble(model, mechanism, target, estimator, ...)` is the one place that wires a model into the estimator and
the MPC of `tnctl control --controller mpc`: the Tustin-Net through its adaptable head (`AdaptedTN`), the jUKF's
head or physical parameters into the MPC's copy each step (`tnctl.control.hooks`), the target on the model itself.
`tnctl.experiments.closed_loop.build_controller` calls it with an episode's settings; a script calls it with
explicit arguments (docs/library.md).
"""

from __future__ import annotations

import copy
from dataclasses import replace
from typing import Any

import numpy as np

from tnctl.control.controllers import EstimatorMPC, FullStateMPC, TracedController
from tnctl.control.hooks import PhysicalToModel, PsiToModel, RefreshSteadyState
from tnctl.control.mpc import MPC
from tnctl.control.mpc_config import MPCConfig
from tnctl.control.targets import EQUILIBRIUM_TOL, Target, make_target
from tnctl.estimation.config import EstimatorConfig, per_joint
from tnctl.estimation.factory import make_estimator
from tnctl.estimation.physical import PhysicalAdaptiveUKF
from tnctl.models.adapted import AdaptedTN
from tnctl.models.rigid import RigidModel
from tnctl.models.tustin import TustinNet
from tnctl.sim.dynamics import Dynamics
from tnctl.sim.errors import ConfigError
from tnctl.sim.mechanism import Mechanism

#: The one-step drift (rad, rad/s) a learned model of an under-actuated mechanism may keep at its target's
#: least-squares torque: the model error of a trained Tustin-Net is about 1e-3 rad/s per step.
LEARNED_DRIFT_TOL = 0.05
#: Estimators `assemble` takes ("none": the MPC reads the true state).
ESTIMATORS = ("ukf", "ekf", "jukf", "none")


def closed_loop_estimator_config() -> EstimatorConfig:
    """The estimator settings of the closed loop (docs/control.md and docs/experiments.md, measured there).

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
    return EstimatorConfig(P0=per_joint(1e-2, 1.0), Q=per_joint(1e-8, 3e-4), psi_Q=1e-11, psi_P0=3e-7)


#: The velocity process noise of the closed loop's estimator on a rigid-body model, (rad/s)^2 per step: its one-step
#: error is far below a Tustin-Net's (docs/control.md, "Rigid-body models": on the acrobot 3e-4 leaves 0.37 / 0.77
#: rad/s of velocity jitter, 1e-6 0.05 / 0.11, 1e-8 0.02 / 0.04 at its encoders' 1e-4 rad).
RIGID_Q_VELOCITY = 1e-8


def estimator_config_for(config: EstimatorConfig, mechanism: Mechanism, model: Any, noise: float | None = None) -> EstimatorConfig:
    """The closed loop's estimator options on this mechanism and model, where the settings left the defaults:

    - R from `noise` (the measurement noise std the estimator is told of, > 0), else from the sensors the
      mechanism's file declares (`Mechanism.sensor_noise`; the double pendulum declares none and keeps 0.002 rad).
      What the estimator assumes is what it is told, not the plant's: a robustness criterion that raises the
      plant's noise leaves the controller's design as it was.
    - Q's velocity part `RIGID_Q_VELOCITY` on a rigid-body model (`tnctl.models.rigid.RigidModel`).
    """
    default = closed_loop_estimator_config()
    out = config
    told = noise if noise is not None and noise > 0 else mechanism.sensor_noise
    if told is not None and config.R == default.R:
        out = replace(out, R=per_joint(told**2))
    if isinstance(model, RigidModel) and config.Q == default.Q:
        out = replace(out, Q=per_joint(default.Q[0][0], RIGID_Q_VELOCITY))
    return out


def assemble(
    net: Any, mech: Mechanism, theta: np.ndarray, estimator: str = "ukf", config: EstimatorConfig | None = None,
    mpc_config: MPCConfig | None = None, meas_noise: float | None = None,
) -> tuple[TracedController, Target]:  # fmt: skip
    """The estimator + MPC on `net` for `mech`, holding the positions `theta` `(n,)`; returns `(controller, target on
    the model)`.

    Args:
        net: the model: a Tustin-Net, a rigid-body or residual model, or any batched `Dynamics`.
        mech: the mechanism (`tnctl.sim.mechanism.Mechanism`): joints, actuators, torque limits, declared sensors.
        estimator: "ukf", "ekf", "jukf" (adapting a Tustin-Net's head or a rigid-body model's physics) or "none".
        config: the estimator's options (None: `closed_loop_estimator_config()`), resolved for the mechanism and
            the model by `estimator_config_for`.
        mpc_config: the MPC's options (None: `MPCConfig.for_mechanism` sized to the mechanism).
        meas_noise: the measurement noise std the estimator's R assumes (None: the mechanism's declared sensors).
    Raises:
        ConfigError: a model of another size, a target the model cannot hold within the torque limits, the jUKF
            on a model it cannot adapt.
    """
    if estimator not in ESTIMATORS:
        raise ConfigError(f"unknown estimator {estimator!r}; valid: {', '.join(ESTIMATORS)}")
    config = closed_loop_estimator_config() if config is None else config
    mpc_config = MPCConfig.for_mechanism(mech.n, mech.m) if mpc_config is None else mpc_config
    if mpc_config.angular is None and not all(mech.angular):  # a slide's position is a length: never wrapped
        mpc_config = replace(mpc_config, angular=mech.angular)
    lo, hi = mech.torque_min, mech.torque_max
    theta = np.asarray(theta, dtype=float)
    n_u = getattr(net, "n_u", net.n_dof)
    if (net.n_dof, n_u) != (mech.n, mech.m):
        raise ConfigError(
            f"the model has {net.n_dof} joints and {n_u} actuators; the mechanism {mech.describe()} has {mech.n} and {mech.m}"
        )
    # A Tustin-Net predicts through the adaptable head (the same path the jUKF feeds); any other model as is.
    adapted = AdaptedTN(net) if isinstance(net, TustinNet) else None
    model: Dynamics = net if adapted is None else adapted
    # The plant holds the target (checked above); a learned model of an under-actuated mechanism holds it only
    # to its own accuracy, so its least-squares torque is taken with whatever drift is left.
    loose = LEARNED_DRIFT_TOL if mech.m < mech.n else EQUILIBRIUM_TOL
    on_model = "--target (the Tustin-Net's own holding torque)"  # the plant's need was checked above
    target = make_target(model, theta, lo, hi, on_model, mech.joint_names, mech.actuator_names, tolerance=loose)
    if estimator == "none":
        return FullStateMPC(MPC(model, lo, hi, target, mpc_config)), target
    if estimator == "jukf" and isinstance(net, RigidModel):
        # The jUKF adapts the model's physical quantities; each step its parameters go into the MPC's own copy.
        physical = PhysicalAdaptiveUKF(net, estimator_config_for(config, mech, net, meas_noise))
        own = copy.deepcopy(net)
        mpc = MPC(own, lo, hi, target, mpc_config)
        return EstimatorMPC(physical, mpc, hooks=[PhysicalToModel(physical, own), RefreshSteadyState(mpc, own, target)]), target
    if estimator == "jukf":
        if adapted is None:  # the model is no Tustin-Net
            raise ConfigError("the jUKF (estimator jukf) adapts a Tustin-Net's head or a rigid-body model's physics: the model is neither")
        # The jUKF evaluates its own features; each step its psi goes into the MPC's model and the
        # target's steady-state torque follows the adapted model (what removes the tracking offset).
        joint = make_estimator("jukf", net, estimator_config_for(config, mech, net, meas_noise))
        mpc = MPC(adapted, lo, hi, target, mpc_config)
        return EstimatorMPC(joint, mpc, hooks=[PsiToModel(joint, adapted), RefreshSteadyState(mpc, adapted, target)]), target
    # The estimator gets its own copy of the fast path (same numbers as the net to 1e-15, faster UKF updates).
    est_cfg = estimator_config_for(config, mech, net, meas_noise)
    filt = make_estimator(estimator, AdaptedTN(net) if isinstance(net, TustinNet) else net, est_cfg)
    return EstimatorMPC(filt, MPC(model, lo, hi, target, mpc_config)), target
