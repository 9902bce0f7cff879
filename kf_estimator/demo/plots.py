"""The main job's PNG figures (matplotlib, Agg backend).

Seed 000 (node replays): per filter, measured vs predicted motor speed at 1-step and 10-step
prediction with the 1-step innovations and their +-3 sigma bounds (sigma = the node's
published innovation std), and a bar chart of the fit table. Seed 001 (the Kalman study of
:mod:`kf_estimator.demo.uav_kalman`): measured vs filtered outputs and velocity, innovations
with +-3 sigma bounds, the states, the convergence of diag P(N|N) to the steady-state value,
and the Q sweep with the likelihood. The identification's compare, Bode, pole-zero, coherence
and order-sweep figures come from :mod:`kf_estimator.identification.report` (``identify
--report``) and are only linked.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..identification.metrics import fit_percent  # noqa: E402
from ..identification.report import save_figure as _save  # noqa: E402
from .uav_kalman import velocity  # noqa: E402


def plot_filter(label: str, recorded: Mapping[int, Any], path: Path) -> Path:
    """Measured vs predicted motor speed per correction rate, then the 1-step innovations +-3 sigma.

    ``recorded``: correction_every -> :class:`kf_estimator.demo.fits.Recorded`.
    """
    rates = sorted(recorded)
    fig, axes = plt.subplots(len(rates) + 1, 1, figsize=(9, 2.6 * (len(rates) + 1)), sharex=True, squeeze=False)
    for ax, every in zip(axes[:, 0], rates):
        r = recorded[every]
        fit = float(fit_percent(r.y, r.y_pred)[0])
        ax.plot(r.t, r.y, color="0.2", lw=0.9, label="measured")
        name = "1-step" if every == 1 else f"{every}-step (correct every {every})"
        ax.plot(r.t, r.y_pred, lw=0.8, ls="--", label=f"{name} predicted, fit {fit:.2f} %")
        ax.set_ylabel("motor speed [rad/s]")
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
    ax = axes[-1, 0]
    r = recorded[rates[0]]
    ok = np.isfinite(r.innovation)
    ax.fill_between(r.t, -3 * r.innovation_std, 3 * r.innovation_std, color="C1", alpha=0.2,
                    label="+-3 sigma (innovation std)")
    ax.plot(r.t[ok], r.innovation[ok], lw=0.6, color="C0", label=f"innovation ({rates[0]}-step)")
    inside = float(np.mean(np.abs(r.innovation[ok]) <= 3 * r.innovation_std[ok])) * 100 if ok.any() else float("nan")
    if ok.any():  # the start transient (P0) would squash the rest
        lim = 1.3 * max(float(np.percentile(np.abs(r.innovation[ok]), 99.5)),
                        float(np.percentile(3 * r.innovation_std[ok], 50)))
        ax.set_ylim(-lim, lim)
    ax.set_title(f"{inside:.1f} % of the innovations inside +-3 sigma", fontsize=9)
    ax.set_ylabel("innovation [rad/s]")
    ax.set_xlabel("time [s]")
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    axes[0, 0].set_title(f"Seed 000 robot arm, validation bag: {label}")
    return _save(fig, path)


def plot_fit_table(rows: Sequence[Mapping[str, Any]], path: Path) -> Path:
    """Bar chart of the seed-000 fit table (1-step vs 10-step per filter); hatched bars: rows run
    on the offline core only."""
    labels = [r["label"] for r in rows]
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(11, 3.8))
    finite = []
    for i, (every, name) in enumerate(((1, "1-step"), (10, "10-step (correct every 10)"))):
        vals = [r.get(f"fit_{every}") if r.get("replayed") else r.get(f"core_{every}") for r in rows]
        vals = [np.nan if v is None else float(v) for v in vals]
        finite += [v for v in vals if np.isfinite(v)]
        bars = ax.bar(x + (i - 0.5) * 0.38, vals, width=0.38, label=name, color=f"C{i}")
        for b, v, r in zip(bars, vals, rows):
            if not r.get("replayed"):
                b.set_hatch("//")
            if np.isfinite(v):
                ax.text(b.get_x() + b.get_width() / 2, v, f"{v:.1f}", ha="center", va="bottom", fontsize=7)
    ax.set_xticks(x, labels, rotation=20, ha="right", fontsize=8)
    ax.set_ylabel("fit % (MATLAB compare)")
    if finite:
        ax.set_ylim(max(0.0, min(finite) - 10.0), 100.0)
    ax.legend(fontsize=8, title="hatched: offline core only", title_fontsize=7, loc="upper left",
              bbox_to_anchor=(1.0, 1.0))
    ax.grid(alpha=0.3, axis="y")
    ax.set_title("Seed 000: online prediction fit per filter (node replays of the validation bag)")
    return _save(fig, path)


def plot_uav_outputs(s: Any, path: Path) -> Path:
    """Measured vs filtered position and acceleration, and the finite-difference velocity vs the truth."""
    run = s.runs["likelihood/time-varying"]
    rows = 3 if s.true_velocity is not None else 2
    fig, axes = plt.subplots(rows, 1, figsize=(9, 2.6 * rows), sharex=True)
    names = [("position", "m", run.fits.position), ("acceleration", "m/s^2", run.fits.acceleration)]
    for i, (name, unit, fit) in enumerate(names):
        ax = axes[i]
        ax.plot(s.t, s.y[:, i], color="0.2", lw=0.8, label="measured")
        ax.plot(s.t, run.trace.y_corr[:, i], lw=0.8, ls="--", label=f"KF estimate C x(N|N), FIT {fit:.3f} %")
        ax.set_ylabel(f"{name} [{unit}]")
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
    if s.true_velocity is not None:
        ax = axes[2]
        ax.plot(s.t[:-1], s.true_velocity, color="0.2", lw=0.8, label="true velocity (simulator)")
        ax.plot(s.t[:-1], velocity(run.trace.y_corr[:, 0], s.Ts), lw=0.8, ls="--",
                label=f"finite difference of the estimated position, FIT {run.fits.velocity:.2f} %")
        ax.set_ylabel("velocity [m/s]")
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time [s]")
    axes[0].set_title(f"Seed 001 UAV, {s.bag}: time-varying KF with Q = {run.q:.3g} (max likelihood)")
    return _save(fig, path)


def plot_uav_innovations(s: Any, path: Path) -> Path:
    """Innovations of position and acceleration with +-3 sqrt(S_ii) bounds (seed 001's confidence plot)."""
    run = s.runs["likelihood/time-varying"]
    tr = run.trace
    fig, axes = plt.subplots(2, 1, figsize=(9, 5.2), sharex=True)
    for i, (name, unit) in enumerate((("position", "m"), ("acceleration", "m/s^2"))):
        ax = axes[i]
        sd = np.sqrt(np.clip(tr.S_diag[:, i], 0.0, None))
        ax.fill_between(s.t, -3 * sd, 3 * sd, color="C1", alpha=0.25, label="+-3 sigma, sigma = sqrt(Py_ii)")
        ax.plot(s.t, tr.innovation[:, i], lw=0.5, color="C0", label="innovation e(N)")
        inside = float(np.mean(np.abs(tr.innovation[:, i]) <= 3 * sd)) * 100
        ax.set_title(f"{name}: {inside:.1f} % inside +-3 sigma", fontsize=9)
        ax.set_ylabel(f"{name} [{unit}]")
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time [s]")
    return _save(fig, path)


def plot_uav_states(s: Any, path: Path) -> Path:
    """The filtered states x(N|N) of the chosen filter."""
    tr = s.runs["likelihood/time-varying"].trace
    n = tr.x.shape[1]
    fig, axes = plt.subplots(n, 1, figsize=(9, 1.8 * n + 0.6), sharex=True, squeeze=False)
    for i in range(n):
        axes[i, 0].plot(s.t, tr.x[:, i], lw=0.8)
        axes[i, 0].set_ylabel(f"x{i + 1}")
        axes[i, 0].grid(alpha=0.3)
    axes[-1, 0].set_xlabel("time [s]")
    axes[0, 0].set_title(f"Seed 001: estimated states x(N|N) (model {s.model_name})")
    return _save(fig, path)


def plot_uav_covariance(s: Any, path: Path) -> Path:
    """diag P(N|N) of the time-varying KF against the steady-state (DARE) value, first seconds."""
    tv = s.runs["likelihood/time-varying"].trace
    k = min(len(s.t), max(50, int(round(3.0 / s.Ts))))
    fig, ax = plt.subplots(figsize=(9, 3.6))
    for i in range(tv.P_diag.shape[1]):
        line, = ax.plot(s.t[:k], tv.P_diag[:k, i], lw=1.0, label=f"P{i + 1}{i + 1}(N|N) time-varying")
        ax.axhline(s.P_steady[i], color=line.get_color(), ls=":", lw=1.0)
    ax.set_yscale("log")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("variance")
    conv = "not within 0.1 %" if s.P_converged_step is None else f"within 0.1 % after {s.P_converged_step * s.Ts:.2f} s"
    ax.set_title(f"Seed 001: P(N) convergence (dotted: steady-state KF from the DARE; {conv})", fontsize=9)
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3, which="both")
    return _save(fig, path)


