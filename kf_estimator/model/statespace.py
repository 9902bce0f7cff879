"""The identified linear model every estimator runs on.

A :class:`StateSpaceModel` is the in-memory form of one model file
(``kf_estimator/model/v1``, see :mod:`kf_estimator.model.model_file`)::

    discrete   (Ts > 0):  x[k+1] = A x[k] + B u[k] + G w[k]      y[k] = C x[k] + D u[k] + v[k]
    continuous (Ts None): dx/dt  = A x(t) + B u(t) + G w(t)      y(t) = C x(t) + D u(t) + v(t)

Shapes: n states, m inputs, p outputs; A (n, n), B (n, m), C (p, n), D (p, m).

Noise comes in one (or both) of two forms:

* innovations form (MATLAB ``idss``): ``K`` (n, p) and ``noise_variance`` (p, p), meaning
  ``w = v = e`` with ``G = K`` and ``Q = R = N = noise_variance``;
* process / measurement form: ``Q`` (g, g), ``R`` (p, p), optional cross covariance
  ``N`` (g, p) = E[w v'], optional noise input matrix ``G`` (n, g), identity by default.

For continuous models Q, R, N are spectral densities (units^2 s); for discrete models
they are per-sample covariances.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

FORMAT = "kf_estimator/model/v1"


@dataclass(frozen=True)
class Signal:
    """A named model input or output with its physical unit (e.g. ``"rad/s"``)."""

    name: str
    unit: str = ""


@dataclass
class Parameter:
    """A named (grey-box or polynomial) model parameter with its uncertainty and bounds."""

    name: str
    value: float
    std: float | None = None
    min: float = -np.inf
    max: float = np.inf
    fixed: bool = False


@dataclass(frozen=True)
class NoiseModel:
    """Noise in process / measurement form, in the model's own time domain.

    G (n, g), Q (g, g), R (p, p), N (g, p) with E[w w'] = Q, E[v v'] = R, E[w v'] = N.
    """

    G: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    N: np.ndarray


class SystemSizes:
    """n, m, p of anything with matrices A (n, n), B (n, m), C (p, n)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray

    @property
    def n(self) -> int:
        """Number of states."""
        return int(self.A.shape[0])

    @property
    def m(self) -> int:
        """Number of inputs."""
        return int(self.B.shape[1])

    @property
    def p(self) -> int:
        """Number of outputs."""
        return int(self.C.shape[0])


@dataclass
class StateSpaceModel(SystemSizes):
    """Linear state-space model with noise description (see module docstring)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    Ts: float | None = None
    K: np.ndarray | None = None
    noise_variance: np.ndarray | None = None
    Q: np.ndarray | None = None
    R: np.ndarray | None = None
    N: np.ndarray | None = None
    G: np.ndarray | None = None
    x0: np.ndarray | None = None
    P0: np.ndarray | None = None
    inputs: list[Signal] = field(default_factory=list)
    outputs: list[Signal] = field(default_factory=list)
    name: str = "model"
    parameters: list[Parameter] = field(default_factory=list)
    polynomial: dict[str, Any] | None = None
    provenance: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for key in ("A", "B", "C", "D", "K", "noise_variance", "Q", "R", "N", "G", "P0"):
            value = getattr(self, key)
            if value is not None:
                setattr(self, key, np.atleast_2d(np.asarray(value, dtype=float)))
        if self.x0 is not None:
            self.x0 = np.asarray(self.x0, dtype=float).reshape(-1)
        if not self.inputs:
            self.inputs = [Signal(f"u{i + 1}") for i in range(self.B.shape[1])]
        if not self.outputs:
            self.outputs = [Signal(f"y{i + 1}") for i in range(self.C.shape[0])]

    @property
    def is_discrete(self) -> bool:
        """True for a discrete-time model (``Ts`` set)."""
        return self.Ts is not None

    @property
    def domain(self) -> str:
        """``"discrete"`` or ``"continuous"``."""
        return "discrete" if self.is_discrete else "continuous"

    @property
    def has_innovations_form(self) -> bool:
        """True when the model carries an identified gain ``K`` and ``noise_variance``."""
        return self.K is not None and self.noise_variance is not None

    # -- noise -------------------------------------------------------------------------
    def noise(self) -> NoiseModel:
        """The noise in process / measurement form, in the model's own domain.

        Q/R (and N, G) win when given; otherwise the innovations form is used with
        G = K, Q = R = N = noise_variance (the seed-000 ``kalman(ss(A,[B G],C,[D H]),Q,R,N)``
        construction, whose Kalman gain is the identified K).
        """
        if self.Q is not None and self.R is not None:
            G = self.G if self.G is not None else np.eye(self.n)
            N = self.N if self.N is not None else np.zeros((G.shape[1], self.p))
            return NoiseModel(G=G, Q=self.Q, R=self.R, N=N)
        if self.has_innovations_form:
            nv = self.noise_variance
            return NoiseModel(G=self.K, Q=nv.copy(), R=nv.copy(), N=nv.copy())
        raise ValueError(
            f"model '{self.name}': no noise description: give K and noise_variance, or Q and R"
        )

    def initial_state(self) -> tuple[np.ndarray, np.ndarray]:
        """(x0 (n,), P0 (n, n)): the model's own, else zeros and the identity."""
        x0 = self.x0 if self.x0 is not None else np.zeros(self.n)
        P0 = self.P0 if self.P0 is not None else np.eye(self.n)
        return x0.copy(), P0.copy()

    def with_changes(self, **changes: Any) -> "StateSpaceModel":
        """A copy with the given fields replaced (dataclasses.replace)."""
        return replace(self, **changes)
