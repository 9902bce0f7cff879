"""Smoke run of every estimator on the seed-000 discrete model (console script ``smoke``).

Simulates a seeded record from ``config/models/seed000_linsys2.yaml`` itself (innovations form
``x+ = A x + B u + K e``, ``y = C x + e``, e ~ N(0, noise_variance), input a seeded low-pass
filtered random torque), runs the time-varying KF, the steady-state KF, the EKF, the UKF and the
PF at 1-step (correction every step) and 10-step (correction every 10th step, seed 000's
multi-rate case) and prints the MATLAB fit % of the predicted output y(k|j) for each.
"""
from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence

import control
import numpy as np
from scipy.signal import lfilter

from ..estimators.factory import build_estimator
from ..estimators.multirate import run
from ..identification.metrics import fit_percent
from ..model.model_file import load_model
from ..model.statespace import StateSpaceModel
from ..share import share_path

MODEL = ("config", "models", "seed000_linsys2.yaml")

#: (label, factory kind, options)
ESTIMATORS = (
    ("KF (time-varying)", "kalman", {}),
    ("KF (steady-state)", "kalman", {"steady_state": True}),
    ("EKF", "ekf", {}),
    ("UKF", "ukf", {}),
    ("PF (1000 particles)", "pf", {"particles": 1000, "seed": 0}),
)


def simulate_record(model: StateSpaceModel, steps: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(u (T, m), y (T, p)) from the discrete innovations model, x(0) = 0, seeded.

    The input is white noise low-pass filtered (first order, pole 0.9) scaled to std 20 N m.
    """
    rng = np.random.default_rng(seed)
    u = lfilter([1.0], [1.0, -0.9], rng.standard_normal((steps, model.m)), axis=0)
    u *= 20.0 / max(float(np.std(u)), 1e-12)
    e = rng.multivariate_normal(np.zeros(model.p), model.noise_variance, size=steps)
    sys_ = control.ss(model.A, np.hstack([model.B, model.K]), model.C,
                      np.hstack([model.D, np.eye(model.p)]), model.Ts)
    resp = control.forced_response(sys_, U=np.hstack([u, e]).T)
    return u, np.asarray(resp.outputs).reshape(model.p, steps).T


def smoke(steps: int = 2000, seed: int = 0, P0_scale: float = 1e-4) -> list[tuple[str, float, float, float]]:
    """Rows (label, 1-step fit %, 10-step fit %, seconds) for every estimator (first output).

    All filters start at the simulation's true x(0) = 0 with P0 = ``P0_scale`` I.
    """
    model = load_model(share_path(*MODEL))
    u, y = simulate_record(model, steps, seed)
    rows = []
    for label, kind, options in ESTIMATORS:
        t0 = time.perf_counter()
        fits = []
        for every in (1, 10):
            est = build_estimator(kind, model, P0=P0_scale * np.eye(model.n), **options)
            trace = run(est, u, y, correction_every=every)
            fits.append(float(fit_percent(y, trace.y_pred)[0]))
        rows.append((label, fits[0], fits[1], time.perf_counter() - t0))
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="smoke", description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2000, help="samples to simulate (Ts = 0.005 s)")
    parser.add_argument("--seed", type=int, default=0, help="random seed of the simulated record")
    args = parser.parse_args(argv)
    rows = smoke(args.steps, args.seed)
    print(f"seed000_linsys2, {args.steps} samples, seed {args.seed}: fit % of the predicted output")
    print(f"{'estimator':<22}{'1-step':>10}{'10-step':>10}{'time s':>9}")
    for label, f1, f10, dt in rows:
        print(f"{label:<22}{f1:>10.2f}{f10:>10.2f}{dt:>9.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
