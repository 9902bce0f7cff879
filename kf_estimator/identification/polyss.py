"""Polynomial (idpoly) models and their innovations state-space form (MATLAB ``idss(idpoly)``).

A SISO polynomial model in the backward shift ``q^-1`` (sample time ``Ts`` seconds)::

    A(q) y(t) = B(q) / F(q) u(t) + C(q) / D(q) e(t)        e white, variance lambda

with monic A, C, D, F (``[1, x1, ..., xn]``) and B including its ``nk`` leading zeros
(``[0]*nk + [b1, ..., b_nb]``). G = B / (A F) is the input transfer function, H = C / (A D)
the (monic) noise transfer function. :func:`poly_to_ss` realises them as::

    x[k+1] = A x[k] + B u[k] + K e[k]        y[k] = C x[k] + D u[k] + e[k]

When F = D = 1 (ARX, ARMAX) G and H share the poles of A and one observer-canonical
realisation of order max(len(A), len(B), len(C)) - 1 is used; otherwise G and H are realised
separately (scipy ``tf2ss``) and stacked block-diagonally (the same layout MATLAB prints for a
Box-Jenkins model). The realisation differs from MATLAB's scaling; G and H are identical.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.linalg import block_diag
from scipy.signal import BadCoefficients, tf2ss

from ..model.statespace import StateSpaceModel
from .errors import IdentificationError


def _monic(name: str, p: np.ndarray) -> np.ndarray:
    p = np.atleast_1d(np.asarray(p, dtype=float))
    if p.size == 0 or p[0] != 1.0:
        raise IdentificationError(f"polynomial {name}: expected a monic coefficient list [1, ...] in q^-1, "
                                  f"found {p.tolist()}")
    return p


@dataclass
class Polynomials:
    """Coefficients (q^-1, ascending delay) of one SISO polynomial model; Ts in seconds."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    F: np.ndarray
    Ts: float
    nk: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for key in ("A", "C", "D", "F"):
            setattr(self, key, _monic(key, getattr(self, key)))
        self.B = np.atleast_1d(np.asarray(self.B, dtype=float))

    @property
    def G_tf(self) -> tuple[np.ndarray, np.ndarray]:
        """(num, den) of G = B / (A F) in q^-1."""
        return self.B, np.convolve(self.A, self.F)

    @property
    def H_tf(self) -> tuple[np.ndarray, np.ndarray]:
        """(num, den) of H = C / (A D) in q^-1."""
        return self.C, np.convolve(self.A, self.D)

    def to_dict(self) -> dict[str, Any]:
        """Plain-list form for the model file's ``polynomial`` key."""
        return {"A": self.A.tolist(), "B": self.B.tolist(), "C": self.C.tolist(),
                "D": self.D.tolist(), "F": self.F.tolist(), "nk": int(self.nk),
                "variable": "q^-1", **self.extra}


def _pad(*polys: np.ndarray) -> list[np.ndarray]:
    """Right-pad q^-1 coefficient lists to a common length (same transfer function)."""
    L = max(len(p) for p in polys)
    return [np.concatenate([p, np.zeros(L - len(p))]) for p in polys]


def _tf2ss(num: np.ndarray, den: np.ndarray) -> tuple[np.ndarray, ...]:
    """scipy ``tf2ss`` without its warning about the leading zeros a delay puts in num."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BadCoefficients)
        return tf2ss(num, den)


def _siso_ss(num: np.ndarray, den: np.ndarray) -> tuple[np.ndarray, ...]:
    """Controller-canonical (A, B, C, D) of num/den given in q^-1 (equal lengths after padding)."""
    num, den = _pad(num, den)
    if len(den) == 1:
        return np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), np.array([[num[0] / den[0]]])
    return _tf2ss(num, den)


def poly_to_ss(poly: Polynomials, noise_variance: float | np.ndarray | None = None,
               **model_fields: Any) -> StateSpaceModel:
    """The innovations state-space model with the same G and H as ``poly``.

    ``noise_variance`` (lambda, scalar) is copied into the model; extra keyword arguments
    (name, inputs, outputs, parameters, provenance, ...) are passed to StateSpaceModel.
    """
    trivial_F = len(np.trim_zeros(poly.F[1:], "b")) == 0
    trivial_D = len(np.trim_zeros(poly.D[1:], "b")) == 0
    if trivial_F and trivial_D:
        # joint realisation of [G H] = [B C] / A: transpose of the SIMO tf2ss of [B; C] / A
        B, C, A = _pad(poly.B, poly.C, poly.A)
        if len(A) == 1:
            As, Bm, Cm, Dm, K = (np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)),
                                 np.array([[B[0]]]), np.zeros((0, 1)))
        else:
            a_s, b_s, c_s, d_s = _tf2ss(np.vstack([B, C]), A)
            As, Bm, K, Cm = a_s.T, c_s[0:1].T, c_s[1:2].T, b_s.T
            Dm = d_s[0:1, :]
            if not np.isclose(d_s[1, 0], 1.0):
                raise ValueError("noise model C/A is not monic")
    else:
        ag, bg, cg, dg = _siso_ss(*poly.G_tf)
        num_h, den_h = poly.H_tf
        ah, bh, ch, dh = _siso_ss(num_h, den_h)
        As = block_diag(ag, ah)
        Bm = np.vstack([bg, np.zeros((ah.shape[0], 1))])
        K = np.vstack([np.zeros((ag.shape[0], 1)), bh])
        Cm = np.hstack([cg, ch])
        Dm = dg
    lam = None if noise_variance is None else np.atleast_2d(np.asarray(noise_variance, dtype=float))
    fields = {"polynomial": poly.to_dict(), **model_fields}
    return StateSpaceModel(A=As, B=Bm, C=Cm, D=Dm, Ts=float(poly.Ts), K=K, noise_variance=lam, **fields)


def polyval_qinv(p: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Evaluate sum_k p[k] z^-k at the complex points ``z``."""
    zi = 1.0 / np.asarray(z, dtype=complex)
    return np.polyval(np.asarray(p, dtype=float)[::-1], zi)
