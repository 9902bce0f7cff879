"""Small dense linear algebra shared by the model and the estimators (no rclpy, numpy/scipy only).

Covariances are kept exactly symmetric (:func:`sym`, :func:`sym_inplace`); square roots of
positive semi-definite matrices come from Cholesky with a rank-revealing fallback
(:func:`robust_sqrt`), an eigen-decomposition with clipped eigenvalues (:func:`psd_sqrt`) or a
reduced eigen-factor (:func:`reduced_factor`); :func:`inverse_spd` inverts a small symmetric
positive-definite matrix through LAPACK's Cholesky; :func:`readonly` and :func:`readonly_view`
hand out arrays a caller cannot change in place.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.linalg import lapack

__all__ = ["inverse_spd", "psd_sqrt", "readonly", "readonly_view", "reduced_factor", "robust_sqrt", "sym",
           "sym_inplace"]


def sym(M: np.ndarray) -> np.ndarray:
    """The symmetric part ``(M + M') / 2`` of a square matrix (a new array)."""
    return 0.5 * (M + M.T)


def sym_inplace(M: np.ndarray) -> np.ndarray:
    """``M`` replaced by its symmetric part (the numbers of :func:`sym`, without a new array); returns ``M``."""
    M += M.T
    M *= 0.5
    return M


def psd_sqrt(M: np.ndarray) -> np.ndarray:
    """A square root L (k, k) with L L' = M of a symmetric PSD ``M``; negative eigenvalues clipped to 0."""
    lam, V = np.linalg.eigh(sym(M))
    return V * np.sqrt(np.clip(lam, 0.0, None))


def reduced_factor(M: np.ndarray, scale: float | None = None, tol: float = 1e-12) -> np.ndarray:
    """Factor L (k, r) with L L' ~ M keeping only the r eigen-directions above ``tol * scale``.

    ``scale`` defaults to M's largest eigenvalue; passing the scale of the quantity M was derived
    from drops the rounding residue of a difference that should be zero.
    """
    lam, V = np.linalg.eigh(sym(M))
    top = float(lam.max()) if lam.size else 0.0
    ref = top if scale is None else scale
    keep = lam > tol * ref if ref > 0 else np.zeros(lam.shape, dtype=bool)
    return np.ascontiguousarray(V[:, keep] * np.sqrt(lam[keep]))


_LOWER: dict[int, np.ndarray] = {}   # k -> np.tri(k): lower-triangle masks (np.tril allocates and is slower)


def robust_sqrt(P: np.ndarray) -> np.ndarray:
    """A factor L (k, k) with L L' = P of a symmetric PSD ``P`` (k, k) (its lower triangle is read).

    Never raises. Cholesky (LAPACK dpotrf, L lower triangular), else - P singular, or indefinite by
    rounding - the pivoted Cholesky (dpstrf): L = Pi [L11 0; L21 0] with the rank r it reveals,
    stopping once no pivot above k eps max(diag P) is left (exact to rounding for a PSD P; of an
    indefinite P the rest is dropped). A non-finite ``P`` gives a non-finite factor, so that the
    caller's non-finite guard sees it.
    """
    L, info = lapack.dpotrf(P, lower=1)
    if info == 0:
        return L
    if not math.isfinite(float(P.sum())):
        return np.full(P.shape, np.nan)
    F, piv, rank, _ = lapack.dpstrf(P, lower=1)
    k = P.shape[0]
    lower = _LOWER.get(k)
    if lower is None:
        lower = _LOWER[k] = np.tri(k)
    F *= lower
    F[:, rank:] = 0.0
    return F.take(piv.argsort(), axis=0)   # rows back in P's order


_EYES: dict[int, np.ndarray] = {}


def inverse_spd(S: np.ndarray) -> np.ndarray:
    """Inverse (k, k) of a small symmetric positive-definite ``S``, exactly symmetric.

    Scalar fast path, else LAPACK Cholesky (dpotrf/dpotrs, reads the lower triangle); when ``S`` is
    not positive definite: the LU inverse, or the pseudo-inverse if it is singular. A (1, 1) ``S``
    that is not positive gives 0 (no information).
    """
    if S.shape == (1, 1):
        s = S[0, 0]
        return np.array([[1.0 / s]]) if s > 0.0 else np.zeros((1, 1))
    p = S.shape[0]
    eye = _EYES.get(p)
    if eye is None:
        eye = _EYES[p] = np.eye(p)
    c, info = lapack.dpotrf(S, lower=1)
    if info == 0:
        Si, info = lapack.dpotrs(c, eye, lower=1)
        if info == 0:
            return sym(Si)
    try:
        Si = np.linalg.inv(S)
    except np.linalg.LinAlgError:
        Si = np.linalg.pinv(S)
    return sym(Si)


def readonly(a: object) -> np.ndarray:
    """A float copy of ``a`` that cannot be written."""
    out = np.array(a, dtype=float)
    out.flags.writeable = False
    return out


def readonly_view(a: np.ndarray) -> np.ndarray:
    """A view of ``a`` that cannot be written (``a`` itself stays writeable)."""
    v = a.view()
    v.flags.writeable = False
    return v
