"""Time-varying Kalman filter on a recursively estimated ARMAX model (seed 000, "Linear Time-Varying Models").

Every step the current ARMAX polynomials of :class:`~kf_estimator.estimators.armax_rls.RecursiveArmax`
(A(q) y = B(q) u + C(q) e, theta = [a, b, c]) are written into the observer canonical
innovations form of order n = max(na, nc, nk + nb - 1)::

    x(k+1) = Ao x(k) + Bo u(k) + Go e(k)        y(k) = Co x(k) + Do u(k) + e(k)

    Ao = [-a | I_(n-1); 0]  (first column -a1..-an, ones on the superdiagonal)
    Co = [1, 0, .., 0]      Do = b~0      Bo_i = b~i - a_i b~0      Go_i = c_i - a_i

(b~ = B padded with its nk leading zeros, a_i, c_i = 0 beyond na, nc). ``Bo, Do`` realise
B/A and ``Go`` (with unit feedthrough) realises C/A: this is what the seed obtains by renaming
bus signal C to B in front of a second Model Type Converter, done directly. The same
realisation as :func:`kf_estimator.identification.polyss.poly_to_ss` (transposed controller
form), filled in place instead of rebuilt, so a step allocates only small temporaries.

The filter is the correlated-noise Kalman filter of :mod:`kf_estimator.estimators.gaussian`
with ``G = Go``, ``w = v = e`` and ``Q = R = N = sigma^2``, the RLS's current innovation
variance. Order within one step k (see :mod:`kf_estimator.estimators.base`):

* ``output``/``correct`` use the model theta(k-1) under which x(k|k-1) was predicted;
* ``predict`` feeds (u(k), y(k)) to the RLS (y NaN / not measured: history advanced with the
  prediction, parameters kept), refills the matrices from theta(k) and does the time update
  with them (as Simulink's Kalman Filter block with its matrices on input ports):
  x(k+1|k) = Ao x(k|k) + Bo u(k) + Go w(k|k), w(k|k) the noise estimate of the correction.

Multi-rate (correction every N steps): between corrections the RLS history is filled with
predictions, and the RLS does not update on regressors holding them, so for N > max(na, nc,
nk + nb - 1) the parameters stay at theta(0) (e.g. from a model file) and only the filter runs.

The moving output-error variance is the sample variance (ddof = 1) of the last ``window``
innovations y(k) - y(k|k-1) (Simulink's Moving Variance block on the prediction error).
"""
from __future__ import annotations

from typing import Any

import numpy as np

from ..model.statespace import Parameter, StateSpaceModel
from .armax_rls import DEFAULT_C_RADIUS, DEFAULT_FORGETTING, ArmaxConfigError, ArmaxOrders, RecursiveArmax
from .base import Estimator, StepResult
from .common import as_matrix, as_vector, check_psd, forecast_inputs
from .factory import register_estimator
from .gaussian import joseph_correct, predict_covariance

DEFAULT_WINDOW = 100


class ObserverCanonical:
    """In-place observer canonical realisation of one ARMAX model (module docstring).

    Arrays (allocated once): A (n, n), B (n, m), C (1, n), D (1, m), G (n, 1).
    """

    def __init__(self, orders: ArmaxOrders) -> None:
        self.orders = orders
        n, m = orders.state_order, orders.m
        self.n = n
        self.A = np.zeros((n, n))
        self.A[:-1, 1:] = np.eye(n - 1)
        self.B = np.zeros((n, m))
        self.C = np.zeros((1, n))
        self.C[0, 0] = 1.0
        self.D = np.zeros((1, m))
        self.G = np.zeros((n, 1))
        self._a = np.zeros(n)

    def fill(self, theta: np.ndarray) -> None:
        """Write the matrices of parameter vector ``theta`` (d,) = [a, b (per input), c]."""
        o, a = self.orders, self._a
        a[:] = 0.0
        a[:o.na] = theta[:o.na]
        self.A[:, 0] = -a
        start = o.na
        self.B[:] = 0.0
        for j, (nb, nk) in enumerate(zip(o.nb, o.nk)):
            b = theta[start:start + nb]
            start += nb
            b0 = b[0] if (nk == 0 and nb) else 0.0
            self.D[0, j] = b0
            # b~_i for i = 1..n sits at b[i - nk]
            lo = max(nk, 1)
            hi = nk + nb - 1
            if hi >= lo:
                self.B[lo - 1:hi, j] = b[lo - nk:hi - nk + 1]
            if b0:
                self.B[:, j] -= a * b0
        self.G[:, 0] = -a
        self.G[:o.nc, 0] += theta[start:start + o.nc]


