"""Fit and loss figures exactly as MATLAB's System Identification Toolbox defines them.

All functions take measured ``y`` and model output ``yhat`` of shape (N,) or (N, p) and
return one value per output channel (shape (p,)) unless stated otherwise.
"""
from __future__ import annotations

import numpy as np


def _2d(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    return a.reshape(len(a), -1)


def fit_percent(y: np.ndarray, yhat: np.ndarray) -> np.ndarray:
    """MATLAB ``compare`` fit (NRMSE): 100 (1 - ||y - yhat|| / ||y - mean(y)||), per output."""
    y, yhat = _2d(y), _2d(yhat)
    num = np.linalg.norm(y - yhat, axis=0)
    den = np.linalg.norm(y - y.mean(axis=0), axis=0)
    return 100.0 * (1.0 - num / np.where(den > 0, den, np.nan))


def fit_energy_percent(y: np.ndarray, yhat: np.ndarray) -> np.ndarray:
    """The seed-001 FIT: 100 (1 - sum (y - yhat)^2 / sum y^2), per output."""
    y, yhat = _2d(y), _2d(yhat)
    num = np.sum((y - yhat) ** 2, axis=0)
    den = np.sum(y ** 2, axis=0)
    return 100.0 * (1.0 - num / np.where(den > 0, den, np.nan))


def mse(y: np.ndarray, yhat: np.ndarray) -> np.ndarray:
    """Mean squared error per output."""
    y, yhat = _2d(y), _2d(yhat)
    return np.mean((y - yhat) ** 2, axis=0)


def loss_function(residuals: np.ndarray) -> float:
    """det(E' E / N) of the prediction errors (N, p): MATLAB's LossFcn (scalar)."""
    e = _2d(residuals)
    return float(np.linalg.det(e.T @ e / e.shape[0]))


def fpe(residuals: np.ndarray, n_parameters: int) -> float:
    """Akaike's final prediction error: det(E'E/N) (1 + d/N) / (1 - d/N) (MATLAB ``fpe``)."""
    e = _2d(residuals)
    N, d = e.shape[0], n_parameters
    if d >= N:
        return float("inf")
    return loss_function(e) * (1.0 + d / N) / (1.0 - d / N)


def aic(residuals: np.ndarray, n_parameters: int) -> float:
    """MATLAB's raw AIC: N log det(E'E/N) + 2 d + N (p log 2 pi + p)."""
    e = _2d(residuals)
    N, p = e.shape
    return float(N * np.log(loss_function(e)) + 2 * n_parameters + N * (p * np.log(2 * np.pi) + p))
