"""Item 1: filter step cost against filterpy and pykalman on the seed-000 model and 10,000 samples.

Data: the seed-000 discrete 7-state model (``config/models/seed000_linsys2.yaml``) driven by a
multisine-plus-square torque, with its own innovations noise (scipy.signal.dlsim). Every filter
runs on the same u, y with the same noise description: the model's innovations noise written
in process/measurement form without cross covariance (Q = K s2 K', R = s2, N = 0, G = I),
because the peers have no correlated-noise filter; x(0|-1) = 0, P(0|-1) = I.

Per filter: the wall time of each step call (perf_counter_ns) in each of ``repeats`` runs
interleaved with the peers; the figure is the median per step of the filter's fastest run
(every filter alike: the host is a shared VM whose slow spells last seconds, longer than one
run, so a pooled median mixes quiet and slow runs at random), with the range of the runs'
medians next to it. pykalman filters a whole record in one call, so its per-step time is the
call's time / T. Outputs are checked equal to our
time-varying KF (x(k|k), relative to max |x|) where the algorithm is the same.

Arithmetic floor: flops of the step (module functions ``*_flops``, multiply and add counted
separately, standard dense algorithms) divided by the machine's measured dgemm rate; the
"x floor" column is measured time / that floor (how far Python + numpy call overhead is from
the arithmetic).
"""
from __future__ import annotations

import math
import time
from typing import Callable

import numpy as np
from common import MODEL_FILE, fmt, peak_flops, step_times, table
from scipy import signal

T_SAMPLES = 10_000
PARTICLES = 1000


# -- data and model ------------------------------------------------------------------------
def make_data(T: int = T_SAMPLES, seed: int = 0) -> tuple[object, np.ndarray, np.ndarray, np.ndarray, float]:
    """(model, u (T, 1), y (T, 1), Q (n, n), R): seed-000 model simulated with its innovations noise."""
    from kf_estimator.model.model_file import load_model

    model = load_model(MODEL_FILE)
    s2 = float(model.noise_variance[0, 0])
    rng = np.random.default_rng(seed)
    t = np.arange(T) * model.Ts
    u = 0.02 * np.sin(2 * np.pi * 1.3 * t) + 0.01 * np.sign(np.sin(2 * np.pi * 0.4 * t)) \
        + 0.005 * rng.standard_normal(T)
    e = math.sqrt(s2) * rng.standard_normal(T)
    sys_ = (model.A, np.hstack([model.B, model.K]), model.C, np.hstack([model.D, np.eye(1)]), model.Ts)
    _, y, _ = signal.dlsim(sys_, np.column_stack([u, e]))
    Q = s2 * model.K @ model.K.T
    return model, u.reshape(T, 1), np.asarray(y).reshape(T, 1), Q, s2


# -- arithmetic cost of one step (flops) -------------------------------------------------------
def kf_flops(n: int, m: int, p: int) -> int:
    """Time-varying KF step: y = Cx + Du, S = C P C' + R, K = P C' S^-1, x += K e,
    P -= K C P, x = A x + B u, P = A P A' + Q."""
    out = 2 * p * n + 2 * p * m + p
    pct = 2 * n * n * p
    s = 2 * p * p * n + p * p + p ** 3
    gain = 2 * n * p * p
    corr = 2 * n * p + 2 * n * n * p + n * n
    pred = 2 * n * n + 2 * n * m + 4 * n ** 3 + n * n
    return out + pct + s + gain + corr + pred


def sskf_flops(n: int, m: int, p: int) -> int:
    """Steady-state KF step (constant gains): y = Cx + Du, e, x(k|k) = x + M e, x+ = A x + B u + Kp e."""
    return 2 * p * n + 2 * p * m + p + 2 * n * p + 2 * n * n + 2 * n * m + 2 * n * p


def ukf_flops(n: int, m: int, p: int) -> int:
    """UKF step with 2n+1 sigma points, twice (correction and prediction): Cholesky n^3/3,
    propagation, weighted means and covariances, gain."""
    L = 2 * n + 1
    chol = n ** 3 // 3
    points = L * n
    f = L * (2 * n * n + 2 * n * m)
    h = L * (2 * p * n + 2 * p * m)
    mean_x, cov_x = 2 * L * n, L * (n + 2 * n * n)
    mean_y, cov_y, cov_xy = 2 * L * p, L * (p + 2 * p * p), L * 2 * n * p
    gain = 2 * n * p * p + p ** 3 + 2 * n * p + 2 * n * n * p * 2
    return 2 * (chol + points) + f + h + mean_x + cov_x + n * n + mean_y + cov_y + cov_xy + gain


