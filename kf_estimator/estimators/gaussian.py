"""The Gaussian correction shared by the KF and the EKF (Joseph form, correlated noise).

Prior x (n,), P (n, n); measured rows only: innovation e (q,), output Jacobian Cs (q, n),
Rs (q, q), Ns (g, q) = E[w v_s'] for the q measured entries. With ``S = Cs P Cs' + Rs``::

    M  = P Cs' S^-1                x(k|k) = x + M e                      (filter gain)
    Mw = Ns S^-1                   w(k|k) = Mw e                         (noise estimate)
    P(k|k) = (I - M Cs) P (I - M Cs)' + M Rs M'                          (Joseph form)
    X  = cov(x~(k|k), w~) = -M Ns'   (for this optimal M)                 (n, g)
    Qw = cov(w~) = Q - Ns S^-1 Ns'                                       (g, g)

and the time update with the transition Jacobian F (n, n) is::

    x(k+1|k) = f(x(k|k), u) + G w(k|k)
    P(k+1|k) = F P(k|k) F' + G Qw G' + F X G' + G X' F'

(for a general gain M, X = -(I - M Cs) P Cs' Mw' - M (Ns' - Rs Mw'), which is -M Ns' for the
optimal one; the result is the classic correlated-noise predictor ``Kp = (A P C' + G N) S^-1``).
Without N all the w-terms vanish.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..linalg import inverse_spd, sym
from .base import StepResult


@dataclass
class Correction:
    """What one correction produced (shapes in the module docstring)."""

    x: np.ndarray
    P: np.ndarray
    S: np.ndarray
    S_inv: np.ndarray
    M: np.ndarray
    nis: float
    w_hat: np.ndarray | None = None
    X: np.ndarray | None = None
    Qw: np.ndarray | None = None


def joseph_correct(x: np.ndarray, P: np.ndarray, e: np.ndarray, Cs: np.ndarray, Rs: np.ndarray,
                   Ns: np.ndarray | None, Q: np.ndarray | None, eye: np.ndarray) -> Correction:
    """One Joseph-form correction (module docstring); ``Ns``/``Q`` None when uncorrelated."""
    PCt = P.dot(Cs.T)
    S = Cs.dot(PCt) + Rs
    if S.shape == (1, 1):
        Si = 1.0 / S if S[0, 0] > 0.0 else np.zeros((1, 1))
    else:
        S = sym(S)
        Si = inverse_spd(S)
    M = PCt.dot(Si)
    IMC = eye - M.dot(Cs)
    Pc = IMC.dot(P).dot(IMC.T) + M.dot(Rs).dot(M.T)
    Pc = sym(Pc)
    Sie = Si.dot(e)
    out = Correction(x=x + M.dot(e), P=Pc, S=S, S_inv=Si, M=M, nis=float(e.dot(Sie)))
    if Ns is not None:
        Mw = Ns.dot(Si)
        out.w_hat = Ns.dot(Sie)
        out.X = -M.dot(Ns.T)
        Qw = Q - Mw.dot(Ns.T)
        out.Qw = sym(Qw)
    return out


def predict_covariance(F: np.ndarray, Pc: np.ndarray, G: np.ndarray, GQG: np.ndarray,
                       X: np.ndarray | None = None, Qw: np.ndarray | None = None) -> np.ndarray:
    """P(k+1|k) = F P F' + G Qw G' + F X G' + G X' F' (the w-terms only when X/Qw given)."""
    Pn = F.dot(Pc).dot(F.T)
    if X is None:
        Pn += GQG
    else:
        FXG = F.dot(X).dot(G.T)
        Pn += G.dot(Qw).dot(G.T) + FXG + FXG.T
    return sym(Pn)


class ViewsOfBuffers:
    """A class whose preallocated buffers are written through views (``a[...] = ...`` into a
    slice of a larger array). ``copy.deepcopy`` and pickle turn each view into an array of its
    own, so the views are made by :meth:`_views` at construction and again when a copy is
    restored (``__setstate__``): a copied filter computes what the original does."""

    def _views(self) -> None:
        raise NotImplementedError

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._views()


