"""The main job's printed report and its one-page markdown summary (``<results>/summary.md``).

Both are built from what the steps left in the :class:`kf_estimator.demo.job.Job`: the
identification summaries (``identify --report``'s summary.json), the seed-000 fit table of
the node replays, the seed-001 Kalman study and the figures.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .fits import seed000_table
from .uav_kalman import report_tables

_FIGURES = ("compare_validation.png", "bode.png", "pole_zero.png", "coherence.png", "order_sweep.png")


def _f(x: Any, digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return f"{x:.{digits}f}"


def identification_table(ident: Mapping[str, Mapping[str, Any]]) -> str:
    """Markdown table of every identified model: method, order, fits (validation data), stability."""
    lines = ["| model | what | output | validation fit % (sim / 1-step / k-step) | estimation 1-step fit % | stable |",
             "|---|---|---|---|---:|---|"]
    for name, s in ident.items():
        for out in s.get("outputs") or [{"name": "?", "estimation": {}, "validation": None}]:
            v = out.get("validation") or {}
            e = out.get("estimation") or {}
            k = f"prediction_{s.get('k_step', 10)}"
            lines.append(
                f"| {name} | {s.get('_description', s.get('method', ''))} | {out.get('name')} | "
                f"{_f(v.get('simulation'))} / {_f(v.get('prediction_1'))} / {_f(v.get(k))} | "
                f"{_f(e.get('prediction_1'))} | {s.get('stable', 'n/a')} |")
    return "\n".join(lines)


def identify_printout(job: Any, name: str) -> str:
    """What ``identify`` printed for model ``name`` (fit table, parameters with std, Monte-Carlo,
    order sweep), from its log, plus the coherence summary of its report; '' when absent."""
    log = job.logs / f"identify_{name}.log"
    if not log.is_file():
        return ""
    lines = log.read_text(encoding="utf-8", errors="replace").splitlines()
    start = next((i for i, line in enumerate(lines) if line.startswith("method ")), None)
    if start is None:
        return ""
    out = [line for line in lines[start:] if not line.startswith(("model: ", "["))]
    coh = (job.identification.get(name) or {}).get("coherence")
    if coh:
        mean = ", ".join(f"{float(v):.3f}" for v in np.ravel(coh.get("mean", [])))
        out.append(f"coherence (Welch, Hamming, segments of {coh.get('nperseg')} samples, 50 % overlap): "
                   f"mean gamma^2 per output {mean}")
    return "\n".join(out)


def printed_report(job: Any) -> str:
    """What the demo prints on stdout at the end: the seed-000 table and the seed-001 results."""
    parts = []
    if job.identification:
        parts += ["Identification (models in " + str(job.results / "models") + "):", "",
                  identification_table(job.identification), ""]
    if job.table:
        parts += ["Seed 000 - robot arm validation bag replayed into each node (bag_player -> node -> bag_recorder),",
                  "fit % (MATLAB compare) of the published predictions:", "", seed000_table(job.table), ""]
    uav_ident = identify_printout(job, "seed001_uav_lateral")
    if uav_ident:
        parts += ["Seed 001 - identify's summary of the uav_lateral grey box:", uav_ident, ""]
    if job.uav is not None:
        parts += [report_tables(job.uav), ""]
    for note in job.notes:
        parts.append(f"note: {note}")
    return "\n".join(parts)


def results_json(job: Any) -> dict[str, Any]:
    """The job's figures in machine-readable form (``<results>/results.json``; what the test reads)."""
    out: dict[str, Any] = {
        "quick": job.quick, "timings": job.timings, "notes": job.notes,
        "models": {k: str(v) for k, v in job.models.items()},
        "identification": {k: {"fit": v.get("fit"), "stable": v.get("stable"), "seconds": v.get("_seconds")}
                           for k, v in job.identification.items()},
        "seed000": job.table,
        "replays": {f"{key}_every{every}": {"node_summary": r.node_summary, "player": r.player_summary,
                                            "seconds": r.seconds, "phases": r.phases}
                    for (key, every), r in job.replays.items()},
        "plots": {k: str(v) for k, v in job.plots.items()},
    }
    s = job.uav
    if s is not None:
        out["seed001"] = {
            "bag": s.bag, "V": s.V.tolist(), "q_sweep_pick": s.q_sweep_pick, "q_auto": s.q_auto,
            "observability_rank": s.observability_rank, "reachability_rank": s.reachability_rank, "n": s.n,
            "P_converged_step": s.P_converged_step,
            "sweep": [{"q": r.q, "log_likelihood": r.log_likelihood, **vars(r.fits)} for r in s.sweep],
            "runs": {k: {"q": r.q, "kind": r.kind, "log_likelihood": r.log_likelihood, **vars(r.fits)}
                     for k, r in s.runs.items()},
            "other_bags": {b: {k: vars(f) for k, f in rows.items()} for b, rows in s.other_bags.items()},
        }
    return out


