"""The MuJoCo plant: zero-order-hold torques, saturation, noisy position measurements, switches.

Only `sim` touches MuJoCo data. One control step (`Ts = 0.01 s`) holds the saturated torque over
`Ts / timestep` physics steps (10 RK4 steps of 1 ms by default). The true state is exposed for
evaluation; controllers that should not see it get `measure()` only.
"""

from __future__ import annotations

import collections
import copy
import itertools
import math
from dataclasses import dataclass, replace

import mujoco
import numpy as np

from tnctl.sim.conventions import CONTROL_PERIOD
from tnctl.sim.errors import ConfigError
from tnctl.sim.limits import check_fits
from tnctl.sim.mechanism import Mechanism
from tnctl.sim.model import PlantModel, PlantSpec, build
from tnctl.sim.params import planar_params
from tnctl.sim.stages import unused_stages
from tnctl.sim.switch import SWITCHABLE_FIELDS, check_switch

OK = "ok"
DIVERGED = "diverged"

#: MuJoCo's warnings that mean the simulation blew up (a NaN, Inf or value above `mujoco.mjMAXVAL` in
#: the positions, velocities or accelerations). MuJoCo then resets the state to the model's defaults
#: and goes on (its auto-reset): the states after that are not the pendulum's.
UNSTABLE_WARNINGS = (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL, mujoco.mjtWarning.mjWARN_BADQACC)
_WARNING_WHAT = {
    mujoco.mjtWarning.mjWARN_BADQPOS: "QPOS",
    mujoco.mjtWarning.mjWARN_BADQVEL: "QVEL",
    mujoco.mjtWarning.mjWARN_BADQACC: "QACC",
}


def check_initial_state(
    x0: np.ndarray,
    max_speed: float,
    what: str = "initial state",
    fields: tuple[str, ...] = ("theta1", "theta2", "omega1", "omega2"),
    ranges: tuple[tuple[float, float], ...] | None = None,
) -> np.ndarray:
    """`x0` `(2n,)` as floats, or a one-line `ConfigError` for a state no episode can start from.

    Refused: non-finite entries, a speed above `max_speed` (the plant would call the episode diverged
    at once) and an angle at or above `mujoco.mjMAXVAL` (MuJoCo treats it as a blown-up simulation).
    `fields` names the entries (the mechanism's `state_fields`; its length sets the expected size);
    `ranges`, the joints' ranges (`Joint.range`): a position outside its joint's range is refused too.
    """
    x0 = np.asarray(x0, dtype=float)
    n = len(fields) // 2
    if x0.shape != (2 * n,) or not np.all(np.isfinite(x0)):
        raise ConfigError(f"{what} must be {2 * n} finite numbers, got {x0.tolist()}")
    for i in range(n):
        if abs(x0[i]) >= mujoco.mjMAXVAL:
            raise ConfigError(f"{what}: {fields[i]}={x0[i]:g} rad is beyond what MuJoCo simulates (|angle| < {mujoco.mjMAXVAL:g})")
        if ranges is not None and not ranges[i][0] <= x0[i] <= ranges[i][1]:
            lo, hi = ranges[i]
            raise ConfigError(f"{what}: {fields[i]}={x0[i]:g} is outside the joint's range [{lo:g}, {hi:g}] (the file's range)")
        if abs(x0[n + i]) > max_speed:
            raise ConfigError(
                f"{what}: {fields[n + i]}={x0[n + i]:g} rad/s is above the plant's divergence bound ({max_speed:g} rad/s): "
                "the episode would end as diverged at once"
            )
    return x0


