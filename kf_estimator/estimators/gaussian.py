"""The Gaussian correction shared by the KF and the EKF (Joseph form, correlated noise).

Prior x (n,), P (n, n); measured rows only: innovation e (q,), output Jacobian Cs (q, n),
Rs (q, q), Ns (g, q) = E[w v_s'] for the q measured entries. With ``S = Cs P Cs' + Rs``::

    M  = P Cs' S^-1                x(k|k) = x + M e                      (filter gain)
    Mw = Ns S^-1                   w(k|k) = Mw e                         (noise estimate)
    P(k|k) = (I - M Cs) P (I - M Cs)' + M Rs M'                          (Joseph form)
    X  = cov(x~(k|k), w~) = -(I - M Cs) P Cs' Mw' - M (Ns' - Rs Mw')     (n, g)
    Qw = cov(w~) = Q - Ns S^-1 Ns'                                       (g, g)

and the time update with the transition Jacobian F (n, n) is::

    x(k+1|k) = f(x(k|k), u) + G w(k|k)
    P(k+1|k) = F P(k|k) F' + G Qw G' + F X G' + G X' F'

(for the optimal M, X = -M Ns', and this is the classic correlated-noise predictor
``Kp = (A P C' + G N) S^-1``). Without N all the w-terms vanish.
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
    PCt = P @ Cs.T
    S = Cs @ PCt + Rs
    S = 0.5 * (S + S.T)
    Si = inverse_spd(S)
    M = PCt @ Si
    IMC = eye - M @ Cs
    Pc = IMC @ P @ IMC.T + M @ Rs @ M.T
    Pc = 0.5 * (Pc + Pc.T)
    Sie = Si @ e
    out = Correction(x=x + M @ e, P=Pc, S=S, S_inv=Si, M=M, nis=float(e @ Sie))
    if Ns is not None:
        Mw = Ns @ Si
        out.w_hat = Ns @ Sie
        out.X = -(IMC @ PCt) @ Mw.T - M @ (Ns.T - Rs @ Mw.T)
        Qw = Q - Mw @ Ns.T
        out.Qw = 0.5 * (Qw + Qw.T)
    return out


def predict_covariance(F: np.ndarray, Pc: np.ndarray, G: np.ndarray, GQG: np.ndarray,
                       X: np.ndarray | None = None, Qw: np.ndarray | None = None) -> np.ndarray:
    """P(k+1|k) = F P F' + G Qw G' + F X G' + G X' F' (the w-terms only when X/Qw given)."""
    Pn = F @ Pc @ F.T
    if X is None:
        Pn += GQG
    else:
        FXG = F @ X @ G.T
        Pn += G @ Qw @ G.T + FXG + FXG.T
    return 0.5 * (Pn + Pn.T)
