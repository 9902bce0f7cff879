"""Known-truth systems and records for the state-space identification tests (not a test module)."""
from __future__ import annotations

import numpy as np
from scipy.linalg import solve_discrete_lyapunov


def _modal_A(rng: np.random.Generator, n: int, rmin: float, rmax: float) -> np.ndarray:
    """Real block-diagonal A with poles of radius in [rmin, rmax] (pairs, one real pole if n odd)."""
    blocks = []
    while len(blocks) * 2 < n - (n % 2):
        r, th = rng.uniform(rmin, rmax), rng.uniform(0.15, 2.8)
        blocks.append(np.array([[r * np.cos(th), r * np.sin(th)], [-r * np.sin(th), r * np.cos(th)]]))
    A = np.zeros((n, n))
    i = 0
    for b in blocks:
        A[i:i + 2, i:i + 2] = b
        i += 2
    if n % 2:
        A[i, i] = rng.choice([-1, 1]) * rng.uniform(rmin, rmax) if rng.random() < 0.3 else rng.uniform(rmin, rmax)
    return A


def hankel_sv(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Hankel singular values of a stable discrete system (descending)."""
    P = solve_discrete_lyapunov(A, B @ B.T)
    Q = solve_discrete_lyapunov(A.T, C.T @ C)
    return np.sort(np.sqrt(np.abs(np.linalg.eigvals(P @ Q))))[::-1]


def random_stable_system(rng: np.random.Generator, n: int, m: int, p: int,
                         rmin: float = 0.3, rmax: float = 0.95, hsv_ratio: float = 0.02,
                         min_gap: float = 0.15):
    """(A, B, C): a well-conditioned random stable discrete system.

    Poles of radius in [rmin, rmax] at least ``min_gap`` apart, every Hankel singular value
    at least ``hsv_ratio`` times the largest, SISO zeros at least ``min_gap`` from every pole.
    """
    for _ in range(1000):
        A = _modal_A(rng, n, rmin, rmax)
        lam = np.linalg.eigvals(A)
        if n > 1 and np.min([abs(a - b) for i, a in enumerate(lam) for b in lam[i + 1:]]) < min_gap:
            continue
        T = rng.normal(size=(n, n))
        if np.linalg.cond(T) > 20:
            continue
        A = T @ A @ np.linalg.inv(T)
        B, C = rng.normal(size=(n, m)), rng.normal(size=(p, n))
        hsv = hankel_sv(A, B, C)
        if hsv[-1] < hsv_ratio * hsv[0]:
            continue
        if m == 1 and p == 1 and n > 1:
            import control as ct
            z = ct.ss(A, B, C, 0, 1).zeros()
            if len(z) and np.min(np.abs(z[:, None] - lam[None, :])) < min_gap:
                continue
        return A, B, C
    raise RuntimeError("no random system met the conditioning rules")


def frf(A, B, C, D, w: np.ndarray) -> np.ndarray:
    """Discrete frequency response (len(w), p, m) at z = exp(i w)."""
    n = A.shape[0]
    out = np.empty((len(w), C.shape[0], B.shape[1]), dtype=complex)
    for k, wk in enumerate(w):
        out[k] = C @ np.linalg.solve(np.exp(1j * wk) * np.eye(n) - A, B) + D
    return out


def frf_error(G_est: np.ndarray, G_true: np.ndarray) -> float:
    """Relative 2-norm error ||G_est - G_true|| / ||G_true|| over the grid and channels."""
    return float(np.linalg.norm(G_est - G_true) / np.linalg.norm(G_true))


def oe_record(rng: np.random.Generator, A, B, C, N: int, snr_db: float = 20.0):
    """(u, y, y_clean): random binary input (+-1), output-error data with white noise at snr_db."""
    from scipy.signal import dlsim
    m, p = B.shape[1], C.shape[0]
    u = rng.choice([-1.0, 1.0], size=(N, m))
    _, yc, _ = dlsim((A, B, C, np.zeros((p, m)), 1.0), u)
    yc = yc.reshape(N, p)
    sigma = yc.std(axis=0) / 10 ** (snr_db / 20)
    return u, yc + rng.normal(size=(N, p)) * sigma, yc
