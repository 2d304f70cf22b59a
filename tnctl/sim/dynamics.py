"""The one dynamics interface every model serves: a batched discrete step `x[B,2n], u[B,m] -> x[B,2n]`
(n joints, m <= n actuators; the double pendulum has n = m = 2).

Estimators and the MPC take any `Dynamics`: the Tustin-Net, the analytic model (`AnalyticDynamics`)
or the MuJoCo plant's own step (`MujocoDynamics`). Tensors are torch float64, batch first.
"""

from __future__ import annotations

import copy
from typing import Any, Protocol, runtime_checkable

import mujoco
import numpy as np
import torch
from mujoco import rollout

from tnctl.sim.analytic import LagrangianModel
from tnctl.sim.conventions import CONTROL_PERIOD
from tnctl.sim.model import PlantModel
from tnctl.sim.stages import unused_stages


@runtime_checkable
class Dynamics(Protocol):
    """A discrete-time model with period `dt`: `step(x[B, 2*n_dof], u[B, n_u]) -> x[B, 2*n_dof]`.

    Its users (the estimators, the MPC, the steady-state solver) only read `n_dof`, `n_u` and `dt` and
    call `step`: read-only here, so a model may hold them as plain attributes, class constants or
    properties. A model of a mechanism with slide joints also has `angular` (per joint, True for a
    hinge: `tnctl.sim.mechanism.Mechanism.angular`), which says which positions wrap; one without it has
    hinges only.
    """

    @property
    def n_dof(self) -> int:
        """Degrees of freedom: the state has `2 n_dof` entries (positions first), one measured position each."""
        ...

    @property
    def n_u(self) -> int:
        """Actuators: the torque vector has `n_u <= n_dof` entries, in the mechanism's actuator order."""
        ...

    @property
    def dt(self) -> float:
        """The period of one `step`, s."""
        ...

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """One period from states `x` `(B, 2 n_dof)` under torques `u` `(B, n_dof)` held over it: `(B, 2 n_dof)`."""
        ...


