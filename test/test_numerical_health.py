"""Numerical health of every estimator on the seed-000 models over long runs (issue 8).

Known-truth data of each sampled model (:mod:`health_run`). Per run: x, P and y(k|k-1) finite
on every step, P symmetric and positive semi-definite to round-off (smallest eigenvalue
>= -1e-9 x scale) every 100 steps, no divergence-guard reset on a correct model, and the NIS
mean inside its 99.9 % chi-square band (a consistent filter; not for ARMAX, whose 2nd-order
structure does not contain the 7th-order truth). The PF on the continuous linsys1 (sampled at
5 ms, correlated noise: A - G N R^-1 C has spectral radius 7.3) needs its default optimal
proposal (the bootstrap cloud diverges there: ``test_particle.py``). Steps: 20,000 for the
Kalman filters, fewer for the slower EKF / UKF / PF / ARMAX (time budget);
``bench/numerical_health.py`` runs 1,000,000 steps of each.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from estimator_cases import seed_model, simulate
from health_run import INDEPENDENT, health_model, health_run

from kf_estimator.estimators.factory import build_estimator
from kf_estimator.estimators.guard import NISGuard, guarded_step

LINSYS1 = "seed000_linsys1_continuous"   # badly scaled: C[0, 0] ~ -852
LINSYS2 = "seed000_linsys2"
LINSYS2_INDEPENDENT = LINSYS2 + INDEPENDENT   # N = 0: the PF propagates its draw in the prediction

CASES = [
    ("kalman", LINSYS1, 20_000), ("kalman_steady", LINSYS1, 20_000), ("ekf", LINSYS1, 6_000),
    ("ukf", LINSYS1, 2_000), ("pf", LINSYS1, 2_000),
    ("kalman", LINSYS2, 20_000), ("kalman_steady", LINSYS2, 20_000), ("ekf", LINSYS2, 4_000),
    ("ukf", LINSYS2, 2_000), ("pf", LINSYS2, 3_000), ("armax", LINSYS2, 2_000),
    ("kalman", "seed000_greybox_continuous", 20_000), ("pf", "seed000_greybox_continuous", 3_000),
    ("kalman", "seed000_bj_ss", 20_000), ("ukf", "seed000_bj_ss", 1_500),
    ("kalman", LINSYS2_INDEPENDENT, 20_000), ("pf", LINSYS2_INDEPENDENT, 3_000),
]


def check_health(r, consistent: bool = True) -> None:
    assert r.nonfinite_steps == 0, f"first non-finite step {r.first_bad_step}"
    assert r.checks >= r.steps // 100
    assert r.max_asym_rel <= 1e-12, r.max_asym_rel
    assert r.min_eig_rel >= -1e-9, r.min_eig_rel
    assert r.resets == 0
    if consistent:
        assert r.consistent, (r.nis_mean, r.nis_band)


@pytest.mark.parametrize("config,model,steps", CASES, ids=[f"{c}-{m}-{s}" for c, m, s in CASES])
def test_covariance_stays_symmetric_psd_and_the_filter_consistent(config, model, steps):
    r = health_run(config, model, steps)
    check_health(r, consistent=config != "armax")


@pytest.mark.parametrize("kind,model_name", [("kalman", LINSYS2), ("ekf", LINSYS2), ("ukf", LINSYS2),
                                             ("pf", LINSYS2), ("pf", LINSYS2_INDEPENDENT)])
@pytest.mark.parametrize("bad_input", [1e308, 1e300], ids=["overflowing", "huge-finite"])
def test_divergence_guard_resets_and_the_filter_recovers(kind, model_name, bad_input):
    """20 steps of a huge input drive the state to overflow (each estimator's non-finite guard) or
    to a finite but useless value (the NIS guard of :func:`guarded_step`): the filter is reset,
    counted, and on good data it then equals a fresh filter started after its last reset (exact)."""
    model = health_model(model_name)
    s = build_estimator("kalman", model).system
    u, y, _ = simulate(s.A, s.B, s.C, s.D, s.G, s.Q, s.R, s.N, 500, seed=3, u_std=0.1)
    u[200:220] = bad_input
    opts = {"particles": 100, "seed": 1} if kind == "pf" else {}
    est, guard = build_estimator(kind, model, **opts), NISGuard()
    last_reset, resets = -1, 0
    with np.errstate(all="ignore"):
        for k in range(500):
            guarded_step(est, guard, u[k], y[k])
            if est.health.resets != resets:
                resets, last_reset = est.health.resets, k
    # the guard judges a window only after its warm-up window (50 corrections) from each start/reset
    assert resets >= 1 and 200 <= last_reset < 200 + 3 * NISGuard().window, (resets, last_reset)
    assert est.health.resets == resets
    fresh, g2 = build_estimator(kind, model, **opts), NISGuard()
    for k in range(last_reset + 1, 500):
        a = guarded_step(fresh, g2, u[k], y[k])
    # the reset estimator, replayed: same numbers as the fresh one from the step after its reset
    est2, g3 = build_estimator(kind, model, **opts), NISGuard()
    with np.errstate(all="ignore"):
        for k in range(500):
            b = guarded_step(est2, g3, u[k], y[k])
    assert est2.health.resets == resets
    np.testing.assert_allclose(b.y_pred, a.y_pred, rtol=1e-9, atol=1e-12)
    assert np.all(np.isfinite(b.x)) and math.isfinite(b.nis)


def test_nis_guard_does_not_fire_on_a_consistent_filter():
    """20,000 steps of the correct model: no NIS reset (false-alarm rate 1e-9 per window)."""
    model = seed_model(LINSYS2)
    est, guard = build_estimator("kalman", model), NISGuard()
    s = est.system
    u, y, _ = simulate(s.A, s.B, s.C, s.D, s.G, s.Q, s.R, s.N, 20_000, seed=5, u_std=0.1)
    for k in range(20_000):
        guarded_step(est, guard, u[k], y[k])
    assert est.health.resets == 0 and est.health.extra.get("nis_resets", 0) == 0
