"""A dm_env-style environment (dm_control `control.Environment` + a Task) around the same model.

For users who think in `reset() -> TimeStep`, `step(action) -> TimeStep`. A simulation that blows up
raises dm_control's `PhysicsError` from `step` (dm_control checks MuJoCo's warnings), never a reset state. Observations are the
noisy joint angles only (as the estimators see them) plus the true state under `true_state` for
evaluation; the reward is the upright score in [-1, 1], the mean cosine of each link's absolute angle
(the sums of the hinge angles along the chain; `(cos theta1 + cos(theta1 + theta2)) / 2` on the double
pendulum). A slide's length is no angle: it is left out of the sums (a cart carries its poles along).
"""

from __future__ import annotations

import collections

import mujoco
import numpy as np
from dm_control import mjcf
from dm_control.rl import control
from dm_control.suite import base

from tnctl.sim.conventions import CONTROL_PERIOD
from tnctl.sim.model import PlantSpec, build


class PendulumTask(base.Task):
    """Start state, noisy position observation and upright reward.

    Args:
        x0: initial state `[q..., v...]` `(2n,)`; None draws angles uniformly in [-pi, pi) and a slide's
            length uniformly in its range (in [-1, 1] m without one), at rest.
        meas_noise_std: rad (m on a slide).
        rng: generator for measurement noise and random starts.
    """

    def __init__(self, x0: np.ndarray | None = None, meas_noise_std: float = 0.002, rng: np.random.Generator | None = None) -> None:
        super().__init__(random=0)  # dm_control's RandomState is unused: all noise comes from `rng`
        self.x0 = None if x0 is None else np.asarray(x0, dtype=float)
        self.meas_noise_std = meas_noise_std
        self.rng = rng if rng is not None else np.random.default_rng(0)

    def initialize_episode(self, physics) -> None:
        n = physics.model.nq  # hinge and slide joints only (tnctl.sim.mechanism): one qpos and one qvel each
        if self.x0 is not None:
            x0 = self.x0
        else:
            lo, hi = _position_bounds(physics.model)
            x0 = np.concatenate([self.rng.uniform(lo, hi), np.zeros(n)])
        with physics.reset_context():
            physics.data.qpos[:] = x0[:n]
            physics.data.qvel[:] = x0[n:]
        super().initialize_episode(physics)

    def before_step(self, action, physics) -> None:
        spec = self.action_spec(physics)
        physics.set_control(np.clip(action, spec.minimum, spec.maximum))

    def get_observation(self, physics) -> collections.OrderedDict:
        q = physics.data.qpos.copy()
        v = physics.data.qvel.copy()
        return collections.OrderedDict(
            position=q + self.meas_noise_std * self.rng.standard_normal(len(q)),
            true_state=np.concatenate([q, v]),
        )

    def get_reward(self, physics) -> float:
        hinge = np.asarray(physics.model.jnt_type) == int(mujoco.mjtJoint.mjJNT_HINGE)
        return float(np.mean(np.cos(np.cumsum(physics.data.qpos[hinge])))) if hinge.any() else 0.0


def _position_bounds(model) -> tuple[np.ndarray, np.ndarray]:
    """Where random starts are drawn, per joint `(n,)`: a hinge's whole circle, a slide's range (+-1 m without one)."""
    slide = np.asarray(model.jnt_type) == int(mujoco.mjtJoint.mjJNT_SLIDE)
    limited = np.asarray(model.jnt_limited, dtype=bool)
    rng = np.asarray(model.jnt_range, dtype=float)
    lo = np.where(slide, np.where(limited, rng[:, 0], -1.0), -np.pi)
    hi = np.where(slide, np.where(limited, rng[:, 1], 1.0), np.pi)
    return lo, hi


def make_env(
    spec: PlantSpec | None = None,
    x0: np.ndarray | None = None,
    duration: float = 12.0,
    meas_noise_std: float = 0.002,
    rng: np.random.Generator | None = None,
) -> control.Environment:
    """The plant as a `dm_control.rl.control.Environment` stepping at `Ts` with zero-order hold."""
    plant = build(spec)
    physics = mjcf.Physics.from_mjcf_model(plant.root)
    task = PendulumTask(x0=x0, meas_noise_std=meas_noise_std, rng=rng)
    return control.Environment(physics, task, time_limit=duration, control_timestep=CONTROL_PERIOD)