def plot_q_sweep(s: Any, path: Path) -> Path:
    """The Q sweep: acceleration FIT and innovation log-likelihood vs Q, the two choices marked."""
    q = np.array([r.q for r in s.sweep])
    fig, ax = plt.subplots(figsize=(8, 3.6))
    ax.semilogx(q, [r.fits.acceleration for r in s.sweep], "o-", color="C0", label="FIT acceleration (filtered) %")
    ax.semilogx(q, [r.fits.acceleration_pred for r in s.sweep], "s--", color="C0", alpha=0.6,
                label="FIT acceleration (1-step predicted) %")
    ax.set_xlabel("Q (W = B Q B')")
    ax.set_ylabel("FIT %", color="C0")
    ax2 = ax.twinx()
    ax2.semilogx(q, [r.log_likelihood for r in s.sweep], "^-", color="C3", label="innovation log-likelihood")
    ax2.set_ylabel("log-likelihood", color="C3")
    ax.axvline(s.q_sweep_pick, color="C0", ls=":", lw=1)
    ax.axvline(s.q_auto, color="C3", ls=":", lw=1)
    ax.set_title(f"Seed 001 Q sweep: fit picks Q = {s.q_sweep_pick:g}, likelihood picks Q = {s.q_auto:.3g}", fontsize=9)
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="lower left")
    ax.grid(alpha=0.3, which="both")
    return _save(fig, path)


