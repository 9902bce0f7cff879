"""``ssest``: black-box state-space identification with order and candidate selection (MATLAB ``ssest`` workflow).

Named steps of :func:`ssest`:

1. options check (:meth:`SsestOptions.check`) and data check (finite values, enough samples for
   every order, persistently exciting input, subspace horizons that fit; a range of orders on a
   record too short for its top orders keeps the orders the record supports, with a warning
   saying why; channels whose mean is far from zero relative to their spread are warned about,
   naming the channel and suggesting ``--detrend``: the model has no offset term, so such a
   record needs its means removed);
2. order scan: CVA subspace estimate (:mod:`.subspace`) of every order in ``orders``, each
   scored on the estimation data by its one-step prediction errors: loss det(E'E/N), FPE, AIC
   with d = n (m + 2 p) [+ p m with feedthrough] [+ n estimated initial states] free
   parameters, and its initial-state choice (``initial_state="auto"``, as MATLAB's 'auto':
   x0 estimated where the n extra parameters lower the AIC -- a record that starts in motion);
   ``feedthrough="auto"`` scans the orders with and without D and keeps the structure with the
   lower minimum AIC (nested structures compared by AIC, Ljung 1999 sec. 16.4: D is estimated
   when the direct term is worth its p m parameters, e.g. an output sampled after the input
   acts on it);
3. candidate choice: ``selection="cross-validation"`` (the default) scores order x kind
   (subspace, PEM with prediction focus, PEM with simulation focus plus a noise model; see
   :mod:`.refine`) on a held-out tail of the estimation record by simulation and k-step
   prediction together (:mod:`.candidates`); ``selection="aic"`` takes the AIC order (the
   smallest order within one order's worth of AIC penalty of the minimum) and the ``focus``.
   The PEM kinds are fitted only at orders whose dense PEM Jacobian (N p rows by d columns)
   stays within ``pem_max_jacobian`` entries; above it (many outputs) an order keeps its
   subspace estimate, said in a warning. A record without inputs (a time series) has the
   prediction kind only: its simulation is zero;
4. initial state of the chosen order (the order scan's choice);
5. refinement of the chosen candidate on the whole estimation record (:mod:`.refine`) from
   its fold fit and from the whole record's subspace estimate, the result with the lower
   criterion of its kind kept (:func:`focus_loss`); in discrete time or, for
   ``domain="continuous"``, from a discrete warm start;
6. provenance: every figure that led to the model, with no wall-clock time in the model
   (timings go to ``criteria["seconds"]``), so the same data give the same model file.

The PEM search is bounded by iterations (``max_iterations``); a wall-clock budget applies only
when ``budget_seconds`` is given. The returned model is in innovations form: K (n, p) and
noise_variance = innovation covariance (discrete) or innovation spectral density = discrete
innovation covariance x Ts (continuous, consistent with
:func:`kf_estimator.model.discretise.discretise`'s R_d = R / Ts).
"""
from __future__ import annotations

import time
import warnings
from contextlib import nullcontext
from dataclasses import dataclass, replace
from typing import Callable, Sequence

import numpy as np

from ..data.dataset import IOData
from ..data.preprocess import check_excitation
from ..linalg import sym
from ..model.statespace import Signal, StateSpaceModel
from . import metrics
from .candidates import cross_validate
from .errors import IdentificationError
from .pem_ss import MAX_ITERATIONS, MAX_PASSES, PemOptions, theta_names, unpacker
from .refine import Fitted, fit_candidate, is_stable, one_step
from .result import IdentResult
from .subspace import Subspace, SubspaceModel, hankel_rows, subspace_max_order, subspace_samples

try:  # optional: single-threaded BLAS (thin matrices; threads only contend on a loaded machine)
    from threadpoolctl import threadpool_limits
except ImportError:  # pragma: no cover - depends on the environment
    threadpool_limits = None

#: a channel whose |mean| exceeds this many standard deviations gets the offset warning
OFFSET_STDS = 3.0
#: largest dense PEM Jacobian fitted, entries (N p rows x d columns, 8 bytes each: 160 MB);
#: above it an order's PEM kinds are not fitted and its subspace estimate stands for them
PEM_MAX_JACOBIAN = 20_000_000
FOCUSES = ("auto", "prediction", "simulation")
SELECTIONS = ("cross-validation", "aic")


