"""Extended Kalman filter with user state-transition and measurement functions.

``f(x, u) -> x(k+1)`` (n,) and ``h(x, u) -> y(k)`` (p,), with additive noise
``x+ = f(x, u) + G w``, ``y = h(x, u) + v`` and the (sampled) model's G, Q, R, N. The default
functions are the discrete (sampled) linear model ``A x + B u`` / ``C x + D u`` with their exact
Jacobians A, C, so the default EKF is the linear Kalman filter. Jacobians not given are taken
by central differences (:func:`numerical_jacobian`). Correction and time update are the
shared Joseph-form ones of :mod:`kf_estimator.estimators.gaussian` with F = df/dx at x(k|k)
and H = dh/dx at x(k|k-1); a ``step`` with every output measured computes both covariances in
one fused product (:class:`~kf_estimator.estimators.gaussian.JosephCovariance`; on the default
linear model the KF's :class:`~kf_estimator.estimators.gaussian.JosephStep`), the same numbers.
"""
from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from ..linalg import inverse_spd, sym
from ..model.statespace import StateSpaceModel
from .base import StepResult
from .common import ModelBasedEstimator, forecast_inputs
from .gaussian import JosephCovariance, JosephStep, joseph_correct, predict_covariance, step_is_finite

Function = Callable[[np.ndarray, np.ndarray], np.ndarray]


def numerical_jacobian(fun: Function, x: np.ndarray, u: np.ndarray, rows: int) -> np.ndarray:
    """d fun / dx (rows, n) at (x, u) by central differences, step eps^(1/3) max(1, |x_i|)."""
    n = x.size
    J = np.empty((rows, n))
    steps = np.cbrt(np.finfo(float).eps) * np.maximum(1.0, np.abs(x))
    for i in range(n):
        xp, xm = x.copy(), x.copy()
        xp[i] += steps[i]
        xm[i] -= steps[i]
        J[:, i] = (np.asarray(fun(xp, u), dtype=float).reshape(rows)
                   - np.asarray(fun(xm, u), dtype=float).reshape(rows)) / (xp[i] - xm[i])
    return J


