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

Correlated noise is handled exactly for additive noise: after a correction, w has mean
``Ns S^-1 e``, covariance ``Q - Ns S^-1 Ns'`` and cross covariance ``-M Ns'`` with x(k|k); the
time update then propagates sigma points of the augmented [x; w] (dimension n + g).
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from ..model.statespace import StateSpaceModel
from .base import Estimator, StepResult
from .common import discrete_system, forecast_inputs
from .design import robust_sqrt
from .gaussian import inverse_spd

Function = Callable[[np.ndarray, np.ndarray], np.ndarray]


def sigma_weights(L: int, alpha: float, beta: float, kappa: float) -> tuple[np.ndarray, np.ndarray, float]:
    """(Wm (2L+1,), Wc (2L+1,), L + lambda) of the scaled unscented transform."""
    lam = alpha * alpha * (L + kappa) - L
    c = L + lam
    if not c > 0:
        raise ValueError(f"option 'alpha'/'kappa': need alpha^2 (L + kappa) > 0 for L = {L}, found {c:.3g}")
    Wm = np.full(2 * L + 1, 0.5 / c)
    Wc = Wm.copy()
    Wm[0] = lam / c
    Wc[0] = lam / c + 1.0 - alpha * alpha + beta
    return Wm, Wc, c


def sigma_points(x: np.ndarray, P: np.ndarray, c: float) -> np.ndarray:
    """Sigma points (2L+1, L) of mean x (L,) and covariance P (L, L) with spread factor c = L + lambda."""
    S = robust_sqrt(c * P)
    return np.vstack([x, x + S.T, x - S.T])


