"""Models and known-truth records shared by the estimator tests (not a test module)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from kf_estimator.model.model_file import load_model
from kf_estimator.model.statespace import StateSpaceModel

MODELS = Path(__file__).resolve().parents[1] / "config" / "models"


def seed_model(name: str) -> StateSpaceModel:
    """A shipped model file by stem, e.g. ``seed000_linsys2``."""
    return load_model(MODELS / f"{name}.yaml")


def simulate(A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray, G: np.ndarray, Q: np.ndarray,
             R: np.ndarray, N: np.ndarray, T: int, seed: int, x0: np.ndarray | None = None,
             u_std: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u (T, m), y (T, p), x (T, n)) of ``x+ = A x + B u + G w``, ``y = C x + D u + v`` with
    jointly Gaussian [w; v] ~ N(0, [[Q, N], [N', R]]) and white Gaussian inputs."""
    rng = np.random.default_rng(seed)
    n, m, p, g = A.shape[0], B.shape[1], C.shape[0], G.shape[1]
    joint = np.block([[Q, N], [N.T, R]])
    lam, V = np.linalg.eigh(joint)
    L = V * np.sqrt(np.clip(lam, 0, None))
    wv = rng.standard_normal((T, g + p)) @ L.T
    u = u_std * rng.standard_normal((T, m))
    x = np.zeros(n) if x0 is None else x0.copy()
    X, Y = np.empty((T, n)), np.empty((T, p))
    for k in range(T):
        X[k] = x
        Y[k] = C @ x + D @ u[k] + wv[k, g:]
        x = A @ x + B @ u[k] + G @ wv[k, :g]
    return u, Y, X


def correlated_model() -> StateSpaceModel:
    """A 3-state, 2-output discrete model with process/measurement cross covariance N != 0."""
    A = np.array([[0.9, 0.2, 0.0], [-0.2, 0.85, 0.1], [0.0, 0.0, 0.7]])
    B = np.array([[0.5], [0.0], [1.0]])
    C = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 1.0]])
    D = np.array([[0.0], [0.1]])
    G = np.array([[1.0, 0.0], [0.3, 1.0], [0.0, 0.5]])
    Q = np.array([[0.04, 0.01], [0.01, 0.09]])
    R = np.array([[0.05, 0.01], [0.01, 0.08]])
    N = np.array([[0.02, 0.0], [0.01, 0.03]])
    return StateSpaceModel(A=A, B=B, C=C, D=D, Ts=0.1, G=G, Q=Q, R=R, N=N, name="correlated3",
                           x0=np.zeros(3), P0=np.eye(3))


def independent_noise(model: StateSpaceModel, name: str) -> StateSpaceModel:
    """``model`` with its noise description (:meth:`StateSpaceModel.noise`: G, Q, R; the
    innovations form G = K, Q = R = noise_variance) and N = 0: process and measurement noise
    drawn apart."""
    nz = model.noise()
    return model.with_changes(G=nz.G, Q=nz.Q, R=nz.R, N=np.zeros_like(nz.N), name=name)


def uncorrelated_model(outputs: int = 2) -> StateSpaceModel:
    """:func:`correlated_model` with N = 0 (:func:`independent_noise`), keeping its first
    ``outputs`` outputs (1 or 2)."""
    m = correlated_model()
    m = m.with_changes(C=m.C[:outputs], D=m.D[:outputs], R=m.R[:outputs, :outputs], N=m.N[:, :outputs])
    return independent_noise(m, f"uncorrelated3_p{outputs}")


def simulate_model(model: StateSpaceModel, T: int, seed: int, u_std: float = 1.0
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`simulate` with a discrete model's own noise description."""
    nz = model.noise()
    return simulate(model.A, model.B, model.C, model.D, nz.G, nz.Q, nz.R, nz.N, T, seed, u_std=u_std)
