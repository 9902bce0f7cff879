"""Vectorised bootstrap particle filter with Gaussian noise, log-weights and systematic resampling.

Np particles (``states`` (Np, n); stored as columns (n, Np)) with log-weights; additive Gaussian noise as in the other filters
(``x+ = f(x, u) + G w``, ``y = h(x, u) + v``, E[ww'] = Q, E[vv'] = R, E[wv'] = N):

* correction: ``log w_i += -1/2 v_i' Rs^-1 v_i`` with ``v_i = y_s - h_s(x_i, u)`` over the measured
  entries; estimate = weighted mean / covariance; systematic resampling when the effective sample
  size ``1 / sum w_i^2`` falls below ``resample_threshold * Np`` (default 0.5);
* prediction: ``x_i+ = f(x_i, u) + G w_i`` with ``w_i ~ N(Ns Rs^-1 v_i, Q - Ns Rs^-1 Ns')`` after a
  correction (w given that particle's measurement noise v_i: exact for Gaussian noise) and
  ``w_i ~ N(0, Q)`` otherwise. Only the non-zero directions of the noise covariance are drawn.
* regularisation (``regularisation`` = c, default 1; 0: off): after each resampling the
  duplicated particles are spread by the Gaussian kernel of the regularised particle filter
  (Musso, Oudjane & Le Gland 2001) with the shrinkage of Liu & West (2001) so that the cloud's
  weighted mean and covariance are kept: ``x_i <- a x_i + (1 - a) x_mean + h L xi_i``,
  ``xi_i ~ N(0, I)``, ``L L' = P`` (the cloud covariance before resampling), ``h = c h_opt``,
  ``h_opt = (4 / (Np (n + 2)))^(1 / (n + 4))`` (the kernel bandwidth optimal for a Gaussian
  density), ``a = sqrt(1 - h^2)``. It keeps the cloud diverse where the model draws no process
  noise after a correction (innovations form, G = K, Q = R = N: Q - N R^-1 N' = 0), where
  resampled duplicates would otherwise stay identical. The bandwidth follows the cloud: a cloud
  that has collapsed to one point (the exact posterior of an innovations-form model in steady
  state, P = 0) is not spread.

Divergence guard: a non-finite likelihood (no particle explains y) or a non-finite predicted
cloud redraws the particles from N(x0, P0) and counts ``health.resets``; the fresh cloud is the
prior of the next step (a reset inside ``correct`` skips that step's prediction), so after its
last reset the filter equals a fresh one started on the next step.

Reproducible: every random number comes from ``numpy.random.default_rng(seed)``; ``reset``
re-seeds. ``f``/``h`` (vectorised: X (Np, n), u (m,) -> (Np, n) / (Np, p)) default to the sampled
linear model. Rs must be positive definite (a likelihood needs it).
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np

from ..model.statespace import StateSpaceModel
from .base import Estimator, StepResult
from .common import discrete_system, forecast_inputs
from .design import psd_sqrt
from .gaussian import inverse_spd

Function = Callable[[np.ndarray, np.ndarray], np.ndarray]


def reduced_factor(M: np.ndarray, scale: float | None = None, tol: float = 1e-12) -> np.ndarray:
    """Factor L (k, r) with L L' ~ M keeping only the r eigen-directions above ``tol * scale``
    (``scale`` defaults to M's largest eigenvalue; pass the unconditioned noise's to drop rounding residue)."""
    lam, V = np.linalg.eigh(0.5 * (M + M.T))
    top = float(lam.max()) if lam.size else 0.0
    ref = top if scale is None else scale
    keep = lam > tol * ref if ref > 0 else np.zeros(lam.shape, dtype=bool)
    return V[:, keep] * np.sqrt(lam[keep])


def systematic_resample(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Indices (Np,) of a systematic resample of normalised ``weights`` (Np,)."""
    Np = weights.size
    positions = (rng.random() + np.arange(Np)) / Np
    cdf = np.cumsum(weights)
    cdf[-1] = 1.0
    idx = np.searchsorted(cdf, positions, side="right")
    return np.minimum(idx, Np - 1, out=idx)


