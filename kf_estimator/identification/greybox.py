"""Grey-box identification (MATLAB ``idgrey`` + ``greyest``): bounded prediction-error fit.

A :class:`GreyStructure` holds named scalar parameters (initial value, min, max, fixed; the
project's :class:`~kf_estimator.model.statespace.Parameter`) and a function of them, by name,
returning either

* ``(A, B, C, D, K)``: the innovations form directly, or
* ``(A, B, C, D, Rw, Ry)``: process noise covariance Rw (n, n, entering every state) and
  measurement noise covariance Ry (p, p); K is then the stationary Kalman gain
  (CARE via ``care_design`` for continuous structures; DARE via ``dare_design`` for
  discrete ones), and K = 0 when ``norm(Rw, inf) < 1e-12`` (MATLAB's robot-arm ODE file).

:func:`greyest` minimises the weighted one-step prediction errors
``sum_t |L^-1 e(t)|^2`` (``Lambda = L L'``) of the innovations predictor
(:func:`kf_estimator.identification.simulate.residuals`; continuous structures are sampled at
the data's Ts) over the free parameters with ``scipy.optimize.least_squares`` (trust-region
reflective, bounds respected). Lambda is the ``weighting`` argument, else the structure's
``output_covariance``, else estimated: a first fit weighted by the output variances, then
refits weighted by the residual covariance until its diagonal changes by < 1 % (at most 4;
the maximum-likelihood / det criterion for several outputs). The Jacobian is exact up to the matrices: d(predictor matrices)/d theta by forward
differences of the (cheap) matrix function, then the predictor's sensitivity equations
``dx(t+1) = F dx(t) + dF x(t) + dG z(t)`` run with the same linear filter as the predictor
(plain finite differences of the simulated errors fail when poles sit close to z = 1).
Parameter covariance ``s^2 (J'J)^-1`` from the Jacobian of the weighted errors with
``s^2 = |r|^2 / (N p - d)``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
from scipy.optimize import least_squares

from ..data.dataset import IOData
from ..estimators.design import care_design, dare_design
from ..model.statespace import Parameter, Signal, StateSpaceModel
from .errors import IdentificationError
from .metrics import aic, fit_percent, fpe
from .result import IdentResult
from .simulate import filter_states, predictor_matrices
from .simulate import residuals as prediction_errors

Matrices = tuple[np.ndarray, ...]
Progress = Callable[[str], None]


@dataclass
class GreyStructure:
    """A parameterised linear model (see module docstring).

    name               registry name / model name
    parameters         initial guesses with bounds and fixed flags (order = theta order)
    matrices           {parameter name: value} -> (A, B, C, D, K) or (A, B, C, D, Rw, Ry)
    domain             "continuous" or "discrete"
    Ts                 sample time in seconds (discrete structures only)
    x0                 fixed initial state (n,), zeros when None
    output_covariance  (p, p) prediction-error weighting Lambda, estimated when None
    inputs, outputs    signal names / units of the model
    """

    name: str
    parameters: list[Parameter]
    matrices: Callable[[dict[str, float]], Matrices]
    domain: str = "continuous"
    Ts: float | None = None
    x0: np.ndarray | None = None
    output_covariance: np.ndarray | None = None
    inputs: list[Signal] = field(default_factory=list)
    outputs: list[Signal] = field(default_factory=list)
    description: str = ""

    def __post_init__(self) -> None:
        if self.domain not in ("continuous", "discrete"):
            raise IdentificationError(f"grey structure '{self.name}': domain must be 'continuous' or 'discrete', found {self.domain!r}")
        if self.domain == "discrete" and not (self.Ts and self.Ts > 0):
            raise IdentificationError(f"grey structure '{self.name}': a discrete structure needs Ts > 0 seconds, found {self.Ts!r}")
        if self.domain == "continuous":
            self.Ts = None
        names = [p.name for p in self.parameters]
        if len(set(names)) != len(names):
            raise IdentificationError(f"grey structure '{self.name}': duplicate parameter names in {names}")
        for p in self.parameters:
            if not (p.min <= p.value <= p.max):
                raise IdentificationError(
                    f"grey structure '{self.name}': parameter '{p.name}' initial value {p.value} outside [{p.min}, {p.max}]"
                )

    @property
    def names(self) -> list[str]:
        """All parameter names."""
        return [p.name for p in self.parameters]

    @property
    def free(self) -> np.ndarray:
        """Boolean mask (d_all,) of the parameters to estimate."""
        return np.array([not p.fixed for p in self.parameters], dtype=bool)

    def values(self) -> np.ndarray:
        """Initial values of all parameters (d_all,)."""
        return np.array([p.value for p in self.parameters], dtype=float)

    def model(self, values: np.ndarray, noise_variance: np.ndarray | None = None,
              name: str | None = None) -> StateSpaceModel:
        """The innovations-form model at all-parameter vector ``values`` (d_all,)."""
        mats = self.matrices(dict(zip(self.names, (float(v) for v in values))))
        if len(mats) == 5:
            A, B, C, D, K = (np.atleast_2d(np.asarray(m, dtype=float)) for m in mats)
            nv = np.eye(C.shape[0]) if noise_variance is None else noise_variance
        elif len(mats) == 6:
            A, B, C, D, Rw, Ry = (np.atleast_2d(np.asarray(m, dtype=float)) for m in mats)
            K, nv_design = kalman_innovations(A, C, Rw, Ry, self.domain)
            nv = nv_design if noise_variance is None else noise_variance
        else:
            raise IdentificationError(
                f"grey structure '{self.name}': matrices() must return (A, B, C, D, K) or "
                f"(A, B, C, D, Rw, Ry), found a tuple of {len(mats)}"
            )
        params = [Parameter(p.name, float(v), None, p.min, p.max, p.fixed) for p, v in zip(self.parameters, values)]
        return StateSpaceModel(A=A, B=B, C=C, D=D, Ts=self.Ts, K=K, noise_variance=nv,
                               x0=None if self.x0 is None else np.asarray(self.x0, dtype=float),
                               inputs=list(self.inputs), outputs=list(self.outputs),
                               name=name or self.name, parameters=params)


def kalman_innovations(A: np.ndarray, C: np.ndarray, Rw: np.ndarray, Ry: np.ndarray,
                       domain: str) -> tuple[np.ndarray, np.ndarray]:
    """(K (n, p), innovation covariance (p, p)) of the stationary Kalman filter for noise Rw, Ry.

    Continuous: K = P C' Ry^-1 from the CARE (:func:`~kf_estimator.estimators.design.care_design`),
    innovation spectral density Ry. Discrete: predictor gain K = A P C' (C P C' + Ry)^-1 from the
    DARE (:func:`~kf_estimator.estimators.design.dare_design`), innovation covariance C P C' + Ry.
    K = 0 when norm(Rw, inf) < 1e-12.
    """
    n, p = A.shape[0], C.shape[0]
    if np.max(np.abs(Rw)) < 1e-12:
        return np.zeros((n, p)), Ry.copy()
    if domain == "continuous":
        return care_design(A, C, np.eye(n), Rw, Ry).predictor_gain, Ry.copy()
    design = dare_design(A, C, np.eye(n), Rw, Ry)
    return design.predictor_gain, design.S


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
                f"greyest: structure '{structure.name}' is discrete with Ts = {structure.Ts} s, data '{d.name}' has Ts = {d.Ts} s"
            )


def _whitener(Lam: np.ndarray, what: str) -> np.ndarray:
    """L^-1 with Lambda = L L' (raises naming the weighting when Lambda is not positive definite)."""
    Lam = np.atleast_2d(np.asarray(Lam, dtype=float))
    try:
        return np.linalg.inv(np.linalg.cholesky(0.5 * (Lam + Lam.T)))
    except np.linalg.LinAlgError:
        raise IdentificationError(f"greyest: {what} weighting {Lam.tolist()} is not positive definite") from None


