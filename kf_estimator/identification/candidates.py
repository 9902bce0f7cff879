"""Choice of the model order and kind by cross-validation on the estimation record.

The estimation record is split into a fit part (the first ``1 - HOLDOUT_FRACTION``) and a
held-out tail (Ljung 1999 sec. 16.5, cross-validation). Every candidate -- order n x kind
(:data:`kf_estimator.identification.refine.KINDS`) -- is estimated on the fit part and scored
on the tail, each of its figures from the initial state that fits the tail best (least squares,
as MATLAB ``compare``), so the score measures the model and not its start:

    J = mean over the outputs of (NMSE_sim + NMSE_1 + NMSE_k) / 3,   NMSE = ||y - yhat||^2 / ||y - mean y||^2

with the simulation (NMSE_sim), the one-step and the k-step prediction (NMSE_1, NMSE_k, k =
``k_step``): what a user's ``compare``, a Kalman filter and an estimator running k steps open
loop need. A model whose simulation
drifts on a near-unit pole scores badly; unstable or non-finite candidates are rejected.

Shortlist: the subspace estimate of every order is scored (cheap); the PEM kinds are fitted at
the ``SHORTLIST`` orders whose subspace estimate scores best and at the order the AIC chooses on
the whole record (the one-step criterion's choice), among the orders the caller allows
(``pem_orders``: the PEM Jacobian's size); when it leaves an order out, the subspace estimates
are candidates too.

Choice (one-standard-error rule, Hastie, Tibshirani & Friedman 2009 sec. 7.10, on the paired
difference): among the candidates whose J exceeds the lowest J by at most one standard error
of that difference, the lowest plant order, and of that order's kinds the lowest J. Parsimony
is the plant's: the noise model of the simulation kind is fitted to its simulation errors
afterwards (by AIC), leaves the simulation alone, and its one-step and k-step quality is
already in J. The difference is paired -- every candidate is scored on the same held-out
samples, so the parts of the record that are hard for every model cancel (Diebold & Mariano
1995) -- and its standard error is Diebold and Mariano's: each held-out part's J is the sum of
its per-sample losses, the difference of two candidates' losses is a time series whose samples
are correlated (simulation errors strongly so), and the variance of its sum is N times its
long-run variance, estimated with the Bartlett kernel (Newey & West 1987) and Andrews' (1991)
automatic bandwidth, which grows with the AR(1) correlation of the differences; the folds are
independent. A fold's own J alone gives one degree of freedom per fold and measures how
hard the fold is, not how far two candidates are apart. The chosen order and kind are then
estimated again on the whole estimation record. The validation data are never looked at.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import Callable, Collection, Sequence

import numpy as np
from scipy.signal import correlate

from ..data.dataset import IOData
from ..linalg import sym
from ..model.statespace import StateSpaceModel
from .errors import IdentificationError
from .pem_ss import PemOptions, spectral_radius
from .refine import Fitted, fit_candidate
from .subspace import Subspace
from .validation import Comparison, compare

#: share of the estimation record held out for scoring
HOLDOUT_FRACTION = 1.0 / 3.0
#: folds: the tail held out; with 2, also the head (fitted on the rest)
FOLDS = 2
#: orders (best subspace scores) at which the PEM kinds are fitted, besides the AIC's order
SHORTLIST = 3
#: PEM bounds while scoring (the ranking needs the neighbourhood of the optimum, not its last digit)
CV_MAX_ITERATIONS = 10
CV_MAX_PASSES = 1


@dataclass
class Candidate:
    """One candidate's held-out figures: fits in % per output (p,), J (see module docstring),
    ``losses`` each held-out sample's contribution to J (one (N_f,) array per fold; a fold's sum
    to its J; not in :meth:`as_dict`), ``se_difference`` the standard error of J minus the lowest
    J (set by :func:`choose`), largest pole modulus of the discrete model, status "ok" or
    "rejected: ..."."""

    order: int
    kind: str
    fit_simulation: list[float]
    fit_prediction_k: list[float]
    fit_prediction_1: list[float]
    score: float
    losses: list[np.ndarray]
    max_pole: float
    noise_order: int = 0
    status: str = "ok"
    chosen: bool = False
    se_difference: float = float("nan")

    def as_dict(self) -> dict:
        """Plain dict (JSON-ready), without the per-sample losses."""
        out = asdict(replace(self, losses=[]))
        del out["losses"]
        return out


def _folds(data: IOData, count: int) -> list[tuple[IOData, IOData]]:
    """[(fit part, held-out part)]: the tail held out, then (count 2) the head."""
    fit_part, tail = data.split(1.0 - HOLDOUT_FRACTION)
    out = [(fit_part, tail)]
    if count > 1:
        head, rest = data.split(HOLDOUT_FRACTION)
        out.append((rest, head))
    return out


def _merge(parts: Sequence[Candidate]) -> Candidate:
    """One candidate from its folds: fits and J averaged, the folds' losses kept side by side."""
    bad = [c for c in parts if c.status != "ok"]
    if bad:
        return bad[0]
    if len(parts) == 1:
        return parts[0]
    mean = lambda key: np.mean([getattr(c, key) for c in parts], axis=0).tolist()  # noqa: E731
    c0 = parts[0]
    return Candidate(c0.order, c0.kind, mean("fit_simulation"), mean("fit_prediction_k"), mean("fit_prediction_1"),
                     float(np.mean([c.score for c in parts])), [x for c in parts for x in c.losses],
                     max(c.max_pole for c in parts), c0.noise_order)