def _link(path: Path, base: Path, text: str) -> str:
    return f"[{text}]({os.path.relpath(path, base)})"


def _image(path: Path, base: Path, text: str) -> str:
    return f"![{text}]({os.path.relpath(path, base)})"


def write_summary(job: Any) -> Path:
    """Write ``<results>/summary.md`` (one page: tables, figures, links) and return its path."""
    base = job.results
    lines = ["# kf_estimator main job", "",
             f"{'Quick run (the first seconds of each bag). ' if job.quick else ''}"
             f"Steps and wall times: " + ", ".join(f"{k} {v:.1f} s" for k, v in job.timings.items()) + ".", ""]
    for note in job.notes:
        lines.append(f"> {note}")
    if job.notes:
        lines.append("")
    if job.identification:
        lines += ["## 1. Identification", "", identification_table(job.identification), ""]
        for name in job.identification:
            folder = base / "identification" / name
            figs = [_link(folder / f, base, f.removesuffix(".png")) for f in _FIGURES if (folder / f).is_file()]
            model = job.models.get(name)
            model_link = _link(model, base, "model file") if model else ""
            lines.append(f"- **{name}**: {model_link}; report {_link(folder, base, 'folder')}"
                         + (": " + ", ".join(figs) if figs else ""))
        lines.append("")
    if job.table:
        lines += ["## 2. Seed 000: online prediction with every node", "",
                  "The robot-arm validation bag replayed with `bag_player --rate 0` into each node (a separate "
                  "process), outputs recorded with `bag_recorder`, fits computed from the recorded bags.", "",
                  seed000_table(job.table), ""]
        if "seed000_fits" in job.plots:
            lines += [_image(job.plots["seed000_fits"], base, "fit table"), ""]
        per = [_link(p, base, k.removeprefix("seed000_")) for k, p in job.plots.items()
               if k.startswith("seed000_") and k != "seed000_fits"]
        if per:
            lines += ["Measured vs predicted and innovations (+-3 sigma) per filter: " + ", ".join(per), ""]
        if "seed000_kf" in job.plots:
            lines += [_image(job.plots["seed000_kf"], base, "KF measured vs predicted"), ""]
    if job.uav is not None:
        lines += ["## 3. Seed 001: Kalman filter on the identified UAV model", ""]
        uav_ident = identify_printout(job, "seed001_uav_lateral")
        if uav_ident:
            lines += ["Identification (uav_lateral grey box, PRBS 1 + 2; validation PRBS 3):", "", "```",
                      uav_ident, "```", ""]
        lines += [report_tables(job.uav), ""]
        for key in ("seed001_outputs", "seed001_innovations", "seed001_q_sweep", "seed001_P_convergence",
                    "seed001_states"):
            if key in job.plots:
                lines.append(_link(job.plots[key], base, key.removeprefix("seed001_").replace("_", " ")))
        lines.append("")
        if "seed001_outputs" in job.plots:
            lines += [_image(job.plots["seed001_outputs"], base, "UAV KF estimates"), ""]
    path = base / "summary.md"
    path.write_text("\n".join(lines), encoding="utf-8")
    (base / "results.json").write_text(json.dumps(results_json(job), indent=1, allow_nan=True), encoding="utf-8")
    return path
