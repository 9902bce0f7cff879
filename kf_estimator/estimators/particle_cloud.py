"""The particle filter's pieces that hold no filter logic: resampling, lazily formed cloud moments,
and the named records of its cached noise terms and of the state it defers between calls.

Shapes: n states, Np particles (stored as columns, (n, Np)), q measured outputs of a correction.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..linalg import sym


def systematic_resample(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Indices (Np,) of a systematic resample of normalised ``weights`` (Np,): positions
    (U + j) / Np, U ~ U[0, 1); particle i gets ceil(Np c_i - U) - ceil(Np c_(i-1) - U) copies
    (c = cumulative weights), i.e. floor(Np w_i) or ceil(Np w_i) (O(Np), no search)."""
    Np = weights.size
    edges = np.cumsum(weights)
    edges *= Np
    edges -= rng.random()
    np.ceil(edges, out=edges)
    np.minimum(edges, Np, out=edges)   # a cumulative sum rounded above 1
    counts = edges.astype(np.intp)
    counts[-1] = Np
    counts[1:] -= counts[:-1].copy()
    return np.repeat(np.arange(Np), counts)


class CloudMoments:
    """Weighted mean ``x`` (n,) of the mixture sum_i w_i N(M_i, extra) of the means ``M = X + L V``
    (``X`` (n, Np), ``w`` (Np,), ``extra`` (n, n) or None, ``shift`` = (L (n, q), V (q, Np)) or None:
    M = X), and, formed on their first read, ``means`` M (n, Np) and the covariance ``P`` (n, n).
    ``X``, ``L`` and ``V`` are kept until then: they must not be changed in place."""

    def __init__(self, X: np.ndarray, w: np.ndarray, extra: np.ndarray | None,
                 shift: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        self.x = X.dot(w)
        if shift is not None:
            self.x += shift[0].dot(shift[1].dot(w))
        self._parts: tuple | None = (X, w, extra, shift)
        self._means: np.ndarray | None = X if shift is None else None
        self._P: np.ndarray | None = None

    @property
    def means(self) -> np.ndarray:
        if self._means is None:
            X, _, _, (L, V) = self._parts
            self._means = X + L.dot(V)
        return self._means

    @property
    def P(self) -> np.ndarray:
        if self._P is None:
            dX = self.means - self.x[:, None]
            _, w, extra, _ = self._parts
            # the weighted product, symmetrised after: a symmetric Gram product of sqrt(w) dX
            # would need a scaled copy of dX and a slower BLAS call
            P = (dX * w).dot(dX.T)
            if extra is not None:
                P += extra
            self._P, self._parts = sym(P), None   # the means stay: formed above
        return self._P


class MaskTerms(NamedTuple):
    """Noise terms of a measurement mask (q measured outputs)."""

    R_inv: np.ndarray              #: Rs^-1 (q, q)
    mean_map: np.ndarray | None    #: G Ns Rs^-1 (n, q), the process-noise mean per residual; None when N = 0


class TransitionNoise(NamedTuple):
    """Noise of a particle's transition x(k) ~ N(m_i, Sigma)."""

    Sigma: np.ndarray    #: (n, n)
    factor: np.ndarray   #: (n, r), factor @ factor.T = Sigma on its r non-zero directions


class OptimalGain(NamedTuple):
    """The optimal proposal's terms for one transition noise and measurement mask (q measured rows)."""

    S_inv: np.ndarray     #: (C_s Sigma C_s' + R_s)^-1 (q, q)
    L: np.ndarray         #: Kalman gain per particle Sigma C_s' S^-1 (n, q)
    F: np.ndarray         #: factor (n, r) of the posterior covariance
    S_output: np.ndarray  #: C Sigma C' + R (p, p), every output: the predictive spread added to the cloud's
    post: np.ndarray      #: posterior covariance (I - L C_s) Sigma (I - L C_s)' + L R_s L' (n, n)
    LF: np.ndarray        #: [L F] (n, q + r): the posterior draw X + [L F] [V; xi]
    fused: np.ndarray     #: [A | 0 | A L F] (n, n + 1 + q + r): the draw's linear prediction (column n: B u)


class CloudState:
    """What the particle filter defers between calls, reset together by the filter's ``reset``.

    The fields are set in place on every step rather than gathered into new record objects, since
    the step is short enough for the construction of two records per step to show in its time.

    ``particles``         the particles or mixture means (n, Np), as last formed (while ``draw`` is
                          set: the rows W[:n] of the undrawn cloud);
    ``draw``              None, or W = [X; 1; V; xi] (n + 1 + k, Np): a posterior draw
                          X + [L F] [V; xi] that the correction left to the fused linear prediction
                          ``[A | B u | A L F] W``, with ``draw_gain`` the :class:`OptimalGain` giving
                          [L F] (``LF``, k = its columns) and the fused matrix (``fused``);
    ``buffer``            the buffer of the last fused prediction, whose rows after the particles the
                          next correction's draw reuses, or None;
    ``noise_key``         None: the particles are points; else (mask, predictions since) of their
                          transition noise (:class:`TransitionNoise`);
    ``pending_mask``      None, or the measurement mask (bytes) of the correction whose time update
                          the next prediction makes; with it ``pending_V`` (residuals (q, Np) of the
                          particles, N != 0 only), ``pending_mean_map`` (G Ns Rs^-1 (n, q), N != 0
                          only) and ``pending_AX`` (A X of the particles when still theirs, else None);
    ``moments``           the :class:`CloudMoments` of the current cloud once formed, or None;
    ``restarted``         the divergence guard reset the filter inside this step's correction.
    """

    __slots__ = (
        "buffer",
        "draw",
        "draw_gain",
        "moments",
        "noise_key",
        "particles",
        "pending_AX",
        "pending_V",
        "pending_mask",
        "pending_mean_map",
        "restarted",
    )

    def __init__(self, particles: np.ndarray) -> None:
        self.particles = particles
        self.draw: np.ndarray | None = None
        self.draw_gain: OptimalGain | None = None
        self.buffer: np.ndarray | None = None
        self.noise_key: tuple[bytes, int] | None = None
        self.pending_mask: bytes | None = None
        self.pending_V: np.ndarray | None = None
        self.pending_mean_map: np.ndarray | None = None
        self.pending_AX: np.ndarray | None = None
        self.moments: CloudMoments | None = None
        self.restarted = False
