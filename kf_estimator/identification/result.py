"""What every identification method returns."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from ..model.statespace import StateSpaceModel


@dataclass
class IdentResult:
    """An identified model with what validation, uncertainty and the report need.

    model        the identified model (innovations form; discrete or continuous)
    theta        (d,) free parameter vector the model was estimated through (None if n/a)
    theta_names  names of theta's entries
    covariance   (d, d) covariance of theta from the prediction-error Jacobian (None if n/a)
    rebuild      theta -> model with the same structure (for Monte-Carlo draws), or None
    residuals    (N, p) one-step prediction errors on the estimation data
    criteria     order-selection / sweep tables (list of dict rows) and any other figures
    """

    model: StateSpaceModel
    theta: np.ndarray | None = None
    theta_names: list[str] = field(default_factory=list)
    covariance: np.ndarray | None = None
    rebuild: Callable[[np.ndarray], StateSpaceModel] | None = None
    residuals: np.ndarray | None = None
    criteria: dict[str, Any] = field(default_factory=dict)

    @property
    def std(self) -> np.ndarray | None:
        """Standard deviation of each theta entry (d,), or None."""
        if self.covariance is None:
            return None
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))
