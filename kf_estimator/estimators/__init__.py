"""The estimator stage: online filters sharing one interface (no rclpy here)."""
from .base import Estimator, HealthCounters, StepResult

__all__ = ["Estimator", "HealthCounters", "StepResult"]
