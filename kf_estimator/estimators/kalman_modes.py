"""The three update modes of :class:`~kf_estimator.estimators.kalman.KalmanFilter`, as strategy objects.

* :class:`TimeVarying` — the Riccati recursion: Joseph-form correction and covariance prediction
  (one fused :class:`~kf_estimator.estimators.gaussian.JosephStep` when every output is measured);
* :class:`SteadyState` — P fixed at a steady covariance, the gains of each measurement mask
  computed once (the DARE's, or the model's innovations gain K);
* :class:`ModelGain` — the model's fixed gain K with the exact, time-varying covariance of that
  predictor.

A mode decides how a correction without constant gains is made (:meth:`correct`), what the
prediction does to the covariance (:meth:`predict_covariance`) and how a step with every output
measured runs when no constant gains exist yet (:meth:`full_step`). Constant gains
(:class:`FixedGains`: the steady ones, or the time-varying ones once frozen) are applied by the
filter itself in one matrix-vector product, the same for every mode. A correction hands its time
update to the prediction as a :class:`PendingUpdate`.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from ..linalg import inverse_spd, readonly, sym
from .base import StepResult
from .gaussian import Correction, joseph_correct, predict_covariance

if TYPE_CHECKING:
    from .kalman import KalmanFilter

#: what a mode's correction returns: x(k|k) (n,), P(k|k) (n, n), the NIS, the pending time update and
#: the innovation covariance S (p, p) of every output when the correction computed it (else None)
CorrectionResult = tuple[np.ndarray, np.ndarray, float, "PendingUpdate", "np.ndarray | None"]


class FixedGains:
    """Precomputed constants of a frozen / steady correction of the rows ``idx`` (None = all).

    With Cs, Ds the measured rows and ``z = [x; u; y_s]`` (buffer ``z``), one step is ``out = WH z``::

        WH = [W | H],  W = [[I - M Cs, -M Ds], [A - Kp Cs, B - Kp Ds], [C - CM Cs, D - CM Ds], [-Cs, -Ds], [C, D]]
        H = [M; Kp; CM; I; 0]          (CM = C M)

    giving ``out = [x(k|k); x(k+1|k); y_corr; e; y_pred]`` (n, n, p, q, p rows). ``Kw = Kp - A M``
    (n, q) is the part of the predictor gain left to the prediction after the correction
    x(k|k) = x + M e: x(k+1|k) = A x(k|k) + B u + Kw e.
    """

    __slots__ = ("Kp", "Kw", "M", "P_post", "P_prior", "S", "S_inv", "WH", "cuts", "idx", "sinv11", "z")

    def __init__(self, idx: np.ndarray | None, A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray,
                 M: np.ndarray, Kp: np.ndarray, S: np.ndarray, S_inv: np.ndarray,
                 P_post: np.ndarray, P_prior: np.ndarray) -> None:
        self.idx = idx
        self.M, self.Kp = M, Kp
        self.Kw = Kp - A.dot(M)
        n, p, q = A.shape[0], C.shape[0], M.shape[1]
        Cs, Ds = (C, D) if idx is None else (C[idx], D[idx])
        CM = C @ M
        W = np.block([[np.eye(n) - M @ Cs, -M @ Ds], [A - Kp @ Cs, B - Kp @ Ds], [C - CM @ Cs, D - CM @ Ds],
                      [-Cs, -Ds], [C, D]])
        self.WH = np.ascontiguousarray(np.hstack([W, np.vstack([M, Kp, CM, np.eye(q), np.zeros((p, q))])]))
        self.z = np.zeros(self.WH.shape[1])
        self.cuts = (n, 2 * n, 2 * n + p, 2 * n + p + q)
        self.S, self.S_inv = readonly(S), S_inv
        self.P_post, self.P_prior = readonly(P_post), readonly(P_prior)
        self.sinv11 = float(S_inv[0, 0]) if S_inv.shape == (1, 1) else None


class PendingUpdate(NamedTuple):
    """The time update a correction leaves to the next ``predict`` (or ``forecast``)."""

    #: added to A x(k|k) + B u: G w(k|k) (correlated noise) or the fixed gain's share of K e; None: nothing
    x_shift: np.ndarray | None
    #: measured rows of the correction (p,) bool
    mask: np.ndarray
    #: every output was measured
    full: bool
    #: the constant gains the correction used, or None
    gains: FixedGains | None = None
    #: the Joseph correction (time-varying mode without constant gains), or None
    correction: Correction | None = None


def _rows(kf: KalmanFilter, mask: np.ndarray, key: bytes | None) -> tuple[np.ndarray, np.ndarray]:
    """(Cs (q, n), Rs (q, q)) of the measured rows (``key`` None: all of them)."""
    if key is None:
        return kf._C, kf._R
    return kf._C[mask], kf._R[np.ix_(mask, mask)]


class TimeVarying:
    """The time-varying Riccati filter; its gains are frozen by the filter once P has converged."""

    def fixed_gains(self, kf: KalmanFilter, mask: np.ndarray, key: bytes | None) -> FixedGains | None:
        return kf._frozen if key is None else None

    def correct(self, kf: KalmanFilter, e: np.ndarray, mask: np.ndarray, key: bytes | None) -> CorrectionResult:
        """Joseph-form correction of the measured rows."""
        Cs, Rs = _rows(kf, mask, key)
        Ns = (kf._N if key is None else kf._N[:, mask]) if kf._corr else None
        corr = joseph_correct(kf._x, kf._P, e, Cs, Rs, Ns, kf._Q, kf._eye)
        shift = None if corr.w_hat is None else kf._G.dot(corr.w_hat)
        return (corr.x, corr.P, corr.nis, PendingUpdate(shift, mask, key is None, None, corr), corr.S)

    def predict_covariance(self, kf: KalmanFilter, pend: PendingUpdate | None) -> tuple[np.ndarray, bool]:
        """(P(k+1|k), whether it follows a correction of every output)."""
        if pend is None:
            return predict_covariance(kf._A, kf._P, kf._G, kf._GQG), False
        if pend.correction is None:   # the frozen gains: P(k+1|k) is their prior
            return pend.gains.P_prior, True
        corr = pend.correction
        return predict_covariance(kf._A, kf._P, kf._G, kf._GQG, corr.X, corr.Qw), pend.full

    def full_step(self, kf: KalmanFilter, u: np.ndarray, y: np.ndarray) -> StepResult:
        """Every output measured, gains not frozen: one fused Joseph step (the numbers of ``correct`` +
        ``predict``)."""
        result, kf._x, P_next, finite = kf._joseph.step(kf._x, kf._P, u, y)
        if kf.freeze_tol > 0.0:
            kf._update_freeze(P_next, True)
        kf._P = P_next
        if not finite:
            kf.reset_diverged()
        return result


class SteadyState:
    """P fixed at ``P_fixed`` (n, n); the constant gains of each measurement mask from it, computed once."""

    def __init__(self, P_fixed: np.ndarray) -> None:
        self.P_fixed = P_fixed
        self._cache: dict[bytes, FixedGains] = {}

    def fixed_gains(self, kf: KalmanFilter, mask: np.ndarray, key: bytes | None) -> FixedGains:
        k = key if key is not None else b"all"
        c = self._cache.get(k)
        if c is None:
            c = self._cache[k] = kf._constants(mask, self.P_fixed)
        return c

    def correct(self, kf: KalmanFilter, e: np.ndarray, mask: np.ndarray, key: bytes | None) -> CorrectionResult:
        raise AssertionError("a steady-state filter always has constant gains")   # fixed_gains never fails

    def predict_covariance(self, kf: KalmanFilter, pend: PendingUpdate | None) -> tuple[None, bool]:
        """None: P stays the fixed one."""
        return None, False

    def full_step(self, kf: KalmanFilter, u: np.ndarray, y: np.ndarray) -> StepResult:
        raise AssertionError("a steady-state filter always has constant gains")


class ModelGain:
    """The model's innovations gain K, with the time-varying covariance of that fixed-gain predictor
    (its gains frozen by the filter once P has converged, like :class:`TimeVarying`)."""

    def __init__(self) -> None:
        self._terms: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

    def fixed_gains(self, kf: KalmanFilter, mask: np.ndarray, key: bytes | None) -> FixedGains | None:
        return kf._frozen if key is None else None

    def correct(self, kf: KalmanFilter, e: np.ndarray, mask: np.ndarray, key: bytes | None) -> CorrectionResult:
        """No filter correction (x(k|k) = x(k|k-1)); the time update adds K e."""
        Cs, Rs = _rows(kf, mask, key)
        S = Cs.dot(kf._P).dot(Cs.T) + Rs
        Si = inverse_spd(sym(S))
        nis = float(e.dot(Si.dot(e)))
        K = kf.system.K if key is None else kf.system.K[:, mask]
        return (kf._x, kf._P, nis, PendingUpdate(K.dot(e), mask, key is None), None)

    def terms(self, kf: KalmanFilter, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(F = A - K_s C_s, Qp = GQG' - G N_s K_s' - K_s N_s' G' + K_s R_s K_s') for the measured rows."""
        gkey = mask.tobytes()
        t = self._terms.get(gkey)
        if t is None:
            t = self._terms[gkey] = kf._fixed_gain_terms(mask)
        return t

    def predict_covariance(self, kf: KalmanFilter, pend: PendingUpdate | None) -> tuple[np.ndarray, bool]:
        """(P(k+1|k), whether it follows a correction of every output)."""
        if pend is None:
            return predict_covariance(kf._A, kf._P, kf._G, kf._GQG), False
        F, Qp = self.terms(kf, pend.mask)
        P_next = F.dot(kf._P).dot(F.T) + Qp
        return sym(P_next), bool(pend.mask.all())

    def full_step(self, kf: KalmanFilter, u: np.ndarray, y: np.ndarray) -> StepResult:
        """Every output measured, gains not frozen: ``correct`` + ``predict``."""
        result = kf._correct(y, u, kf._all, None)
        kf.predict(u)
        return result
