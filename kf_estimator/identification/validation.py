"""Model validation as MATLAB's ``compare`` and ``resid``, Welch coherence, and stability.

* :func:`compare` — simulation fit and 1-step / k-step prediction fit per output
  (:func:`kf_estimator.identification.metrics.fit_percent`, NRMSE %), with the initial
  state estimated by least squares like MATLAB's ``compare`` default, each output weighted by
  the inverse of its spread (:func:`~kf_estimator.identification.simulate.estimate_initial_state`).
* :func:`resid` — residual autocorrelation and residual/input cross-correlation with
  confidence bounds (99 % by default, as MATLAB ``resid``).
* :func:`coherence` — squared coherence u -> y and the input spectrum (``scipy.signal``
  Welch: Hamming window, 50 % overlap, segments of floor(N / 4.5) samples as in seed 001).
* :func:`stability` — poles and whether the model is asymptotically stable.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.signal import coherence as _coherence
from scipy.signal import correlate, correlation_lags, welch
from scipy.stats import norm

from ..data.dataset import IOData
from ..model.statespace import StateSpaceModel
from .metrics import fit_percent
from .simulate import estimate_initial_state, predict, residuals, simulate

#: seed 001: Welch segment length floor(N / SEGMENT_DIVISOR)
SEGMENT_DIVISOR = 4.5


@dataclass
class Comparison:
    """Measured vs model output on one record; fits in % per output (p,).

    y, y_sim, y_1, y_k are (N, p); k the prediction horizon in samples; x0 (n,) the
    initial state used for the simulation.
    """

    name: str
    k: int
    fit_sim: np.ndarray
    fit_1: np.ndarray
    fit_k: np.ndarray
    y: np.ndarray
    y_sim: np.ndarray
    y_1: np.ndarray
    y_k: np.ndarray
    x0: np.ndarray
    t: np.ndarray


def _data_ts(model: StateSpaceModel, data: IOData) -> float | None:
    """Ts to pass to simulate/predict: the data's for continuous models, checked for discrete ones."""
    if model.is_discrete and not math.isclose(model.Ts, data.Ts, rel_tol=1e-6):
        raise ValueError(f"model '{model.name}' has Ts = {model.Ts} s but data '{data.name}' has Ts = {data.Ts} s")
    return None if model.is_discrete else data.Ts


def _check_sizes(model: StateSpaceModel, data: IOData) -> None:
    if (data.m, data.p) != (model.m, model.p):
        raise ValueError(
            f"model '{model.name}' has {model.m} inputs / {model.p} outputs but data '{data.name}' "
            f"has {data.m} / {data.p}"
        )


def compare(model: StateSpaceModel, data: IOData, k: int = 10, initial: str = "estimate") -> Comparison:
    """Simulation, 1-step and ``k``-step prediction of ``model`` on ``data`` and their fits.

    ``initial``: "estimate" (least squares, separately for each of the three, as MATLAB
    ``compare``), "zero", or "model" (the model's own x0).
    """
    _check_sizes(model, data)
    if initial not in ("estimate", "zero", "model"):
        raise ValueError(f"compare: initial must be 'estimate', 'zero' or 'model', found {initial!r}")
    if int(k) < 1:
        raise ValueError(f"compare: prediction horizon k must be >= 1 sample, found {k!r}")
    Ts = _data_ts(model, data)
    u, y = data.u, data.y

    def start(horizon: float) -> np.ndarray:
        if initial == "estimate":
            return estimate_initial_state(model, u, y, horizon, Ts=Ts)
        return np.zeros(model.n) if initial == "zero" else model.initial_state()[0]

    x0 = start(math.inf)
    y_sim = simulate(model, u, x0=x0, Ts=Ts)
    y_1 = predict(model, u, y, 1, x0=start(1), Ts=Ts)
    y_k = predict(model, u, y, int(k), x0=start(int(k)), Ts=Ts)
    return Comparison(
        name=data.name, k=int(k), fit_sim=fit_percent(y, y_sim), fit_1=fit_percent(y, y_1),
        fit_k=fit_percent(y, y_k), y=y, y_sim=y_sim, y_1=y_1, y_k=y_k, x0=x0, t=data.t,
    )


