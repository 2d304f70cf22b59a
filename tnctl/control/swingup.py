"""Swing-up from hanging: an iLQR plan on the controller's own model, tracked on the estimate, then the balancing MPC.

Before the episode, `plan_swingup` plans the whole motion on the model the MPC predicts with (the learned one, or
the design model): iLQR within the torque limits (`tnctl.control.ilqr`), from a first guess that pumps energy in.
Rolled out on the same model, each actuator pushes with its joint's velocity (the power it injects is torque times
that velocity), as hard as `pump_gain` times the energy still missing allows, the energy measured on the MJCF's own
model (`tnctl.sim.energy`). A sine as the first guess led the planner to plans that spin a link at 20-100 rad/s on
the acrobot and the pendubot; the pumped one to plans at 14-27 rad/s (docs/control.md, "Swing-up").

During the episode a `SwingLead` drives the controller's first steps: each control step it tracks the plan with its
time-varying gains on the estimate (`u_k + K_k (x_hat - x_k)`), and when the plan ends it hands over to the
balancing MPC, which the estimator has been feeding all along. The phases are "swing" (the plan) and "balance" (the
MPC); the lead records when it handed over.

An estimator from positions lags in fast motion unless its process noise grows with the speed
(`EstimatorConfig.q_speed`), and the same noise makes its velocities too rough for the acrobot's balance: the swing
runs with `SwingUpConfig.q_speed` (where the estimator's own is 0) and the balance with the estimator's own
(docs/control.md, "Swing-up", measures both).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from tnctl.control.controllers import EstimatorMPC, FullStateMPC
from tnctl.control.ilqr import ILQRConfig, Plan, plan_trajectory
from tnctl.control.mpc_config import COST_PARTS, MPCSolution
from tnctl.estimation.base import FilterBase
from tnctl.sim.conventions import CONTROL_PERIOD, state_error
from tnctl.sim.dynamics import Dynamics
from tnctl.sim.errors import ConfigError

#: The tasks of a closed-loop episode: hold the target from near it, or swing up to it from hanging.
TASKS = ("balance", "swingup")
#: The swing's length where neither the settings nor the mechanism's file give one, s.
DEFAULT_SECONDS = 3.0


@dataclass(frozen=True)
class SwingUpConfig:
    """The swing-up's plan and hand-over.

    Attributes:
        seconds: the swing's length, s: the plan must reach the target within it (None: the mechanism's, its file's
            `swingup_seconds`, else `DEFAULT_SECONDS`; `ControlSettings` fills it in).
        q_angle, q_speed_weight: running weights per position and per velocity.
        r: running weight per actuator on `u - u*`.
        qf_angle, qf_speed: terminal weights per position and per velocity.
        pump_gain: the first guess's torque per joule of missing energy, as a fraction of the limit (> 0): 1 pushes with
            the whole limit until 1 J is missing.
        iterations: the planner's most iterations.
        v_max: the planner's soft speed bound on every joint, rad/s (m/s on a slide; `ILQRConfig.v_max`); None: the
            mechanism's (its file's `swingup_v_max`, `ControlSettings` fills it in), else none.
        reach_tol: the plan must end within this of the target (rad or m per position; ten times it per velocity,
            rad/s or m/s), else the task is refused as out of reach.
        q_speed: the estimator's speed-scaled process noise during the episode (`EstimatorConfig.q_speed`), per
            (rad/s)^2; used where the estimator's own is 0.
    """

    seconds: float | None = None
    q_angle: float = 0.1
    q_speed_weight: float = 0.01
    r: float = 0.01
    qf_angle: float = 1e4
    qf_speed: float = 1e3
    pump_gain: float = 1.0
    iterations: int = 200
    v_max: float | None = None
    reach_tol: float = 0.1
    q_speed: float = 0.01

    def __post_init__(self) -> None:
        if self.seconds is not None and not (math.isfinite(self.seconds) and self.seconds >= 2 * CONTROL_PERIOD):
            raise ConfigError(f"SwingUpConfig.seconds must hold at least two control periods, got {self.seconds}")
        for name in ("r", "pump_gain", "reach_tol"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ConfigError(f"SwingUpConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("q_angle", "q_speed_weight", "qf_angle", "qf_speed", "q_speed"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ConfigError(f"SwingUpConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.iterations < 1:
            raise ConfigError(f"SwingUpConfig.iterations must be >= 1, got {self.iterations}")

    @property
    def steps(self) -> int:
        """The plan's control steps."""
        return round(self.length / CONTROL_PERIOD)

    @property
    def length(self) -> float:
        """The swing's length, s (`seconds`, else `DEFAULT_SECONDS`)."""
        return DEFAULT_SECONDS if self.seconds is None else self.seconds

    def ilqr(self, n: int, m: int, bounds: tuple[tuple[float, ...] | None, tuple[float, ...] | None] = (None, None)) -> ILQRConfig:
        """The planner's cost for `n` joints and `m` actuators; `bounds` the positions' `(lo, hi)` (the MPC's state
        bounds: a cart's track), soft in the plan."""
        return ILQRConfig(
            q=(self.q_angle,) * n + (self.q_speed_weight,) * n, r=(self.r,) * m, qf=(self.qf_angle,) * n + (self.qf_speed,) * n,
            iterations=self.iterations, v_max=None if self.v_max is None else (self.v_max,) * n, p_lo=bounds[0], p_hi=bounds[1],
        )  # fmt: skip


