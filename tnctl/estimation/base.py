"""What every state estimator shares: the config, the protocol, the measurement update, the step loop.

A model with n joints and m <= n actuators (`n_dof`, `n_u` of `sim.dynamics.Dynamics`; the double
pendulum has n = m = 2) has the state `x = [theta_1..theta_n, omega_1..omega_n]` (2n, float64),
the torque `u` (m,) and the measurement `y` (n,): only the angles are measured, so the measurement
model is the selector `H = [I 0]` and every filter (UKF, EKF, jUKF) uses the same exact Kalman
update for it (`position_update`). Filters differ only in how they predict. One step is: predict
over the last period with the torque that was applied during it, then update with the angles
measured at its end:

    x_k = est.step(u_{k-1}, y_k)       # the mechanism's state (2n,); est.x holds the whole estimate

Sizes come from the model when a filter is built: the config's covariances are "per entry,
defaulting by size" (`EstimatorConfig`), checked against the model's n there.

A NaN measurement is not absorbed: the update is skipped (the prediction stands), a
`MeasurementRejected` warning is issued and `skipped` counts it. A step whose result is not finite
(a model that blew up on wild sigma points) is rolled back to the previous estimate with the
covariance inflated by Q; `recovered` counts those.
"""

from __future__ import annotations

import contextlib
import copy
import math
import operator
import re
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import torch

from sim.conventions import wrap_positions
from sim.errors import ConfigError
from tnctl.estimation.disturbance import DisturbedModel, stationary_variance

DTYPE = torch.float64
#: Entries per joint: of the state (its angle and its velocity) and of the measurement (its angle).
STATE_PER_JOINT = 2
MEAS_PER_JOINT = 1
FILTER_KINDS = ("ukf", "ekf", "jukf")
SIGMA_POINTS = ("merwe", "julier")
JACOBIANS = ("auto", "analytic", "autograd", "fd")
#: Tokens of `EstimatorConfig.adapt` (DOF: an index or a joint name; UNIT: a hidden-unit index or range a-b).
#: On a rigid-body model the tokens name physical quantities instead (`tnctl.estimation.physical.PHYSICAL_FORMS`).
ADAPT_FORMS = ("all", "biases", "weights", "bias:DOF", "weight:DOF", "weight:DOF:UNIT")
_PHYSICAL = "mass|com|inertia|damping|armature|frictionloss"
_ADAPT_TOKEN = re.compile(rf"^(all|biases|weights|bias:[A-Za-z0-9_]+|weight:[A-Za-z0-9_]+(:\d+(-\d+)?)?|({_PHYSICAL})(:[A-Za-z0-9_.-]+)?)$")


class MeasurementRejected(RuntimeWarning):
    """A measurement was not finite; the update was skipped."""


@runtime_checkable
class StateModel(Protocol):
    """What the estimators need of a model: `sim.dynamics.Dynamics` with `n_u` optional (see `input_dim`).

    `step(x[B, 2 n_dof], u[B, m]) -> x[B, 2 n_dof]`; read-only here, so plain attributes serve.
    """

    @property
    def n_dof(self) -> int:
        """Joints n: the state has 2n entries (angles first), one measured angle each."""
        ...

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """One period from states `(B, 2n)` under torques `(B, m)` held over it: `(B, 2n)`."""
        ...


def position_mask(dynamics: Any) -> tuple[bool, ...]:
    """Per joint, whether the model's position is an angle (wraps) or a slide's length (does not).

    A model says so with `angular` (`TustinNet`, `MujocoDynamics`, `RigidBodyModel`'s dynamics: the mechanism's
    `Mechanism.angular`); one without it has hinges only, as every model had before slides were in scope.
    """
    mask = getattr(dynamics, "angular", None)
    n = int(dynamics.n_dof)
    if mask is None:
        return (True,) * n
    mask = tuple(bool(a) for a in mask)
    if len(mask) != n:
        raise ConfigError(f"the model's angular mask has {len(mask)} entries for its {n} joints")
    return mask


def input_dim(dynamics: Any) -> int:
    """The model's number of actuators m (its torque is `(B, m)`).

    Models written before `Dynamics` had `n_u` actuate every joint, so a model without it has m = n.
    The one place that reads it: the filters call it once, when they are built.
    """
    return getattr(dynamics, "n_u", dynamics.n_dof)


def _diagonal(variances: Sequence[float]) -> tuple[tuple[float, ...], ...]:
    k = len(variances)
    return tuple(tuple(variances[i] if i == j else 0.0 for j in range(k)) for i in range(k))


