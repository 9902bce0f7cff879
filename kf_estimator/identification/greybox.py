"""Grey-box identification (MATLAB ``idgrey`` + ``greyest``): bounded prediction-error fit.

The structure, a :class:`~kf_estimator.identification.grey_structure.GreyStructure` (named
bounded parameters and their matrix function), is defined in
:mod:`kf_estimator.identification.grey_structure`; the registered ones in
:mod:`kf_estimator.identification.structures`.

:func:`greyest` minimises the weighted one-step prediction errors
``sum_t |L^-1 e(t)|^2`` (``Lambda = L L'``) of the innovations predictor
(:func:`kf_estimator.identification.simulate.residuals`; continuous structures are sampled at
the data's Ts) over the free parameters with ``scipy.optimize.least_squares`` (trust-region
reflective, bounds respected). Lambda is the ``weighting`` argument, else the structure's
``output_covariance``, else estimated: a first fit weighted by the output variances, then
refits weighted by the residual covariance until its diagonal changes by < 1 % (at most 4;
the maximum-likelihood / det criterion for several outputs). The Jacobian is exact up to the
matrices: d(predictor matrices)/d theta by forward
differences of the (cheap) matrix function, then the predictor's sensitivity equations
``dx(t+1) = F dx(t) + dF x(t) + dG z(t)`` run with the same linear filter as the predictor
(plain finite differences of the simulated errors fail when poles sit close to z = 1).
Parameter covariance ``s^2 (J'J)^-1`` from the Jacobian of the weighted errors with
``s^2 = |r|^2 / (N p - d)``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np
from scipy.optimize import least_squares

from ..data.dataset import IOData
from ..linalg import sym
from ..model.statespace import Signal, StateSpaceModel
from .errors import IdentificationError
from .grey_structure import GreyStructure, kalman_innovations
from .metrics import aic, fit_percent, fpe
from .result import IdentResult
from .simulate import filter_states, predictor_matrices
from .simulate import residuals as prediction_errors
from .structures import get_structure

__all__ = ["GreyStructure", "greyest", "kalman_innovations", "resolve_structure"]

Progress = Callable[[str], None]


def _records(data: IOData | Sequence[IOData]) -> list[IOData]:
    recs = [data] if isinstance(data, IOData) else list(data)
    if not recs:
        raise IdentificationError("greyest: no data records given")
    for d in recs:
        if not (np.all(np.isfinite(d.u)) and np.all(np.isfinite(d.y))):
            raise IdentificationError(f"greyest: data '{d.name}' contains NaN/Inf samples")
        if not np.isclose(d.Ts, recs[0].Ts):
            raise IdentificationError(f"greyest: data '{d.name}' has Ts = {d.Ts} s, the first record {recs[0].Ts} s")
    return recs


def _check_sizes(structure: GreyStructure, model: StateSpaceModel, recs: list[IOData]) -> None:
    for d in recs:
        if d.m != model.m or d.p != model.p:
            raise IdentificationError(
                f"greyest: structure '{structure.name}' has {model.m} inputs / {model.p} outputs, "
                f"data '{d.name}' has {d.m} / {d.p}"
            )
        if structure.domain == "discrete" and not np.isclose(d.Ts, structure.Ts):
            raise IdentificationError(
                f"greyest: structure '{structure.name}' is discrete with Ts = {structure.Ts} s, "
                f"data '{d.name}' has Ts = {d.Ts} s"
            )


def _whitener(Lam: np.ndarray, what: str) -> np.ndarray:
    """L^-1 with Lambda = L L' (raises naming the weighting when Lambda is not positive definite)."""
    Lam = np.atleast_2d(np.asarray(Lam, dtype=float))
    try:
        return np.linalg.inv(np.linalg.cholesky(sym(Lam)))
    except np.linalg.LinAlgError:
        raise IdentificationError(f"greyest: {what} weighting {Lam.tolist()} is not positive definite") from None


def resolve_structure(structure: GreyStructure | str, data: object = None, **options: object) -> GreyStructure:
    """A GreyStructure from itself, a registered name or ``"module:function"`` (called with
    options, and with ``data`` when the factory takes it)."""
    if isinstance(structure, GreyStructure):
        return structure
    return get_structure(structure, data=data, **options)


