"""The simple controllers of `tnctl simulate` and of data collection: no torque, random torques, the
full-state LQR, and a wrapper that releases the pendulum (no torque) after a given time. Each follows
`tnctl.sim.episode.Controller`."""

from __future__ import annotations

import numpy as np

from tnctl.sim.episode import Controller
from tnctl.sim.errors import ConfigError
from tnctl.sim.lqr import LQRController


class ZeroController:
    """No torque: the mechanism falls.

    Args:
        n_u: actuators (the torque's size).
    """

    def __init__(self, n_u: int = 2) -> None:
        self.n_u = n_u

    def reset(self) -> None:
        pass

    def __call__(self, t: float, y: np.ndarray, x: np.ndarray) -> np.ndarray:
        return np.zeros(self.n_u)


class RandomTorque:
    """Piecewise-constant random torques: uniform levels within the limits, uniform hold times.

    Args:
        lo, hi: torque limits per actuator, N m.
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
        self._until = np.zeros(len(self.lo))
        self._level = np.zeros(len(self.lo))

    def __call__(self, t: float, y: np.ndarray, x: np.ndarray) -> np.ndarray:
        for j in range(len(self.lo)):  # actuators switch independently
            if t >= self._until[j] - 1e-12:
                self._level[j] = self.rng.uniform(self.lo[j], self.hi[j])
                self._until[j] = t + self.rng.uniform(*self.hold)
        return self._level.copy()


class FullStateLQR:
    """The design-model LQR fed with the true state (a reference controller)."""

    def __init__(self, lqr: LQRController) -> None:
        self.lqr = lqr

    def reset(self) -> None:
        pass

    def __call__(self, t: float, y: np.ndarray, x: np.ndarray) -> np.ndarray:
        return self.lqr(x)


class Released:
    """Run `inner` until `t_release`, then apply no torque (the mechanism falls from where it is).

    Args:
        n_u: actuators (the torque's size).
    """

    def __init__(self, inner: Controller, t_release: float, n_u: int = 2) -> None:
        self.inner, self.t_release, self.n_u = inner, t_release, n_u

    def reset(self) -> None:
        self.inner.reset()

    def __call__(self, t: float, y: np.ndarray, x: np.ndarray) -> np.ndarray:
        return self.inner(t, y, x) if t < self.t_release - 1e-12 else np.zeros(self.n_u)