class PerJoint(tuple):
    """A diagonal covariance given per joint, repeated over the joints when a filter is built.

    `k` variances, one per block of the vector: for a state (k = 2) the angle and the velocity
    variance, for the measurement (k = 1) the angle variance. For n joints they expand to the
    diagonal `[v_1] * n + [v_2] * n + ...` (positions first, velocities after: the state's layout).

    As a tuple it is its double-pendulum (2-joint) matrix, so code written for the 4-state filters
    keeps reading it (`EstimatorConfig().Q[2][2]` is the velocity variance, `np.array(cfg.R)` is
    2x2); it is also built from that matrix, which `dataclasses.asdict`, copies and pickles rely
    on. `per_joint(...)` builds one from its variances.
    """

    __slots__ = ()

    def __new__(cls, rows: Iterable[Iterable[float]]) -> PerJoint:
        m = tuple(tuple(float(v) for v in r) for r in rows)
        k = len(m) // 2
        ok = len(m) > 0 and len(m) % 2 == 0 and all(len(r) == len(m) for r in m)
        ok = ok and all(m[i][j] == 0.0 for i in range(len(m)) for j in range(len(m)) if i != j)
        ok = ok and all(m[2 * b][2 * b] == m[2 * b + 1][2 * b + 1] for b in range(k))
        if not ok:
            raise ConfigError(f"PerJoint needs the 2-joint diagonal of per-joint variances, got {m!r}")
        return super().__new__(cls, m)

    @property
    def variances(self) -> tuple[float, ...]:
        """The `k` per-joint variances (one per block)."""
        return tuple(self[i][i] for i in range(0, len(self), 2))

    def __repr__(self) -> str:
        # Its 2-joint matrix would read as a fixed-size covariance: show what it is.
        return f"per_joint({', '.join(map(repr, self.variances))})"

    def expand(self, n_joints: int) -> tuple[tuple[float, ...], ...]:
        """The full `(k n, k n)` covariance for `n_joints` joints."""
        return _diagonal([v for v in self.variances for _ in range(n_joints)])


def per_joint(*variances: float) -> PerJoint:
    """A `PerJoint` covariance: e.g. `per_joint(q_theta, q_omega)` for Q, `per_joint(r)` for R."""
    return PerJoint(_diagonal([v for v in variances for _ in range(2)]))


#: The default noises per joint (immutable, so shared by every config): per angle and per velocity, per measured angle.
DEFAULT_Q = per_joint(1e-8, 1e-3)
DEFAULT_R = per_joint(4e-6)
DEFAULT_P0 = per_joint(1e-4, 1.0)


def _matrix(name: str, value: Any) -> tuple[tuple[float, ...], ...]:
    """Validate a covariance given as k variances (diagonal) or a k x k nested sequence, any k >= 1; return it full."""
    try:
        rows = [list(r) for r in value] if value and isinstance(value[0], Sequence) else None
        if rows is None:
            flat = [float(v) for v in value]
    except TypeError:
        raise ConfigError(f"EstimatorConfig.{name} must be a variance, variances or a square matrix, got {value!r}") from None
    if rows is None:
        if not flat:
            raise ConfigError(f"EstimatorConfig.{name} is empty")
        if not all(math.isfinite(v) and v > 0 for v in flat):
            raise ConfigError(f"EstimatorConfig.{name} variances must be finite and > 0, got {flat}")
        return _diagonal(flat)
    n = len(rows)
    if any(len(r) != n for r in rows):
        shape = f"{len(rows)}x{'/'.join(str(len(r)) for r in rows)}"
        raise ConfigError(f"EstimatorConfig.{name} must be a square {n}x{n} matrix, got {shape}")
    m = torch.tensor(rows, dtype=DTYPE)
    if not torch.isfinite(m).all():
        raise ConfigError(f"EstimatorConfig.{name} must be finite")
    if not torch.allclose(m, m.T, rtol=1e-12, atol=1e-15 * float(m.abs().max())):
        raise ConfigError(f"EstimatorConfig.{name} must be symmetric")
    if float(torch.linalg.eigvalsh(m).min()) <= 0:
        raise ConfigError(
            f"EstimatorConfig.{name} must be positive definite (smallest eigenvalue {float(torch.linalg.eigvalsh(m).min()):.3g})"
        )
    return tuple(tuple(float(v) for v in r) for r in rows)


def _per_joint_numbers(name: str, value: Any, ok: Any, what: str) -> float | tuple[float, ...]:
    """A number for every joint or a sequence of them, one per joint, each passing `ok` (`what` says how)."""
    one = isinstance(value, (int, float)) and not isinstance(value, bool)
    vals = [value] if one else list(value) if isinstance(value, Sequence) and not isinstance(value, str) else None
    good = vals is not None and len(vals) > 0
    good = good and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and ok(v) for v in vals or ())
    if not good:
        raise ConfigError(f"EstimatorConfig.{name} must be a number {what} or one per joint, got {value!r}")
    return float(value) if one else tuple(float(v) for v in vals or ())


