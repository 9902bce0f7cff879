"""Prediction-error (PEM) refinement of a state-space innovations model, discrete or continuous.

Criterion: for one output the sum of squares of the one-step prediction errors; for several
outputs the determinant criterion det(E'E/N) (MATLAB ``ssest``'s for p > 1, Ljung 1999 sec. 7.3),
reached by re-weighting: the errors are whitened by the innovation covariance of the previous
pass and the weighted least-squares fit repeated (at most ``PemOptions.max_passes`` passes),
until a pass lowers det(E'E/N) by less than ``TOLERANCE``; at that fixed point the weighted and
the determinant criteria share their minimiser. Signals are scaled to unit standard deviation
inside (outputs of very different scales weigh alike), the result is in the user's units.
Each pass is ``scipy.optimize.least_squares`` (trust-region reflective), until an iteration
lowers the loss by less than ``TOLERANCE`` (MATLAB's default 0.01 %) or after ``max_iterations``
iterations. Its Jacobian comes from the predictor's sensitivity equations for discrete models
(:meth:`_Problem.jacobian`: one pass of first-order filters instead of one simulation per
parameter) and from finite differences for continuous ones.

Parameterisation: all entries of (A, B, C, K[, D]) -- the full parameterisation -- in
a well-conditioned realisation (signals scaled to unit standard deviation, states scaled to
unit covariance), searched only along the directions orthogonal to the similarity-transform
orbit at the start (data-driven local coordinates, McKelvey, Helmersson & Ribarits 2004), so
the Jacobian has full rank. The covariance of the full parameter vector is
``Q cov(zeta) Q'`` with ``cov(zeta) = s^2 (J'J)^+``: rank-deficient exactly along the
non-identifiable similarity directions (the pseudo-inverse of the full parameterisation).

Continuous models (``domain="continuous"``) are parameterised in continuous time (A, B, K in
units of the sample time, i.e. A_c Ts) and the predictor is the discrete Kalman predictor of
their ZOH / Van Loan sampling, the same as :func:`kf_estimator.model.discretise.discretise`
followed by the DARE, but from one matrix exponential per evaluation (:func:`sample_innovations`).

Search bound: iterations (``max_iterations`` per pass, ``max_passes`` passes), so the same data
give the same model whatever the machine's load. A wall-clock budget (``budget_seconds``) is
applied only when asked for; when it runs out the best parameters evaluated so far are kept,
the covariance is computed there, and ``budget_hit`` is set (noted "stopped at budget").

The predictor A - K C is kept stable (parameter sets outside are rejected by the trust region)
and its spectral radius below max(``F_MAX``, the start's) by a penalty; when the start model is
stable, A is kept stable by a penalty on a spectral radius above ``MAX_RADIUS``. The initial
state is zero or estimated by linear least squares inside every evaluation (variable projection).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import partial
from typing import Callable

import numpy as np
from scipy.linalg import expm, logm
from scipy.optimize import approx_fprime, least_squares
from scipy.signal import lfilter

from ..estimators.design import dare_design
from ..linalg import sym
from .errors import IdentificationError
from .innovations import InnovationsForm
from .simulate import MODAL_COND_LIMIT, filter_states, free_response
from .subspace import MAX_RADIUS

#: predictor spectral radius allowed without penalty (or the start model's, if larger)
F_MAX = 0.995
#: default cap on trust-region iterations per pass (each costs one Jacobian of d evaluations)
MAX_ITERATIONS = 60
#: default cap on the re-weighting passes of the determinant criterion (several outputs)
MAX_PASSES = 4
#: stop when an iteration lowers the loss by less than this fraction: MATLAB's default
#: SearchOptions.Tolerance of 0.01 %
TOLERANCE = 1e-4

Matrices = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


@dataclass
class PemFit(InnovationsForm):
    """Result of :func:`pem` in original signal units and the model's own time domain.

    A, B, C, D, K: continuous (per second) or discrete matrices; noise_variance (p, p): the
    discrete innovation covariance, times Ts for continuous models (spectral density).
    theta (d,) = ravel of [A, B, C, K, (D)], covariance (d, d), names; residuals (N, p);
    x0 (n,) the estimated initial state (zeros when not estimated); ``unpack`` maps theta to
    (A, B, C, D, K). The state basis is the search's (unit covariance of the predicted states):
    x = state_transform x_start, with x_start the state of the start matrices.
    """

    theta: np.ndarray
    theta_names: list[str]
    covariance: np.ndarray
    residuals: np.ndarray
    x0: np.ndarray
    unpack: Callable[[np.ndarray], Matrices]
    nfev: int = 0
    iterations: int = 0
    message: str = ""
    notes: list[str] = field(default_factory=list)
    budget_hit: bool = False
    evaluations: int = 0
    passes: int = 0
    state_transform: np.ndarray | None = None


class _BudgetExhausted(Exception):
    """Raised inside the residual function when the wall-clock budget is spent."""


def _layout(n: int, m: int, p: int, feedthrough: bool) -> list[tuple[str, tuple[int, int]]]:
    parts = [("A", (n, n)), ("B", (n, m)), ("C", (p, n)), ("K", (n, p))]
    return parts + [("D", (p, m))] if feedthrough else parts


def _pack(mats: dict[str, np.ndarray], layout) -> np.ndarray:
    return np.concatenate([mats[k].ravel() for k, _ in layout])


def unpacker(n: int, m: int, p: int, feedthrough: bool) -> Callable[[np.ndarray], Matrices]:
    layout = _layout(n, m, p, feedthrough)

    def unpack(theta: np.ndarray) -> Matrices:
        out, i = {}, 0
        for k, shape in layout:
            size = shape[0] * shape[1]
            out[k] = np.asarray(theta[i:i + size], dtype=float).reshape(shape)
            i += size
        D = out["D"] if feedthrough else np.zeros((p, m))
        return out["A"], out["B"], out["C"], D, out["K"]

    return unpack


def theta_names(n: int, m: int, p: int, feedthrough: bool) -> list[str]:
    """Names ``A[i,j]`` ... of the full parameter vector (0-based indices)."""
    return [f"{k}[{i},{j}]" for k, (r, c) in _layout(n, m, p, feedthrough) for i in range(r) for j in range(c)]


def similarity_directions(A, B, C, K, feedthrough: bool) -> np.ndarray:
    """(d, n^2) tangent of the orbit T -> (T A T^-1, T B, C T^-1, T K, D) at T = I."""
    n, m, p = A.shape[0], B.shape[1], C.shape[0]
    layout = _layout(n, m, p, feedthrough)
    cols = []
    for i in range(n):
        for j in range(n):
            X = np.zeros((n, n))
            X[i, j] = 1.0
            mats = {"A": X @ A - A @ X, "B": X @ B, "C": -C @ X, "K": X @ K, "D": np.zeros((p, m))}
            cols.append(_pack(mats, layout))
    return np.array(cols).T


def search_basis(M: np.ndarray, free: np.ndarray) -> np.ndarray:
    """(d, f) orthonormal search directions: the free coordinates (bool mask (d,)) orthogonal to
    the similarity-orbit directions that stay inside them (tangent M (d, n^2)).

    With every matrix free this is the complement of the orbit tangent; with some matrices
    held fixed only the orbit directions that leave those unchanged are redundant (none when
    A and C are fixed; all when only K = 0 is fixed, as T 0 = 0).
    """
    S = np.eye(len(free))[:, free]

    def complement(X: np.ndarray) -> np.ndarray:  # orthonormal basis of range(X)-perp in R^rows
        if X.shape[1] == 0:
            return np.eye(X.shape[0])
        U, sv, _ = np.linalg.svd(X, full_matrices=True)
        return U[:, int(np.sum(sv > 1e-9 * max(sv[0] if len(sv) else 1.0, 1e-300))):]

    inside = M[free]
    if (~free).any():
        inside = inside @ complement(M[~free].T)  # orbit directions with no fixed-coordinate change
    return S @ complement(inside)


def d2c(A: np.ndarray, B: np.ndarray, K: np.ndarray, Ts: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """(A_c, B_c, K_c, notes): inverse zero-order hold (matrix logarithm) of the discrete (A, [B K]).

    Poles on the negative real axis (no real continuous counterpart) are moved to their
    modulus on the positive axis, which is noted.
    """
    n, m, p = A.shape[0], B.shape[1], K.shape[1]
    notes: list[str] = []
    lam, V = np.linalg.eig(A)
    bad = (np.abs(lam.imag) < 1e-9 * np.maximum(1.0, np.abs(lam))) & (lam.real <= 0)
    if np.any(bad):
        lam = np.where(bad, np.maximum(np.abs(lam), 1e-3), lam)
        A = (V @ np.diag(lam) @ np.linalg.inv(V)).real
        notes.append(f"{int(bad.sum())} discrete pole(s) on the negative real axis have no continuous "
                     "counterpart: moved to their modulus before d2c")
    M = np.zeros((n + m + p, n + m + p))
    M[:n, :n], M[:n, n:n + m], M[:n, n + m:] = A, B, K
    M[n:, n:] = np.eye(m + p)
    L = logm(M)
    if np.max(np.abs(np.imag(L))) > 1e-6 * max(1.0, np.max(np.abs(L))):
        raise IdentificationError("discrete model has no real continuous-time equivalent (matrix logarithm is complex)")
    L = np.real(L) / Ts
    return L[:n, :n], L[:n, n:n + m], L[:n, n + m:], notes


def sample_innovations(A: np.ndarray, B: np.ndarray, C: np.ndarray, K: np.ndarray, Lam: np.ndarray,
                       Ts: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A_d, B_d, K_d): discrete predictor of the continuous innovations model sampled every Ts.

    The model ``dx = A x dt + B u dt + K de``, ``y = C x + e`` with innovation spectral density
    Lam (p, p) is sampled as :func:`kf_estimator.model.discretise.discretise` does (ZOH for u;
    Van Loan Q_d of K Lam K'; R_d = Lam / Ts; N_d = Gamma K Lam / Ts, Gamma = int_0^Ts e^{At} dt),
    here from ONE exponential of the block matrix [[-A, K Lam K', 0], [0, A', 0], [0, [B K]', 0]]
    (its blocks hold Van Loan's integral, e^{A' Ts} and ([B K]' integrated)); K_d from the DARE
    (:func:`kf_estimator.estimators.design.dare_design`).
    """
    n, m, p = A.shape[0], B.shape[1], C.shape[0]
    M = np.zeros((2 * n + m + p, 2 * n + m + p))
    M[:n, :n] = -A
    M[:n, n:2 * n] = K @ Lam @ K.T
    M[n:2 * n, n:2 * n] = A.T
    M[2 * n:, n:2 * n] = np.hstack([B, K]).T
    E = expm(M * Ts)
    Ad = E[n:2 * n, n:2 * n].T
    Qd = Ad @ E[:n, n:2 * n]
    GBK = E[2 * n:, n:2 * n].T  # int_0^Ts e^{At} dt [B K]
    Bd, GK = GBK[:, :m], GBK[:, m:]
    if not np.any(K):  # no process noise: the predictor is the simulator (no Riccati equation)
        return Ad, Bd, np.zeros((n, p))
    design = dare_design(Ad, C, np.eye(n), sym(Qd), Lam / Ts, GK @ Lam / Ts)
    return Ad, Bd, design.predictor_gain