def pf_flops(n: int, m: int, p: int, r: int, Np: int, optimal: bool = True) -> int:
    """PF step with Np particles and a rank-r process noise: outputs, log-likelihood,
    exp/normalise, weighted mean and covariance, propagation A X + B u + L w; with the optimal
    proposal also the per-particle correction X + L e (random draws and resampling not counted)."""
    out = Np * (2 * p * n + 2 * p * m)
    lik = Np * (p + 2 * p * p + 2)
    weights = Np * 4
    mean = Np * 2 * n
    cov = Np * (n + 2 * n * n)
    ymean = Np * (2 * p + p + 2 * p * p)
    prop = Np * (2 * n * n + 2 * n * m + 2 * n * r + n)
    move = Np * (2 * n * p + n) if optimal else 0
    return out + lik + weights + mean + cov + ymean + prop + move


# -- the filters -----------------------------------------------------------------------------
class Runner:
    """One filter to time: ``make()`` builds a fresh filter, ``step(f, k)`` does one step and
    returns x(k|k) (n,) (or None), ``batch(f)`` for whole-record filters."""

    def __init__(self, name: str, make: Callable[[], object], step: Callable[[object, int], np.ndarray] | None,
                 flops: int, ours: bool, batch: Callable[[object], np.ndarray] | None = None,
                 same_as_kf: bool = True, note: str = "") -> None:
        self.name, self.make, self.step, self.flops, self.ours = name, make, step, flops, ours
        self.batch, self.same_as_kf, self.note = batch, same_as_kf, note
        self.times: list[np.ndarray] = []
        self.x: np.ndarray | None = None

    def run_once(self, T: int) -> None:
        f = self.make()
        if self.batch is not None:
            t0 = time.perf_counter()
            x = self.batch(f)
            self.times.append(np.full(T, (time.perf_counter() - t0) / T))
            self.x = np.asarray(x)
            return
        xs = np.empty((T, 0))
        keep: list[np.ndarray] = []

        def one(k: int) -> None:
            keep.append(self.step(f, k))

        self.times.append(step_times(one, T))
        if keep and keep[0] is not None:
            xs = np.array([np.array(v, dtype=float).reshape(-1) for v in keep])
        self.x = xs


