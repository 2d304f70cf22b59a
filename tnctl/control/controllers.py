"""Controllers of the closed loop and their trace: output feedback (estimator + MPC), and the full-state
references (the MPC on the true state, the analytic-model LQR).

Every controller follows `tnctl.sim.episode.Controller` (`reset()`, `__call__(t, y, x_true) -> u`) and records,
per control step, the estimate, the MPC's solution (plan, predicted states, cost parts, iterations,
fallback) and the wall time of each part in a `ControlTrace`. Estimator-based controllers read `y`
only; the full-state ones read `x_true`. One step of `EstimatorMPC`:

    y_k -> estimator.step(u_{k-1}, y_k) -> x_hat_k (+ psi) -> hooks -> mpc.solve(x_hat_k, u_{k-1}) -> u_k
"""

from __future__ import annotations

import operator
import time
from collections.abc import Callable, Sequence
from typing import Protocol, overload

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
class _Rows:
    """A growing `(T, width)` float64 table, appended a row at a time: one buffer, doubled when full, instead of a
    Python object per step (a 5 s episode's trace of objects took about 1 MiB; a batch holds hundreds)."""

    def __init__(self) -> None:
        self._buf = np.empty((0, 1))
        self.n = 0

    def next_row(self, width: int) -> np.ndarray:
        """The next row `(width,)` to fill (the width is fixed by the first row)."""
        if self.n == len(self._buf):
            grown = np.empty((max(64, 2 * self.n), width))
            grown[: self.n] = self._buf[: self.n]
            self._buf = grown
        self.n += 1
        return self._buf[self.n - 1]

    @property
    def rows(self) -> np.ndarray:
        """The rows so far `(T, width)` (a view: read, never keep across appends)."""
        return self._buf[: self.n]


#: Columns of a solution's row after its arrays and cost parts (`_Solutions`), in order, with the type each reads back as.
_SOLUTION_SCALARS: tuple[tuple[str, type], ...] = (
    ("iterations", int), ("qp_iterations", int), ("qp_converged", bool), ("fallback", bool), ("rollout_s", float),
    ("qp_s", float), ("total_s", float), ("predicted_violation", float), ("active", bool),
)  # fmt: skip
_SCALAR_NAMES = tuple(name for name, _ in _SOLUTION_SCALARS)
_scalars_of = operator.attrgetter(*_SCALAR_NAMES)  # one C call on the hot path
_COST_KEYS = (*COST_PARTS, "total")


