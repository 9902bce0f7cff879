"""Vectorised particle filter with Gaussian noise, log-weights, systematic resampling and the optimal proposal.

Np particles (``states`` (Np, n); stored as columns (n, Np)) with log-weights; additive Gaussian noise as in the
other filters
(``x+ = f(x, u) + G w``, ``y = h(x, u) + v``, E[ww'] = Q, E[vv'] = R, E[wv'] = N). Correlated noise is
decorrelated per particle: after a correction with residual ``v_i = y_s - h_s(x_i, u)`` (measured
entries s) the process noise given v_i is ``w_i ~ N(Ns Rs^-1 v_i, Q - Ns Rs^-1 Ns')`` (exact for
Gaussian noise), otherwise ``w_i ~ N(0, Q)``. So each particle's transition is Gaussian:
``x_i+ ~ N(m_i, Sigma)``, ``m_i = f(x_i, u) + G Ns Rs^-1 v_i``, ``Sigma = G (Q - Ns Rs^-1 Ns') G'``
(only its non-zero directions are drawn).

``proposal`` (how the particles of x(k+1) are drawn):

* ``"optimal"`` (default with the linear measurement, i.e. ``h`` not given): the optimal proposal
  p(x_k | x_k-1, y_k) (Doucet, Godsill & Andrieu 2000). The prediction only stores the means m_i
  (the prior of x_k is the mixture sum_i w_i N(m_i, Sigma); with a linear ``f`` further
  predictions without a correction propagate it exactly: m <- A m + B u, Sigma <- A Sigma A' + G Q G').
  The correction weights each particle BEFORE moving it, by its predictive likelihood
  ``log w_i += -1/2 e_i' S^-1 e_i``, ``e_i = y_s - C_s m_i - D_s u``, ``S = C_s Sigma C_s' + R_s``,
  then draws it from its posterior ``N(m_i + L e_i, (I - L C_s) Sigma (I - L C_s)' + L R_s L')``,
  ``L = Sigma C_s' S^-1`` (a Kalman correction per particle). The weights do not depend on the
  drawn noise, so the cloud follows models whose decorrelated dynamics A - G N R^-1 C are unstable
  (such as seed000_linsys1 sampled at 5 ms, where the bootstrap cloud diverges).
  The estimate x(k|k), P(k|k) is the moment of that Gaussian mixture (Rao-Blackwellised).
* ``"bootstrap"``: the particles are drawn from the transition at the prediction and weighted by
  ``log w_i += -1/2 v_i' Rs^-1 v_i`` (required with a user ``h``; the default then).

When Sigma = 0 (innovations-form models, G = K, Q = R = N: Q - N R^-1 N' = 0) both proposals are
the same deterministic move.

Resampling: systematic when the effective sample size ``1 / sum w_i^2`` falls below
``resample_threshold * Np`` (default 0.5); the step's estimate is the one before resampling.
Regularisation (``regularisation`` = c, default 1; 0: off): after each resampling the
duplicated particles are spread by the Gaussian kernel of the regularised particle filter
(Musso, Oudjane & Le Gland 2001) with the shrinkage of Liu & West (2001) so that the cloud's
weighted mean and covariance are kept: ``x_i <- a x_i + (1 - a) x_mean + h L xi_i``,
``xi_i ~ N(0, I)``, ``L L' = P`` (the cloud covariance before resampling), ``h = c h_opt``,
``h_opt = (4 / (Np (n + 2)))^(1 / (n + 4))`` (the kernel bandwidth optimal for a Gaussian
density), ``a = sqrt(1 - h^2)``. It keeps the cloud diverse where the model draws no process
noise after a correction (Sigma = 0), where resampled duplicates would otherwise stay identical,
and where it is low-rank. With the optimal proposal the kernel acts on the resampled posterior
means and is drawn together with their posterior noise (one draw of covariance a^2 post + h^2 P).
A cloud that has collapsed to one point (the exact posterior of an innovations-form model in
steady state, P = 0) is not spread.

Start-up: from a prior much broader than the posterior every particle filter's cloud collapses
within a few steps and then takes many steps to lock on (the optimal proposal's collapsed
particles follow y only with the small gain L). The default P0, the stationary prior, avoids
that: both proposals are consistent from the first step.

Divergence guard: a non-finite likelihood (no particle explains y) or a non-finite predicted
cloud redraws the particles from N(x0, P0) and counts ``health.resets``; the fresh cloud is the
prior of the next step (a reset inside ``correct`` skips that step's prediction), so after its
last reset the filter equals a fresh one started on the next step.

Cost: the weighted cloud covariance P(k|k) is computed only when it is read (``StepResult.P``,
``.P``; a resampling with regularisation needs it), since the nodes never read it and it costs a
large part of the step. So are the optimal proposal's posterior means X + L V (a resampling reads
them): a step without resampling draws the particles from them in one product, X + [L F] [V; xi].
With the model's linear f and independent noise (N = 0) that draw is left to the prediction, which
propagates it in the same product: A (X + [L F] [V; xi]) + B u = [A | B u | A L F] [X; 1; V; xi]
(the rows after X are reserved when the particles are predicted; the drawn particles are formed
only if read in between). Everything deferred this way is held in one
:class:`~kf_estimator.estimators.particle_cloud.CloudState`. With the model's linear f and h,
``forecast`` propagates the weighted mean (the same numbers as propagating every particle). The log-weights
are kept unnormalised (<= 0; shifted to a maximum of 0 only when their exponentials underflow, ``MIN_WEIGHT_SUM``);
``log_weights`` subtracts the normaliser when read.

Reproducible: every random number comes from ``numpy.random.Generator(numpy.random.SFC64(seed))``
(SFC64: its normal draws are cheaper than those of the default PCG64, and the draws are a large
part of the step); ``reset`` re-seeds. ``f``/``h`` (vectorised: X (Np, n), u (m,) -> (Np, n) / (Np, p))
default to the sampled linear model. Rs must be positive definite.
"""
from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from ..linalg import inverse_spd, psd_sqrt, readonly_view, reduced_factor, robust_sqrt, sym
from ..model.statespace import StateSpaceModel
from .base import DeferredCovarianceResult, EstimatorConfigError, StepResult
from .common import ModelBasedEstimator, forecast_inputs, linear_forecast
from .particle_cloud import CloudMoments, CloudState, MaskTerms, OptimalGain, TransitionNoise, systematic_resample