@dataclass(frozen=True)
class PemOptions:
    """Options of one :func:`pem` call.

    domain          "discrete" or "continuous" (the model's own time domain)
    feedthrough     whether D is estimated
    initial_state   "zero" or "estimate" (least squares inside every evaluation)
    fixed           names among "A", "B", "C", "D", "K" held at their start values, e.g. ("K",)
                    with K = 0 for an output-error fit (the predictor is the simulator:
                    simulation focus), or ("A", "B", "C", "D") to fit only the noise model K
    max_iterations  trust-region iterations per pass
    max_passes      re-weighting passes of the determinant criterion (several outputs)
    budget_seconds  wall-clock limit of the whole search, or None (the default: no limit)
    """

    domain: str = "discrete"
    feedthrough: bool = False
    initial_state: str = "zero"
    fixed: tuple[str, ...] = ()
    max_iterations: int = MAX_ITERATIONS
    max_passes: int = MAX_PASSES
    budget_seconds: float | None = None

    def check(self) -> None:
        """Raise IdentificationError naming the first invalid option."""
        if self.domain not in ("discrete", "continuous"):
            raise IdentificationError(f"domain must be 'discrete' or 'continuous', found {self.domain!r}")
        if self.initial_state not in ("zero", "estimate"):
            raise IdentificationError(f"initial_state must be 'zero' or 'estimate', found {self.initial_state!r}")
        if not set(self.fixed) <= set("ABCDK"):
            raise IdentificationError(f"fixed: matrix names must be among A, B, C, D, K, found {self.fixed!r}")
        if int(self.max_iterations) < 1 or int(self.max_passes) < 1:
            raise IdentificationError(f"max_iterations and max_passes must be >= 1, found "
                                      f"{self.max_iterations} and {self.max_passes}")
        if self.budget_seconds is not None and not self.budget_seconds > 0:
            raise IdentificationError(f"budget_seconds must be > 0 or None, found {self.budget_seconds!r}")