def runners(model: object, u: np.ndarray, y: np.ndarray, Q: np.ndarray, R: float) -> list[Runner]:
    """Our filters and the peers on the same model, data and noise."""
    from kf_estimator.estimators.ekf import ExtendedKalmanFilter as OurEKF
    from kf_estimator.estimators.factory import build_estimator
    from kf_estimator.estimators.kalman import KalmanFilter
    from kf_estimator.estimators.particle import ParticleFilter

    n, m, p = model.n, model.m, model.p
    A, B, C, D = model.A, model.B, model.C, model.D
    opts = {"Q": Q, "R": [[R]], "x0": np.zeros(n), "P0": np.eye(n)}   # the same start as the peers'
    U = [u[k] for k in range(len(u))]
    Y = [y[k] for k in range(len(y))]
    Ucol = [u[k].reshape(m, 1) for k in range(len(u))]     # filterpy's KF / EKF keep x as a column (n, 1)
    r = int(np.linalg.matrix_rank(Q))
    out: list[Runner] = []

    def ours(kind: str, **kw: object) -> Callable[[], object]:
        return lambda: build_estimator(kind, model, **opts, **kw)

    def our_step(f: object, k: int) -> np.ndarray:
        return f.step(U[k], Y[k]).x

    out.append(Runner("ours KF time-varying (default: gains frozen once P converged)", ours("kalman"), our_step,
                      kf_flops(n, m, p), True, note="converged Riccati -> constant gains, same numbers"))
    out.append(Runner("ours KF time-varying, Riccati every step (freeze_tol=0)",
                      lambda: KalmanFilter(model, freeze_tol=0.0, **opts), our_step, kf_flops(n, m, p), True))
    out.append(Runner("ours KF steady-state (DARE gains)", ours("kalman", steady_state=True), our_step,
                      sskf_flops(n, m, p), True, same_as_kf=False, note="different algorithm: P fixed at the DARE"))
    out.append(Runner("ours EKF (linear model, exact Jacobians)", ours("ekf"), our_step, kf_flops(n, m, p), True))
    out.append(Runner("ours EKF (the same model as user f, h, Jacobian functions)",
                      lambda: OurEKF(model, f=lambda x, u_: A @ x + B @ u_, h=lambda x, u_: C @ x + D @ u_,
                                     F_jacobian=lambda x, u_: A, H_jacobian=lambda x, u_: C, **opts),
                      our_step, kf_flops(n, m, p), True, note="the general (nonlinear-capable) path"))
    out.append(Runner("ours UKF (alpha=1, beta=2, kappa=0)", ours("ukf"), our_step, ukf_flops(n, m, p), True))
    out.append(Runner(f"ours PF ({PARTICLES} particles, optimal proposal: the default)",
                      ours("pf", particles=PARTICLES, seed=0), our_step,
                      pf_flops(n, m, p, r, PARTICLES), True, same_as_kf=False, note="Monte Carlo: not comparable"))
    out.append(Runner(f"ours PF ({PARTICLES} particles, bootstrap proposal)",
                      lambda: ParticleFilter(model, particles=PARTICLES, seed=0, proposal="bootstrap", **opts),
                      our_step, pf_flops(n, m, p, r, PARTICLES, optimal=False), True, same_as_kf=False,
                      note="Monte Carlo: not comparable"))

    try:
        from filterpy.kalman import ExtendedKalmanFilter, MerweScaledSigmaPoints, UnscentedKalmanFilter
        from filterpy.kalman import KalmanFilter as FKF
    except ImportError:
        FKF = None
    if FKF is not None:
        def fkf() -> object:
            f = FKF(dim_x=n, dim_z=p, dim_u=m)
            f.F, f.B, f.H, f.Q, f.R = A.copy(), B.copy(), C.copy(), Q.copy(), np.array([[R]])
            f.x, f.P = np.zeros((n, 1)), np.eye(n)
            return f

        def fkf_step(f: object, k: int) -> np.ndarray:
            f.update(Y[k])
            x = f.x
            f.predict(u=Ucol[k])
            return x

        out.append(Runner("filterpy KalmanFilter (update + predict)", fkf, fkf_step, kf_flops(n, m, p), False))

        def fekf() -> object:
            f = ExtendedKalmanFilter(dim_x=n, dim_z=p, dim_u=m)
            f.F, f.B, f.Q, f.R = A.copy(), B.copy(), Q.copy(), np.array([[R]])
            f.x, f.P = np.zeros((n, 1)), np.eye(n)
            return f

        HJ = lambda x: C  # noqa: E731
        Hx = lambda x: C @ x  # noqa: E731

        def fekf_step(f: object, k: int) -> np.ndarray:
            f.update(Y[k], HJ, Hx)
            x = f.x.copy()
            f.predict(u=Ucol[k])
            return x

        out.append(Runner("filterpy ExtendedKalmanFilter (update + predict)", fekf, fekf_step, kf_flops(n, m, p),
                          False))

        def fukf() -> object:
            pts = MerweScaledSigmaPoints(n, alpha=1.0, beta=2.0, kappa=0.0)
            f = UnscentedKalmanFilter(dim_x=n, dim_z=p, dt=model.Ts, hx=lambda x: C @ x,
                                      fx=lambda x, dt, u: A @ x + B @ u, points=pts)
            f.Q, f.R = Q.copy(), np.array([[R]])
            f.x, f.P = np.zeros(n), np.eye(n)
            f.sigmas_f = pts.sigma_points(f.x, f.P)   # filterpy draws them in predict(): we start with update()
            return f

        def fukf_step(f: object, k: int) -> np.ndarray:
            f.update(Y[k])
            x = f.x.copy()
            f.predict(u=U[k])
            return x

        out.append(Runner("filterpy UnscentedKalmanFilter (update + predict)", fukf, fukf_step, ukf_flops(n, m, p),
                          False))
    try:
        from pykalman import KalmanFilter as PKF
    except ImportError:
        PKF = None
    if PKF is not None:
        offsets = u @ B.T

        def pkf() -> object:
            return PKF(transition_matrices=A, observation_matrices=C, transition_covariance=Q,
                       observation_covariance=np.array([[R]]), transition_offsets=offsets,
                       observation_offsets=np.zeros(p), initial_state_mean=np.zeros(n),
                       initial_state_covariance=np.eye(n))

        out.append(Runner("pykalman KalmanFilter.filter (whole record / T)", pkf, None, kf_flops(n, m, p), False,
                          batch=lambda f: f.filter(y)[0]))
    return out


