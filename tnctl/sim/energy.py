"""Mechanical energy of a mechanism's states, from MuJoCo's model (`mj_energyPos` + `mj_energyVel`): what a swing-up
must bring the plant to (the upright at rest), the measure of its first guess, and drawn against it in the recording."""

from __future__ import annotations

import copy

import mujoco
import numpy as np

from tnctl.sim.mechanism import Mechanism


class Energy:
    """Potential plus kinetic energy, J, of a mechanism's states (`[q..., v...]` in its joint order).

    Args:
        model: the compiled model (copied: its data are this object's own; the caller's are left alone).
        mechanism: its joints.
    """

    def __init__(self, model: mujoco.MjModel, mechanism: Mechanism) -> None:
        self.model = copy.copy(model)
        self.model.opt.enableflags |= mujoco.mjtEnableBit.mjENBL_ENERGY
        self.data = mujoco.MjData(self.model)
        self.n, self.qadr, self.vadr = mechanism.n, mechanism.qpos_adr, mechanism.dof_adr

    def of(self, x: np.ndarray) -> float:
        """The energy of one state `(2n,)`."""
        self.data.qpos[self.qadr] = x[: self.n]
        self.data.qvel[self.vadr] = x[self.n :]
        mujoco.mj_forward(self.model, self.data)
        return float(self.data.energy[0] + self.data.energy[1])

    def __call__(self, states: np.ndarray) -> np.ndarray:
        """The energy of states `(T, 2n)` -> `(T,)`."""
        return np.array([self.of(x) for x in np.asarray(states, dtype=float)])


def mechanical_energy(model: mujoco.MjModel, mechanism: Mechanism, states: np.ndarray) -> np.ndarray:
    """The energy, J, of states `(T, 2n)` -> `(T,)` (`Energy`)."""
    return Energy(model, mechanism)(states)
