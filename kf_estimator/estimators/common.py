"""What every model-based estimator needs before its first step: the discrete system it runs on.

:func:`discrete_system` turns a :class:`~kf_estimator.model.statespace.StateSpaceModel`
(discrete or continuous) plus user overrides into a :class:`DiscreteSystem`::

    x(k+1) = A x(k) + B u(k) + G w(k)        y(k) = C x(k) + D u(k) + v(k)
    E[w w'] = Q (g, g),  E[v v'] = R (p, p),  E[w v'] = N (g, p)

at the prediction period ``Ts`` (seconds). Continuous models are sampled by
:func:`kf_estimator.model.discretise.discretise` (zero-order hold + Van Loan).

Overrides (the factory's ``Q``, ``R``, ``N``, ``x0``, ``P0``) are given in the model's own
domain (spectral densities for continuous models) and replace the model's noise description
*before* sampling. ``Q`` may be (g, g) for the model's noise input G, or (n, n) meaning G = I.
Overriding ``Q`` or ``R`` without ``N`` sets the cross covariance to zero (the identified
correlation of an innovations model no longer matches a changed Q or R).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..linalg import sym
from ..model.discretise import discretise
from ..model.statespace import StateSpaceModel, SystemSizes
from .base import Estimator, EstimatorConfigError
from .design import dare_design


@dataclass(frozen=True)
class DiscreteSystem(SystemSizes):
    """The sampled model an estimator runs on (shapes in the module docstring).

    ``K`` (n, p) is the model's own innovations gain when it has one in this (discrete)
    domain, else None. ``x0`` (n,), ``P0`` (n, n): initial prior x(0|-1), P(0|-1); without a
    P0 from the model or an override, P0 is the DARE steady-state prior (:func:`stationary_prior`).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    G: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    N: np.ndarray
    K: np.ndarray | None
    x0: np.ndarray
    P0: np.ndarray
    Ts: float
    name: str

    @property
    def g(self) -> int:
        return int(self.G.shape[1])

    @property
    def correlated(self) -> bool:
        """True when the cross covariance N is not zero."""
        return bool(np.any(self.N != 0.0))