class UnscentedKalmanFilter(Estimator):
    """UKF (module docstring). ``f``/``h`` default to the sampled linear model; user functions take one
    point (x (n,), u (m,)) unless ``vectorized=True`` (then x is (k, n) and they return (k, n)/(k, p))."""

    def __init__(self, model: StateSpaceModel, prediction_period: float | None = None,
                 f: Function | None = None, h: Function | None = None, vectorized: bool = False,
                 alpha: float = 1.0, beta: float = 2.0, kappa: float = 0.0,
                 Q: object = None, R: object = None, N: object = None, x0: object = None, P0: object = None) -> None:
        super().__init__()
        sys = discrete_system(model, prediction_period, Q=Q, R=R, N=N, x0=x0, P0=P0)
        self.system = sys
        self.n, self.m, self.p, self.Ts = sys.n, sys.m, sys.p, sys.Ts
        for key, value in (("alpha", alpha), ("beta", beta), ("kappa", kappa)):
            if not np.isfinite(value):
                raise ValueError(f"option '{key}': expected a finite number, found {value!r}")
        if not alpha > 0:
            raise ValueError(f"option 'alpha': expected a number > 0, found {alpha!r}")
        self.alpha, self.beta, self.kappa = float(alpha), float(beta), float(kappa)
        A, B, C, D = sys.A, sys.B, sys.C, sys.D
        if f is None:
            self._fv: Function = lambda X, u: X @ A.T + B @ u
        else:
            self._fv = f if vectorized else (lambda X, u: np.array([np.asarray(f(x, u), dtype=float).reshape(-1) for x in X]))
        if h is None:
            self._hv: Function = lambda X, u: X @ C.T + D @ u
        else:
            self._hv = h if vectorized else (lambda X, u: np.array([np.asarray(h(x, u), dtype=float).reshape(-1) for x in X]))
        self._G, self._Q, self._R, self._N = sys.G, sys.Q, sys.R, sys.N
        self._corr = sys.correlated
        GQG = sys.G @ sys.Q @ sys.G.T
        self._GQG = 0.5 * (GQG + GQG.T)
        self._w_n = sigma_weights(self.n, self.alpha, self.beta, self.kappa)
        self._w_aug = sigma_weights(self.n + sys.g, self.alpha, self.beta, self.kappa) if self._corr else None
        self.reset()

    def reset(self, x0: np.ndarray | None = None, P0: np.ndarray | None = None) -> None:
        self._x = (self.system.x0 if x0 is None else np.asarray(x0, dtype=float).reshape(self.n)).copy()
        self._P = (self.system.P0 if P0 is None else np.asarray(P0, dtype=float).reshape(self.n, self.n)).copy()
        self._pending: tuple | None = None

    def _h(self, X: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.asarray(self._hv(X, u), dtype=float).reshape(X.shape[0], self.p)

    def _f(self, X: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.asarray(self._fv(X, u), dtype=float).reshape(X.shape[0], self.n)

    def _output_stats(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(y_pred (p,), S (p, p), Pxy (n, p), sigma points) of the held prior."""
        Wm, Wc, c = self._w_n
        X = sigma_points(self._x, self._P, c)
        Y = self._h(X, u)
        y = Wm @ Y
        dY = Y - y
        dX = X - self._x
        S = (dY.T * Wc) @ dY + self._R
        Pxy = (dX.T * Wc) @ dY
        return y, 0.5 * (S + S.T), Pxy, X

    def output(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        y, S, _, _ = self._output_stats(np.asarray(u, dtype=float).reshape(self.m))
        return y, S

    def correct(self, y: np.ndarray, u: np.ndarray) -> StepResult:
        y = np.asarray(y, dtype=float).reshape(self.p)
        u = np.asarray(u, dtype=float).reshape(self.m)
        mask = np.isfinite(y)
        q = int(mask.sum())
        self.health.nonfinite_measurements += self.p - q
        y_pred, S_full, Pxy, _ = self._output_stats(u)
        self._pending = None
        if q == 0:
            return StepResult(y_pred=y_pred, innovation=np.full(self.p, np.nan), S=S_full, nis=float("nan"),
                              n_measured=0, y_corr=y_pred, x=self._x, P=self._P, corrected=False)
        e = (y - y_pred)[mask]
        S = S_full[np.ix_(mask, mask)]
        Si = inverse_spd(S)
        M = Pxy[:, mask] @ Si
        x_c = self._x + M @ e
        P_c = self._P - M @ S @ M.T
        P_c = 0.5 * (P_c + P_c.T)
        if self._corr:
            Ns = self._N[:, mask]
            Mw = Ns @ Si
            Qw = self._Q - Mw @ Ns.T
            self._pending = (Mw @ e, -M @ Ns.T, 0.5 * (Qw + Qw.T))
        else:
            self._pending = (None, None, None)
        self._x, self._P = x_c, P_c
        innovation = np.full(self.p, np.nan)
        innovation[mask] = e
        return StepResult(y_pred=y_pred, innovation=innovation, S=S_full, nis=float(e @ Si @ e), n_measured=q,
                          y_corr=self._h(x_c[None, :], u)[0], x=x_c, P=P_c, corrected=True)

    def predict(self, u: np.ndarray) -> None:
        u = np.asarray(u, dtype=float).reshape(self.m)
        pend, self._pending = self._pending, None
        n = self.n
        if pend is None or pend[0] is None:
            Wm, Wc, c = self._w_n
            X = self._f(sigma_points(self._x, self._P, c), u)
            x_next = Wm @ X
            dX = X - x_next
            P_next = (dX.T * Wc) @ dX + self._GQG
        else:
            w_hat, Xc, Qw = pend
            Wm, Wc, c = self._w_aug
            mean = np.concatenate([self._x, w_hat])
            cov = np.block([[self._P, Xc], [Xc.T, Qw]])
            Z = sigma_points(mean, 0.5 * (cov + cov.T), c)
            X = self._f(Z[:, :n], u) + Z[:, n:] @ self._G.T
            x_next = Wm @ X
            dX = X - x_next
            P_next = (dX.T * Wc) @ dX
        P_next = 0.5 * (P_next + P_next.T)
        self._accept_prediction(x_next, P_next)

    def forecast(self, u: np.ndarray, horizon: int) -> np.ndarray:
        """Outputs of the next ``horizon`` steps (horizon, p) propagating the mean (see KalmanFilter.forecast)."""
        U = forecast_inputs(u, horizon, self.m)
        x = self._x[None, :].copy()
        if self._pending is not None:
            x = self._f(x, U[0])
            if self._pending[0] is not None:
                x = x + self._G @ self._pending[0]
        out = np.empty((horizon, self.p))
        for i in range(horizon):
            out[i] = self._h(x, U[i])[0]
            x = self._f(x, U[i])
        return out