def resolve_structure(structure: GreyStructure | str, data: object = None, **options: object) -> GreyStructure:
    """A GreyStructure from itself, a registered name or ``"module:function"`` (called with
    options, and with ``data`` when the factory takes it)."""
    if isinstance(structure, GreyStructure):
        return structure
    from .structures import get_structure
    return get_structure(structure, data=data, **options)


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
    all0 = st.values()
    free = st.free
    if not free.any():
        raise IdentificationError(f"greyest: structure '{st.name}' has no free parameters (all fixed)")
    lo = np.array([p.min for p in st.parameters])[free]
    hi = np.array([p.max for p in st.parameters])[free]
    model0 = st.model(all0)
    _check_sizes(st, model0, recs)
    Ts = recs[0].Ts
    p = model0.p
    N_total = sum(d.N for d in recs)

    def full(th: np.ndarray) -> np.ndarray:
        v = all0.copy()
        v[free] = th
        return v

    def pred(th: np.ndarray) -> tuple[np.ndarray, ...]:
        m = st.model(full(th))
        A, B, C, D, K = predictor_matrices(m, None if m.is_discrete else Ts)
        return A - K @ C, np.hstack([B - K @ D, K]), C, D

    x0 = np.zeros(model0.n) if st.x0 is None else np.asarray(st.x0, dtype=float)

    def jacobian(th: np.ndarray, W: np.ndarray) -> np.ndarray:
        """d(weighted errors)/d theta (N_total p, d) by the sensitivity equations."""
        base = pred(th)
        F, G, C, D = base
        dmats = []
        for i in range(len(th)):
            h = 1e-6 * max(abs(th[i]), 1e-3 * (abs(th).max() or 1.0), 1e-12)
            step = th.copy()
            # forward difference, stepping away from a bound the parameter sits on
            if step[i] + h > hi[i]:
                h = -h
            step[i] += h
            dmats.append([(b - a) / h for a, b in zip(base, pred(step))])
        blocks = []
        for rec in recs:
            z = np.hstack([rec.u, rec.y])
            X = filter_states(F, G, z, x0)
            cols = []
            for dF, dG, dC, dD in dmats:
                dX = filter_states(F, np.hstack([dF, dG]), np.hstack([X, z]))
                de = -(dX @ C.T + X @ dC.T + rec.u @ dD.T)
                cols.append((de @ W.T).ravel())
            blocks.append(np.column_stack(cols))
        return np.vstack(blocks)

    def errors(th: np.ndarray) -> np.ndarray:
        m = st.model(full(th))
        return np.vstack([prediction_errors(m, d.u, d.y, Ts=None if m.is_discrete else Ts) for d in recs])

    penalty = 1e3 * np.sqrt(sum(float(np.sum(d.y ** 2)) for d in recs) + 1.0)

    def run(th0: np.ndarray, W: np.ndarray) -> object:
        def fun(th: np.ndarray) -> np.ndarray:
            try:
                r = (errors(th) @ W.T).ravel()
            except (ValueError, np.linalg.LinAlgError):
                return np.full(N_total * p, penalty)
            return r if np.all(np.isfinite(r)) else np.full(N_total * p, penalty)
        def jac(th: np.ndarray) -> np.ndarray:
            try:
                J = jacobian(th, W)
            except (ValueError, np.linalg.LinAlgError):
                return np.zeros((N_total * p, len(th)))
            return J if np.all(np.isfinite(J)) else np.zeros((N_total * p, len(th)))
        with np.errstate(all="ignore"):  # trial points may be unstable; they get the penalty
            return least_squares(fun, th0, jac=jac, bounds=(lo, hi), method="trf", x_scale="jac",
                                 max_nfev=max_nfev or 100 * (1 + int(free.sum())),
                                 xtol=1e-12, ftol=1e-12, gtol=1e-10)

    start = time.perf_counter()
    th = np.clip(all0[free], lo, hi)
    with np.errstate(all="ignore"):
        try:
            e0 = errors(th)
        except (ValueError, np.linalg.LinAlgError) as exc:
            raise IdentificationError(f"greyest: structure '{st.name}' fails at its initial parameters: {exc}") from None
    if not np.all(np.isfinite(e0)):
        raise IdentificationError(
            f"greyest: structure '{st.name}': the predictor diverges at the initial parameters "
            f"{dict(zip(st.names, all0.tolist()))}; give a stabilising initial guess"
        )
    given = weighting if weighting is not None else st.output_covariance
    if given is not None:
        W = _whitener(given, "the given")
        say(f"greyest '{st.name}': fitting {int(free.sum())} parameters with the given output weighting")
        sol = run(th, W)
    else:
        y_all = np.vstack([d.y for d in recs])
        W = _whitener(np.diag(np.var(y_all, axis=0) + 1e-300), "output-variance")
        say(f"greyest '{st.name}': first fit weighted by the output variances")
        sol = run(th, W)
        Lam_prev = None
        for _ in range(4 if p > 1 else 0):   # re-weight until the residual covariance settles
            e = errors(sol.x)
            Lam_w = e.T @ e / len(e)
            if Lam_prev is not None and np.all(np.abs(np.diag(Lam_w) / np.diag(Lam_prev) - 1) < 0.01):
                break
            W = _whitener(Lam_w, "residual-covariance")
            say(f"greyest '{st.name}': refit weighted by the residual covariance")
            sol = run(sol.x, W)
            Lam_prev = Lam_w
    theta = sol.x
    e = errors(theta)
    r = sol.fun
    d = int(free.sum())
    s2 = float(r @ r) / max(N_total * p - d, 1)
    J = jacobian(theta, W)
    cov = s2 * np.linalg.pinv(J.T @ J)
    std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    Lam = e.T @ e / len(e)
    nv = Lam if st.domain == "discrete" else Lam * Ts
    y_all = np.vstack([d_.y for d_ in recs])
    fit = fit_percent(y_all, y_all - e)
    names = [nm for nm, f in zip(st.names, free) if f]
    at_bound = [nm for nm, v, a, b in zip(names, theta, lo, hi) if np.isclose(v, a) or np.isclose(v, b)]
    elapsed = time.perf_counter() - start
    say(f"greyest '{st.name}': done in {elapsed:.2f} s, {sol.nfev} evaluations, fit {np.round(fit, 2).tolist()} %")
    inputs = st.inputs or [Signal(n, u) for n, u in zip(recs[0].input_names, recs[0].input_units)]
    outputs = st.outputs or [Signal(n, u) for n, u in zip(recs[0].output_names, recs[0].output_units)]
    provenance = {"method": "greyest", "structure": st.name, "data": [d_.name for d_ in recs],
                  "fit_percent_prediction": fit.tolist(), "fpe": fpe(e, d), "mse": np.mean(e ** 2, axis=0).tolist()}
    model_name = name or st.name
    std_all = np.full(len(all0), np.nan)
    std_all[free] = std

    def rebuild(th_free: np.ndarray) -> StateSpaceModel:
        m = st.model(full(np.asarray(th_free, dtype=float).reshape(d)), noise_variance=nv, name=model_name)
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