__all__ = ["MAX_OPEN_LOOP", "MIN_WEIGHT_SUM", "PROPOSALS", "CloudMoments", "ParticleFilter", "reduced_factor",
           "systematic_resample"]

Function = Callable[[np.ndarray, np.ndarray], np.ndarray]
PROPOSALS = ("optimal", "bootstrap")
#: predictions without a correction propagated as a Gaussian mixture before the particles are drawn
MAX_OPEN_LOOP = 64
#: the kept log-weights (unnormalised, <= 0) are shifted to a maximum of 0 when the sum of their
#: exponentials falls below this: above it the largest weight is >= 1e-103, so only weights below
#: 1e-205 of it (nothing in any sum) leave the normal double range
MIN_WEIGHT_SUM = 1e-100


class ParticleFilter(ModelBasedEstimator):
    """Particle filter (module docstring); ``particles`` >= 2, ``seed`` int or None,
    ``proposal`` "optimal" | "bootstrap" | None (optimal unless ``h`` is given)."""

    def __init__(self, model: StateSpaceModel, prediction_period: float | None = None,
                 particles: int = 1000, seed: int | None = 0, resample_threshold: float = 0.5,
                 regularisation: float = 1.0, proposal: str | None = None,
                 f: Function | None = None, h: Function | None = None,
                 Q: object = None, R: object = None, N: object = None, x0: object = None, P0: object = None) -> None:
        if isinstance(particles, bool) or not isinstance(particles, (int, np.integer)) or particles < 2:
            raise EstimatorConfigError(f"option 'particles': expected an integer >= 2, found {particles!r}")
        if not (isinstance(resample_threshold, (int, float)) and 0.0 <= resample_threshold <= 1.0):
            raise EstimatorConfigError(
                f"option 'resample_threshold': expected a fraction in [0, 1], found {resample_threshold!r}")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer))):
            raise EstimatorConfigError(f"option 'seed': expected an integer or None, found {seed!r}")
        if proposal is None:
            proposal = "optimal" if h is None else "bootstrap"
        if proposal not in PROPOSALS:
            raise EstimatorConfigError(f"option 'proposal': expected one of {list(PROPOSALS)}, found {proposal!r}")
        if proposal == "optimal" and h is not None:
            raise EstimatorConfigError("option 'proposal': 'optimal' needs the model's linear measurement "
                                       "(found a user h); use 'bootstrap'")
        h_opt = (4.0 / (int(particles) * (model.n + 2))) ** (1.0 / (model.n + 4))
        if isinstance(regularisation, bool) or not isinstance(regularisation, (int, float)) \
                or not 0.0 <= regularisation < 1.0 / h_opt:
            raise EstimatorConfigError(
                f"option 'regularisation': expected a bandwidth factor in [0, {1.0 / h_opt:.3g}) "
                f"(h = factor x h_opt = {h_opt:.3g} must stay < 1), found {regularisation!r}")
        super().__init__(model, prediction_period, Q=Q, R=R, N=N, x0=x0, P0=P0)
        sys = self.system
        if np.min(np.linalg.eigvalsh(sys.R)) <= 0.0:
            raise EstimatorConfigError(f"option 'R': the particle filter needs a positive definite measurement "
                                       f"noise covariance, found eigenvalues {np.linalg.eigvalsh(sys.R).tolist()}")
        self.proposal = proposal
        self._optimal = proposal == "optimal"
        self.bandwidth = float(regularisation) * h_opt
        self.particles = int(particles)
        self.seed = seed
        self.resample_threshold = float(resample_threshold)
        self._all = np.ones(self.p, dtype=bool)
        self._CA = np.ascontiguousarray(np.vstack([sys.C, sys.A]))   # [h; f] of the linear model in one product
        self._f = f
        self._h = h
        self._noise_scale = float(np.max(np.linalg.eigvalsh(self._GQG))) if self._GQG.size else 0.0
        w0 = np.full(self.particles, 1.0 / self.particles)
        logw0 = np.full(self.particles, -math.log(self.particles))
        w0.flags.writeable = logw0.flags.writeable = False
        self._uniform = (w0, logw0)   # weights after a resampling (read-only: shared, never changed in place)
        self._mask_cache: dict[bytes, MaskTerms] = {}
        self._sigma_cache: dict[tuple[bytes, int], TransitionNoise] = {}
        self._gain_cache: dict[tuple, OptimalGain] = {}
        self._ones = np.ones(self.n * self.particles)   # the finiteness test of a predicted cloud (a dot)
        self.resamples = 0
        self.reset()

    # -- the particles (stored as columns: X (n, Np)) ----------------------------------------
    @property
    def _X(self) -> np.ndarray:
        """The particles (n, Np), or the mixture means; a draw that :meth:`correct` left to the
        next prediction (``CloudState.draw``) is formed when they are read before it."""
        st = self._cloud
        W = st.draw
        if W is not None:
            n, LF = self.n, st.draw_gain.LF
            st.particles = W[:n] + LF.dot(W[n + 1:n + 1 + LF.shape[1]])
            st.draw = None
        return st.particles

    def _set_particles(self, X: np.ndarray) -> None:
        """New particles ``X`` (n, Np), formed (no draw left to the prediction, no buffer of it)."""
        st = self._cloud
        st.particles, st.draw, st.buffer = X, None, None

    def _cloud_buffer(self, k: int) -> np.ndarray:
        """W (n + 1 + k, Np) for the fused prediction: rows [0, n) the particles (unset), row n
        ones, then k rows (unset) for [V; xi]."""
        W = np.empty((self.n + 1 + k, self.particles))
        W[self.n] = 1.0
        return W

    # -- model functions --------------------------------------------------------------
    def _hx(self, X: np.ndarray, u: np.ndarray, with_ax: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
        """(h(X) (p, Np), A X (n, Np) when ``with_ax`` and linear, else None)."""
        if self._h is None:
            if with_ax and self._f is None:
                Z = self._CA.dot(X)
                Y, AX = Z[:self.p], Z[self.p:]
            else:
                Y, AX = self._C.dot(X), None
            if self._has_D:
                Y = Y + (self._D @ u)[:, None]
            return Y, AX
        return np.asarray(self._h(X.T, u), dtype=float).reshape(X.shape[1], self.p).T, None

    def _fx(self, X: np.ndarray, u: np.ndarray, AX: np.ndarray | None = None) -> np.ndarray:
        """f(X) (n, Np) (a new array); ``AX`` = A X when already computed (reused in place)."""
        if self._f is None:
            out = self._A.dot(X) if AX is None else AX
            out += self._B.dot(u)[:, None]
            return out
        return np.asarray(self._f(X.T, u), dtype=float).reshape(X.shape[1], self.n).T.copy()

    def _normals(self, rows: int) -> np.ndarray:
        """(rows, Np) standard normals from the seeded generator, drawn when needed: a block drawn
        ahead for several steps would only move the cost into an occasional longer step."""
        return self._rng.standard_normal((rows, self.particles))

    # -- cached noise terms ----------------------------------------------------------------
    def _mask_terms(self, mask: np.ndarray) -> MaskTerms:
        """Noise terms of a measurement mask (cached per mask)."""
        key = mask.tobytes()
        t = self._mask_cache.get(key)
        if t is None:
            Ri = inverse_spd(self._R[np.ix_(mask, mask)])
            mean_map = self._G @ self._N[:, mask] @ Ri if self._corr else None
            t = self._mask_cache[key] = MaskTerms(Ri, mean_map)
        return t

    def _sigma(self, key: tuple[bytes, int]) -> TransitionNoise:
        """Transition noise of ``key`` = (mask of the last correction or b"" (none), predictions since):
        x(k) ~ N(m_i, Sigma) given particle i."""
        t = self._sigma_cache.get(key)
        if t is None:
            start, j = key
            if j > 1:
                S = self._A @ self._sigma(key[:1] + (j - 1,)).Sigma @ self._A.T + self._GQG
            elif start and self._corr:
                mask = np.frombuffer(start, dtype=bool)
                Ns = self._N[:, mask]
                S = self._G @ (self._Q - Ns @ self._mask_terms(mask).R_inv @ Ns.T) @ self._G.T
            else:
                S = self._GQG
            S = sym(S)
            t = self._sigma_cache[key] = TransitionNoise(S, reduced_factor(S, self._noise_scale))
        return t

    def _gain(self, key: tuple[bytes, int], mask: np.ndarray) -> OptimalGain:
        """The optimal proposal's terms for the transition noise ``key`` and measurement ``mask`` (cached)."""
        gk = key + (mask.tobytes(),)
        t = self._gain_cache.get(gk)
        if t is None:
            Sig = self._sigma(key).Sigma
            Cs = self._C[mask]
            S = Cs @ Sig @ Cs.T + self._R[np.ix_(mask, mask)]
            Si = inverse_spd(sym(S))
            L = Sig @ Cs.T @ Si
            IL = np.eye(self.n) - L @ Cs
            post = IL @ Sig @ IL.T + L @ self._R[np.ix_(mask, mask)] @ L.T
            post = sym(post)
            CSC = self._C @ Sig @ self._C.T + self._R
            F = reduced_factor(post, self._noise_scale)
            LF = np.hstack([L, F])
            fused = np.hstack([self._A, np.zeros((self.n, 1)), self._A @ LF])
            t = self._gain_cache[gk] = OptimalGain(Si, L, F, sym(CSC), post, LF, fused)
        return t

    # -- interface ---------------------------------------------------------------------
    def reset(self, x0: np.ndarray | None = None, P0: np.ndarray | None = None) -> None:
        """Draw fresh particles from N(x0, P0) (the model's unless given) with the re-seeded generator."""
        self._rng = np.random.Generator(np.random.SFC64(self.seed))
        x0, P0 = self._initial_state(x0, P0)
        L = psd_sqrt(P0)
        self._cloud = CloudState(x0[:, None] + L @ self._rng.standard_normal((self.n, self.particles)))
        self._w, self._logw = self._uniform
        self._lognorm = 0.0   # log-weights = _logw - _lognorm (the subtraction is left to a read)

    @property
    def states(self) -> np.ndarray:
        """Particles (Np, n) (a view); after a prediction with the optimal proposal, the means m_i of
        the mixture (the particles are drawn at the next correction)."""
        return self._X.T

    @property
    def weights(self) -> np.ndarray:
        """Normalised weights (Np,)."""
        return self._w

    @property
    def log_weights(self) -> np.ndarray:
        """Normalised log-weights (Np,)."""
        return self._logw - self._lognorm

    @property
    def ess(self) -> float:
        """Effective sample size 1 / sum w^2."""
        return 1.0 / float(self._w @ self._w)

    def _moments(self) -> CloudMoments:
        """The moments of the current cloud (or mixture)."""
        st = self._cloud
        if st.moments is None:
            key = st.noise_key
            st.moments = CloudMoments(self._X, self._w, None if key is None else self._sigma(key).Sigma)
        return st.moments

    @property
    def x(self) -> np.ndarray:
        return readonly_view(self._moments().x)

    @property
    def P(self) -> np.ndarray:
        return readonly_view(self._moments().P)

    def _result(self, moments: CloudMoments, **fields: object) -> DeferredCovarianceResult:
        """The step's result with x = the moments' mean and P read from them when first used."""
        return DeferredCovarianceResult(moments, x=moments.x, **fields)

    def _uncorrected_result(self, y_pred: np.ndarray, S: np.ndarray) -> StepResult:
        return self._result(self._moments(), y_pred=y_pred, innovation=np.full(self.p, np.nan), S=S,
                            nis=float("nan"), n_measured=0, y_corr=y_pred, corrected=False)

    def _output_stats(self, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """y(k|k-1) (p,) and S (p, p) of the outputs Y (p, Np) of the particles (or means)."""
        w = self._w
        y = Y.dot(w)
        if self.p == 1:   # 1-D products: a (1, Np) by (Np, 1) matrix product has more overhead
            dy = Y[0] - y[0]
            S = np.array([[dy.dot(dy * w)]])
        else:
            dY = Y - y[:, None]
            S = (dY * w).dot(dY.T)
        key = self._cloud.noise_key
        S += self._R if key is None else self._gain(key, self._all).S_output
        return y, (S if self.p == 1 else sym(S))

    def output(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self._output_stats(self._hx(self._X, np.asarray(u, dtype=float).reshape(self.m))[0])

    def _materialise(self) -> None:
        """Draw the particles from their mixture components N(m_i, Sigma) (then points)."""
        st = self._cloud
        if st.noise_key is not None:
            F = self._sigma(st.noise_key).factor
            if F.shape[1]:
                self._set_particles(self._X + F.dot(self._normals(F.shape[1])))
            st.noise_key = None

    # -- the correction, in its steps ------------------------------------------------------
    def correct(self, y: np.ndarray, u: np.ndarray) -> StepResult:
        """Weigh the particles by the measured entries of ``y`` (p,), draw them from their posterior
        (optimal proposal) and resample when the effective sample size is low (module docstring)."""
        y = np.asarray(y, dtype=float).reshape(self.p)
        u = np.asarray(u, dtype=float).reshape(self.m)
        st = self._cloud
        X0 = st.particles if st.draw is None else self._X
        finite = math.isfinite(sum(y.tolist()))   # fast path (the sum overflows only past 1e308)
        mask = self._all if finite else np.isfinite(y)
        q = self.p if finite else int(mask.sum())
        self.health.nonfinite_measurements += self.p - q
        key = st.noise_key
        Y, AX = self._hx(X0, u, with_ax=key is None)
        y_pred, S_full = self._output_stats(Y)
        st.pending_mask = None
        if q == 0:
            return self._uncorrected_result(y_pred, S_full)
        terms = self._mask_terms(mask)
        if key is None:
            gain, Si, post = None, terms.R_inv, None
        else:
            gain = self._gain(key, mask)
            Si, post = gain.S_inv, gain.post
        full = q == self.p
        ys = y if full else y[mask]
        V = ys[:, None] - (Y if full else Y[mask])                 # (q, Np) per-particle residuals
        w = self._reweight(V, Si)
        if w is None:   # no particle explains y (or y overflows): divergence guard
            self.reset_diverged()
            self._cloud.restarted = True   # the fresh cloud is the prior of the NEXT step: no predict now
            return self._uncorrected_result(y_pred, S_full)
        # the particles' posterior means X + L V are formed only when read (resampling, P)
        moments = CloudMoments(X0, w, post, None if gain is None else (gain.L, V))
        x = moments.x
        if gain is None:
            y_corr = Y @ w
        else:
            y_corr = self._C @ x
            if self._has_D:
                y_corr += self._D @ u
        e = ys - (y_pred if full else y_pred[mask])
        S = S_full if full else S_full[np.ix_(mask, mask)]
        nis = float(e[0]) ** 2 / float(S[0, 0]) if q == 1 else float(e @ inverse_spd(S) @ e)
        if 1.0 / float(w @ w) < self.resample_threshold * self.particles:
            X, V, AX, moved = self._resample(moments, w, V, AX, gain)
        elif gain is not None:
            X, moved = self._draw_posterior(X0, V, q, gain), True
        else:
            X, moved = X0, False
            self._set_particles(X)
        st.noise_key = None
        st.moments = moments   # the step's estimate (before resampling: the lower variance one)
        if moved:   # V and A X no longer belong to the particles: the residuals (decorrelation) are recomputed
            AX = None
            if self._corr:
                Y = self._hx(X, u)[0]
                V = ys[:, None] - (Y if full else Y[mask])
        st.pending_mask, st.pending_V, st.pending_mean_map, st.pending_AX = \
            mask.tobytes(), V if self._corr else None, terms.mean_map, AX
        if full:
            innovation = e
        else:
            innovation = np.full(self.p, np.nan)
            innovation[mask] = e
        return self._result(moments, y_pred=y_pred, innovation=innovation, S=S_full, nis=nis, n_measured=q,
                            y_corr=y_corr, corrected=True)

    def _reweight(self, V: np.ndarray, Si: np.ndarray) -> np.ndarray | None:
        """Add the log-likelihoods -1/2 v_i' Si v_i of the residuals ``V`` (q, Np) to the log-weights and
        normalise; the new weights (Np,), or None when none is finite (divergence)."""
        if V.shape[0] == 1:
            v = V[0]
            loglik = v * v
            loglik *= -0.5 * Si[0, 0]
        else:
            loglik = -0.5 * np.sum((Si @ V) * V, axis=0)
        # equal weights (after a resampling) add a constant that the normalisation removes
        logw = loglik if self._logw is self._uniform[1] else self._logw + loglik   # <= 0
        w = np.exp(logw)
        total = float(w.sum())
        if not total > MIN_WEIGHT_SUM:   # tiny (or NaN): shifted to a maximum of 0 first
            top = float(logw.max())
            if not math.isfinite(top):
                return None
            logw -= top   # a constant shift does not change the normalised weights
            w = np.exp(logw)
            total = float(w.sum())
        w /= total
        self._w, self._logw, self._lognorm = w, logw, math.log(total)
        return w

    def _resample(self, moments: CloudMoments, w: np.ndarray, V: np.ndarray, AX: np.ndarray | None,
                  gain: OptimalGain | None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, bool]:
        """Systematic resampling of the posterior means by the weights ``w``, then their spread
        (regularisation, or the posterior noise): (particles (n, Np), V and A X in their order,
        whether the particles moved away from the resampled points)."""
        idx = systematic_resample(w, self._rng)
        # np.take keeps C order (fancy indexing X[:, idx] returns Fortran order, which slows
        # every later product)
        X = np.take(moments.means, idx, axis=1)
        if self._corr:
            V = np.take(V, idx, axis=1)
        if AX is not None:
            AX = np.take(AX, idx, axis=1)
        self._w, self._logw = self._uniform
        self._lognorm = 0.0
        self.resamples += 1
        moved = gain is not None
        if self.bandwidth > 0.0:
            X = self._roughen(X, moments.x, moments.P, None if gain is None else gain.post)
            moved = True
        elif gain is not None and gain.F.shape[1]:
            X = X + gain.F.dot(self._normals(gain.F.shape[1]))
        self._set_particles(X)
        return X, V, AX, moved

    def _draw_posterior(self, X0: np.ndarray, V: np.ndarray, q: int, gain: OptimalGain) -> np.ndarray:
        """The particles drawn from their posteriors, X0 + [L F] Z with Z = [V; xi], in one product;
        with the model's f and independent noise the draw is left to the prediction, which
        propagates it in the same product (W = [X; 1; Z], rows after X reserved by the last
        prediction, if it made them). Returns the particles' rows (n, Np) (unset while deferred)."""
        n, k = self.n, q + gain.F.shape[1]
        fuse = self._f is None and not self._corr
        W = self._cloud.buffer if fuse else None
        if fuse and (W is None or W.shape[0] < n + 1 + k):
            W = self._cloud_buffer(k)
            W[:n] = X0
        Z = np.empty((k, self.particles)) if W is None else W[n + 1:n + 1 + k]
        Z[:q] = V
        self._rng.standard_normal(out=Z[q:])   # the noise rows, drawn in place
        st = self._cloud
        if W is None:
            X = X0 + gain.LF.dot(Z)
            self._set_particles(X)
        else:
            X = W[:n]
            st.particles, st.draw, st.draw_gain, st.buffer = X, W, gain, None
        return X

    def _roughen(self, X: np.ndarray, x: np.ndarray, P: np.ndarray, post: np.ndarray | None) -> np.ndarray:
        """Regularisation kernel after a resampling (module docstring) on the resampled particle
        means ``X`` (n, Np), whose posterior noise ``post`` (n, n) or None is drawn with it:
        ``a X + (1 - a) x + F xi`` with ``F F' = a^2 post + h^2 P``; ``x``, ``P`` the cloud's moments."""
        h = self.bandwidth
        a = math.sqrt(1.0 - h * h)
        cov = (h * h) * P if post is None else (h * h) * P + (a * a) * post
        X = X * a
        X += ((1.0 - a) * x)[:, None]
        X += robust_sqrt(cov).dot(self._normals(self.n))
        return X

    # -- the prediction --------------------------------------------------------------------
    def predict(self, u: np.ndarray) -> None:
        u = np.asarray(u, dtype=float).reshape(self.m)
        st = self._cloud
        start, st.pending_mask = st.pending_mask, None
        if st.restarted:          # reset by the guard in this step's correct (see there)
            st.restarted = False
            return
        st.moments = None
        W, out = st.draw, None
        key = st.noise_key
        if W is not None:   # the draw correct left, propagated: [A | B u | A L F] [X; 1; V; xi]
            n, fused = self.n, st.draw_gain.fused
            fused[:, n] = self._B.dot(u)
            rows = fused.shape[1]
            out = self._cloud_buffer(rows - n - 1)   # rows after X: the next correction's W
            X = out[:n]
            np.dot(fused, W[:rows], out=X)
            key = (start, 1)
        elif key is not None and self._optimal and self._f is None and key[1] < MAX_OPEN_LOOP:
            X, key = self._fx(st.particles, u), (key[0], key[1] + 1)   # the mixture, exactly
        else:
            self._materialise()
            if start is None:
                X, key = self._fx(st.particles, u), (b"", 1)
            else:
                X = self._fx(st.particles, u, st.pending_AX)
                if st.pending_mean_map is not None:
                    X += st.pending_mean_map.dot(st.pending_V)
                key = (start, 1)
        if not math.isfinite(float(self._ones.dot(X.ravel()))):
            self.reset_diverged()
            return
        st.particles, st.draw, st.buffer = X, None, out
        st.noise_key = key if self._sigma(key).factor.shape[1] else None   # Sigma = 0: the means are the particles
        if not self._optimal:
            self._materialise()

    def forecast(self, u: np.ndarray, horizon: int) -> np.ndarray:
        """Weighted-mean outputs of the next ``horizon`` steps (horizon, p), noise-free propagation of
        the particles (or mixture means); with the linear model, that of their weighted mean (the same
        numbers, n instead of n x Np per step)."""
        U = forecast_inputs(u, horizon, self.m)
        st = self._cloud
        pending = st.pending_mask is not None
        if self._f is None and self._h is None:
            x = self._X.dot(self._w)
            if pending:
                x = self._A @ x + self._B @ U[0]
                if st.pending_mean_map is not None:
                    x += st.pending_mean_map @ st.pending_V.dot(self._w)
            return linear_forecast(self._A, self._B, self._C, self._D, x, U[:horizon])
        X = self._X
        if pending:
            X = self._fx(X, U[0], None if st.pending_AX is None else st.pending_AX.copy())
            if st.pending_mean_map is not None:
                X += st.pending_mean_map.dot(st.pending_V)
        out = np.empty((horizon, self.p))
        for i in range(horizon):
            out[i] = self._hx(X, U[i])[0] @ self._w
            X = self._fx(X, U[i])
        return out
