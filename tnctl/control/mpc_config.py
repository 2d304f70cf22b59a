"""The MPC's options (`MPCConfig`, validated and sized per mechanism), one solve's result (`MPCSolution`) and how far
positions are beyond the state bounds: what the MPC's users read and write without running it
(`tnctl.control.mpc` is the solver).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from tnctl.sim.errors import ConfigError

#: The longest horizon, steps (10 s): the Jacobian and the QP hold (2 N n) x (N m) and (N m)^2 numbers, solved every period.
MAX_HORIZON = 1000
#: The parts of the MPC cost, in the order they are reported; "total" is their sum.
COST_PARTS = ("state", "terminal", "effort", "increment")
#: A predicted position this close to a state bound (rad or m) counts as on it (`MPCSolution.active`): the QP's
#: feasibility tolerance is 1e-9, so a plan pressed against a bound is well inside this.
ACTIVE_TOL = 1e-7


@dataclass(frozen=True)
class MPCConfig:
    """Options of the MPC, settled before the hot loop.

    The weights' defaults are sized for the double pendulum (n = m = 2); `MPCConfig.for_mechanism(n, m)`
    gives the same defaults for any size. Their sizes are checked against the model when the MPC is built.

    Attributes:
        horizon: prediction horizon N in control steps (>= 1; 5 = 0.05 s as in the paper).
        q: state error weights (diagonal of Q), one per state `[theta..., omega...]` (2n), >= 0.
        r: effort weights (diagonal of R) on `u - u_ss`, one per actuator (m), >= 0.
        r_rate: increment weights (diagonal of S) on `u_k - u_{k-1}`, one per actuator (m), >= 0.
        terminal: weight the last predicted state with the Riccati solution P of the model's
            linearisation at the target (True) instead of Q.
        iterations: Gauss-Newton iterations per control step (>= 1; 1 = real-time iteration).
        tol: stop iterating when the largest torque update is below this, N m (>= 0).
        qp_iterations: active-set iterations allowed per QP (>= 1).
        fd_eps: forward-difference step on the torques for the Jacobian, N m (> 0).
        regularization: added to the Hessian's diagonal so it stays positive definite (> 0).
        wrap_angles: wrap angle errors into [-pi, pi) (of the positions `angular` marks).
        angular: which of the n positions are angles (wrapped when `wrap_angles`); None: all of them. A slide
            joint's position (m) must not be wrapped.
        state_lo, state_hi: bounds on the predicted positions x_k[:n], k = 1..N, one per joint (n each, -inf /
            +inf: none on that side; None: none at all), soft (see `constraint_penalty`).
        du_max: bound on |u_k - u_{k-1}| per actuator (m, >= 0, inf: none; None: no slew limit), N m per step,
            u_{-1} the torque applied last period; hard, like the torque bounds.
        constraint_penalty: L1 price of one unit (rad or m) of state-bound violation per predicted step (> 0). The
            soft constraint is exact (no violation when the hard-constrained problem is feasible) when the
            price exceeds the bound's multiplier; 1e5 is 1e4 times the default position weight.
        constraint_quadratic: quadratic weight on the slacks (>= 0; keeps the QP's Hessian positive definite).
    """

    horizon: int = 5
    q: tuple[float, ...] = (10.0, 10.0, 1.0, 1.0)
    r: tuple[float, ...] = (1.0, 1.0)
    r_rate: tuple[float, ...] = (0.0, 0.0)
    terminal: bool = True
    iterations: int = 1
    tol: float = 1e-6
    qp_iterations: int = 30
    fd_eps: float = 1e-6
    regularization: float = 1e-9
    wrap_angles: bool = True
    angular: tuple[bool, ...] | None = None
    state_lo: tuple[float, ...] | None = None
    state_hi: tuple[float, ...] | None = None
    du_max: tuple[float, ...] | None = None
    constraint_penalty: float = 1e5
    constraint_quadratic: float = 1.0

    def __post_init__(self) -> None:
        if not isinstance(self.horizon, int) or isinstance(self.horizon, bool) or not 1 <= self.horizon <= MAX_HORIZON:
            raise ConfigError(
                f"MPCConfig.horizon must be an integer >= 1 and <= {MAX_HORIZON} steps (the QP and Jacobian grow with its "
                f"square), got {self.horizon!r}"
            )
        for name in ("q", "r", "r_rate"):
            vals = getattr(self, name)
            try:
                vals = tuple(float(v) for v in vals)
            except (TypeError, ValueError):
                raise ConfigError(f"MPCConfig.{name} must be a list of numbers, got {vals!r}") from None
            if not vals or not all(math.isfinite(v) and v >= 0 for v in vals):
                raise ConfigError(f"MPCConfig.{name} weights must be finite and >= 0, got {list(vals)}")
            object.__setattr__(self, name, vals)
        for name in ("iterations", "qp_iterations"):
            val = getattr(self, name)
            if not isinstance(val, int) or isinstance(val, bool) or val < 1:
                raise ConfigError(f"MPCConfig.{name} must be an integer >= 1, got {val!r}")
        if not (math.isfinite(self.tol) and self.tol >= 0):
            raise ConfigError(f"MPCConfig.tol must be >= 0, got {self.tol}")
        for name in ("fd_eps", "regularization"):
            val = getattr(self, name)
            if not (math.isfinite(val) and val > 0):
                raise ConfigError(f"MPCConfig.{name} must be > 0, got {val}")
        self._check_constraints()
        if self.terminal and not all(v > 0 for v in self.r):
            raise ConfigError(f"MPCConfig.r must be > 0 for the Riccati terminal cost (terminal=True), got {list(self.r)}")

    def _check_constraints(self) -> None:
        """The state bounds, slew limit, penalty and wrap mask as numbers (sizes are the MPC's to check)."""
        if self.angular is not None:
            if not all(isinstance(v, bool | np.bool_) for v in self.angular):
                raise ConfigError(f"MPCConfig.angular must be a list of booleans, one per joint, got {self.angular!r}")
            object.__setattr__(self, "angular", tuple(bool(v) for v in self.angular))
        for name in ("state_lo", "state_hi", "du_max"):
            vals = getattr(self, name)
            if vals is None:
                continue
            try:
                vals = tuple(float(v) for v in vals)
            except (TypeError, ValueError):
                raise ConfigError(f"MPCConfig.{name} must be a list of numbers, got {vals!r}") from None
            if not vals or any(math.isnan(v) for v in vals):
                raise ConfigError(f"MPCConfig.{name} must be a non-empty list of numbers (inf allowed, no NaN), got {list(vals)}")
            object.__setattr__(self, name, vals)
        lo, hi = self.state_lo, self.state_hi
        if lo is not None and hi is not None:
            if len(lo) != len(hi):
                raise ConfigError(f"MPCConfig.state_lo and state_hi need one bound per joint each, got {len(lo)} and {len(hi)}")
            bad = [i for i, (a, b) in enumerate(zip(lo, hi, strict=True)) if a > b]
            if bad:
                raise ConfigError(f"MPCConfig.state_lo > state_hi for joint {bad[0]}: {lo[bad[0]]:g} > {hi[bad[0]]:g}")
        if (lo is not None and math.inf in lo) or (hi is not None and -math.inf in hi):
            raise ConfigError(f"MPCConfig.state_lo may not be +inf nor state_hi -inf (no position satisfies them), got {lo}, {hi}")
        if self.du_max is not None and not all(v >= 0 for v in self.du_max):
            raise ConfigError(f"MPCConfig.du_max must be >= 0 per actuator (N m per step), got {list(self.du_max)}")
        if not (math.isfinite(self.constraint_penalty) and self.constraint_penalty > 0):
            raise ConfigError(f"MPCConfig.constraint_penalty must be finite and > 0, got {self.constraint_penalty}")
        if not (math.isfinite(self.constraint_quadratic) and self.constraint_quadratic >= 0):
            raise ConfigError(f"MPCConfig.constraint_quadratic must be finite and >= 0, got {self.constraint_quadratic}")

    @property
    def constrained(self) -> bool:
        """Whether the QP has more than the torque box: a finite state bound or slew limit (else today's box QP)."""
        finite = [v for vals in (self.state_lo, self.state_hi, self.du_max) if vals is not None for v in vals if math.isfinite(v)]
        return bool(finite)

    @classmethod
    def for_mechanism(cls, n: int, m: int | None = None, **options: Any) -> MPCConfig:
        """The default options sized for `n` joints and `m` actuators (default `m = n`).

        Q = 10 per position, 1 per velocity; R = 1 and S = 0 per actuator (for n = m = 2 exactly
        `MPCConfig()`). `options` override any field (`horizon=10`, `r=(0.5,)`, ...), validated as usual.

        Raises:
            ConfigError: `n < 1`, `m` outside `1..n`, or a bad option.
        """
        m = n if m is None else m
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in (n, m)) or not (n >= 1 and 1 <= m <= n):
            raise ConfigError(f"MPCConfig.for_mechanism needs n >= 1 joints and 1 <= m <= n actuators, got n={n!r}, m={m!r}")
        sized = {"q": (10.0,) * n + (1.0,) * n, "r": (1.0,) * m, "r_rate": (0.0,) * m}
        return cls(**{**sized, **options})


@dataclass(frozen=True, slots=True)
class MPCSolution:
    """One solve.

    Attributes:
        u: first move `(m,)`, N m, within the bounds.
        plan: the optimised sequence `(N, m)`.
        predicted: predicted states `(N + 1, 2n)` from the given state (row 0) under `plan`
            (first order about the last rollout: exact for a linear model).
        cost: `COST_PARTS` and "total" (their sum) of `plan` on the prediction.
        iterations: Gauss-Newton iterations done.
        qp_iterations: active-set iterations, summed over the Gauss-Newton iterations.
        qp_converged: every QP ended at a KKT point (else its last iterate, clipped, was used).
        fallback: the solve failed; `plan` is the shifted previous plan.
        rollout_s, qp_s, total_s: time in the batched rollout + Jacobian, in the QPs, in all.
        predicted_violation: how far the predicted positions (rows 1..N of `predicted`) exceed the state
            bounds at most, rad (>= 0; 0 without bounds).
        active: a state bound is active in the plan (a predicted position within `ACTIVE_TOL` of a bound, or beyond it).
    """

    u: np.ndarray
    plan: np.ndarray
    predicted: np.ndarray
    cost: dict[str, float]
    iterations: int
    qp_iterations: int
    qp_converged: bool
    fallback: bool
    rollout_s: float
    qp_s: float
    total_s: float
    predicted_violation: float = 0.0
    active: bool = False


def state_violation(positions: np.ndarray, config: MPCConfig) -> np.ndarray:
    """Per sample, how far positions `(T, n)` are beyond the state bounds of `config`, `(T,)` rad (0 inside or
    without bounds): the plant's true positions for the `--json` and the recording."""
    n = positions.shape[1]
    lo = np.full(n, -np.inf) if config.state_lo is None else np.asarray(config.state_lo, dtype=float)
    hi = np.full(n, np.inf) if config.state_hi is None else np.asarray(config.state_hi, dtype=float)
    over = np.maximum(np.maximum(lo - positions, positions - hi), 0.0)
    return over.max(axis=1, initial=0.0)
