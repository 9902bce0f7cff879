"""One ``identify`` run: load the records, estimate, validate, the optional uncertainty and order
sweep, then write the model file and the report and print the summary."""
from __future__ import annotations

import time
import warnings
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..errors import KfEstimatorError
from ..model.model_file import save_model
from ..model.statespace import StateSpaceModel
from .errors import IdentificationError
from .identify_data import Records, load_records
from .identify_estimate import chosen_order, estimate, named
from .identify_options import IdentifyOptions, Progress
from .identify_output import build_summary, print_summary, write_figures
from .identify_validate import validate
from .result import IdentResult
from .validation import stability


# -- uncertainty and order sweep ---------------------------------------------------------------
def uncertainty_section(result: IdentResult, model: StateSpaceModel, opts: IdentifyOptions,
                        say: Progress, omega: np.ndarray) -> dict[str, Any]:
    """Parameter table, Monte-Carlo models, their pole/zero cloud and Bode band
    (:mod:`kf_estimator.identification.uncertainty`). Keys starting with '_' hold arrays for
    the figures and are not written to summary.json."""
    from . import uncertainty as unc

    n = opts.monte_carlo
    say(f"Monte-Carlo: {n} models from the parameter covariance (seed {opts.seed})")
    try:
        table = unc.parameter_table(result)
        models = [m.with_changes(inputs=model.inputs, outputs=model.outputs)
                  for m in unc.monte_carlo(result, n, seed=opts.seed)]
    except IdentificationError as err:
        raise IdentificationError(f"--uncertainty: {err}") from None
    cloud = unc.pole_zero_cloud(models)
    band = unc.bode_band(models, omega, percentiles=(2.5, 50.0, 97.5), nominal=model)
    stab = [stability(m).stable for m in models]
    pole_std = np.std(cloud.poles, axis=0) if len(cloud.poles) else np.zeros(0)
    return {
        "n_models": n, "seed": opts.seed, "parameters": table,
        "significant_std_percent": unc.SIGNIFICANT_STD_PERCENT,
        "stable_fraction": float(np.mean(stab)),
        "pole_std": [[float(z.real), float(z.imag)] for z in pole_std],
        "bode_band_percentiles": list(band.percentiles),
        "_cloud": cloud, "_band": band,
    }


def sweep_orders(p: int, den: Sequence[int] | None,
                 num: Sequence[str] | None) -> tuple[list[int], list[tuple[int, ...]]]:
    """Denominator orders and numerator-order tuples of the sweep (defaults: seed 001's for 2 outputs)."""
    from .order_sweep import SEED_DEN_ORDERS, SEED_NUM_ORDERS

    dens = list(den) if den else list(SEED_DEN_ORDERS)
    if num:
        try:
            nums = [tuple(int(v) for v in item.split(",")) for item in num]
        except ValueError:
            raise IdentificationError(f"--sweep-num: expected tuples like 0,2 (one order per output), "
                                      f"found {num}") from None
    elif p == len(SEED_NUM_ORDERS[0]):
        nums = [tuple(t) for t in SEED_NUM_ORDERS]
    else:
        nums = [(k,) * p for k in range(4)]
    for t in nums:
        if len(t) != p:
            raise IdentificationError(f"--sweep-num: {','.join(map(str, t))} has {len(t)} orders, "
                                      f"the data has {p} outputs")
    return dens, nums


def order_sweep_section(rec: Records, result: IdentResult, opts: IdentifyOptions, say: Progress) -> dict[str, Any]:
    """The seed-001 numerator x denominator sweep (:mod:`kf_estimator.identification.order_sweep`)."""
    from .order_sweep import order_sweep

    dens, nums = sweep_orders(rec.est.p, opts.sweep_den, opts.sweep_num)
    weighting = result.criteria.get("weighting")
    say(f"order sweep: denominators {dens} x numerators {[list(t) for t in nums]}")
    rows = order_sweep(rec.data_arg(), dens, nums,
                       output_covariance=None if weighting is None else np.asarray(weighting, dtype=float),
                       progress=say)
    table = np.full((len(dens), len(nums), rec.est.p), np.nan)
    for r in rows:
        if r["status"] == "ok":
            table[dens.index(r["den_order"]), nums.index(tuple(r["num_orders"]))] = r["fit_energy_percent"]
    best = [r for r in rows if r["status"] == "ok"]
    best = max(best, key=lambda r: float(np.mean(r["fit_energy_percent"]))) if best else None
    return {"den_orders": dens, "num_orders": [list(t) for t in nums], "fit": "fit_energy_percent (seed 001 FIT)",
            "rows": [{k: v for k, v in r.items() if k != "theta"} for r in rows],
            "best": None if best is None else {"den_order": best["den_order"], "num_orders": best["num_orders"],
                                               "fit_energy_percent": best["fit_energy_percent"]},
            "_table": table}


# -- the run -------------------------------------------------------------------------------------
def _estimate_recording_warnings(opts: IdentifyOptions, rec: Records,
                                 say: Progress) -> tuple[IdentResult, list[str], float]:
    """The estimate, the warnings it raised (also shown as progress) and its wall time in seconds."""
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = estimate(opts, rec, say)
    notes = [str(w.message) for w in caught]
    for n in notes:
        say(f"warning: {n}")
    return result, notes, time.perf_counter() - t0


def _make_folder(path: str, option: str) -> None:
    """Create the output folder of ``option``; one that cannot be made is the user's to fix."""
    try:
        Path(path).mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise KfEstimatorError(f"{option} '{path}': cannot create the folder ({err.strerror or err})") from None


def _write_model(model: StateSpaceModel, path: str) -> None:
    try:
        save_model(model, path)
    except OSError as err:
        raise KfEstimatorError(f"--out '{path}': cannot write the model file ({err.strerror or err})") from None


def run(opts: IdentifyOptions, say: Progress) -> dict[str, Any]:
    """The whole ``identify`` run; returns the summary (also written to --report DIR)."""
    opts.check()
    rec = load_records(opts, say)
    result, notes, seconds = _estimate_recording_warnings(opts, rec, say)
    model = named(result.model, rec)
    checks = validate(model, result, rec, opts, say)
    order = chosen_order(opts, result)

    from .uncertainty import frequency_grid
    est = rec.est
    omega = frequency_grid(model, n=300, lowest=2 * np.pi / (est.N * est.Ts))
    extras: dict[str, Any] = {}
    if opts.uncertainty:
        extras["uncertainty"] = uncertainty_section(result, model, opts, say, omega)
    if opts.order_sweep:
        extras["order_sweep"] = order_sweep_section(rec, result, opts, say)

    summary, model = build_summary(opts, rec, result, model, checks, order, seconds, notes, extras)
    if opts.out:
        _write_model(model, opts.out)
        summary["model_file"] = str(opts.out)
        say(f"model written to {opts.out}")
    if opts.report:
        from .report import write_summary
        _make_folder(opts.report, "--report")
        say(f"writing the report to {opts.report}")
        summary["figures"] = write_figures(opts.report, rec, model, result, checks, extras, order, omega)
        write_summary(summary, opts.report)
    print_summary(summary, checks.ce, checks.cv, est.output_names, checks.k, checks.stab)
    return summary