@dataclass
class _Problem:
    """The weighted prediction-error problem of ``structure`` on ``recs``: the free parameters
    (mask ``free`` over all parameters ``all0``, bounds ``lo``, ``hi``), the predictor, its
    errors (N_total, p) and their Jacobian by the sensitivity equations."""

    st: GreyStructure
    recs: list[IOData]
    all0: np.ndarray
    free: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    Ts: float
    p: int
    N_total: int
    x0: np.ndarray

    @classmethod
    def of(cls, st: GreyStructure, recs: list[IOData]) -> "_Problem":
        """Check the options (some parameter free, sizes and Ts matching the data) and set the problem up."""
        all0 = st.values()
        free = st.free
        if not free.any():
            raise IdentificationError(f"greyest: structure '{st.name}' has no free parameters (all fixed)")
        lo = np.array([p.min for p in st.parameters])[free]
        hi = np.array([p.max for p in st.parameters])[free]
        model0 = st.model(all0)
        _check_sizes(st, model0, recs)
        x0 = np.zeros(model0.n) if st.x0 is None else np.asarray(st.x0, dtype=float)
        return cls(st=st, recs=recs, all0=all0, free=free, lo=lo, hi=hi, Ts=recs[0].Ts, p=model0.p,
                   N_total=sum(d.N for d in recs), x0=x0)

    @property
    def d(self) -> int:
        """Number of free parameters."""
        return int(self.free.sum())

    def full(self, th: np.ndarray) -> np.ndarray:
        """All parameters (d_all,) with the free ones set to ``th`` (d,)."""
        v = self.all0.copy()
        v[self.free] = th
        return v

    def pred(self, th: np.ndarray) -> tuple[np.ndarray, ...]:
        """Predictor matrices (F, G, C, D) of x(t+1) = F x(t) + G [u; y](t) at ``th``."""
        m = self.st.model(self.full(th))
        A, B, C, D, K = predictor_matrices(m, None if m.is_discrete else self.Ts)
        return A - K @ C, np.hstack([B - K @ D, K]), C, D

    def errors(self, th: np.ndarray) -> np.ndarray:
        """One-step prediction errors (N_total, p) of every record, stacked."""
        m = self.st.model(self.full(th))
        return np.vstack([prediction_errors(m, d.u, d.y, Ts=None if m.is_discrete else self.Ts) for d in self.recs])

    def jacobian(self, th: np.ndarray, W: np.ndarray) -> np.ndarray:
        """d(weighted errors)/d theta (N_total p, d) by the sensitivity equations."""
        hi = self.hi
        base = self.pred(th)
        F, G, C, D = base
        dmats = []
        for i in range(len(th)):
            h = 1e-6 * max(abs(th[i]), 1e-3 * (abs(th).max() or 1.0), 1e-12)
            step = th.copy()
            # forward difference, stepping away from a bound the parameter sits on
            if step[i] + h > hi[i]:
                h = -h
            step[i] += h
            dmats.append([(b - a) / h for a, b in zip(base, self.pred(step))])
        blocks = []
        for rec in self.recs:
            z = np.hstack([rec.u, rec.y])
            X = filter_states(F, G, z, self.x0)
            cols = []
            for dF, dG, dC, dD in dmats:
                dX = filter_states(F, np.hstack([dF, dG]), np.hstack([X, z]))
                de = -(dX @ C.T + X @ dC.T + rec.u @ dD.T)
                cols.append((de @ W.T).ravel())
            blocks.append(np.column_stack(cols))
        return np.vstack(blocks)

    def solve(self, th0: np.ndarray, W: np.ndarray, max_nfev: int | None) -> Any:
        """``least_squares`` (trust-region reflective, bounded) of the errors weighted by ``W`` from ``th0``.

        A trial point where the predictor fails or diverges gets a large constant residual (and a
        zero Jacobian), so the search steps back from it.
        """
        n_res = self.N_total * self.p
        penalty = 1e3 * np.sqrt(sum(float(np.sum(d.y ** 2)) for d in self.recs) + 1.0)

        def fun(th: np.ndarray) -> np.ndarray:
            try:
                r = (self.errors(th) @ W.T).ravel()
            except (ValueError, np.linalg.LinAlgError):
                return np.full(n_res, penalty)
            return r if np.all(np.isfinite(r)) else np.full(n_res, penalty)

        def jac(th: np.ndarray) -> np.ndarray:
            try:
                J = self.jacobian(th, W)
            except (ValueError, np.linalg.LinAlgError):
                return np.zeros((n_res, len(th)))
            return J if np.all(np.isfinite(J)) else np.zeros((n_res, len(th)))

        with np.errstate(all="ignore"):  # trial points may be unstable; they get the penalty
            return least_squares(fun, th0, jac=jac, bounds=(self.lo, self.hi), method="trf", x_scale="jac",
                                 max_nfev=max_nfev or 100 * (1 + self.d),
                                 xtol=1e-12, ftol=1e-12, gtol=1e-10)


def _initial_state(prob: _Problem) -> np.ndarray:
    """The free initial parameters, clipped into their bounds; raises when the predictor fails there."""
    st = prob.st
    th = np.clip(prob.all0[prob.free], prob.lo, prob.hi)
    with np.errstate(all="ignore"):
        try:
            e0 = prob.errors(th)
        except (ValueError, np.linalg.LinAlgError) as exc:
            raise IdentificationError(f"greyest: structure '{st.name}' fails at its initial parameters: "
                                      f"{exc}") from None
    if not np.all(np.isfinite(e0)):
        raise IdentificationError(
            f"greyest: structure '{st.name}': the predictor diverges at the initial parameters "
            f"{dict(zip(st.names, prob.all0.tolist()))}; give a stabilising initial guess"
        )
    return th


