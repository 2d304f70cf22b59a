"""Controllers of the closed loop and their trace: output feedback (estimator + MPC), and the full-state
references (the MPC on the true state, the analytic-model LQR).

Every controller follows `tnctl.sim.episode.Controller` (`reset()`, `__call__(t, y, x_true) -> u`) and records,
per control step, the estimate, the MPC's solution (plan, predicted states, cost parts, iterations,
fallback) and the wall time of each part in a `ControlTrace`. Estimator-based controllers read `y`
only; the full-state ones read `x_true`. One step of `EstimatorMPC`:

    y_k -> estimator.step(u_{k-1}, y_k) -> x_hat_k (+ psi) -> hooks -> mpc.solve(x_hat_k, u_{k-1}) -> u_k
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np
import torch

from tnctl.control.mpc import MPC
from tnctl.control.mpc_config import COST_PARTS, MPCSolution
from tnctl.estimation.base import Estimator
from tnctl.sim.controllers import FullStateLQR
from tnctl.sim.episode import Controller
from tnctl.sim.lqr import LQRController

#: Time parts of one control step, in `ControlTrace.timing` column order, s: wall time of the estimator, the
#: hooks, the MPC (of which the rollout + Jacobian and the QPs), the whole step, and the whole step's
#: CPU time of this thread (`step_cpu`: what the step costs even when a busy machine preempts it).
TIMING_PARTS = ("estimator", "hooks", "mpc", "rollout", "qp", "step", "step_cpu")


# -- the trace ------------------------------------------------------------------------------------------
class ControlTrace:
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

    def steps(self, dt: float) -> np.ndarray:
        """The episode step of each row `(T,)` (its time over the period `dt`): `0, 1, ...` unless steps were skipped
        (`tnctl.sim.episode.Episode.skipped`)."""
        return np.rint(np.asarray(self.time, dtype=float) / dt).astype(int)

    def arrays(self) -> dict[str, np.ndarray]:
        """`time (T,)`, `estimate (T, n_est)` (the estimator's whole vector: the state `2n` first, then
        e.g. the jUKF's psi), `timing (T, len(TIMING_PARTS))` s, and for MPC controllers `plan (T, N, m)`,
        `predicted (T, N + 1, 2n)`, `cost (T, len(COST_PARTS) + 1)` (parts, total), `iterations`,
        `qp_iterations`, `qp_converged`, `fallback`, `predicted_violation` (rad or m), `constraint_active` `(T,)`
        (n joints, m actuators)."""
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
            out["predicted_violation"] = np.array([v.predicted_violation for v in s])
            out["constraint_active"] = np.array([v.active for v in s])
        return out


# -- controllers ----------------------------------------------------------------------------------------
class Lead(Protocol):
    """What drives a controller before its MPC takes over (`tnctl.control.swingup.SwingLead`)."""

    handover: float | None

    def reset(self) -> None: ...

    def __call__(self, t: float, x: np.ndarray) -> MPCSolution | None:
        """The step's solution from state `x` `(2n,)` at time `t`; None: the MPC's turn from now on."""
        ...


class TracedController(Controller, Protocol):
    """A `tnctl.sim.episode.Controller` that records each step in a `ControlTrace` (all of this module's controllers).

    The closed-loop runs read `trace` after the episode for the metrics and the recording.
    """

    @property
    def trace(self) -> ControlTrace:
        """The steps since the last `reset()`."""
        ...


class EstimatorMPC:
    """Output feedback: the estimator turns measured angles into a state, the MPC into a torque.

    Args:
        estimator: `reset(x0, P0)`, `step(u_prev (m,), y) -> x (n_est,)` (the first `2n` entries the
            mechanism's state, `mpc.n_state`).
        mpc: the MPC (its model may be an `AdaptedTN` that a hook updates).
        x0: the estimator's initial mean `(n_est,)` or state `(2n,)` (None: zeros of `(2n,)`, the paper's, except
            that a slide's position starts at its first measurement: a hinge's zero is the upright the start lies
            near, a slide's is only a place on its track, and a cart started 0.8 m away would otherwise begin
            with an estimate eight standard deviations off).
        P0: its initial covariance (None: the estimator's configured one).
        hooks: callables run every step after the estimator, before the MPC (e.g. `PsiToModel`,
            `RefreshSteadyState`); timed together as "hooks".
    Attributes:
        lead: asked before the MPC each step (`tnctl.control.swingup.SwingLead`: a swing-up's plan): its solution is
            used while it gives one, the MPC's after (None, the default: the MPC every step).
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
        angular = mpc.config.angular
        self._slides = [] if x0 is not None or angular is None else [j for j, a in enumerate(angular) if not a]
        self.P0 = P0
        self.n_state = mpc.n_state
        # The trace keeps the jUKF's adapted parameters after the state (what adaptation is judged on: a Tustin-Net's
        # head entries, or a rigid-body model's log-factors); a UKF's or EKF's
        # disturbance state (EstimatorConfig.disturbance_q) is the filter's own business and stays out of it.
        self._traced = int(estimator.n) if getattr(estimator, "kind", None) == "jukf" else self.n_state
        self.lead: Lead | None = None
        self.reset()

    def reset(self) -> None:
        if self.lead is not None:
            self.lead.reset()
        self.estimator.reset(torch.as_tensor(self.x0, dtype=torch.float64), None if self.P0 is None else torch.as_tensor(self.P0))
        self.mpc.reset()
        self._u_prev = np.zeros(self.mpc.n_input)
        self.trace = ControlTrace()
        self._first = True

    def __call__(self, t: float, y: np.ndarray, x: np.ndarray) -> np.ndarray:
        c0, t0 = time.thread_time(), time.perf_counter()
        self.estimator.step(torch.from_numpy(self._u_prev), self.measured(y))
        return self.act(t, self.estimate(), c0, t0)

    # The parts of a step, in order; a lockstep batch (`tnctl.control.lockstep`) runs the estimators and the MPCs'
    # rollouts of many episodes together between them.
    def measured(self, y: np.ndarray) -> torch.Tensor:
        """The measured positions `(n,)` as the estimator takes them; at the first step, a slide's position also starts
        its estimate (see `x0`)."""
        y = np.asarray(y, dtype=np.float64)
        if self._first and self._slides:
            y_slides = y[self._slides]
            if np.all(np.isfinite(y_slides)):  # a lost first sample: wait for one, the estimator skips it meanwhile
                self.estimator.x[self._slides] = torch.as_tensor(y_slides)
                self._first = False
        else:
            self._first = False
        return torch.from_numpy(y)

    def estimate(self) -> np.ndarray:
        """The estimator's vector after its step `(n_est,)`: the state, and the jUKF's psi after it."""
        return self.estimator.x.detach().numpy()[: self._traced].copy()

    def act(self, t: float, est: np.ndarray, c0: float, t0: float, rolled: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """The rest of the step from the estimate `est`: hooks, the lead or the MPC (`rolled`: its first rollout,
        `MPC.solve`), the trace (`c0`, `t0`: the step's start, thread and wall time); returns the torque `(m,)`."""
        t1 = time.perf_counter()
        for hook in self.hooks:
            hook()
        t2 = time.perf_counter()
        sol = self.lead(t, est[: self.n_state]) if self.lead is not None else None
        if sol is None:
            sol = self.mpc.solve(est[: self.n_state], self._u_prev, rolled)
        t3 = time.perf_counter()
        self._u_prev = sol.u
        self.trace.add(t, est, sol, (t1 - t0, t2 - t1, t3 - t2, sol.rollout_s, sol.qp_s, t3 - t0, time.thread_time() - c0))
        return sol.u

    def actuated(self, u: np.ndarray) -> None:
        """The torque the plant got for the last step (a served plant's safe action may have replaced ours): the
        estimator's next prediction and the MPC's rate terms start from it."""
        self._u_prev = np.array(u, dtype=np.float64)


class FullStateMPC:
    """The MPC fed with the true state (a reference: no estimation error)."""

    def __init__(self, mpc: MPC) -> None:
        self.mpc = mpc
        self.lead: Lead | None = None  # as `EstimatorMPC.lead`
        self.reset()

    def reset(self) -> None:
        if self.lead is not None:
            self.lead.reset()
        self.mpc.reset()
        self._u_prev = np.zeros(self.mpc.n_input)
        self.trace = ControlTrace()

    def __call__(self, t: float, y: np.ndarray, x: np.ndarray) -> np.ndarray:
        return self.act(t, x, time.thread_time(), time.perf_counter())

    def act(self, t: float, x: np.ndarray, c0: float, t0: float, rolled: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """The step from the true state `x` `(2n,)` (`rolled`, `c0`, `t0`: as `EstimatorMPC.act`)."""
        sol = self.lead(t, np.asarray(x, dtype=float)) if self.lead is not None else None
        if sol is None:
            sol = self.mpc.solve(x, self._u_prev, rolled)
        t1 = time.perf_counter()
        self._u_prev = sol.u
        self.trace.add(t, np.array(x, dtype=float), sol, (0.0, 0.0, t1 - t0, sol.rollout_s, sol.qp_s, t1 - t0, time.thread_time() - c0))
        return sol.u


class TracedLQR(FullStateLQR):
    """`tnctl.sim.controllers.FullStateLQR` (the analytic-model LQR on the true state, the reference) with a trace."""

    def __init__(self, lqr: LQRController) -> None:
        super().__init__(lqr)
        self.reset()

    def reset(self) -> None:
        super().reset()
        self.trace = ControlTrace()

    def __call__(self, t: float, y: np.ndarray, x: np.ndarray) -> np.ndarray:
        c0, t0 = time.thread_time(), time.perf_counter()
        u = super().__call__(t, y, x)
        t1 = time.perf_counter()
        self.trace.add(t, np.array(x, dtype=float), None, (0.0, 0.0, t1 - t0, 0.0, 0.0, t1 - t0, time.thread_time() - c0))
        return u