def _covariance(name: str, value: Any, per: int) -> tuple[tuple[float, ...], ...]:
    """A validated covariance with `per` entries per joint: a `PerJoint` (kept), a scalar (one variance
    for every entry: a `PerJoint`) or per-entry variances / a full matrix (fixed size, a multiple of `per`)."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = per_joint(*[float(value)] * per)
    if isinstance(value, PerJoint):
        v = value.variances
        if len(v) != per:
            raise ConfigError(f"EstimatorConfig.{name} per joint needs {per} variance(s), got {len(v)}")
        if not all(math.isfinite(x) and x > 0 for x in v):
            raise ConfigError(f"EstimatorConfig.{name} variances must be finite and > 0, got {list(v)}")
        return value
    full = _matrix(name, value)
    if len(full) % per:
        raise ConfigError(f"EstimatorConfig.{name} has {len(full)} entries; a state has {per} per joint (angles, then velocities)")
    return full


@dataclass(frozen=True)
class EstimatorConfig:
    """Noises, sigma points and options of the UKF, EKF and jUKF (states `[theta_1..theta_n, omega_1..omega_n]`).

    Covariances are per entry, defaulting by size. Each is one of:

    * a `PerJoint` (`per_joint(...)`; the defaults are these): a variance per angle and per velocity
      (Q, P0) or per measured angle (R), repeated over however many joints the model has;
    * a scalar: the same variance for every entry, any size;
    * one variance per entry (a diagonal: 2n for Q and P0, n for R) or a full symmetric positive
      definite matrix (nested sequence), stored full: its size is fixed, and a filter built on a
      model with another number of joints refuses it (one-line `ConfigError`).

    The config is validated here (values, symmetry, definiteness, sizes agreeing among Q, R, P0);
    the sizes against the model's n when a filter is built (`tensor(name, n_dof)`).

    Attributes:
        Q: process noise covariance per step, 2n states (rad^2, rad^2/s^2), added after the prediction
            (default 1e-8 per angle, 1e-3 per velocity).
        R: measurement noise covariance, n angles, rad^2 (default: std 0.002 rad each).
        P0: initial covariance of the estimate, 2n states (default 1e-4 per angle, 1 per velocity).
        sigma_points: "merwe" (scaled, alpha/beta/kappa) or "julier" (kappa only).
        alpha: spread of Merwe's points around the mean, > 0.
        beta: Merwe's prior-knowledge term (2 is optimal for Gaussians).
        q_speed: speed-scaled process noise: each step, velocity i's variance in Q gains `q_speed_i * v_i^2` (v_i the
            estimate's velocity at the step's start, rad/s), per (rad/s)^2: one number for every joint or one per
            joint; 0 (default) adds nothing. The model's error grows with the speed (docs/estimation.md), so a
            constant Q is either too large at rest or too small in fast motion.
        disturbance_q: the disturbance state (`tnctl.estimation.disturbance`, UKF and EKF): the variance per step of
            the innovation of a velocity increment `d` per joint that the filter estimates beside the state, the
            model's error as a Gauss-Markov process, (rad/s)^2; one number or one per joint; 0 (default): no
            disturbance state, the filter's state is the mechanism's.
        disturbance_rho: that increment's correlation from one step to the next, in [0, 1), one number or one per
            joint (default 0.95: the error of a step is nearly that of the last).
        disturbance_q_speed: the disturbance's innovation variance gains `disturbance_q_speed_i * v_i^2` each step, as
            Q's velocity entries gain `q_speed`'s (the model's error changes fastest in fast motion), per (rad/s)^2;
            0 (default) adds nothing; it needs `disturbance_q` > 0.
        kappa: secondary scaling (Merwe) or Julier's kappa; n + kappa must be > 0 for the filter's
            state size n (checked here against the size the covariances fix, 4 for per-joint ones
            as for the double pendulum; and by the sigma points against the actual n when built).
        wrap_angles: wrap angle differences into [-pi, pi) and average angles on the circle.
        jacobian: EKF Jacobian: "analytic" (the model's own `step_jacobian`: the Tustin-Net's, written
            out), "autograd", "fd" (central differences, one batched call) or "auto" (analytic if the
            model has one, else autograd if it is differentiable, else fd).
        fd_step: relative step of the finite-difference Jacobian.
        differentiable: keep the autograd graph through the filter (for learning noises or sigma
            points); off, every step runs under `torch.no_grad` (the fast path).
        psi_Q: jUKF: random-walk variance per step of each adapted head parameter.
        psi_P0: jUKF: initial variance of each adapted head parameter.
        adapt: jUKF: which head parameters to adapt, comma-separated tokens of `ADAPT_FORMS`:
            "all" (default), "biases", "weights", "bias:elbow", "weight:0", "weight:shoulder:0-9"; on a rigid-body
            model which physical quantities (`tnctl.estimation.physical`): "all" (every one not 0), "mass:link2",
            "damping:shoulder", "com" (every body's), ...
        phys_Q: jUKF on a rigid-body model: random-walk variance per step of each adapted quantity's log-factor.
        phys_P0: jUKF on a rigid-body model: initial variance of each log-factor (0.04: a 20 % prior spread).
    """

    Q: Any = DEFAULT_Q
    R: Any = DEFAULT_R
    P0: Any = DEFAULT_P0
    sigma_points: str = "merwe"
    alpha: float = 1.0
    beta: float = 2.0
    kappa: float = 0.0
    q_speed: Any = 0.0
    disturbance_q: Any = 0.0
    disturbance_rho: Any = 0.95
    disturbance_q_speed: Any = 0.0
    wrap_angles: bool = True
    jacobian: str = "auto"
    fd_step: float = 1e-6
    differentiable: bool = False
    psi_Q: float = 1e-10
    psi_P0: float = 1e-6
    adapt: str = "all"
    phys_Q: float = 1e-7
    phys_P0: float = 0.04

    def __post_init__(self) -> None:
        for name, per in (("Q", STATE_PER_JOINT), ("R", MEAS_PER_JOINT), ("P0", STATE_PER_JOINT)):
            object.__setattr__(self, name, _covariance(name, getattr(self, name), per))
        # The joints the fixed-size covariances imply must agree (a model cannot have two numbers of joints).
        blocks = (("Q", STATE_PER_JOINT), ("R", MEAS_PER_JOINT), ("P0", STATE_PER_JOINT))
        fixed = {name: len(getattr(self, name)) // per for name, per in blocks if not self.repeats(name)}
        if len(set(fixed.values())) > 1:
            sizes = ", ".join(f"{name} for {j} joint(s)" for name, j in fixed.items())
            raise ConfigError(f"EstimatorConfig.{next(iter(fixed))}: the covariances disagree on the number of joints: {sizes}")
        if self.sigma_points not in SIGMA_POINTS:
            raise ConfigError(f"EstimatorConfig.sigma_points {self.sigma_points!r} is unknown; valid: {', '.join(SIGMA_POINTS)}")
        for name in ("alpha", "beta", "kappa", "fd_step", "psi_Q", "psi_P0", "phys_Q", "phys_P0"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"EstimatorConfig.{name} must be a finite number, got {v!r}")
        if not self.alpha > 0:
            raise ConfigError(f"EstimatorConfig.alpha must be > 0, got {self.alpha}")
        n = STATE_PER_JOINT * next(iter(fixed.values()), 2)
        if not n + self.kappa > 0:
            raise ConfigError(f"EstimatorConfig.kappa must satisfy n + kappa > 0 (n = {n}), got {self.kappa}")
        for name, ok, what in (
            ("q_speed", lambda v: v >= 0, ">= 0"),
            ("disturbance_q", lambda v: v >= 0, ">= 0"),
            ("disturbance_q_speed", lambda v: v >= 0, ">= 0"),
            ("disturbance_rho", lambda v: 0 <= v < 1, "in [0, 1)"),
        ):
            object.__setattr__(self, name, _per_joint_numbers(name, getattr(self, name), ok, what))
        positive = lambda v: any(x > 0 for x in (v if isinstance(v, tuple) else (v,)))  # noqa: E731
        if positive(self.disturbance_q_speed) and not positive(self.disturbance_q):
            raise ConfigError("EstimatorConfig.disturbance_q_speed needs a disturbance state: set disturbance_q > 0 too")
        if self.jacobian not in JACOBIANS:
            raise ConfigError(f"EstimatorConfig.jacobian {self.jacobian!r} is unknown; valid: {', '.join(JACOBIANS)}")
        if not self.fd_step > 0:
            raise ConfigError(f"EstimatorConfig.fd_step must be > 0, got {self.fd_step}")
        if not self.psi_Q >= 0:
            raise ConfigError(f"EstimatorConfig.psi_Q must be >= 0, got {self.psi_Q}")
        if not self.psi_P0 > 0:
            raise ConfigError(f"EstimatorConfig.psi_P0 must be > 0, got {self.psi_P0}")
        if not self.phys_Q >= 0:
            raise ConfigError(f"EstimatorConfig.phys_Q must be >= 0, got {self.phys_Q}")
        if not self.phys_P0 > 0:
            raise ConfigError(f"EstimatorConfig.phys_P0 must be > 0, got {self.phys_P0}")
        tokens = [t.strip() for t in str(self.adapt).split(",")]
        bad = [t for t in tokens if not _ADAPT_TOKEN.match(t)]
        if bad or not tokens:
            what = ", ".join(map(repr, bad)) or repr(self.adapt)
            physical = _PHYSICAL.replace("|", ", ")
            raise ConfigError(
                f"EstimatorConfig.adapt: cannot parse {what}; valid forms: {', '.join(ADAPT_FORMS)}; "
                f"on a rigid-body model {physical}, each alone or as KIND:NAME"
            )

    def per_joint_tensor(self, name: str, n_dof: int) -> torch.Tensor:
        """`q_speed`, `disturbance_q`, `disturbance_rho` or `disturbance_q_speed` per joint `(n,)` for a model with `n_dof` joints."""
        v = getattr(self, name)
        if isinstance(v, tuple) and len(v) != n_dof:
            raise ConfigError(f"EstimatorConfig.{name} has {len(v)} entries; the model has {n_dof} joints")
        return torch.tensor(v if isinstance(v, tuple) else [v] * n_dof, dtype=DTYPE)

    def speed_tensor(self, n_dof: int) -> torch.Tensor | None:
        """`q_speed` per joint `(n,)` for a model with `n_dof` joints, or None where it adds nothing (all 0)."""
        c = self.per_joint_tensor("q_speed", n_dof)
        return None if not bool((c > 0).any()) else c

    def disturbance_tensors(self, n_dof: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None] | None:
        """`(disturbance_q, disturbance_rho, disturbance_q_speed)` per joint, `(n,)` each (the last None where it adds
        nothing), or None where there is no disturbance state (q all 0)."""
        q = self.per_joint_tensor("disturbance_q", n_dof)
        if not bool((q > 0).any()):
            return None
        c = self.per_joint_tensor("disturbance_q_speed", n_dof)
        return q, self.per_joint_tensor("disturbance_rho", n_dof), (c if bool((c > 0).any()) else None)

    def repeats(self, name: str) -> bool:
        """Whether `Q`, `R` or `P0` repeats over the joints (a `PerJoint`) rather than having a fixed size."""
        return isinstance(getattr(self, name), PerJoint)

    def tensor(self, name: str, n_dof: int | None = None) -> torch.Tensor:
        """`Q`, `R` or `P0` as a float64 tensor for a model with `n_dof` joints: `(2n, 2n)` (Q, P0) or `(n, n)` (R).

        Without `n_dof`, as stored (a `PerJoint` as its 2-joint matrix).

        Raises:
            ConfigError: a fixed-size covariance of another size than the model's (one line).
        """
        value = getattr(self, name)
        if n_dof is None:
            return torch.tensor(value, dtype=DTYPE)
        if isinstance(value, PerJoint):
            return torch.tensor(value.expand(n_dof), dtype=DTYPE)
        size = (MEAS_PER_JOINT if name == "R" else STATE_PER_JOINT) * n_dof
        if len(value) != size:
            what = f"it measures {size} angles" if name == "R" else f"the state has {size}"
            raise ConfigError(f"EstimatorConfig.{name} has {len(value)} entries; the model has {n_dof} joints, so {what}")
        return torch.tensor(value, dtype=DTYPE)


@runtime_checkable
class Estimator(Protocol):
    """A recursive state estimator on a batched model (`step(x[B,2n], u[B,m]) -> x[B,2n]`, n joints, m actuators).

    Its users (the controllers, `tnctl.estimation.replay`) call `reset` and `step` and read the rest;
    the attributes are read-only here since only the estimator itself assigns them.
    """

    @property
    def n(self) -> int:
        """Estimated state size (2n, or 2n + the number of adapted head parameters for the jUKF)."""
        ...

    @property
    def x(self) -> torch.Tensor:
        """`(n,)` posterior mean, float64."""
        ...

    @property
    def P(self) -> torch.Tensor:
        """`(n, n)` posterior covariance."""
        ...

    @property
    def skipped(self) -> int:
        """Measurements rejected (non-finite) so far."""
        ...

    def reset(self, x0: torch.Tensor, P0: torch.Tensor | None = None) -> None:
        """Restart from mean `x0` (`(2n_dof,)`, or `(n,)`) and covariance `P0` (`(n, n)`; default from the config)."""
        ...

    def step(self, u_prev: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Predict with the torque `u_prev` `(m,)` applied over the last period, update with angles `y` `(n_dof,)`;
        return the mechanism's state `(2 n_dof,)` (the whole estimate, psi included for the jUKF, is `x`)."""
        ...

    @property
    def state(self) -> torch.Tensor:
        """The mechanism's state, the first 2 n_dof entries of `x`."""
        ...


@runtime_checkable
class JointEstimator(Estimator, Protocol):
    """An estimator of the state and of a Tustin-Net's head parameters together (the jUKF).

    Adaptive control reads `psi` every step and copies it into the MPC's model
    (`tnctl.control.hooks.PsiToModel`).
    """

    @property
    def psi(self) -> torch.Tensor:
        """The estimated head parameters as a full psi vector `(n_dof (hidden + 1),)`, as `TustinNet.head_parameters`."""
        ...


def position_update(
    x: torch.Tensor, P: torch.Tensor, y: torch.Tensor, R: torch.Tensor, wrap: bool, angular: tuple[bool, ...] | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """The Kalman update for a measurement of the first `m` entries of the state (`H = [I 0]`): the one update of
    every filter here (the UKF, EKF and jUKF one estimate at a time; `tune-estimator`'s batched filter and the RTS
    smoother's forward pass a batch of them).

    For this linear measurement the unscented transform is exact (S = H P H' + R, Pxz = P H'). The covariance
    uses Joseph's form, which stays positive semidefinite under round-off, evaluated in O(n^2 m) using H's
    structure.

    Args:
        x: `(..., n)` prior means (one, or a batch).
        P: `(..., n, n)` prior covariances.
        y: `(..., m)` measured angles.
        R: `(m, m)` measurement noise covariance.
        wrap: wrap the innovation into [-pi, pi) ...
        angular: ... where the measured position is an angle (None: every one); a slide's is not wrapped.
    Returns:
        posterior `(..., n)`, `(..., n, n)`.
    """
    m = y.shape[-1]
    HP = P[..., :m, :]  # (..., m, n) = H P
    S = HP[..., :m] + R
    S = 0.5 * (S + S.mT)
    L = cholesky_robust(S)
    KT = torch.cholesky_solve(HP, L)  # (..., m, n) = K'  (K = P H' S^-1)
    innov = y - x[..., :m]
    if wrap:
        innov = wrap_positions(innov, angular)
    # Joseph: P - K H P - (K H P)' + K S K' = P + sym(K (S K' - 2 H P)), one rank-2m product, symmetric by construction.
    K = KT.mT
    D = S @ KT - 2.0 * HP
    if x.dim() == 1:  # one estimate, the control loop's: the fewest operations (addmm fuses the product and the sum)
        return x + innov @ KT, torch.addmm(P, torch.cat([K, D.mT], 1), torch.cat([D, KT], 0), alpha=0.5)
    x = x + (innov.unsqueeze(-2) @ KT).squeeze(-2)
    return x, P + 0.5 * (torch.cat([K, D.mT], -1) @ torch.cat([D, KT], -2))


def speed_noise(c: torch.Tensor | None, x: torch.Tensor, n_dof: int, size: int, c_dist: torch.Tensor | None = None) -> torch.Tensor:
    """The speed-scaled process noise `(..., size, size)`: `c_i v_i^2` on velocity i's diagonal entry (entry n + i,
    `EstimatorConfig.q_speed`) and `c_dist_i v_i^2` on disturbance i's (entry 2n + i, `disturbance_q_speed`), zero
    elsewhere; `c`, `c_dist` `(n,)` or None, `x` `(..., >= 2n)` the estimates the step starts from."""
    v = x[..., n_dof : 2 * n_dof]
    lead = x.shape[:-1]
    zero = x.new_zeros(*lead, n_dof)
    parts = [zero, zero if c is None else c * v * v]
    if c_dist is not None:
        parts.append(c_dist * v * v)
    used = n_dof * len(parts)
    diag = torch.cat([*parts, x.new_zeros(*lead, size - used)], -1)
    return torch.diag_embed(diag)


def cholesky_robust(A: torch.Tensor, rel_floor: float = 1e-13) -> torch.Tensor:
    """A square root `L` with `L L' = A` that never fails on "not positive definite".

    Cholesky first; if it fails, the symmetric part's eigenvalues are clipped to
    `rel_floor * max|eigenvalue|` (or the smallest normal float) and Cholesky is retried; if that
    still fails, the eigen square root made triangular by a QR. The result is always lower triangular.

    Args:
        A: `(..., k, k)` symmetric (nearly) positive semidefinite.
    """
    L, info = torch.linalg.cholesky_ex(A)
    if not bool(info.any()):
        return L
    S = 0.5 * (A + A.mT)
    S = torch.where(torch.isfinite(S), S, torch.zeros_like(S))
    evals, evecs = torch.linalg.eigh(S)
    floor = (rel_floor * evals.abs().amax(dim=-1, keepdim=True)).clamp_min(torch.finfo(A.dtype).tiny ** 0.5)
    evals = torch.maximum(evals, floor)
    root = evecs * evals.sqrt().unsqueeze(-2)
    fixed = root @ root.mT
    L, info = torch.linalg.cholesky_ex(0.5 * (fixed + fixed.mT))
    if not bool(info.any()):
        return L
    # root root' = A; with root' = Q R, R' is a lower-triangular root (callers rely on triangularity).
    return torch.linalg.qr(root.mT).R.mT


class FilterBase:
    """The step loop shared by the UKF, EKF and jUKF: conversion, NaN rejection, update, roll-back.

    Subclasses call `_set_sizes` (or `_init_state_filter`), set `n`, `Q` (`(n, n)`), `R`, `_P0` and
    implement `predict(x, P, u) -> (x, P)` (pure: the prediction alone, no state change).

    Attributes:
        n_dof: the model's joints n (measured angles).
        n_u: its actuators m (torque entries).
        n_state: the mechanism's state size 2n (the first entries of `x`).
    """

    kind = "filter"
    n: int
    n_dof: int
    n_u: int
    n_state: int
    Q: torch.Tensor
    R: torch.Tensor
    _P0: torch.Tensor
    _q_speed: torch.Tensor | None = None

    def __init__(self, config: EstimatorConfig) -> None:
        self.config = config
        self.wrap = config.wrap_angles
        self.differentiable = config.differentiable
        self.skipped = 0
        self.recovered = 0

    def _set_sizes(self, n_dof: int, n_u: int, n: int) -> None:
        """Every size `step` checks against, fixed once here so the step itself reads plain attributes."""
        self.n_dof, self.n_u, self.n_state, self.n = n_dof, n_u, STATE_PER_JOINT * n_dof, n
        self._u_shape, self._y_shape = (n_u,), (n_dof,)
        self._whole = n == self.n_state  # the plain filters return `x` itself: no slice op per step

    def _set_angular(self, model: Any) -> None:
        """Which measured positions wrap (`position_mask`): `angular` per joint, `_wrap_mask` None when all do."""
        self.angular = position_mask(model)
        self._wrap_mask = None if all(self.angular) else self.angular

    def _init_state_filter(self, dynamics: Any, Q: torch.Tensor | None, R: torch.Tensor | None) -> None:
        """The state filters' common set-up: checked float64 model, sizes, noises (config or given), start."""
        n_dof, n_u = check_dynamics(self.kind, dynamics)
        self.dynamics = float64_model(dynamics)
        self._set_sizes(n_dof, n_u, STATE_PER_JOINT * n_dof)
        self._set_angular(dynamics)
        self.Q = self.config.tensor("Q", n_dof) if Q is None else Q
        self.R = self.config.tensor("R", n_dof) if R is None else R
        for name, given, size in (("Q", self.Q, self.n), ("R", self.R, n_dof)):
            if tuple(given.shape) != (size, size):
                raise ConfigError(f"{self.kind}: {name} must be {size}x{size} for the model's {n_dof} joints, got {tuple(given.shape)}")
        self._P0 = self.config.tensor("P0", n_dof)
        self._q_speed = self.config.speed_tensor(n_dof)
        dist = self.config.disturbance_tensors(n_dof)
        if dist is not None:  # z = [x, d]: tnctl.estimation.disturbance
            q, rho, c_dist = dist
            if c_dist is not None:
                self._q_speed = torch.cat([torch.zeros(n_dof, dtype=DTYPE) if self._q_speed is None else self._q_speed, c_dist])
            self.dynamics = DisturbedModel(self.dynamics, rho)
            self._set_sizes(n_dof, n_u, (STATE_PER_JOINT + 1) * n_dof)
            self.Q = torch.block_diag(self.Q, torch.diag(q))
            self._P0 = torch.block_diag(self._P0, torch.diag(stationary_variance(q, rho)))
        self.x = torch.zeros(self.n, dtype=DTYPE)
        self.P = self._P0.clone()

    def process_noise(self, x: torch.Tensor) -> torch.Tensor:
        """The process noise of the step from the posterior `x` `(n,)`: `Q`, plus the speed-scaled parts where they are set
        (`q_speed` on the velocities, `disturbance_q_speed` on the disturbance: `_q_speed` holds both, in the state's order)."""
        if self._q_speed is None:
            return self.Q
        n = self.n_dof
        v = x[n : 2 * n]
        k = self._q_speed.shape[0]  # n, or 2n with a disturbance's speed-scaled part (entries 2n..3n)
        Q = self.Q.clone()  # a few operations on the control step: no (n, n) diagonal is built
        vr = v.repeat(k // n)
        Q.diagonal()[n : n + k] += self._q_speed * vr * vr  # (c v) v, as it always was: the same bits
        return Q

    def _grad_mode(self) -> contextlib.AbstractContextManager:
        return contextlib.nullcontext() if self.differentiable else torch.no_grad()

    def _full_x0(self, x0: torch.Tensor) -> torch.Tensor:
        """A start of the mechanism's state `(2n,)` completed with the further entries' own (the disturbance: 0)."""
        if self.n > self.n_state and x0.shape == (self.n_state,):
            return torch.cat([x0, x0.new_zeros(self.n - self.n_state)])
        return x0

    def _full_P0(self, P0: torch.Tensor) -> torch.Tensor:
        """A covariance of the mechanism's state `(2n, 2n)` completed with the config's for the further entries."""
        k = self.n_state
        if self.n > k and P0.shape == (k, k):
            return torch.block_diag(P0, self._P0[k:, k:])
        return P0

    def reset(self, x0: torch.Tensor, P0: torch.Tensor | None = None) -> None:
        x0 = torch.as_tensor(x0, dtype=DTYPE)
        x0 = self._full_x0(x0.reshape(-1))
        if x0.shape != (self.n,) or not bool(torch.isfinite(x0).all()):
            raise ConfigError(f"{self.kind}: initial estimate must be {self.n} finite numbers, got shape {tuple(x0.shape)}")
        P0 = self._P0 if P0 is None else self._full_P0(torch.as_tensor(P0, dtype=DTYPE))
        if P0.shape != (self.n, self.n):
            raise ConfigError(f"{self.kind}: initial covariance must be {self.n}x{self.n}, got {tuple(P0.shape)}")
        self.x, self.P = x0.clone(), 0.5 * (P0 + P0.mT)
        self.skipped = 0
        self.recovered = 0

    @property
    def state(self) -> torch.Tensor:
        return self.x[: self.n_state]

    def predict(self, x: torch.Tensor, P: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The prior `(n,), (n, n)` one period after the posterior `x`, `P` under torque `u` `(m,)` (no state change)."""
        raise NotImplementedError

    def step(self, u_prev: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        u = torch.as_tensor(u_prev, dtype=DTYPE).reshape(-1)
        y = torch.as_tensor(y, dtype=DTYPE).reshape(-1)
        if u.shape != self._u_shape or y.shape != self._y_shape:
            raise ValueError(
                f"{self.kind}.step needs a torque {self._u_shape} and angles {self._y_shape}, got {tuple(u.shape)} and {tuple(y.shape)}"
            )
        with self._grad_mode():
            x, P = self.predict(self.x, self.P, u)
            if bool(torch.isfinite(y).all()):
                x, P = position_update(x, P, y, self.R, self.wrap, self._wrap_mask)
            else:
                self.skipped += 1
                # A constant message: Python then shows it once per call site, the count is in `skipped`.
                warnings.warn(f"{self.kind}: non-finite measurement rejected; prediction kept", MeasurementRejected, stacklevel=2)
            if not bool(torch.isfinite(x.sum() + P.diagonal().sum())):
                self.recovered += 1
                warnings.warn(f"{self.kind}: non-finite estimate; rolled back to the previous one", RuntimeWarning, stacklevel=2)
                x, P = self.x, self.P + self.Q
            self.x, self.P = x, P
        return self.x if self._whole else self.x[: self.n_state]


def float64_model(dynamics: Any) -> Any:
    """`dynamics` itself, or a float64 copy of it if it is a torch module with other parameter dtypes."""
    if isinstance(dynamics, torch.nn.Module) and any(p.dtype != DTYPE for p in dynamics.parameters()):
        return copy.deepcopy(dynamics).to(DTYPE)
    return dynamics


def check_dynamics(kind: str, dynamics: Any) -> tuple[int, int]:
    """The model's joints n and actuators m; one clear line if it lacks the batched step interface or its sizes.

    Raises:
        ConfigError: no `step`, no integer `n_dof >= 1`, or not `1 <= n_u <= n_dof`.
    """
    name = type(dynamics).__name__
    if not callable(getattr(dynamics, "step", None)):
        raise ConfigError(f"{kind}: the model {name} has no batched step(x[B,2n], u[B,m])")
    try:
        n_dof = operator.index(dynamics.n_dof)
        n_u = operator.index(input_dim(dynamics))
    except (AttributeError, TypeError):
        raise ConfigError(f"{kind}: the model {name} needs integer n_dof (joints) and n_u (actuators; default n_dof)") from None
    if n_dof < 1 or not 1 <= n_u <= n_dof:
        raise ConfigError(f"{kind}: the model {name} has {n_dof} joints and {n_u} actuators; it needs n_dof >= 1 and 1 <= n_u <= n_dof")
    return n_dof, n_u