def hanging(n: int, angular: tuple[bool, ...]) -> np.ndarray:
    """The hanging state `(2n,)` at rest: the first hinge at pi (every link below it, the others straight), a slide at 0."""
    x = np.zeros(2 * n)
    first = next((i for i, a in enumerate(angular) if a), None)
    if first is not None:
        x[first] = math.pi
    return x


def pumped_guess(
    dynamics: Dynamics, x0: np.ndarray, energy: Callable[[np.ndarray], float], e_target: float, actuated: Sequence[int],
    lo: np.ndarray, hi: np.ndarray, steps: int, gain: float,
) -> np.ndarray:  # fmt: skip
    """Torques `(steps, m)` that pump the energy of `dynamics` from `x0` towards `e_target` (J, of `energy(x)`), each
    actuator `i` pushing with the velocity of its joint `actuated[i]`, within `[lo, hi]`."""
    n = x0.shape[0] // 2
    v_index = n + np.asarray(actuated, dtype=int)
    us, x = np.empty((steps, lo.shape[0])), np.asarray(x0, dtype=float)
    with torch.inference_mode():
        for k in range(steps):
            push = np.where(x[v_index] >= 0, hi, lo)  # with the velocity; at rest, forward
            us[k] = np.clip(gain * (e_target - energy(x)) * push, lo, hi)
            x = dynamics.step(torch.from_numpy(x[None].copy()), torch.from_numpy(us[k][None].copy())).numpy()[0]
    return us


def plan_swingup(
    dynamics: Dynamics, x0: np.ndarray, x_target: np.ndarray, u_target: np.ndarray, lo: np.ndarray, hi: np.ndarray,
    config: SwingUpConfig, energy: Callable[[np.ndarray], float], actuated: Sequence[int], angular: tuple[bool, ...] | None = None,
    bounds: tuple[tuple[float, ...] | None, tuple[float, ...] | None] = (None, None),
) -> Plan:  # fmt: skip
    """The swing-up plan on `dynamics` from `x0` `(2n,)` to `x_target` `(2n,)` held by `u_target` `(m,)` within
    `[lo, hi]` `(m,)`; `energy(x)` the mechanical energy of a state (J) and `actuated` each actuator's joint, for the
    first guess (`pumped_guess`); `bounds` the positions' `(lo, hi)`, kept softly (`ILQRConfig.p_lo`).

    Raises:
        ConfigError: the plan ends outside `reach_tol` of the target (the torque limits may be too small to reach
            it in `seconds`, or the planner found only a poor local minimum): one line with how far it ends.
    """
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    n, m = x0.shape[0] // 2, lo.shape[0]
    steps = config.steps
    guess = pumped_guess(dynamics, x0, energy, energy(x_target), actuated, lo, hi, steps, config.pump_gain)
    plan = plan_trajectory(dynamics, x0, x_target, u_target, lo, hi, steps, config.ilqr(n, m, bounds), u_init=guess, angular=angular)
    end = state_error(plan.x[-1], x_target, angular)
    i, j = int(np.abs(end[:n]).argmax()), int(np.abs(end[n:]).argmax())  # the farthest position and speed
    off_position, off_speed = float(abs(end[i])), float(abs(end[n + j]))
    if off_position > config.reach_tol or off_speed > 10 * config.reach_tol:
        unit = lambda k: "rad" if angular is None or angular[k] else "m"  # noqa: E731 (a slide's position is a length)
        raise ConfigError(
            f"the swing-up planner found no motion to the target within the torque limits in {config.length:g} s: its best "
            f"plan ends {off_position:.3g} {unit(i)} and {off_speed:.3g} {unit(j)}/s from it after {plan.iterations} "
            f"iterations (SwingUpConfig.seconds: a longer plan; SwingUpConfig.reach_tol {config.reach_tol:g})"
        )
    return plan