class ParticleFilter(Estimator):
    """Particle filter (module docstring); ``particles`` >= 2, ``seed`` int or None."""

    def __init__(self, model: StateSpaceModel, prediction_period: float | None = None,
                 particles: int = 1000, seed: int | None = 0, resample_threshold: float = 0.5,
                 regularisation: float = 1.0,
                 f: Function | None = None, h: Function | None = None,
                 Q: object = None, R: object = None, N: object = None, x0: object = None, P0: object = None) -> None:
        super().__init__()
        if isinstance(particles, bool) or not isinstance(particles, (int, np.integer)) or particles < 2:
            raise ValueError(f"option 'particles': expected an integer >= 2, found {particles!r}")
        if not (isinstance(resample_threshold, (int, float)) and 0.0 <= resample_threshold <= 1.0):
            raise ValueError(f"option 'resample_threshold': expected a fraction in [0, 1], found {resample_threshold!r}")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer))):
            raise ValueError(f"option 'seed': expected an integer or None, found {seed!r}")
        self.n = model.n
        h_opt = (4.0 / (int(particles) * (model.n + 2))) ** (1.0 / (model.n + 4))
        if isinstance(regularisation, bool) or not isinstance(regularisation, (int, float)) \
                or not 0.0 <= regularisation < 1.0 / h_opt:
            raise ValueError(f"option 'regularisation': expected a bandwidth factor in [0, {1.0 / h_opt:.3g}) "
                             f"(h = factor x h_opt = {h_opt:.3g} must stay < 1), found {regularisation!r}")
        self.bandwidth = float(regularisation) * h_opt
        sys = discrete_system(model, prediction_period, Q=Q, R=R, N=N, x0=x0, P0=P0)
        if np.min(np.linalg.eigvalsh(sys.R)) <= 0.0:
            raise ValueError(f"option 'R': the particle filter needs a positive definite measurement noise "
                             f"covariance, found eigenvalues {np.linalg.eigvalsh(sys.R).tolist()}")
        self.system = sys
        self.n, self.m, self.p, self.Ts = sys.n, sys.m, sys.p, sys.Ts
        self.particles = int(particles)
        self.seed = seed
        self.resample_threshold = float(resample_threshold)
        self._A, self._B, self._C, self._D = sys.A, sys.B, sys.C, sys.D
        self._has_D = bool(np.any(sys.D != 0.0))
        self._all = np.ones(self.p, dtype=bool)
        self._CA = np.ascontiguousarray(np.vstack([sys.C, sys.A]))   # [h; f] of the linear model in one product
        self._f = f
        self._h = h
        self._G, self._Q, self._R, self._N = sys.G, sys.Q, sys.R, sys.N
        self._corr = sys.correlated
        GQG = sys.G @ sys.Q @ sys.G.T
        self._noise_scale = float(np.max(np.linalg.eigvalsh(0.5 * (GQG + GQG.T)))) if GQG.size else 0.0
        self._noise0 = reduced_factor(GQG, self._noise_scale)        # (n, r): x-noise = this @ N(0, I_r)
        self._cache: dict[bytes, tuple] = {}
        self.resamples = 0
        self.reset()

    # -- model functions (particles are stored as columns: X (n, Np)) -----------------
    def _hx(self, X: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """(h(X) (p, Np), A X (n, Np) or None): the linear model computes both in one product."""
        if self._h is None and self._f is None:
            Z = self._CA @ X
            Y = Z[:self.p]
            if self._has_D:
                Y = Y + (self._D @ u)[:, None]
            return Y, Z[self.p:]
        if self._h is None:
            Y = self._C @ X
            if self._has_D:
                Y += (self._D @ u)[:, None]
            return Y, None
        return np.asarray(self._h(X.T, u), dtype=float).reshape(X.shape[1], self.p).T, None

    def _fx(self, X: np.ndarray, u: np.ndarray, AX: np.ndarray | None = None) -> np.ndarray:
        """f(X) (n, Np); ``AX`` = A X when already computed."""
        if self._f is None:
            if AX is None:
                out = self._A.dot(X)
                out += self._B.dot(u)[:, None]
                return out
            return AX + self._B.dot(u)[:, None]
        return np.asarray(self._f(X.T, u), dtype=float).reshape(X.shape[1], self.n).T.copy()

    def _mask_terms(self, mask: np.ndarray) -> tuple:
        """(Rs^-1 (q, q), noise mean map G Ns Rs^-1 (n, q), noise factor (n, r)) for a mask."""
        key = mask.tobytes()
        t = self._cache.get(key)
        if t is None:
            Rs = self._R[np.ix_(mask, mask)]
            Ri = inverse_spd(Rs)
            if self._corr:
                Ns = self._N[:, mask]
                J = Ns @ Ri                                   # (g, q)
                Qw = self._Q - J @ Ns.T
                mean_map = self._G @ J                        # (n, q)
                factor = reduced_factor(self._G @ Qw @ self._G.T, self._noise_scale)
            else:
                mean_map, factor = None, self._noise0
            t = self._cache[key] = (Ri, mean_map, factor)
        return t

    # -- interface ---------------------------------------------------------------------
    def reset(self, x0: np.ndarray | None = None, P0: np.ndarray | None = None) -> None:
        """Draw fresh particles from N(x0, P0) (the model's unless given) with the re-seeded generator."""
        self._rng = np.random.default_rng(self.seed)
        x0 = self.system.x0 if x0 is None else np.asarray(x0, dtype=float).reshape(self.n)
        P0 = self.system.P0 if P0 is None else np.asarray(P0, dtype=float).reshape(self.n, self.n)
        L = psd_sqrt(P0)
        self._X = x0[:, None] + L @ self._rng.standard_normal((self.n, self.particles))
        self._w = np.full(self.particles, 1.0 / self.particles)
        self._logw = np.log(self._w)
        self._pending: tuple | None = None
        self._stats: tuple | None = None
        self._restarted = False

    @property
    def states(self) -> np.ndarray:
        """Particles (Np, n) (a view)."""
        return self._X.T

    @property
    def weights(self) -> np.ndarray:
        """Normalised weights (Np,)."""
        return self._w

    @property
    def log_weights(self) -> np.ndarray:
        """Normalised log-weights (Np,)."""
        return self._logw

    @property
    def ess(self) -> float:
        """Effective sample size 1 / sum w^2."""
        return 1.0 / float(self._w @ self._w)

    def _moments(self) -> tuple[np.ndarray, np.ndarray]:
        if self._stats is None:
            w = self._w
            x = self._X @ w
            dX = self._X - x[:, None]
            P = (dX * w) @ dX.T
            self._stats = (x, 0.5 * (P + P.T))
        return self._stats

    @property
    def x(self) -> np.ndarray:
        return self._moments()[0]

    @property
    def P(self) -> np.ndarray:
        return self._moments()[1]

    def _output_stats(self, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        y = Y @ self._w
        dY = Y - y[:, None]
        S = (dY * self._w) @ dY.T + self._R
        return y, 0.5 * (S + S.T)

    def output(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self._output_stats(self._hx(self._X, np.asarray(u, dtype=float).reshape(self.m))[0])

    def correct(self, y: np.ndarray, u: np.ndarray) -> StepResult:
        y = np.asarray(y, dtype=float).reshape(self.p)
        u = np.asarray(u, dtype=float).reshape(self.m)
        finite = math.isfinite(float(y @ y))
        mask = self._all if finite else np.isfinite(y)
        q = self.p if finite else int(mask.sum())
        self.health.nonfinite_measurements += self.p - q
        Y, AX = self._hx(self._X, u)
        y_pred, S_full = self._output_stats(Y)
        self._pending = None
        if q == 0:
            x, P = self._moments()
            return StepResult(y_pred=y_pred, innovation=np.full(self.p, np.nan), S=S_full, nis=float("nan"),
                              n_measured=0, y_corr=y_pred, x=x, P=P, corrected=False)
        Ri, mean_map, factor = self._mask_terms(mask)
        full = q == self.p
        ys = y if full else y[mask]
        V = ys[:, None] - (Y if full else Y[mask])                 # (q, Np) per-particle residuals
        if q == 1:
            v = V[0]
            loglik = v * v
            loglik *= -0.5 * Ri[0, 0]
        else:
            loglik = -0.5 * np.sum((Ri @ V) * V, axis=0)
        logw = self._logw + loglik
        top = float(logw.max())
        if not math.isfinite(top):   # no particle explains y (or y overflows): divergence guard
            self.reset_diverged()
            self._restarted = True   # the fresh cloud is the prior of the NEXT step: no predict now
            x, P = self._moments()
            return StepResult(y_pred=y_pred, innovation=np.full(self.p, np.nan), S=S_full, nis=float("nan"),
                              n_measured=0, y_corr=y_pred, x=x, P=P, corrected=False)
        logw -= top
        w = np.exp(logw)
        total = float(w.sum())
        w /= total
        logw -= math.log(total)
        self._w, self._logw, self._stats = w, logw, None
        x, P = self._moments()
        y_corr = Y @ w
        e = ys - (y_pred if full else y_pred[mask])
        S = S_full if full else S_full[np.ix_(mask, mask)]
        nis = float(e @ inverse_spd(S) @ e)
        if 1.0 / float(w @ w) < self.resample_threshold * self.particles:
            idx = systematic_resample(w, self._rng)
            # np.take keeps C order (fancy indexing X[:, idx] returns Fortran order, which slows
            # every later product: 154 -> 125 us per step measured by bench/bench_filters.py)
            self._X = np.take(self._X, idx, axis=1)
            V = np.take(V, idx, axis=1)
            if AX is not None:
                AX = np.take(AX, idx, axis=1)
            self._w = np.full(self.particles, 1.0 / self.particles)
            self._logw = np.full(self.particles, -math.log(self.particles))
            self.resamples += 1
            self._stats = (x, P)   # the estimate is the pre-resampling (lower variance) one
            if self.bandwidth > 0.0:
                self._roughen(x, P)
                Y, AX = self._hx(self._X, u)
                V = ys[:, None] - (Y if full else Y[mask])
        self._pending = (V, mean_map, factor, AX)
        if full:
            innovation = e
        else:
            innovation = np.full(self.p, np.nan)
            innovation[mask] = e
        return StepResult(y_pred=y_pred, innovation=innovation, S=S_full, nis=nis, n_measured=q,
                          y_corr=y_corr, x=x, P=P, corrected=True)

    def _roughen(self, x: np.ndarray, P: np.ndarray) -> None:
        """Regularisation kernel after a resampling (module docstring); ``x``, ``P`` the cloud's moments."""
        h = self.bandwidth
        a = math.sqrt(1.0 - h * h)
        L = psd_sqrt(P)
        X = self._X * a
        X += ((1.0 - a) * x)[:, None]
        X += (h * L) @ self._rng.standard_normal((self.n, self.particles))
        self._X = X

    def predict(self, u: np.ndarray) -> None:
        u = np.asarray(u, dtype=float).reshape(self.m)
        pend, self._pending = self._pending, None
        if self._restarted:          # reset by the guard in this step's correct (see there)
            self._restarted = False
            return
        if pend is None:
            X = self._fx(self._X, u)
            factor = self._noise0
        else:
            V, mean_map, factor, AX = pend
            X = self._fx(self._X, u, AX)
            if mean_map is not None:
                X += mean_map @ V
        if factor.shape[1]:
            X += factor @ self._rng.standard_normal((factor.shape[1], self.particles))
        self._stats = None
        if not math.isfinite(float(X.sum())):
            self.reset_diverged()
            return
        self._X = X

    def forecast(self, u: np.ndarray, horizon: int) -> np.ndarray:
        """Weighted-mean outputs of the next ``horizon`` steps (horizon, p), noise-free particle propagation."""
        U = forecast_inputs(u, horizon, self.m)
        X = self._X
        if self._pending is not None:
            V, mean_map, _, AX = self._pending
            X = self._fx(X, U[0], AX)
            if mean_map is not None:
                X += mean_map @ V
        out = np.empty((horizon, self.p))
        for i in range(horizon):
            out[i] = self._hx(X, U[i])[0] @ self._w
            X = self._fx(X, U[i])
        return out