class ExtendedKalmanFilter(ModelBasedEstimator):
    """EKF (module docstring). ``f``, ``h`` default to the sampled linear model; ``F_jacobian(x, u)``
    (n, n) and ``H_jacobian(x, u)`` (p, n) default to the exact A, C for the default functions and
    to central differences otherwise. Q, R, N, x0, P0 override the model's."""

    def __init__(self, model: StateSpaceModel, prediction_period: float | None = None,
                 f: Function | None = None, h: Function | None = None,
                 F_jacobian: Function | None = None, H_jacobian: Function | None = None,
                 Q: object = None, R: object = None, N: object = None, x0: object = None, P0: object = None) -> None:
        super().__init__(model, prediction_period, Q=Q, R=R, N=N, x0=x0, P0=P0)
        sys = self.system
        A, B, C, D = sys.A, sys.B, sys.C, sys.D
        # the default model is linear with exact Jacobians: a full-measurement step is the KF's fused one
        linear = f is None and h is None and F_jacobian is None and H_jacobian is None
        self._joseph = JosephStep(A, B, C, D, sys.G, sys.Q, sys.R, sys.N, self._corr) if linear else None
        # user functions: a full-measurement step fuses the two covariance updates (Jacobians set per step)
        self._cov = None if linear else JosephCovariance(sys.G, sys.Q, sys.R, sys.N)
        self._K2 = np.zeros((2 * self.n, self.p))                  # [M; Kp] of the fused general step
        self._GN = sys.G @ sys.N if self._corr else None
        # defaults are bound methods (as cheap to call as closures, and they pickle and deep-copy with
        # the filter: an EKF pickles whenever the user's functions do)
        self.f: Function = self._linear_f if f is None else f
        self.F_jacobian: Function = F_jacobian or (self._matrix_A if f is None else self._numerical_F)
        self.h: Function = self._linear_h if h is None else h
        self.H_jacobian: Function = H_jacobian or (self._matrix_C if h is None else self._numerical_H)
        self._eye = np.eye(self.n)
        self.reset()

    # -- the default functions: the sampled linear model, exact or central-difference Jacobians ------
    def _linear_f(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self._A @ x + self._B @ u

    def _linear_h(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self._C @ x + self._D @ u

    def _matrix_A(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self._A

    def _matrix_C(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self._C

    def _numerical_F(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return numerical_jacobian(self.f, x, u, self.n)

    def _numerical_H(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return numerical_jacobian(self.h, x, u, self.p)

    def reset(self, x0: np.ndarray | None = None, P0: np.ndarray | None = None) -> None:
        self._x, self._P = self._initial_state(x0, P0)
        self._pending = None

    def _h(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.asarray(self.h(x, u), dtype=float).reshape(self.p)

    def output(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        H = self.H_jacobian(self._x, u)
        S = H @ self._P @ H.T + self._R
        return self._h(self._x, u), sym(S)

    def correct(self, y: np.ndarray, u: np.ndarray) -> StepResult:
        y = np.asarray(y, dtype=float).reshape(self.p)
        u = np.asarray(u, dtype=float).reshape(self.m)
        H = self.H_jacobian(self._x, u)
        y_pred = self._h(self._x, u)
        self._pending = None
        full = math.isfinite(sum(y.tolist()))   # every output measured: the correction's S is the output's
        if full:
            q, e, Hs, Rs = self.p, y - y_pred, H, self._R
            Ns = self._N if self._corr else None
        else:
            mask = np.isfinite(y)
            q = int(mask.sum())
            self.health.nonfinite_measurements += self.p - q
            S_full = H @ self._P @ H.T + self._R
            S_full = sym(S_full)
            if q == 0:
                return StepResult(y_pred=y_pred, innovation=np.full(self.p, np.nan), S=S_full, nis=float("nan"),
                                  n_measured=0, y_corr=y_pred, x=self._x, P=self._P, corrected=False)
            e, Hs, Rs = (y - y_pred)[mask], H[mask], self._R[np.ix_(mask, mask)]
            Ns = self._N[:, mask] if self._corr else None
        corr = joseph_correct(self._x, self._P, e, Hs, Rs, Ns, self._Q, self._eye)
        self._pending = corr
        self._x, self._P = corr.x, corr.P
        if full:
            innovation, S = e, corr.S
        else:
            innovation, S = np.full(self.p, np.nan), S_full
            innovation[mask] = e
        return StepResult(y_pred=y_pred, innovation=innovation, S=S, nis=corr.nis, n_measured=q,
                          y_corr=self._h(corr.x, u), x=corr.x, P=corr.P, corrected=True)

    def predict(self, u: np.ndarray) -> None:
        u = np.asarray(u, dtype=float).reshape(self.m)
        corr, self._pending = self._pending, None
        F = self.F_jacobian(self._x, u)
        x_next = np.asarray(self.f(self._x, u), dtype=float).reshape(self.n)
        if corr is not None and corr.w_hat is not None:
            x_next = x_next + self._G @ corr.w_hat
            P_next = predict_covariance(F, self._P, self._G, self._GQG, corr.X, corr.Qw)
        else:
            P_next = predict_covariance(F, self._P, self._G, self._GQG)
        self._accept_prediction(x_next, P_next)

    def step(self, u: np.ndarray | None, y: np.ndarray | None) -> StepResult:
        """``Estimator.step``; with every output measured, one fused step of the same numbers:
        the KF's :class:`~kf_estimator.estimators.gaussian.JosephStep` on the default linear model,
        else :meth:`_fused_step`."""
        if y is None or self._pending is not None:
            return super().step(u, y)
        u = self.clean_input(u)
        if type(y) is not np.ndarray or y.dtype != np.float64 or y.shape != (self.p,):
            y = np.asarray(y, dtype=float).reshape(self.p)
        if not math.isfinite(sum(y.tolist())):
            result = self.correct(y, u)
            self.predict(u)
            return result
        if self._joseph is None:
            return self._fused_step(u, y)
        result, self._x, self._P, finite = self._joseph.step(self._x, self._P, u, y)
        if not finite:
            self.reset_diverged()
        return result

    def _fused_step(self, u: np.ndarray, y: np.ndarray) -> StepResult:
        """``correct`` + ``predict`` with user functions and every output measured: H at x(k|k-1),
        F at x(k|k), both covariances from one :class:`~kf_estimator.estimators.gaussian.JosephCovariance`
        product."""
        x, P, n = self._x, self._P, self.n
        H = np.asarray(self.H_jacobian(x, u), dtype=float).reshape(self.p, n)
        y_pred = self._h(x, u)
        b = P.dot(H.T)
        S = H.dot(b) + self._R
        e = y - y_pred
        K2 = self._K2
        if self.p == 1:
            s = S.item(0)
            Si = 1.0 / s if s > 0.0 else 0.0
            e0 = e.item(0)
            nis = e0 * e0 * Si
            np.multiply(b, Si, out=K2[:n])
        else:
            S = sym(S)
            Si = inverse_spd(S)
            nis = float(e.dot(Si.dot(e)))
            np.dot(b, Si, out=K2[:n])
        x_c = x + K2[:n].dot(e)
        F = np.asarray(self.F_jacobian(x_c, u), dtype=float).reshape(n, n)
        np.dot(F, K2[:n], out=K2[n:])
        x_next = np.asarray(self.f(x_c, u), dtype=float).reshape(n)
        if self._GN is not None:
            GNSi = self._GN * Si if self.p == 1 else self._GN.dot(Si)
            K2[n:] += GNSi
            x_next = x_next + GNSi.dot(e)
        self._cov.set_jacobians(F, H)
        Bs = self._cov.joint(P, K2)
        y_corr = self._h(x_c, u)
        self._x, self._P = x_next, Bs[n:, n:]
        if not step_is_finite(x_next, Bs):
            self.reset_diverged()
        return StepResult(y_pred, e, S, nis, self.p, y_corr, x_c, Bs[:n, :n], True)

    def forecast(self, u: np.ndarray, horizon: int) -> np.ndarray:
        """Outputs of the next ``horizon`` steps (horizon, p) (see KalmanFilter.forecast)."""
        U = forecast_inputs(u, horizon, self.m)
        x = self._x.copy()
        if self._pending is not None:
            x = np.asarray(self.f(x, U[0]), dtype=float).reshape(self.n)
            if self._pending.w_hat is not None:
                x = x + self._G @ self._pending.w_hat
        out = np.empty((horizon, self.p))
        for i in range(horizon):
            out[i] = self._h(x, U[i])
            x = np.asarray(self.f(x, U[i]), dtype=float).reshape(self.n)
        return out
