"""Discrete transfer functions from one input to p outputs with one shared denominator (seed 001).

    G_i(z) = (b_i0 z^m_i + b_i1 z^(m_i - 1) + ... + b_im_i) / (z^n + a_1 z^(n-1) + ... + a_n)

Realisation (MATLAB ``ss(tf(...))`` before its balancing): controller canonical form,
A = companion with first row -[a_1 .. a_n] and ones below the diagonal, B = e_1, row i of C
holding the numerator coefficients right-aligned (a numerator of degree n adds D = b_i0).
An optional state scaling s (n,) applies x = S x~ with S = diag(s): A~ = S^-1 A S,
B~ = S^-1 B, C~ = C S (the seed's printed matrices use s = (8, 4, 4, 8)).
Noise: output error (K = 0); the prediction-error weighting is ``output_covariance``.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy.signal import lfilter

from ...data.dataset import IOData
from ...model.statespace import Parameter, Signal
from ..errors import IdentificationError
from ..grey_structure import GreyStructure


def parameter_names(den_order: int, num_orders: Sequence[int]) -> list[str]:
    """Default names: a1..an, then b{i}_{k} for output i (1-based) and coefficient k = 0..m_i."""
    return [f"a{j + 1}" for j in range(den_order)] + [
        f"b{i + 1}_{k}" for i, m in enumerate(num_orders) for k in range(m + 1)]


def realise(a: np.ndarray, nums: Sequence[np.ndarray], scaling: np.ndarray | None = None
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C, D) of the shared-denominator transfer functions (see module docstring)."""
    n = len(a)
    A = np.zeros((n, n))
    A[0, :] = -np.asarray(a, dtype=float)
    A[1:, :-1] += np.eye(n - 1)
    B = np.zeros((n, 1))
    B[0, 0] = 1.0
    C = np.zeros((len(nums), n))
    D = np.zeros((len(nums), 1))
    for i, b in enumerate(nums):
        b = np.asarray(b, dtype=float)
        if len(b) - 1 > n:
            raise IdentificationError(f"shared-denominator TF: numerator order {len(b) - 1} of output {i + 1} "
                                      f"exceeds the denominator order {n} (improper)")
        if len(b) - 1 == n:
            D[i, 0] = b[0]
            C[i, :] = b[1:] - b[0] * np.asarray(a, dtype=float)
        else:
            C[i, n - len(b):] = b
    if scaling is not None:
        s = np.asarray(scaling, dtype=float)
        A = A * s[None, :] / s[:, None]
        B = B / s[:, None]
        C = C * s[None, :]
    return A, B, C, D


def split_theta(values: Sequence[float], den_order: int, num_orders: Sequence[int]
                ) -> tuple[np.ndarray, list[np.ndarray]]:
    """(a (n,), [b_i (m_i + 1,)]) from a parameter vector in :func:`parameter_names` order."""
    v = np.asarray(values, dtype=float)
    a, k, nums = v[:den_order], den_order, []
    for m in num_orders:
        nums.append(v[k:k + m + 1])
        k += m + 1
    return a, nums


