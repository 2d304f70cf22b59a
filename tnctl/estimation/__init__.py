"""State estimation from measured joint angles: UKF, EKF and the adaptive UKF (state + the Tustin-Net's head),
in torch float64 on any batched model; sigma points, the unscented transform and an RTS smoother."""

from tnctl.estimation.base import Estimator, MeasurementRejected
from tnctl.estimation.config import EstimatorConfig
from tnctl.estimation.ekf import EKF
from tnctl.estimation.factory import make_estimator
from tnctl.estimation.jukf import AdaptiveUKF
from tnctl.estimation.ukf import UKF
from tnctl.estimation.update import position_update

__all__ = ["EKF", "UKF", "AdaptiveUKF", "Estimator", "EstimatorConfig", "MeasurementRejected", "make_estimator", "position_update"]
