"""The model a controller is designed on: what LQR, the data collector and the MPC's reference know.

On the double pendulum it is the hand-written Lagrangian model (`tnctl.sim.analytic`), exact and
independent of MuJoCo. On any other mechanism it is `RigidBodyModel`: MuJoCo's own equations on the
design parameters (a copy of the compiled model, never switched), which `tnctl params check`
cross-checks against Pinocchio. Both answer the same questions: the torque that holds a position at
rest, and the discrete linearisation `(Ad, Bd)` at a state and torque.
"""

from __future__ import annotations

import copy
from typing import TYPE_CHECKING

import mujoco
import numpy as np
from scipy.linalg import expm

from tnctl.sim.analytic import LagrangianModel
from tnctl.sim.conventions import CONTROL_PERIOD
from tnctl.sim.errors import ConfigError
from tnctl.sim.mechanism import Mechanism
from tnctl.sim.model import PlantModel
from tnctl.sim.params import JOINTS, planar_params

if TYPE_CHECKING:
    from tnctl.sim.dynamics import Dynamics, MujocoDynamics

# torch is imported where a model steps (`MujocoDynamics`, the differences of `linearize`), not at the top: the LQR on
# the Lagrangian model and `tnctl simulate` need none, and its import is most of a command's start (docs/architecture.md).

#: A position is held when the torque the unactuated joints would need is below this, N m (relative part), ...
HOLD_TOL = 1e-9
#: ... or below this absolute torque, N m: far below any actuator's resolution, so that a position typed to
#: a few digits (the hanging acrobot at shoulder=3.14159) counts as held.
HOLD_TOL_ABS = 1e-4
#: Central-difference step of `RigidBodyModel.linearize`, in state units and N m.
FD_EPS = 1e-6


