"""Recursive ARMAX (RELS with forgetting) and the time-varying Kalman filter on its estimates.

Oracles: known-truth ARMAX simulations, the batch prediction-error ARMAX of
kf_estimator.identification.polynomial, the tf2ss-based realisation of
kf_estimator.identification.polyss, numpy's sample variance, and the exact innovations of
the true model.
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import lfilter

from kf_estimator.data.dataset import IOData
from kf_estimator.estimators.armax_rls import ArmaxConfigError, ArmaxOrders, RecursiveArmax, project_monic_stable
from kf_estimator.estimators.armax_tvkf import ArmaxTVKF, MovingVariance, ObserverCanonical
from kf_estimator.identification.metrics import fit_percent
from kf_estimator.identification.polyss import Polynomials, poly_to_ss

# A = 1 - 1.5 q^-1 + 0.7 q^-2, B = q^-1 (1 + 0.5 q^-1), C = 1 + 0.5 q^-1, orders [2 2 1 1]
TRUTH = np.array([-1.5, 0.7, 1.0, 0.5, 0.5])
# after the jump: A = 1 - 1.2 q^-1 + 0.5 q^-2, B = q^-1 (0.5 + q^-1), C = 1 - 0.3 q^-1
JUMPED = np.array([-1.2, 0.5, 0.5, 1.0, -0.3])
ORDERS = [2, 2, 1, 1]
SIGMA = 0.3


def simulate(u: np.ndarray, e: np.ndarray, theta: np.ndarray, theta2: np.ndarray | None = None,
             switch: int | None = None) -> np.ndarray:
    """y of the [2 2 1 1] ARMAX with parameters theta (theta2 from sample ``switch`` on), from rest."""
    y = np.zeros(len(u))
    for k in range(len(u)):
        a1, a2, b1, b2, c1 = theta if (switch is None or k < switch) else theta2
        y1, y2 = (y[k - 1] if k > 0 else 0.0), (y[k - 2] if k > 1 else 0.0)
        u1, u2 = (u[k - 1] if k > 0 else 0.0), (u[k - 2] if k > 1 else 0.0)
        e1 = e[k - 1] if k > 0 else 0.0
        y[k] = -a1 * y1 - a2 * y2 + b1 * u1 + b2 * u2 + e[k] + c1 * e1
    return y


def record(seed: int, N: int = 2000) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    u = rng.standard_normal(N)
    e = SIGMA * rng.standard_normal(N)
    return u, e, simulate(u, e, TRUTH)


def run(rls: RecursiveArmax, u: np.ndarray, y: np.ndarray) -> RecursiveArmax:
    for k in range(len(y)):
        rls.update(u[k], y[k])
    return rls


# -- conventions ------------------------------------------------------------------------------
def test_orders_names_and_polynomials_follow_matlab() -> None:
    rls = RecursiveArmax([2, 3, 1, 2], initial_parameters=[0.1, 0.2, 1.0, 2.0, 3.0, 0.4])
    assert rls.names == ["a1", "a2", "b1", "b2", "b3", "c1"]
    A, B, C = rls.polynomials()
    np.testing.assert_array_equal(A, [1.0, 0.1, 0.2])
    np.testing.assert_array_equal(B, [[0.0, 0.0, 1.0, 2.0, 3.0]])     # nk = 2 leading zeros
    np.testing.assert_array_equal(C, [1.0, 0.4])
    two = ArmaxOrders.parse([1, [2, 1], 1, [1, 0]])
    assert two.m == 2 and two.names == ["a1", "b1_1", "b1_2", "b2_1", "c1"]


@pytest.mark.parametrize("orders", [[2, 2, 1, 1], [2, 3, 2, 0], [1, 2, 3, 2], [0, 2, 0, 3], [3, 1, 1, 0], [1, 1, 0, 1]])
def test_observer_canonical_matches_tf2ss_realisation(orders: list[int]) -> None:
    o = ArmaxOrders.parse(orders)
    theta = 0.3 * np.random.default_rng(sum(orders)).standard_normal(o.d)
    oc = ObserverCanonical(o)
    oc.fill(theta)
    A = np.r_[1.0, theta[:o.na]]
    B = np.r_[np.zeros(o.nk[0]), theta[o.na:o.na + o.nb[0]]]
    C = np.r_[1.0, theta[o.na + o.nb[0]:]]
    ref = poly_to_ss(Polynomials(A=A, B=B, C=C, D=[1.0], F=[1.0], Ts=1.0, nk=o.nk[0]), 1.0)
    if ref.n == 0:
        pytest.skip("static model")
    for mine, theirs in ((oc.A, ref.A), (oc.B, ref.B), (oc.C, ref.C), (oc.D, ref.D), (oc.G, ref.K)):
        np.testing.assert_allclose(mine, theirs, atol=1e-12)


def test_observer_canonical_two_inputs_reproduces_both_transfer_functions() -> None:
    o = ArmaxOrders.parse([2, [2, 1], 1, [1, 0]])
    theta = np.array([-1.2, 0.5, 1.0, 0.4, 2.0, 0.3])
    oc = ObserverCanonical(o)
    oc.fill(theta)
    rng = np.random.default_rng(3)
    u = rng.standard_normal((300, 2))
    e = rng.standard_normal(300)
    A = [1.0, -1.2, 0.5]
    expected = lfilter([0.0, 1.0, 0.4], A, u[:, 0]) + lfilter([2.0], A, u[:, 1]) + lfilter([1.0, 0.3], A, e)
    x = np.zeros(oc.n)
    out = np.empty(300)
    for k in range(300):
        out[k] = (oc.C @ x + oc.D @ u[k])[0] + e[k]
        x = oc.A @ x + oc.B @ u[k] + oc.G[:, 0] * e[k]
    np.testing.assert_allclose(out, expected, atol=1e-10)


def test_projection_keeps_c_inside_the_unit_circle() -> None:
    # C = (1 - 2 q^-1)(1 - 0.5 q^-1): root 2 reflected to 0.5
    np.testing.assert_allclose(project_monic_stable(np.array([-2.5, 1.0])), [-1.0, 0.25], atol=1e-12)
    # a root on the circle is scaled to the radius
    np.testing.assert_allclose(project_monic_stable(np.array([1.0]), radius=0.99), [0.99], atol=1e-12)
    assert project_monic_stable(np.array([0.5, 0.06])) is None
    # C close to the circle: every intermediate estimate keeps |roots| <= radius
    rng = np.random.default_rng(5)
    u, e = rng.standard_normal(1500), SIGMA * rng.standard_normal(1500)
    truth = np.array([-1.5, 0.7, 1.0, 0.5, -0.97])
    y = simulate(u, e, truth)
    rls = RecursiveArmax(ORDERS, forgetting_factor=0.98)
    worst = 0.0
    for k in range(len(y)):
        rls.update(u[k], y[k])
        worst = max(worst, float(np.max(np.abs(np.roots(np.r_[1.0, rls.theta[4:]])))))
    assert worst <= rls.c_radius + 1e-9
    assert rls.projections > 0


# -- accuracy against the truth and against batch ARMAX ---------------------------------------
SEEDS = range(8)


@pytest.fixture(scope="module")
def converged() -> list[tuple[np.ndarray, np.ndarray, RecursiveArmax]]:
    out = []
    for seed in SEEDS:
        u, _, y = record(seed)
        out.append((u, y, run(RecursiveArmax(ORDERS, forgetting_factor=1.0), u, y)))
    return out


def test_estimates_within_three_reported_std_of_truth(converged) -> None:
    """lambda = 1 (no forgetting, so the whole record counts). The reported std is the RELS sandwich
    sigma^2 H^-1 M H^-T; its calibration measured on 60 seeds x 5 parameters: std of the z-scores
    0.91..1.18, 0.3 % beyond 3 (2000 samples). Here 8 seeds, all within 3."""
    for _, _, rls in converged:
        std = rls.parameter_std()
        z = (rls.theta - TRUTH) / std
        assert np.all(np.abs(z) < 3.0), (rls.theta, std, z)
        assert np.all(std < 0.05)                   # and the std is informative, not huge
        assert rls.noise_variance() == pytest.approx(SIGMA ** 2, rel=0.1)


def test_agrees_with_batch_prediction_error_armax(converged) -> None:
    """RELS and the batch prediction-error estimate are different consistent estimators of the same
    theta from the same data: their difference shrinks like their std (N^-1/2) and, being strongly
    correlated, stays a fraction of it. Measured on 30 seeds: median of the largest |difference|
    over the 5 parameters 0.74 batch std, maximum 1.86. Test: every parameter within 2 batch std on
    every seed and the median of the per-seed maxima below 1."""
    from kf_estimator.identification.polynomial import estimate

    worst = []
    for u, y, rls in converged:
        batch = estimate(IOData(u=u[:, None], y=y[:, None], Ts=1.0), "armax", ORDERS)
        assert batch.theta_names == rls.names
        d = np.abs(rls.theta - batch.theta) / batch.std
        assert np.all(d < 2.0), d
        worst.append(d.max())
    assert np.median(worst) < 1.0


def test_reestimates_a_jump_with_forgetting_and_not_without() -> None:
    """Jump of every parameter at sample 1000 of 2000. Re-converged = from then on every parameter stays
    within 5 of its own reported std of the new truth. lambda = 0.98 (memory 50 samples): measured
    24..74 samples on 20 seeds; required <= 200. lambda = 1 never gets there: measured >= 19 std
    away on every sample after 1200, on 20 seeds; required > 10."""
    rng = np.random.default_rng(11)
    u, e = rng.standard_normal(2000), SIGMA * rng.standard_normal(2000)
    y = simulate(u, e, TRUTH, JUMPED, switch=1000)
    z = {}
    for lam in (0.98, 1.0):
        rls = RecursiveArmax(ORDERS, forgetting_factor=lam)
        zs = np.full(2000, np.inf)
        for k in range(2000):
            rls.update(u[k], y[k])
            if k >= 10:     # (the std is 0 until the regressor is non-zero)
                zs[k] = np.max(np.abs(rls.theta - (TRUTH if k < 1000 else JUMPED)) / rls.parameter_std())
        z[lam] = zs
    outside = np.nonzero(z[0.98][1000:] > 5.0)[0]
    reconverged_after = int(outside[-1]) + 1 if outside.size else 0
    assert reconverged_after <= 200, reconverged_after
    assert z[0.98][600:1000].max() < 5.0                  # and it was converged before the jump
    assert np.all(z[1.0][1200:] > 10.0)


# -- bad input -------------------------------------------------------------------------------
@pytest.mark.parametrize("orders, key", [
    ([0, 0, 0, 0], "na + nb + nc"), ([-1, 2, 1, 1], "orders.na"), ([2, -1, 1, 1], "orders.nb"),
    ([2, 2, -1, 1], "orders.nc"), ([2, 2, 1, -1], "orders.nk"), ([2, 2, 1], "[na, nb, nc, nk]"),
    ([2.5, 2, 1, 1], "orders.na"), ([1, [1, 2], 1, [1]], "nb and nk"),
])
def test_bad_orders_are_named_errors(orders, key) -> None:
    with pytest.raises(ArmaxConfigError, match=key.replace("[", r"\[").replace("+", r"\+")):
        RecursiveArmax(orders)


@pytest.mark.parametrize("lam", [0.0, -0.5, 1.01, float("nan"), True])
def test_forgetting_factor_outside_unit_interval_is_refused(lam) -> None:
    with pytest.raises(ArmaxConfigError, match="forgetting_factor"):
        RecursiveArmax(ORDERS, forgetting_factor=lam)


def test_bad_initial_values_are_named_errors() -> None:
    with pytest.raises(ArmaxConfigError, match="initial_parameters"):
        RecursiveArmax(ORDERS, initial_parameters=[0.0, 0.0, 1.0])
    with pytest.raises(ArmaxConfigError, match="initial_parameters"):
        RecursiveArmax(ORDERS, initial_parameters=[0.0, 0.0, 1.0, 0.0, 1.5])   # unstable C
    with pytest.raises(ArmaxConfigError, match="initial_covariance"):
        RecursiveArmax(ORDERS, initial_covariance=-1.0)
    with pytest.raises(ArmaxConfigError, match="variance_window"):
        ArmaxTVKF(ORDERS, Ts=0.01, variance_window=1)
    with pytest.raises(ArmaxConfigError, match="prediction_period"):
        ArmaxTVKF(ORDERS, Ts=0.0)


def test_nan_samples_are_skipped_and_counted() -> None:
    u, _, y = record(2)
    y = y.copy()
    u = u.copy()
    y[[100, 500, 501, 1500]] = np.nan
    u[[700]] = np.nan
    rls = RecursiveArmax(ORDERS, forgetting_factor=1.0)
    errors = [rls.update(u[k], y[k])[1] for k in range(len(y))]
    # memory = max(na, nc, nk + nb - 1) = 2: the 2 samples after each gap are held (imputed regressor)
    assert rls.skipped == 5 and rls.held == 8 and rls.n_updates == len(y) - 13
    assert np.isnan(errors[100]) and np.isnan(errors[700])
    assert np.all(np.isfinite(rls.theta))
    assert np.all(np.abs(rls.theta - TRUTH) < 3.0 * rls.parameter_std() + 0.01)

    f = ArmaxTVKF(ORDERS, Ts=0.01, forgetting_factor=1.0)
    results = [f.step(u[k], [y[k]]) for k in range(len(y))]
    assert f.health.nonfinite_measurements == 4 and f.health.nonfinite_inputs == 1
    assert not results[100].corrected and np.isnan(results[100].innovation[0])
    assert all(np.isfinite(r.y_pred[0]) for r in results)


# -- the time-varying Kalman filter ----------------------------------------------------------
def test_tvkf_on_the_true_model_reproduces_the_true_innovations() -> None:
    """With theta(0) = truth, a negligible P(0) (parameters frozen) and the exact prior x(0) = 0,
    P(0) = 0, the Kalman filter on the observer canonical form is the exact innovations predictor:
    its innovations are the simulated e (both start from rest)."""
    u, e, y = record(4, N=500)
    f = ArmaxTVKF(ORDERS, Ts=0.01, forgetting_factor=1.0, initial_parameters=TRUTH,
                  initial_covariance=1e-14, P0=np.zeros((2, 2)), initial_noise_variance=SIGMA ** 2)
    innov = np.array([f.step(u[k], [y[k]]).innovation[0] for k in range(len(y))])
    np.testing.assert_allclose(innov, e, atol=1e-6)
    np.testing.assert_allclose(f.parameters, TRUTH, atol=1e-6)


def test_tvkf_converges_to_the_optimal_predictor_and_reports_moving_variance() -> None:
    u, e, y = record(6, N=3000)
    f = ArmaxTVKF(ORDERS, Ts=0.01, forgetting_factor=1.0, variance_window=200)
    results = [f.step(u[k], [y[k]]) for k in range(len(y))]
    innov = np.array([r.innovation[0] for r in results])
    # after convergence the innovations are the true e up to the parameter error
    assert np.var(innov[1500:]) == pytest.approx(SIGMA ** 2, rel=0.1)
    assert np.sqrt(np.mean((innov[1500:] - e[1500:]) ** 2)) < 0.2 * SIGMA
    assert f.output_error_variance == pytest.approx(np.var(innov[-200:], ddof=1), rel=1e-9)
    assert f.noise_variance == pytest.approx(SIGMA ** 2, rel=0.1)
    assert f.parameter_names == ["a1", "a2", "b1", "b2", "c1"]
    assert np.all(f.parameter_variances() > 0)
    # forecast does not change the filter and its first row is the next 1-step prediction
    x_before = f.x.copy()
    fc = f.forecast(u[-1], 5)
    assert fc.shape == (5, 1)
    np.testing.assert_array_equal(f.x, x_before)
    np.testing.assert_allclose(fc[0], f.output(u[-1])[0])


def test_moving_variance_matches_numpy() -> None:
    x = np.random.default_rng(0).standard_normal(1000) * 3.0 + 5.0
    mv = MovingVariance(37)
    for i, v in enumerate(x):
        got = mv.push(v)
        if i >= 1:
            assert got == pytest.approx(np.var(x[max(0, i - 36):i + 1], ddof=1), rel=1e-9)
    assert np.isnan(MovingVariance(5).value)


def test_robot_arm_validation_one_step_fit() -> None:
    """The TVKF's 1-step prediction on the robot-arm demo validation experiment (seed 000's
    validation profile, simulated by kf_estimator.demo.robot_arm_sim), started from theta = 0.
    Measured: [2 2 1 1], lambda = 1: fit 97.2 %; lambda = 0.995: 96.3 % (the RLS's own a-priori
    prediction reaches 98.8 %: the observer-canonical state is not re-expressed when theta moves)."""
    from kf_estimator.demo.robot_arm_sim import simulate_validation

    data = simulate_validation().data
    fits = {}
    for lam in (1.0, 0.995):
        f = ArmaxTVKF(ORDERS, Ts=data.Ts, forgetting_factor=lam)
        y_pred = np.array([f.step(data.u[k], data.y[k]).y_pred[0] for k in range(data.N)])
        fits[lam] = float(fit_percent(data.y, y_pred)[0])
    assert fits[1.0] > 95.0, fits
    assert fits[0.995] > 93.0, fits


def test_update_allocates_only_small_temporaries() -> None:
    """No per-step growth and only small temporaries (measured with tracemalloc over 2000 updates of a
    d = 20 model: growth 280 B, peak 8.1 kB above the baseline, i.e. a few d x d / d arrays)."""
    import tracemalloc

    u, _, y = record(0, 2500)
    rls = RecursiveArmax([8, 8, 4, 1], forgetting_factor=0.99)
    for k in range(500):
        rls.update(u[k], y[k])
    tracemalloc.start()
    try:
        base, _ = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        for k in range(500, 2500):
            rls.update(u[k], y[k])
        now, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert now - base < 4096
    assert peak - base < 16 * 20 * 20 * 8


def test_no_covariance_windup_without_excitation() -> None:
    """lambda = 0.9 on 8000 samples of zero data: unguarded, P would grow like 0.9^-8000 (overflow).
    With the guard P stays bounded and the estimator recovers when excitation returns."""
    u, _, y = record(1, 1000)
    rls = RecursiveArmax(ORDERS, forgetting_factor=0.9)
    run(rls, u[:500], y[:500])
    for _ in range(8000):
        rls.update(0.0, 0.0)
    assert np.all(np.isfinite(rls.P)) and np.trace(rls.P) <= np.trace(rls._P0) / 0.9 * (1 + 1e-9)
    assert np.all(np.isfinite(rls.theta)) and np.all(np.isfinite(rls.parameter_std()))
    run(rls, u[500:], y[500:])         # (the record continues: its state is the system's)
    assert np.all(np.abs(rls.theta - TRUTH) < 5.0 * rls.parameter_std()), (rls.theta, rls.parameter_std())


def test_two_input_model_converges_to_truth() -> None:
    """MISO regressor: A = 1 - 0.8 q^-1, B1 = q^-1 (1 + 0.5 q^-1), B2 = 2 (nk = 0), C = 1 + 0.4 q^-1."""
    rng = np.random.default_rng(8)
    u = rng.standard_normal((2000, 2))
    e = SIGMA * rng.standard_normal(2000)
    A = [1.0, -0.8]
    y = lfilter([0.0, 1.0, 0.5], A, u[:, 0]) + lfilter([2.0], A, u[:, 1]) + lfilter([1.0, 0.4], A, e)
    truth = np.array([-0.8, 1.0, 0.5, 2.0, 0.4])
    rls = RecursiveArmax([1, [2, 1], 1, [1, 0]], forgetting_factor=1.0)
    for k in range(2000):
        rls.update(u[k], y[k])
    assert rls.names == ["a1", "b1_1", "b1_2", "b2_1", "c1"]
    assert np.all(np.abs(rls.theta - truth) < 3.0 * rls.parameter_std()), (rls.theta, rls.parameter_std())


def test_multirate_keeps_parameters_instead_of_fitting_imputed_regressors() -> None:
    """Correction every 10 samples: every regressor holds predicted outputs, so theta stays at theta(0)
    (here the truth) and the published N-step predictions stay finite and informative."""
    from kf_estimator.estimators.multirate import run as run_multirate

    u, _, y = record(9, 1000)
    f = ArmaxTVKF(ORDERS, Ts=0.01, forgetting_factor=0.98, initial_parameters=TRUTH, initial_noise_variance=SIGMA ** 2)
    trace = run_multirate(f, u[:, None], y[:, None], correction_every=10)
    np.testing.assert_array_equal(f.parameters, TRUTH)
    assert f.rls.skipped == 900 and f.rls.held == 99
    assert np.all(np.isfinite(trace.y_pred)) and fit_percent(y, trace.y_pred[:, 0])[0] > 50.0