def as_matrix(key: str, value: object, rows: int, cols: int) -> np.ndarray:
    """A (rows, cols) float matrix from ``value``; a flat list of ``rows`` numbers means a diagonal.

    Raises ValueError naming ``key``, the expected shape and what was found.
    """
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise EstimatorConfigError(
            f"option '{key}': expected a {rows} x {cols} matrix of numbers, found {value!r:.80}") from None
    if a.ndim == 0 and rows == cols == 1:
        a = a.reshape(1, 1)
    elif a.ndim == 1 and rows == cols and a.size == rows:
        a = np.diag(a)
    if a.shape != (rows, cols):
        extra = f" (or a list of {rows} diagonal entries)" if rows == cols else ""
        raise EstimatorConfigError(f"option '{key}': expected a {rows} x {cols} matrix{extra}, found shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise EstimatorConfigError(f"option '{key}': entries must be finite, found {a.tolist()}")
    return a


def as_vector(key: str, value: object, length: int) -> np.ndarray:
    """A (length,) float vector; raises ValueError naming ``key`` on a wrong shape or non-finite entry."""
    try:
        a = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise EstimatorConfigError(f"option '{key}': expected {length} numbers, found {value!r:.80}") from None
    if a.size != length:
        raise EstimatorConfigError(f"option '{key}': expected {length} numbers, found {a.size}")
    if not np.all(np.isfinite(a)):
        raise EstimatorConfigError(f"option '{key}': entries must be finite, found {a.tolist()}")
    return a


def check_psd(key: str, M: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """``M`` symmetrised; ValueError naming ``key`` unless symmetric positive semi-definite."""
    scale = max(1.0, float(np.max(np.abs(M)))) if M.size else 1.0
    asym = float(np.max(np.abs(M - M.T))) if M.size else 0.0
    if asym > tol * scale:
        raise EstimatorConfigError(f"option '{key}': expected a symmetric matrix, found asymmetry {asym:.3g}")
    S = sym(M)
    if S.size:
        low = float(np.min(np.linalg.eigvalsh(S)))
        if low < -tol * scale:
            raise EstimatorConfigError(
                f"option '{key}': expected a positive semi-definite covariance, found smallest eigenvalue {low:.6g}"
            )
    return S


def with_overrides(model: StateSpaceModel, Q: object = None, R: object = None, N: object = None,
                   x0: object = None, P0: object = None) -> StateSpaceModel:
    """``model`` with its noise and initial state replaced by the given overrides (validated)."""
    changes: dict[str, object] = {}
    if Q is not None or R is not None or N is not None:
        noise = model.noise()
        G = noise.G
        if Q is not None:
            Qa = np.asarray(Q, dtype=float)
            g_in = G.shape[1]
            if g_in != model.n and (Qa.shape == (model.n, model.n) or (Qa.ndim == 1 and Qa.size == model.n)):
                G = np.eye(model.n)
            g = G.shape[1]
            try:
                Qm = as_matrix("Q", Q, g, g)
            except ValueError:
                if Qa.shape in ((g, g), (g,)) or Qa.ndim == 0:
                    raise
                raise EstimatorConfigError(
                    f"option 'Q': expected {g} x {g} (the model's noise input G is {model.n} x {g}), "
                    f"{model.n} x {model.n} (then G = I), or a list of diagonal entries; found shape {Qa.shape}"
                ) from None
            Qm = check_psd("Q", Qm)
        else:
            Qm = noise.Q
        Rm = check_psd("R", as_matrix("R", R, model.p, model.p)) if R is not None else noise.R
        if N is not None:
            Nm = as_matrix("N", N, G.shape[1], model.p)
        elif Q is None and R is None:
            Nm = noise.N
        else:
            Nm = np.zeros((G.shape[1], model.p))
        joint = np.block([[Qm, Nm], [Nm.T, Rm]])
        check_psd("N", joint)
        changes.update(G=G, Q=Qm, R=Rm, N=Nm)
    if x0 is not None:
        changes["x0"] = as_vector("x0", x0, model.n)
    if P0 is not None:
        changes["P0"] = check_psd("P0", as_matrix("P0", P0, model.n, model.n))
    return model.with_changes(**changes) if changes else model


def discrete_system(model: StateSpaceModel, prediction_period: float | None = None,
                    **overrides: object) -> DiscreteSystem:
    """The :class:`DiscreteSystem` of ``model`` at ``prediction_period`` seconds.

    ``prediction_period`` defaults to the model's Ts; a continuous model needs it.
    ``overrides``: Q, R, N, x0, P0 (see module docstring).
    """
    if prediction_period is None:
        if not model.is_discrete:
            raise EstimatorConfigError(
                f"model '{model.name}' is continuous: give prediction_period (seconds) to sample it"
            )
        prediction_period = model.Ts
    md = with_overrides(model, **overrides)
    K = md.K if (md.is_discrete and md.K is not None) else None
    md = discretise(md, float(prediction_period))
    noise = md.noise()
    x0, P0 = md.initial_state()
    if md.P0 is None:
        P0 = stationary_prior(md.A, md.C, noise.G, noise.Q, noise.R, noise.N, P0)
    return DiscreteSystem(
        A=md.A, B=md.B, C=md.C, D=md.D, G=noise.G, Q=noise.Q, R=noise.R, N=noise.N, K=K,
        x0=x0, P0=P0, Ts=float(md.Ts), name=md.name,
    )


def stationary_prior(A: np.ndarray, C: np.ndarray, G: np.ndarray, Q: np.ndarray, R: np.ndarray,
                     N: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Default P(0|-1) (n, n) when the model gives no P0: the steady-state prior covariance of
    the DARE, so the filter starts at the uncertainty it would settle to (an identity P0 is
    meaningless on a badly scaled model such as seed 000's, C ~ 850). ``fallback`` (usually the
    identity) when the DARE has no stabilising solution."""
    try:
        return dare_design(A, C, G, Q, R, N).P.copy()
    except (ValueError, np.linalg.LinAlgError):
        return fallback


def forecast_inputs(u: np.ndarray, horizon: int, m: int) -> np.ndarray:
    """Inputs (horizon, m) for a forecast: ``u`` (m,) held, or given per step (horizon, m)."""
    if horizon < 0:
        raise EstimatorConfigError(f"forecast horizon must be >= 0 steps, found {horizon}")
    U = np.asarray(u, dtype=float)
    if U.ndim <= 1:
        U = np.broadcast_to(U.reshape(m), (max(horizon, 1), m))
    if U.shape != (max(horizon, 1), m) and U.shape != (horizon, m):
        raise EstimatorConfigError(f"forecast inputs: expected shape ({m},) or ({horizon}, {m}), found {U.shape}")
    return U


def linear_forecast(A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray, x: np.ndarray,
                    U: np.ndarray) -> np.ndarray:
    """Outputs (horizon, p) of ``x+ = A x + B u``, ``y = C x + D u`` from state ``x`` (n,) with the
    inputs ``U`` (horizon, m) (from :func:`forecast_inputs`)."""
    out = np.empty((U.shape[0], C.shape[0]))
    for i in range(U.shape[0]):
        out[i] = C @ x + D @ U[i]
        x = A @ x + B @ U[i]
    return out


class ModelBasedEstimator(Estimator):
    """An estimator running on the :class:`DiscreteSystem` of a state-space model (KF, EKF, UKF, PF).

    Holds the sampled system (``system``; shapes n, m, p; prediction period ``Ts`` in seconds),
    its matrices as ``_A, _B, _C, _D, _G, _Q, _R, _N``, ``_corr`` (N != 0), ``_has_D`` (D != 0)
    and ``_GQG`` = G Q G' (n, n), exactly symmetric.
    """

    system: DiscreteSystem

    def __init__(self, model: StateSpaceModel, prediction_period: float | None = None,
                 Q: object = None, R: object = None, N: object = None, x0: object = None,
                 P0: object = None) -> None:
        super().__init__()
        sys = discrete_system(model, prediction_period, Q=Q, R=R, N=N, x0=x0, P0=P0)
        self.system = sys
        self.n, self.m, self.p, self.Ts = sys.n, sys.m, sys.p, sys.Ts
        self._A, self._B, self._C, self._D, self._G = sys.A, sys.B, sys.C, sys.D, sys.G
        self._Q, self._R, self._N = sys.Q, sys.R, sys.N
        self._corr = sys.correlated
        self._has_D = bool(np.any(sys.D != 0.0))
        self._GQG = sym(sys.G @ sys.Q @ sys.G.T)

    def _initial_state(self, x0: np.ndarray | None, P0: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """(x0 (n,), P0 (n, n)): copies of the given prior, or of the system's where not given."""
        x = self.system.x0 if x0 is None else np.asarray(x0, dtype=float).reshape(self.n)
        P = self.system.P0 if P0 is None else np.asarray(P0, dtype=float).reshape(self.n, self.n)
        return x.copy(), P.copy()
