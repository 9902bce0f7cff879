"""What ``identify`` reports: the summary (``summary.json``), the model's provenance, the printed
fit table and figures, and the report's PNG figures."""
from __future__ import annotations

from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .. import __version__
from ..model.statespace import StateSpaceModel
from . import metrics
from .identify_data import Records
from .identify_options import IdentifyOptions
from .identify_validate import Validation
from .result import IdentResult
from .validation import Comparison, ResidualAnalysis, Stability

TOOL = "kf_estimator identify"


def _fits(c: Comparison | None) -> dict[str, list[float]] | None:
    if c is None:
        return None
    return {"simulation": c.fit_sim.tolist(), "prediction_1": c.fit_1.tolist(), f"prediction_{c.k}": c.fit_k.tolist(),
            "simulation_energy": metrics.fit_energy_percent(c.y, c.y_sim).tolist()}


def _resid_summary(r: ResidualAnalysis | None) -> dict[str, Any] | None:
    if r is None:
        return None
    return {"confidence": r.confidence, "max_lag": int(r.lags[-1]), "white": r.white.tolist(),
            "auto_outside": r.auto_outside.tolist(), "auto_bound": r.auto_bound,
            "independent": r.independent.tolist(), "cross_outside": r.cross_outside.tolist(),
            "cross_bound": r.cross_bound.tolist()}


def _data_section(rec: Records) -> dict[str, Any]:
    est = rec.est
    return dict(rec.info, inputs=[{"channel": c, "name": n, "unit": u} for c, n, u in
                                  zip(rec.inputs, est.input_names, est.input_units)],
                outputs=[{"channel": c, "name": n, "unit": u} for c, n, u in
                         zip(rec.outputs, est.output_names, est.output_units)])


def build_summary(opts: IdentifyOptions, rec: Records, result: IdentResult, model: StateSpaceModel,
                  checks: Validation, order: Any, seconds: float, notes: list[str],
                  extras: dict[str, Any]) -> tuple[dict[str, Any], StateSpaceModel]:
    """The run's summary and the model to write (named, with its provenance and data offsets).

    Parameters
    ----------
    opts, rec, result : the options, the records and the identification result.
    model : the identified model with the data's signal names.
    checks : its validation.
    order : the order as the user knows it (int, or the polynomial order vector).
    seconds : wall time of the estimation.
    notes : the warnings raised by the estimation.
    extras : the uncertainty / order-sweep sections (keys starting with '_' are dropped).
    """
    est = rec.est
    ce, cv, stab, coh = checks.ce, checks.cv, checks.stab, checks.coh
    summary: dict[str, Any] = {
        "tool": TOOL, "version": __version__,
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "arguments": opts.argv,
        "data": _data_section(rec),
        "method": opts.method, "domain": model.domain, "Ts": model.Ts, "order": order,
        "n_states": model.n, "estimation_seconds": seconds, "k_step": checks.k,
        "orders_tried": result.criteria.get("orders"),
        "order_rule": result.criteria.get("order_rule"),
        "fit": {"estimation": _fits(ce), "validation": _fits(cv)},
        "outputs": [{"name": n, "unit": u,
                     "estimation": {key: v[i] for key, v in _fits(ce).items()},
                     "validation": ({key: v[i] for key, v in _fits(cv).items()} if cv is not None else None)}
                    for i, (n, u) in enumerate(zip(est.output_names, est.output_units))],
        "fpe": checks.fpe, "mse": checks.mse,
        "stable": stab.stable, "stability_margin": stab.margin,
        "poles": [[float(z.real), float(z.imag)] for z in stab.poles],
        "residuals": {"estimation": _resid_summary(checks.re), "validation": _resid_summary(checks.rv)},
        "coherence": ({"nperseg": coh.nperseg, "mean": np.mean(coh.gamma2, axis=0).tolist()}
                      if coh is not None else None),
        "parameters": [{"name": q.name, "value": q.value, "std": q.std} for q in model.parameters] or None,
        "warnings": notes + list(model.provenance.get("warnings", [])),
        **{key: {k: v for k, v in sec.items() if not k.startswith("_")} for key, sec in extras.items()},
    }
    model = model.with_changes(name=opts.name or _default_name(opts), provenance=provenance(model, summary, opts))
    if rec.info.get("input_offset") is not None:
        model = model.with_changes(extra=dict(model.extra, input_offset=rec.info["input_offset"],
                                              output_offset=rec.info["output_offset"]))
    return summary, model


