"""Multi-rate schedule (predict every step, correct every N-th) and the smoke demo."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from estimator_cases import correlated_model, seed_model, simulate_model

from kf_estimator.demo.smoke import smoke
from kf_estimator.estimators import build_estimator, is_correction_step, run
from kf_estimator.estimators.multirate import check_correction_every

KINDS = ["kalman", "ekf", "ukf", "pf"]


def test_schedule_definition() -> None:
    assert [k for k in range(25) if is_correction_step(k, 10)] == [0, 10, 20]
    assert all(is_correction_step(k, 1) for k in range(5))
    for bad in (0, -1, 1.5, True, "10"):
        with pytest.raises(ValueError, match="correction_every"):
            check_correction_every(bad)


@pytest.mark.parametrize("kind", KINDS)
def test_ten_step_predictions_are_open_loop_from_the_last_correction(kind: str) -> None:
    """correction_every = 10: y_pred(10j + i) = C x^(i) + D u with x^(i) the i-step open-loop
    propagation of the corrected state x(10j|10j), exactly up to floating-point summation order
    (this UAV model's second output row cancels ~1e3-fold)."""
    m = seed_model("seed001_uav_lateral") if kind != "pf" else correlated_model()
    u, y, _ = simulate_model(m, 95, seed=9, u_std=0.5)
    est = build_estimator(kind, m, **({"particles": 200, "seed": 0} if kind == "pf" else {}))
    tr = run(est, u, y, correction_every=10)
    np.testing.assert_array_equal(tr.corrected, [k % 10 == 0 for k in range(95)])
    np.testing.assert_array_equal(tr.steps_ahead[11:21], [1, 2, 3, 4, 5, 6, 7, 8, 9, 10])
    assert np.isnan(tr.innovation[~tr.corrected]).all() and np.isnan(tr.nis[~tr.corrected]).all()
    if kind == "pf":   # its particles propagate with noise: checked below
        return
    for j in range(0, 90, 10):
        x = tr.x[j].copy()
        for i in range(1, 10):
            x = m.A @ x + m.B @ u[j + i - 1]
            np.testing.assert_allclose(tr.y_pred[j + i], m.C @ x + m.D @ u[j + i], rtol=1e-10,
                                       atol=1e-12 * np.abs(y).max())


def test_pf_between_corrections_is_the_noisy_propagation_of_its_particles() -> None:
    """PF, correction every 10: between corrections the weights do not change and the predicted output is
    the weighted mean of h over the propagated particles."""
    m = correlated_model()
    u, y, _ = simulate_model(m, 30, seed=9)
    pf = build_estimator("pf", m, particles=500, seed=0)
    for k in range(30):
        w_before = pf.weights.copy()
        r = pf.step(u[k], y[k] if is_correction_step(k, 10) else None)
        if not is_correction_step(k, 10):
            np.testing.assert_array_equal(pf.weights, w_before)
            assert not r.corrected
        X = pf.states
        np.testing.assert_allclose(pf.output(u[k])[0], pf.weights @ (X @ m.C.T + m.D @ u[k]), rtol=1e-12)


def test_innovations_model_ten_step_includes_the_noise_estimate() -> None:
    """linsys2 (correlated innovations noise): x(10j+1) = A x(10j|10j) + B u + K e(10j), then open loop."""
    m = seed_model("seed000_linsys2")
    u, y, _ = simulate_model(m, 60, seed=3, u_std=20.0)
    tr = run(build_estimator("kalman", m, use_model_gain=True), u, y, correction_every=10)
    for j in (0, 10, 20, 30, 40):
        e = y[j] - tr.y_pred[j]
        x = m.A @ tr.x[j] + m.B @ u[j] + m.K @ e
        for i in range(1, 10):
            np.testing.assert_allclose(tr.y_pred[j + i], m.C @ x, rtol=1e-12, atol=1e-12 * np.abs(y).max())
            x = m.A @ x + m.B @ u[j + i]


@pytest.mark.parametrize("kind", ["kalman", "ekf", "ukf"])
def test_forecast_horizon_equals_the_multirate_predictions(kind: str) -> None:
    """forecast (recorded inputs) made right after a corrected step = the predictions of the following
    uncorrected steps of the same run."""
    m = correlated_model()
    u, y, _ = simulate_model(m, 45, seed=6)
    tr = run(build_estimator(kind, m), u, y, correction_every=10, horizon=10, forecast_input="record")
    assert tr.forecast.shape == (45, 10, 2)
    for j in (0, 10, 20, 30):
        np.testing.assert_allclose(tr.forecast[j], tr.y_pred[j + 1:j + 11], rtol=1e-10, atol=1e-12)
    hold = run(build_estimator(kind, m), u, y, correction_every=10, horizon=3)
    # held input: the first row is the next step's output with the current input in its D u term
    expected = tr.y_pred[1:] - u[1:] @ m.D.T + u[:-1] @ m.D.T
    np.testing.assert_allclose(hold.forecast[:-1, 0], expected, rtol=1e-12, atol=1e-14)


def test_run_rejects_mismatched_records() -> None:
    m = correlated_model()
    est = build_estimator("kalman", m)
    with pytest.raises(ValueError, match=r"'y'.*\(T, 2\)"):
        run(est, np.zeros((5, 1)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="same number of steps"):
        run(est, np.zeros((5, 1)), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="horizon"):
        run(est, np.zeros((5, 1)), np.zeros((5, 2)), horizon=-1)


def test_smoke_fits_are_sensible() -> None:
    """Every estimator: 1-step fit > 10-step fit; the 1-step KF fit above 99% (measured 99.47% on
    2000 samples, seed 0; the model's own identification fit is 97.08% on real data)."""
    rows = smoke(steps=1500, seed=0)
    assert [r[0] for r in rows][:2] == ["KF (time-varying)", "KF (steady-state)"]
    for label, f1, f10, _ in rows:
        assert f1 > f10, label
        assert f10 > 90.0, label
    assert rows[0][1] > 99.0
    # all four estimator families agree at 1 step (same model, same data)
    f1 = np.array([r[1] for r in rows])
    assert np.ptp(f1) < 0.5


def test_smoke_console_entry_point_runs() -> None:
    repo = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-m", "kf_estimator.demo.smoke", "--steps", "400"], cwd=repo,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.splitlines()
    assert any(line.startswith("KF (time-varying)") for line in lines)
    assert any(line.startswith("PF (1000 particles)") for line in lines)