def _refine(prob: _Problem, th: np.ndarray, weighting: np.ndarray | None, max_nfev: int | None,
            say: Progress) -> tuple[Any, np.ndarray]:
    """The fit from ``th`` and its weighting W = L^-1: the given one, else the output variances'
    then the residual covariance's until its diagonal settles (several outputs)."""
    st = prob.st
    given = weighting if weighting is not None else st.output_covariance
    if given is not None:
        W = _whitener(given, "the given")
        say(f"greyest '{st.name}': fitting {prob.d} parameters with the given output weighting")
        return prob.solve(th, W, max_nfev), W
    y_all = np.vstack([d.y for d in prob.recs])
    W = _whitener(np.diag(np.var(y_all, axis=0) + 1e-300), "output-variance")
    say(f"greyest '{st.name}': first fit weighted by the output variances")
    sol = prob.solve(th, W, max_nfev)
    Lam_prev = None
    for _ in range(4 if prob.p > 1 else 0):   # re-weight until the residual covariance settles
        e = prob.errors(sol.x)
        Lam_w = e.T @ e / len(e)
        if Lam_prev is not None and np.all(np.abs(np.diag(Lam_w) / np.diag(Lam_prev) - 1) < 0.01):
            break
        W = _whitener(Lam_w, "residual-covariance")
        say(f"greyest '{st.name}': refit weighted by the residual covariance")
        sol = prob.solve(sol.x, W, max_nfev)
        Lam_prev = Lam_w
    return sol, W


def _result(prob: _Problem, sol: Any, W: np.ndarray, name: str | None, start: float,
            say: Progress) -> IdentResult:
    """The IdentResult of the fit ``sol``: std and covariance of the estimates, the residual
    covariance as noise variance, fit, criteria and the model's provenance."""
    st, recs, free = prob.st, prob.recs, prob.free
    theta = sol.x
    e = prob.errors(theta)
    r = sol.fun
    d = prob.d
    s2 = float(r @ r) / max(prob.N_total * prob.p - d, 1)
    J = prob.jacobian(theta, W)
    cov = s2 * np.linalg.pinv(J.T @ J)
    std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    Lam = e.T @ e / len(e)
    nv = Lam if st.domain == "discrete" else Lam * prob.Ts
    y_all = np.vstack([d_.y for d_ in recs])
    fit = fit_percent(y_all, y_all - e)
    names = [nm for nm, f in zip(st.names, free) if f]
    at_bound = [nm for nm, v, a, b in zip(names, theta, prob.lo, prob.hi) if np.isclose(v, a) or np.isclose(v, b)]
    elapsed = time.perf_counter() - start
    say(f"greyest '{st.name}': done in {elapsed:.2f} s, {sol.nfev} evaluations, fit {np.round(fit, 2).tolist()} %")
    inputs = st.inputs or [Signal(n, u) for n, u in zip(recs[0].input_names, recs[0].input_units)]
    outputs = st.outputs or [Signal(n, u) for n, u in zip(recs[0].output_names, recs[0].output_units)]
    provenance = {"method": "greyest", "structure": st.name, "data": [d_.name for d_ in recs],
                  "fit_percent_prediction": fit.tolist(), "fpe": fpe(e, d), "mse": np.mean(e ** 2, axis=0).tolist()}
    model_name = name or st.name
    std_all = np.full(len(prob.all0), np.nan)
    std_all[free] = std

    def rebuild(th_free: np.ndarray) -> StateSpaceModel:
        m = st.model(prob.full(np.asarray(th_free, dtype=float).reshape(d)), noise_variance=nv, name=model_name)
        return m.with_changes(inputs=inputs, outputs=outputs, provenance=dict(provenance))

    model = rebuild(theta)
    for prm, s in zip(model.parameters, std_all):
        prm.std = None if np.isnan(s) else float(s)
    criteria = {"fit_percent_prediction": fit.tolist(), "fpe": fpe(e, d), "aic": aic(e, d),
                "weighting": np.linalg.inv(W.T @ W).tolist(), "residual_covariance": Lam.tolist(),
                "s2": s2, "nfev": int(sol.nfev), "status": sol.message, "seconds": elapsed,
                "at_bounds": at_bound}
    return IdentResult(model=model, theta=theta, theta_names=names, covariance=cov,
                       rebuild=rebuild, residuals=e, criteria=criteria)


def greyest(data: IOData | Sequence[IOData], structure: GreyStructure | str,
            weighting: np.ndarray | None = None, max_nfev: int | None = None,
            progress: Progress | None = None, name: str | None = None) -> IdentResult:
    """Estimate the free parameters of ``structure`` on ``data`` (one record or a list, same Ts).

    ``structure``: a GreyStructure, a registered name or ``"module:function"`` (its factory
    gets ``data`` when it takes it, for data-based initial guesses).

    Returns an IdentResult whose model carries the estimates with their std, K, the residual
    covariance as noise_variance (a spectral density, x Ts, for continuous structures), the
    fixed x0, and ``rebuild(theta_free)``.
    """
    recs = _records(data)
    st = resolve_structure(structure, data=recs)
    say = progress or (lambda _msg: None)
    prob = _Problem.of(st, recs)
    start = time.perf_counter()
    th = _initial_state(prob)
    sol, W = _refine(prob, th, weighting, max_nfev, say)
    return _result(prob, sol, W, name, start, say)