class SwingLead:
    """The swing phase of a controller: the plan's torques tracked on the state it is given, until the plan ends.

    A controller with a lead (`EstimatorMPC.lead`, `FullStateMPC.lead`) asks it first each step; while it answers,
    the MPC is not solved. Its answer is an `MPCSolution`-shaped record (the tracking torque, the plan's next
    `horizon` torques and states as the "plan" and "prediction", no cost) so that the trace, the metrics and the
    recording read the swing as they read the MPC.

    Args:
        plan: the swing-up plan.
        horizon: the MPC's horizon N (the length of the plan window each step reports).
        estimator: the controller's estimator, or None (the true state).
        q_speed: the estimator's `q_speed` during the swing (`FilterBase.set_q_speed`), None: its own throughout.
    Attributes:
        handover: the time the balancing MPC took over, s (None: not yet).
    """

    def __init__(self, plan: Plan, horizon: int, estimator: FilterBase | None = None, q_speed: float | None = None) -> None:
        self.plan, self.horizon = plan, horizon
        self._estimator = estimator if q_speed is not None else None
        self._q_speed = q_speed
        self._own_q_speed = estimator.config.q_speed if estimator is not None else None
        self.reset()

    def reset(self) -> None:
        self.k = 0
        self.handover: float | None = None
        if self._estimator is not None:
            self._estimator.set_q_speed(self._q_speed)

    def __call__(self, t: float, x: np.ndarray) -> MPCSolution | None:
        """The swing's step at time `t` from state `x` `(2n,)`; None once the plan has ended (the MPC's turn)."""
        plan, k = self.plan, self.k
        if self.handover is not None:
            return None
        if k >= plan.steps:
            self.handover = t
            if self._estimator is not None:
                self._estimator.set_q_speed(self._own_q_speed)
            return None
        u = plan.torque(k, x)
        window = np.minimum(np.arange(k, k + self.horizon), plan.steps - 1)
        states = np.minimum(np.arange(k + 1, k + self.horizon + 1), plan.steps)
        predicted = np.vstack([np.asarray(x, dtype=float)[None], plan.x[states]])
        self.k += 1
        zero = dict.fromkeys((*COST_PARTS, "total"), 0.0)
        return MPCSolution(
            u=u, plan=plan.u[window], predicted=predicted, cost=zero, iterations=0, qp_iterations=0, qp_converged=True,
            fallback=False, rollout_s=0.0, qp_s=0.0, total_s=0.0,
        )  # fmt: skip


def attach(
    controller: EstimatorMPC | FullStateMPC, x0: np.ndarray, lo: np.ndarray, hi: np.ndarray, config: SwingUpConfig,
    energy: Callable[[np.ndarray], float], actuated: Sequence[int], plan: Plan | None = None,
) -> Plan:  # fmt: skip
    """Plan the swing-up from `x0` `(2n,)` on the model `controller`'s MPC predicts with, to the MPC's target (or take
    `plan`, one made so before), and make it the controller's lead; an estimator starts at `x0` (the task starts
    hanging at rest, a known state). `energy` and `actuated` as `plan_swingup` takes them."""
    mpc = controller.mpc
    target = mpc.target
    if plan is None:
        x0 = np.asarray(x0, dtype=float)
        bounds = (mpc.config.state_lo, mpc.config.state_hi)  # the track's ends, say: the plan keeps them too
        plan = plan_swingup(mpc.dynamics, x0, target.x, target.u, lo, hi, config, energy, actuated, mpc.config.angular, bounds)
    own = controller.estimator if isinstance(controller, EstimatorMPC) else None
    raised = own if isinstance(own, FilterBase) and not np.any(np.asarray(own.config.q_speed)) else None  # its own 0: raise it
    controller.lead = SwingLead(plan, mpc.horizon, raised, config.q_speed if raised is not None else None)
    if isinstance(controller, EstimatorMPC):
        controller.x0 = np.asarray(x0, dtype=float)
    controller.reset()
    return plan