class JosephCovariance(ViewsOfBuffers):
    """P(k|k) and P(k+1|k) of one correction (every output measured) and time update from one
    Joseph-form product. With H the output and F the transition Jacobian, gains
    ``M = P H' S^-1`` and ``Kp = F M + G N S^-1``, the errors of x(k|k), x(k+1|k) written in
    the prior error, v and w::

        J = [[I - M H, -M, 0], [F - Kp H, -Kp, G]]       Pa = blkdiag(P, [[R, N'], [N, Q]])
        J Pa J' = [[P(k|k), .], [., P(k+1|k)]]          (2n, 2n)

    a sum of positive semi-definite terms (the numbers of :func:`joseph_correct` followed by
    :func:`predict_covariance`), made exactly symmetric as ``B + B'`` with B half of it (the
    1/sqrt(2) is folded into J's constants ``J / sqrt(2) = E0 - [M; Kp] Ca``). F and H are
    constant (given once) or :meth:`set_jacobians` per step.
    """

    def __init__(self, G: np.ndarray, Q: np.ndarray, R: np.ndarray, N: np.ndarray,
                 F: np.ndarray | None = None, H: np.ndarray | None = None) -> None:
        n, g = G.shape
        p = R.shape[0]
        na = n + p + g
        self._h = h = math.sqrt(0.5)
        self._n = n
        self._E0 = np.zeros((2 * n, na))
        self._E0[:n, :n], self._E0[n:, n + p:] = h * np.eye(n), h * G
        self._Ca = np.zeros((p, na))
        self._Ca[:, n:n + p] = h * np.eye(p)
        self._Pa = np.zeros((na, na))
        self._Pa[n:n + p, n:n + p], self._Pa[n:n + p, n + p:], self._Pa[n + p:, n:n + p] = R, N.T, N
        self._Pa[n + p:, n + p:] = Q
        self._views()
        if F is not None and H is not None:
            self.set_jacobians(F, H)

    def _views(self) -> None:
        n = self._n
        self._E0_F = self._E0[n:, :n]
        self._Ca_H = self._Ca[:, :n]
        self._Pa_P = self._Pa[:n, :n]

    def set_jacobians(self, F: np.ndarray, H: np.ndarray) -> None:
        """Transition Jacobian F (n, n) and output Jacobian H (p, n) of this step."""
        np.multiply(F, self._h, out=self._E0_F)
        np.multiply(H, self._h, out=self._Ca_H)

    def joint(self, P: np.ndarray, K2: np.ndarray) -> np.ndarray:
        """J Pa J' (2n, 2n), exactly symmetric, for the prior P (n, n) and gains K2 = [M; Kp] (2n, p)."""
        self._Pa_P[...] = P
        J = self._E0 - K2.dot(self._Ca)
        Bh = J.dot(self._Pa).dot(J.T)
        return Bh + Bh.T


def step_is_finite(out: np.ndarray, joint: np.ndarray) -> bool:
    """States/outputs ``out`` finite and the diagonal of the joint covariance finite (a non-finite
    covariance entry shows on the diagonal of a PSD matrix or spreads to it through J Pa J')."""
    return math.isfinite(sum(out.tolist()) + sum(joint.diagonal().tolist()))


