"""SISO polynomial models ARX / ARMAX / OE / BJ by least squares and prediction-error minimisation.

Model (q^-1 = one sample delay, see :mod:`kf_estimator.identification.polyss`)::

    A(q) y(t) = B(q)/F(q) u(t) + C(q)/D(q) e(t)

Orders follow MATLAB: ``arx [na nb nk]``, ``armax [na nb nc nk]``, ``oe [nb nf nk]``,
``bj [nb nc nd nf nk]``; ``nk`` is the input delay in samples, B has ``nb`` free coefficients
multiplying ``u(t-nk) .. u(t-nk-nb+1)``.

Estimation: ARX is linear least squares on the zero-initial-condition regression (exactly the
prediction-error criterion). ARMAX, OE and BJ minimise the sum of squared one-step prediction
errors ``e = D/C (A y - B/F u)`` (zero initial conditions, ``scipy.optimize.least_squares``,
Levenberg-Marquardt with the analytic gradient) from a linear start: Hannan-Rissanen for ARMAX,
ARX for OE, OE followed by Hannan-Rissanen on the output error for BJ. Roots of C and F
outside the unit circle are reflected inside before the search. Parameter covariance
``lambda (J'J)^-1`` with ``lambda = e'e / (N - d)``.

Several experiments (a list of IOData with one Ts) are fitted jointly, each from rest.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import lfilter

from ..data.dataset import IOData
from ..model.statespace import Parameter, Signal, StateSpaceModel
from .errors import IdentificationError
from .metrics import aic, fit_percent, fpe, loss_function
from .polyss import Polynomials, poly_to_ss
from .result import IdentResult

METHODS = {"arx": ("na", "nb", "nk"), "armax": ("na", "nb", "nc", "nk"),
           "oe": ("nb", "nf", "nk"), "bj": ("nb", "nc", "nd", "nf", "nk")}
Progress = Callable[[str], None]


@dataclass(frozen=True)
class Orders:
    """Polynomial orders (numbers of free coefficients) and the input delay nk (samples)."""

    na: int = 0
    nb: int = 0
    nc: int = 0
    nd: int = 0
    nf: int = 0
    nk: int = 0


def parse_orders(method: str, orders: Sequence[int]) -> Orders:
    """Orders from MATLAB's order vector for ``method``; raises IdentificationError naming the problem."""
    if method not in METHODS:
        raise IdentificationError(f"polynomial method: expected one of {sorted(METHODS)}, found {method!r}")
    names = METHODS[method]
    values = list(orders)
    if len(values) != len(names) or not all(isinstance(v, (int, np.integer)) and v >= 0 for v in values):
        raise IdentificationError(
            f"{method} orders: expected {len(names)} non-negative integers [{' '.join(names)}], found {orders!r}"
        )
    o = Orders(**dict(zip(names, (int(v) for v in values))))
    if o.nb < 1:
        raise IdentificationError(f"{method} orders: nb must be >= 1 (at least one input coefficient), found {o.nb}")
    return o


def _shift(x: np.ndarray, k: int) -> np.ndarray:
    """x delayed by k samples with zeros shifted in."""
    if k == 0:
        return x
    out = np.zeros_like(x)
    out[k:] = x[:-k] if k < len(x) else 0.0
    return out


class _Layout:
    """theta = [a1..a_na, b1..b_nb, c1..c_nc, d1..d_nd, f1..f_nf] (MATLAB ``getpvec`` order)."""

    def __init__(self, o: Orders) -> None:
        self.o = o
        sizes = [("a", o.na), ("b", o.nb), ("c", o.nc), ("d", o.nd), ("f", o.nf)]
        self.slices: dict[str, slice] = {}
        start = 0
        for key, size in sizes:
            self.slices[key] = slice(start, start + size)
            start += size
        self.d = start
        self.names = [f"{key}{i + 1}" for key, size in sizes for i in range(size)]

    def polys(self, theta: np.ndarray, Ts: float) -> Polynomials:
        s, o = self.slices, self.o
        return Polynomials(
            A=np.r_[1.0, theta[s["a"]]], B=np.r_[np.zeros(o.nk), theta[s["b"]]],
            C=np.r_[1.0, theta[s["c"]]], D=np.r_[1.0, theta[s["d"]]], F=np.r_[1.0, theta[s["f"]]],
            Ts=Ts, nk=o.nk,
        )

    def theta(self, p: Polynomials) -> np.ndarray:
        o = self.o
        return np.r_[p.A[1:1 + o.na], p.B[o.nk:o.nk + o.nb], p.C[1:1 + o.nc], p.D[1:1 + o.nd], p.F[1:1 + o.nf]]


