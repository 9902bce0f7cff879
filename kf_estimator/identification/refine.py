"""The refinement recipes of :func:`~kf_estimator.identification.ssest.ssest`: one candidate model
of one order from its subspace estimate.

Kinds (MATLAB ``ssestOptions`` Focus, plus the subspace estimate itself):

* ``"subspace"`` -- the CVA estimate as it is;
* ``"prediction"`` -- PEM of all of (A, B, C, D, K) on the one-step prediction errors (the
  determinant criterion for several outputs, :mod:`.pem_ss`);
* ``"simulation"`` -- output-error PEM (K held at 0, so the predictor is the simulator), then a
  separate noise model (Box-Jenkins structure in state space, Ljung 1999 sec. 4.2): the
  simulation errors v = y - G u are described by a time-series innovations model
  (CVA without inputs, order 0..n_noise_max by AIC, Ljung sec. 16.4) refined by PEM on its
  one-step prediction errors (the plant held, :func:`refine_noise_model`), and the model is the
  block-diagonal join A = diag(A_G, A_H), B = [B_G; 0], C = [C_G C_H], K = [0; K_H]: its
  simulation is that of G and its one-step predictor is G's plus the noise model's. Continuous
  models, and calls with ``noise_max = 0`` (a single order asked for: the state dimension is
  that order), keep one state vector: K is fitted with (A, B, C, D) held instead.

A refined model is kept only if it lowers its focus criterion below the subspace start's, and
an unstable optimum from a stable start is refused (both said in ``notes``).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from ..data.dataset import IOData
from ..linalg import sym
from ..model.statespace import StateSpaceModel
from . import metrics
from .errors import IdentificationError
from .innovations import InnovationsForm
from .pem_ss import PemFit, PemOptions, d2c, pem
from .simulate import estimate_initial_state, residuals, simulate
from .subspace import Subspace, SubspaceModel

KINDS = ("subspace", "prediction", "simulation")
#: future / past horizons of the noise model's time-series subspace step (at least this)
NOISE_HORIZON = 10


@dataclass
class Fitted(InnovationsForm):
    """One refined candidate: matrices in the model's own time (continuous per second, Ts None),
    one-step residuals E (N, p) and initial state x0 (n,) on the data it was fitted to,
    parameter vector / covariance of the PEM (None without PEM), and what was done."""

    Ts: float | None
    kind: str
    method: str
    residuals: np.ndarray
    x0: np.ndarray
    fit: PemFit | None = None
    noise_order: int = 0
    pem: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    @property
    def mats(self) -> tuple[np.ndarray, ...]:
        """(A, B, C, D, K, noise_variance)."""
        return self.A, self.B, self.C, self.D, self.K, self.noise_variance


def is_stable(A: np.ndarray, continuous: bool) -> bool:
    """All poles of A inside the unit circle (discrete) or in the open left half-plane (continuous)."""
    lam = np.linalg.eigvals(A) if A.size else np.zeros(0)
    return bool(np.all(lam.real < 0)) if continuous else bool(np.all(np.abs(lam) < 1))


def _ss(mats: tuple, Ts: float | None) -> StateSpaceModel:
    A, B, C, D, K, Lam = mats
    return StateSpaceModel(A=A, B=B, C=C, D=D, Ts=Ts, K=K, noise_variance=sym(Lam))


def one_step(mats: tuple, Ts_model: float | None, data: IOData, estimate_x0: bool) -> tuple[np.ndarray, np.ndarray]:
    """(E (N, p), x0 (n,)): one-step prediction errors on data, x0 by least squares when asked
    (each output weighted by the inverse of its spread, as in ``compare`` and in the PEM's scaled
    outputs: :func:`~kf_estimator.identification.simulate.estimate_initial_state`)."""
    model = _ss(mats, Ts_model)
    Ts = None if Ts_model is not None else data.Ts
    x0 = np.zeros(model.n)
    if estimate_x0 and model.n:
        x0 = estimate_initial_state(model, data.u, data.y, 1, Ts=Ts)
    return residuals(model, data.u, data.y, x0=x0, Ts=Ts), x0


def _pem_run(start: tuple, discrete_start: tuple, data: IOData, opts: PemOptions) -> tuple[PemFit, PemFit | None]:
    """(fit, warm): PEM of ``start`` in ``opts.domain``; continuous models from a discrete warm
    start (``warm``: the PEM of ``discrete_start``; None when not used or when its inverse-ZOH
    image fails)."""
    Ts, warm, pem_start = data.Ts, None, start
    if opts.domain == "continuous":
        # the discrete PEM (no sampling, no Riccati equation per evaluation) first; its
        # inverse-ZOH image then starts the continuous PEM near its optimum (few iterations)
        warm = pem(*discrete_start[:5], data.u, data.y, Ts, replace(opts, domain="discrete"),
                   noise_variance=discrete_start[5])
        try:
            wAc, wBc, wKc, _ = d2c(warm.A, warm.B, warm.K, Ts)
        except IdentificationError:
            warm = None
        else:
            pem_start = (wAc, wBc, warm.C, warm.D, wKc, warm.noise_variance * Ts)
    try:
        fit = pem(*pem_start[:5], data.u, data.y, Ts, opts, noise_variance=pem_start[5])
    except IdentificationError:  # the warm start's sampled predictor is unstable: cold start
        if warm is None:
            raise
        warm = None
        fit = pem(*start[:5], data.u, data.y, Ts, opts, noise_variance=start[5])
    return fit, warm


def _pem_info(fit: PemFit, warm: PemFit | None, opts: PemOptions) -> dict:
    return {"iterations": fit.nfev, "evaluations": fit.evaluations, "passes": fit.passes,
            "message": fit.message, "max_iterations": opts.max_iterations, "budget_seconds": opts.budget_seconds,
            "stopped_at_budget": fit.budget_hit or bool(warm is not None and warm.budget_hit),
            "discrete_warm_start_evaluations": None if warm is None else warm.evaluations}


def noise_model(v: np.ndarray, n_max: int) -> tuple[tuple[np.ndarray, ...], int, list[dict]]:
    """((A_H, C_H, K_H, Lam), order, rows): time-series innovations model of v (N, p) of order
    0..n_max with the lowest AIC (d = 2 n p parameters; order 0 is white noise, Lam = cov v)."""
    N, p = v.shape
    vc = v - v.mean(axis=0)
    lam0 = vc.T @ vc / N
    best = (metrics.aic(vc, 0), 0, (np.zeros((0, 0)), np.zeros((p, 0)), np.zeros((0, p)), lam0))
    rows = [{"order": 0, "aic": best[0]}]
    r = max(NOISE_HORIZON, n_max + 1)
    try:
        sub = Subspace(np.zeros((N, 0)), v, (r, r, 0))
    except IdentificationError:
        return best[2], 0, rows
    for n in range(1, min(n_max, sub.max_order) + 1):
        me = sub.model(n)
        E, _ = one_step((me.A, me.B, me.C, me.D, me.K, me.noise_variance), 1.0, IOData(u=np.zeros((N, 0)), y=v,
                                                                                            Ts=1.0), False)
        a = metrics.aic(E, 2 * n * p)
        rows.append({"order": n, "aic": a})
        if np.isfinite(a) and a < best[0] and is_stable(me.A - me.K @ me.C, False):
            best = (a, n, (me.A, me.C, me.K, me.noise_variance))
    return best[2], best[1], rows


def refine_noise_model(H: tuple, v: np.ndarray, opts: PemOptions) -> tuple[tuple[np.ndarray, ...], dict]:
    """(H, info): the noise model H = (A_H, C_H, K_H, Lam) refined by PEM on the one-step
    prediction errors of the time series v (N, p) -- the Box-Jenkins noise part estimated by
    prediction-error minimisation with the plant held (the block-diagonal join's one-step errors
    are the noise model's errors on v). Its poles may lie near the unit circle (an integrating
    disturbance): the simulation uses the plant only. Kept only if it lowers det(E'E/N)."""
    AH, CH, KH, Lam = H
    nh, p = AH.shape[0], v.shape[1]
    if nh == 0:
        return H, {}
    N = len(v)
    u0 = np.zeros((N, 0))
    try:
        # zero initial state: v starts from the plant's fitted initial state, the noise model's
        # predictor is stable (its start transient decays), and the joined model's initial state
        # is estimated afterwards; no least-squares x0 inside every evaluation
        fit = pem(AH, np.zeros((nh, 0)), CH, np.zeros((p, 0)), KH, u0, v, 1.0,
                  replace(opts, domain="discrete", feedthrough=False, fixed=(), initial_state="zero"),
                  noise_variance=Lam)
    except IdentificationError:
        return H, {"noise_model_pem": "start predictor unstable: subspace noise model kept"}
    E0, _ = one_step((AH, np.zeros((nh, 0)), CH, np.zeros((p, 0)), KH, Lam), 1.0, IOData(u=u0, y=v, Ts=1.0), False)
    info = {"noise_model_evaluations": fit.evaluations}
    if metrics.loss_function(fit.residuals) < metrics.loss_function(E0):
        info["noise_model_pem"] = "refined"
        return (fit.A, fit.C, fit.K, fit.noise_variance), info
    info["noise_model_pem"] = "did not improve: subspace noise model kept"
    return H, info


def join_noise_model(G: tuple, H: tuple) -> tuple[np.ndarray, ...]:
    """(A, B, C, D, K, Lam) of G = (A, B, C, D) with the noise model H = (A_H, C_H, K_H, Lam)
    in block-diagonal form (see module docstring)."""
    A, B, C, D = G
    AH, CH, KH, Lam = H
    n, nh, m, p = A.shape[0], AH.shape[0], B.shape[1], C.shape[0]
    Aj = np.zeros((n + nh, n + nh))
    Aj[:n, :n], Aj[n:, n:] = A, AH
    Bj = np.vstack([B, np.zeros((nh, m))])
    Cj = np.hstack([C, CH])
    Kj = np.vstack([np.zeros((n, p)), KH])
    return Aj, Bj, Cj, D, Kj, Lam


def fit_candidate(data: IOData, sm: SubspaceModel, kind: str, opts: PemOptions, noise_max: int,
                  say: Callable[[str], None] | None = None) -> Fitted:
    """The ``kind`` candidate (see module docstring) of the subspace estimate ``sm`` on ``data``.

    ``opts`` carries the domain, feedthrough, initial state ("zero" / "estimate") and the PEM's
    iteration bounds; ``noise_max`` bounds the order of the simulation candidate's noise model
    (0: no separate noise model, K fitted with A, B, C, D held).
    """
    if kind not in KINDS:
        raise IdentificationError(f"candidate kind must be one of {KINDS}, found {kind!r}")
    cont = opts.domain == "continuous"
    Ts = data.Ts
    notes = list(sm.notes)
    disc = (sm.A, sm.B, sm.C, sm.D, sm.K, sm.noise_variance)
    if cont:
        Ac, Bc, Kc, dnotes = d2c(sm.A, sm.B, sm.K, Ts)
        notes += dnotes
        start, model_ts = (Ac, Bc, sm.C, sm.D, Kc, sm.noise_variance * Ts), None
    else:
        start, model_ts = disc, Ts
    est_x0 = opts.initial_state == "estimate"
    E0, x00 = one_step(start, model_ts, data, est_x0)
    base = Fitted(*start, Ts=model_ts, kind="subspace", method="CVA subspace", residuals=E0, x0=x00, notes=notes)
    if kind == "subspace":
        return base
    if kind == "prediction":
        return _prediction(base, disc, data, opts)
    return _simulation(base, disc, data, opts, noise_max)


def _keep(fit: PemFit, start_A: np.ndarray, start_E: np.ndarray, cont: bool, notes: list[str]) -> bool:
    keep = metrics.loss_function(fit.residuals) <= metrics.loss_function(start_E) * (1 + 1e-9)
    if keep and not is_stable(fit.A, cont) and is_stable(start_A, cont):
        notes.append("PEM optimum unstable: the stable subspace estimate is kept")
        return False
    return keep


def _prediction(base: Fitted, disc: tuple, data: IOData, opts: PemOptions) -> Fitted:
    cont = opts.domain == "continuous"
    fit, warm = _pem_run(base.mats, disc, data, replace(opts, fixed=()))
    notes = base.notes + [nt for nt in (warm.notes if warm else []) + fit.notes if "stopped at budget" in nt]
    info = _pem_info(fit, warm, opts)
    if not _keep(fit, base.A, base.residuals, cont, notes):
        notes.append("PEM did not improve the prediction error: subspace estimate kept")
        return replace(base, kind="prediction", notes=notes, pem=info)
    notes += [nt for nt in fit.notes if "stopped at budget" not in nt]
    return Fitted(fit.A, fit.B, fit.C, fit.D, fit.K, fit.noise_variance, base.Ts, "prediction",
                  "CVA subspace + PEM", fit.residuals, fit.x0, fit=fit, pem=info, notes=notes)


def _simulation(base: Fitted, disc: tuple, data: IOData, opts: PemOptions, noise_max: int) -> Fitted:
    cont = opts.domain == "continuous"
    Ts = data.Ts
    est_x0 = opts.initial_state == "estimate"
    zero_k = lambda mats: mats[:4] + (np.zeros_like(mats[4]), mats[5])  # noqa: E731
    E_sim0, _ = one_step(zero_k(base.mats), base.Ts, data, est_x0)  # the start's simulation errors
    fit, warm = _pem_run(zero_k(base.mats), zero_k(disc), data, replace(opts, fixed=("K",)))
    notes = base.notes + [nt for nt in (warm.notes if warm else []) + fit.notes if "stopped at budget" in nt]
    info = _pem_info(fit, warm, opts)
    keep = _keep(fit, base.A, E_sim0, cont, notes)
    if keep:
        notes += [nt for nt in fit.notes if "stopped at budget" not in nt]
        G, method = (fit.A, fit.B, fit.C, fit.D), "CVA subspace + PEM (simulation focus)"
    else:
        notes.append("PEM did not improve the simulation error: subspace estimate kept")
        G, method = base.mats[:4], "CVA subspace"
    if cont or noise_max < 1:
        # one state vector: K for the kept (A, B, C, D), by PEM with those held
        nfit = pem(*G, np.zeros_like(base.K), data.u, data.y, Ts, replace(opts, fixed=("A", "B", "C", "D")),
                   noise_variance=base.noise_variance)
        info["noise_model_evaluations"] = nfit.evaluations
        return Fitted(nfit.A, nfit.B, nfit.C, nfit.D, nfit.K, nfit.noise_variance, base.Ts, "simulation", method,
                      nfit.residuals, nfit.x0, fit=_with_plant_covariance(nfit, fit) if keep else None,
                      pem=info, notes=notes)
    # noise model of the simulation errors (from the same initial-state choice as the OE fit)
    ysim_model = _ss(G + (np.zeros((G[0].shape[0], data.p)), np.eye(data.p)), Ts)
    x0 = estimate_initial_state(ysim_model, data.u, data.y) if est_x0 else None
    v = data.y - simulate(ysim_model, data.u, x0=x0)
    H, nh, rows = noise_model(v, noise_max)
    H, hinfo = refine_noise_model(H, v, opts)
    info.update(hinfo)
    joined = join_noise_model(G, H)
    E, x0j = one_step(joined, Ts, data, est_x0)
    info["noise_model_order"], info["noise_model_aic"] = nh, rows
    lam = E.T @ E / len(E)
    return Fitted(*joined[:5], lam, Ts, "simulation", method, E, x0j,
                  fit=fit if keep else None, noise_order=nh, pem=info, notes=notes)



def _with_plant_covariance(nfit: PemFit, oe: PemFit) -> PemFit:
    """``nfit`` (K fitted with A, B, C, D held at the output-error fit ``oe``) carrying the
    covariance of ``oe``'s plant parameters, mapped into ``nfit``'s state basis (K known)."""
    T = nfit.state_transform
    Ti = np.linalg.inv(T)
    n, m, p = nfit.A.shape[0], nfit.B.shape[1], nfit.C.shape[0]
    # row-major vec: vec(T A Ti) = (T kron Ti') vec(A), vec(T B) = (T kron I) vec(B), vec(C Ti) = (I kron Ti') vec(C)
    blocks = {"A": np.kron(T, Ti.T), "B": np.kron(T, np.eye(m)), "C": np.kron(np.eye(p), Ti.T),
              "K": np.zeros((n * p, n * p)), "D": np.eye(p * m)}
    with_d = len(oe.theta) > n * (n + m + 2 * p)
    sizes = [("A", n * n), ("B", n * m), ("C", p * n), ("K", n * p)] + ([("D", p * m)] if with_d else [])
    M = np.zeros((len(oe.theta), len(oe.theta)))
    i = 0
    for name, size in sizes:
        M[i:i + size, i:i + size] = blocks[name]
        i += size
    cov = M @ oe.covariance @ M.T
    return replace(nfit, covariance=sym(cov))
