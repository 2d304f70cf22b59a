"""Per-step hooks of adaptive control: run after the estimator, before the MPC (timed as "hooks").

For adaptation the MPC predicts with an `AdaptedTN` whose psi tensor `PsiToModel` overwrites in place
every step with the adaptive UKF's estimate (on a rigid-body model, `PhysicalToModel` sets the MPC's copy's
physical parameters); `RefreshSteadyState` keeps the target's steady-state torque that of the adapted
model, which is what removes the tracking offset.
"""

from __future__ import annotations

import numpy as np

from tnctl.control.mpc import MPC
from tnctl.control.targets import SteadyStateSolver, Target
from tnctl.estimation.base import AdaptiveEstimator
from tnctl.estimation.physical import PhysicalAdaptiveUKF
from tnctl.models.adapted import AdaptedTN
from tnctl.models.rigid import RigidModel
from tnctl.sim.dynamics import Dynamics


class PsiToModel:
    """Copy the estimator's head parameters (`estimator.psi`) into the MPC's `AdaptedTN` in place."""

    def __init__(self, estimator: AdaptiveEstimator, model: AdaptedTN) -> None:
        self.estimator, self.model = estimator, model

    def __call__(self) -> None:
        self.model.set_psi(self.estimator.psi)


class PhysicalToModel:
    """Copy a rigid-body model's jUKF estimate of its parameters (`estimator.phi`) into the MPC's copy of the model."""

    def __init__(self, estimator: PhysicalAdaptiveUKF, model: RigidModel) -> None:
        self.estimator, self.model = estimator, model

    def __call__(self) -> None:
        self.model.set_parameters(self.estimator.phi)


class RefreshSteadyState:
    """Re-solve the target's steady-state torque on the (changing) prediction model, warm-started.

    One Gauss-Newton iteration per call (`tnctl.control.targets.SteadyStateSolver`: one batched model call
    of `1 + m` rows, m actuators), clipped to the torque limits, then the MPC's reference is moved in place.
    With a fixed model it has converged after the first call and stays.
    """

    def __init__(self, mpc: MPC, dynamics: Dynamics, target: Target) -> None:
        self.mpc, self.target = mpc, target
        self.solver = SteadyStateSolver(dynamics, target.theta)
        self.u_ss = np.array(target.u, dtype=float)

    def __call__(self) -> None:
        self.take(self.solver.iterate(self.u_ss)[0])

    def take(self, u: np.ndarray) -> None:
        """Move to the iterate `u` `(m,)` (a failed one, non-finite, is not taken)."""
        if np.all(np.isfinite(u)):
            self.u_ss = np.clip(u, self.mpc.lo, self.mpc.hi)
            self.mpc.set_reference(self.target.x, self.u_ss)