def _default_name(opts: IdentifyOptions) -> str:
    stem = Path(opts.data[0]).stem or "data"
    return f"{stem}_{opts.method}"


def provenance(model: StateSpaceModel, summary: dict[str, Any], opts: IdentifyOptions) -> dict[str, Any]:
    """The model file's provenance: the estimator's, with the data, options and figures of the run."""
    prov = dict(model.provenance)
    detail = prov.pop("method", None)
    prov.update({
        "method": {"ss": "ssest", "grey": "greyest"}.get(opts.method, opts.method),
        "method_detail": detail, "structure": opts.structure if opts.method == "grey" else None,
        "data": summary["data"]["source"], "validation_data": summary["data"]["validation_source"],
        "split": opts.split, "channels": {"inputs": [c["channel"] for c in summary["data"]["inputs"]],
                                          "outputs": [c["channel"] for c in summary["data"]["outputs"]]},
        "decimate": opts.decimate, "detrend": bool(opts.detrend), "order": summary["order"],
        "fit_percent": summary["fit"], "fpe": summary["fpe"], "mse": summary["mse"],
        "stable": summary["stable"], "created": summary["created"],
        "tool": TOOL, "tool_version": __version__,
    })
    return {k: v for k, v in prov.items() if v is not None}


# -- printing ------------------------------------------------------------------------------------
def fit_table(names: Sequence[str], k: int, ce: Comparison, cv: Comparison | None) -> str:
    """The fit table (per output: estimation / validation fit of simulation, 1-step, k-step)."""
    w = max([len(n) for n in names] + [6])
    head = f"{'':{w}}  {'estimation fit [%]':^28}  {'validation fit [%]':^28}"
    cols = f"{'output':{w}}  " + "  ".join(f"{'sim':>8} {'1-step':>9} {f'{k}-step':>9}" for _ in range(2))
    lines = [head, cols]
    for i, n in enumerate(names):
        row = f"{n:{w}}  {ce.fit_sim[i]:8.2f} {ce.fit_1[i]:9.2f} {ce.fit_k[i]:9.2f}"
        row += (f"  {cv.fit_sim[i]:8.2f} {cv.fit_1[i]:9.2f} {cv.fit_k[i]:9.2f}" if cv is not None
                else f"  {'-':>8} {'-':>9} {'-':>9}")
        lines.append(row)
    return "\n".join(lines)


def _print_uncertainty(unc: dict[str, Any]) -> None:
    print(f"parameters (std from the estimation; {unc['n_models']} Monte-Carlo models, "
          f"{100 * unc['stable_fraction']:.1f} % stable):")
    for row in unc["parameters"]:
        flag = "" if row["significant"] else f"  (std > {unc['significant_std_percent']:g} %: not significant)"
        print(f"  {row['name']:>12} = {row['value']: .6g} +- {row['std']:.3g}  ({row['std_percent']:.3g} %){flag}")


def _print_sweep(sweep: dict[str, Any]) -> None:
    print("order sweep (seed-001 FIT % per output; rows: denominator order, columns: numerator orders)")
    print("      " + "".join(f"{','.join(map(str, t)):>18}" for t in sweep["num_orders"]))
    for d in sweep["den_orders"]:
        cells = []
        for t in sweep["num_orders"]:
            r = next(r for r in sweep["rows"] if r["den_order"] == d and list(r["num_orders"]) == list(t))
            cells.append(" ".join(f"{v:7.2f}" if abs(v) < 1e4 else f"{v:7.0e}" for v in r["fit_energy_percent"])
                         if r["status"] == "ok"
                         else ("N/A" if r["status"] == "n/a" else "failed"))
        print(f"{d:>5} " + "".join(f"{c:>18}" for c in cells))