class _Solutions:
    """The MPC's solutions as one row each (`u`, `plan`, `predicted`, the cost parts, the scalars), read back as
    `MPCSolution`s: `len`, an index or a slice (a list)."""

    def __init__(self) -> None:
        self._rows = _Rows()
        self._shapes: tuple[int, int, int] = (0, 0, 0)  # m, N, 2n (set by the first row)
        self._cuts: tuple[int, int, int, int] = (0, 0, 0, 0)  # where plan, predicted, the cost and the scalars start

    def append(self, s: MPCSolution) -> None:
        if self._rows.n == 0:
            m, horizon, nx = self._shapes = (s.u.shape[0], s.plan.shape[0], s.predicted.shape[1])
            a = m + horizon * m
            b = a + (horizon + 1) * nx
            self._cuts = (m, a, b, b + len(_COST_KEYS))
        m, a, b, c = self._cuts
        row = self._rows.next_row(c + len(_SOLUTION_SCALARS))
        row[:m] = s.u
        row[m:a] = s.plan.ravel()
        row[a:b] = s.predicted.ravel()
        cost = s.cost
        row[b:] = (*[cost[k] for k in _COST_KEYS], *_scalars_of(s))

    def column(self, name: str) -> np.ndarray:
        """A scalar of every solution `(T,)` (`_SOLUTION_SCALARS`), or "cost" `(T, len(COST_PARTS) + 1)`."""
        _, _, b, c = self._cuts
        rows = self._rows.rows
        if name == "cost":
            return rows[:, b:c].copy()
        return rows[:, c + _SCALAR_NAMES.index(name)].copy()

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`u (T, m)`, `plan (T, N, m)`, `predicted (T, N + 1, 2n)`."""
        (m, horizon, nx), (_, a, b, _) = self._shapes, self._cuts
        rows, t = self._rows.rows, self._rows.n
        return rows[:, :m].copy(), rows[:, m:a].reshape(t, horizon, m).copy(), rows[:, a:b].reshape(t, horizon + 1, nx).copy()

    def __len__(self) -> int:
        return self._rows.n

    @overload
    def __getitem__(self, i: int) -> MPCSolution: ...
    @overload
    def __getitem__(self, i: slice) -> list[MPCSolution]: ...
    def __getitem__(self, i: int | slice) -> MPCSolution | list[MPCSolution]:
        if isinstance(i, slice):
            return [self._solution(k) for k in range(*i.indices(len(self)))]
        k = range(len(self))[i]  # IndexError as a list's
        return self._solution(k)

    def _solution(self, k: int) -> MPCSolution:
        (m, horizon, nx), (_, a, b, c) = self._shapes, self._cuts
        row = self._rows.rows[k]
        scalars = {name: kind(v) for (name, kind), v in zip(_SOLUTION_SCALARS, row[c:].tolist(), strict=True)}
        return MPCSolution(
            u=row[:m].copy(), plan=row[m:a].reshape(horizon, m).copy(), predicted=row[a:b].reshape(horizon + 1, nx).copy(),
            cost=dict(zip(_COST_KEYS, row[b:c].tolist(), strict=True)), **scalars,
        )  # fmt: skip


class ControlTrace:
    """What a controller did at each control step: appended in the hot loop into growing tables (`_Rows`: a buffer
    doubled when full), read as arrays. `time (T,)`, `estimate (T, n_est)`, `timing (T, len(TIMING_PARTS))` and `solutions` (the MPC's, as
    `MPCSolution`s; fewer rows for a controller without an MPC)."""

    def __init__(self) -> None:
        self._time = _Rows()
        self._estimate = _Rows()
        self._timing = _Rows()
        self.solutions = _Solutions()

    def add(self, t: float, estimate: np.ndarray, solution: MPCSolution | None, timing: tuple[float, ...]) -> None:
        self._time.next_row(1)[0] = t
        self._estimate.next_row(len(estimate))[:] = estimate
        if solution is not None:
            self.solutions.append(solution)
        self._timing.next_row(len(timing))[:] = timing

    @property
    def time(self) -> np.ndarray:
        """`(T,)` s (a view)."""
        return self._time.rows[:, 0]

    @property
    def estimate(self) -> np.ndarray:
        """`(T, n_est)` (a view)."""
        return self._estimate.rows

    @property
    def timing(self) -> np.ndarray:
        """`(T, len(TIMING_PARTS))` s (a view)."""
        return self._timing.rows

    def __len__(self) -> int:
        return self._time.n

    def steps(self, dt: float) -> np.ndarray:
        """The episode step of each row `(T,)` (its time over the period `dt`): `0, 1, ...` unless steps were skipped
        (`tnctl.sim.episode.Episode.skipped`)."""
        return np.rint(self.time / dt).astype(int)

    def arrays(self) -> dict[str, np.ndarray]:
        """`time (T,)`, `estimate (T, n_est)` (the estimator's whole vector: the state `2n` first, then
        e.g. the jUKF's psi), `timing (T, len(TIMING_PARTS))` s, and for MPC controllers `plan (T, N, m)`,
        `predicted (T, N + 1, 2n)`, `cost (T, len(COST_PARTS) + 1)` (parts, total), `iterations`,
        `qp_iterations`, `qp_converged`, `fallback`, `predicted_violation` (rad or m), `constraint_active` `(T,)`
        (n joints, m actuators)."""
        out = {
            "time": self.time.copy(),
            "estimate": self.estimate.copy(),
            "timing": self.timing.reshape(len(self), len(TIMING_PARTS)).copy(),
        }
        s = self.solutions
        if len(s):
            _, out["plan"], out["predicted"] = s.arrays()
            out["cost"] = s.column("cost")
            out["iterations"] = s.column("iterations").astype(int)
            out["qp_iterations"] = s.column("qp_iterations").astype(int)
            out["qp_converged"] = s.column("qp_converged").astype(bool)
            out["fallback"] = s.column("fallback").astype(bool)
            out["predicted_violation"] = s.column("predicted_violation")
            out["constraint_active"] = s.column("active").astype(bool)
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

    def run_hooks(self) -> tuple[float, float]:
        """The hooks, in order; returns their start and end (wall time, s)."""
        t1 = time.perf_counter()
        for hook in self.hooks:
            hook()
        return t1, time.perf_counter()

    def act(
        self, t: float, est: np.ndarray, c0: float, t0: float, rolled: tuple[np.ndarray, np.ndarray] | None = None,
        hooked: tuple[float, float] | None = None,
    ) -> np.ndarray:  # fmt: skip
        """The rest of the step from the estimate `est`: hooks (unless `hooked`: they ran, `run_hooks`' times), the
        lead or the MPC (`rolled`: its first rollout, `MPC.solve`), the trace (`c0`, `t0`: the step's start, thread
        and wall time); returns the torque `(m,)`."""
        t1, t2 = self.run_hooks() if hooked is None else hooked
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
