"""The episode runner (fixed step order) and the simple controllers of `tnctl simulate`.

Step order, every control period k: measure y_k -> controller(t_k, y_k, x_k) -> plant.step(u_k).
Full-state controllers read the true state x_k; estimator-based ones must use y_k only.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from sim.errors import ConfigError
from sim.lqr import LQRController
from sim.model import ModelSpec
from sim.plant import DIVERGED, OK, Plant

STATE_FIELDS = ("theta1", "theta2", "omega1", "omega2")


class Controller(Protocol):
    """Maps (time s, measured angles `(2,)`, true state `(4,)`) to a commanded torque `(2,)`."""

    def reset(self) -> None: ...

    def __call__(self, t: float, y: np.ndarray, x: np.ndarray) -> np.ndarray: ...


class ZeroController:
    """No torque: the pendulum falls."""

    def reset(self) -> None:
        pass

    def __call__(self, t: float, y: np.ndarray, x: np.ndarray) -> np.ndarray:
        return np.zeros(2)


class RandomTorque:
    """Piecewise-constant random torques: uniform levels within the limits, uniform hold times.

    Args:
        lo, hi: torque limits per joint, N m.
        rng: generator for levels and hold times.
        hold: (min, max) hold time, s.
        scale: fraction of the limits the levels span.
    """

    def __init__(
        self, lo: np.ndarray, hi: np.ndarray, rng: np.random.Generator, hold: tuple[float, float] = (0.1, 0.5), scale: float = 1.0
    ) -> None:
        if not 0 < hold[0] <= hold[1]:
            raise ConfigError(f"random torque hold times must satisfy 0 < min <= max, got {hold}")
        self.lo, self.hi = np.asarray(lo, float) * scale, np.asarray(hi, float) * scale
        self.rng, self.hold = rng, hold
        self.reset()

    def reset(self) -> None:
        self._until = np.zeros(2)
        self._level = np.zeros(2)

    def __call__(self, t: float, y: np.ndarray, x: np.ndarray) -> np.ndarray:
        for j in range(2):  # joints switch independently
            if t >= self._until[j] - 1e-12:
                self._level[j] = self.rng.uniform(self.lo[j], self.hi[j])
                self._until[j] = t + self.rng.uniform(*self.hold)
        return self._level.copy()


class FullStateLQR:
    """The analytic-model LQR fed with the true state (a reference controller)."""

    def __init__(self, lqr: LQRController) -> None:
        self.lqr = lqr

    def reset(self) -> None:
        pass

    def __call__(self, t: float, y: np.ndarray, x: np.ndarray) -> np.ndarray:
        return self.lqr(x)


class Released:
    """Run `inner` until `t_release`, then apply no torque (the pendulum falls from where it is)."""

    def __init__(self, inner: Controller, t_release: float) -> None:
        self.inner, self.t_release = inner, t_release

    def reset(self) -> None:
        self.inner.reset()

    def __call__(self, t: float, y: np.ndarray, x: np.ndarray) -> np.ndarray:
        return self.inner(t, y, x) if t < self.t_release - 1e-12 else np.zeros(2)


@dataclass
class Episode:
    """One episode's arrays. `torque[k]` is applied over `[time[k], time[k+1])`.

    Attributes:
        time: `(T+1,)` s.
        true_state: `(T+1, 4)` `[theta1, theta2, omega1, omega2]`.
        measurement: `(T+1, 2)` noisy angles taken at `time`.
        torque: `(T, 2)` applied (saturated) torques, N m.
        commanded: `(T, 2)` torques the controller asked for, N m.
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

    def arrays(self) -> dict[str, np.ndarray]:
        """What `--out FILE.npz` holds."""
        return {"time": self.time, "true_state": self.true_state, "measurement": self.measurement, "torque": self.torque}


@dataclass(frozen=True)
class Switch:
    """Change the plant's parameters at `time` (s) to `spec`; the controller is not told."""

    time: float
    spec: ModelSpec


def run_episode(
    plant: Plant,
    controller: Controller,
    x0: np.ndarray,
    duration: float,
    switches: Sequence[Switch] = (),
    progress: Callable[[int], None] | None = None,
) -> Episode:
    """Run `controller` on `plant` from `x0` for `duration` s (or until the state diverges)."""
    n = int(round(duration / plant.dt))
    if n < 1:
        raise ConfigError(f"duration must be at least one control period ({plant.dt} s), got {duration}")
    for sw in switches:
        if not 0 <= sw.time < duration:
            raise ConfigError(f"switch time {sw.time} s is outside the episode [0, {duration}) s")
    pending = sorted(switches, key=lambda s: s.time)
    xs = np.empty((n + 1, 4))
    ys = np.empty((n + 1, 2))
    us = np.empty((n, 2))
    cmd = np.empty((n, 2))
    events: list[tuple[float, str]] = []
    controller.reset()
    ys[0] = plant.reset(x0)
    xs[0] = plant.state
    k = 0
    while k < n:
        t = k * plant.dt
        while pending and pending[0].time <= t + 1e-12:
            sw = pending.pop(0)
            plant.switch(sw.spec)
            events.append((t, f"plant switched to {sw.spec.params or 'base'} {' '.join(sw.spec.sets)}".strip()))
        cmd[k] = controller(t, ys[k], xs[k])
        us[k] = plant.step(cmd[k])
        if progress is not None:
            progress(1)
        if plant.state_lost:  # MuJoCo reset the blown-up state: what it holds now is no data
            events.append(((k + 1) * plant.dt, f"diverged: {plant.divergence}; episode stopped (the state after it is not recorded)"))
            break
        xs[k + 1] = plant.state
        ys[k + 1] = plant.measure()
        k += 1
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
    )


def parse_state(text: str, what: str = "--init") -> np.ndarray:
    """`theta1=0.1,theta2=-0.1` (named fields, any order; unnamed ones 0) into `[theta1, theta2, omega1, omega2]`."""
    x = np.zeros(4)
    if not text.strip():
        return x
    seen = set()
    for part in text.split(","):
        name, sep, val = part.partition("=")
        name = name.strip()
        if not sep:
            raise ConfigError(f"{what} {text!r}: expected NAME=VALUE pairs, e.g. theta1=0.1,theta2=-0.1")
        if name not in STATE_FIELDS:
            raise ConfigError(f"{what} {text!r}: unknown field {name!r}; valid fields: {', '.join(STATE_FIELDS)}")
        if name in seen:
            raise ConfigError(f"{what} {text!r}: field {name!r} given twice")
        try:
            value = float(val)
        except ValueError:
            raise ConfigError(f"{what} {text!r}: {name}={val.strip()!r} is not a number") from None
        if not np.isfinite(value):
            raise ConfigError(f"{what} {text!r}: {name} must be finite")
        x[STATE_FIELDS.index(name)] = value
        seen.add(name)
    return x


def format_state(x: np.ndarray) -> str:
    """The inverse of `parse_state`."""
    return ",".join(f"{n}={v:g}" for n, v in zip(STATE_FIELDS, x, strict=True))