def print_summary(summary: dict[str, Any], ce: Comparison, cv: Comparison | None, names: Sequence[str],
                  k: int, stab: Stability) -> None:
    """Print the fit table and the one-line figures to stdout."""
    dom = f"{summary['domain']}" + (f", Ts = {summary['Ts']:g} s" if summary["Ts"] else "")
    print(f"method {summary['method']}, order {summary['order']} ({dom}), "
          f"{summary['n_states']} states, identified in {summary['estimation_seconds']:.1f} s")
    print(fit_table(names, k, ce, cv))
    radius = "max |pole|" if stab.domain == "discrete" else "max Re(pole)"
    value = 1.0 - stab.margin if stab.domain == "discrete" else -stab.margin
    print(f"FPE {summary['fpe']:.6g}   MSE {', '.join(f'{v:.6g}' for v in summary['mse'])}   "
          f"{'stable' if stab.stable else 'UNSTABLE'} ({radius} {value:.6g})")
    for which in ("estimation", "validation"):
        r = summary["residuals"][which]
        if r:
            print(f"residuals ({which}): autocorrelation lags outside the {100 * r['confidence']:g} % bound "
                  f"{r['auto_outside']} of {r['max_lag']}; cross-correlation {r['cross_outside']} of "
                  f"{2 * r['max_lag'] + 1}")
    if summary.get("uncertainty"):
        _print_uncertainty(summary["uncertainty"])
    if summary.get("order_sweep"):
        _print_sweep(summary["order_sweep"])
    if summary.get("model_file"):
        print(f"model: {summary['model_file']}")


# -- figures -------------------------------------------------------------------------------------
def _frequency_figures(out: Path, model: StateSpaceModel, rec: Records, unc: dict[str, Any],
                       omega: np.ndarray) -> list[Path]:
    """Bode plot (with the Monte-Carlo band when there is one) and pole-zero map (with its cloud)."""
    from . import report
    from . import uncertainty as unc_mod

    est = rec.est
    names = est.output_names
    band = unc.get("_band") or unc_mod.bode_band([model], omega, percentiles=(50.0,), nominal=model)
    has_band = "_band" in unc
    paths = [report.plot_bode(
        band.omega, band.nominal_magnitude, band.nominal_phase_deg,
        band.magnitude[[0, -1]] if has_band else None, band.phase_deg[[0, -1]] if has_band else None,
        unc.get("n_models", 0), names, est.input_names, out / "bode.png")]
    nominal = unc_mod.pole_zero_cloud([model])
    cloud = unc.get("_cloud")
    zeros = [nominal.zeros.get((i, 0), [np.zeros(0)])[0] for i in range(model.p)]
    zero_cloud = [np.concatenate(cloud.zeros.get((i, 0), [np.zeros(0)])) for i in range(model.p)] if cloud else None
    paths.append(report.plot_pole_zero(nominal.poles[0], zeros, model.is_discrete, out / "pole_zero.png",
                                       cloud.poles if cloud else None, zero_cloud, names))
    return paths


def write_figures(folder: str, rec: Records, model: StateSpaceModel, result: IdentResult, checks: Validation,
                  extras: dict[str, Any], order: Any, omega: np.ndarray) -> list[str]:
    """All PNGs of the report; returns their file names."""
    from . import report

    out = Path(folder)
    est = rec.est
    names, units = est.output_names, est.output_units
    ce, cv, re_, rv, coh = checks.ce, checks.cv, checks.re, checks.rv, checks.coh
    paths = [report.plot_compare(ce, names, units, out / "compare_estimation.png")]
    if cv is not None:
        paths.append(report.plot_compare(cv, names, units, out / "compare_validation.png"))
    paths.append(report.plot_residuals(re_, names, est.input_names, out / "residuals_estimation.png",
                                       "(estimation data)"))
    if rv is not None:
        paths.append(report.plot_residuals(rv, names, est.input_names, out / "residuals_validation.png",
                                           "(validation data)"))
    if coh is not None:
        paths.append(report.plot_coherence(coh, names, est.input_names, est.input_units, out / "coherence.png"))
    rows = result.criteria.get("orders")
    if rows and len(rows) > 1:
        numeric = [{k: v for k, v in r.items() if k in ("order", "hankel_sv", "loss", "aic", "fpe")} for r in rows]
        paths.append(report.plot_order_selection(numeric, order if isinstance(order, int) else None,
                                                 out / "order_selection.png"))
    if est.m:
        paths += _frequency_figures(out, model, rec, extras.get("uncertainty", {}), omega)
    sweep = extras.get("order_sweep")
    if sweep is not None:
        cols = [",".join(map(str, t)) for t in sweep["num_orders"]]
        paths.append(report.plot_order_sweep(sweep["_table"], [str(d) for d in sweep["den_orders"]], cols,
                                             names, out / "order_sweep.png", value="seed-001 FIT [%]"))
    return [p.name for p in paths]