def run(repeats: int = 3, T: int = T_SAMPLES) -> dict:
    """Time every filter (interleaved repeats); the JSON section of item 1."""
    model, u, y, Q, R = make_data(T)
    rs = runners(model, u, y, Q, R)
    for _ in range(repeats):
        for r in rs:
            r.run_once(T)
    flops_rate = peak_flops()
    ref = rs[1].x                      # our time-varying KF with the Riccati recursion every step
    scale = float(np.max(np.abs(ref)))
    rows = []
    for r in rs:
        t = np.concatenate(r.times)
        run_medians = [float(np.median(x)) for x in r.times]
        med = min(run_medians)
        diff = None
        if r.same_as_kf and r.x is not None and r.x.shape == ref.shape:
            diff = float(np.max(np.abs(r.x - ref)) / scale)
        floor = r.flops / flops_rate
        rows.append({"filter": r.name, "ours": r.ours, "median_step_us": med * 1e6,
                     "run_medians_us": [v * 1e6 for v in run_medians], "pooled_median_us": float(np.median(t)) * 1e6,
                     "mean_step_us": float(np.mean(t)) * 1e6, "p90_step_us": float(np.percentile(t, 90)) * 1e6,
                     "flops_per_step": r.flops, "floor_us": floor * 1e6, "x_floor": med / floor,
                     "max_rel_diff_vs_our_tv_kf": diff, "note": r.note})
    by = {row["filter"]: row for row in rows}

    def med(prefix: str) -> float | None:
        for k, v in by.items():
            if k.startswith(prefix):
                return v["median_step_us"]
        return None

    fp = med("filterpy KalmanFilter")
    ratios = {}
    if fp:
        ratios = {
            "filterpy_kf_over_ours_kf_default": fp / med("ours KF time-varying (default"),
            "filterpy_kf_over_ours_kf_riccati": fp / med("ours KF time-varying, Riccati"),
            "filterpy_kf_over_ours_sskf": fp / med("ours KF steady-state"),
            "filterpy_ekf_over_ours_ekf": (med("filterpy ExtendedKalmanFilter") or math.nan) / med("ours EKF (linear"),
            "filterpy_ekf_over_ours_ekf_user_functions":
                (med("filterpy ExtendedKalmanFilter") or math.nan) / med("ours EKF (the same model as user"),
            "filterpy_ukf_over_ours_ukf": (med("filterpy UnscentedKalmanFilter") or math.nan) / med("ours UKF"),
        }
    if med("pykalman"):
        ratios["pykalman_over_ours_kf_riccati"] = med("pykalman") / med("ours KF time-varying, Riccati")
    pf = med("ours PF")
    goals = {
        "kf_5x_faster_than_filterpy": {"value": ratios.get("filterpy_kf_over_ours_kf_default"), "target": ">= 5",
                                        "met": bool(ratios.get("filterpy_kf_over_ours_kf_default", 0) >= 5)},
        "kf_riccati_5x_faster_than_filterpy": {"value": ratios.get("filterpy_kf_over_ours_kf_riccati"),
                                                "target": ">= 5",
                                                "met": bool(ratios.get("filterpy_kf_over_ours_kf_riccati", 0) >= 5)},
        "pf_1000_under_100us": {"value": pf, "target": "< 100 us", "met": bool(pf is not None and pf < 100)},
    }
    return {"samples": T, "repeats": repeats, "model": model.name, "n": model.n, "m": model.m, "p": model.p,
            "dgemm_gflops": flops_rate / 1e9, "filters": rows, "ratios": ratios, "goals": goals}


def markdown(res: dict) -> str:
    """Markdown section of item 1."""
    rows = [[r["filter"], fmt(r["median_step_us"]),
             f"{fmt(min(r['run_medians_us']))}-{fmt(max(r['run_medians_us']))}",
             fmt(r["p90_step_us"]), f"{r['flops_per_step']:,}",
             fmt(r["x_floor"]),
             "-" if r["max_rel_diff_vs_our_tv_kf"] is None else f"{r['max_rel_diff_vs_our_tv_kf']:.1e}"]
            for r in res["filters"]]
    head = (f"### 1. Filter step ({res['model']}, n={res['n']}, {res['samples']:,} samples, "
            f"{res['repeats']} interleaved runs, median of the fastest; arithmetic floor at the measured dgemm rate "
            f"{res['dgemm_gflops']:.1f} GFLOP/s)\n\n")
    rat = res["ratios"]
    lines = [f"- filterpy KalmanFilter / ours KF (default): **{fmt(rat.get('filterpy_kf_over_ours_kf_default'))}x**; "
             f"/ ours with the Riccati recursion every step: {fmt(rat.get('filterpy_kf_over_ours_kf_riccati'))}x; "
             f"/ ours steady-state: {fmt(rat.get('filterpy_kf_over_ours_sskf'))}x",
             f"- filterpy EKF / ours EKF: {fmt(rat.get('filterpy_ekf_over_ours_ekf'))}x "
             f"(with user functions: {fmt(rat.get('filterpy_ekf_over_ours_ekf_user_functions'))}x); "
             f"filterpy UKF / ours UKF: {fmt(rat.get('filterpy_ukf_over_ours_ukf'))}x; "
             f"pykalman / ours KF (Riccati every step): {fmt(rat.get('pykalman_over_ours_kf_riccati'))}x"]
    return head + table(["filter", "median us/step", "run medians us", "p90 us/step (all runs)", "flops/step", "x floor",
                         "max rel. diff x(k|k) vs ours KF"], rows) + "\n\n" + "\n".join(lines) + "\n"


if __name__ == "__main__":
    import json
    import sys

    r = run(repeats=int(sys.argv[1]) if len(sys.argv) > 1 else 1)
    print(markdown(r))
    print(json.dumps(r["goals"], indent=1))
