"""Seed 001's state-estimation study: a Kalman filter on the identified UAV lateral model.

Everything runs on the core (:class:`~kf_estimator.estimators.kalman.KalmanFilter` through
:func:`kf_estimator.estimators.multirate.run`); no rclpy. The steps follow the seed::

    x(t+1) = A x(t) + B u(t) + w(t),  w ~ N(0, W),  W = B Q B'     u: set point (m)
    y(t)   = C x(t) + v(t),           v ~ N(0, V)                  y: position (m), acceleration (m/s^2)

* V (2, 2) is measured: the sample covariance (diagonal, as the seed) of the outputs over the
  quiet segment before the excitation starts (:func:`quiet_segment`);
* the Q sweep: for each Q in :data:`Q_SWEEP` the time-varying KF is averaged over ``initial_count``
  random initial states ``x(1) = pinv(C[1]) y(1, 2) + 3 sigma_x rand`` (``sigma_x`` = sqrt of
  diag P(1), P(1) = W, ``rand`` uniform [0, 1) per state, as the seed). For a given Q the gains
  do not depend on the data, so every estimate is affine in x(1) and the average of the runs is
  exactly the run from the average initial state: that one run is what is computed
  (:func:`averaged_run`). The sweep's pick is the Q of the best acceleration fit (the seed's criterion);
* the automatic choice maximises the innovation log-likelihood
  ``-1/2 sum_k (log det S_k + e_k' S_k^-1 e_k + p log 2 pi)`` of the stationary (steady-state,
  DARE) filter over log10 Q (``scipy.optimize.minimize_scalar``, bounded), summed over the
  samples after the quiet segment: the seed's initial state (from one noisy acceleration sample,
  P(1) = W) is inconsistent with its own P(1), and counting that start transient would
  penalise small Q for the initialisation rather than for the fit;
* fits use the seed's FIT = 100 (1 - sum (y - yhat)^2 / sum y^2) of the filtered output
  y(N) = C x(N|N) (the seed's yhat), and also of the 1-step prediction C x(N|N-1);
  the velocity is the forward finite difference of the filtered position,
  v(N-1) = (yhat(N) - yhat(N-1)) / Ts, compared with the simulator's true velocity (the
  forward difference of the noise-free position; the bags carry no velocity);
* observability of (A, C) and reachability of (A, W^1/2) ranks; the steady-state KF (DARE)
  against the time-varying one (fits and the convergence of diag P(N|N)).
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
from scipy.optimize import minimize_scalar

from ..data.bag_reader import read_bag
from ..data.dataset import IOData
from ..data.errors import DataError
from ..estimators.kalman import KalmanFilter
from ..estimators.multirate import Trace, run
from ..identification.metrics import fit_energy_percent, fit_percent
from ..model.statespace import StateSpaceModel
from . import uav_sim

SETPOINT = "/uav/setpoint:point.y"
POSITION = "/uav/position:point.y"
ACCELERATION = "/uav/imu:linear_acceleration.y@world"
#: the seed's Q sweep (m^2, variance of the set-point-equivalent process noise)
Q_SWEEP = (0.001, 0.01, 0.1, 1.0, 10.0, 100.0)
#: the seed's refined, hand-tuned Q
SEED_REFINED_Q = 0.03
#: random initial states per Q (seed: 15)
INITIAL_COUNT = 15
#: search interval of the automatic Q choice, log10 Q
LOG10_Q_BOUNDS = (-9.0, 3.0)
#: samples kept off the end of the quiet segment (s): the set point may be filtered
QUIET_MARGIN = 0.5


def read_uav(path: str | Path, seconds: float | None = None) -> IOData:
    """A UAV bag as u = set point (N, 1) m, y = (position m, NED acceleration m/s^2) (N, 2).

    ``seconds``: keep only the first ``seconds`` of the record (the demo's quick run).
    """
    data = read_bag(path, [SETPOINT], [POSITION, ACCELERATION])
    if seconds is not None:
        data = data.segment(0, min(data.N, int(round(seconds / data.Ts)) + 1))
    return data


def quiet_segment(data: IOData, margin: float = QUIET_MARGIN) -> slice:
    """Samples before the excitation: from the start until ``margin`` s before the set point first
    changes. Raises DataError when that leaves fewer than 10 samples."""
    u = data.u[:, 0]
    moved = np.flatnonzero(np.abs(u - u[0]) > 0.0)
    first = int(moved[0]) if moved.size else data.N
    stop = first - int(round(margin / data.Ts))
    if stop < 10:
        raise DataError(
            f"data '{data.name}': the set point changes after {first * data.Ts:.3g} s; a quiet segment of at "
            f"least 10 samples (+{margin} s margin) is needed to measure V"
        )
    return slice(0, stop)


def measurement_covariance(data: IOData, segment: slice) -> np.ndarray:
    """V (p, p): the diagonal of the outputs' sample covariance over ``segment`` (seed 001)."""
    return np.diag(np.var(data.y[segment], axis=0, ddof=1))


def process_covariance(model: StateSpaceModel, q: float) -> np.ndarray:
    """W = B q B' (n, n): set-point-equivalent process noise of variance q."""
    return q * (model.B @ model.B.T)


def initial_state(model: StateSpaceModel, y1: np.ndarray, W: np.ndarray, rand: np.ndarray | None) -> np.ndarray:
    """x(1) (n,) = pinv(C[1]) y1[1] + 3 sqrt(diag W) * rand (``rand`` (n,) in [0, 1), or None: no random part)."""
    x = np.linalg.pinv(model.C[1:2]) @ np.asarray(y1[1:2], dtype=float)
    if rand is not None:
        x = x + 3.0 * np.sqrt(np.clip(np.diag(W), 0.0, None)) * rand
    return x.reshape(model.n)


def kalman(model: StateSpaceModel, W: np.ndarray, V: np.ndarray, x1: np.ndarray,
           steady_state: bool = False) -> KalmanFilter:
    """The KF of the study: G = I, Q = W, R = V, x(1) = x1, P(1) = W (no cross covariance)."""
    return KalmanFilter(model, Q=W, R=V, x0=x1, P0=W, steady_state=steady_state)


def log_likelihood(trace: Trace, start: int = 0) -> float:
    """Innovation log-likelihood -1/2 sum (log det S + e' S^-1 e + p log 2 pi) over the corrected
    steps from ``start`` on."""
    k = trace.corrected.copy()
    k[:start] = False
    p = trace.S.shape[1]
    _sign, logdet = np.linalg.slogdet(trace.S[k])
    return float(-0.5 * np.sum(logdet + trace.nis[k] + p * math.log(2.0 * math.pi)))


def velocity(position: np.ndarray, Ts: float) -> np.ndarray:
    """Forward finite difference v(k) = (p(k+1) - p(k)) / Ts, (N - 1,) m/s."""
    position = np.asarray(position, dtype=float).reshape(-1)
    return np.diff(position) / Ts


@dataclass
class Fits:
    """Seed-001 FIT % of one run: filtered output (position, acceleration), 1-step prediction,
    velocity (NaN without a true velocity), and MATLAB's NRMSE fit of the filtered output."""

    position: float
    acceleration: float
    velocity: float
    position_pred: float
    acceleration_pred: float
    position_nrmse: float
    acceleration_nrmse: float


def fits(data: IOData, trace: Trace, true_velocity: np.ndarray | None) -> Fits:
    """The :class:`Fits` of ``trace`` against the measured outputs (and the true velocity)."""
    f = fit_energy_percent(data.y, trace.y_corr)
    fp = fit_energy_percent(data.y, trace.y_pred)
    fn = fit_percent(data.y, trace.y_corr)
    fv = float("nan")
    if true_velocity is not None:
        fv = float(fit_energy_percent(true_velocity, velocity(trace.y_corr[:, 0], data.Ts))[0])
    return Fits(float(f[0]), float(f[1]), fv, float(fp[0]), float(fp[1]), float(fn[0]), float(fn[1]))


def true_velocity(data: IOData, bag_name: str) -> np.ndarray | None:
    """The simulator's true velocity (N - 1,) m/s for a demo bag ``uav_prbsK``, else None.

    The experiment is re-simulated (:func:`kf_estimator.demo.uav_sim.simulate_prbs`, deterministic)
    and used only if its measured outputs are the bag's (max difference 1e-9 of the signal scale).
    """
    match = re.fullmatch(r"uav_prbs([123])", bag_name)
    if not match:
        return None
    sim = uav_sim.simulate_prbs(int(match.group(1)))
    y = sim.y[: data.N]
    if y.shape != data.y.shape or np.max(np.abs(y - data.y)) > 1e-9 * max(1.0, float(np.max(np.abs(data.y)))):
        return None
    return velocity(sim.truth["y"][: data.N, 0], data.Ts)


@dataclass
class SweepRow:
    """One Q of the sweep: the fits averaged over the random initial states, and the log-likelihood."""

    q: float
    fits: Fits
    log_likelihood: float


@dataclass
class Run:
    """One filter run kept for plots: its Q, kind ("time-varying" / "steady-state"), trace, fits."""

    q: float
    kind: str
    trace: Trace
    fits: Fits
    log_likelihood: float


@dataclass
class UavStudy:
    """Everything the demo prints and plots for seed 001 (see the module docstring)."""

    model_name: str
    bag: str
    Ts: float
    t: np.ndarray
    y: np.ndarray
    quiet_seconds: float
    V: np.ndarray
    sweep: list[SweepRow]
    initial_count: int
    q_sweep_pick: float
    q_auto: float
    auto_evaluations: int
    observability_rank: int
    reachability_rank: int
    n: int
    likelihood_start: int
    runs: dict[str, Run]
    P_steady: np.ndarray
    P_converged_step: int | None
    other_bags: dict[str, dict[str, Fits]] = field(default_factory=dict)
    true_velocity: np.ndarray | None = None


def averaged_run(model: StateSpaceModel, data: IOData, W: np.ndarray, V: np.ndarray,
                 rand: np.ndarray) -> Trace:
    """The average of the time-varying KF runs from the initial states of ``rand`` (count, n):
    the run from their mean (exact: the estimates are affine in x(1), module docstring)."""
    x1 = np.mean([initial_state(model, data.y[0], W, r) for r in rand], axis=0)
    return run(kalman(model, W, V, x1), data.u, data.y)


def q_sweep(model: StateSpaceModel, data: IOData, V: np.ndarray, qs: Sequence[float], initial_count: int,
            rng: np.random.Generator, v_true: np.ndarray | None, start: int = 0,
            progress: Callable[[str], None] | None = None) -> list[SweepRow]:
    """The seed's sweep: per Q the KF averaged over ``initial_count`` random initial states;
    log-likelihood from sample ``start`` on."""
    rows = []
    for q in qs:
        W = process_covariance(model, q)
        tr = averaged_run(model, data, W, V, rng.random((initial_count, model.n)))
        rows.append(SweepRow(float(q), fits(data, tr, v_true), log_likelihood(tr, start)))
        if progress:
            f = rows[-1].fits
            progress(f"Q = {q:g}: FIT position {f.position:.4f} %, acceleration {f.acceleration:.2f} %")
    return rows


def auto_q(model: StateSpaceModel, data: IOData, V: np.ndarray, start: int,
           bounds: tuple[float, float] = LOG10_Q_BOUNDS) -> tuple[float, int]:
    """(Q maximising the steady-state KF's innovation log-likelihood from sample ``start`` on,
    number of KF runs): bounded Brent search on log10 Q."""
    def cost(log_q: float) -> float:
        W = process_covariance(model, 10.0 ** log_q)
        kf = kalman(model, W, V, initial_state(model, data.y[0], W, None), steady_state=True)
        return -log_likelihood(run(kf, data.u, data.y), start)

    res = minimize_scalar(cost, bounds=bounds, method="bounded", options={"xatol": 0.01})
    return float(10.0 ** res.x), int(res.nfev)


def _converged_step(P_diag: np.ndarray, P_ss: np.ndarray, tol: float = 1e-3) -> int | None:
    """First step after which every diag P(k|k) stays within ``tol`` (relative) of the steady value."""
    scale = np.where(np.abs(P_ss) > 0, np.abs(P_ss), 1.0)
    off = np.max(np.abs(P_diag - P_ss) / scale, axis=1) > tol
    bad = np.flatnonzero(off)
    if bad.size == 0:
        return 0
    return None if bad[-1] == len(off) - 1 else int(bad[-1] + 1)


def study(model: StateSpaceModel, bag: str | Path, other_bags: Sequence[str | Path] = (),
          seconds: float | None = None, qs: Sequence[float] = Q_SWEEP, initial_count: int = INITIAL_COUNT,
          seed: int = 1, progress: Callable[[str], None] | None = None) -> UavStudy:
    """The seed-001 state-estimation study of ``model`` on the UAV bag ``bag`` (module docstring).

    ``other_bags``: the chosen filters are also run on these (fits only). ``seconds``: use only
    the first seconds of each bag. ``seed``: of the random initial states.
    """
    say = progress or (lambda _msg: None)
    bag = Path(bag)
    data = read_uav(bag, seconds)
    seg = quiet_segment(data)
    V = measurement_covariance(data, seg)
    say(f"V from the quiet segment (first {seg.stop * data.Ts:.2f} s): diag({V[0, 0]:.3g}, {V[1, 1]:.3g})")
    v_true = true_velocity(data, bag.name)
    rng = np.random.default_rng(seed)
    sweep = q_sweep(model, data, V, qs, initial_count, rng, v_true, seg.stop, say)
    q_pick = max(sweep, key=lambda r: r.fits.acceleration).q
    q_auto, nfev = auto_q(model, data, V, seg.stop)
    say(f"Q by the sweep's acceleration fit: {q_pick:g}; by innovation likelihood: {q_auto:.4g} ({nfev} runs)")
    runs: dict[str, Run] = {}
    choices = {"likelihood": q_auto, "sweep": q_pick, "seed": SEED_REFINED_Q}
    for label, q in choices.items():
        W = process_covariance(model, q)
        for kind, ss in (("time-varying", False), ("steady-state", True)):
            kf = kalman(model, W, V, initial_state(model, data.y[0], W, None), steady_state=ss)
            tr = run(kf, data.u, data.y)
            runs[f"{label}/{kind}"] = Run(q, kind, tr, fits(data, tr, v_true), log_likelihood(tr, seg.stop))
    W = process_covariance(model, q_auto)
    design = kalman(model, W, V, initial_state(model, data.y[0], W, None), steady_state=True).design
    P_ss = np.diag(design.P_filtered)
    others: dict[str, dict[str, Fits]] = {}
    for other in other_bags:
        other = Path(other)
        od = read_uav(other, seconds)
        ov = true_velocity(od, other.name)
        others[other.name] = {}
        for label, q in choices.items():
            Wq = process_covariance(model, q)
            tr = run(kalman(model, Wq, V, initial_state(model, od.y[0], Wq, None)), od.u, od.y)
            others[other.name][label] = fits(od, tr, ov)
    return UavStudy(
        model_name=model.name, bag=bag.name, Ts=data.Ts, t=data.t - data.t0, y=data.y,
        quiet_seconds=seg.stop * data.Ts, V=V, sweep=sweep, initial_count=initial_count, q_sweep_pick=q_pick,
        q_auto=q_auto, auto_evaluations=nfev, observability_rank=design.observability_rank,
        reachability_rank=design.reachability_rank, n=design.n, likelihood_start=seg.stop, runs=runs, P_steady=P_ss,
        P_converged_step=_converged_step(runs["likelihood/time-varying"].trace.P_diag, P_ss),
        other_bags=others, true_velocity=v_true,
    )


def _fmt(x: float, digits: int = 2) -> str:
    return "n/a" if not math.isfinite(x) else f"{x:.{digits}f}"


def report_tables(s: UavStudy) -> str:
    """The study as plain-text / markdown tables (what the demo prints and the summary embeds)."""
    lines = [
        f"Seed 001 - Kalman filter on model '{s.model_name}', bag {s.bag} ({len(s.t) * s.Ts:.1f} s at {1 / s.Ts:g} Hz)",
        f"V from the quiet segment (first {s.quiet_seconds:.2f} s): "
        f"diag({s.V[0, 0]:.4g} m^2, {s.V[1, 1]:.4g} (m/s^2)^2)   [seed: diag(1.83e-07, 6.83e-03)]",
        f"observability rank of (A, C): {s.observability_rank}/{s.n};  reachability rank of (A, W^1/2): "
        f"{s.reachability_rank}/{s.n}",
        "",
        f"Q sweep (W = B Q B', time-varying KF averaged over {s.initial_count} random initial states per Q; "
        "FIT % of the filtered output C x(N|N); log-likelihood of the innovations after the quiet segment):",
        "",
        "| Q | FIT position % | FIT acceleration % | FIT velocity % | 1-step pred. acc. % | log-likelihood |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    for r in s.sweep:
        mark = " (sweep pick)" if r.q == s.q_sweep_pick else ""
        lines.append(f"| {r.q:g}{mark} | {_fmt(r.fits.position, 4)} | {_fmt(r.fits.acceleration)} | "
                     f"{_fmt(r.fits.velocity)} | {_fmt(r.fits.acceleration_pred)} | {r.log_likelihood:.1f} |")
    lines += [
        "",
        f"Q choice: sweep pick (best acceleration FIT) {s.q_sweep_pick:g}; automatic (max innovation likelihood of the "
        f"steady-state KF, {s.auto_evaluations} runs) {s.q_auto:.4g}; seed's hand-tuned {SEED_REFINED_Q:g}",
        "",
        "| Q choice | filter | FIT position % | FIT acceleration % | FIT velocity % | 1-step pred. position % | "
        "1-step pred. acc. % | log-likelihood |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for key, r in s.runs.items():
        label = key.split("/")[0]
        f = r.fits
        lines.append(f"| {label} (Q = {r.q:.4g}) | {r.kind} | {_fmt(f.position, 4)} | {_fmt(f.acceleration)} | "
                     f"{_fmt(f.velocity)} | {_fmt(f.position_pred, 4)} | {_fmt(f.acceleration_pred)} | "
                     f"{r.log_likelihood:.1f} |")
    conv = ("never within 0.1 %" if s.P_converged_step is None
            else f"{s.P_converged_step} steps ({s.P_converged_step * s.Ts:.2f} s)")
    lines += ["", f"time-varying diag P(N|N) reaches the steady-state (DARE) value within 0.1 % after {conv}"]
    if s.other_bags:
        lines += ["", "Same filters on the other bags (time-varying KF, filtered output):", "",
                  "| bag | Q choice | FIT position % | FIT acceleration % | FIT velocity % |",
                  "|---|---|---:|---:|---:|"]
        for name, rows in s.other_bags.items():
            for label, f in rows.items():
                lines.append(f"| {name} | {label} | {_fmt(f.position, 4)} | {_fmt(f.acceleration)} | "
                             f"{_fmt(f.velocity)} |")
    return "\n".join(lines)


__all__ = ["ACCELERATION", "POSITION", "Q_SWEEP", "SETPOINT", "Fits", "Run", "SweepRow", "UavStudy", "auto_q",
           "averaged_run", "fits", "initial_state", "log_likelihood", "measurement_covariance", "process_covariance",
           "q_sweep", "quiet_segment", "read_uav", "report_tables", "study", "true_velocity", "velocity"]
