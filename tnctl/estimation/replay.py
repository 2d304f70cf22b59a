"""Replaying an estimator over a recorded episode: what a controller's estimator would have seen, step by
step (the torque applied over the last period, the angles measured at its end), kept per step."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from tnctl.estimation.base import Estimator
from tnctl.sim.episode import Episode


@dataclass
class EstimationTrace:
    """One estimator's run over an episode.

    Attributes:
        kind: "ukf", "ekf" or "jukf".
        estimate: `(T+1, 2n)` state estimate at each measurement time (n joints).
        std: `(T+1, 2n)` its standard deviations.
        cov: `(T+1, 2n, 2n)` the covariance of the state.
        update_s: `(T,)` wall time of each `step`, s.
        skipped: measurements the estimator rejected.
        extra: `(T+1, k)` further estimated entries (the jUKF's psi; the UKF's or EKF's disturbance,
            `EstimatorConfig.disturbance_q`), else empty.
    """

    kind: str
    estimate: np.ndarray
    std: np.ndarray
    cov: np.ndarray
    update_s: np.ndarray
    skipped: int = 0
    extra: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))


def replay(kind: str, estimator: Estimator, ep: Episode, x0: np.ndarray) -> EstimationTrace:
    """Run `estimator` over `ep`'s measurements and applied torques from the initial estimate `x0` `(2n,)`."""
    n = len(ep.torque)
    d = estimator.state.shape[0]  # 2n: the mechanism's state, ahead of any further estimated entries
    est = np.empty((n + 1, d))
    std = np.empty((n + 1, d))
    cov = np.empty((n + 1, d, d))
    upd = np.empty(n)
    extra: list[np.ndarray] = []
    estimator.reset(torch.as_tensor(x0, dtype=torch.float64))

    def record(i: int) -> None:
        est[i] = estimator.x[:d].numpy()
        cov[i] = estimator.P[:d, :d].numpy()
        std[i] = np.sqrt(np.clip(np.diagonal(cov[i]), 0.0, None))
        if estimator.n > d:
            extra.append(estimator.x[d:].numpy().copy())

    record(0)
    us, ys = torch.from_numpy(ep.torque), torch.from_numpy(ep.measurement)
    for k in range(n):
        t0 = time.perf_counter()
        estimator.step(us[k], ys[k + 1])
        upd[k] = time.perf_counter() - t0
        record(k + 1)
    return EstimationTrace(kind, est, std, cov, upd, estimator.skipped, np.asarray(extra) if extra else np.zeros((0, 0)))