def sample_losses(c: Comparison) -> np.ndarray:
    """Each sample's contribution (N,) to J of one comparison (module docstring); they sum to J."""
    scale = np.sum((c.y - c.y.mean(axis=0)) ** 2, axis=0)
    return np.mean(((c.y - c.y_sim) ** 2 + (c.y - c.y_1) ** 2 + (c.y - c.y_k) ** 2) / (3.0 * scale), axis=1)


def variance_of_sum(d: np.ndarray) -> float:
    """Variance of sum(d) for a stationary, correlated series d (N,): N times its long-run variance,
    Bartlett kernel (Newey & West 1987) with Andrews' (1991) automatic bandwidth from an AR(1) fit rho,
    S = 1.1447 (alpha N)^(1/3), alpha = 4 rho^2 / ((1 - rho)^2 (1 + rho)^2): sum over |j| < S of
    (1 - |j| / S) gamma_j."""
    N = d.size
    if N < 2:
        return 0.0
    x = d - d.mean()
    gamma = correlate(x, x, mode="full", method="fft")[N - 1:] / N
    lagged = float(np.dot(x[:-1], x[:-1]))
    if lagged <= 0.0:
        return 0.0
    rho = float(np.dot(x[1:], x[:-1]) / lagged)  # least squares
    # |rho| -> 1 lets the bandwidth grow without bound: every lag of the record then counts
    spread = (1.0 - rho) ** 2 * (1.0 + rho) ** 2
    alpha = 4.0 * rho ** 2 / spread if spread > 0.0 else math.inf
    bandwidth = min(1.1447 * (alpha * N) ** (1.0 / 3.0), N - 1.0)
    j = np.arange(1, int(math.ceil(bandwidth)))
    return float(N * max(gamma[0] + 2.0 * np.dot(1.0 - j / bandwidth, gamma[j]), 0.0))