class MovingVariance:
    """Sample variance (ddof = 1) of the last ``window`` finite values, O(1) per push (Welford)."""

    def __init__(self, window: int) -> None:
        if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 2:
            raise ArmaxConfigError(f"'variance_window': expected an integer >= 2 (samples), found {window!r}")
        self.window = int(window)
        self._buf = np.zeros(self.window)
        self.reset()

    def reset(self) -> None:
        """Forget all values."""
        self._count = 0
        self._next = 0
        self._mean = 0.0
        self._m2 = 0.0

    def push(self, value: float) -> float:
        """Add ``value`` (non-finite values are ignored) and return the current variance."""
        if np.isfinite(value):
            if self._count < self.window:
                self._count += 1
                delta = value - self._mean
                self._mean += delta / self._count
                self._m2 += delta * (value - self._mean)
            else:
                old = self._buf[self._next]
                mean_old = self._mean
                self._mean += (value - old) / self.window
                self._m2 += (value - old) * (value - self._mean + old - mean_old)
                self._m2 = max(self._m2, 0.0)
            self._buf[self._next] = value
            self._next = (self._next + 1) % self.window
        return self.value

    @property
    def value(self) -> float:
        """Variance of the values in the window (NaN with fewer than two)."""
        return self._m2 / (self._count - 1) if self._count >= 2 else float("nan")