@dataclass(frozen=True)
class SsestOptions:
    """Options of :func:`ssest`.

    orders          candidate model orders
    domain          "discrete" (model Ts = data Ts) or "continuous"
    horizons        (r, sy, su) as MATLAB's N4Horizon, None: :func:`default_horizons`
    feedthrough     estimate D: True, False or "auto" (by AIC, module docstring step 2)
    initial_state   "auto", "zero" or "estimate" (initial state of the estimation record)
    pem             refine by PEM (False: subspace candidates only)
    focus           "auto" (prediction and simulation candidates), "prediction" or "simulation"
                    (the subspace estimates rank the orders; a refinement that does not improve its
                    criterion keeps the subspace estimate)
    selection       "cross-validation" or "aic" (module docstring, step 3)
    k_step          prediction horizon of the cross-validation score, samples
    max_iterations  PEM iterations per pass; max_passes: re-weighting passes (several outputs)
    budget_seconds  wall-clock limit of each PEM search, None (default): none
    pem_max_jacobian  largest PEM Jacobian (entries, see :func:`pem_jacobian_entries`) fitted;
                    orders above it keep their subspace estimate
    """

    orders: tuple[int, ...] = tuple(range(1, 11))
    domain: str = "discrete"
    horizons: tuple[int, int, int] | None = None
    feedthrough: bool | str = "auto"
    initial_state: str = "auto"
    pem: bool = True
    focus: str = "auto"
    selection: str = "cross-validation"
    k_step: int = 10
    max_iterations: int = MAX_ITERATIONS
    max_passes: int = MAX_PASSES
    budget_seconds: float | None = None
    pem_max_jacobian: int = PEM_MAX_JACOBIAN

    def check(self) -> None:
        """Raise IdentificationError naming the first invalid option."""
        for name, value, allowed in (("domain", self.domain, ("discrete", "continuous")),
                                     ("initial_state", self.initial_state, ("auto", "zero", "estimate")),
                                     ("focus", self.focus, FOCUSES), ("selection", self.selection, SELECTIONS)):
            if value not in allowed:
                raise IdentificationError(f"{name} must be one of {', '.join(map(repr, allowed))}, found {value!r}")
        if self.feedthrough not in (True, False, "auto"):
            raise IdentificationError(f"feedthrough must be True, False or 'auto', found {self.feedthrough!r}")
        if not self.orders:
            raise IdentificationError("orders is empty: give one order or a range such as 1:10")
        if self.horizons is not None and len(self.horizons) != 3:
            raise IdentificationError(f"horizons must be (r, sy, su), found {self.horizons!r}")
        if int(self.k_step) < 1:
            raise IdentificationError(f"k_step must be >= 1 sample, found {self.k_step!r}")
        if int(self.pem_max_jacobian) < 1:
            raise IdentificationError(f"pem_max_jacobian must be >= 1 entry, found {self.pem_max_jacobian!r}")
        PemOptions(max_iterations=self.max_iterations, max_passes=self.max_passes,
                   budget_seconds=self.budget_seconds).check()

    def kinds(self) -> tuple[str, ...]:
        """Candidate kinds the options allow."""
        if not self.pem:
            return ("subspace",)
        return ("prediction", "simulation") if self.focus == "auto" else (self.focus,)

#: at least this many samples per free parameter (times the number of outputs)
MIN_SAMPLES_PER_PARAMETER = 2


def n_parameters(n: int, m: int, p: int, feedthrough: bool, estimate_x0: bool) -> int:
    """Identifiable parameter count of a free innovations model: n (m + 2p) [+ p m] [+ n]."""
    return n * (m + 2 * p) + (p * m if feedthrough else 0) + (n if estimate_x0 else 0)


def pem_jacobian_entries(N: int, m: int, p: int, n: int, feedthrough: bool) -> int:
    """Entries of the dense Jacobian each PEM iteration forms at order n: N p prediction errors
    by d = :func:`n_parameters` search directions (the similarity orbit is not searched)."""
    return N * p * n_parameters(n, m, p, feedthrough, False)


def _pem_orders(data: IOData, opts: "SsestOptions") -> tuple[set[int], list[str]]:
    """(orders whose PEM kinds are fitted, note): the orders whose PEM Jacobian on the whole
    record stays within ``opts.pem_max_jacobian`` (the cross-validation's folds are shorter)."""
    if opts.kinds() == ("subspace",):
        return set(opts.orders), []
    size = {n: pem_jacobian_entries(data.N, data.m, data.p, n, opts.feedthrough) for n in opts.orders}
    fitted = {n for n, e in size.items() if e <= opts.pem_max_jacobian}
    left = sorted(set(opts.orders) - fitted)
    if not left:
        return fitted, []
    rows = data.N * data.p
    orders = f"order {left[0]}" if len(left) == 1 else f"orders {left[0]} to {left[-1]}"
    return fitted, [f"PEM refinement not fitted at {orders}: its Jacobian would have {rows} rows (samples x "
                    f"outputs) by {size[left[0]] // rows} or more columns (parameters), {size[left[0]]:.3g} "
                    f"entries or more, above the limit of {opts.pem_max_jacobian:.3g} (--pem-max-jacobian); "
                    "the subspace estimate stands for those orders"]


