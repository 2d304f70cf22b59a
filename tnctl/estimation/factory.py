"""The estimator factory: a kind name and a model in, a ready filter out."""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal, overload

from tnctl.estimation.base import AdaptiveEstimator, Estimator
from tnctl.estimation.config import FILTER_KINDS, EstimatorConfig
from tnctl.estimation.ekf import EKF
from tnctl.estimation.jukf import AdaptiveUKF
from tnctl.estimation.physical import PhysicalAdaptiveUKF
from tnctl.estimation.ukf import UKF
from tnctl.sim.errors import ConfigError

if TYPE_CHECKING:
    from tnctl.sim.dynamics import Dynamics


@overload
def make_estimator(kind: Literal["jukf"], dynamics: Dynamics, config: EstimatorConfig | None = None) -> AdaptiveEstimator: ...
@overload
def make_estimator(kind: str, dynamics: Dynamics, config: EstimatorConfig | None = None) -> Estimator: ...
def make_estimator(kind: str, dynamics: Dynamics, config: EstimatorConfig | None = None) -> Estimator:
    """The estimator `kind` ("ukf", "ekf", "jukf") on `dynamics` (any batched `step(x[B,2n], u[B,m])`).

    The jUKF needs a `TustinNet` (it adapts the net's head) or a rigid-body model (it adapts physical quantities:
    `tnctl.estimation.physical`). Call `reset(x0)` before stepping.
    """
    config = config or EstimatorConfig()
    if kind == "ukf":
        return UKF(dynamics, config)
    if kind == "ekf":
        return EKF(dynamics, config)
    if kind == "jukf":
        if callable(getattr(dynamics, "step_with_params", None)):
            return PhysicalAdaptiveUKF(dynamics, config)
        return AdaptiveUKF(dynamics, config)
    raise ConfigError(f"unknown estimator {kind!r}; valid: {', '.join(FILTER_KINDS)}")