def prefit(data: IOData | Sequence[IOData], den_order: int, num_orders: Sequence[int],
           output_covariance: np.ndarray | None = None, iterations: int = 10) -> np.ndarray:
    """Linear least-squares start in two steps.

    1. a by Steiglitz-McBride: the equation-error (ARX) fit D(q) y_i = N_i(q) u of all
       outputs jointly on data filtered by 1 / D_previous(q), repeated ``iterations`` times
       (the first pass is plain ARX), the errors of output i weighted by 1 / sqrt(Lambda_ii);
    2. with D fixed, each numerator by output-error least squares of y_i on u / D(q) (lagged).

    Returns the parameter vector in :func:`parameter_names` order.
    """
    recs = [data] if isinstance(data, IOData) else list(data)
    n, p = den_order, len(num_orders)
    lam = np.ones(p) if output_covariance is None else np.diag(np.atleast_2d(output_covariance))
    d_b = sum(m + 1 for m in num_orders)
    den = np.ones(1)
    for _ in range(iterations + 1):
        rows, rhs = [], []
        for rec in recs:
            u = lfilter([1.0], den, rec.u[:, 0])
            N = rec.N
            for i, m in enumerate(num_orders):
                y = lfilter([1.0], den, rec.y[:, i])
                w = 1.0 / np.sqrt(lam[i])
                Phi = np.zeros((N, n + d_b))
                for j in range(1, n + 1):
                    Phi[j:, j - 1] = -y[:-j]
                off = n + sum(mm + 1 for mm in num_orders[:i])
                for k in range(m + 1):
                    lag = n - m + k  # b_ik multiplies z^(m - k) / z^n = q^-(n - m + k)
                    Phi[lag:, off + k] = u[:N - lag] if lag else u
                rows.append(w * Phi[n:])
                rhs.append(w * y[n:])
        theta, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
        new = np.r_[1.0, theta[:n]]
        if not np.all(np.abs(np.roots(new)) < 1.0):
            break
        den = new
    if len(den) == 1:
        return theta
    a = den[1:]
    nums = []
    for i, m in enumerate(num_orders):
        rows, rhs = [], []
        for rec in recs:
            uf = lfilter([1.0], den, rec.u[:, 0])
            Phi = np.zeros((rec.N, m + 1))
            for k in range(m + 1):
                lag = n - m + k
                Phi[lag:, k] = uf[:rec.N - lag] if lag else uf
            rows.append(Phi)
            rhs.append(rec.y[:, i])
        nums.append(np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0])
    return np.concatenate([a, *nums])


def structure(den_order: int, num_orders: Sequence[int], Ts: float,
              initial: Sequence[float] | None = None, data: IOData | Sequence[IOData] | None = None,
              output_covariance: np.ndarray | None = None, names: Sequence[str] | None = None,
              scaling: Sequence[float] | None = None, inputs: list[Signal] | None = None,
              outputs: list[Signal] | None = None, name: str | None = None) -> GreyStructure:
    """The shared-denominator TF grey structure (output error, K = 0).

    Initial values: ``initial`` if given, else the least-squares :func:`prefit` on ``data``,
    else 1e-6 for every parameter (the seed's choice).
    """
    try:
        den_order, num_orders, Ts = int(den_order), [int(m) for m in num_orders], float(Ts)
    except (TypeError, ValueError):
        raise IdentificationError(f"shared-denominator TF: expected an integer den_order, a list of integer "
                                  f"num_orders and a number Ts (s); found {den_order!r}, {num_orders!r}, "
                                  f"{Ts!r}") from None
    if den_order < 1 or any(m < 0 for m in num_orders):
        raise IdentificationError(f"shared-denominator TF: orders must be den >= 1, num >= 0; "
                                  f"found {den_order}, {num_orders}")
    if any(m > den_order for m in num_orders):
        raise IdentificationError(f"shared-denominator TF: numerator orders {num_orders} exceed the "
                                  f"denominator order {den_order}")
    default = parameter_names(den_order, num_orders)
    names = list(names) if names is not None else default
    if len(names) != len(default):
        raise IdentificationError(f"shared-denominator TF: expected {len(default)} parameter names, found {len(names)}")
    if initial is not None:
        values = np.asarray(initial, dtype=float)
    elif data is not None:
        values = prefit(data, den_order, num_orders, output_covariance)
    else:
        values = np.full(len(names), 1e-6)
    if values.shape != (len(names),):
        raise IdentificationError(f"shared-denominator TF: initial values: expected {len(names)}, found {values.shape}")
    p = len(num_orders)
    s = None if scaling is None else np.asarray(scaling, dtype=float)

    def matrices(par: dict[str, float]) -> tuple[np.ndarray, ...]:
        a, nums = split_theta([par[nm] for nm in names], den_order, num_orders)
        A, B, C, D = realise(a, nums, s)
        return A, B, C, D, np.zeros((den_order, p))

    return GreyStructure(
        name=name or f"shared_tf_n{den_order}_m{'_'.join(map(str, num_orders))}",
        parameters=[Parameter(nm, float(v)) for nm, v in zip(names, values)],
        matrices=matrices, domain="discrete", Ts=float(Ts), x0=np.zeros(den_order),
        output_covariance=None if output_covariance is None else np.atleast_2d(output_covariance),
        inputs=inputs or [], outputs=outputs or [],
        description=f"shared denominator order {den_order}, numerator orders {num_orders}, output error",
    )