def _check_data(data: IOData, orders: list[int]) -> None:
    """Raise IdentificationError (DataError for an input) for data no order can use: NaN/Inf rows,
    no output, a constant input or output, orders < 1."""
    bad = ~np.all(np.isfinite(np.hstack([data.u, data.y])), axis=1)
    if bad.any():
        rows = np.flatnonzero(bad)
        raise IdentificationError(
            f"data '{data.name}': {len(rows)} sample(s) with NaN/Inf values (first at index {rows[0]}); "
            "identification needs a gap-free record: remove or interpolate them, or use a clean segment")
    if data.p == 0:
        raise IdentificationError(f"data '{data.name}' has no output channel")
    check_excitation(data, 2)  # names a constant input (no order passes the joint check then)
    for name, col in zip(data.output_names, data.y.T):
        if np.ptp(col) == 0:
            raise IdentificationError(f"data '{data.name}': output '{name}' is constant (always {col[0]:.6g}), so "
                                      "there is nothing to fit: leave it out of the outputs (--output)")
    if any(n < 1 for n in orders):
        raise IdentificationError(f"model orders must be >= 1, found {orders}")


def _too_high(data: IOData, n: int, feedthrough: bool, estimate_x0: bool,
              horizons: tuple[int, int, int] | None) -> str | None:
    """Why order n is too high for the record (parameter count, input excitation, subspace
    horizons), None when it is not."""
    d = n_parameters(n, data.m, data.p, feedthrough, estimate_x0)
    need = MIN_SAMPLES_PER_PARAMETER * d // data.p + 1
    if data.N < need:
        return (f"order {n} is too high for data '{data.name}': {d} free parameters need at least "
                f"{need} samples, the record has {data.N}; lower the order or use more data")
    if data.m:
        # persistent excitation of order 2 n: rank of the input block Hankel matrix
        depth = 2 * n
        M = data.N - depth + 1
        if M < depth * data.m:
            return (f"order {n} is too high for data '{data.name}': {data.N} samples cannot show the "
                    f"input is persistently exciting of order {depth}")
        us = data.u - data.u.mean(axis=0)
        scale = np.where(us.std(axis=0) > 0, us.std(axis=0), 1.0)
        H = hankel_rows(data.u / scale, 0, depth, M, 1)
        s = np.linalg.svd(H / np.sqrt(M), compute_uv=False)
        rank = int(np.sum(s > 1e-8 * s[0])) if s[0] > 0 else 0
        if rank < depth * data.m:
            pe = rank // max(data.m, 1)
            return (f"inputs of data '{data.name}' are not persistently exciting enough for order {n}: "
                    f"the input Hankel matrix of depth {depth} has rank {rank} < {depth * data.m} "
                    f"(excitation order about {pe}); use a richer input or orders <= {max(pe // 2, 0)}")
    hz = horizons or default_horizons(data.N, data.m, data.p, n)
    top = subspace_max_order(data.m, data.p, hz)
    if top < n:
        return (f"order {n} is too high for the subspace horizons (r, sy, su) = {hz}: they support orders up "
                f"to {top} (r p future and su m + sy p past rows); raise the horizons")
    need = subspace_samples(data.m, data.p, hz)
    if data.N < need:
        return (f"order {n} is too high for data '{data.name}': its subspace horizons (r, sy, su) = "
                f"{hz} need at least {need} samples, the record has {data.N}")
    return None