class AnalyticDynamics:
    """The Lagrangian model integrated with classic RK4, torque held over the period.

    Args:
        model: the analytic model.
        dt: control period, s.
        substeps: RK4 steps per period. 10 matches MuJoCo's 1 ms RK4 to round-off; fewer are
            cheaper for rollout-heavy users (largest one-step state error against MuJoCo from
            random states with |omega| <= 3 rad/s: 3e-4 with 1 substep, 2e-5 with 2, 4e-7 with 5;
            `tests/test_plant.py::test_batched_dynamics_agree`).
    """

    n_dof = 2
    n_u = 2

    def __init__(self, model: LagrangianModel, dt: float = CONTROL_PERIOD, substeps: int = 10) -> None:
        if substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        self.model = model
        self.dt = dt
        self.substeps = substeps
        self._h = dt / substeps

    def _f(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        a1, a2 = self.model.accel_components(x[:, 0], x[:, 1], x[:, 2], x[:, 3], u[:, 0], u[:, 1], torch.sin, torch.cos)
        return torch.stack([x[:, 2], x[:, 3], a1, a2], dim=1)

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """One period of RK4, shapes `(B, 4), (B, 2) -> (B, 4)`."""
        h = self._h
        for _ in range(self.substeps):
            k1 = self._f(x, u)
            k2 = self._f(x + 0.5 * h * k1, u)
            k3 = self._f(x + 0.5 * h * k2, u)
            k4 = self._f(x + h * k3, u)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return x


class MujocoDynamics:
    """MuJoCo's own step as a batched model (the plant without noise), via `mujoco.rollout`.

    Not differentiable: for sigma-point filters and sampling, not for autograd. A row whose
    simulation blows up (a NaN, Inf or value above `mujoco.mjMAXVAL` at any physics step) comes
    back as NaN: `mujoco.rollout` would otherwise reset it to the default state silently, and a
    batch shares one `MjData`, so MuJoCo's warning counters cannot say which row it was. The
    auto-reset is therefore switched off on this model's own copy, where a blown-up row stays
    non-finite or huge and is found in the output.
    """

    def __init__(self, plant_model: PlantModel, dt: float = CONTROL_PERIOD) -> None:
        self.model = copy.copy(plant_model.model)
        # No auto-reset (above); no collision detection or constraint stage where they cannot act (`tnctl.sim.stages`).
        self.model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_AUTORESET | unused_stages(self.model)
        self.spec = plant_model.spec  # what it was compiled from: two of one spec step alike
        self.mechanism = mech = plant_model.mechanism
        self.n_dof, self.n_u = mech.n, mech.m
        self.angular = mech.angular  # which positions wrap (the estimators read it)
        self.dt = dt
        self.n_substeps = round(dt / self.model.opt.timestep)
        self._data = mujoco.MjData(self.model)
        self._spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self._nstate = mujoco.mj_stateSize(self.model, self._spec)
        mujoco.mj_resetData(self.model, self._data)
        self._template = np.empty(self._nstate)
        mujoco.mj_getState(self.model, self._data, self._template, self._spec)
        # Offsets of qpos/qvel inside the full-physics state vector (time comes first).
        self._qpos = 1 + mech.qpos_adr
        self._qvel = 1 + self.model.nq + mech.dof_adr
        self._gear = mech.gear
        self._lo, self._hi = mech.torque_min, mech.torque_max
        # One rollout runner for the model's life, called with its checks skipped on arrays this class shapes itself:
        # `rollout.rollout` builds and checks a runner every call (the same C call, the same numbers; a step takes 0.80x
        # the time at one row, 0.91-0.93x at 9-21: docs/plant.md). Older MuJoCo has no `Rollout`: the function then.
        self._runner: Any = None
        self._buffers: dict[int, tuple[list[mujoco.MjModel], np.ndarray, np.ndarray]] = {}

    def __getstate__(self) -> dict[str, Any]:  # the runner holds a native object: a copy makes its own
        return {**self.__dict__, "_runner": None, "_buffers": {}}

    def _rollout(self, init: np.ndarray, ctrl: np.ndarray) -> np.ndarray:
        """`mujoco.rollout` of `init (B, nstate)` under `ctrl (B, substeps, m)`: the states `(B, substeps, nstate)`."""
        if not hasattr(rollout, "Rollout"):
            return rollout.rollout(self.model, self._data, init, ctrl)[0]
        if self._runner is None:
            self._runner = rollout.Rollout(nthread=0)
        b = init.shape[0]
        if b not in self._buffers:
            if len(self._buffers) > 16:  # a few batch sizes recur (the MPC's rows per step); keep the memory bounded
                self._buffers.clear()
            nstep = self.n_substeps
            self._buffers[b] = ([self.model] * b, np.empty((b, nstep, self._nstate)), np.empty((b, nstep, self.model.nsensordata)))
        models, state, sensordata = self._buffers[b]
        self._runner.rollout(
            models, [self._data], init, ctrl, control_spec=mujoco.mjtState.mjSTATE_CTRL.value, skip_checks=True,
            nstep=self.n_substeps, initial_warmstart=None, state=state, sensordata=sensordata, chunk_size=None,
        )  # fmt: skip
        return state

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """One control period on MuJoCo for each row, shapes `(B, 2n), (B, m) -> (B, 2n)` (torque saturated;
        NaN rows where the simulation blew up)."""
        xn = x.detach().cpu().numpy().astype(float)
        un = np.clip(u.detach().cpu().numpy().astype(float), self._lo, self._hi)
        b = xn.shape[0]
        init = np.tile(self._template, (b, 1))
        init[:, self._qpos] = xn[:, : self.n_dof]
        init[:, self._qvel] = xn[:, self.n_dof :]
        ctrl = np.ascontiguousarray(np.broadcast_to((un / self._gear)[:, None, :], (b, self.n_substeps, self.n_u)))
        state = self._rollout(init, ctrl)
        last = state[:, -1]
        out = np.concatenate([last[:, self._qpos], last[:, self._qvel]], axis=1)
        qv = state[:, :, 1 : 1 + self.model.nq + self.model.nv]
        out[~np.all(np.abs(qv) < mujoco.mjMAXVAL, axis=(1, 2))] = np.nan  # NaN compares False: caught too
        return torch.as_tensor(out, dtype=x.dtype, device=x.device)