def score(fitted: Fitted, tail: IOData, k: int) -> Candidate:
    """Held-out figures of one fitted candidate on ``tail`` (initial state by least squares)."""
    model = StateSpaceModel(A=fitted.A, B=fitted.B, C=fitted.C, D=fitted.D, Ts=fitted.Ts, K=fitted.K,
                            noise_variance=sym(fitted.noise_variance))
    radius = spectral_radius(fitted.A, False) if fitted.Ts is not None else 0.0
    order = fitted.A.shape[0] - fitted.noise_order
    nan = [float("nan")] * tail.p
    rejected = Candidate(order, fitted.kind, nan, nan, nan, float("inf"), [], radius, fitted.noise_order)
    if radius >= 1.0:
        rejected.status = f"rejected: unstable (max |pole| {radius:.5f})"
        return rejected
    try:
        c = compare(model, tail, k=k)
    except (ValueError, np.linalg.LinAlgError) as exc:
        rejected.status = f"rejected: {exc}"
        return rejected
    losses = sample_losses(c)
    J = float(np.sum(losses))
    if not np.isfinite(J):
        rejected.status = "rejected: simulation not finite"
        return rejected
    return Candidate(order, fitted.kind, c.fit_sim.tolist(), c.fit_k.tolist(), c.fit_1.tolist(), J, [losses],
                     radius, fitted.noise_order)


def cross_validate(data: IOData, horizons: tuple[int, int, int], orders: Sequence[int], kinds: Sequence[str],
                   aic_order: int, initial_states: dict[int, str], opts: PemOptions, k: int, noise_max: int,
                   say: Callable[[str], None], pem_orders: Collection[int] | None = None
                   ) -> tuple[list[Candidate], Candidate, str, Fitted | None]:
    """(candidates, chosen, rule, fitted): every candidate fitted on the fit part and scored on the
    tail; ``fitted`` is the chosen candidate's fit on the fit part (a warm start for the final one).

    ``initial_states[n]`` is "zero" or "estimate" for order n (the order scan's choice),
    ``opts`` the PEM options (discrete; the final model's domain is applied afterwards),
    ``pem_orders`` the orders at which the PEM kinds may be fitted (None: every order); when it
    leaves an order out, the subspace estimates are candidates too.
    """
    folds = _folds(data, FOLDS)
    subs = []
    for fit_part, _tail in folds:
        try:
            subs.append(Subspace(fit_part.u, fit_part.y, horizons))
        except IdentificationError as exc:
            raise IdentificationError(f"cross-validation: the fit part ({fit_part.N} samples) is too short for "
                                      f"the horizons {horizons}: {exc}") from exc
    say(f"cross-validation: {len(folds)} fold(s), each fitted on {folds[0][0].N} samples and scored on the "
        f"{folds[0][1].N} held-out samples (simulation, 1-step and {k}-step prediction)")
    usable = [n for n in orders if all(n <= sb.max_order for sb in subs)]
    models = [{n: sb.model(n, opts.feedthrough) for n in usable} for sb in subs]
    cands: list[Candidate] = []
    fits: dict[tuple[int, str], Fitted] = {}

    def run(n: int, kind: str, keep: bool = True) -> Candidate:
        parts = []
        for i, (fit_part, tail) in enumerate(folds):
            # a fit part that does not start the record starts in motion: its x0 is estimated
            x0 = initial_states[n] if i == 0 else "estimate"
            o = PemOptions(domain="discrete", feedthrough=opts.feedthrough, initial_state=x0,
                           max_iterations=min(opts.max_iterations, CV_MAX_ITERATIONS),
                           max_passes=min(opts.max_passes, CV_MAX_PASSES), budget_seconds=opts.budget_seconds)
            try:
                fitted = fit_candidate(fit_part, models[i][n], kind, o, noise_max)
                if i == 0:
                    fits[n, kind] = fitted
                parts.append(score(fitted, tail, k))
            except IdentificationError as exc:
                nan = [float("nan")] * data.p
                parts.append(Candidate(n, kind, nan, nan, nan, float("inf"), [], float("nan"),
                                       status=f"rejected: {exc}"))
        c = _merge(parts)
        if keep:
            cands.append(c)
        say(f"  candidate order {n:2d} {kind:<10}: held-out fit simulation "
            + " ".join(f"{v:6.2f}" for v in c.fit_simulation) + f" %, {k}-step "
            + " ".join(f"{v:6.2f}" for v in c.fit_prediction_k) + f" %, J {c.score:.4g}"
            + ("" if c.status == "ok" else f" ({c.status})") + ("" if keep else " (ranking only)"))
        return c

    pem_orders = set(usable if pem_orders is None else pem_orders)
    # the subspace scores rank the orders for the shortlist (and are candidates when allowed, or
    # when they stand for the PEM kinds at some order)
    sub_scores = {n: run(n, "subspace", "subspace" in kinds or not set(usable) <= pem_orders).score
                  for n in usable}
    pem_kinds = [kd for kd in kinds if kd != "subspace"]
    if pem_kinds:
        ranked = sorted(usable, key=lambda n: (sub_scores[n], n))
        short = sorted(set(ranked[:SHORTLIST]) | ({aic_order} & set(usable)))
        for n in (n for n in short if n in pem_orders):
            for kd in pem_kinds:
                run(n, kd)
    chosen, rule = choose(cands)
    chosen.chosen = True
    return cands, chosen, rule, fits.get((chosen.order, chosen.kind))


