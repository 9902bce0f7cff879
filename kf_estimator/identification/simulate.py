"""Simulation and k-step-ahead prediction of a linear model on recorded data (shared by all validation).

Conventions (MATLAB ``sim`` / ``predict`` / ``pe``): samples t = 0 .. N-1, inputs ``u`` (N, m),
outputs ``y`` (N, p), the state at t = 0 is ``x0`` (the argument, else the model's own ``x0``,
else zeros). Discrete models run at their own Ts; continuous models are sampled with
:func:`kf_estimator.model.discretise.discretise` (zero-order hold, Van Loan noise) at the
data sample time, which must then be passed as ``Ts`` (seconds).

The predictor is the steady-state Kalman (innovations) predictor of the sampled model::

    x(t+1|t) = A x(t|t-1) + B u(t) + K (y(t) - C x(t|t-1) - D u(t))

with the model's identified ``K`` when it has one (discrete innovations form), otherwise the
gain of its process / measurement noise from the discrete algebraic Riccati equation
(:func:`kf_estimator.estimators.design.dare_design`), otherwise K = 0 (pure simulation).

Functions: :func:`simulate` (y (N, p)), :func:`predict` (k-step-ahead yhat (N, p)),
:func:`residuals` (one-step errors e (N, p)), :func:`estimate_initial_state` (x0 (n,) as
MATLAB ``compare`` estimates it), plus the building blocks :func:`predictor_matrices`,
:func:`filter_states` and :func:`free_response`.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.signal import lfilter

from ..estimators.design import dare_design
from ..model.discretise import discretise
from ..model.statespace import StateSpaceModel

#: above this eigenvector condition number the modal (lfilter) fast path is not trusted
MODAL_COND_LIMIT = 1e8


def _2d(a: np.ndarray, N: int | None = None, cols: int | None = None, what: str = "signal") -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.ndim == 1:
        a = a.reshape(-1, 1) if (cols is None or cols == 1) else a.reshape(len(a) if cols else 0, -1)
    if a.ndim != 2 or (cols is not None and a.shape[1] != cols):
        raise ValueError(f"{what}: expected an array of shape (N, {cols}), found shape {a.shape}")
    if N is not None and a.shape[0] != N:
        raise ValueError(f"{what}: expected {N} samples, found {a.shape[0]}")
    return a


def as_discrete(model: StateSpaceModel, Ts: float | None = None) -> StateSpaceModel:
    """The model at the data sample time: discrete models as they are, continuous ones discretised.

    ``Ts`` (seconds) is required for continuous models; for discrete ones it is checked when given.
    """
    if model.is_discrete:
        return model if Ts is None else discretise(model, Ts)
    if Ts is None:
        raise ValueError(
            f"model '{model.name}' is continuous: pass the data sample time Ts (seconds) to sample it"
        )
    return discretise(model, Ts)


def predictor_matrices(model: StateSpaceModel, Ts: float | None = None
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C, D, K) of the discrete innovations predictor of ``model`` sampled at ``Ts``."""
    md = as_discrete(model, Ts)
    if md.K is not None:
        K = md.K
    else:
        try:
            noise = md.noise()
        except ValueError:
            K = np.zeros((md.n, md.p))
        else:
            K = dare_design(md.A, md.C, noise.G, noise.Q, noise.R, noise.N).predictor_gain
    return md.A, md.B, md.C, md.D, K


def filter_states(F: np.ndarray, G: np.ndarray, z: np.ndarray, x0: np.ndarray | None = None) -> np.ndarray:
    """States X (N, n) of ``x(t+1) = F x(t) + G z(t)``, ``x(0) = x0``, for z (N, q), G (n, q).

    Uses the modal form of F with one ``scipy.signal.lfilter`` per mode when F is safely
    diagonalisable, a plain loop otherwise.
    """
    n, N = F.shape[0], z.shape[0]
    x0 = np.zeros(n) if x0 is None else np.asarray(x0, dtype=float).reshape(n)
    if n == 0:
        return np.zeros((N, 0))
    lam, V = np.linalg.eig(F)
    # (matrix products through BLAS: ssest runs them single-threaded, see its threadpool limit;
    # complex einsum here is about ten times slower)
    if np.all(np.isfinite(lam)) and np.linalg.cond(V) < MODAL_COND_LIMIT:
        W = np.linalg.solve(V, G.astype(complex)) @ z.T  # (n, N) modal inputs
        xi0 = np.linalg.solve(V, x0.astype(complex))
        Xi = np.empty((n, N), dtype=complex)
        for i in range(n):
            # xi[t] = lam xi[t-1] + w[t-1], xi[0] = xi0  (b = [0, 1], a = [1, -lam], zi = xi0)
            Xi[i], _ = lfilter([0.0, 1.0], [1.0, -lam[i]], W[i], zi=[xi0[i]])
        return np.ascontiguousarray((V @ Xi).real.T)
    Gz = z @ G.T  # (N, n): input entering at time t
    X = np.empty((N, n))
    x = x0.copy()
    for t in range(N):
        X[t] = x
        x = F @ x + Gz[t]
    return X


