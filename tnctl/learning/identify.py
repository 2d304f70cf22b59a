"""Identify a mechanism's rigid-body parameters from a dataset: least squares on the joint-torque regressor.

What the user must know is the kinematics (the MJCF's tree, joint axes and positions, which joint each
motor drives); masses, centres of mass, inertias, damping, armature and friction loss come from the
data (docs/learning.md, "Structured models"). The steps:

1. Positions, velocities and accelerations of every training sample from the measured positions by
   Savitzky-Golay differentiation (`window` samples, polynomial `order`; hinges unwrapped first).
2. The torque each acceleration estimate saw: the estimate is a weighted average of the true
   acceleration over the window (the filter's Peano kernel), and the torque, piecewise constant over
   each period, is averaged with the same weights (`torque_weights`). Without this the torque and
   the acceleration disagree by far more than the noise (measured on the acrobot at 0.002 rad, a 31-sample
   window: the equation error at the true parameters drops from 36 % of the torque to 12 %).
3. Samples whose window holds a speed above `max_speed` are left out: over a fast window the
   polynomial fit and the dynamics' nonlinearity no longer commute.
4. The equations `Y(q, v, a) phi = S u` of every sample, each joint's rows weighted by the inverse of
   its torque's scale, summed into the normal equations (never held whole).
5. Which directions of `phi` the dynamics depend on at all (the regressor at random states: e.g. the
   mass of a link hinged to the world never enters) and which of those the data excite. A direction the
   dynamics depend on that the data do not excite is refused, naming its parameters.
6. The least-squares solution with the directions no data can identify taken from the prior (the
   file's values: they change no prediction). If it is not physically consistent (a body whose
   pseudo-inertia is not positive definite: a negative mass, an inertia that breaks the triangle
   inequality) it is fitted again over consistent parameters only (log-Cholesky pseudo-inertias,
   squared joint parameters) by L-BFGS on the same normal equations; if that fit explains the data
   clearly worse, the data contradict a rigid body and the parameter is named in a one-line error.

Kept as one module: the steps above run in sequence on one set of samples; physical consistency is
`tnctl.learning.consistency`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np
from scipy.ndimage import maximum_filter1d

from tnctl.learning.consistency import consistent_fit, inconsistency, nearest_consistent, repair_dead
from tnctl.learning.data import EPISODE_KINDS, Dataset
from tnctl.models.rigid import RigidModel
from tnctl.models.rigid_terms import INERTIAL_FIELDS, JOINT_FIELDS, NUMPY, Terms, Tree
from tnctl.sim.errors import ConfigError

#: Samples per regressor chunk: bounds the memory of the normal equations' pass.
CHUNK = 20000


@dataclass(frozen=True)
class IdentifyConfig:
    """How `identify` reads the data.

    Attributes:
        window: Savitzky-Golay window, samples (odd, >= order + 2); None: from the dataset's measurement noise
            (`default_window`).
        order: the window's polynomial order (2..6).
        max_speed: samples whose window holds a joint speed above this (rad/s, or m/s on a slide) are left out.
        kinds: the episode kinds used (None: all).
        excitation_floor: a direction the dynamics depend on counts as not excited by the data when its
            excitation relative to random motion is below this.
        consistency_slack: the consistent fit may explain the data this much worse (relative increase of the
            weighted squared equation error) than the unconstrained one before the data are said to contradict
            a rigid body.
    """

    window: int | None = None
    order: int = 3
    max_speed: float = 10.0
    kinds: tuple[str, ...] | None = None
    excitation_floor: float = 1e-6
    consistency_slack: float = 0.05

    def __post_init__(self) -> None:
        if not isinstance(self.order, int) or not 2 <= self.order <= 6:
            raise ConfigError(f"IdentifyConfig.order must be an integer in 2..6, got {self.order!r}")
        if self.window is not None and (not isinstance(self.window, int) or self.window % 2 == 0 or self.window < self.order + 2):
            raise ConfigError(f"IdentifyConfig.window must be an odd integer >= order + 2 = {self.order + 2}, got {self.window!r}")
        if not (math.isfinite(self.max_speed) and self.max_speed > 0):
            raise ConfigError(f"IdentifyConfig.max_speed must be > 0, got {self.max_speed}")
        if self.kinds is not None:
            bad = [k for k in self.kinds if k not in EPISODE_KINDS]
            if bad or not self.kinds:
                raise ConfigError(f"IdentifyConfig.kinds: unknown kind {bad[0] if bad else ''!r}; valid: {', '.join(EPISODE_KINDS)}")
            object.__setattr__(self, "kinds", tuple(self.kinds))
        if not 0 < self.excitation_floor < 1:
            raise ConfigError(f"IdentifyConfig.excitation_floor must be in (0, 1), got {self.excitation_floor}")
        if not self.consistency_slack >= 0:
            raise ConfigError(f"IdentifyConfig.consistency_slack must be >= 0, got {self.consistency_slack}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["kinds"] = None if self.kinds is None else list(self.kinds)
        return d


def default_window(meas_noise: float) -> int:
    """The Savitzky-Golay window for positions measured with noise std `meas_noise`: 21 samples at the paper's 0.002 rad,
    9 at an encoder's 1e-4 (measured on the acrobot: a longer window averages the noise, a shorter one follows fast motion;
    docs/learning.md), scaled between as `(noise / 0.002)^0.3` and kept odd in 7..41."""
    w = 21.0 * (max(meas_noise, 1e-9) / 0.002) ** 0.3
    return int(min(41, max(7, 2 * round((w - 1) / 2) + 1)))


def resolved(cfg: IdentifyConfig, ds: Dataset) -> IdentifyConfig:
    """`cfg` with its window set (from the dataset's noise when None)."""
    if cfg.window is not None:
        return cfg
    noise = ds.meta.get("meas_noise")
    w = default_window(float(noise) if isinstance(noise, int | float) else 0.002)
    return replace(cfg, window=max(w, cfg.order + 2 + (cfg.order + 1) % 2))


def parameter_names(tree: Tree, joint_names: tuple[str, ...]) -> list[str]:
    """`body/NAME/mass`, `body/NAME/hx`, ..., `joint/NAME/damping`, ...: one per entry of `phi`."""
    out = [f"body/{b}/{f}" for b in tree.body_names for f in INERTIAL_FIELDS]
    return out + [f"joint/{j}/{f}" for j in joint_names for f in JOINT_FIELDS]


def torque_weights(window: int, order: int, dt: float) -> np.ndarray:
    """The weight of each period's torque in the Savitzky-Golay acceleration estimate at a window's centre.

    The estimate `sum_k c_k q(t_k)` of a smooth `q` is `int K(s) qdd(s) ds` with the Peano kernel
    `K(s) = sum_k c_k (t_k - s)_+` (the estimator is exact on lines); the torque over period `j`
    (`[t_j, t_j + dt)`, `j = -h .. h - 1`) enters with `int_j K`. Sums to 1.
    """
    from scipy.signal import savgol_coeffs  # scipy.signal's import is 0.6-1.6 s: only where a model is identified

    h = window // 2
    c = savgol_coeffs(window, order, deriv=2, delta=dt, use="dot")
    return np.array([sum(c[k + h] * dt * dt * (k - j - 0.5) for k in range(j + 1, h + 1)) for j in range(-h, h)])


@dataclass
class Samples:
    """Regression samples of one split: positions, velocities, accelerations `(N, n)` and weighted torques `(N, m)`."""

    q: np.ndarray
    v: np.ndarray
    a: np.ndarray
    u: np.ndarray
    dropped_fast: int

    def __len__(self) -> int:
        return len(self.q)


def samples(ds: Dataset, tree: Tree, cfg: IdentifyConfig, which: str) -> Samples:
    """The regression samples of a split (`train` or `validation`)."""
    cfg = resolved(cfg, ds)
    assert cfg.window is not None
    pos, tor = ds.split(which)
    episodes = (
        np.arange(ds.n_episodes) if cfg.kinds is None else np.flatnonzero(np.isin(ds.kind, [EPISODE_KINDS.index(k) for k in cfg.kinds]))
    )
    y = ds.measurement[episodes, pos].astype(float)
    u = ds.torque[episodes, tor].astype(float)
    steps = u.shape[1]
    w, h = cfg.window, cfg.window // 2
    if steps < w + 1:
        raise ConfigError(f"the {which} split has {steps} steps per episode; identification needs at least {w + 1} (its window)")
    from scipy.signal import savgol_filter  # imported where used, as in `torque_weights`

    hinge = np.array(tree.hinge, dtype=bool)
    y[..., hinge] = np.unwrap(y[..., hinge], axis=1)
    q = savgol_filter(y, w, cfg.order, axis=1)
    v = savgol_filter(y, w, cfg.order, deriv=1, delta=ds.dt, axis=1)
    a = savgol_filter(y, w, cfg.order, deriv=2, delta=ds.dt, axis=1)
    weights = torque_weights(w, cfg.order, ds.dt)
    ut = np.zeros((u.shape[0], steps + 1, u.shape[2]))
    for j in range(-h, h):  # ut[:, i] = sum_j weights[j] u[:, i + j], for every i whose window is inside the data
        lo, hi = max(0, -j), min(steps + 1, steps - j)
        ut[:, lo:hi] += weights[j + h] * u[:, lo + j : hi + j]
    centre = slice(h, steps + 1 - h)  # windows wholly inside the episode
    fast = maximum_filter1d(np.abs(v).max(-1), w, axis=1)[:, centre] > cfg.max_speed
    keep = ~fast.reshape(-1)
    n, m = tree.n, tree.m
    return Samples(
        q=q[:, centre].reshape(-1, n)[keep], v=v[:, centre].reshape(-1, n)[keep], a=a[:, centre].reshape(-1, n)[keep],
        u=ut[:, centre].reshape(-1, m)[keep], dropped_fast=int(fast.sum()),
    )  # fmt: skip


@dataclass
class Normal:
    """Per-joint normal equations of `Y phi = tau`: `A (n, p, p)`, `b (n, p)`, `c (n,)` sums over `N` samples."""

    A: np.ndarray
    b: np.ndarray
    c: np.ndarray
    N: int

    def weighted(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """`(A, b, c)` with joint j's equations weighted by `w[j]`."""
        return np.einsum("j,jpq->pq", w, self.A), np.einsum("j,jp->p", w, self.b), float(w @ self.c)


def normal_equations(terms: Terms, s: Samples, progress: Callable[[int], None] | None = None) -> Normal:
    """Sum the per-joint normal equations of the samples' regressor rows, chunk by chunk."""
    n, p = terms.n, terms.tree.n_params
    A, b, c = np.zeros((n, p, p)), np.zeros((n, p)), np.zeros(n)
    for i in range(0, len(s), CHUNK):
        sl = slice(i, i + CHUNK)
        Y = terms.regressor(s.q[sl], s.v[sl], s.a[sl])  # (B, n, p)
        tau = s.u[sl] @ terms.select - _spring(terms, s.q[sl])  # (B, n)
        A += np.einsum("bjp,bjq->jpq", Y, Y)
        b += np.einsum("bjp,bj->jp", Y, tau)
        c += np.einsum("bj,bj->j", tau, tau)
        if progress is not None:
            progress(min(CHUNK, len(s) - i))
    return Normal(A, b, c, len(s))


def _spring(terms: Terms, q: np.ndarray) -> np.ndarray:
    return terms.stiffness * (q - terms.spring_ref) if terms.has_spring else np.zeros_like(q)


# -- the identification ---------------------------------------------------------------------------------
@dataclass
class Identified:
    """The result: `phi` and what was learned about it.

    Attributes:
        phi: `(10 nb + 3 n,)` parameters.
        report: JSON-able: samples used and dropped, the equation error on both splits, per parameter its value and
            whether the data identify it ("alone", only in "combined" with others, or "no": it enters no equation),
            and whether the consistent fit was needed.
    """

    phi: np.ndarray
    report: dict


def identify(
    ds: Dataset, tree: Tree, prior: np.ndarray, joint_names: tuple[str, ...], cfg: IdentifyConfig | None = None,
    progress: Callable[[int], None] | None = None, train: Samples | None = None,
) -> Identified:  # fmt: skip
    """Identify `phi` from the dataset's training split; the validation split scores it.

    Args:
        ds: the dataset (measured positions and applied torques only are read).
        tree: the mechanism's kinematics.
        prior: `(p,)` parameters for the directions no data identify (the file's values: they change no prediction).
        joint_names: the mechanism's joints (for the parameters' names).
        cfg: options.
        progress: called with the number of samples processed.
        train: the training split's samples (`samples(ds, tree, cfg, "train")`) if already made.
    Raises:
        ConfigError: a dataset that leaves a parameter unidentified, or data a rigid body cannot explain.
    """
    cfg = resolved(cfg or IdentifyConfig(), ds)
    if (ds.n_dof, ds.n_u) != (tree.n, tree.m):
        raise ConfigError(f"the dataset has {ds.n_dof} joints and {ds.n_u} actuators, the mechanism {tree.n} and {tree.m}")
    terms = Terms(tree, NUMPY)
    names = parameter_names(tree, joint_names)
    p = tree.n_params
    train = train if train is not None else samples(ds, tree, cfg, "train")
    if len(train) < 10 * p:
        raise ConfigError(
            f"only {len(train)} training samples are slow enough to identify {p} parameters (max_speed {cfg.max_speed}); "
            "collect more or slower data"
        )
    normal = normal_equations(terms, train, progress)
    # Each joint's equations weighted by the inverse of their noise: first by the size of their terms under the prior
    # (the torques of N m and N apart; an unactuated joint's terms cancel, so not their sum), then by the residuals.
    scale = np.maximum(np.einsum("p,jpp->j", prior**2, normal.A) / normal.N, 1e-12)
    scale = _residual_scale(normal, scale, prior, 1.0 / scale)
    A, b, c = normal.weighted(1.0 / scale)
    # Directions the dynamics depend on at all: the regressor at random motion (positions inside the ranges).
    reference = _random_excitation(terms, train, 1.0 / scale)
    col = np.sqrt(np.maximum(np.diag(reference), 0.0))
    live = col > 1e-9 * col.max()
    D = np.where(live, 1.0 / np.where(live, col, 1.0), 0.0)  # column scaling: every live parameter O(1)
    ref_s = D[:, None] * reference * D[None, :]
    w, V = np.linalg.eigh(ref_s)
    structural = V[:, w > 1e-10 * w.max()]  # (p, r): the directions that change some torque
    data_s = D[:, None] * A * D[None, :] / normal.N
    ratio, directions = _generalized(structural.T @ data_s @ structural, structural.T @ ref_s @ structural)
    weak = ratio < cfg.excitation_floor
    if np.any(weak):
        worst = structural @ directions[:, int(np.argmin(ratio))]
        top = [names[i] for i in np.argsort(-np.abs(worst))[:2] if abs(worst[i]) > 0.2]
        what = ", ".join(top) or names[int(np.argmax(np.abs(worst)))]
        raise ConfigError(
            f"the dataset does not identify {what}: the dynamics depend on {'them' if ', ' in what else 'it'}, but the training "
            f"episodes barely excite {'them' if ', ' in what else 'it'} "
            f"({max(float(ratio.min()), 0.0):.2g} of random motion's excitation); collect episodes that move these joints"
        )
    # Least squares in the identified directions, the rest from the prior; a joint parameter (damping, armature,
    # friction) that comes out negative is held at zero and the rest solved again (non-negative least squares).
    P = structural  # (p, r) in scaled coordinates
    prior_s = np.where(live, prior / np.where(D > 0, D, 1.0), 0.0)
    joint = np.arange(10 * tree.nb, p)
    held: list[int] = []
    while True:
        free = np.ones(p, dtype=bool)
        free[held] = False
        basis = _orthonormal(P * free[:, None])
        base = np.where(free, prior_s, 0.0)
        z = np.linalg.solve(basis.T @ data_s @ basis, basis.T @ (D * b / normal.N - data_s @ base))
        phi_s = base + basis @ z
        phi_ls = D * phi_s + np.where(live, 0.0, prior)
        negative = [k for k in joint if phi_ls[k] < 0 and k not in held]
        if not negative:
            break
        held.append(int(min(negative, key=lambda k: phi_ls[k] / max(abs(prior[k]), 1.0))))
    err_ls = _error(A, b, c, phi_ls)
    problem = inconsistency(phi_ls, tree, names)
    report: dict[str, Any] = {"config": cfg.to_dict(), "samples": len(train), "dropped_fast": train.dropped_fast}
    phi = phi_ls
    if problem is not None:  # first try the directions no data see: they may make the fit consistent at no cost
        repaired = repair_dead(phi_ls, ~live | (np.abs(P @ P.T).diagonal() < 1e-9), tree)
        if inconsistency(repaired, tree, names) is None:
            report["consistent_fit"] = {"unconstrained_problem": problem, "repaired": "by parameters no data identify"}
            phi, problem = repaired, None
    if problem is not None:
        reg = np.where(live, 1e-10 * D**2, 1e-6 / np.maximum(prior**2, 1e-12))
        phi = consistent_fit(A / c, b / c, 1.0, nearest_consistent(phi_ls, tree), prior, reg, tree)
        err_c = _error(A, b, c, phi)
        report["consistent_fit"] = {"unconstrained_problem": problem, "error_unconstrained": err_ls, "error_consistent": err_c}
        if err_c > (1 + cfg.consistency_slack) * err_ls + 1e-12:
            raise ConfigError(
                f"identification: {problem}; a physically consistent rigid body explains the data {err_c / max(err_ls, 1e-300):.3g} "
                "times worse: the rigid-body model does not describe this mechanism"
            )
    report["equation_error"] = {"train": _relative_error(A, b, c, phi), "validation": _validation_error(ds, tree, terms, cfg, phi, scale)}
    # Identified alone when the unit vector of the parameter lies in the identified directions; in combination when
    # only part of it does (the rest taken from the prior: a planar chain's second mass lumps into the first link's terms).
    reach = np.abs(P @ P.T).diagonal()
    state = np.where(reach > 1 - 1e-6, "alone", np.where(reach > 1e-6, "combined", "no"))
    report["parameters"] = {names[k]: {"value": float(phi[k]), "identified": str(state[k])} for k in range(p)}
    return Identified(phi=phi, report=report)


def _residual_scale(normal: Normal, fallback: np.ndarray, prior: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Each joint's mean squared equation error at the least-squares fit weighted by `w` (its noise variance); a joint
    the fit explains exactly keeps `fallback`'s scale times 1e-6."""
    A, b, _ = normal.weighted(w)
    phi = np.linalg.lstsq(A, b, rcond=1e-12)[0]
    mse = (np.einsum("p,jpq,q->j", phi, normal.A, phi) - 2 * normal.b @ phi + normal.c) / normal.N
    return np.maximum(mse, 1e-6 * fallback)


def _random_excitation(terms: Terms, s: Samples, w: np.ndarray, count: int = 2000, seed: int = 0) -> np.ndarray:
    """`sum Y' W Y` of random motion: positions spread like the data's (uniform over the circle for a hinge, the data's
    range for a slide), velocities and accelerations at the data's scale; the reference excitation of every direction."""
    rng = np.random.default_rng(seed)
    hinge = np.array(terms.tree.hinge, dtype=bool)
    lo, hi = s.q.min(0), s.q.max(0)
    q = np.where(hinge, rng.uniform(-np.pi, np.pi, (count, terms.n)), rng.uniform(lo, hi, (count, terms.n)))
    v = rng.standard_normal((count, terms.n)) * (s.v.std(0) + 1e-3)
    a = rng.standard_normal((count, terms.n)) * (s.a.std(0) + 1e-3)
    Y = terms.regressor(q, v, a)
    return np.einsum("bjp,j,bjq->pq", Y, w, Y) / count


def _orthonormal(M: np.ndarray) -> np.ndarray:
    """An orthonormal basis `(p, r')` of the columns of `M` (directions of singular value below 1e-9 of the largest dropped)."""
    U, sv, _ = np.linalg.svd(M, full_matrices=False)
    return U[:, sv > 1e-9 * max(float(sv.max(initial=0.0)), 1e-300)]


def _generalized(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues and vectors of `A x = l B x` (B positive definite)."""
    Lb = np.linalg.cholesky(B)
    Li = np.linalg.inv(Lb)
    w, U = np.linalg.eigh(Li @ A @ Li.T)
    return w, Li.T @ U


def _error(A: np.ndarray, b: np.ndarray, c: float, phi: np.ndarray) -> float:
    return float(phi @ A @ phi - 2 * b @ phi + c)


def _relative_error(A: np.ndarray, b: np.ndarray, c: float, phi: np.ndarray) -> float:
    """RMS equation error over RMS torque (weighted as fitted)."""
    return math.sqrt(max(_error(A, b, c, phi), 0.0) / max(c, 1e-300))


def _validation_error(ds: Dataset, tree: Tree, terms: Terms, cfg: IdentifyConfig, phi: np.ndarray, scale: np.ndarray) -> float | None:
    if ds.n_steps - ds.train_steps < (cfg.window or 0) + 1:
        return None
    val = samples(ds, tree, cfg, "validation")
    if len(val) == 0:
        return None
    A, b, c = normal_equations(terms, val).weighted(1.0 / scale)
    return _relative_error(A, b, c, phi)


def identify_model(
    ds: Dataset, mechanism: str | None = None, config: IdentifyConfig | None = None, *, scheme: str | None = None,
    substeps: int | None = None, train: Samples | None = None, progress: Callable[[int], None] | None = None,
) -> tuple[RigidModel, dict]:  # fmt: skip
    """The rigid-body model of `ds`'s mechanism with its parameters identified from `ds` (`tnctl train --structure
    rigid`): the kinematics from `mechanism` (a shipped name or an MJCF file; None: the file the dataset was
    collected on), the file's masses and inertias only for what no data identify.

    Args:
        scheme, substeps: the model's integration (`RigidConfig`; None: its defaults).
        train: the training split's samples if already made (`samples(ds, tree, config, "train")`).
        progress: called with the number of samples processed.
    Returns:
        the model (it carries the dataset's mechanism: `save_model` records it), and what the identification
        reports (`kinematics_from`, `seconds`, `identify`: `Identified.report`).
    Raises:
        ConfigError: a file whose joints and actuators are not the dataset's, data that do not identify a parameter,
            or data no physically consistent rigid body explains.
    """
    import time

    from tnctl.models.checkpoint import MECHANISM_ATTR, check_mechanism, mechanism_of
    from tnctl.models.rigid import RigidConfig
    from tnctl.models.rigid_terms import file_parameters
    from tnctl.sim.model import PlantSpec, build

    recorded = mechanism_of(ds.meta)
    source = mechanism or ds.meta.get("mechanism", {}).get("source") or recorded["name"]
    plant = build(PlantSpec(params="", mechanism=source))
    mech = plant.mechanism
    check_mechanism(ds.meta, mech.record(), f"the dataset (collected on a mechanism of its own) against the file {source!r}")
    cfg = config or IdentifyConfig()
    structure = {"scheme": scheme, "substeps": substeps}
    rigid_cfg = RigidConfig.for_model(plant.model, mech, dt=ds.dt, **{k: v for k, v in structure.items() if v is not None})
    tree = Tree.from_model(plant.model)
    t0 = time.monotonic()
    identified = identify(ds, tree, file_parameters(plant.model), mech.joint_names, cfg, progress=progress, train=train)
    model = RigidModel(rigid_cfg, identified.phi)
    setattr(model, MECHANISM_ATTR, recorded)
    return model, {"kinematics_from": str(source), "seconds": time.monotonic() - t0, "identify": identified.report}