@dataclass(frozen=True)
class PlantConfig:
    """Plant options besides the model itself.

    Attributes:
        meas_noise_std: std of the Gaussian noise on measured joint angles, rad.
        torque_noise_std: std of Gaussian noise added to the commanded torque before saturation, N m.
        max_speed: a joint speed above this (rad/s) or a non-finite state ends the episode as diverged.
        control_period: s; must be a whole number of physics timesteps.
        delay: actuation delay, s (a whole number of physics timesteps): a torque commanded at t
            reaches the joints at t + delay; until then the joints get the earlier commands (zero
            at the start of an episode).
    """

    meas_noise_std: float = 0.002
    torque_noise_std: float = 0.0
    max_speed: float = 100.0
    control_period: float = CONTROL_PERIOD
    delay: float = 0.0

    def __post_init__(self) -> None:
        for name in ("meas_noise_std", "torque_noise_std"):
            if not (getattr(self, name) >= 0 and math.isfinite(getattr(self, name))):
                raise ConfigError(f"PlantConfig.{name} must be finite and >= 0, got {getattr(self, name)}")
        if not self.max_speed > 0:
            raise ConfigError(f"PlantConfig.max_speed must be > 0, got {self.max_speed}")
        if not self.control_period > 0:
            raise ConfigError(f"PlantConfig.control_period must be > 0, got {self.control_period}")
        if not (self.delay >= 0 and math.isfinite(self.delay)):
            raise ConfigError(f"PlantConfig.delay must be >= 0 s, got {self.delay}")

    @classmethod
    def of(cls, spec: PlantSpec) -> PlantConfig:
        """The options of a plant spec's run: its measurement noise (the file's where None), torque noise and delay."""
        return cls(meas_noise_std=spec.resolved_meas_noise(), torque_noise_std=spec.torque_noise, delay=spec.delay)

    def delay_substeps(self, timestep: float) -> int:
        """The delay in physics steps of `timestep` s: a whole number of them, whose pipeline fits in memory."""
        steps = self.delay / timestep
        what = f"PlantConfig.delay {self.delay:g} s"
        # First: a huge delay is refused for its size, not for a fraction its float division left.
        check_fits(round(steps), BYTES_PER_DELAYED_STEP, what, f"delayed physics steps of {timestep:g} s")
        if abs(steps - round(steps)) > 1e-6:
            raise ConfigError(f"PlantConfig.delay {self.delay} s is not a whole number of physics timesteps ({timestep} s)")
        return round(steps)


#: What one physics step of delay costs to hold: the pipeline's slot and a share of the torque array it points to, bytes.
BYTES_PER_DELAYED_STEP = 64


