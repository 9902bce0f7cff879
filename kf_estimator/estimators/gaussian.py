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

from dataclasses import dataclass

import numpy as np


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


def inverse_spd(S: np.ndarray) -> np.ndarray:
    """Inverse of a small symmetric positive-definite matrix (scalar fast path; pinv if singular)."""
    if S.shape == (1, 1):
        s = S[0, 0]
        return np.array([[1.0 / s]]) if s > 0.0 else np.zeros((1, 1))
    try:
        Si = np.linalg.inv(S)
    except np.linalg.LinAlgError:
        Si = np.linalg.pinv(S)
    return 0.5 * (Si + Si.T)


def joseph_correct(x: np.ndarray, P: np.ndarray, e: np.ndarray, Cs: np.ndarray, Rs: np.ndarray,
                   Ns: np.ndarray | None, Q: np.ndarray | None, eye: np.ndarray) -> Correction:
    """One Joseph-form correction (module docstring); ``Ns``/``Q`` None when uncorrelated."""
    PCt = P.dot(Cs.T)
    S = Cs.dot(PCt) + Rs
    if S.shape == (1, 1):
        Si = 1.0 / S if S[0, 0] > 0.0 else np.zeros((1, 1))
    else:
        S = 0.5 * (S + S.T)
        Si = inverse_spd(S)
    M = PCt.dot(Si)
    IMC = eye - M.dot(Cs)
    Pc = IMC.dot(P).dot(IMC.T) + M.dot(Rs).dot(M.T)
    Pc = 0.5 * (Pc + Pc.T)
    Sie = Si.dot(e)
    out = Correction(x=x + M.dot(e), P=Pc, S=S, S_inv=Si, M=M, nis=float(e.dot(Sie)))
    if Ns is not None:
        Mw = Ns.dot(Si)
        out.w_hat = Ns.dot(Sie)
        out.X = -M.dot(Ns.T)
        Qw = Q - Mw.dot(Ns.T)
        out.Qw = 0.5 * (Qw + Qw.T)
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
    return 0.5 * (Pn + Pn.T)
