"""Linear Kalman filter on a (sampled) state-space model: time-varying, steady-state, or model gain.

Model (see :mod:`kf_estimator.estimators.common`) ``x+ = A x + B u + G w``,
``y = C x + D u + v``, E[wv'] = N allowed. One step (``Estimator.step``):

* correction with the measured entries of y (NaN/Inf entries skipped, counted):
  time-varying — Joseph form, :func:`kf_estimator.estimators.gaussian.joseph_correct`;
  ``steady_state`` — constant gains from the DARE (:mod:`kf_estimator.estimators.design`),
  P fixed at the design's steady prior (P(k|k) = its filtered value after a correction; a partial
  measurement uses the gain of the measured rows from that prior; skipped corrections leave P as it is);
  ``use_model_gain`` — the model's identified innovations gain K (discrete innovations
  models only), like Simulink's "use the Kalman gain K from the model"::

      x(k|k) = x(k|k-1)   (no filter correction),   x(k+1|k) = A x + B u + K e

  with the exact covariance of that fixed-gain predictor
  ``P+ = (A - K C) P (A - K C)' + G Q G' - G N K' - K N' G' + K R K'`` (zero for an
  innovations model whose noise is ``G = K, Q = R = N = noise_variance``).
* prediction ``x(k+1|k) = A x(k|k) + B u + G w(k|k)``, covariance with the cross terms.

Speed: a time-varying step with every output measured is one fused
:class:`~kf_estimator.estimators.gaussian.JosephStep` (correction and time update, Joseph form,
the numbers of ``correct`` + ``predict``). When the time-varying Riccati recursion has converged
(a full correction every step and ``max|P(k+1|k) - P(k|k-1)| <= freeze_tol * scale`` for 20
steps in a row, scale = max(max|P|, max|G Q G'|)) the gains are frozen and
:meth:`KalmanFilter.step` runs a few matrix-vector products per step; any skipped or
partial correction, or a reset, thaws it again. ``freeze_tol=0`` disables freezing. Frozen
numbers equal the Riccati-every-step ones to the recursion's own rounding noise (tested).

Each mode is a strategy object of :mod:`kf_estimator.estimators.kalman_modes` (``TimeVarying``,
``SteadyState``, ``ModelGain``); a correction leaves its time update to ``predict`` as a
``PendingUpdate``; constant gains (steady, or frozen) are applied by :meth:`KalmanFilter.step` in
one product whatever the mode.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.linalg import solve_discrete_lyapunov

from ..linalg import inverse_spd, sym
from ..model.statespace import StateSpaceModel
from .base import EstimatorConfigError, StepResult
from .common import ModelBasedEstimator, forecast_inputs, linear_forecast
from .design import SteadyStateDesign, dare_design
from .gaussian import JosephStep, joseph_correct
from .kalman_modes import FixedGains, ModelGain, PendingUpdate, SteadyState, TimeVarying

#: consecutive converged steps before the time-varying gains are frozen
FREEZE_STEPS = 20


class KalmanFilter(ModelBasedEstimator):
    """Discrete Kalman filter (module docstring). Shapes: n states, m inputs, p outputs.

    ``prediction_period`` in seconds (default: the model's Ts; required for continuous
    models, which are sampled by ZOH + Van Loan). Q, R, N, x0, P0 override the model's
    (see :func:`kf_estimator.estimators.common.with_overrides`).
    """

    def __init__(self, model: StateSpaceModel, prediction_period: float | None = None,
                 steady_state: bool = False, use_model_gain: bool = False,
                 Q: object = None, R: object = None, N: object = None, x0: object = None, P0: object = None,
                 freeze_tol: float = 1e-11) -> None:
        super().__init__(model, prediction_period, Q=Q, R=R, N=N, x0=x0, P0=P0)
        sys = self.system
        if use_model_gain and sys.K is None:
            raise EstimatorConfigError(
                f"option 'use_model_gain': model '{model.name}' has no discrete innovations gain K "
                f"(it is {'continuous' if not model.is_discrete else 'given in Q/R form'}); "
                "use the Riccati gain instead (steady_state=True or the time-varying filter)"
            )
        self.steady_state = bool(steady_state)
        self.use_model_gain = bool(use_model_gain)
        self.freeze_tol = float(freeze_tol)
        self._noise_scale = float(np.max(np.abs(self._GQG))) if self._GQG.size else 0.0
        self._eye = np.eye(self.n)
        self._all = np.ones(self.p, dtype=bool)
        self._nan_p = np.full(self.p, np.nan)
        self._y_shape = (self.p,)
        self._u_shape = (self.m,)
        self.design: SteadyStateDesign | None = None
        self._P_fixed: np.ndarray | None = None
        self._mode: TimeVarying | SteadyState | ModelGain
        if self.steady_state:
            if self.use_model_gain:
                self._P_fixed = self._model_gain_covariance()
            else:
                self.design = dare_design(sys.A, sys.C, sys.G, sys.Q, sys.R, sys.N)
                self._P_fixed = self.design.P
            self._mode = SteadyState(self._P_fixed)
        else:
            self._mode = ModelGain() if self.use_model_gain else TimeVarying()
        self._joseph_ok = isinstance(self._mode, TimeVarying)   # the time-varying Joseph filter
        self._joseph = JosephStep(sys.A, sys.B, sys.C, sys.D, sys.G, sys.Q, sys.R, sys.N, self._corr) \
            if self._joseph_ok else None
        self.reset()

    # -- set-up helpers ------------------------------------------------------------------
    def _model_gain_covariance(self) -> np.ndarray:
        """Steady covariance of the fixed-gain predictor (discrete Lyapunov, scipy)."""
        F, Qp = self._fixed_gain_terms(self._all)
        if np.max(np.abs(np.linalg.eigvals(F))) >= 1.0:
            raise EstimatorConfigError(
                f"option 'use_model_gain': the model's predictor A - K C is unstable "
                f"(spectral radius {np.max(np.abs(np.linalg.eigvals(F))):.4g}); no steady covariance exists"
            )
        P = solve_discrete_lyapunov(F, Qp)
        return sym(P)

    def _fixed_gain_terms(self, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(F = A - K_s C_s, Qp = GQG' - G N_s K_s' - K_s N_s' G' + K_s R_s K_s') for the measured rows."""
        K = self.system.K[:, mask]
        Cs, Rs, Ns = self._C[mask], self._R[np.ix_(mask, mask)], self._N[:, mask]
        GNK = self._G @ Ns @ K.T
        Qp = self._GQG - GNK - GNK.T + K @ Rs @ K.T
        return self._A - K @ Cs, sym(Qp)

    def _constants(self, mask: np.ndarray, P: np.ndarray) -> FixedGains:
        """Gains of a correction of the rows ``mask`` from the prior covariance P."""
        full = bool(mask.all())
        idx = None if full else np.flatnonzero(mask)
        Cs = self._C if full else self._C[mask]
        Rs = self._R if full else self._R[np.ix_(mask, mask)]
        if self.use_model_gain:
            K = self.system.K[:, mask]
            S = Cs @ P @ Cs.T + Rs
            S = sym(S)
            M = np.zeros((self.n, int(mask.sum())))
            return FixedGains(idx, self._A, self._B, self._C, self._D, M, K, S, inverse_spd(S), P, P)
        Ns = self._N[:, mask] if self._corr else None
        c = joseph_correct(np.zeros(self.n), P, np.zeros(int(mask.sum())), Cs, Rs, Ns, self._Q, self._eye)
        Kp = self._A @ c.M
        if Ns is not None:
            Kp = Kp + self._G @ (Ns @ c.S_inv)
        return FixedGains(idx, self._A, self._B, self._C, self._D, c.M, Kp, c.S, c.S_inv, c.P, P)

    # -- interface -----------------------------------------------------------------------
    def reset(self, x0: np.ndarray | None = None, P0: np.ndarray | None = None) -> None:
        """Back to x(0|-1) = x0, P(0|-1) = P0 (the model's unless given); counts nothing."""
        fixed = self._P_fixed is not None   # a steady filter keeps its design's covariance
        self._x, P = self._initial_state(x0, None if fixed else P0)
        self._P = self._P_fixed if fixed else P
        self._pending: PendingUpdate | None = None
        # the constant gains of a full measurement: the steady mode has them from the start, the
        # time-varying ones once frozen (the hot path of step)
        self._frozen: FixedGains | None = None
        if fixed:
            self._frozen = self._mode.fixed_gains(self, self._all, None)
        self._P_last_prior: np.ndarray | None = None
        self._still = 0

    def _y(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        y = self._C.dot(x)
        if self._has_D:
            y += self._D.dot(u)
        return y

    def output(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        S = self._C.dot(self._P).dot(self._C.T) + self._R
        return self._y(self._x, u), sym(S)

    def _measure(self, y: np.ndarray) -> tuple[np.ndarray, bytes | None]:
        """(finite mask (p,), cache key or None for all measured); counts non-finite entries."""
        if math.isfinite(sum(y.tolist())):
            return self._all, None
        mask = np.isfinite(y)
        if mask.all():
            return self._all, None
        self.health.nonfinite_measurements += int(self.p - mask.sum())
        return mask, mask.tobytes()

    def correct(self, y: np.ndarray, u: np.ndarray) -> StepResult:
        y = np.asarray(y, dtype=float).reshape(self.p)
        mask, key = self._measure(y)
        return self._correct(y, u, mask, key)

    def _correct(self, y: np.ndarray, u: np.ndarray, mask: np.ndarray, key: bytes | None) -> StepResult:
        """Correction with the rows ``mask`` of ``y`` (``key`` None: every row): the constant gains when the
        mode has them, else the mode's own correction; its time update is left to :meth:`predict`."""
        joseph = key is None and self._frozen is None and self._joseph_ok
        if joseph:   # full time-varying correction: its S is the output's S
            y_pred, S_full = self._y(self._x, u), None
        else:
            y_pred, S_full = self.output(u)
        q = self.p if key is None else int(mask.sum())
        if q == 0:
            self._pending = None
            return StepResult(y_pred=y_pred, innovation=self._nan_p.copy(), S=S_full, nis=float("nan"),
                              n_measured=0, y_corr=y_pred, x=self._x, P=self._P, corrected=False)
        if key is None:
            e = y - y_pred
            innovation = e
        else:
            e = (y - y_pred)[mask]
            innovation = np.full(self.p, np.nan)
            innovation[mask] = e
        c = None if joseph else self._mode.fixed_gains(self, mask, key)
        if c is None:
            x_c, P_c, nis, self._pending, S = self._mode.correct(self, e, mask, key)
            if S_full is None:
                S_full = S
        else:
            x_c = self._x + c.M.dot(e)
            P_c = c.P_post
            nis = float(e.dot(c.S_inv.dot(e)))
            self._pending = PendingUpdate(c.Kw.dot(e), mask, key is None, c)
        y_corr = self._y(x_c, u)
        self._x, self._P = x_c, P_c
        return StepResult(y_pred=y_pred, innovation=innovation, S=S_full, nis=nis, n_measured=q,
                          y_corr=y_corr, x=x_c, P=P_c, corrected=True)

    def predict(self, u: np.ndarray) -> None:
        if type(u) is not np.ndarray or u.dtype != np.float64 or u.shape != (self.m,):
            u = np.asarray(u, dtype=float).reshape(self.m)
        pend, self._pending = self._pending, None
        x_next = self._A.dot(self._x)
        x_next += self._B.dot(u)
        if pend is not None and pend.x_shift is not None:
            x_next += pend.x_shift
        P_next, full_correction = self._mode.predict_covariance(self, pend)
        self._x = x_next
        if P_next is None:
            self._P = self._P_fixed
        else:
            self._update_freeze(P_next, full_correction)
            self._P = P_next
        self._guard()

    def _update_freeze(self, P_next: np.ndarray, full_correction: bool) -> None:
        """Freeze the gains once the prior covariance has stopped moving (``FREEZE_STEPS`` steps in a row
        with ``max|P(k+1|k) - P(k|k-1)| <= freeze_tol * scale``) under full corrections."""
        if not full_correction or self.freeze_tol <= 0.0:
            self._frozen, self._P_last_prior, self._still = None, None, 0
            return
        last, self._P_last_prior = self._P_last_prior, P_next
        if last is None or self._frozen is not None:
            return
        scale = max(float(np.max(np.abs(P_next))), self._noise_scale)
        if float(np.max(np.abs(P_next - last))) <= self.freeze_tol * scale:
            self._still += 1
            if self._still >= FREEZE_STEPS:
                self._frozen = self._constants(self._all, P_next)
        else:
            self._still = 0

    def _guard(self) -> None:
        """Divergence guard: a non-finite state or covariance resets the filter (counted)."""
        if not math.isfinite(sum(self._x.tolist())) or (
                self._P is not self._P_fixed and not math.isfinite(float(self._P.sum()))):
            self.reset_diverged()

    def step(self, u: np.ndarray | None, y: np.ndarray | None) -> StepResult:
        """``Estimator.step``: with constant gains (steady, or frozen) and every output measured, one
        matrix-vector product; else the mode's full step, or ``correct`` + ``predict`` (same numbers)."""
        if type(u) is np.ndarray and u.dtype == np.float64 and u.shape == self._u_shape \
                and math.isfinite(sum(u.tolist())):
            self._u_last = u           # Estimator.clean_input's fast path, inlined
        else:
            u = self.clean_input(u)
        if y is None:
            y_pred, S = self.output(u)
            result = StepResult(y_pred=y_pred, innovation=self._nan_p.copy(), S=S, nis=float("nan"), n_measured=0,
                                y_corr=y_pred, x=self._x, P=self._P, corrected=False)
            self.predict(u)
            return result
        if type(y) is not np.ndarray or y.dtype != np.float64 or y.shape != self._y_shape:
            y = np.asarray(y, dtype=float).reshape(self.p)
        if self._pending is None and math.isfinite(sum(y.tolist())):
            c = self._frozen                                 # hot path: constant gains, full measurement
            if c is None:
                return self._mode.full_step(self, u, y)
        else:
            mask, key = self._measure(y)
            c = self._mode.fixed_gains(self, mask, key) if self._pending is None and mask.any() else None
            if c is None:
                result = self._correct(y, u, mask, key)
                self.predict(u)
                return result
        # the constant gains c: correction and time update in one product (kalman_modes.FixedGains),
        # written here rather than in a method of its own because it is the whole step
        z, nm = c.z, self.n + self.m
        z[:self.n] = self._x
        z[self.n:nm] = u
        z[nm:] = y if c.idx is None else y[c.idx]
        out = c.WH.dot(z)                                   # [x(k|k); x(k+1|k); y_corr; e; y_pred]
        i1, i2, i3, i4 = c.cuts
        x_next = out[i1:i2]
        self._x = x_next
        e = out[i3:i4]
        if c.sinv11 is not None:
            e0 = e.item(0)
            nis = e0 * e0 * c.sinv11
        else:
            nis = float(e.dot(c.S_inv.dot(e)))
        if c.idx is None:
            innovation, S = e, c.S
        else:
            innovation = np.full(self.p, np.nan)
            innovation[c.idx] = e
            S = self.output(u)[1]
        if not math.isfinite(nis):   # an overflowing state shows in its innovation at once
            self._guard()
        return StepResult(out[i4:], innovation, S, nis, i4 - i3, out[i2:i3], out[:i1], c.P_post, True)

    def forecast(self, u: np.ndarray, horizon: int) -> np.ndarray:
        """y for the next ``horizon`` steps (horizon, p) from the held state, ``u`` (m,) held or (horizon, m).

        Between ``correct`` and ``predict`` the pending time update of the current step is applied
        first (with the first input row), so the rows are always the outputs after the current step.
        """
        U = forecast_inputs(u, horizon, self.m)
        x = self._x.copy()
        if self._pending is not None:
            x = self._A @ x + self._B @ U[0]
            if self._pending.x_shift is not None:
                x += self._pending.x_shift
        return linear_forecast(self._A, self._B, self._C, self._D, x, U[:horizon])

