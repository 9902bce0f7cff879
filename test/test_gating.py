"""Optional Mahalanobis gating of each measurement entry (issue 8), known-truth simulations.

The oracle for the rejection rate is the chi-square distribution (scipy); for the estimates it
is the same filter on the same data without the outliers.
"""
from __future__ import annotations

import numpy as np
import pytest
from estimator_cases import correlated_model, simulate_model
from scipy.stats import chi2

from kf_estimator.estimators.factory import build_estimator
from kf_estimator.estimators.guard import MahalanobisGate, NISGuard, guarded_step
from kf_estimator.estimators.multirate import run


def _data(T: int, seed: int):
    """Known truth of a 3-state, 2-output model with correlated process / measurement noise."""
    model = correlated_model()
    u, y, x = simulate_model(model, T, seed=seed)
    return model, u, y, x


def _rmse(tr, x) -> float:
    return float(np.sqrt(np.mean((tr.x - x) ** 2)))


@pytest.mark.parametrize("kind,opts", [("kalman", {}), ("ekf", {}), ("ukf", {}),
                                       ("pf", {"particles": 300, "seed": 2})], ids=["kalman", "ekf", "ukf", "pf"])
def test_gate_removes_outliers_and_only_them(kind, opts):
    """1 % of the samples carry a 40-sigma outlier: without the gate the state error grows; with
    it the estimate is that of the clean record, and the gated count is the outliers (plus at
    most a few false rejections)."""
    T = 2000 if kind != "pf" else 1000
    model, u, y, x = _data(T, seed=11)
    rng = np.random.default_rng(4)
    hit = rng.choice(T, size=T // 100, replace=False)
    clean = run(build_estimator(kind, model, **opts), u, y, guard=NISGuard())
    y_bad = y.copy()
    y_bad[hit] += 40.0 * np.sqrt(np.diagonal(clean.S[-1]))   # 40 innovation standard deviations
    dirty = run(build_estimator(kind, model, **opts), u, y_bad, guard=NISGuard())
    est = build_estimator(kind, model, **opts)
    gated = run(est, u, y_bad, guard=NISGuard(), gate=MahalanobisGate(25.0))
    r_clean, r_dirty, r_gated = _rmse(clean, x), _rmse(dirty, x), _rmse(gated, x)
    assert r_dirty > 1.5 * r_clean, (r_clean, r_dirty)
    assert r_gated < 1.05 * r_clean, (r_clean, r_gated)
    outliers = hit.size * y.shape[1]
    assert outliers <= est.health.gated <= outliers + 5, (est.health.gated, outliers)
    assert np.all(np.isnan(gated.innovation[hit]))
    assert est.health.extra.get("gate_resets", 0) == 0 and est.health.nonfinite_measurements == 0


def test_gate_rejects_a_consistent_filter_entries_at_the_chi_square_rate():
    """On the correct model and clean data, the fraction gated at threshold chi2.isf(0.01, 1)
    is 1 %, within sampling error (20,000 steps x p entries)."""
    T = 20_000
    model, u, y, _ = _data(T, seed=5)
    gate = MahalanobisGate(float(chi2.isf(0.01, 1)))
    assert gate.false_rejection() == pytest.approx(0.01)
    est = build_estimator("kalman", model)
    run(est, u, y, guard=NISGuard(), gate=gate)
    entries = T * y.shape[1]
    expected = 0.01 * entries
    assert abs(est.health.gated - expected) < 5 * np.sqrt(expected) + 0.1 * expected, (est.health.gated, expected)


def test_gate_off_or_never_triggered_changes_nothing():
    """A gate that rejects nothing gives exactly the ungated trace."""
    model, u, y, _ = _data(1000, seed=8)
    a = run(build_estimator("kalman", model), u, y, guard=NISGuard())
    est = build_estimator("kalman", model)
    b = run(est, u, y, guard=NISGuard(), gate=MahalanobisGate(1e6))
    assert est.health.gated == 0
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.y_pred, b.y_pred)


def test_a_filter_that_gates_everything_is_declared_lost_and_reset():
    """Started far from the truth with a tiny covariance, every measurement is gated; after
    ``max_consecutive`` fully gated corrections the estimator is reset (counted) and then tracks."""
    model, u, y, x = _data(600, seed=9)
    est = build_estimator("kalman", model)
    est.reset(x0=np.full(est.n, 50.0), P0=1e-12 * np.eye(est.n))
    gate, guard = MahalanobisGate(25.0, max_consecutive=3), NISGuard()
    lost_at = None
    for k in range(600):
        guarded_step(est, guard, u[k], y[k], gate)
        if lost_at is None and est.health.extra.get("gate_resets", 0):
            lost_at = k
    assert lost_at == 3, lost_at   # corrections 0..2 fully gated, the 4th would be too: lost
    assert est.health.extra["gate_resets"] == 1 and est.health.resets == 1
    assert np.abs(est.x - x[-1]).max() < 10 * np.sqrt(np.diag(est.P)).max()


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf"), "25"])
def test_bad_threshold_is_refused_with_its_name(bad):
    with pytest.raises(ValueError, match="threshold.*found"):
        MahalanobisGate(bad)


def test_gate_needs_a_guard_in_the_offline_runner():
    model, u, y, _ = _data(10, seed=1)
    with pytest.raises(ValueError, match="'gate'"):
        run(build_estimator("kalman", model), u, y, gate=MahalanobisGate())


def test_nis_guard_running_sum_equals_the_window_sum():
    """The guard's O(1) running window sum decides exactly as summing the window each step,
    also with huge and non-finite NIS values entering and leaving the window."""
    rng = np.random.default_rng(0)
    values = rng.chisquare(2, 5000)
    values[rng.choice(5000, 40, replace=False)] = 1e300
    values[rng.choice(5000, 40, replace=False)] = np.inf
    values[rng.choice(5000, 40, replace=False)] = 400.0   # a bad patch, not always past the threshold
    dofs = rng.integers(1, 3, 5000)
    guard = NISGuard(window=20, warmup=5)
    window: list[tuple[float, int]] = []
    for k, (v, d) in enumerate(zip(values, dofs)):
        got = guard.update(float(v), int(d))
        if k >= 5:
            window = (window + [(float(v), int(d))])[-20:]
        want = len(window) == 20 and sum(w for w, _ in window) > guard.threshold(sum(e for _, e in window))
        assert got == want, k
