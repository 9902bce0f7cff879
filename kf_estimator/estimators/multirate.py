"""Offline multi-rate runner: predict every step, correct every N-th step.

The schedule is :func:`is_correction_step` — the ONE definition shared with the ROS node
scheduler: step k (k = 0, 1, ...) corrects iff ``k % correction_every == 0``. Between
corrections ``Estimator.step`` is called with ``y=None``, so the prediction published at
step k is the (k - j)-step-ahead one from the last corrected step j; with
``correction_every = 10`` (seed 000) the prediction just before each correction is the
10-step-ahead prediction. ``steps_ahead[k]`` records k - j (0 before the first correction).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .base import Estimator, EstimatorConfigError
from .guard import MahalanobisGate, NISGuard, guarded_step


def is_correction_step(k: int, correction_every: int = 1) -> bool:
    """True when step ``k`` (0-based) is corrected under a correction every ``correction_every`` steps."""
    return k % correction_every == 0


def check_correction_every(correction_every: object) -> int:
    """``correction_every`` as an int >= 1, else ValueError naming it."""
    if isinstance(correction_every, bool) or not isinstance(correction_every, (int, np.integer)) \
            or correction_every < 1:
        raise EstimatorConfigError(
            f"option 'correction_every': expected an integer >= 1 (steps), found {correction_every!r}")
    return int(correction_every)


@dataclass
class Trace:
    """Per-step record of an offline run (T steps, p outputs, n states, H horizon).

    y_pred (T, p) prediction y(k|j); innovation (T, p) (NaN where not corrected/measured);
    S (T, p, p); nis (T,); n_measured (T,); y_corr (T, p); x (T, n) state after the correction;
    P_diag (T, n); corrected (T,) bool; steps_ahead (T,) k - (last corrected step before k);
    forecast (T, H, p) outputs y(k+1..k+H | k) or None when horizon = 0.
    """

    y_pred: np.ndarray
    innovation: np.ndarray
    S: np.ndarray
    nis: np.ndarray
    n_measured: np.ndarray
    y_corr: np.ndarray
    x: np.ndarray
    P_diag: np.ndarray
    corrected: np.ndarray
    steps_ahead: np.ndarray
    forecast: np.ndarray | None = None

    @property
    def S_diag(self) -> np.ndarray:
        """(T, p) diagonal of S."""
        return np.diagonal(self.S, axis1=1, axis2=2)


def _record(a: np.ndarray, cols: int, key: str) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.ndim == 1 and cols == 1:
        a = a.reshape(-1, 1)
    if a.ndim == 1 and cols == 0:
        a = a.reshape(-1, 0)
    if a.ndim != 2 or a.shape[1] != cols:
        raise EstimatorConfigError(f"argument '{key}': expected an array of shape (T, {cols}), found shape {a.shape}")
    return a


def run(estimator: Estimator, u: np.ndarray, y: np.ndarray, correction_every: int = 1,
        horizon: int = 0, forecast_input: str = "hold", guard: NISGuard | None = None,
        gate: MahalanobisGate | None = None) -> Trace:
    """Run ``estimator`` over the record u (T, m), y (T, p) from its current state.

    ``correction_every``: correct on steps k with ``is_correction_step(k, correction_every)``.
    ``horizon`` > 0: after each step also record ``estimator.forecast`` of the next ``horizon``
    outputs, with the current input held (``forecast_input="hold"``, what an online node can do)
    or the recorded future inputs (``"record"``, held past the end).
    ``guard``: run every step through :func:`kf_estimator.estimators.guard.guarded_step` with
    this NIS divergence guard, exactly as the estimator nodes do (None: plain ``step``), and
    with the measurement ``gate`` if given (it needs a guard; see :class:`MahalanobisGate`).
    """
    if gate is not None and guard is None:
        raise EstimatorConfigError("argument 'gate': a Mahalanobis gate runs inside guarded_step; give a 'guard' too")
    N = check_correction_every(correction_every)
    if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 0:
        raise EstimatorConfigError(f"argument 'horizon': expected an integer >= 0 (steps), found {horizon!r}")
    if forecast_input not in ("hold", "record"):
        raise EstimatorConfigError(f"argument 'forecast_input': expected 'hold' or 'record', found {forecast_input!r}")
    n, m, p = estimator.n, estimator.m, estimator.p
    u = _record(u, m, "u")
    y = _record(y, p, "y")
    if u.shape[0] != y.shape[0]:
        raise EstimatorConfigError(
            f"arguments 'u'/'y': expected the same number of steps, found {u.shape[0]} and {y.shape[0]}")
    T = y.shape[0]
    tr = Trace(
        y_pred=np.empty((T, p)), innovation=np.empty((T, p)), S=np.empty((T, p, p)), nis=np.empty(T),
        n_measured=np.zeros(T, dtype=int), y_corr=np.empty((T, p)), x=np.empty((T, n)), P_diag=np.empty((T, n)),
        corrected=np.zeros(T, dtype=bool), steps_ahead=np.zeros(T, dtype=int),
        forecast=np.empty((T, horizon, p)) if horizon > 0 else None,
    )
    last = None
    for k in range(T):
        yk = y[k] if is_correction_step(k, N) else None
        r = estimator.step(u[k], yk) if guard is None else guarded_step(estimator, guard, u[k], yk, gate)
        tr.y_pred[k], tr.innovation[k], tr.S[k], tr.nis[k] = r.y_pred, r.innovation, r.S, r.nis
        tr.n_measured[k], tr.y_corr[k], tr.x[k], tr.corrected[k] = r.n_measured, r.y_corr, r.x, r.corrected
        tr.P_diag[k] = np.diagonal(r.P)
        tr.steps_ahead[k] = 0 if last is None else k - last
        if r.corrected:
            last = k
        if horizon:
            if forecast_input == "hold":
                U = estimator._u_last if estimator._u_last is not None else u[k]
            else:
                idx = np.minimum(np.arange(k + 1, k + 1 + horizon), T - 1)
                U = u[idx]
            tr.forecast[k] = estimator.forecast(U, horizon)
    return tr