def write_all(job: Any, recorded: Mapping[tuple[str, int], Any]) -> dict[str, Path]:
    """Every figure of the job into <results>/plots; the paths are kept in ``job.plots``."""
    out = job.results / "plots"
    by_filter: dict[str, dict[int, Any]] = {}
    for (key, every), rec in recorded.items():
        by_filter.setdefault(key, {})[every] = rec
    for row in job.table:
        if row["key"] in by_filter:
            job.plots[f"seed000_{row['key']}"] = plot_filter(row["label"], by_filter[row["key"]],
                                                             out / f"seed000_{row['key']}.png")
    if job.table:
        job.plots["seed000_fits"] = plot_fit_table(job.table, out / "seed000_fits.png")
    if job.uav is not None:
        s = job.uav
        job.plots["seed001_outputs"] = plot_uav_outputs(s, out / "seed001_outputs.png")
        job.plots["seed001_innovations"] = plot_uav_innovations(s, out / "seed001_innovations.png")
        job.plots["seed001_states"] = plot_uav_states(s, out / "seed001_states.png")
        job.plots["seed001_P_convergence"] = plot_uav_covariance(s, out / "seed001_P_convergence.png")
        job.plots["seed001_q_sweep"] = plot_q_sweep(s, out / "seed001_q_sweep.png")
    return job.plots