class ArmaxTVKF(Estimator):
    """Recursive ARMAX + time-varying Kalman filter (module docstring); one output, m inputs.

    orders               [na, nb, nc, nk] (nb, nk scalars or one per input)
    Ts                   prediction period (seconds) = the sample time of the ARMAX model
    forgetting_factor    RLS lambda in (0, 1]
    initial_parameters   theta(0) (d,) in [a, b, c] order (default zeros)
    initial_covariance   RLS P(0): scalar, (d,) or (d, d) (default 1e4)
    variance_window      samples in the moving output-error variance
    initial_noise_variance  sigma^2 used until the RLS has its first estimate (output units^2)
    x0, P0               Kalman prior (n,), (n, n); default zeros and the identity
    """

    def __init__(self, orders: Any, Ts: float, forgetting_factor: float = DEFAULT_FORGETTING,
                 initial_parameters: Any = None, initial_covariance: Any = None,
                 variance_window: int = DEFAULT_WINDOW, initial_noise_variance: float = 1.0,
                 x0: Any = None, P0: Any = None, m: int | None = None,
                 c_radius: float = DEFAULT_C_RADIUS) -> None:
        super().__init__()
        if isinstance(Ts, bool) or not isinstance(Ts, (int, float)) or not (np.isfinite(Ts) and Ts > 0):
            raise ArmaxConfigError(f"'prediction_period': expected a sample time > 0 seconds, found {Ts!r}")
        if not (isinstance(initial_noise_variance, (int, float)) and initial_noise_variance > 0):
            raise ArmaxConfigError(
                f"'initial_noise_variance': expected a number > 0, found {initial_noise_variance!r}")
        self.rls = RecursiveArmax(orders, forgetting_factor, initial_parameters, initial_covariance,
                                  c_radius=c_radius, m=m)
        self.orders = self.rls.orders
        self.ss = ObserverCanonical(self.orders)
        self.n, self.m, self.p, self.Ts = self.ss.n, self.orders.m, 1, float(Ts)
        self.moving_variance = MovingVariance(variance_window)
        self._sigma0 = float(initial_noise_variance)
        self._x0 = np.zeros(self.n) if x0 is None else as_vector("x0", x0, self.n)
        self._P0 = np.eye(self.n) if P0 is None else check_psd("P0", as_matrix("P0", P0, self.n, self.n))
        self._eye = np.eye(self.n)
        self._Rm = np.zeros((1, 1))
        self._start()

    # -- Estimator interface -------------------------------------------------------------
    def reset(self, x0: np.ndarray | None = None, P0: np.ndarray | None = None) -> None:
        """Back to theta(0), P(0) of the RLS and the Kalman prior (x0, P0); counts nothing (as KalmanFilter)."""
        self._start(x0, P0)

    def _start(self, x0: np.ndarray | None = None, P0: np.ndarray | None = None) -> None:
        self.rls.reset()
        self.moving_variance.reset()
        self.ss.fill(self.rls.theta)
        self._x = (self._x0 if x0 is None else as_vector("x0", x0, self.n)).copy()
        self._P = (self._P0 if P0 is None else check_psd("P0", as_matrix("P0", P0, self.n, self.n))).copy()
        self._y_meas = float("nan")
        self._w_hat: np.ndarray | None = None
        self._X: np.ndarray | None = None
        self._Qw: np.ndarray | None = None
        self._Pc: np.ndarray = self._P

    @property
    def noise_variance(self) -> float:
        """sigma^2 (output units^2): the RLS innovation variance, or the initial value before it exists."""
        return self.rls.noise_variance(self._sigma0)

    def output(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(y(k|k-1) (1,), S (1, 1)) for input u(k) (m,)."""
        ss = self.ss
        y = ss.C @ self._x + ss.D @ np.asarray(u, dtype=float).reshape(self.m)
        S = ss.C @ self._P @ ss.C.T + self.noise_variance
        return y, S

    def correct(self, y: np.ndarray, u: np.ndarray) -> StepResult:
        """Measurement update with y(k) (1,) (NaN: no correction, counted) at input u(k) (m,)."""
        y = np.asarray(y, dtype=float).reshape(1)
        y_pred, S = self.output(u)
        self._w_hat = self._X = self._Qw = None
        self._Pc = self._P
        if not np.isfinite(y[0]):
            self.health.nonfinite_measurements += 1
            self._y_meas = float("nan")
            return StepResult(y_pred=y_pred, innovation=np.full(1, np.nan), S=S, nis=float("nan"),
                              n_measured=0, y_corr=y_pred, x=self._x.copy(), P=self._P.copy(), corrected=False)
        self._y_meas = float(y[0])
        e = y - y_pred
        self._Rm[0, 0] = self.noise_variance
        c = joseph_correct(self._x, self._P, e, self.ss.C, self._Rm, self._Rm, self._Rm, self._eye)
        self._x, self._Pc = c.x, c.P
        self._w_hat, self._X, self._Qw = c.w_hat, c.X, c.Qw
        self.moving_variance.push(float(e[0]))
        y_corr = self.ss.C @ self._x + self.ss.D @ np.asarray(u, dtype=float).reshape(self.m)
        return StepResult(y_pred=y_pred, innovation=e, S=c.S, nis=c.nis, n_measured=1, y_corr=y_corr,
                          x=self._x.copy(), P=self._Pc.copy(), corrected=True)

    def predict(self, u: np.ndarray) -> None:
        """RLS update with (u(k), y(k)), matrices from theta(k), then x(k+1|k), P(k+1|k)."""
        u = np.asarray(u, dtype=float).reshape(self.m)
        if not self._guarded_rls_update(u):
            return
        self._y_meas = float("nan")
        self.ss.fill(self.rls.theta)
        ss = self.ss
        x = ss.A @ self._x + ss.B @ u
        if self._w_hat is not None:
            x += ss.G @ self._w_hat
            self._P = predict_covariance(ss.A, self._Pc, ss.G, ss.G @ ss.G.T, self._X, self._Qw)
        else:
            self._P = predict_covariance(ss.A, self._Pc, ss.G, self.noise_variance * (ss.G @ ss.G.T))
        self._x = x
        self._Pc = self._P
        self._w_hat = self._X = self._Qw = None
        if not (np.all(np.isfinite(self._x)) and np.all(np.isfinite(self._P))):
            self.reset_diverged()

    # -- divergence guard ------------------------------------------------------------------
    def _guarded_rls_update(self, u: np.ndarray) -> bool:
        """The RLS update with (u(k), y(k)); False (and the estimator reset, counted) when it diverged.

        Huge (finite) data can overflow theta, the RLS covariance or the sums behind
        ``parameter_variances`` to Inf/NaN, after which root finding / pinv raise; reset instead of
        failing or going on with NaNs.
        """
        try:
            with np.errstate(over="ignore", invalid="ignore"):
                self.rls.update(u, self._y_meas)
            # theta, P and the sandwich-covariance sums (parameter_variances) must all stay finite
            ok = all(bool(np.all(np.isfinite(a))) for a in (self.rls.theta, self.rls.P, getattr(self.rls, "_M", 0.0),
                                                           getattr(self.rls, "_H", 0.0)))
        except (np.linalg.LinAlgError, ValueError):
            ok = False
        if not ok:
            self.reset_diverged()
        return ok

    def forecast(self, u: np.ndarray, horizon: int) -> np.ndarray:
        """y for the next ``horizon`` steps (horizon, 1) with the current model (noise-free), ``u`` (m,)
        held or (horizon, m) given; does not change the estimator.

        As :meth:`kf_estimator.estimators.kalman.KalmanFilter.forecast`: between ``correct`` and
        ``predict`` the pending time update (with the noise estimate) is applied first.
        """
        U = forecast_inputs(u, horizon, self.m)
        ss, x = self.ss, self._x.copy()
        if self._w_hat is not None:
            x = ss.A @ x + ss.B @ U[0] + ss.G @ self._w_hat
        out = np.empty((horizon, 1))
        for h in range(horizon):
            out[h] = ss.C @ x + ss.D @ U[h]
            x = ss.A @ x + ss.B @ U[h]
        return out

    @property
    def x(self) -> np.ndarray:
        """Current state estimate (n,) (observer canonical coordinates of the current model)."""
        return self._x

    @property
    def P(self) -> np.ndarray:
        """Current state covariance (n, n)."""
        return self._Pc

    # -- ARMAX diagnostics -------------------------------------------------------------
    @property
    def parameter_names(self) -> list[str]:
        """Names of theta's entries: a1.., b1.., c1.."""
        return self.rls.names

    @property
    def parameters(self) -> np.ndarray:
        """Current theta (d,) (a view; copy to keep)."""
        return self.rls.theta

    def parameter_variances(self) -> np.ndarray:
        """Diagonal (d,) of the parameter covariance sigma^2 P M P (see armax_rls)."""
        return np.clip(np.diag(self.rls.parameter_covariance()), 0.0, None)

    @property
    def output_error_variance(self) -> float:
        """Moving variance of the last ``variance_window`` innovations (NaN before two)."""
        return self.moving_variance.value

    def current_model(self, name: str = "armax_rls", **fields: Any) -> StateSpaceModel:
        """The current estimate as an innovations model (observer canonical, K = Go, noise_variance
        sigma^2) with the ARMAX polynomials under ``polynomial``; ``fields`` go to StateSpaceModel."""
        A, B, C = self.rls.polynomials()
        poly = {"A": A.tolist(), "B": B.tolist() if self.m > 1 else B[0].tolist(), "C": C.tolist(),
                "D": [1.0], "F": [1.0], "nk": list(self.orders.nk) if self.m > 1 else self.orders.nk[0],
                "variable": "q^-1", "structure": "armax"}
        params = [Parameter(nm, float(v), std=float(s)) for nm, v, s in
                  zip(self.parameter_names, self.parameters, np.sqrt(self.parameter_variances()))]
        return StateSpaceModel(A=self.ss.A.copy(), B=self.ss.B.copy(), C=self.ss.C.copy(), D=self.ss.D.copy(),
                               Ts=self.Ts, K=self.ss.G.copy(), noise_variance=[[self.noise_variance]],
                               name=name, parameters=params, polynomial=poly, **fields)


def _poly_coefficients(key: str, value: Any) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim not in (1, 2) or not np.all(np.isfinite(arr)):
        raise ArmaxConfigError(f"model 'polynomial.{key}': expected a list of finite numbers, found {value!r:.80}")
    return np.atleast_2d(arr)


def armax_from_polynomial(polynomial: dict[str, Any], orders: Any = None) -> tuple[ArmaxOrders, np.ndarray]:
    """(orders, theta) of a model file's ``polynomial`` mapping (A, B, C, nk; D = F = 1) in q^-1.

    ``orders`` None: taken from the lengths (na = len(A) - 1, nb = len(B) - nk, nc = len(C) - 1).
    Otherwise the coefficients are truncated / zero-padded to ``orders``; a non-zero coefficient
    that does not fit, a non-monic A or C, a different nk, or D / F other than 1 raise
    ArmaxConfigError naming the key.
    """
    if not isinstance(polynomial, dict) or "A" not in polynomial or "B" not in polynomial:
        raise ArmaxConfigError("model 'polynomial': expected a mapping with at least A and B (ARMAX in q^-1)")
    for key in ("D", "F"):
        other = np.trim_zeros(np.asarray(polynomial.get(key, [1.0]), dtype=float).reshape(-1)[1:], "b")
        if other.size:
            raise ArmaxConfigError(
                f"model 'polynomial.{key}': an ARMAX model needs {key} = 1, found {polynomial[key]!r}")
    A = _poly_coefficients("A", polynomial["A"])[0]
    B = _poly_coefficients("B", polynomial["B"])
    C = _poly_coefficients("C", polynomial.get("C", [1.0]))[0]
    for key, p in (("A", A), ("C", C)):
        if p[0] != 1.0:
            raise ArmaxConfigError(f"model 'polynomial.{key}': expected a monic [1, ...] list, found {p.tolist()}")
    nk_raw = polynomial.get("nk", 0)
    nk_file = [int(v) for v in np.atleast_1d(nk_raw)]
    if len(nk_file) == 1:
        nk_file = nk_file * B.shape[0]
    if orders is None:
        nb = [len(np.trim_zeros(row, "b")) - nk for row, nk in zip(B, nk_file)]
        orders = [len(A) - 1, nb, len(C) - 1, nk_file]
    o = orders if isinstance(orders, ArmaxOrders) else ArmaxOrders.parse(orders, B.shape[0])
    if o.m != B.shape[0]:
        raise ArmaxConfigError(f"model 'polynomial.B': expected {o.m} input row(s), found {B.shape[0]}")
    if list(o.nk) != nk_file:
        raise ArmaxConfigError(f"model 'polynomial.nk': expected {list(o.nk)} (orders.nk), found {nk_raw!r}")

    def take(key: str, coeffs: np.ndarray, size: int) -> np.ndarray:
        rest = coeffs[size:]
        if np.any(rest != 0.0):
            raise ArmaxConfigError(
                f"model 'polynomial.{key}': {len(coeffs)} coefficients do not fit the order {size}; "
                f"found non-zero {rest.tolist()}")
        return np.concatenate([coeffs[:size], np.zeros(max(0, size - len(coeffs)))])

    parts = [take("A", A[1:], o.na)]
    for j, (nb, nk) in enumerate(zip(o.nb, o.nk)):
        row = B[j]
        if np.any(row[:nk] != 0.0):
            raise ArmaxConfigError(
                f"model 'polynomial.B': the first nk = {nk} coefficients must be 0, found {row[:nk].tolist()}")
        parts.append(take("B", row[nk:], nb))
    parts.append(take("C", C[1:], o.nc))
    return o, np.concatenate(parts)


ARMAX_OPTIONS = ("orders", "forgetting_factor", "initial_parameters", "initial_covariance", "variance_window",
                 "initial_noise_variance", "c_radius", "x0", "P0")


def build_armax(model: StateSpaceModel | None, prediction_period: float | None = None, *, orders: Any = None,
                forgetting_factor: float = DEFAULT_FORGETTING, initial_parameters: Any = None,
                initial_covariance: Any = None, variance_window: int = DEFAULT_WINDOW,
                initial_noise_variance: float | None = None, c_radius: float = DEFAULT_C_RADIUS,
                x0: Any = None, P0: Any = None) -> ArmaxTVKF:
    """The factory's ``"armax"`` kind: an :class:`ArmaxTVKF`, optionally initialised from ``model``.

    ``model`` (discrete) with an ARMAX ``polynomial`` gives theta(0) (unless
    ``initial_parameters``), the orders (unless ``orders``) and sigma^2(0) (its noise_variance);
    a model without one only fixes the number of inputs and Ts. The prediction period is the
    ARMAX sample time (default: the model's Ts); resampling is refused.
    """
    m = None
    if model is not None:
        if not model.is_discrete:
            raise ArmaxConfigError(f"model '{model.name}': the ARMAX estimator needs a discrete model (it has no Ts)")
        if model.p != 1:
            raise ArmaxConfigError(f"model '{model.name}': ARMAX is single-output, the model has {model.p} outputs")
        if prediction_period is not None and not np.isclose(prediction_period, model.Ts, rtol=1e-9, atol=0.0):
            raise ArmaxConfigError(f"'prediction_period': the ARMAX model runs at its sample time "
                                   f"{model.Ts} s, found {prediction_period}")
        prediction_period = model.Ts
        m = model.m
        if model.polynomial is not None and (orders is None or initial_parameters is None):
            o, theta = armax_from_polynomial(model.polynomial, orders)
            orders = o
            if initial_parameters is None:
                initial_parameters = theta
        if initial_noise_variance is None and model.noise_variance is not None:
            initial_noise_variance = float(model.noise_variance[0, 0])
    if orders is None:
        raise ArmaxConfigError("'orders': expected [na, nb, nc, nk] (no ARMAX polynomial to take them from)")
    if prediction_period is None:
        raise ArmaxConfigError(
            "'prediction_period': expected the ARMAX sample time in seconds (no model to take it from)")
    return ArmaxTVKF(orders, float(prediction_period), forgetting_factor=forgetting_factor,
                     initial_parameters=initial_parameters, initial_covariance=initial_covariance,
                     variance_window=variance_window,
                     initial_noise_variance=1.0 if initial_noise_variance is None else initial_noise_variance,
                     x0=x0, P0=P0, m=m, c_radius=c_radius)


register_estimator("armax", build_armax, ARMAX_OPTIONS,
                   "recursive ARMAX (RELS with forgetting) + time-varying Kalman filter")
