"""Zero-order-hold discretisation of a continuous model, noise included (Van Loan).

For a continuous model with noise spectral densities (Q, R, N) sampled every ``Ts``
seconds with the input held over the interval:

* A_d, B_d: zero-order hold (``scipy.signal.cont2discrete``, method ``"zoh"``);
* process noise: ``Q_d = int_0^Ts e^{A t} G Q G' e^{A' t} dt`` by Van Loan's matrix
  exponential; the discrete model then has G_d = I (n, n);
* measurement noise: ``R_d = R / Ts`` (white noise averaged over one sample);
* cross covariance: ``N_d = Gamma G N / Ts`` with ``Gamma = int_0^Ts e^{A t} dt``.
"""
from __future__ import annotations

import numpy as np
from scipy.linalg import expm
from scipy.signal import cont2discrete

from ..linalg import sym
from .statespace import StateSpaceModel


def van_loan(A: np.ndarray, Qc: np.ndarray, Ts: float) -> tuple[np.ndarray, np.ndarray]:
    """(Phi, Q_d): ``Phi = e^{A Ts}`` and ``Q_d = int_0^Ts e^{A t} Qc e^{A' t} dt``.

    A (n, n), Qc (n, n) symmetric (already G Q G'), Ts in seconds.
    """
    n = A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -A
    M[:n, n:] = Qc
    M[n:, n:] = A.T
    E = expm(M * Ts)
    Phi = E[n:, n:].T
    Qd = Phi @ E[:n, n:]
    return Phi, sym(Qd)


def _integral_expm(A: np.ndarray, Ts: float) -> np.ndarray:
    """``int_0^Ts e^{A t} dt`` (n, n) via the augmented matrix exponential."""
    n = A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = A
    M[:n, n:] = np.eye(n)
    return expm(M * Ts)[:n, n:]


def discretise(model: StateSpaceModel, Ts: float) -> StateSpaceModel:
    """The discrete-time model at sample time ``Ts`` (seconds).

    A discrete model is returned unchanged when its Ts equals ``Ts``; resampling a
    discrete model to another Ts is refused (identify it at the rate it will run at).
    """
    if not (np.isfinite(Ts) and Ts > 0):
        raise ValueError(f"prediction period must be a positive number of seconds, found {Ts!r}")
    if model.is_discrete:
        if not np.isclose(model.Ts, Ts, rtol=1e-9, atol=0.0):
            raise ValueError(
                f"model '{model.name}' is discrete with Ts = {model.Ts} s; it cannot run at a "
                f"prediction period of {Ts} s (use the model's Ts or a continuous model)"
            )
        return model
    Ad, Bd, Cd, Dd, _ = cont2discrete((model.A, model.B, model.C, model.D), Ts, method="zoh")
    noise = model.noise()
    GQG = noise.G @ noise.Q @ noise.G.T
    _, Qd = van_loan(model.A, sym(GQG), Ts)
    Rd = noise.R / Ts
    Nd = _integral_expm(model.A, Ts) @ noise.G @ noise.N / Ts
    P0 = model.P0
    return model.with_changes(
        A=Ad, B=Bd, C=Cd, D=Dd, Ts=float(Ts),
        K=None, noise_variance=None,
        Q=Qd, R=Rd, N=Nd, G=np.eye(model.n), P0=P0,
        provenance={**model.provenance, "discretised_from": "continuous", "discretisation": "zoh+van_loan"},
    )
