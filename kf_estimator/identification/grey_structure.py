"""The grey-box model structure (MATLAB ``idgrey``): named bounded parameters and a matrix function.

A :class:`GreyStructure` holds named scalar parameters (initial value, min, max, fixed; the
project's :class:`~kf_estimator.model.statespace.Parameter`) and a function of them, by name,
returning either

* ``(A, B, C, D, K)``: the innovations form directly, or
* ``(A, B, C, D, Rw, Ry)``: process noise covariance Rw (n, n, entering every state) and
  measurement noise covariance Ry (p, p); K is then the stationary Kalman gain
  (:func:`kalman_innovations`), and K = 0 when ``norm(Rw, inf) < 1e-12``.

The structures (:mod:`kf_estimator.identification.structures`) build it and
:func:`kf_estimator.identification.greybox.greyest` estimates its free parameters.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..estimators.design import care_design, dare_design
from ..model.statespace import Parameter, Signal, StateSpaceModel
from .errors import IdentificationError

Matrices = tuple[np.ndarray, ...]


@dataclass
class GreyStructure:
    """A parameterised linear model (see module docstring).

    name               registry name / model name
    parameters         initial guesses with bounds and fixed flags (order = theta order)
    matrices           {parameter name: value} -> (A, B, C, D, K) or (A, B, C, D, Rw, Ry)
    domain             "continuous" or "discrete"
    Ts                 sample time in seconds (discrete structures only)
    x0                 fixed initial state (n,), zeros when None
    output_covariance  (p, p) prediction-error weighting Lambda, estimated when None
    inputs, outputs    signal names / units of the model
    """

    name: str
    parameters: list[Parameter]
    matrices: Callable[[dict[str, float]], Matrices]
    domain: str = "continuous"
    Ts: float | None = None
    x0: np.ndarray | None = None
    output_covariance: np.ndarray | None = None
    inputs: list[Signal] = field(default_factory=list)
    outputs: list[Signal] = field(default_factory=list)
    description: str = ""

    def __post_init__(self) -> None:
        if self.domain not in ("continuous", "discrete"):
            raise IdentificationError(f"grey structure '{self.name}': domain must be 'continuous' or 'discrete', "
                                      f"found {self.domain!r}")
        if self.domain == "discrete" and not (self.Ts and self.Ts > 0):
            raise IdentificationError(f"grey structure '{self.name}': a discrete structure needs Ts > 0 seconds, "
                                      f"found {self.Ts!r}")
        if self.domain == "continuous":
            self.Ts = None
        names = [p.name for p in self.parameters]
        if len(set(names)) != len(names):
            raise IdentificationError(f"grey structure '{self.name}': duplicate parameter names in {names}")
        for p in self.parameters:
            if not (p.min <= p.value <= p.max):
                raise IdentificationError(
                    f"grey structure '{self.name}': parameter '{p.name}' initial value {p.value} "
                    f"outside [{p.min}, {p.max}]"
                )

    @property
    def names(self) -> list[str]:
        """All parameter names."""
        return [p.name for p in self.parameters]

    @property
    def free(self) -> np.ndarray:
        """Boolean mask (d_all,) of the parameters to estimate."""
        return np.array([not p.fixed for p in self.parameters], dtype=bool)

    def values(self) -> np.ndarray:
        """Initial values of all parameters (d_all,)."""
        return np.array([p.value for p in self.parameters], dtype=float)

    def model(self, values: np.ndarray, noise_variance: np.ndarray | None = None,
              name: str | None = None) -> StateSpaceModel:
        """The innovations-form model at all-parameter vector ``values`` (d_all,)."""
        mats = self.matrices(dict(zip(self.names, (float(v) for v in values))))
        if len(mats) == 5:
            A, B, C, D, K = (np.atleast_2d(np.asarray(m, dtype=float)) for m in mats)
            nv = np.eye(C.shape[0]) if noise_variance is None else noise_variance
        elif len(mats) == 6:
            A, B, C, D, Rw, Ry = (np.atleast_2d(np.asarray(m, dtype=float)) for m in mats)
            K, nv_design = kalman_innovations(A, C, Rw, Ry, self.domain)
            nv = nv_design if noise_variance is None else noise_variance
        else:
            raise IdentificationError(
                f"grey structure '{self.name}': matrices() must return (A, B, C, D, K) or "
                f"(A, B, C, D, Rw, Ry), found a tuple of {len(mats)}"
            )
        params = [Parameter(p.name, float(v), None, p.min, p.max, p.fixed) for p, v in zip(self.parameters, values)]
        return StateSpaceModel(A=A, B=B, C=C, D=D, Ts=self.Ts, K=K, noise_variance=nv,
                               x0=None if self.x0 is None else np.asarray(self.x0, dtype=float),
                               inputs=list(self.inputs), outputs=list(self.outputs),
                               name=name or self.name, parameters=params)


def kalman_innovations(A: np.ndarray, C: np.ndarray, Rw: np.ndarray, Ry: np.ndarray,
                       domain: str) -> tuple[np.ndarray, np.ndarray]:
    """(K (n, p), innovation covariance (p, p)) of the stationary Kalman filter for noise Rw, Ry.

    Continuous: K = P C' Ry^-1 from the CARE (:func:`~kf_estimator.estimators.design.care_design`),
    innovation spectral density Ry. Discrete: predictor gain K = A P C' (C P C' + Ry)^-1 from the
    DARE (:func:`~kf_estimator.estimators.design.dare_design`), innovation covariance C P C' + Ry.
    K = 0 when norm(Rw, inf) < 1e-12.
    """
    n, p = A.shape[0], C.shape[0]
    if np.max(np.abs(Rw)) < 1e-12:
        return np.zeros((n, p)), Ry.copy()
    if domain == "continuous":
        return care_design(A, C, np.eye(n), Rw, Ry).predictor_gain, Ry.copy()
    design = dare_design(A, C, np.eye(n), Rw, Ry)
    return design.predictor_gain, design.S