def _stable(p: np.ndarray) -> np.ndarray:
    """Monic q^-1 polynomial with its roots outside the unit circle reflected inside."""
    if len(p) <= 1:
        return p
    r = np.roots(p)
    big = np.abs(r) >= 1.0
    if not big.any():
        return p
    r[big] = 1.0 / np.conj(r[big])
    return np.real(np.poly(r))


def _is_stable(p: np.ndarray) -> bool:
    return len(p) <= 1 or bool(np.all(np.abs(np.roots(p)) < 1.0))


def _errors(p: Polynomials, u: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(e, v, w): w = B/F u, v = A y - w, e = D/C v, all from zero initial conditions."""
    w = lfilter(p.B, p.F, u)
    v = lfilter(p.A, [1.0], y) - w
    return lfilter(p.D, p.C, v), v, w


def _jacobian(lay: _Layout, p: Polynomials, u: np.ndarray, y: np.ndarray) -> np.ndarray:
    """d e / d theta (N, d) from the filtered-regressor formulas of the PEM gradient."""
    o = lay.o
    e, v, w = _errors(p, u, y)
    J = np.empty((len(y), lay.d))
    DC = (p.D, p.C)
    if o.na:
        ya = lfilter(*DC, y)
        for i in range(o.na):
            J[:, lay.slices["a"].start + i] = _shift(ya, i + 1)
    if o.nb or o.nf:
        CF = np.convolve(p.C, p.F)
        ub = lfilter(p.D, CF, u)
        wf = lfilter(p.D, CF, w)
        for i in range(o.nb):
            J[:, lay.slices["b"].start + i] = -_shift(ub, o.nk + i)
        for i in range(o.nf):
            J[:, lay.slices["f"].start + i] = _shift(wf, i + 1)
    if o.nc:
        ec = lfilter([1.0], p.C, e)
        for i in range(o.nc):
            J[:, lay.slices["c"].start + i] = -_shift(ec, i + 1)
    if o.nd:
        vd = lfilter([1.0], p.C, v)
        for i in range(o.nd):
            J[:, lay.slices["d"].start + i] = _shift(vd, i + 1)
    return J


def _arx_regressors(y: np.ndarray, u: np.ndarray, na: int, nb: int, nk: int) -> np.ndarray:
    """Phi (N, na + nb) of A(q) y = B(q) u + e with zeros before t = 0."""
    cols = [-_shift(y, i + 1) for i in range(na)] + [_shift(u, nk + i) for i in range(nb)]
    return np.column_stack(cols) if cols else np.zeros((len(y), 0))


def _lstsq(rows: list[np.ndarray], rhs: list[np.ndarray]) -> np.ndarray:
    Phi, Y = np.vstack(rows), np.concatenate(rhs)
    if Phi.shape[0] <= Phi.shape[1]:
        raise IdentificationError(f"too few samples ({Phi.shape[0]}) for {Phi.shape[1]} parameters")
    return np.linalg.lstsq(Phi, Y, rcond=None)[0]


def _arx(exps: list[tuple[np.ndarray, np.ndarray]], na: int, nb: int, nk: int,
         extra: Sequence[np.ndarray] | None = None) -> np.ndarray:
    """ARX least squares over experiments (u, y); ``extra`` appends one regressor block per experiment."""
    rows = []
    for i, (u, y) in enumerate(exps):
        Phi = _arx_regressors(y, u, na, nb, nk)
        rows.append(Phi if extra is None else np.hstack([Phi, extra[i]]))
    return _lstsq(rows, [y for _, y in exps])


def _hannan_rissanen(exps: list[tuple[np.ndarray, np.ndarray]], na: int, nb: int, nc: int, nk: int
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, B-coefficients, C) start for ARMAX from a long ARX's residuals used as regressors."""
    n_long = max(20, 3 * (na + nb + nc))
    th = _arx(exps, n_long, max(nb, n_long), nk)
    ehat = [y - _arx_regressors(y, u, n_long, max(nb, n_long), nk) @ th for u, y in exps]
    extra = [np.column_stack([_shift(e, i + 1) for i in range(nc)]) if nc else np.zeros((len(e), 0))
             for e in ehat]
    th = _arx(exps, na, nb, nk, extra)
    return np.r_[1.0, th[:na]], th[na:na + nb], _stable(np.r_[1.0, th[na + nb:]])


def _arma_start(v: list[np.ndarray], nc: int, nd: int) -> tuple[np.ndarray, np.ndarray]:
    """(C, D) of D v = C e by Hannan-Rissanen on the output error v."""
    if nc + nd == 0:
        return np.ones(1), np.ones(1)
    n_long = max(20, 3 * (nc + nd))
    rows = [np.column_stack([_shift(x, i + 1) for i in range(n_long)]) for x in v]
    th = _lstsq([-r for r in rows], v)
    ehat = [x + r @ th for x, r in zip(v, rows)]
    reg = []
    for x, e in zip(v, ehat):
        cols = [-_shift(x, i + 1) for i in range(nd)] + [_shift(e, i + 1) for i in range(nc)]
        reg.append(np.column_stack(cols))
    th = _lstsq(reg, v)
    return _stable(np.r_[1.0, th[nd:]]), _stable(np.r_[1.0, th[:nd]])


def _experiments(data: IOData | Sequence[IOData]) -> tuple[list[IOData], float]:
    exps = [data] if isinstance(data, IOData) else list(data)
    if not exps:
        raise IdentificationError("polynomial estimation: no data records given")
    Ts = exps[0].Ts
    for d in exps:
        if d.m != 1 or d.p != 1:
            raise IdentificationError(
                f"polynomial estimation: data '{d.name}' has {d.m} inputs and {d.p} outputs; "
                "ARX/ARMAX/OE/BJ here are single-input single-output (select one input and one output)"
            )
        if not np.isclose(d.Ts, Ts):
            raise IdentificationError(f"polynomial estimation: data '{d.name}' has Ts = {d.Ts} s, "
                                      f"the first record {Ts} s")
        if not (np.all(np.isfinite(d.u)) and np.all(np.isfinite(d.y))):
            raise IdentificationError(f"polynomial estimation: data '{d.name}' contains NaN/Inf samples")
    return exps, Ts


def _initial(method: str, o: Orders, exps: list[tuple[np.ndarray, np.ndarray]], lay: _Layout, Ts: float
             ) -> Polynomials:
    if method == "arx":
        return lay.polys(_arx(exps, o.na, o.nb, o.nk), Ts)
    if method == "armax":
        A, b, C = _hannan_rissanen(exps, o.na, o.nb, o.nc, o.nk)
        return Polynomials(A=A, B=np.r_[np.zeros(o.nk), b], C=C, D=[1.0], F=[1.0], Ts=Ts, nk=o.nk)
    # OE part (B/F): ARX of the same orders, F stabilised, then refined as OE
    th = _arx(exps, o.nf, o.nb, o.nk)
    oe_lay = _Layout(Orders(nb=o.nb, nf=o.nf, nk=o.nk))
    start = Polynomials(A=[1.0], B=np.r_[np.zeros(o.nk), th[o.nf:]], C=[1.0], D=[1.0],
                        F=_stable(np.r_[1.0, th[:o.nf]]), Ts=Ts, nk=o.nk)
    oe = _pem(oe_lay, start, exps, max_nfev=50)
    if method == "oe":
        return oe
    v = [_errors(oe, u, y)[0] for u, y in exps]
    C, D = _arma_start(v, o.nc, o.nd)
    return Polynomials(A=[1.0], B=oe.B, C=C, D=D, F=oe.F, Ts=Ts, nk=o.nk)


def _pem(lay: _Layout, start: Polynomials, exps: list[tuple[np.ndarray, np.ndarray]],
         max_nfev: int = 200) -> Polynomials:
    """Minimise the stacked prediction errors from ``start`` (LM, analytic Jacobian)."""
    Ts = start.Ts
    theta0 = lay.theta(start)
    scale = np.sqrt(sum(float(np.sum(y ** 2)) for _, y in exps)) + 1.0

    def fun(th: np.ndarray) -> np.ndarray:
        p = lay.polys(th, Ts)
        if not (_is_stable(p.C) and _is_stable(p.F)):
            return np.full(sum(len(y) for _, y in exps), 1e3 * scale)
        out = np.concatenate([_errors(p, u, y)[0] for u, y in exps])
        return out if np.all(np.isfinite(out)) else np.full(out.shape, 1e3 * scale)

    def jac(th: np.ndarray) -> np.ndarray:
        p = lay.polys(th, Ts)
        return np.vstack([_jacobian(lay, p, u, y) for u, y in exps])

    sol = least_squares(fun, theta0, jac=jac, method="lm", x_scale="jac", max_nfev=max_nfev,
                        xtol=1e-10, ftol=1e-12, gtol=1e-10)
    return lay.polys(sol.x, Ts)


def estimate(data: IOData | Sequence[IOData], method: str, orders: Sequence[int],
             progress: Progress | None = None, name: str | None = None) -> IdentResult:
    """Identify a SISO polynomial model (see module docstring); returns model, theta, covariance.

    data      one IOData (N, 1 input / 1 output) or a list of them (same Ts), fitted jointly
    method    "arx" | "armax" | "oe" | "bj"
    orders    MATLAB order vector for the method (nk = input delay in samples)
    progress  optional callback receiving one-line status messages
    """
    method = str(method).lower()
    o = parse_orders(method, orders)
    records, Ts = _experiments(data)
    exps = [(d.u[:, 0], d.y[:, 0]) for d in records]
    lay = _Layout(o)
    say = progress or (lambda _msg: None)
    say(f"{method} {list(orders)}: initial estimate")
    poly = _initial(method, o, exps, lay, Ts)
    if method != "arx":
        poly = _pem(lay, Polynomials(A=poly.A, B=poly.B, C=_stable(poly.C), D=poly.D, F=_stable(poly.F),
                                     Ts=Ts, nk=o.nk), exps)
        say(f"{method} {list(orders)}: prediction-error minimisation done")
    theta = lay.theta(poly)
    e = np.concatenate([_errors(poly, u, y)[0] for u, y in exps])
    J = np.vstack([_jacobian(lay, poly, u, y) for u, y in exps])
    N, d = len(e), lay.d
    lam = float(e @ e) / max(N - d, 1)
    cov = lam * np.linalg.pinv(J.T @ J)
    std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    y_all = np.concatenate([y for _, y in exps])
    fit = float(fit_percent(y_all, y_all - e)[0])
    first = records[0]
    inputs = [Signal(first.input_names[0], first.input_units[0])]
    outputs = [Signal(first.output_names[0], first.output_units[0])]
    model_name = name or f"{method}_{'_'.join(str(v) for v in orders)}"
    provenance = {"method": method, "orders": {k: getattr(o, k) for k in METHODS[method]},
                  "data": [d.name for d in records], "fit_percent_prediction": fit,
                  "fpe": fpe(e, d), "mse": float(e @ e) / N}

    def rebuild(th: np.ndarray) -> StateSpaceModel:
        th = np.asarray(th, dtype=float).reshape(d)
        params = [Parameter(nm, float(v)) for nm, v in zip(lay.names, th)]
        return poly_to_ss(lay.polys(th, Ts), lam, name=model_name, inputs=inputs, outputs=outputs,
                          parameters=params, provenance=dict(provenance))

    model = poly_to_ss(poly, lam, name=model_name, inputs=inputs, outputs=outputs,
                       parameters=[Parameter(nm, float(v), std=float(s)) for nm, v, s in zip(lay.names, theta, std)],
                       provenance=provenance)
    criteria = {"loss_function": loss_function(e), "fpe": fpe(e, d), "aic": aic(e, d),
                "fit_percent_prediction": fit, "noise_variance": lam}
    return IdentResult(model=model, theta=theta, theta_names=list(lay.names), covariance=cov,
                       rebuild=rebuild, residuals=e.reshape(-1, 1), criteria=criteria)
