"""Unscented Kalman filter with scaled sigma points and a robust covariance square root.

Noise is additive as in the EKF (``x+ = f(x, u) + G w``, ``y = h(x, u) + v``, E[wv'] = N).
Sigma points of dimension L (scaled unscented transform, Wan & van der Merwe)::

    lambda = alpha^2 (L + kappa) - L,   chi = x, x +/- sqrt((L + lambda) P) columns
    Wm0 = lambda / (L + lambda),  Wc0 = Wm0 + 1 - alpha^2 + beta,  Wi = 1 / (2 (L + lambda))

Defaults ``alpha = 1, beta = 2, kappa = 0`` (lambda = 0, Wm0 = 0, all weights >= 0). Why not
MATLAB's alpha = 1e-3: for a 7-state model it gives Wm0 ~ -7e6, so every mean and covariance is
a difference of numbers ~1e7 times larger than the result (about 1e-9 relative rounding left)
and a covariance that can lose positive semi-definiteness; for linear(ised) models all choices
are exact, and alpha = 1 spreads the points over the 1-sigma ellipsoid scaled by sqrt(L), a
reasonable probe of mild nonlinearity. Pass alpha=1e-3 for MATLAB's spread.

Square root: Cholesky, and on failure (PSD-but-singular covariance, e.g. an innovations model
whose covariance converges to zero) the pivoted, rank-revealing Cholesky
(:func:`kf_estimator.estimators.design.robust_sqrt`; any factor S S' = P is a valid spread).

Correlated noise is handled exactly for additive noise: the correction updates the augmented
z = [x; w] (dimension n + g) jointly, from the prior [x; 0], [[P, 0], [0, Q]] and its cross
covariance with y, [Pxy; N] (so w(k|k) has mean ``N S^-1 e``, covariance ``Q - N S^-1 N'`` and
cross covariance ``-M N'`` with x(k|k)); the time update then propagates sigma points of z.
"""
from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from ..linalg import inverse_spd, robust_sqrt, sym, sym_inplace
from ..model.statespace import StateSpaceModel
from .base import EstimatorConfigError, StepResult
from .common import ModelBasedEstimator, forecast_inputs

Function = Callable[[np.ndarray, np.ndarray], np.ndarray]


def sigma_weights(L: int, alpha: float, beta: float, kappa: float) -> tuple[np.ndarray, np.ndarray, float]:
    """(Wm (2L+1,), Wc (2L+1,), L + lambda) of the scaled unscented transform."""
    lam = alpha * alpha * (L + kappa) - L
    c = L + lam
    if not c > 0:
        raise EstimatorConfigError(f"option 'alpha'/'kappa': need alpha^2 (L + kappa) > 0 for L = {L}, found {c:.3g}")
    Wm = np.full(2 * L + 1, 0.5 / c)
    Wc = Wm.copy()
    Wm[0] = lam / c
    Wc[0] = lam / c + 1.0 - alpha * alpha + beta
    return Wm, Wc, c


def sigma_points(x: np.ndarray, P: np.ndarray, c: float, out: np.ndarray | None = None) -> np.ndarray:
    """Sigma points (2L+1, L) of mean x (L,) and covariance P (L, L) with spread factor c = L + lambda,
    written into ``out`` (2L+1, L) when given."""
    St = robust_sqrt(c * P).T
    L = x.shape[0]
    X = np.empty((2 * L + 1, L)) if out is None else out
    X[0] = x
    np.add(x, St, out=X[1:L + 1])
    np.subtract(x, St, out=X[L + 1:])
    return X


def on_points(fn: Callable, X: np.ndarray, u: np.ndarray, vectorized: bool, k: int) -> np.ndarray:
    """A user function of one point (x (n,), u (m,)), or of points (``vectorized``), applied to the
    points X (N, n): (N, k)."""
    if vectorized:
        return np.asarray(fn(X, u), dtype=float).reshape(X.shape[0], k)
    return np.array([np.asarray(fn(x, u), dtype=float).reshape(-1) for x in X]).reshape(X.shape[0], k)