class Plant:
    """A running MuJoCo mechanism (`n` joints, `m` actuators: `self.mechanism`).

    `reports_actuation` is False: what `step` returns carries the torque noise, which a controller must not
    be told (a plant in another process reports the torque it passed on instead: `tnctl.sim.plant_client.RemotePlant`).

    Args:
        plant_model: compiled model (see `tnctl.sim.model.build`).
        config: noise and guards.
        rng: the generator all plant noise is drawn from.
    """

    def __init__(self, plant_model: PlantModel, config: PlantConfig | None = None, rng: np.random.Generator | None = None) -> None:
        self.plant_model = plant_model
        self.config = config or PlantConfig()
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.model = plant_model.model
        # Collision detection and the constraint stage off where they cannot act: the same numbers (`tnctl.sim.stages`).
        self.model.opt.disableflags = int(self.model.opt.disableflags) | unused_stages(self.model)
        self.data = mujoco.MjData(self.model)
        substeps = self.config.control_period / self.model.opt.timestep
        if abs(substeps - round(substeps)) > 1e-9:
            raise ConfigError(
                f"control period {self.config.control_period} s is not a whole number of timesteps {self.model.opt.timestep} s"
            )
        self.n_substeps = round(substeps)
        self.delay_substeps = self.config.delay_substeps(self.model.opt.timestep)
        self._pipeline: collections.deque[np.ndarray] = collections.deque()
        self.mechanism = mech = plant_model.mechanism
        self._qadr, self._vadr = mech.qpos_adr, mech.dof_adr
        self._gear, self._lo, self._hi = mech.gear, mech.torque_min, mech.torque_max
        self.params = planar_params(self.model)
        self.status = OK
        self.divergence = ""
        self.state_lost = False
        self.steps = 0
        self.reports_actuation = False

    @classmethod
    def from_spec(cls, spec: PlantSpec | None = None, config: PlantConfig | None = None, rng: np.random.Generator | None = None) -> Plant:
        return cls(build(spec), config, rng)

    @property
    def dt(self) -> float:
        return self.config.control_period

    @property
    def time(self) -> float:
        return self.steps * self.config.control_period

    @property
    def state(self) -> np.ndarray:
        """True state `[q..., v...]` `(2n,)` (a copy)."""
        return np.concatenate([self.data.qpos[self._qadr], self.data.qvel[self._vadr]])

    def reset(self, x0: np.ndarray) -> np.ndarray:
        """Put the mechanism at state `x0` (shape `(2n,)`), time 0; returns a first measurement."""
        n = self.mechanism.n
        x0 = check_initial_state(x0, self.config.max_speed, fields=self.mechanism.state_fields, ranges=self.mechanism.ranges)
        mujoco.mj_resetData(self.model, self.data)  # also clears MuJoCo's warning counters
        self.data.qpos[self._qadr] = x0[:n]
        self.data.qvel[self._vadr] = x0[n:]
        mujoco.mj_forward(self.model, self.data)
        self.status = OK
        self.divergence = ""
        self.state_lost = False
        self.steps = 0
        # One zero array for every slot: the slots are only read (each step appends its own torque array).
        self._pipeline = collections.deque(itertools.repeat(np.zeros(self.mechanism.m), self.delay_substeps))
        return self.measure()

    def measure(self) -> np.ndarray:
        """Noisy joint positions, shape `(n,)`."""
        return self.data.qpos[self._qadr] + self.config.meas_noise_std * self.rng.standard_normal(self.mechanism.n)

    def saturate(self, u: np.ndarray) -> np.ndarray:
        return np.clip(u, self._lo, self._hi)

    def step(self, u: np.ndarray) -> np.ndarray:
        """Apply torque `u` (N m, shape `(m,)`, actuator order) for one control period; returns the applied torque
        (with a configured delay, the joints receive it `delay` later).

        The commanded torque gets the configured torque noise, is saturated to the actuator limits
        and held for `n_substeps` physics steps. A non-finite or too fast state, or MuJoCo's own
        instability warning, sets `status` to `DIVERGED` (further steps raise) and `divergence` to
        what happened; after MuJoCo's auto-reset `state_lost` is True: `state` is the reset state,
        not the pendulum's.
        """
        if self.status != OK:
            raise RuntimeError(f"plant is {self.status}; reset it first")
        u = np.asarray(u, dtype=float)
        if not np.all(np.isfinite(u)):
            u = np.zeros(self.mechanism.m)  # a broken controller must not push NaN into MuJoCo
        if self.config.torque_noise_std > 0:
            u = u + self.config.torque_noise_std * self.rng.standard_normal(self.mechanism.m)
        applied = self.saturate(u)
        gear = self._gear
        if self.delay_substeps == 0:
            self.data.ctrl[:] = applied / gear
            mujoco.mj_step(self.model, self.data, self.n_substeps)
        else:  # the torque enters a pipeline one physics step at a time
            for _ in range(self.n_substeps):
                self._pipeline.append(applied)
                self.data.ctrl[:] = self._pipeline.popleft() / gear
                mujoco.mj_step(self.model, self.data)
        self.steps += 1
        unstable = [_WARNING_WHAT[w] for w in UNSTABLE_WARNINGS if self.data.warning[w].number]
        x = self.state
        if unstable:
            self.status, self.state_lost = DIVERGED, True
            self.divergence = f"MuJoCo: NaN, Inf or huge value in {'/'.join(unstable)}, the simulation is unstable; MuJoCo reset the state"
        elif not np.all(np.isfinite(x)) or np.any(np.abs(x[self.mechanism.n :]) > self.config.max_speed):
            self.status = DIVERGED
            self.divergence = f"a joint speed exceeded {self.config.max_speed:g} rad/s"
        return applied

    def switch(self, spec: PlantSpec) -> None:
        """Change the running plant's physical parameters to those of `spec` (state kept).

        The new parameters go through the same override mechanism (compiled, checked) and are
        copied into this model's fields; the controller is not told.
        """
        new = check_switch(self.model, spec)
        # On a copy: the compiled model may be shared by the plants of a batch (`tnctl.experiments.closed_loop.run_controls`).
        self.model = copy.copy(self.model)
        self.plant_model = replace(self.plant_model, model=self.model)
        for name in SWITCHABLE_FIELDS:
            getattr(self.model, name)[...] = getattr(new.model, name)
        self.model.opt.gravity[:] = new.model.opt.gravity
        self.model.opt.disableflags = int(new.model.opt.disableflags) | unused_stages(new.model)  # the new plant's own
        mujoco.mj_setConst(self.model, mujoco.MjData(self.model))  # scratch data: setConst overwrites qpos
        mujoco.mj_forward(self.model, self.data)
        self.params = planar_params(self.model)
        self.mechanism = mech = Mechanism.from_model(self.model, self.mechanism.name)
        self._gear, self._lo, self._hi = mech.gear, mech.torque_min, mech.torque_max