def _unit_components(Rn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(W (k, r), sign (r,)) with ``Rn = W diag(sign) W'`` for a symmetric (k, k) covariance and
    r = its rank: eigen-decomposition of its correlation matrix (scale-free), eigenvalues within
    k eps of 0 dropped (rounding; the correlation matrix's largest is >= 1), sign -1 only for an
    Rn that is not positive semi-definite."""
    d = np.sqrt(np.maximum(np.diag(Rn), 0.0))
    on = d > 0.0
    lam, V = np.linalg.eigh(Rn[np.ix_(on, on)] / np.outer(d[on], d[on]))
    keep = np.abs(lam) > Rn.shape[0] * np.finfo(float).eps * float(np.max(np.abs(lam), initial=1.0))
    W = np.zeros((Rn.shape[0], int(keep.sum())))
    W[on] = d[on, None] * (V[:, keep] * np.sqrt(np.abs(lam[keep])))
    return W, np.sign(lam[keep])


class JosephStep(ViewsOfBuffers):
    """One fused step (correction with every output measured, then time update) of the Gaussian
    filter on a constant model ``x+ = A x + B u + G w``, ``y = C x + D u + v`` (E[wv'] = N).

    The numbers of :func:`joseph_correct` followed by :func:`predict_covariance` (Joseph form, the
    joint ``J Pa J'`` of :class:`JosephCovariance`) in 11 numpy calls on preallocated buffers.
    Every product runs over the L = 2p + 2n quantities
    ``r = [y(k|k); x(k|k); x(k+1|k); C x(k+1|k)]`` of the step, each affine,
    ``r = Wx x + Wu u + (E P C' + GNe) S^-1 e`` with ``E = [C; I; A; CA]`` and
    ``GNe = [0; 0; G N; C G N]`` (correlated noise only):

    * buffer ``_F`` stacks, as rows of length L: ``E0' / sqrt(2)`` (the errors of r in
      ``a = [x~; v; w; v(k+1)]`` before the correction, the noise ``[v; w; v(k+1)]`` (covariance
      ``Rn = blkdiag([[R, N'], [N, Q]], R)``) written as ``Wn`` times rank(Rn) uncorrelated unit
      components: na = n + rank(Rn) rows), the gain rows ``(E P C')'`` (p, written per step),
      ``GNe'`` (p rows, when correlated), ``Wx'`` (n), ``Wu'`` (m);
    * states: ``r = z F[na:]`` with ``z = [S^-1 e; (S^-1 e); x; u]`` (one product);
    * ``J / sqrt(2) = F[:na + p (+ p)]' [I; V'; (V')] = (E0 - (E P C' + GNe) S^-1 Ca) / sqrt(2)``
      (``V' = -S^-1 Ca / sqrt(2)``, ``Ca = [C, I, 0, 0] blkdiag(I, Wn)``), ``B = J Pa J' / 2`` with
      ``Pa = blkdiag(P, I)`` and ``J Pa J' = B + B'`` (exactly symmetric; the
      v(k+1) block makes its C x(k+1|k) rows the next step's ``C P(k+1|k)`` and
      ``S(k+1) = C P(k+1|k) C' + R``, kept with ``C x(k+1|k)`` for the next call when it gets the
      same x, P objects back, else computed from them);
    * a last column, the sum of the L: its entry of r is the sum of r, its diagonal entry of
      ``J Pa J'`` the sum of all L x L entries; a NaN / Inf anywhere in the step's states or
      covariances shows in these two (the finiteness check).
    """

    def __init__(self, A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray, G: np.ndarray,
                 Q: np.ndarray, R: np.ndarray, N: np.ndarray, correlated: bool) -> None:
        n, m = B.shape
        p, g = C.shape[0], G.shape[1]
        L = 2 * p + 2 * n
        nc = p if correlated else 0                                   # noise-gain rows
        h = math.sqrt(0.5)
        self.n, self.p, self.nc = n, p, nc
        eye = np.eye(n)
        Ex = np.hstack([C.T, eye, A.T, (C @ A).T])                    # E' (n, L)
        Rn = np.zeros((2 * p + g, 2 * p + g))                        # covariance of the noise [v; w; v(k+1)]
        Rn[:p, :p], Rn[:p, p:p + g], Rn[p:p + g, :p], Rn[p:p + g, p:p + g], Rn[p + g:, p + g:] = R, N.T, N, Q, R
        Wn, sign = _unit_components(Rn)
        na = n + Wn.shape[1]
        E0n = np.zeros((2 * p + g, L))                               # errors of r in the noise, / sqrt(2)
        E0n[p:p + g, p + n:] = h * np.hstack([G.T, (C @ G).T])
        E0n[p + g:, p + 2 * n:] = h * np.eye(p)
        E0t = np.vstack([h * Ex, Wn.T @ E0n])
        rows = [E0t, np.zeros((p, L))]
        if correlated:
            GN = G @ N
            rows.append(np.hstack([np.zeros((p, p + n)), GN.T, (C @ GN).T]))
        rows += [Ex, np.hstack([D.T, np.zeros((m, n)), B.T, (C @ B).T])]
        F = np.vstack(rows)
        self._na = na
        self._F = np.hstack([F, F.sum(axis=1, keepdims=True)])       # column L: the sum of r (finiteness)
        self._ExT = np.hstack([Ex, Ex.sum(axis=1, keepdims=True)])
        self._L = L
        self._z = np.zeros(p + nc + n + m)                            # [S^-1 e; (S^-1 e); x; u]
        self._zx = slice(p + nc, p + nc + n)
        self._zu = slice(p + nc + n, p + nc + n + m)
        self._LT = np.zeros((na + p + nc, na))                        # [I; V'; V']
        self._LT[:na] = np.eye(na)
        Ca = np.hstack([C, Wn[:p]])                                   # [C, I, 0, 0] on [x~; Wn units]
        self._Ca_h = -h * Ca                                          # V' = S^-1 Ca_h
        self._Ca_h2 = np.vstack([self._Ca_h] * (2 if correlated else 1))
        self._si = np.zeros(())                                       # S^-1 (p = 1)
        self._Pa = np.zeros((na, na))                                 # blkdiag(P, diag(sign))
        self._Pa[n:, n:] = np.diag(sign)
        self._views()
        self._C, self._Ct, self._D, self._R = C, np.ascontiguousarray(C.T), D, R
        self._has_D = bool(np.any(D != 0.0))
        # carried from the last step: x(k+1|k), C x(k+1|k), P(k+1|k), C P(k+1|k), S(k+1)
        self._x_last = self._cx = self._P_last = self._CP = self._S = None

    def _views(self) -> None:
        n, p, nc, na = self.n, self.p, self.nc, self._na
        self._F_gain = self._F[na:na + p]
        self._F_J = self._F[:na + p + nc].T                           # (L, na + p + nc)
        self._F_out = self._F[na:]
        self._LV = self._LT[na:]
        self._LV1 = self._LT[na:na + p]
        self._Pa_P = self._Pa[:n, :n]

    def step(self, x: np.ndarray, P: np.ndarray, u: np.ndarray, y: np.ndarray
             ) -> tuple[StepResult, np.ndarray, np.ndarray, bool]:
        """(StepResult of the correction, x(k+1|k) (n,), P(k+1|k) (n, n), all of them finite)
        from the prior x (n,), P (n, n), input u (m,) and a finite measurement y (p,)."""
        n, p = self.n, self.p
        if P is self._P_last:
            CP, S = self._CP, self._S
        else:
            CP = self._C.dot(P)
            S = CP.dot(self._Ct) + self._R
            if p > 1:
                S = sym(S)
        y_pred = self._cx if x is self._x_last else self._C.dot(x)
        if self._has_D:
            y_pred = y_pred + self._D.dot(u)
        e = y - y_pred
        z = self._z
        z[self._zx] = x
        z[self._zu] = u
        if p == 1:
            s = S.item(0)
            si = 1.0 / s if s > 0.0 else 0.0
            e0 = e.item(0)
            nis = e0 * e0 * si
            z[0] = g = e0 * si
            if self.nc:
                z[1] = g
            self._si[()] = si                                         # a 0-d array: numpy's fast scalar path
            np.multiply(self._Ca_h2, self._si, out=self._LV)
        else:
            Si = inverse_spd(S)
            sie = Si.dot(e)
            nis = float(e.dot(sie))
            z[:p] = sie
            np.dot(Si, self._Ca_h, out=self._LV1)
            if self.nc:
                z[p:2 * p] = sie
                self._LV[p:] = self._LV1
        np.dot(CP, self._ExT, out=self._F_gain)                       # (E P C')'
        out = z.dot(self._F_out)                                      # [y(k|k); x(k|k); x(k+1|k); C x(k+1|k)]
        J = self._F_J.dot(self._LT)                                   # J / sqrt(2)  (L, na)
        self._Pa_P[...] = P
        Bh = J.dot(self._Pa).dot(J.T)
        Bs = Bh.T.copy()                                              # J Pa J' = B' + B, exactly symmetric
        Bs += Bh                                                      # (faster than Bh + Bh.T, the same numbers)
        i1, i2, L = p + n, p + 2 * n, self._L
        x_next, P_next = out[i1:i2], Bs[i1:i2, i1:i2]
        self._x_last, self._cx, self._P_last = x_next, out[i2:L], P_next
        self._CP, self._S = Bs[i2:L, i1:i2], Bs[i2:L, i2:L]
        result = StepResult(y_pred, e, S, nis, p, out[:p], out[p:i1], Bs[p:i1, p:i1], True)
        return result, x_next, P_next, math.isfinite(out.item(L) + Bs.item(L, L))