def merge_comparisons(parts: Sequence[Comparison], name: str | None = None) -> Comparison:
    """One Comparison of several records (each simulated from its own initial state): the
    signals stacked in time and the fits computed over the stack (x0 of the first record)."""
    if len(parts) == 1:
        return parts[0]
    cat = {key: np.vstack([getattr(c, key) for c in parts]) for key in ("y", "y_sim", "y_1", "y_k")}
    return Comparison(
        name=name or " + ".join(c.name for c in parts), k=parts[0].k,
        fit_sim=fit_percent(cat["y"], cat["y_sim"]), fit_1=fit_percent(cat["y"], cat["y_1"]),
        fit_k=fit_percent(cat["y"], cat["y_k"]), x0=parts[0].x0,
        t=np.concatenate([c.t for c in parts]), **cat,
    )


@dataclass
class ResidualAnalysis:
    """Correlation tests of the one-step prediction errors (MATLAB ``resid``).

    e (N, p) residuals; lags (M+1,) 0..M and auto (M+1, p) normalised autocorrelation
    r_ee(tau) / r_ee(0) with bound auto_bound (scalar, at ``confidence``); cross_lags
    (2M+1,) -M..M and cross (2M+1, p, m) normalised cross-correlation
    r_eu(tau) / sqrt(r_ee(0) r_uu(0)) with r_eu(tau) = (1/N) sum_t e(t + tau) u(t)
    (positive lags: residual vs past input) and bound cross_bound (p, m).
    """

    e: np.ndarray
    lags: np.ndarray
    auto: np.ndarray
    auto_bound: float
    cross_lags: np.ndarray
    cross: np.ndarray
    cross_bound: np.ndarray
    confidence: float

    @property
    def white(self) -> np.ndarray:
        """(p,) True where every autocorrelation at lags 1..M is inside the bound."""
        return np.all(np.abs(self.auto[1:]) <= self.auto_bound, axis=0)

    @property
    def independent(self) -> np.ndarray:
        """(p, m) True where every cross-correlation at lags -M..M is inside its bound."""
        return np.all(np.abs(self.cross) <= self.cross_bound[None], axis=0)

    @property
    def auto_outside(self) -> np.ndarray:
        """(p,) number of lags 1..M outside the autocorrelation bound."""
        return np.sum(np.abs(self.auto[1:]) > self.auto_bound, axis=0)

    @property
    def cross_outside(self) -> np.ndarray:
        """(p, m) number of lags -M..M outside the cross-correlation bound."""
        return np.sum(np.abs(self.cross) > self.cross_bound[None], axis=0)


def _xcorr(a: np.ndarray, b: np.ndarray, max_lag: int) -> tuple[np.ndarray, np.ndarray]:
    """(lags -M..M, (1/N) sum_t a(t + lag) b(t)) for equal-length a, b (biased estimate)."""
    N = len(a)
    full = correlate(a, b, mode="full") / N
    lags = correlation_lags(N, N, mode="full")
    keep = np.abs(lags) <= max_lag
    return lags[keep], full[keep]


