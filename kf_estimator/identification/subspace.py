"""Subspace identification of a discrete innovations model: CVA-weighted N4SID with a state-sequence fit.

Method (Larimore's canonical variate analysis in the N4SID framework, van Overschee & De Moor
1996, ch. 4; Bauer 2005 for its statistical properties). It is chosen because

* the CVA weights make the singular values canonical correlations (between 0 and 1, independent
  of signal scaling), a clean statistic for order selection;
* CVA is the asymptotically most accurate weighting for open-loop data (Bauer & Ljung 2002);
* the states come out as a fixed linear map of the past data, so A, B, C, D follow from one
  least-squares fit of consecutive states and K from the residual covariances via the DARE,
  with no inversion of an ill-conditioned observability matrix.

Steps, with past horizons ``sy`` (outputs), ``su`` (inputs) and future horizon ``r`` (MATLAB's
``N4Horizon = [r sy su]``), data scaled to unit standard deviation per channel:

1. block-Hankel rows Uf (r m), Wp = [Up (su m); Yp (sy p)], Yf (r p) over M columns;
2. one QR (LQ) of [Uf; Wp; Yf] / sqrt(M): Yf = L31 Q1 + L32 Q2 + L33 Q3;
3. SVD of W1 L32 with W1 = (L32 L32' + L33 L33')^-1/2 (future outputs with the future inputs
   projected out): singular values = canonical correlations s_i;
4. for order n the state sequence X = S_n^-1/2 U_n' W1 L32 L22^+ Wp (pseudo-inverse by SVD);
5. [X(t+1); y(t)] = [A B; C D] [X(t); u(t)] + [w; v] by least squares; Q, R, S of (w, v);
6. if A has poles on or outside radius ``MAX_RADIUS`` they are reflected into the unit disc
   (:func:`reflect_unstable`) and B is re-estimated from the state equation with A fixed;
7. K and the innovation covariance from the DARE (:func:`kf_estimator.estimators.design.dare_design`).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import qr, svd

from ..estimators.design import dare_design
from ..linalg import sym
from .errors import IdentificationError
from .innovations import InnovationsForm

#: eigenvalue radius the stabilisation pulls unstable poles to
MAX_RADIUS = 0.9999


@dataclass
class SubspaceModel(InnovationsForm):
    """A discrete innovations model from the subspace step (original signal units).

    A (n, n), B (n, m), C (p, n), D (p, m), K (n, p), noise_variance (p, p) innovation covariance.
    ``stabilised`` tells whether step 6 had to act; ``notes`` says what it did.
    """

    stabilised: bool = False
    notes: list[str] = field(default_factory=list)


def subspace_samples(m: int, p: int, horizons: tuple[int, int, int]) -> int:
    """Fewest samples :class:`Subspace` takes with horizons (r, sy, su): as many Hankel columns
    as the data matrix has rows."""
    r, sy, su = horizons
    rows = r * m + su * m + sy * p + r * p
    return rows + max(sy, su) + r - 1


def subspace_max_order(m: int, p: int, horizons: tuple[int, int, int]) -> int:
    """Highest order :class:`Subspace` estimates with horizons (r, sy, su): the number of
    canonical correlations between the r p future outputs and the su m + sy p past data."""
    r, sy, su = horizons
    return int(min(r * p, su * m + sy * p))


def hankel_rows(x: np.ndarray, start: int, count: int, M: int, step: int) -> np.ndarray:
    """Stacked block rows x[start + step*i : start + step*i + M].T for i = 0..count-1 ((count*q), M)."""
    if count == 0:
        return np.zeros((0, M))
    return np.vstack([x[start + step * i: start + step * i + M].T for i in range(count)])


def _inv_sqrt(S: np.ndarray, rel: float = 1e-12) -> tuple[np.ndarray, np.ndarray]:
    """(S^-1/2, S^1/2) of a symmetric PSD matrix, eigenvalues floored at rel * max."""
    w, V = np.linalg.eigh(sym(S))
    w = np.maximum(w, rel * max(w.max(), 1e-300))
    return (V / np.sqrt(w)) @ V.T, (V * np.sqrt(w)) @ V.T


class Subspace:
    """The order-independent part of the subspace computation for one record (steps 1-3).

    u (N, m), y (N, p); horizons (r, sy, su). ``singular_values`` (canonical correlations) are
    available after construction; :meth:`model` returns the estimate for one order.
    """

    def __init__(self, u: np.ndarray, y: np.ndarray, horizons: tuple[int, int, int]) -> None:
        r, sy, su = (int(h) for h in horizons)
        if r < 1 or sy < 1 or su < 0:
            raise IdentificationError(
                f"subspace horizons (r, sy, su) must be r >= 1, sy >= 1, su >= 0; found {horizons}")
        N, m = u.shape
        p = y.shape[1]
        s = max(sy, su)
        M = N - s - r + 1
        if N < subspace_samples(m, p, (r, sy, su)):
            raise IdentificationError(
                f"{N} samples are too few for the subspace horizons (r, sy, su) = {horizons}: "
                f"need at least {subspace_samples(m, p, (r, sy, su))} samples; use shorter horizons or more data")
        self.N, self.m, self.p, self.horizons = N, m, p, (r, sy, su)
        self.u_scale = np.where(u.std(axis=0) > 0, u.std(axis=0), 1.0) if m else np.ones(0)
        self.y_scale = np.where(y.std(axis=0) > 0, y.std(axis=0), 1.0)
        us, ys = u / self.u_scale, y / self.y_scale
        Uf = hankel_rows(us, s, r, M, 1)
        Up = hankel_rows(us, s - 1, su, M, -1)
        Yp = hankel_rows(ys, s - 1, sy, M, -1)
        Yf = hankel_rows(ys, s, r, M, 1)
        self._Wp = np.vstack([Up, Yp])
        H = np.vstack([Uf, self._Wp, Yf]) / np.sqrt(M)
        Rq = qr(H.T, mode="r", check_finite=False)[0]
        L = Rq[: H.shape[0]].T
        i1, i2 = r * m, r * m + self._Wp.shape[0]
        # pinv(L22) by SVD with a relative cut-off: the same for every order
        self._L22_pinv = np.linalg.pinv(L[i1:i2, i1:i2], rcond=1e-10)
        L32, L33 = L[i2:, i1:i2], L[i2:, i2:]
        self._W1, self._W1inv = _inv_sqrt(L32 @ L32.T + L33 @ L33.T)
        U, sv, Vt = svd(self._W1 @ L32, full_matrices=False, check_finite=False)
        self._U, self.singular_values = U, sv
        self._L32 = L32
        self._us, self._ys, self._s, self._M = us, ys, s, M
        self.max_order = subspace_max_order(m, p, (r, sy, su))

    def model(self, n: int, feedthrough: bool = False) -> SubspaceModel:
        """The innovations model of order n (1 <= n <= max_order), in original signal units."""
        if not 1 <= n <= self.max_order:
            raise IdentificationError(
                f"order {n} is outside what the horizons support (1..{self.max_order}); "
                f"increase the future horizon r (now {self.horizons[0]})")
        m, p, M, s = self.m, self.p, self._M, self._s
        Un, sn = self._U[:, :n], self.singular_values[:n]
        sn = np.maximum(sn, 1e-12 * max(self.singular_values[0], 1e-300))
        # state map J: X = J Wp (steps 4)
        J = (Un.T / np.sqrt(sn)[:, None]) @ self._W1 @ self._L32 @ self._L22_pinv
        X = J @ self._Wp  # (n, M), columns t = s .. s+M-1
        us, ys = self._us[s: s + M], self._ys[s: s + M]
        Z = np.vstack([X[:, :-1], us[:-1].T])
        Theta_x, *_ = np.linalg.lstsq(Z.T, X[:, 1:].T, rcond=None)
        A, B = Theta_x[:n].T, Theta_x[n:].T
        Zy = Z if feedthrough else X[:, :-1]
        Theta_y, *_ = np.linalg.lstsq(Zy.T, ys[:-1], rcond=None)
        C = Theta_y[:n].T
        D = Theta_y[n:].T if feedthrough else np.zeros((p, m))
        notes: list[str] = []
        stabilised = False
        if np.max(np.abs(np.linalg.eigvals(A))) >= MAX_RADIUS:
            stabilised = True
            A, moved = reflect_unstable(A)
            notes.append(f"least-squares A had {moved} pole(s) on or outside radius {MAX_RADIUS}: "
                         "reflected into the unit disc, B re-estimated")
            if m:
                B = np.linalg.lstsq(us[:-1], (X[:, 1:] - A @ X[:, :-1]).T, rcond=None)[0].T
        W = X[:, 1:] - A @ X[:, :-1] - B @ us[:-1].T
        V = ys[:-1].T - C @ X[:, :-1] - D @ us[:-1].T
        T = W.shape[1]
        Q, R, S = W @ W.T / T, V @ V.T / T, W @ V.T / T
        try:
            design = dare_design(A, C, np.eye(n), Q, R, S)
            K, Lam = design.predictor_gain, design.S
            if np.max(np.abs(np.linalg.eigvals(A - K @ C))) >= 1.0:
                raise np.linalg.LinAlgError("predictor not stable")
        except (np.linalg.LinAlgError, ValueError):
            K, Lam = np.zeros((n, p)), R
            notes.append("Riccati equation had no stabilising solution: K set to zero")
        su_, sy_ = self.u_scale, self.y_scale
        return SubspaceModel(
            A=A, B=B / su_[None, :] if m else B, C=sy_[:, None] * C,
            D=(sy_[:, None] * D / su_[None, :]) if m else D, K=K / sy_[None, :],
            noise_variance=sy_[:, None] * Lam * sy_[None, :], stabilised=stabilised, notes=notes)


def reflect_unstable(A: np.ndarray, max_radius: float = MAX_RADIUS) -> tuple[np.ndarray, int]:
    """(A', count): eigenvalues with |lambda| >= max_radius moved to min(1/|lambda|, max_radius) at the same angle.

    Reflection 1/conj(lambda) keeps the amplitude response shape (an all-pass factor); real
    matrices stay real because conjugate pairs move together.
    """
    lam, V = np.linalg.eig(A)
    r = np.abs(lam)
    bad = r >= max_radius
    if not bad.any():
        return A, 0
    r_new = np.where(bad, np.minimum(1.0 / np.maximum(r, 1e-300), max_radius), r)
    lam_new = np.where(bad, lam / np.maximum(r, 1e-300) * r_new, lam)
    A_new = (V @ np.diag(lam_new) @ np.linalg.inv(V)).real
    return A_new, int(bad.sum())
