"""The matrices every black-box state-space estimate carries: the innovations form.

    x(k+1) = A x(k) + B u(k) + K e(k)        y(k) = C x(k) + D u(k) + e(k),   E[e e'] = noise_variance

A (n, n), B (n, m), C (p, n), D (p, m), K (n, p), noise_variance (p, p); in discrete time per
sample, in continuous time per second (noise_variance then a spectral density).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class InnovationsForm:
    """The innovations-form matrices (module docstring); the results of the subspace step, the
    prediction-error search and the candidates' refinement extend it."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    K: np.ndarray
    noise_variance: np.ndarray
