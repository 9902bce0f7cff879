"""The estimator stage: online filters sharing one interface (no rclpy here)."""
from . import armax_tvkf as _armax_tvkf  # noqa: F401  (registers the "armax" kind in ESTIMATORS)
from .base import Estimator, HealthCounters, StepResult
from .design import SteadyStateDesign, care_design, dare_design, model_design
from .ekf import ExtendedKalmanFilter
from .factory import ESTIMATORS, build_estimator, register_estimator
from .kalman import KalmanFilter
from .multirate import Trace, is_correction_step, run
from .particle import ParticleFilter
from .ukf import UnscentedKalmanFilter

__all__ = [
    "ESTIMATORS",
    "Estimator",
    "ExtendedKalmanFilter",
    "HealthCounters",
    "KalmanFilter",
    "ParticleFilter",
    "SteadyStateDesign",
    "StepResult",
    "Trace",
    "UnscentedKalmanFilter",
    "build_estimator",
    "care_design",
    "dare_design",
    "is_correction_step",
    "model_design",
    "register_estimator",
    "run",
]