def difference_se(c: Candidate, best: Candidate) -> float:
    """Standard error of c's J minus best's J (module docstring): with K independent folds,
    sqrt(sum over the folds of the variance of the sum of the loss differences) / K."""
    return float(math.sqrt(sum(variance_of_sum(a - b) for a, b in zip(c.losses, best.losses))) / len(c.losses))


def choose(cands: Sequence[Candidate]) -> tuple[Candidate, str]:
    """The one-standard-error choice (module docstring) and the rule in words; sets every
    accepted candidate's ``se_difference``."""
    ok = [c for c in cands if c.status == "ok"]
    if not ok:
        raise IdentificationError("cross-validation: every candidate was rejected (unstable or not finite): "
                                  + "; ".join(f"order {c.order} {c.kind}: {c.status}" for c in cands))
    best = min(ok, key=lambda c: (c.score, c.order))
    for c in ok:
        c.se_difference = difference_se(c, best)
    near = [c for c in ok if c.score - best.score <= c.se_difference]
    chosen = min(near, key=lambda c: (c.order, c.score))
    rule = (f"cross-validation on held-out parts of the estimation data: lowest J {best.score:.4g} "
            f"(order {best.order} {best.kind}); lowest order whose J - min is within one standard error of that "
            f"difference (Diebold-Mariano: Bartlett kernel, Andrews bandwidth), then the lower J: order {chosen.order} "
            f"{chosen.kind}, {chosen.order + chosen.noise_order} states (J {chosen.score:.4g})")
    return chosen, rule


def format_candidates(criteria: dict) -> str:
    """The candidate table of an ``ssest`` result's criteria (empty string without one)."""
    rows = criteria.get("candidates")
    if not rows:
        return ""
    k = criteria.get("k_step", 10)
    lines = [f"candidates (held-out parts of the estimation data; fits in %, mean over outputs and folds; J = mean "
             f"of the simulation, 1-step and {k}-step NMSE)",
             f"{'order':>5} {'kind':<10} {'sim':>8} {f'{k}-step':>8} {'1-step':>8} {'J':>10} {'J - min':>9} "
             f"{'its se':>9} {'max|pole|':>10}  status"]
    ok = [r["score"] for r in rows if r["status"] == "ok"]
    lowest = min(ok) if ok else float("nan")
    for r in rows:
        mean = lambda v: float(np.mean(v)) if v else float("nan")  # noqa: E731
        lines.append(f"{r['order']:>5} {r['kind']:<10} {mean(r['fit_simulation']):8.2f} "
                     f"{mean(r['fit_prediction_k']):8.2f} {mean(r['fit_prediction_1']):8.2f} {r['score']:10.4g} "
                     f"{r['score'] - lowest:9.2g} {r['se_difference']:9.2g} "
                     f"{r['max_pole']:10.5f}  {'CHOSEN' if r['chosen'] else r['status']}")
    if criteria.get("selection_rule"):
        lines.append(criteria["selection_rule"])
    return "\n".join(lines)
