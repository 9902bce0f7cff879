"""Build an estimator by name: ``build_estimator("kalman" | "ekf" | "ukf" | "pf", model, ...)``.

The registry :data:`ESTIMATORS` maps a kind to an :class:`EstimatorKind` (constructor and the
options it accepts); other modules add theirs with :func:`register_estimator` (e.g. the ARMAX
estimator). Options common to every model-based kind: ``Q``, ``R``, ``N`` (diagonal list or full
matrix, in the model's own domain), ``x0``, ``P0``.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ..model.statespace import StateSpaceModel
from .base import Estimator, EstimatorConfigError
from .ekf import ExtendedKalmanFilter
from .kalman import KalmanFilter
from .particle import ParticleFilter
from .ukf import UnscentedKalmanFilter

COMMON_OPTIONS = ("Q", "R", "N", "x0", "P0")


@dataclass(frozen=True)
class EstimatorKind:
    """``build(model, prediction_period, **options) -> Estimator`` and the option names it accepts."""

    build: Callable[..., Estimator]
    options: tuple[str, ...]
    description: str = ""


ESTIMATORS: dict[str, EstimatorKind] = {
    "kalman": EstimatorKind(KalmanFilter, COMMON_OPTIONS + ("steady_state", "use_model_gain", "freeze_tol"),
                            "linear Kalman filter (time-varying, steady-state or the model's gain)"),
    "ekf": EstimatorKind(ExtendedKalmanFilter, COMMON_OPTIONS, "extended Kalman filter"),
    "ukf": EstimatorKind(UnscentedKalmanFilter, COMMON_OPTIONS + ("alpha", "beta", "kappa"),
                         "unscented Kalman filter"),
    "pf": EstimatorKind(ParticleFilter, COMMON_OPTIONS + ("particles", "seed", "resample_threshold", "regularisation",
                                                        "proposal"),
                        "particle filter"),
}


def register_estimator(kind: str, build: Callable[..., Estimator], options: tuple[str, ...] | list[str],
                       description: str = "", replace: bool = False) -> None:
    """Add an estimator kind to :data:`ESTIMATORS` (ValueError if the name is taken and not ``replace``)."""
    if not replace and kind in ESTIMATORS:
        raise EstimatorConfigError(f"estimator kind '{kind}' is already registered")
    ESTIMATORS[kind] = EstimatorKind(build, tuple(options), description)


def build_estimator(kind: str, model: StateSpaceModel, prediction_period: float | None = None,
                    **options: Any) -> Estimator:
    """The estimator ``kind`` on ``model`` at ``prediction_period`` seconds (default: the model's Ts).

    Unknown kinds or options raise ValueError naming them and the allowed ones.
    """
    if kind not in ESTIMATORS:
        raise EstimatorConfigError(f"estimator kind '{kind}': unknown (allowed: {sorted(ESTIMATORS)})")
    entry = ESTIMATORS[kind]
    unknown = sorted(set(options) - set(entry.options))
    if unknown:
        raise EstimatorConfigError(
            f"estimator '{kind}': unknown option{'s' if len(unknown) > 1 else ''} {unknown} "
            f"(allowed: {sorted(entry.options)})"
        )
    return entry.build(model, prediction_period, **options)
