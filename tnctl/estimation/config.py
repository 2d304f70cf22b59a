"""The estimators' options: `EstimatorConfig` (noises, sigma points, the jUKF's adaptation, the disturbance state),
validated once, with covariances "per entry, defaulting by size" (`per_joint`).
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import torch

from tnctl.sim.errors import ConfigError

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
