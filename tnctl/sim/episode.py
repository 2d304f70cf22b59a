"""The episode runner: the fixed step order, the episode's arrays, mid-episode parameter switches.

Step order, every control period k: measure y_k -> controller(t_k, y_k, x_k) -> plant.step(u_k).
Full-state controllers read the true state x_k; estimator-based ones must use y_k only.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from tnctl.sim.errors import ConfigError
from tnctl.sim.mechanism import Mechanism
from tnctl.sim.model import PlantSpec
from tnctl.sim.pacing import Pacer, quiet_collector
from tnctl.sim.plant import DIVERGED, OK


class SteppedPlant(Protocol):
    """What `run_episode` steps: a `tnctl.sim.plant.Plant`, or a plant in another process (`tnctl.sim.plant_client.RemotePlant`)."""

    mechanism: Mechanism
    status: str
    divergence: str
    state_lost: bool
    #: whether `step` returns the torque the actuators got without process noise, to tell the controller
    reports_actuation: bool

    @property
    def dt(self) -> float: ...

    @property
    def state(self) -> np.ndarray: ...

    def reset(self, x0: np.ndarray) -> np.ndarray: ...

    def measure(self) -> np.ndarray: ...

    def step(self, u: np.ndarray) -> np.ndarray: ...

    def switch(self, spec: PlantSpec) -> None: ...

    # A plant in another process may also have `stale() -> bool` (a newer observation is already waiting: the
    # controller fell behind) and `skip() -> applied torque (m,)` (move on to it without answering this one).


class Controller(Protocol):
    """Maps (time s, measured positions `(n,)`, true state `(2n,)`) to a commanded torque `(m,)`.

    One may also have `actuated(u (m,))`: called after each step with the torque the plant passed on, when the
    plant reports it (`SteppedPlant.reports_actuation`: a served plant's safe action replaced the command), also
    after a step it was not asked about (a stale observation a served plant skipped).
    """

    def reset(self) -> None: ...

    def __call__(self, t: float, y: np.ndarray, x: np.ndarray) -> np.ndarray: ...


@dataclass
class Episode:
    """One episode's arrays. `torque[k]` is applied over `[time[k], time[k+1])`.

    Attributes:
        time: `(T+1,)` s.
        true_state: `(T+1, 2n)` `[q..., v...]`.
        measurement: `(T+1, n)` noisy positions taken at `time`.
        torque: `(T, m)` applied (saturated) torques, N m.
        commanded: `(T, m)` torques the controller asked for, N m (NaN at a skipped step).
        skipped: the steps whose observation the controller did not answer: a served plant had already sent a
            newer one (`SteppedPlant.stale`); empty in one process.
        status: "ok", or "diverged" (the episode stopped early: at the last time, or, when MuJoCo had
            to reset a blown-up simulation, at the last state before it; `events` says which).
        events: `(time, description)` of parameter switches and releases.
    """

    time: np.ndarray
    true_state: np.ndarray
    measurement: np.ndarray
    torque: np.ndarray
    commanded: np.ndarray
    status: str = OK
    events: list[tuple[float, str]] = field(default_factory=list)
    skipped: list[int] = field(default_factory=list)

    def arrays(self) -> dict[str, np.ndarray]:
        """What `--out FILE.npz` holds."""
        return {"time": self.time, "true_state": self.true_state, "measurement": self.measurement, "torque": self.torque}


@dataclass(frozen=True)
class Switch:
    """Change the plant's parameters at `time` (s) to `spec`; the controller is not told."""

    time: float
    spec: PlantSpec


def run_episode(
    plant: SteppedPlant,
    controller: Controller,
    x0: np.ndarray,
    duration: float,
    switches: Sequence[Switch] = (),
    progress: Callable[[int], None] | None = None,
    pacer: Pacer | None = None,
    on_step: Callable[[int, np.ndarray, np.ndarray, np.ndarray], None] | None = None,
) -> Episode:
    """Run `controller` on `plant` from `x0` for `duration` s (or until the state diverges); with `pacer`, one
    step per control period of wall time (`tnctl.sim.pacing`: the controller and the plant step inside the period).

    `on_step(k, xs, ys, us)` (e.g. a live view's feed, `tnctl.viz.live`) is called after each step with the
    run so far: `xs[:k + 1]` `(., 2n)` true states, `ys[:k + 1]` `(., n)` measurements, `us[:k]` `(., m)` applied
    torques (the buffers themselves: read, never keep). It runs after the plant's step and the pacer's
    `done`, outside the timed step, and with a pacer in the rest of the period.

    A plant with `stale()` (`tnctl.sim.plant_client.RemotePlant`) that already holds a newer observation has the step
    skipped instead: the controller is not called for it (it answers the newest observation only), the step's
    row is the plant's, `commanded` is NaN and `Episode.skipped` lists it.
    """
    n = round(duration / plant.dt)
    if n < 1:
        raise ConfigError(f"duration must be at least one control period ({plant.dt} s), got {duration}")
    for sw in switches:
        if not 0 <= sw.time < duration:
            raise ConfigError(f"switch time {sw.time} s is outside the episode [0, {duration}) s")
    pending = sorted(switches, key=lambda s: s.time)
    nq, nu = plant.mechanism.n, plant.mechanism.m
    xs = np.empty((n + 1, 2 * nq))
    ys = np.empty((n + 1, nq))
    us = np.empty((n, nu))
    cmd = np.empty((n, nu))
    events: list[tuple[float, str]] = []
    controller.reset()
    actuated: Callable[[np.ndarray], None] | None = getattr(controller, "actuated", None) if plant.reports_actuation else None
    stale: Callable[[], bool] | None = getattr(plant, "stale", None)
    skip: Callable[[], np.ndarray] | None = getattr(plant, "skip", None)
    skipped: list[int] = []
    ys[0] = plant.reset(x0)
    xs[0] = plant.state
    k = 0
    with quiet_collector(pacer is not None):
        while k < n:
            t = k * plant.dt
            if pacer is not None:  # before a switch: the switch's rebuild is step k's work, inside its period
                pacer.wait(k)
            while pending and pending[0].time <= t + 1e-12:
                sw = pending.pop(0)
                plant.switch(sw.spec)
                events.append((t, f"plant switched to {sw.spec.params or 'base'} {' '.join(sw.spec.sets)}".strip()))
            if stale is not None and skip is not None and stale():
                cmd[k] = np.nan
                us[k] = skip()
                skipped.append(k)
            else:
                cmd[k] = controller(t, ys[k], xs[k])
                us[k] = plant.step(cmd[k])
            if actuated is not None:
                actuated(us[k])
            if pacer is not None:
                pacer.done(k)
            if progress is not None:
                progress(1)
            if plant.state_lost:  # MuJoCo reset the blown-up state: what it holds now is no data
                events.append(((k + 1) * plant.dt, f"diverged: {plant.divergence}; episode stopped (the state after it is not recorded)"))
                break
            xs[k + 1] = plant.state
            ys[k + 1] = plant.measure()
            k += 1
            if on_step is not None:
                on_step(k, xs, ys, us)
            if plant.status == DIVERGED:
                events.append((k * plant.dt, f"diverged: {plant.divergence}; episode stopped"))
                break
    return Episode(
        time=np.arange(k + 1) * plant.dt,
        true_state=xs[: k + 1],
        measurement=ys[: k + 1],
        torque=us[:k],
        commanded=cmd[:k],
        status=plant.status,
        events=events,
        skipped=skipped,
    )