def resid(model: StateSpaceModel, data: IOData, max_lag: int = 25, confidence: float = 0.99,
          e: np.ndarray | None = None, initial: str = "estimate") -> ResidualAnalysis:
    """Residual tests of ``model`` on ``data`` (``e`` (N, p) may be given to skip computing it).

    The one-step prediction errors start from the least-squares initial state (``initial``
    "estimate", as MATLAB ``resid``), or from zero ("zero").

    Autocorrelation bound: z / sqrt(N); cross-correlation bound (Ljung, eq. 16.73):
    z sqrt(sum_{|k|<=M} r_ee(k) r_uu(k) / N) / sqrt(r_ee(0) r_uu(0)), z the two-sided
    normal quantile of ``confidence``.
    """
    _check_sizes(model, data)
    if e is None:
        Ts = _data_ts(model, data)
        x0 = np.zeros(model.n)
        if initial == "estimate":
            x0 = estimate_initial_state(model, data.u, data.y, 1, Ts=Ts)
        elif initial != "zero":
            raise ValueError(f"resid: initial must be 'estimate' or 'zero', found {initial!r}")
        e = residuals(model, data.u, data.y, x0=x0, Ts=Ts)
    e = np.asarray(e, dtype=float).reshape(data.N, -1)
    N, p, m = data.N, data.p, data.m
    M = int(min(max_lag, N - 1))
    z = float(norm.ppf(0.5 + confidence / 2.0))
    auto = np.empty((M + 1, p))
    ree = []
    for i in range(p):
        lags, r = _xcorr(e[:, i], e[:, i], M)
        r0 = r[lags == 0][0]
        ree.append(r)
        auto[:, i] = r[lags >= 0] / r0 if r0 > 0 else np.nan
    cross = np.empty((2 * M + 1, p, m))
    bound = np.empty((p, m))
    for j in range(m):
        lags, ruu = _xcorr(data.u[:, j], data.u[:, j], M)
        for i in range(p):
            _, reu = _xcorr(e[:, i], data.u[:, j], M)
            scale = math.sqrt(max(ree[i][lags == 0][0] * ruu[lags == 0][0], 0.0))
            cross[:, i, j] = reu / scale if scale > 0 else np.nan
            P = max(float(np.sum(ree[i] * ruu)), 0.0)
            bound[i, j] = z * math.sqrt(P / N) / scale if scale > 0 else np.nan
    return ResidualAnalysis(
        e=e, lags=np.arange(M + 1), auto=auto, auto_bound=z / math.sqrt(N),
        cross_lags=np.arange(-M, M + 1), cross=cross, cross_bound=bound, confidence=confidence,
    )


@dataclass
class Coherence:
    """Welch estimates: f (F,) Hz, gamma2 (F, p, m) squared coherence input j -> output i,
    Puu (F, m) input power spectral density (units^2 / Hz); nperseg samples per segment."""

    f: np.ndarray
    gamma2: np.ndarray
    Puu: np.ndarray
    nperseg: int


def welch_segment(N: int) -> int:
    """Seed-001 segment length floor(N / 4.5) samples (at least 8, at most N)."""
    return int(min(N, max(8, math.floor(N / SEGMENT_DIVISOR))))


def coherence(data: IOData, nperseg: int | None = None) -> Coherence:
    """Squared coherence of every input/output pair and the input spectra of ``data``.

    ``scipy.signal.coherence`` / ``welch`` with a Hamming window, 50 % overlap, and
    ``nperseg`` = floor(N / 4.5) unless given. A value near 1 says y is a linear function
    of u at that frequency; low values point at noise, nonlinearity or no excitation.
    """
    if data.m == 0:
        raise ValueError(f"coherence: data '{data.name}' has no inputs")
    seg = welch_segment(data.N) if nperseg is None else int(nperseg)
    kw = dict(fs=1.0 / data.Ts, window="hamming", nperseg=seg, noverlap=seg // 2, axis=0)
    f, Puu = welch(data.u, **kw)
    gamma2 = np.empty((len(f), data.p, data.m))
    for i in range(data.p):
        for j in range(data.m):
            _, gamma2[:, i, j] = _coherence(data.u[:, j], data.y[:, i], **kw)
    return Coherence(f=f, gamma2=gamma2, Puu=Puu, nperseg=seg)


@dataclass
class Stability:
    """Poles (n,) complex and the stability verdict. ``margin``: 1 - max |pole| for a
    discrete model, -max Re(pole) (1/s) for a continuous one; > 0 means stable."""

    poles: np.ndarray
    stable: bool
    margin: float
    domain: str


def stability(model: StateSpaceModel) -> Stability:
    """Asymptotic stability of ``model`` from the eigenvalues of A."""
    poles = np.linalg.eigvals(model.A) if model.n else np.zeros(0, dtype=complex)
    if model.is_discrete:
        margin = 1.0 - (float(np.max(np.abs(poles))) if poles.size else 0.0)
    else:
        margin = -(float(np.max(poles.real)) if poles.size else -np.inf)
    return Stability(poles=poles, stable=bool(margin > 0), margin=margin, domain=model.domain)
