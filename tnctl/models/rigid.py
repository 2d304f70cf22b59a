"""The rigid-body model of a mechanism: the MJCF's kinematic tree with identified inertial and joint parameters.

`tnctl train --structure rigid` identifies the parameters from a dataset (`tnctl.learning.identify`); this
module is the model that predicts with them, behind the one batched `Dynamics` interface
(`step(x[B, 2n], u[B, m]) -> x[B, 2n]`), so every estimator, the MPC and the closed loop take it as they
take a Tustin-Net. The equations are `tnctl.models.rigid_terms`; the step is the paper's discretisation,
the one the Tustin-Net uses (docs/learning.md, "Structured models"):

    v(k+1) = v(k) + h a(q(k), v(k), u(k))          (Euler on the velocity)
    q(k+1) = q(k) + h (v(k) + v(k+1)) / 2          (Tustin on the position)

repeated `substeps` times per control period (h = dt / substeps), or, with `scheme="trapezoid"`, the
explicit trapezoidal rule on both (Heun: twice the cost, about ten times less one-step error on fast
motion). Calls that need no gradient (the control loop's) run the equations in numpy, in complex numbers on a
planar mechanism (`tnctl.models.rigid_planar.PlanarTerms`); calls whose inputs or parameters carry a gradient
(tuning an estimator through the model) run the general equations in torch.

The parameters `phi` (`10` per body, `3` per joint: `tnctl.models.rigid_terms.INERTIAL_FIELDS`,
`JOINT_FIELDS`) are a buffer: they are identified by least squares, not trained by the gradient.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from tnctl.models.rigid_planar import PlanarTerms, planar_frame
from tnctl.models.rigid_terms import NUMPY, TORCH, Terms, Tree
from tnctl.models.tustin import open_loop
from tnctl.sim.errors import ConfigError

#: Integration schemes of one substep.
SCHEMES = ("tustin", "trapezoid")


@dataclass(frozen=True)
class RigidConfig:
    """A rigid-body model's structure (everything but the identified parameters).

    Attributes:
        n_dof: joints n.
        n_u: actuators m.
        tree: the kinematic tree (`Tree.to_dict`): bodies, joints, axes, actuation, gravity, springs.
        joint_names: the mechanism's joints, in state order.
        dt: control period, s.
        scheme: "tustin" (the paper's: Euler on the velocity, trapezoid on the position; one evaluation per
            substep) or "trapezoid" (Heun's explicit trapezoidal rule on both; two).
        substeps: integration substeps per period (>= 1).
        angular: per joint, True for a hinge (None: all hinges), as `TustinConfig.angular`.
        torque_scale: the actuator limits, N m (what the mechanism's torques are scaled by in reports).
    """

    n_dof: int
    n_u: int
    tree: dict
    joint_names: tuple[str, ...] = ()
    dt: float = 0.01
    scheme: str = "tustin"
    substeps: int = 1
    angular: tuple[bool, ...] | None = None
    torque_scale: tuple[float, ...] = field(default=())

    def __post_init__(self) -> None:
        if self.scheme not in SCHEMES:
            raise ConfigError(f"RigidConfig.scheme must be one of {', '.join(SCHEMES)}, got {self.scheme!r}")
        if not isinstance(self.substeps, int) or isinstance(self.substeps, bool) or not 1 <= self.substeps <= 100:
            raise ConfigError(f"RigidConfig.substeps must be an integer in 1..100, got {self.substeps!r}")
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ConfigError(f"RigidConfig.dt must be > 0 s, got {self.dt}")
        tree = Tree.from_dict(self.tree)
        if (tree.n, tree.m) != (self.n_dof, self.n_u):
            raise ConfigError(
                f"RigidConfig: the tree has {tree.n} joints and {tree.m} actuators, the config says {self.n_dof} and {self.n_u}"
            )
        angular = tuple(tree.hinge)
        object.__setattr__(self, "angular", None if all(angular) else angular)
        object.__setattr__(self, "joint_names", tuple(self.joint_names))
        object.__setattr__(self, "torque_scale", tuple(float(v) for v in self.torque_scale))

    def to_dict(self) -> dict:
        return {
            "n_dof": self.n_dof, "n_u": self.n_u, "tree": self.tree, "joint_names": list(self.joint_names), "dt": self.dt,
            "scheme": self.scheme, "substeps": self.substeps, "torque_scale": list(self.torque_scale),
        }  # fmt: skip

    @classmethod
    def from_dict(cls, d: dict) -> RigidConfig:
        known = {k: d[k] for k in ("n_dof", "n_u", "tree", "joint_names", "dt", "scheme", "substeps", "torque_scale") if k in d}
        for key in ("joint_names", "torque_scale"):
            if key in known:
                known[key] = tuple(known[key])
        return cls(**known)

    @classmethod
    def for_model(cls, model: Any, mechanism: Any, dt: float = 0.01, **options: Any) -> RigidConfig:
        """The structure of a compiled `mujoco.MjModel` and its `tnctl.sim.mechanism.Mechanism`."""
        tree = Tree.from_model(model)
        return cls(
            n_dof=tree.n, n_u=tree.m, tree=tree.to_dict(), joint_names=mechanism.joint_names, dt=dt,
            torque_scale=tuple(float(v) for v in np.maximum(np.abs(mechanism.torque_min), np.abs(mechanism.torque_max))), **options,
        )  # fmt: skip


class RigidModel(nn.Module):
    """The identified rigid-body model: `step(x[B, 2n], u[B, m]) -> x[B, 2n]` (the `Dynamics` interface).

    Args:
        config: the structure.
        phi: the parameters `(10 nb + 3 n,)` (default zeros: set them with `set_parameters`).
    """

    phi: torch.Tensor

    def __init__(self, config: RigidConfig, phi: np.ndarray | torch.Tensor | None = None) -> None:
        super().__init__()
        self.config = config
        self.tree = Tree.from_dict(config.tree)
        self.n_dof, self.n_u, self.dt = config.n_dof, config.n_u, config.dt
        self.angular = tuple(self.tree.hinge)
        self.joint_names = config.joint_names
        self.register_buffer("phi", torch.zeros(self.tree.n_params, dtype=torch.float64))
        # The control loop's path: the planar form where the mechanism is planar (a third of the operations).
        self._numpy_terms: Terms | PlanarTerms = PlanarTerms(self.tree) if planar_frame(self.tree) is not None else Terms(self.tree, NUMPY)
        self._torch_terms: dict[torch.dtype, Terms] = {}
        self._phi_np = np.zeros(self.tree.n_params)
        if phi is not None:
            self.set_parameters(phi)

    # -- parameters -------------------------------------------------------------------------------------
    def set_parameters(self, phi: np.ndarray | torch.Tensor) -> None:
        """Copy `phi` `(10 nb + 3 n,)` in (the numpy copy the control loop reads follows)."""
        value = torch.as_tensor(np.asarray(phi, dtype=float) if not isinstance(phi, torch.Tensor) else phi.detach())
        if value.shape != self.phi.shape:
            raise ConfigError(f"the rigid-body model takes {self.phi.numel()} parameters, got {tuple(value.shape)}")
        with torch.no_grad():
            self.phi.copy_(value.to(self.phi.dtype))
        self._phi_np = self.phi.detach().cpu().double().numpy().copy()

    def _load_from_state_dict(self, *args: Any, **kwargs: Any) -> None:
        super()._load_from_state_dict(*args, **kwargs)
        self._phi_np = self.phi.detach().cpu().double().numpy().copy()

    def _apply(self, fn, recurse: bool = True):
        super()._apply(fn, recurse)
        self._phi_np = self.phi.detach().cpu().double().numpy().copy()
        return self

    def torch_terms(self, dtype: torch.dtype) -> Terms:
        """The equations as torch constants of `dtype` (built once per dtype)."""
        if dtype not in self._torch_terms:
            self._torch_terms[dtype] = Terms(self.tree, TORCH, dtype)
        return self._torch_terms[dtype]

    # -- the dynamics interface -------------------------------------------------------------------------
    def acceleration(self, x: torch.Tensor, u: torch.Tensor, phi: torch.Tensor | None = None) -> torch.Tensor:
        """`qdd (B, n)` at states `(B, 2n)` under torques `(B, m)` (torch, differentiable); `phi` `(B, p)` per row, or the model's."""
        n = self.n_dof
        terms = self.torch_terms(x.dtype)
        p = (self.phi if phi is None else phi).to(x.dtype)
        return terms.acceleration(x[:, :n], x[:, n:], u.to(x.dtype), p)

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """One control period, `(B, 2n), (B, m) -> (B, 2n)`."""
        if torch.is_grad_enabled() and (x.requires_grad or u.requires_grad or self.phi.requires_grad):
            return self._integrate_torch(x, u, None)
        out = self._integrate_numpy(x.detach().cpu().numpy().astype(float, copy=False), u.detach().cpu().numpy().astype(float, copy=False))
        return torch.from_numpy(out).to(dtype=x.dtype, device=x.device)

    forward = step

    def step_with_params(self, x: torch.Tensor, u: torch.Tensor, phi: torch.Tensor) -> torch.Tensor:
        """One period with per-row parameters `phi (B, p)` (an adapting filter's sigma points): `(B, 2n)`."""
        if torch.is_grad_enabled() and (x.requires_grad or phi.requires_grad):
            return self._integrate_torch(x, u, phi)
        xn, un = x.detach().cpu().numpy().astype(float), u.detach().cpu().numpy().astype(float)
        out = self._integrate_numpy(xn, un, phi.detach().cpu().numpy().astype(float))
        return torch.from_numpy(out).to(dtype=x.dtype, device=x.device)

    def _integrate_numpy(self, x: np.ndarray, u: np.ndarray, phi: np.ndarray | None = None) -> np.ndarray:
        terms, n = self._numpy_terms, self.n_dof
        p = self._phi_np if phi is None else phi
        q, v = x[:, :n], x[:, n:]
        h = self.dt / self.config.substeps
        # A state far outside what the step resolves (a 300 rad/s spin, a singular mass matrix) overflows to inf or
        # NaN: that is the output (the callers test for it, as MujocoDynamics's NaN rows), not a warning on stderr.
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            for _ in range(self.config.substeps):
                q, v = _substep(terms, q, v, u, p, h, self.config.scheme)
        return np.concatenate([q, v], axis=1)

    def _integrate_torch(self, x: torch.Tensor, u: torch.Tensor, phi: torch.Tensor | None) -> torch.Tensor:
        terms, n = self.torch_terms(x.dtype), self.n_dof
        p = (self.phi if phi is None else phi).to(x.dtype)
        q, v = x[:, :n], x[:, n:]
        h = self.dt / self.config.substeps
        for _ in range(self.config.substeps):
            q, v = _substep(terms, q, v, u.to(x.dtype), p, h, self.config.scheme)
        return torch.cat([q, v], dim=1)

    def rollout(self, x0: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Open-loop prediction: `x0 (B, 2n)`, `u (B, T, m)` -> `(B, T + 1, 2n)` including `x0`."""
        return open_loop(self.step, x0, u)

    def n_parameters(self) -> int:
        return int(self.phi.numel())


def _substep(terms: Terms | PlanarTerms, q: Any, v: Any, u: Any, phi: Any, h: float, scheme: str) -> tuple[Any, Any]:
    """One substep of `h` s in either namespace: the paper's Euler/Tustin pair, or Heun's trapezoidal rule."""
    a = terms.acceleration(q, v, u, phi)
    v1 = v + h * a
    if scheme == "trapezoid":
        a1 = terms.acceleration(q + h * v, v1, u, phi)
        v1 = v + (0.5 * h) * (a + a1)
    return q + (0.5 * h) * (v + v1), v1