def _whitener(Lam: np.ndarray) -> np.ndarray:
    w, V = np.linalg.eigh(sym(Lam))
    w = np.maximum(w, 1e-12 * max(w.max(), 1e-300))
    return (V / np.sqrt(w)) @ V.T


class _Problem:
    """The scaled prediction-error problem: data and start model scaled (signals to unit std,
    states to unit covariance, continuous time to sample-time units) and the error function."""

    def __init__(self, mats: Matrices, u: np.ndarray, y: np.ndarray, Ts: float, opts: PemOptions,
                 noise_variance: np.ndarray | None) -> None:
        A, B, C, D, K = mats
        self.cont = opts.domain == "continuous"
        self.N, self.m = u.shape
        self.p, self.n = y.shape[1], A.shape[0]
        self.Ts, self.opts = Ts, opts
        self._last: tuple[bytes, tuple] | None = None
        m = self.m
        self.su = np.where(u.std(axis=0) > 0, u.std(axis=0), 1.0) if m else np.ones(0)
        self.sy = np.where(y.std(axis=0) > 0, y.std(axis=0), 1.0)
        self.us, self.ys = u / self.su, y / self.sy
        self.tscale = Ts if self.cont else 1.0  # continuous parameters in units of the sample time
        su, sy, ts = self.su, self.sy, self.tscale
        As, Bs = A * ts, B * su[None, :] * ts
        Cs, Ds, Ks = C / sy[:, None], D * su[None, :] / sy[:, None], K * sy[None, :] * ts
        self.z = np.hstack([self.us, self.ys])
        self.noise_given = noise_variance is not None
        self.Lam_c = np.eye(self.p) if noise_variance is None else (
            noise_variance / sy[:, None] / sy[None, :] / (Ts if self.cont else 1.0))
        # state scaling: unit covariance of the one-step predicted states of the start model
        Ad0, Bd0, Cd0, Dd0, Kd0 = self.predictor((As, Bs, Cs, Ds, Ks))
        F0 = Ad0 - Kd0 @ Cd0
        if self.n and np.max(np.abs(np.linalg.eigvals(F0))) >= 1.0:
            raise IdentificationError("PEM start model has an unstable predictor A - K C")
        X0 = filter_states(F0, np.hstack([Bd0 - Kd0 @ Dd0, Kd0]), self.z)
        P = X0.T @ X0 / self.N
        w, V = np.linalg.eigh(sym(P))
        w = np.maximum(w, 1e-10 * max(w.max(), 1e-300))
        T, Ti = (V / np.sqrt(w)).T, V * np.sqrt(w)  # x_new = T x
        self.T = T
        self.layout = _layout(self.n, m, self.p, opts.feedthrough)
        self.unpack = unpacker(self.n, m, self.p, opts.feedthrough)
        self.theta0 = _pack({"A": T @ As @ Ti, "B": T @ Bs, "C": Cs @ Ti, "K": T @ Ks, "D": Ds}, self.layout)
        self.free = np.concatenate([np.full(r * c, k not in opts.fixed) for k, (r, c) in self.layout])
        self.stable_start = spectral_radius(T @ As @ Ti, self.cont) < 1.0

    def predictor(self, mats: Matrices) -> Matrices:
        """(A, B, C, D, K) of the discrete predictor of scaled matrices ``mats``."""
        if not self.cont:
            return mats
        Am, Bm, Cm, Dm, Km = mats
        Ad, Bd, Kd = sample_innovations(Am, Bm, Cm, Km, self.Lam_c, 1.0)
        return Ad, Bd, Cm, Dm, Kd

    def errors(self, mats: Matrices):
        """(E (N, p) or None when the predictor is unstable, x0 (n,), sampled A, predictor radius)."""
        return self._errors(mats)[:4]

    def _errors(self, mats: Matrices):
        """:meth:`errors` plus an orthonormal basis U (N p, r) of the free responses' span, whose
        complement its Jacobian is projected on when x0 is estimated (None otherwise). The trust
        region asks for the Jacobian at the point whose errors it has just evaluated: the last
        point's results are kept and returned again."""
        key = b"".join(np.ascontiguousarray(a).tobytes() for a in (*mats, self.Lam_c))
        if self._last is not None and self._last[0] == key:
            return self._last[1]
        out = self._compute_errors(mats)
        self._last = (key, out)
        return out

    def _compute_errors(self, mats: Matrices):
        Ad, Bd, Cd, Dd, Kd = self.predictor(mats)
        F = Ad - Kd @ Cd
        n, N, p = self.n, self.N, self.p
        rho_F = np.max(np.abs(np.linalg.eigvals(F))) if n else 0.0
        if not rho_F < 1.0 - 1e-9:
            return None, None, Ad, rho_F, None
        X = filter_states(F, np.hstack([Bd - Kd @ Dd, Kd]), self.z)
        E = self.ys - X @ Cd.T - self.us @ Dd.T
        x0, U = np.zeros(n), None
        if self.opts.initial_state == "estimate" and n:
            # least squares by the SVD of the free responses Phi (N p, n), singular values cut as
            # lstsq's default does; U serves the Jacobian's projection too (one SVD per point)
            U, sv, Vt = np.linalg.svd(free_response(F, Cd, N).reshape(N * p, n), full_matrices=False)
            keep = sv > np.finfo(float).eps * max(N * p, n) * sv[0]
            U, sv, Vt = U[:, keep], sv[keep], Vt[keep]
            coef = U.T @ E.ravel()
            x0 = Vt.T @ (coef / sv)
            E = E - (U @ coef).reshape(N, p)
        return E, x0, Ad, rho_F, U

    def jacobian(self, mats: Matrices) -> np.ndarray | None:
        """(N p, d) derivative of the errors ``E.ravel()`` of :meth:`errors` with respect to the
        scaled parameters (layout order), discrete models only; None where the sensitivities
        are not computed here (continuous model, predictor not safely diagonalisable).

        Sensitivity equations of the predictor x(t+1) = F x + (B - K D) u + K y, e = y - C x - D u
        (F = A - K C): a parameter's state sensitivity is F-filtered forcing, dA_ab: x_b e_a,
        dB_ab: u_b e_a, dK_ab: e_b e_a, dC_ab: -x_b K[:, a], dD_ab: -u_b K[:, a], so every column is
        C Z_s(t) g with Z_s(t) = sum_{tau<t} F^(t-1-tau) s(tau) for one of the n + m + p signals s
        (states, inputs, errors): n first-order filters per signal in the modal form of F. An
        estimated x0 is held at its least-squares value and the columns are projected orthogonal
        to its free responses (variable projection, Kaufman 1975).
        """
        n, m, p, N = self.n, self.m, self.p, self.N
        if self.cont or n == 0:  # (n = 0: nothing to filter; finite differences of the trivial predictor)
            return None
        A, B, C, D, K = mats
        F = A - K @ C
        E, x0, _, _, U = self._errors(mats)
        if E is None:
            return None
        lam, V = np.linalg.eig(F)
        if not (np.all(np.isfinite(lam)) and np.linalg.cond(V) < MODAL_COND_LIMIT):
            return None
        Vi = np.linalg.inv(V)
        X = filter_states(F, np.hstack([B - K @ D, K]), self.z, x0)  # the states from x0
        shapes, offset, d = dict(self.layout), {}, 0
        for k, (r, c) in self.layout:
            offset[k] = d
            d += r * c
        J = np.zeros((N, p, d))
        M = ((C @ V)[:, None, :] * Vi.T[None, :, :]).reshape(p * n, n)  # [(q, a), i]
        eye = np.eye(p)
        # signal s -> (its matrix, column b): states x_b drive A[:, b] (and C[:, b]), inputs u_b
        # drive B[:, b] (and D[:, b]), errors e_b drive K[:, b]
        for s_t, name, b in ([(X[:, b], "A", b) for b in range(n)] + [(self.us[:, b], "B", b) for b in range(m)]
                             + [(E[:, b], "K", b) for b in range(p)]):
            W = np.array([lfilter([0.0, 1.0], [1.0, -mode], s_t) for mode in lam])  # (n, N)
            Z = (M @ W).real.reshape(p, n, N).transpose(2, 0, 1)  # (N, q, a): C Z_s e_a
            cols = shapes[name][1]
            J[:, :, offset[name] + np.arange(n) * cols + b] = -Z
            paired = {"A": "C", "B": "D"}.get(name)
            if paired and paired in offset:  # dC[a, b] / dD[a, b]: C Z_s K[:, a] - e_a s
                J[:, :, offset[paired] + np.arange(p) * cols + b] = Z @ K - eye[None] * s_t[:, None, None]
        J = J.reshape(N * p, -1)
        if U is not None:
            J = J - U @ (U.T @ J)
        return J

    def to_user_units(self, theta_s: np.ndarray, cov_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(theta, covariance) of scaled parameters back in the user's units (per second if continuous)."""
        n, su, sy, ts = self.n, self.su, self.sy, self.tscale
        scale = {"A": np.full((n, n), 1.0 / ts), "B": np.ones((n, 1)) / su[None, :] / ts,
                 "C": sy[:, None] * np.ones((1, n)), "K": np.ones((n, 1)) / sy[None, :] / ts,
                 "D": sy[:, None] / su[None, :]}
        svec = np.concatenate([np.broadcast_to(scale[k], shape).ravel() for k, shape in self.layout])
        return svec * theta_s, cov_s * np.outer(svec, svec)


@dataclass
class _Search:
    """State of the search over the passes (scaled parameters and counters)."""

    theta: np.ndarray
    nfev: int = 0
    iterations: int = 0
    evaluations: int = 0
    passes: int = 0
    message: str = ""
    budget_hit: bool = False
    notes: list[str] = field(default_factory=list)
    jac: np.ndarray | None = None
    fun: np.ndarray | None = None
    basis: np.ndarray | None = None


def _residual_function(prob: _Problem, search: _Search, Lam_d: np.ndarray, F_max: float):
    """(residual(zeta), jacobian(zeta), basis): whitened, penalised errors along the search
    directions at search.theta, and their derivative (N p + 1, f)."""
    theta0 = search.theta
    mats0 = prob.unpack(theta0)
    M = similarity_directions(mats0[0], mats0[1], mats0[2], mats0[4], prob.opts.feedthrough)
    Qb = search_basis(M, prob.free)
    Wh = _whitener(Lam_d)
    N, p = prob.N, prob.p
    bad = np.full(N * p + 1, 1e3)

    def penalty(mats: Matrices, rho_F: float) -> float:
        excess = max(0.0, spectral_radius(mats[0], prob.cont) - MAX_RADIUS) if prob.stable_start else 0.0
        return 1e3 * np.sqrt(N) * (excess + max(0.0, rho_F - F_max))

    def residual(zeta: np.ndarray) -> np.ndarray:
        search.evaluations += 1
        mats = prob.unpack(theta0 + Qb @ zeta)
        E, _, _, rho_F = prob.errors(mats)
        if E is None or not np.all(np.isfinite(E)):
            return bad
        return np.append((E @ Wh.T).ravel(), penalty(mats, rho_F))

    def jacobian(zeta: np.ndarray, f: Callable[[np.ndarray], np.ndarray] = residual) -> np.ndarray:
        mats = prob.unpack(theta0 + Qb @ zeta)
        J = prob.jacobian(mats)
        if J is None:  # continuous model or a defective predictor: finite differences of f
            return np.atleast_2d(approx_fprime(zeta, f, 1.49e-8 * np.maximum(1.0, np.abs(zeta))))
        J = np.einsum("qr,trd->tqd", Wh, J.reshape(N, p, -1)).reshape(N * p, -1) @ Qb

        def pen(mt: Matrices) -> float:
            return penalty(mt, spectral_radius(mt[0] - mt[4] @ mt[2], False) if prob.n else 0.0)

        row = np.zeros((1, Qb.shape[1]))
        here = pen(mats)
        if here > 0.0:  # the active penalty's slope, by differences (eigenvalues only, no simulation)
            h = 1.49e-8 * np.maximum(1.0, np.abs(zeta))
            for j in range(Qb.shape[1]):
                row[0, j] = (pen(prob.unpack(theta0 + Qb @ zeta + h[j] * Qb[:, j])) - here) / h[j]
        return np.vstack([J, row])

    return residual, jacobian, Qb


def _run_passes(prob: _Problem) -> _Search:
    """Weighted least-squares passes until det(E'E/N) settles (see module docstring)."""
    opts = prob.opts
    search = _Search(theta=prob.theta0.copy())
    E0, _, _, rho_F0 = prob.errors(prob.unpack(search.theta))
    Lam_d = E0.T @ E0 / prob.N
    if not prob.noise_given and prob.cont:
        prob.Lam_c = Lam_d
    # predictor poles may not creep towards the unit circle beyond the start (an estimated x0
    # would otherwise absorb the slow free response of a nearly unstable predictor)
    F_max = max(F_MAX, rho_F0)
    passes = int(opts.max_passes) if prob.p > 1 else 1
    deadline = None if opts.budget_seconds is None else time.perf_counter() + float(opts.budget_seconds)
    loss = float(np.linalg.det(Lam_d))
    for _ in range(passes):
        residual, jacobian, Qb = _residual_function(prob, search, Lam_d, F_max)
        search.basis = Qb
        dz = Qb.shape[1]
        best = {"cost": float(np.sum(residual(np.zeros(dz)) ** 2)), "zeta": np.zeros(dz)}

        def fun(zeta, best=best, residual=residual):
            if deadline is not None and time.perf_counter() > deadline:
                raise _BudgetExhausted
            r = residual(zeta)
            cost = float(r @ r)
            if cost < best["cost"]:
                best["cost"], best["zeta"] = cost, np.array(zeta, dtype=float)
            return r

        search.passes += 1
        try:
            sol = least_squares(fun, np.zeros(dz), jac=partial(jacobian, f=fun), method="trf", ftol=TOLERANCE,
                                xtol=1e-9, gtol=1e-9, max_nfev=int(opts.max_iterations))
        except _BudgetExhausted:
            zeta = best["zeta"]
            search.budget_hit, search.message = True, "stopped at budget"
            # the covariance needs the Jacobian at the kept point (outside the budget: d + 1 evaluations)
            search.jac = jacobian(zeta)
            search.fun = residual(zeta)
            search.notes.append(f"PEM stopped at budget ({opts.budget_seconds:g} s wall clock, "
                                f"{search.evaluations} evaluations): the best parameters evaluated so far are kept")
            search.theta = search.theta + Qb @ zeta
            break
        search.nfev += sol.nfev
        if sol.status == 0:
            search.notes.append(f"PEM stopped at the iteration limit ({sol.nfev} iterations) before converging")
        search.iterations += getattr(sol, "njev", 0) or 0
        search.message = str(sol.message)
        search.jac, search.fun = sol.jac, sol.fun
        search.theta = search.theta + Qb @ sol.x
        E, _, _, _ = prob.errors(prob.unpack(search.theta))
        Lam_d = E.T @ E / prob.N
        if prob.cont and not prob.noise_given:
            prob.Lam_c = Lam_d
        new_loss = float(np.linalg.det(Lam_d))
        if loss - new_loss <= TOLERANCE * abs(loss):
            break
        loss = new_loss
    return search


def pem(A: np.ndarray, B: np.ndarray, C: np.ndarray, D: np.ndarray, K: np.ndarray,
        u: np.ndarray, y: np.ndarray, Ts: float, options: PemOptions | None = None,
        noise_variance: np.ndarray | None = None) -> PemFit:
    """Refine (A, B, C, D, K) (in the domain's own time; continuous per second) on u (N, m), y (N, p).

    Parameters
    ----------
    A, B, C, D, K : start matrices, shapes (n, n), (n, m), (p, n), (p, m), (n, p)
    u, y : inputs (N, m) and outputs (N, p), sampled every Ts seconds
    options : :class:`PemOptions` (domain, fixed matrices, iteration bounds, ...)
    noise_variance : (p, p) start innovation covariance in the domain's own convention (used for
        the continuous model's sampling; estimated if None)

    Returns
    -------
    PemFit in the user's units.
    """
    opts = options or PemOptions()
    opts.check()
    prob = _Problem((A, B, C, D, K), u, y, Ts, opts, noise_variance)
    search = _run_passes(prob)
    return _finish(prob, search)


def _finish(prob: _Problem, search: _Search) -> PemFit:
    """Covariance at the optimum, the model back in the user's units, and the search figures."""
    n, N, p = prob.n, prob.N, prob.p
    J, r = search.jac[:-1], search.fun[:-1]
    dz = J.shape[1]
    s2 = float(r @ r) / max(N * p - dz, 1)
    cov_s = search.basis @ (s2 * np.linalg.pinv(J.T @ J)) @ search.basis.T
    mats = prob.unpack(search.theta)
    E, x0, Ad, _ = prob.errors(mats)
    notes = list(search.notes)
    if spectral_radius(mats[0], prob.cont) >= 1.0:
        notes.append(f"PEM model is unstable (spectral radius of the sampled A "
                     f"{np.max(np.abs(np.linalg.eigvals(Ad))):.4f})")
    theta, cov = prob.to_user_units(search.theta, cov_s)
    A_, B_, C_, D_, K_ = prob.unpack(theta)
    sy = prob.sy
    Lam = sy[:, None] * (E.T @ E / N) * sy[None, :]
    if prob.cont:
        Lam = Lam * prob.Ts
    return PemFit(A=A_, B=B_, C=C_, D=D_, K=K_, noise_variance=Lam, theta=theta,
                  theta_names=theta_names(n, prob.m, p, prob.opts.feedthrough), covariance=sym(cov),
                  residuals=E * sy[None, :], x0=x0, unpack=prob.unpack, nfev=search.nfev,
                  iterations=search.iterations, message=search.message, notes=notes,
                  budget_hit=search.budget_hit, evaluations=search.evaluations, passes=search.passes,
                  state_transform=prob.T)


def spectral_radius(A: np.ndarray, cont: bool) -> float:
    """Spectral radius of the discrete A, or of expm(A) for continuous A in sample-time units."""
    if A.size == 0:
        return 0.0
    lam = np.linalg.eigvals(A)
    return float(np.exp(np.max(lam.real))) if cont else float(np.max(np.abs(lam)))