def _usable_orders(data: IOData, opts: "SsestOptions") -> tuple[list[int], list[str]]:
    """(orders, notes): the asked orders the record supports. A range loses its orders that are
    too high (said in a note, as the data cannot support their parameters); a single order, or a
    range with none left, raises IdentificationError with the reason."""
    orders = sorted(opts.orders)
    _check_data(data, orders)
    ft = opts.feedthrough is not False  # "auto" may choose D: count its parameters
    reasons = {}
    for n in reversed(orders):  # the excitation and parameter limits fall with the order
        why = _too_high(data, n, ft, opts.initial_state == "estimate", opts.horizons)
        if why is None:
            break
        reasons[n] = why
    usable = [n for n in orders if n not in reasons]
    if not usable:
        raise IdentificationError(reasons[min(reasons)] if len(orders) == 1 else
                                  f"no asked order fits the record: {reasons[min(reasons)]}")
    notes = []
    if reasons:
        dropped = sorted(reasons)
        which = f"order {dropped[0]}" if len(dropped) == 1 else f"orders {dropped[0]}..{dropped[-1]}"
        notes.append(f"{which} left out of the scan (orders up to {usable[-1]} fit): {reasons[dropped[0]]}")
    return usable, notes


def default_horizons(N: int, m: int, p: int, n_max: int) -> tuple[int, int, int]:
    """(r, sy, su): r = max(15, n_max + 1), past = round(2.6 r) (the seed's 15 39 39), shrunk until the
    Hankel matrices have four columns per row; on a record too short for that, the longest horizons
    with r p > n_max that the subspace step takes."""
    r = max(15, n_max + 1)
    past = int(round(2.6 * r))

    def fits(rr: int, pp: int) -> bool:
        return N - pp - rr + 1 >= 4 * (rr + pp) * (m + p)

    while not fits(r, past) and past > max(r, 2):
        past -= 1
    while not fits(r, past) and r > n_max + 1:
        r -= 1
        past = min(past, int(round(2.6 * r)))
    if N >= subspace_samples(m, p, (r, past, past)):
        return r, past, past
    # a short record: the longest horizons the subspace step takes at all, r p > n_max kept,
    # the past at least as long as the future where possible
    r_min = max(1, -(-(n_max + 1) // p))
    for past_below_future in (False, True):
        for rr in range(r, r_min - 1, -1):
            for pp in range(min(past, int(round(2.6 * rr))), 0 if past_below_future else rr - 1, -1):
                hz = (rr, pp, pp)
                if N >= subspace_samples(m, p, hz) and subspace_max_order(m, p, hz) >= n_max:
                    return hz
    return r, past, past


def _model(mats: tuple, Ts: float | None, data: IOData, name: str) -> StateSpaceModel:
    A, B, C, D, K, Lam = mats
    return StateSpaceModel(
        A=A, B=B, C=C, D=D, Ts=Ts, K=K, noise_variance=sym(Lam),
        inputs=[Signal(nm, un) for nm, un in zip(data.input_names, data.input_units)],
        outputs=[Signal(nm, un) for nm, un in zip(data.output_names, data.output_units)],
        name=name)


def offset_warnings(data: IOData) -> list[str]:
    """One message per channel whose |mean| exceeds ``OFFSET_STDS`` standard deviations."""
    msgs = []
    for kind, names, x in (("input", data.input_names, data.u), ("output", data.output_names, data.y)):
        for name, col in zip(names, x.T):
            mu, sd = float(np.mean(col)), float(np.std(col))
            if abs(mu) > OFFSET_STDS * sd:
                msgs.append(f"{kind} '{name}' of data '{data.name}' has mean {mu:.6g} = "
                            f"{abs(mu) / sd if sd > 0 else float('inf'):.3g} standard deviations from zero: the "
                            "linear model has no offset term and spends poles near 1 on it; remove the means "
                            "(identify --detrend)")
    return msgs


def ssest(data: IOData, orders: int | Sequence[int] | None = None, *, options: SsestOptions | None = None,
          progress: Callable[[str], None] | None = None, **overrides) -> IdentResult:
    """Identify an innovations state-space model from ``data`` (see the module docstring).

    Parameters
    ----------
    data : estimation record
    orders : candidate orders (overrides ``options.orders``)
    options : :class:`SsestOptions` (default: all defaults)
    progress : callable receiving one-line progress messages
    **overrides : fields of :class:`SsestOptions` replacing those of ``options`` (``pem_budget``
        is accepted as ``budget_seconds``)

    Returns
    -------
    IdentResult whose ``criteria`` hold the order scan (``"orders"``: one row per order), the
    candidates (``"candidates"``) and the rules that chose the model.
    BLAS runs single-threaded meanwhile when ``threadpoolctl`` is installed.
    """
    if "pem_budget" in overrides:
        overrides["budget_seconds"] = overrides.pop("pem_budget")
    if orders is not None:
        overrides["orders"] = orders
    if "orders" in overrides:
        o = overrides["orders"]
        overrides["orders"] = tuple(sorted({int(o)} if np.isscalar(o) else {int(v) for v in o}))
    if overrides.get("horizons") is not None:
        overrides["horizons"] = tuple(int(h) for h in overrides["horizons"])
    opts = replace(options or SsestOptions(), **overrides)
    with threadpool_limits(1, user_api="blas") if threadpool_limits else nullcontext():
        return _ssest(data, opts, progress or (lambda _msg: None))


def _ssest(data: IOData, opts: SsestOptions, say: Callable[[str], None]) -> IdentResult:
    t_start = time.perf_counter()
    opts.check()
    if not data.m:  # a time series: its simulation is zero and D has no column
        if opts.focus == "simulation":
            raise IdentificationError("focus 'simulation' needs an input, and the record has none (a time "
                                      "series): use focus 'prediction' (--focus prediction) or 'auto'")
        opts = replace(opts, focus="prediction", feedthrough=False)
    order_list, notes = _usable_orders(data, opts)
    opts = replace(opts, orders=tuple(order_list))
    notes += offset_warnings(data)
    for msg in notes:
        warnings.warn(msg, RuntimeWarning, stacklevel=3)
    hz = opts.horizons or default_horizons(data.N, data.m, data.p, max(order_list))
    sub = _subspace(data, opts, hz, say)
    scans = {ft: _order_scan(data, opts, sub, ft, say)
             for ft in ((False, True) if opts.feedthrough == "auto" else (opts.feedthrough,))}
    feedthrough, ft_rule = _choose_feedthrough(scans, opts.feedthrough, data.m, say)
    opts = replace(opts, feedthrough=feedthrough)
    rows, models = scans[feedthrough]
    aic_order, aic_rule = _choose(rows, data.m, data.p)
    x0_choice = {r["order"]: r["initial_state"] for r in rows}
    sel = _select(data, opts, hz, aic_order, aic_rule, x0_choice, say)
    for msg in sel["notes"]:
        warnings.warn(msg, RuntimeWarning, stacklevel=3)
    notes += sel["notes"]
    chosen, kind = sel["order"], sel["kind"]
    for r in rows:
        r["chosen"] = r["order"] == chosen
    resolved = _initial_state(data, opts, models[chosen], chosen, kind, x0_choice[chosen], say)
    final = _final(data, opts, models[chosen], _warm_start(models[chosen], sel.get("fitted")), kind,
                   resolved, say)
    result = _assemble(data, opts, final, sel, rows, sub, hz, resolved, notes, ft_rule)
    result.criteria["seconds"] = time.perf_counter() - t_start
    return result


def _subspace(data: IOData, opts: SsestOptions, hz: tuple, say: Callable[[str], None]) -> Subspace:
    """The CVA subspace decomposition of the whole record (every order's estimate comes from it)."""
    sub = Subspace(data.u, data.y, hz)  # every order it is asked for passed _too_high with these horizons
    say(f"subspace (CVA) with horizons r, sy, su = {hz}; canonical correlations "
        + " ".join(f"{s:.3f}" for s in sub.singular_values[: max(opts.orders) + 1]))
    return sub


def _order_scan(data: IOData, opts: SsestOptions, sub: Subspace, feedthrough: bool, say: Callable[[str], None]
                ) -> tuple[list[dict], dict[int, SubspaceModel]]:
    """Step 2: the subspace estimate of every order (with D when ``feedthrough``) and its one-step
    criteria on the whole record."""
    rows: list[dict] = []
    models: dict[int, SubspaceModel] = {}
    x0_options = {"zero": [False], "estimate": [True], "auto": [False, True]}[opts.initial_state]
    for n in opts.orders:
        sm = sub.model(n, feedthrough)
        scored = _x0_scores((sm.A, sm.B, sm.C, sm.D, sm.K, sm.noise_variance), data, n, feedthrough, x0_options)
        _, est_x0, d, E = min(scored, key=lambda s_: s_[0])
        row = {
            "order": n, "hankel_sv": float(sub.singular_values[n - 1]),
            "loss": metrics.loss_function(E), "aic": metrics.aic(E, d), "fpe": metrics.fpe(E, d),
            "n_parameters": d, "fit_prediction": [float(f) for f in metrics.fit_percent(data.y, data.y - E)],
            "stable": is_stable(sm.A, False), "stabilised": sm.stabilised,
            "initial_state": "estimate" if est_x0 else "zero",
        }
        if len(scored) == 2:
            row["aic_zero_x0"], row["aic_estimated_x0"] = float(scored[0][0]), float(scored[1][0])
        rows.append(row)
        models[n] = sm
        say(f"order {n}{' with D' if feedthrough else ''}: AIC {row['aic']:.1f}, FPE {row['fpe']:.4g}, "
            f"loss {row['loss']:.4g}" + (" (stabilised)" if sm.stabilised else ""))
    return rows, models


def _x0_scores(mats: tuple, data: IOData, n: int, feedthrough: bool, x0_options: Sequence[bool]
               ) -> list[tuple[float, bool, int, np.ndarray]]:
    """(AIC, x0 estimated, parameter count, one-step errors (N, p)) of the innovations model
    ``mats`` on ``data`` for each initial-state option: the lowest AIC (the first on a tie, zero
    x0 before estimated) is MATLAB's 'auto' initial state."""
    scored = []
    for est_x0 in x0_options:
        d = n_parameters(n, data.m, data.p, feedthrough, est_x0)
        E, _ = one_step(mats, data.Ts, data, est_x0)
        scored.append((metrics.aic(E, d), est_x0, d, E))
    return scored


def _choose_feedthrough(scans: dict[bool, tuple[list[dict], dict]], option: bool | str, m: int,
                        say: Callable[[str], None]) -> tuple[bool, str]:
    """(feedthrough, rule): the given choice, or with ``"auto"`` the structure whose order scan
    reaches the lower AIC (over its stable orders); none for a record without inputs (m = 0)."""
    if not m:
        return False, "feedthrough zero (the record has no input)"
    if option != "auto":
        return bool(option), f"feedthrough {'estimated' if option else 'zero'} (given)"
    best = {ft: float(min(r["aic"] for r in _aic_pool(rows))) for ft, (rows, _models) in scans.items()}
    chosen = best[True] < best[False]
    rule = (f"feedthrough (auto): {'estimated' if chosen else 'zero'}, lower minimum AIC over the orders "
            f"(with D {best[True]:.1f}, without {best[False]:.1f})")
    say(rule)
    return chosen, rule


def _noise_max(opts: SsestOptions) -> int:
    """Largest order of the simulation candidate's separate noise model: the largest candidate
    order; 0 (one state vector) when a single order is asked for."""
    return max(opts.orders) if len(opts.orders) > 1 else 0


def _pem_options(opts: SsestOptions, domain: str, initial_state: str) -> PemOptions:
    return PemOptions(domain=domain, feedthrough=opts.feedthrough, initial_state=initial_state,
                      max_iterations=opts.max_iterations, max_passes=opts.max_passes,
                      budget_seconds=opts.budget_seconds)


def _select(data: IOData, opts: SsestOptions, hz: tuple, aic_order: int, aic_rule: str, x0_choice: dict[int, str],
            say: Callable[[str], None]) -> dict:
    """Step 3: the chosen order and kind, with the candidate table and the rule."""
    kinds = opts.kinds()
    pem_orders, notes = _pem_orders(data, opts)
    for msg in notes:
        say(msg)

    def by_aic(why: str = "") -> dict:
        rule = (aic_rule if len(opts.orders) > 1 else f"order {aic_order} given") + why
        kind = kinds[0] if len(kinds) == 1 else "prediction"
        if aic_order not in pem_orders:
            kind, rule = "subspace", rule + " (the PEM Jacobian is above its limit: subspace estimate)"
        say(f"chosen order {aic_order} ({rule}), {kind}")
        return {"order": aic_order, "kind": kind, "rule": rule, "candidates": [], "aic_order": aic_order,
                "notes": notes}

    if opts.selection == "aic" or (len(opts.orders) == 1 and len(kinds) == 1):
        return by_aic()
    try:
        cands, chosen, rule, fitted = cross_validate(
            data, hz, list(opts.orders), kinds, aic_order, x0_choice, _pem_options(opts, "discrete", "zero"),
            int(opts.k_step), _noise_max(opts), say, pem_orders)
    except IdentificationError as exc:  # a record too short to hold a part out: the one-step AIC decides
        return by_aic(f" (no {exc})")
    say(f"chosen order {chosen.order}, {chosen.kind} ({rule})")
    return {"order": chosen.order, "kind": chosen.kind, "rule": rule, "aic_order": aic_order,
            "aic_rule": aic_rule, "candidates": [c.as_dict() for c in cands], "fitted": fitted, "notes": notes}


def _initial_state(data: IOData, opts: SsestOptions, sm: SubspaceModel, n: int, kind: str, scan_choice: str,
                   say: Callable[[str], None]) -> str:
    """Step 4: "zero" or "estimate" for the final refinement.

    'auto' with the simulation kind compares the AIC of the start's simulation errors (the
    criterion that is minimised); otherwise the order scan's one-step AIC decides.
    """
    if opts.initial_state != "auto":
        return opts.initial_state
    resolved = scan_choice
    if kind == "simulation":
        sim = (sm.A, sm.B, sm.C, sm.D, np.zeros_like(sm.K), sm.noise_variance)
        best = min(_x0_scores(sim, data, n, opts.feedthrough, [False, True]), key=lambda s_: s_[0])
        resolved = "estimate" if best[1] else "zero"
    say(f"initial state (auto): {'estimated' if resolved == 'estimate' else 'zero'} at order {n} "
        f"(lower AIC of the {'simulation' if kind == 'simulation' else 'one-step prediction'} errors)")
    return resolved


def _warm_start(sm: SubspaceModel, fitted: Fitted | None) -> SubspaceModel | None:
    """The chosen candidate's PEM fit on the cross-validation's fit part, as a start on the whole
    record (near an optimum there: few iterations); None when the candidate has none."""
    if fitted is None or fitted.fit is None:
        return None
    f = fitted.fit
    return SubspaceModel(A=f.A, B=f.B, C=f.C, D=f.D, K=f.K, noise_variance=f.noise_variance,
                         notes=[nt for nt in sm.notes if "stopped at budget" not in nt])


def focus_loss(fitted: Fitted, data: IOData, estimate_x0: bool) -> float:
    """The criterion the kind minimises, on ``data``: det(E'E/N) of the one-step prediction
    errors, for the simulation kind of the plant's simulation errors (its noise states left out)."""
    if fitted.kind != "simulation":
        return metrics.loss_function(fitted.residuals)
    n = fitted.A.shape[0] - fitted.noise_order
    plant = (fitted.A[:n, :n], fitted.B[:n], fitted.C[:, :n], fitted.D, np.zeros((n, data.p)),
             fitted.noise_variance)
    return metrics.loss_function(one_step(plant, fitted.Ts, data, estimate_x0)[0])


def _final(data: IOData, opts: SsestOptions, sm: SubspaceModel, warm: SubspaceModel | None, kind: str,
           initial_state: str, say: Callable[[str], None]) -> Fitted:
    """Step 5: the chosen candidate estimated on the whole record, in the asked domain, from the
    whole record's subspace estimate and, when there is one, the candidate's warm start; the
    start whose result has the lower focus criterion is kept (a local search from two starts,
    Ljung 1999 sec. 10.5), the warm start on a tie."""
    results = []
    for label, start in (("warm start", warm), ("subspace start", sm)):
        if start is None:
            continue
        t0 = time.perf_counter()
        fitted = fit_candidate(data, start, kind, _pem_options(opts, opts.domain, initial_state), _noise_max(opts))
        loss = focus_loss(fitted, data, initial_state == "estimate")
        results.append((loss, label, fitted))
        if fitted.pem:
            info = fitted.pem
            say(f"PEM ({kind} focus, {label}): {info['iterations']} iterations, {info['evaluations']} evaluations, "
                f"{time.perf_counter() - t0:.2f} s, kept={fitted.method != 'CVA subspace'}, criterion {loss:.6g}"
                + (f" (stopped at budget {opts.budget_seconds:g} s)" if info["stopped_at_budget"] else ""))
    # a non-finite criterion never wins; min keeps the first (the warm start) on a tie
    loss, label, fitted = min(results, key=lambda r: (not np.isfinite(r[0]), r[0]))
    if len(results) > 1:
        say(f"final estimate: the {label}'s (lower {kind} criterion on the estimation record)")
        fitted.pem = dict(fitted.pem, start=label, starts={lb: ls for ls, lb, _ in results})
    return fitted


def _assemble(data: IOData, opts: SsestOptions, final: Fitted, sel: dict, rows: list[dict], sub: Subspace,
              hz: tuple, resolved: str, notes: list[str], ft_rule: str) -> IdentResult:
    """Step 6: model with provenance, parameter vector and covariance, and the criteria."""
    m, p = data.m, data.p
    cont = opts.domain == "continuous"
    chosen = sel["order"]
    model = _model(final.mats, final.Ts, data, "ssest")
    notes = notes + list(final.notes)
    E, x0 = final.residuals, final.x0
    fit = final.fit
    n_det = model.n - final.noise_order
    if fit is not None and fit.A.shape[0] == n_det:
        theta, cov, names, unpack = fit.theta, fit.covariance, fit.theta_names, fit.unpack
    else:
        unpack = unpacker(n_det, m, p, opts.feedthrough)
        G = (final.A[:n_det, :n_det], final.B[:n_det], final.C[:, :n_det], final.K[:n_det])
        theta = np.concatenate([a.ravel() for a in G] + ([final.D.ravel()] if opts.feedthrough else []))
        cov, names = (fit.covariance if fit is not None and fit.theta.shape == theta.shape else None), \
            theta_names(n_det, m, p, opts.feedthrough)

    def rebuild(th: np.ndarray, base=model, unpack=unpack, n_det=n_det) -> StateSpaceModel:
        A, B, C, D, K = unpack(np.asarray(th, dtype=float))
        Aj, Bj, Cj, Kj = base.A.copy(), base.B.copy(), base.C.copy(), base.K.copy()
        Aj[:n_det, :n_det], Bj[:n_det], Cj[:, :n_det] = A, B, C
        if n_det == base.n:
            Kj = K
        return base.with_changes(A=Aj, B=Bj, C=Cj, D=D, K=Kj, provenance=dict(base.provenance))

    stable = is_stable(model.A, cont)
    if not stable:
        msg = (f"ssest: the identified order-{chosen} model is unstable "
               f"(poles {np.round(np.linalg.eigvals(model.A), 4).tolist()})")
        notes.append(msg)
        warnings.warn(msg, RuntimeWarning, stacklevel=3)
    estimate_x0 = resolved == "estimate"
    d = n_parameters(model.n, m, p, opts.feedthrough, estimate_x0)
    yhat = data.y - E
    pem_info = {k: v for k, v in final.pem.items() if k != "noise_model_aic"}
    model.provenance = {
        "method": f"ssest ({final.method})", "domain": opts.domain, "data": data.name,
        "chosen_order": chosen, "candidate_kind": final.kind, "noise_model_order": final.noise_order,
        "order_rule": sel["rule"], "selection": opts.selection if sel["candidates"] else "aic",
        "horizons": list(hz),
        "fit_estimation_percent": [float(f) for f in metrics.fit_percent(data.y, yhat)],
        "fit_focus": final.kind if final.kind != "subspace" else opts.focus,
        "fpe": metrics.fpe(E, d), "mse": [float(v) for v in metrics.mse(data.y, yhat)],
        "loss": metrics.loss_function(E), "aic": metrics.aic(E, d), "n_parameters": d,
        "initial_state": resolved, "initial_state_option": opts.initial_state, "feedthrough": opts.feedthrough,
        "stable": stable, "pem": pem_info, "warnings": notes,
    }
    if estimate_x0:
        model.provenance["x0_estimation"] = [float(v) for v in x0]
    model.provenance["feedthrough_rule"] = ft_rule
    return IdentResult(
        model=model, theta=theta, theta_names=names, covariance=cov, rebuild=rebuild, residuals=E,
        criteria={"orders": rows, "chosen_order": chosen, "order_rule": sel["rule"],
                  "aic_order": sel["aic_order"], "candidate_kind": final.kind,
                  "candidates": sel["candidates"], "selection_rule": sel["rule"] if sel["candidates"] else None,
                  "k_step": int(opts.k_step), "canonical_correlations": [float(s) for s in sub.singular_values],
                  "horizons": list(hz), "x0": [float(v) for v in x0], "pem": final.pem,
                  "feedthrough_rule": ft_rule})


def _aic_pool(rows: list[dict]) -> list[dict]:
    """The order-scan rows the AIC choices look at: the stable orders with a finite AIC (all rows if none)."""
    return [r for r in rows if r["stable"] and np.isfinite(r["aic"])] or rows


def _choose(rows: list[dict], m: int, p: int) -> tuple[int, str]:
    """Chosen order and the rule text (see module docstring, step 3)."""
    pool = _aic_pool(rows)
    best = min(pool, key=lambda r: r["aic"])
    # one order's worth of parameters: m + 2 p, plus one initial state when x0 is estimated
    margin = 2.0 * (m + 2 * p + (1 if best.get("initial_state") == "estimate" else 0))
    near = [r for r in pool if r["aic"] <= best["aic"] + margin and r["order"] <= best["order"]]
    chosen = min(near, key=lambda r: r["order"])
    rule = (f"minimum AIC at order {best['order']}; smallest stable order within {margin:g} "
            f"(one order's AIC penalty) of it")
    return int(chosen["order"]), rule