class UnscentedKalmanFilter(ModelBasedEstimator):
    """UKF (module docstring). ``f``/``h`` default to the sampled linear model; user functions take one
    point (x (n,), u (m,)) unless ``vectorized=True`` (then x is (k, n) and they return (k, n)/(k, p))."""

    def __init__(self, model: StateSpaceModel, prediction_period: float | None = None,
                 f: Function | None = None, h: Function | None = None, vectorized: bool = False,
                 alpha: float = 1.0, beta: float = 2.0, kappa: float = 0.0,
                 Q: object = None, R: object = None, N: object = None, x0: object = None, P0: object = None) -> None:
        super().__init__(model, prediction_period, Q=Q, R=R, N=N, x0=x0, P0=P0)
        sys = self.system
        for key, value in (("alpha", alpha), ("beta", beta), ("kappa", kappa)):
            if not np.isfinite(value):
                raise EstimatorConfigError(f"option '{key}': expected a finite number, found {value!r}")
        if not alpha > 0:
            raise EstimatorConfigError(f"option 'alpha': expected a number > 0, found {alpha!r}")
        self.alpha, self.beta, self.kappa = float(alpha), float(beta), float(kappa)
        n, A, C, G = self.n, sys.A, sys.C, sys.G
        # _f / _h: points (k, n) -> (k, n) / (k, p); _fz: points of z = [x; w] (k, n + g) -> f(x, u) + G w.
        # The default linear ones need no reshaping, and _fz is then one product with [A G]'. (ndarray.dot
        # throughout the step: its call overhead is below that of @, which dominates on these small arrays.)
        # They are bound methods (as cheap to call as closures, and they pickle and deep-copy with the
        # filter: a UKF pickles whenever the user's functions do).
        self._At, self._AGt, self._Ct, self._Gt = A.T, np.hstack([A, G]).T, C.T, G.T
        self._user_f, self._user_h, self._vectorized = f, h, vectorized
        self._f: Function = self._linear_f if f is None else self._points_f
        self._fz: Function = self._linear_fz if f is None else self._points_fz
        self._h: Function = self._linear_h if h is None else self._points_h
        self._w_n = sigma_weights(n, self.alpha, self.beta, self.kappa)
        self._Wc_col = self._w_n[1][:, None]                 # (2n+1, 1)
        self._X = np.empty((2 * n + 1, n))                   # sigma points of x, reused every call
        if self._corr:
            L = n + sys.g
            self._w_aug = sigma_weights(L, self.alpha, self.beta, self.kappa)
            self._Z = np.empty((2 * L + 1, L))               # sigma points of z
            self._z_prior, self._Pz_prior = np.zeros(L), np.zeros((L, L))   # [x; 0], [[P, 0], [0, Q]]
            self._Pz_prior[n:, n:] = sym(sys.Q)
        self.reset()

    def _linear_f(self, X: np.ndarray, u: np.ndarray) -> np.ndarray:
        return X.dot(self._At) + self._B.dot(u)

    def _linear_fz(self, Z: np.ndarray, u: np.ndarray) -> np.ndarray:
        return Z.dot(self._AGt) + self._B.dot(u)

    def _linear_h(self, X: np.ndarray, u: np.ndarray) -> np.ndarray:
        return X.dot(self._Ct) + self._D.dot(u)

    def _points_f(self, X: np.ndarray, u: np.ndarray) -> np.ndarray:
        return on_points(self._user_f, X, u, self._vectorized, self.n)

    def _points_fz(self, Z: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self._points_f(Z[:, :self.n], u) + Z[:, self.n:].dot(self._Gt)

    def _points_h(self, X: np.ndarray, u: np.ndarray) -> np.ndarray:
        return on_points(self._user_h, X, u, self._vectorized, self.p)

    def reset(self, x0: np.ndarray | None = None, P0: np.ndarray | None = None) -> None:
        self._x, P = self._initial_state(x0, P0)
        self._P = sym(P)    # exactly symmetric from here on (every update keeps it so)
        # set by correct() until the next predict(): (z(k|k) (n + g,), its covariance) with correlated
        # noise, else (None, None)
        self._pending: tuple | None = None

    def _output_stats(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(y_pred (p,), S (p, p), Pxy (n, p), sigma points) of the held prior."""
        Wm, _, c = self._w_n
        X = sigma_points(self._x, self._P, c, self._X)
        Y = self._h(X, u)
        y = Wm.dot(Y)
        dY = Y - y
        WdY = self._Wc_col * dY
        S = dY.T.dot(WdY)
        S += self._R
        if self.p > 1:
            sym_inplace(S)
        return y, S, (X - self._x).T.dot(WdY), X

    def output(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        y, S, _, _ = self._output_stats(np.asarray(u, dtype=float).reshape(self.m))
        return y, S

    def correct(self, y: np.ndarray, u: np.ndarray) -> StepResult:
        y = np.asarray(y, dtype=float).reshape(self.p)
        u = np.asarray(u, dtype=float).reshape(self.m)
        y_pred, S_full, Pxy, _ = self._output_stats(u)
        self._pending = None
        if math.isfinite(sum(y.tolist())):   # every entry measured (a finite sum overflows only past 1e308)
            q, e, S, Ns = self.p, y - y_pred, S_full, self._N
            innovation = e
        else:
            mask = np.isfinite(y)
            q = int(mask.sum())
            self.health.nonfinite_measurements += self.p - q
            if q == 0:
                return StepResult(y_pred=y_pred, innovation=np.full(self.p, np.nan), S=S_full, nis=float("nan"),
                                  n_measured=0, y_corr=y_pred, x=self._x, P=self._P, corrected=False)
            e = (y - y_pred)[mask]
            S, Pxy, Ns = S_full[np.ix_(mask, mask)], Pxy[:, mask], self._N[:, mask]
            innovation = np.full(self.p, np.nan)
            innovation[mask] = e
        Si = inverse_spd(S)
        n = self.n
        if self._corr:      # z = [x; w] (module docstring)
            z, Pz = self._z_prior, self._Pz_prior
            z[:n] = self._x
            Pz[:n, :n] = self._P
            Pzy = np.concatenate([Pxy, Ns])
            Kz = Pzy.dot(Si)
            z_c = z + Kz.dot(e)
            Pz_c = Pz - Kz.dot(Pzy.T)
            sym_inplace(Pz_c)
            self._pending = (z_c, Pz_c)
            x_c, P_c = z_c[:n], Pz_c[:n, :n]
        else:
            M = Pxy.dot(Si)
            x_c = self._x + M.dot(e)
            P_c = self._P - M.dot(Pxy.T)
            sym_inplace(P_c)
            self._pending = (None, None)
        self._x, self._P = x_c, P_c
        return StepResult(y_pred=y_pred, innovation=innovation, S=S_full, nis=float(e.dot(Si).dot(e)), n_measured=q,
                          y_corr=self._h(x_c[None, :], u)[0], x=x_c, P=P_c, corrected=True)

    def predict(self, u: np.ndarray) -> None:
        u = np.asarray(u, dtype=float).reshape(self.m)
        pend, self._pending = self._pending, None
        if pend is None or pend[0] is None:
            Wm, Wc, c = self._w_n
            X = self._f(sigma_points(self._x, self._P, c, self._X), u)
            x_next = Wm.dot(X)
            dX = X - x_next
            P_next = (dX.T * Wc).dot(dX)
            P_next += self._GQG
        else:
            Wm, Wc, c = self._w_aug
            X = self._fz(sigma_points(pend[0], pend[1], c, self._Z), u)
            x_next = Wm.dot(X)
            dX = X - x_next
            P_next = (dX.T * Wc).dot(dX)
        sym_inplace(P_next)
        self._accept_prediction(x_next, P_next)

    def forecast(self, u: np.ndarray, horizon: int) -> np.ndarray:
        """Outputs of the next ``horizon`` steps (horizon, p) propagating the mean (see KalmanFilter.forecast)."""
        U = forecast_inputs(u, horizon, self.m)
        x = self._x[None, :].copy()
        if self._pending is not None:
            x = self._f(x, U[0])
            if self._pending[0] is not None:
                x = x + self._G @ self._pending[0][self.n:]
        out = np.empty((horizon, self.p))
        for i in range(horizon):
            out[i] = self._h(x, U[i])[0]
            x = self._f(x, U[i])
        return out