def free_response(F: np.ndarray, C: np.ndarray, N: int) -> np.ndarray:
    """Phi (N, p, n) with Phi[t] = C F^t: the output of ``x(t+1) = F x(t)`` is Phi[t] @ x0."""
    n, p = F.shape[0], C.shape[0]
    Phi = np.empty((N, p, n))
    if n == 0 or N == 0:
        return Phi
    lam, V = np.linalg.eig(F)
    if np.all(np.isfinite(lam)) and np.linalg.cond(V) < MODAL_COND_LIMIT:
        powers = np.empty((N, n), dtype=complex)
        powers[0] = 1.0
        powers[1:] = lam[None, :]
        powers = np.cumprod(powers, axis=0)  # lam^t, (N, n)
        CVt = powers[:, None, :] * (C @ V)[None, :, :]  # (N, p, n)
        return (CVt.reshape(N * p, n) @ np.linalg.inv(V)).real.reshape(N, p, n)
    M = C.copy()
    for t in range(N):
        Phi[t] = M
        M = M @ F
    return Phi


def _x0(model: StateSpaceModel, x0: np.ndarray | None) -> np.ndarray:
    if x0 is not None:
        x0 = np.asarray(x0, dtype=float).reshape(-1)
        if x0.size != model.n:
            raise ValueError(f"initial state x0: expected {model.n} entries, found {x0.size}")
        return x0
    return model.x0.copy() if model.x0 is not None else np.zeros(model.n)


def simulate(model: StateSpaceModel, u: np.ndarray, x0: np.ndarray | None = None,
             Ts: float | None = None) -> np.ndarray:
    """Noise-free simulated output y (N, p) for inputs u (N, m) from state x0 (n,) at t = 0.

    Continuous models are sampled (ZOH) at ``Ts`` seconds, which is then required.
    """
    md = as_discrete(model, Ts)
    u = _2d(u, cols=model.m, what="simulate: inputs u")
    X = filter_states(md.A, md.B, u, _x0(model, x0))
    return X @ md.C.T + u @ md.D.T


def residuals(model: StateSpaceModel, u: np.ndarray, y: np.ndarray, x0: np.ndarray | None = None,
              Ts: float | None = None) -> np.ndarray:
    """One-step prediction errors e (N, p) = y - y(t|t-1) of the innovations predictor (MATLAB ``pe``)."""
    return _2d(y, cols=model.p, what="residuals: outputs y") - predict(model, u, y, 1, x0=x0, Ts=Ts)


def predict(model: StateSpaceModel, data_u: np.ndarray, data_y: np.ndarray, k: int | float,
            x0: np.ndarray | None = None, Ts: float | None = None) -> np.ndarray:
    """k-step-ahead predicted output yhat (N, p): yhat[t] = y(t | t-k) (MATLAB ``predict``).

    data_u (N, m), data_y (N, p); ``k`` >= 1 samples, ``k = inf`` is pure simulation. The
    first k-1 samples, which have no measurement k steps back, are predicted from x0 at t = 0.
    """
    if not (k >= 1):
        raise ValueError(f"prediction horizon k must be >= 1 sample (or inf), found {k!r}")
    A, B, C, D, K = predictor_matrices(model, Ts)
    u = _2d(data_u, cols=model.m, what="predict: inputs u")
    y = _2d(data_y, N=u.shape[0], cols=model.p, what="predict: outputs y")
    x0v = _x0(model, x0)
    if math.isinf(k):
        return filter_states(A, B, u, x0v) @ C.T + u @ D.T
    k = int(k)
    X = filter_states(A - K @ C, np.hstack([B - K @ D, K]), np.hstack([u, y]), x0v)  # x(t|t-1)
    Bu = u @ B.T
    for _ in range(k - 1):  # x(t|t-j-1) = A x(t-1|t-j-1) + B u(t-1); x(0|.) = x0
        Xn = np.empty_like(X)
        Xn[0] = x0v
        Xn[1:] = X[:-1] @ A.T + Bu[:-1]
        X = Xn
    return X @ C.T + u @ D.T


def estimate_initial_state(model: StateSpaceModel, u: np.ndarray, y: np.ndarray, k: int | float = math.inf,
                           Ts: float | None = None) -> np.ndarray:
    """x0 (n,) minimising the k-step prediction error on (u, y) (MATLAB ``compare``'s ``'e'``).

    ``k = inf`` fits the simulation (output error), ``k = 1`` the one-step predictor. Linear
    least squares: the output is affine in x0, yhat = yhat(x0 = 0) + Phi x0. Each output's errors
    are weighted by the inverse of its spread, so x0 minimises the sum of the outputs' normalised
    errors (what the mean fit % measures) whatever the units: unweighted, the output with the
    largest numbers would set x0 alone and spoil the others' fits.
    """
    u = _2d(u, cols=model.m, what="estimate_initial_state: inputs u")
    y = _2d(y, N=u.shape[0], cols=model.p, what="estimate_initial_state: outputs y")
    zero = np.zeros(model.n)
    E = y - predict(model, u, y, k, x0=zero, Ts=Ts)
    A, B, C, D, K = predictor_matrices(model, Ts)
    if math.isinf(k):
        Phi = free_response(A, C, u.shape[0])
    else:  # x0 enters through the predictor for the first step, then open loop over k-1 steps
        Phi1 = free_response(A - K @ C, C, u.shape[0])
        if int(k) == 1:
            Phi = Phi1
        else:
            Phi = np.stack([predict(model, np.zeros_like(u), np.zeros_like(y), k, x0=e, Ts=Ts)
                            for e in np.eye(model.n)], axis=2)
    spread = np.std(y, axis=0)
    w = 1.0 / np.where(spread > 0, spread, 1.0)
    return np.linalg.lstsq((Phi * w[None, :, None]).reshape(-1, model.n), (E * w).ravel(), rcond=None)[0]
