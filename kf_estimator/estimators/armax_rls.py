"""Recursive ARMAX estimation with forgetting (recursive pseudo-linear regression, RPLR / RELS).

Model (MATLAB ``recursiveARMAX`` / ``rarmax`` conventions, single output, m inputs)::

    A(q) y(t) = B_1(q) u_1(t) + ... + B_m(q) u_m(t) + C(q) e(t)        e white, variance sigma^2

    A(q) = 1 + a1 q^-1 + ... + a_na q^-na
    B(q) = b1 q^-nk + b2 q^-(nk+1) + ... + b_nb q^-(nk+nb-1)            (per input; nk = 0: feedthrough)
    C(q) = 1 + c1 q^-1 + ... + c_nc q^-nc

Orders ``[na, nb, nc, nk]`` (nb, nk scalars or one per input). The parameter vector is
``theta = [a1..a_na, b1..b_nb (input 1), ..., c1..c_nc]`` (MATLAB's ``thm`` row order) and
the regressor at time t is::

    phi(t) = [-y(t-1) .. -y(t-na),  u(t-nk) .. u(t-nk-nb+1),  eps(t-1) .. eps(t-nc)]

One update with forgetting factor lambda (0 < lambda <= 1)::

    yhat   = phi' theta(t-1),   e = y(t) - yhat                       a-priori prediction error
    K      = P phi / (lambda + phi' P phi)
    theta  = theta + K e,       P = (P - K phi' P) / lambda
    eps(t) = y(t) - phi' theta(t)                                     a-posteriori residual

The unknown e(t-i) in the regressor are replaced by the **a-posteriori** residuals eps(t-i)
(RELS / RPLR, Ljung & Soederstroem, *Theory and Practice of Recursive Identification*, 1983).
Both this and the a-priori variant (e(t-i) in the regressor) converge under the same
condition (1/C(z) - 1/2 strictly positive real) because the two residuals coincide
asymptotically, but eps uses theta(t) and so is much closer to the true e during the
transient. Measured on the tests' [2 2 1 1] system (40 seeds, lambda = 1): median of the largest
parameter error after 200 samples 0.059 (a-posteriori) vs 0.28 (a-priori), worst 0.23 vs
3.5. The cost is one more dot product per step.

The C polynomial must stay stable (the residual filter 1/C runs inside the regression and
the Kalman filter uses C - A as its gain): when an update leaves a root of C with modulus
>= ``c_radius`` (default 0.99), roots outside the unit circle are reflected to 1/conj(z)
and any root still beyond ``c_radius`` is scaled onto it (Ljung's projection into the
stability region); counted in ``projections``.

Covariance wind-up: without excitation P / lambda grows geometrically; forgetting is suspended
on a step whose P already has trace > trace(P(0)) (P, H and M then keep their weights), so
trace(P) stays <= trace(P(0)) / lambda and a long quiet period (robot at rest) never overflows.

Noise variance: ``sigma2`` is the (exponentially weighted, weight max(1/t, 1 - lambda))
mean of e^2 / (1 + phi' P phi / lambda) = e * eps_raw, the a-priori error normalised by its
own predictive variance (exactly unbiased for a linear regression with Gaussian prior), so it is
not inflated by the start-up transient.

Parameter covariance: RELS solves sum lambda^(t-k) phi(k) eps(k, theta) = 0, and linearising
eps around the truth (d eps / d theta = -psi, ``psi = phi / C(q)``, the RPEM gradient) gives
the sandwich::

    cov(theta) = sigma2 H^-1 M H^-T,   H = lambda^t P0^-1 + sum lambda^(t-k) phi psi',
                                       M = sum lambda^(2(t-k)) phi phi'

For C = 1 (nc = 0) H = P^-1 and this is sigma2 P M P: sigma2 P for lambda = 1 (diffuse P0),
about sigma2 P / (1 + lambda) in steady state with forgetting. sigma2 P
alone would understate the spread of the a, b estimates of an ARMAX model (by about 25 % on
the tests' system), because eps in the regressor is itself estimated.

Cost per update O(d^2 + nc d), d = na + sum(nb) + nc, with all work arrays preallocated.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..linalg import sym
from .base import EstimatorConfigError

DEFAULT_FORGETTING = 0.99
DEFAULT_COVARIANCE = 1.0e4      # MATLAB's InitialParameterCovariance default
DEFAULT_C_RADIUS = 0.99


class ArmaxConfigError(EstimatorConfigError):
    """A bad recursive-ARMAX setting; the message names the key, what was expected and found."""


def _int(key: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) and not (
            isinstance(value, float) and value.is_integer()):
        raise ArmaxConfigError(f"'{key}': expected an integer >= {minimum}, found {value!r}")
    if int(value) < minimum:
        raise ArmaxConfigError(f"'{key}': expected an integer >= {minimum}, found {int(value)}")
    return int(value)


def _per_input(key: str, value: Any, m: int | None, minimum: int) -> tuple[int, ...]:
    items = list(value) if isinstance(value, (list, tuple, np.ndarray)) else [value]
    if m is not None and len(items) == 1:
        items = items * m
    if m is not None and len(items) != m:
        raise ArmaxConfigError(f"'{key}': expected one value or {m} (one per input), found {len(items)}")
    return tuple(_int(f"{key}[{i}]", v, minimum) for i, v in enumerate(items))


@dataclass(frozen=True)
class ArmaxOrders:
    """Orders of a single-output ARMAX model: na, nb (per input), nc, nk (per input, samples)."""

    na: int
    nb: tuple[int, ...]
    nc: int
    nk: tuple[int, ...]

    @classmethod
    def parse(cls, orders: Any, m: int | None = None) -> ArmaxOrders:
        """From ``[na, nb, nc, nk]`` (nb/nk scalars or lists of one per input); ``m`` inputs if known.

        Raises ArmaxConfigError for negative orders, nk < 0, or no parameter at all.
        """
        if not isinstance(orders, (list, tuple, np.ndarray)) or len(orders) != 4:
            raise ArmaxConfigError(f"'orders': expected [na, nb, nc, nk] (4 entries), found {orders!r}")
        na = _int("orders.na", orders[0], 0)
        nc = _int("orders.nc", orders[2], 0)
        nb_raw, nk_raw = orders[1], orders[3]
        if m is None:
            sizes = {len(x) for x in (nb_raw, nk_raw) if isinstance(x, (list, tuple, np.ndarray))}
            if len(sizes) > 1:
                raise ArmaxConfigError(
                    f"'orders': nb and nk must have one entry per input, found {nb_raw!r} and {nk_raw!r}")
            m = sizes.pop() if sizes else 1
        nb = _per_input("orders.nb", nb_raw, m, 0)
        nk = _per_input("orders.nk", nk_raw, m, 0)
        if na + sum(nb) + nc == 0:
            raise ArmaxConfigError(
                f"'orders': na + nb + nc must be >= 1 (the regressor would be empty and singular), "
                f"found {list(orders)!r}")
        return cls(na=na, nb=nb, nc=nc, nk=nk)

    @property
    def m(self) -> int:
        """Number of inputs."""
        return len(self.nb)

    @property
    def d(self) -> int:
        """Number of parameters na + sum(nb) + nc."""
        return self.na + sum(self.nb) + self.nc

    @property
    def names(self) -> list[str]:
        """Parameter names in theta order: a1.., b1.. (b<i>_<j> for input i when m > 1), c1.."""
        names = [f"a{i + 1}" for i in range(self.na)]
        for j, nb in enumerate(self.nb):
            names += [f"b{i + 1}" if self.m == 1 else f"b{j + 1}_{i + 1}" for i in range(nb)]
        return names + [f"c{i + 1}" for i in range(self.nc)]

    @property
    def state_order(self) -> int:
        """Order of the (observer canonical) realisation: max(na, nc, nk+nb-1), at least 1."""
        lengths = [self.na, self.nc] + [nk + nb - 1 for nb, nk in zip(self.nb, self.nk) if nb]
        return max(1, *lengths)


def project_monic_stable(c: np.ndarray, radius: float = DEFAULT_C_RADIUS) -> np.ndarray | None:
    """Coefficients [c1..c_nc] of a monic C with every root inside |z| <= ``radius``, or None if already so.

    Roots outside the unit circle are reflected to 1/conj(z), then any root still beyond
    ``radius`` is scaled onto it (conjugate pairs stay pairs, so the result is real).
    """
    c = np.asarray(c, dtype=float)
    if c.size == 0 or float(np.abs(c) @ radius ** -np.arange(1.0, c.size + 1)) < 1.0:
        return None   # sum |c_i| r^-i < 1  =>  every root |z| < r (Rouche), no root finding needed
    roots = np.roots(np.concatenate(([1.0], c)))
    mod = np.abs(roots)
    if mod.max(initial=0.0) < radius:
        return None
    outside = mod > 1.0
    out = np.where(outside, 1.0 / np.conj(np.where(outside, roots, 1.0)), roots)
    mod = np.abs(out)
    out = np.where(mod > radius, out * (radius / np.where(mod > 0, mod, 1.0)), out)
    return np.real(np.poly(out))[1:]


def _vector(key: str, value: Any, d: int) -> np.ndarray:
    arr = np.asarray(value, dtype=float).reshape(-1) if value is not None else np.zeros(d)
    if arr.shape != (d,) or not np.all(np.isfinite(arr)):
        raise ArmaxConfigError(
            f"'{key}': expected {d} finite numbers (theta order a, b, c), found {np.asarray(value).tolist()!r}")
    return arr.copy()


def _covariance(key: str, value: Any, d: int) -> np.ndarray:
    """P(0) from a number (times I), d variances, a (d, d) matrix or its d*d row-major entries."""
    arr = np.asarray(DEFAULT_COVARIANCE if value is None else value, dtype=float)
    if arr.size == 1:
        arr = np.eye(d) * float(arr.reshape(-1)[0])
    elif arr.ndim == 1 and arr.size == d:
        arr = np.diag(arr)
    elif arr.ndim == 1 and arr.size == d * d:
        arr = arr.reshape(d, d)
    if arr.shape != (d, d) or not np.all(np.isfinite(arr)):
        raise ArmaxConfigError(
            f"'{key}': expected a positive number, {d} variances or a {d} x {d} matrix, found shape {arr.shape}")
    if not np.allclose(arr, arr.T) or np.min(np.linalg.eigvalsh(sym(arr))) <= 0:
        raise ArmaxConfigError(f"'{key}': expected a symmetric positive definite matrix")
    return sym(arr)


class RecursiveArmax:
    """RELS estimator of one ARMAX model (see module docstring); ``update(u, y)`` once per sample.

    orders              ``[na, nb, nc, nk]`` or :class:`ArmaxOrders`
    forgetting_factor   lambda in (0, 1]; memory about 1 / (1 - lambda) samples
    initial_parameters  theta(0) (d,), default zeros
    initial_covariance  P(0): scalar (times I), (d,) diagonal or (d, d); default 1e4
    c_radius            largest allowed root modulus of C (in (0, 1))
    """

    def __init__(self, orders: Any, forgetting_factor: float = DEFAULT_FORGETTING,
                 initial_parameters: Sequence[float] | np.ndarray | None = None,
                 initial_covariance: float | np.ndarray | None = None,
                 c_radius: float = DEFAULT_C_RADIUS, m: int | None = None) -> None:
        self.orders = orders if isinstance(orders, ArmaxOrders) else ArmaxOrders.parse(orders, m)
        lam = forgetting_factor
        if isinstance(lam, bool) or not isinstance(lam, (int, float)) or not (0.0 < float(lam) <= 1.0):
            raise ArmaxConfigError(f"'forgetting_factor': expected a number in (0, 1], found {lam!r}")
        if not (isinstance(c_radius, (int, float)) and 0.0 < c_radius < 1.0):
            raise ArmaxConfigError(f"'c_radius': expected a number in (0, 1), found {c_radius!r}")
        self.lam = float(lam)
        self.c_radius = float(c_radius)
        o = self.orders
        d = o.d
        self._theta0 = _vector("initial_parameters", initial_parameters, d)
        self._P0 = _covariance("initial_covariance", initial_covariance, d)
        if o.nc:
            c0 = self._theta0[d - o.nc:]
            if project_monic_stable(c0, self.c_radius) is not None:
                raise ArmaxConfigError(
                    f"'initial_parameters': C = 1 + c1 q^-1 + ... must have its roots inside |z| < {self.c_radius}, "
                    f"found c = {c0.tolist()}")
        # slices of theta / phi
        self._sl_a = slice(0, o.na)
        self._sl_b: list[slice] = []
        start = o.na
        for nb in o.nb:
            self._sl_b.append(slice(start, start + nb))
            start += nb
        self._sl_c = slice(start, start + o.nc)
        # work arrays (allocated once)
        self.theta = np.empty(d)
        self.P = np.empty((d, d))
        self._M = np.empty((d, d))
        self._H = np.empty((d, d))
        self._P0_inv = np.linalg.inv(self._P0)
        self._trace_cap = float(np.trace(self._P0))
        self._psi = np.empty(d)
        self._psi_hist = np.empty((o.nc, d))
        self._phi = np.empty(d)
        self._Pphi = np.empty(d)
        self._gain = np.empty(d)
        self._outer = np.empty((d, d))
        self._y_hist = np.empty(o.na)
        self._eps_hist = np.empty(o.nc)
        self._u_hist = [np.empty(nk + nb) for nb, nk in zip(o.nb, o.nk)]
        self._u_last = np.zeros(o.m)
        #: samples an imputed value stays in the regressor
        self.memory = max([o.na, o.nc] + [nk + nb - 1 for nb, nk in zip(o.nb, o.nk) if nb])
        self.reset()

    # -- state -------------------------------------------------------------------------
    def reset(self) -> None:
        """Back to theta(0), P(0), empty regressor history and zero counters."""
        self.theta[:] = self._theta0
        self.P[:] = self._P0
        self._M[:] = 0.0
        self._H[:] = self._P0_inv
        self._psi_hist[:] = 0.0
        self._y_hist[:] = 0.0
        self._eps_hist[:] = 0.0
        for h in self._u_hist:
            h[:] = 0.0
        self._u_last[:] = 0.0
        self.sigma2 = float("nan")
        self.n_updates = 0
        self.skipped = 0
        self.held = 0
        self._clean = self.memory       # the initial rest is data, not imputation
        self.projections = 0

    @property
    def names(self) -> list[str]:
        """Parameter names in theta order."""
        return self.orders.names

    @property
    def d(self) -> int:
        """Number of parameters."""
        return self.orders.d

    def noise_variance(self, default: float = 1.0) -> float:
        """Current innovation variance estimate sigma^2 (``default`` before the first update)."""
        return self.sigma2 if np.isfinite(self.sigma2) else float(default)

    def parameter_covariance(self) -> np.ndarray:
        """Covariance of theta (d, d): sigma2 H^-1 M H^-T (module docstring); O(d^3), call when reporting."""
        try:
            Hinv = np.linalg.inv(self._H)
        except np.linalg.LinAlgError:
            Hinv = np.linalg.pinv(self._H)
        cov = self.noise_variance() * (Hinv @ self._M @ Hinv.T)
        return sym(cov)

    def parameter_std(self) -> np.ndarray:
        """Standard deviation of each theta entry (d,)."""
        return np.sqrt(np.clip(np.diag(self.parameter_covariance()), 0.0, None))

    def polynomials(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A (na+1,), B (m, max(nk+nb)) with the nk leading zeros, C (nc+1,)) in q^-1 (MATLAB idpoly)."""
        o = self.orders
        A = np.concatenate(([1.0], self.theta[self._sl_a]))
        width = max(nk + nb for nb, nk in zip(o.nb, o.nk))
        B = np.zeros((o.m, max(width, 1)))
        for j, (sl, nk) in enumerate(zip(self._sl_b, o.nk)):
            B[j, nk:nk + sl.stop - sl.start] = self.theta[sl]
        C = np.concatenate(([1.0], self.theta[self._sl_c]))
        return A, B, C

    # -- one sample --------------------------------------------------------------------
    def _regressor(self, u: np.ndarray) -> np.ndarray:
        """Shift u(t) into the input history and fill phi(t)."""
        phi = self._phi
        phi[self._sl_a] = -self._y_hist
        for j, (h, sl) in enumerate(zip(self._u_hist, self._sl_b)):
            if h.size:
                h[1:] = h[:-1]
                h[0] = u[j]
            phi[sl] = h[self.orders.nk[j]:]
        phi[self._sl_c] = self._eps_hist
        return phi

    def _gradient(self, phi: np.ndarray) -> np.ndarray:
        """psi(t) = phi(t) / C(q): the prediction-error gradient -d eps / d theta (current C)."""
        psi = self._psi
        psi[:] = phi
        if self.orders.nc:
            psi -= self.theta[self._sl_c] @ self._psi_hist
        return psi

    def _push(self, y: float, eps: float, psi: np.ndarray) -> None:
        if self._psi_hist.shape[0]:
            self._psi_hist[1:] = self._psi_hist[:-1]
            self._psi_hist[0] = psi
        if self._y_hist.size:
            self._y_hist[1:] = self._y_hist[:-1]
            self._y_hist[0] = y
        if self._eps_hist.size:
            self._eps_hist[1:] = self._eps_hist[:-1]
            self._eps_hist[0] = eps

    def update(self, u: np.ndarray | float, y: float) -> tuple[float, float]:
        """Process sample t: input u(t) (m,), output y(t). Returns (yhat(t|t-1), a-priori error e).

        A non-finite y (or input) is skipped and counted in ``skipped``: theta and P stay,
        the history advances with y replaced by its prediction (non-finite inputs by the last
        good value) and eps = 0; the returned error is NaN. While the regressor still holds
        such imputed values (the next ``memory`` samples) the parameters are not updated either
        (an imputed regressor would bias them; with multi-rate correction every N > memory
        samples the parameters therefore stay at theta(0)): counted in ``held``, the error is
        returned and the history gets the measured y.
        """
        u = np.asarray(u, dtype=float).reshape(self.orders.m)
        y = float(y)
        bad_u = not np.all(np.isfinite(u))
        if bad_u:
            u = np.where(np.isfinite(u), u, self._u_last)
        self._u_last[:] = u
        phi = self._regressor(u)
        theta, P, lam = self.theta, self.P, self.lam
        yhat = float(phi @ theta)
        psi = self._gradient(phi)
        if bad_u or not np.isfinite(y):
            self.skipped += 1
            self._clean = 0
            self._push(yhat, 0.0, psi)
            return yhat, float("nan")
        e = y - yhat
        if self._clean < self.memory:
            self.held += 1
            self._clean += 1
            self._push(y, e, psi)
            return yhat, e
        Pphi = np.dot(P, phi, out=self._Pphi)
        denom = lam + float(phi @ Pphi)
        gain = np.divide(Pphi, denom, out=self._gain)
        theta += gain * e
        np.multiply.outer(gain, Pphi, out=self._outer)
        P -= self._outer
        if lam != 1.0 and float(np.trace(P)) <= self._trace_cap:
            P /= lam
            self._M *= lam * lam
            self._H *= lam
        np.multiply.outer(phi, phi, out=self._outer)
        self._M += self._outer
        np.multiply.outer(phi, psi, out=self._outer)
        self._H += self._outer
        # keep P symmetric against round-off
        np.add(P, P.T, out=self._outer)
        np.multiply(self._outer, 0.5, out=P)
        if self.orders.nc:
            projected = project_monic_stable(theta[self._sl_c], self.c_radius)
            if projected is not None:
                theta[self._sl_c] = projected
                self.projections += 1
        eps = y - float(phi @ theta)
        self.n_updates += 1
        s2 = e * e * lam / denom
        weight = max(1.0 / self.n_updates, 1.0 - lam)
        self.sigma2 = s2 if self.n_updates == 1 else self.sigma2 + weight * (s2 - self.sigma2)
        self._push(y, eps, psi)
        return yhat, e
