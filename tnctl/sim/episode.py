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
    n = _periods(duration, plant.dt, switches)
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
            _switch_due(plant, pending, t, events)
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
            if _lost(plant, k, events):
                break
            xs[k + 1] = plant.state
            ys[k + 1] = plant.measure()
            k += 1
            if on_step is not None:
                on_step(k, xs, ys, us)
            if _diverged(plant, k, events):
                break
    return _episode(plant, k, xs, ys, us, cmd, events, skipped)


def _periods(duration: float, dt: float, switches: Sequence[Switch]) -> int:
    """The episode's control periods; one line for a duration shorter than one or a switch outside it."""
    n = round(duration / dt)
    if n < 1:
        raise ConfigError(f"duration must be at least one control period ({dt} s), got {duration}")
    for sw in switches:
        if not 0 <= sw.time < duration:
            raise ConfigError(f"switch time {sw.time} s is outside the episode [0, {duration}) s")
    return n


def _switch_due(plant: SteppedPlant, pending: list[Switch], t: float, events: list[tuple[float, str]]) -> None:
    """Carry out the switches due at time `t` (sorted `pending`, popped)."""
    while pending and pending[0].time <= t + 1e-12:
        sw = pending.pop(0)
        plant.switch(sw.spec)
        events.append((t, f"plant switched to {sw.spec.params or 'base'} {' '.join(sw.spec.sets)}".strip()))


def _lost(plant: SteppedPlant, k: int, events: list[tuple[float, str]]) -> bool:
    """Whether step k's result is no data (MuJoCo reset the blown-up state): the episode stops before recording it."""
    if plant.state_lost:
        events.append(((k + 1) * plant.dt, f"diverged: {plant.divergence}; episode stopped (the state after it is not recorded)"))
    return plant.state_lost


def _diverged(plant: SteppedPlant, k: int, events: list[tuple[float, str]]) -> bool:
    """Whether the state recorded at step k has diverged: the episode stops there."""
    if plant.status == DIVERGED:
        events.append((k * plant.dt, f"diverged: {plant.divergence}; episode stopped"))
        return True
    return False


def _episode(
    plant: SteppedPlant, k: int, xs: np.ndarray, ys: np.ndarray, us: np.ndarray, cmd: np.ndarray,
    events: list[tuple[float, str]], skipped: list[int],
) -> Episode:  # fmt: skip
    """The `Episode` of the first k steps of the buffers."""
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


class BatchController(Protocol):
    """The controllers of a batch of episodes (`tnctl.control.lockstep.Lockstep`): `reset()` all, and the torques
    `(m,)` of the episodes `live` (indices) at time `t` from their measured positions and true states."""

    def reset(self) -> None: ...

    def __call__(self, t: float, live: Sequence[int], ys: Sequence[np.ndarray], xs: Sequence[np.ndarray]) -> list[np.ndarray]: ...


def run_episodes(
    plants: Sequence[SteppedPlant],
    controller: BatchController,
    x0: Sequence[np.ndarray],
    duration: float,
    switches: Sequence[Sequence[Switch]] | None = None,
    progress: Callable[[int], None] | None = None,
) -> list[Episode]:
    """Run B episodes in lockstep: plant i from `x0[i]` with its `switches[i]`, all controlled by one call per step.

    Each episode follows `run_episode`'s step order and ends as it would alone (a divergence ends that episode; the
    others go on without it). The plants must be local (no pacing, no served plant: `run_episode` runs those).
    `progress` is called with the number of episodes that took the step, after every step.
    """
    b = len(plants)
    if b == 0 or len(x0) != b or (switches is not None and len(switches) != b):
        raise ConfigError(f"run_episodes needs one start (and switch list) per plant: {b} plants, {len(x0)} starts")
    if any(p.reports_actuation or getattr(p, "stale", None) is not None for p in plants):
        raise ConfigError("run_episodes runs local plants only; a served plant runs alone (run_episode)")
    dt = plants[0].dt
    if any(abs(p.dt - dt) > 1e-15 for p in plants):
        raise ConfigError("run_episodes: the plants' control periods differ")
    sw = [list(s) for s in switches] if switches is not None else [[] for _ in plants]
    n = max(_periods(duration, dt, s) for s in sw)
    pending = [sorted(s, key=lambda w: w.time) for s in sw]
    shapes = [(p.mechanism.n, p.mechanism.m) for p in plants]
    xs = [np.empty((n + 1, 2 * nq)) for nq, _ in shapes]
    ys = [np.empty((n + 1, nq)) for nq, _ in shapes]
    us = [np.empty((n, nu)) for _, nu in shapes]
    cmd = [np.empty((n, nu)) for _, nu in shapes]
    events: list[list[tuple[float, str]]] = [[] for _ in plants]
    steps = [0] * b
    controller.reset()
    for i, p in enumerate(plants):
        ys[i][0] = p.reset(x0[i])
        xs[i][0] = p.state
    live = list(range(b))
    for k in range(n):
        t = k * dt
        for i in live:
            _switch_due(plants[i], pending[i], t, events[i])
        torques = controller(t, live, [ys[i][k] for i in live], [xs[i][k] for i in live])
        ended = set()
        for i, u in zip(live, torques, strict=True):
            p = plants[i]
            cmd[i][k] = u
            us[i][k] = p.step(u)
            if _lost(p, k, events[i]):
                ended.add(i)
                continue
            xs[i][k + 1] = p.state
            ys[i][k + 1] = p.measure()
            steps[i] = k + 1
            if _diverged(p, k + 1, events[i]):
                ended.add(i)
        if progress is not None:
            progress(len(live))
        live = [i for i in live if i not in ended]
        if not live:
            break
    return [_episode(p, steps[i], xs[i], ys[i], us[i], cmd[i], events[i], []) for i, p in enumerate(plants)]