class RigidBodyModel:
    """Any mechanism's design model: MuJoCo's equations (via `MujocoDynamics`) on a fixed copy of the model.

    Args:
        plant_model: the compiled design plant.
        dt: control period, s.
    """

    def __init__(self, plant_model: PlantModel, dt: float = CONTROL_PERIOD) -> None:
        self.mechanism: Mechanism = plant_model.mechanism
        from tnctl.sim.dynamics import MujocoDynamics

        self.model = copy.copy(plant_model.model)
        self._data = mujoco.MjData(self.model)
        self.dynamics: MujocoDynamics = MujocoDynamics(plant_model, dt)
        self.dt = dt
        self.torque_min, self.torque_max = self.mechanism.torque_min, self.mechanism.torque_max

    def joint_torque_at_rest(self, theta: np.ndarray) -> np.ndarray:
        """The joint torques `(n,)` that hold `theta` at rest: gravity and springs (MuJoCo's inverse dynamics)."""
        mech = self.mechanism
        mujoco.mj_resetData(self.model, self._data)
        self._data.qpos[mech.qpos_adr] = theta
        mujoco.mj_inverse(self.model, self._data)
        return self._data.qfrc_inverse[mech.dof_adr].copy()

    def holding_torque(self, theta: np.ndarray) -> np.ndarray:
        """Actuator torques `(m,)` that hold `theta` at rest; `ConfigError` if the unactuated joints cannot be held."""
        theta = np.asarray(theta, dtype=float)
        tau = self.joint_torque_at_rest(theta)
        mech = self.mechanism
        u = tau[mech.actuated]
        free = np.setdiff1d(np.arange(mech.n), mech.actuated)
        tol = max(HOLD_TOL_ABS, HOLD_TOL * (1.0 + np.max(np.abs(tau))))
        if free.size and np.max(np.abs(tau[free])) > tol:
            needs = ", ".join(f"{mech.joint_names[j]} {tau[j]:.4g} N m" for j in free if abs(tau[j]) > tol)
            where = ", ".join(f"{name}={v:g}" for name, v in zip(mech.joint_names, theta, strict=True))
            near = self.project_holdable(theta)
            hint = (
                ""
                if near is None
                else "; the nearest it holds with these actuated angles: "
                + ",".join(f"{name}={round(float(v), 9) + 0.0:.6g}" for name, v in zip(mech.joint_names, near, strict=True))
            )
            raise ConfigError(
                f"target {where} cannot be held at rest: it needs torque on unactuated joints ({needs}); "
                f"only {', '.join(mech.joint_names[j] for j in mech.actuated) or 'no joint'} is actuated{hint}"
            )
        return u

    def project_holdable(self, theta: np.ndarray, iterations: int = 30) -> np.ndarray | None:
        """The nearest holdable position along the unactuated joints: Newton on their angles until their torque
        need is zero, the actuated joints' angles kept; None if it does not converge (e.g. no such position)."""
        mech = self.mechanism
        free = np.setdiff1d(np.arange(mech.n), mech.actuated)
        theta = np.array(theta, dtype=float)
        eps = 1e-7
        for _ in range(iterations):
            tau = self.joint_torque_at_rest(theta)
            r = tau[free]
            if free.size == 0 or np.max(np.abs(r)) <= HOLD_TOL * (1.0 + np.max(np.abs(tau))):
                return theta
            jac = np.empty((free.size, free.size))
            for k, j in enumerate(free):
                hi, lo = theta.copy(), theta.copy()
                hi[j] += eps
                lo[j] -= eps
                jac[:, k] = (self.joint_torque_at_rest(hi)[free] - self.joint_torque_at_rest(lo)[free]) / (2 * eps)
            try:
                step = np.linalg.solve(jac, r)
            except np.linalg.LinAlgError:
                return None
            theta[free] -= np.clip(step, -0.5, 0.5)  # damped: stay on the branch near the start
        return None

    def linearize(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The discrete step's Jacobians `Ad (2n, 2n)`, `Bd (2n, m)` at `(x, u)`, by central differences in one call."""
        # Central differences must not cross the torque limits (MujocoDynamics saturates): the design point
        # is inside them, so the step stays inside as long as the point is at least FD_EPS from a limit.
        import torch

        from tnctl.sim.jacobian import central_differences

        xt = torch.as_tensor(np.asarray(x, dtype=float))[None]
        ut = torch.as_tensor(np.asarray(u, dtype=float))[None]
        with torch.inference_mode():
            _, a, b = central_differences(self.dynamics.step, xt, ut, FD_EPS, wrt_u=True)
        assert b is not None
        return a[0].numpy(), b[0].numpy()  # column-major views, as computed: LAPACK rounds by layout


DesignModel = LagrangianModel | RigidBodyModel


def discretize_zoh(a: np.ndarray, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of (A, B) over `dt`."""
    n, m = b.shape
    big = np.zeros((n + m, n + m))
    big[:n, :n] = a
    big[:n, n:] = b
    with np.errstate(over="ignore", invalid="ignore"):  # an absurd plant's overflow: its non-finite result is refused where used
        e = expm(big * dt)
    return e[:n, :n], e[:n, n:]


def design_model(plant_model: PlantModel) -> DesignModel:
    """The double pendulum's Lagrangian model where the plant has its layout, else `RigidBodyModel`."""
    params = planar_params(plant_model.model)
    return LagrangianModel(params) if params is not None else RigidBodyModel(plant_model)


def design_dynamics(plant_model: PlantModel, substeps: int = 10) -> Dynamics:
    """The design model's batched step: RK4 on the Lagrangian model (`substeps` per period) or MuJoCo's."""
    from tnctl.sim.dynamics import AnalyticDynamics, MujocoDynamics

    params = planar_params(plant_model.model)
    return AnalyticDynamics(LagrangianModel(params), substeps=substeps) if params is not None else MujocoDynamics(plant_model)


def discrete_linearization(model: DesignModel, x: np.ndarray, u: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """`(Ad, Bd)` of one control period at `(x, u)`: exact ZOH of the Lagrangian model's Jacobians, or differences."""
    if isinstance(model, LagrangianModel):
        return discretize_zoh(*model.linearize(x, u), dt)
    if abs(dt - model.dt) > 1e-12:
        raise ConfigError(f"the design model steps at {model.dt} s, asked for {dt} s")
    return model.linearize(x, u)


def holdable_targets(model: DesignModel, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Candidate targets `(B, n)` made holdable, with their holding torques: `(B', n)`, `(B', m)`.

    The Lagrangian model (fully actuated) holds every position: the candidates come back as they are.
    On `RigidBodyModel` each is moved onto the positions its actuators can hold
    (`RigidBodyModel.project_holdable`); those that cannot be are dropped.
    """
    theta = np.asarray(theta, dtype=float)
    if isinstance(model, LagrangianModel):
        return theta, model.holding_torque(theta)
    kept, torques = [], []
    for row in theta:
        held = model.project_holdable(row)
        if held is not None:
            kept.append(held)
            torques.append(model.holding_torque(held))
    m = model.mechanism.m
    return (np.array(kept), np.array(torques)) if kept else (np.empty((0, theta.shape[1])), np.empty((0, m)))


def torque_limits(model: DesignModel) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(model, LagrangianModel):
        return model.params.torque_min, model.params.torque_max
    return model.torque_min, model.torque_max


def angular(model: DesignModel) -> tuple[bool, ...]:
    """Per joint of the design model's mechanism, whether its position is an angle (`Mechanism.angular`)."""
    return (True,) * len(JOINTS) if isinstance(model, LagrangianModel) else model.mechanism.angular


def names(model: DesignModel) -> tuple[str, ...]:
    """Joint names of the design model's mechanism."""
    return JOINTS if isinstance(model, LagrangianModel) else model.mechanism.joint_names
