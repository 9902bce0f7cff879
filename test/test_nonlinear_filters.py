"""EKF and UKF: equal to the KF on linear-Gaussian models; consistent on a nonlinear known truth."""
from __future__ import annotations

import numpy as np
import pytest
from estimator_cases import correlated_model, seed_model, simulate_model

from kf_estimator.estimators import ExtendedKalmanFilter, KalmanFilter, UnscentedKalmanFilter, run
from kf_estimator.estimators.ekf import numerical_jacobian
from kf_estimator.estimators.ukf import robust_sqrt, sigma_points, sigma_weights
from kf_estimator.model.statespace import StateSpaceModel


def cases() -> list:
    """(name, model, options, input std): uncorrelated 2-output, correlated, innovations form."""
    uav = seed_model("seed001_uav_lateral")
    return [
        pytest.param("uav", uav, {"P0": uav.Q + 1e-6 * np.eye(4)}, 0.5, id="uav"),
        pytest.param("correlated", correlated_model(), {}, 1.0, id="correlated"),
        pytest.param("linsys2", seed_model("seed000_linsys2"), {"P0": 1e-4 * np.eye(7)}, 20.0, id="linsys2"),
    ]


def _record(model: StateSpaceModel, T: int, seed: int, std: float, holes: bool) -> tuple[np.ndarray, np.ndarray]:
    u, y, _ = simulate_model(model, T, seed=seed, u_std=std)
    if holes:   # NaN entries: partial and skipped corrections
        y = y.copy()
        y[7::13, 0] = np.nan
        y[11::29, :] = np.nan
    return u, y


def _close(a: np.ndarray, b: np.ndarray, rel: float) -> None:
    np.testing.assert_allclose(a, b, rtol=0, atol=rel * max(np.abs(b).max(), 1e-300))


@pytest.mark.parametrize("name,model,options,std", cases())
def test_ekf_equals_kf_on_linear_models(name: str, model: StateSpaceModel, options: dict, std: float) -> None:
    u, y = _record(model, 500, 11, std, holes=True)
    kf = run(KalmanFilter(model, freeze_tol=0.0, **options), u, y, correction_every=1)
    ekf_est = ExtendedKalmanFilter(model, **options)
    ekf = run(ekf_est, u, y)
    for key in ("x", "y_pred", "y_corr", "P_diag", "S", "nis"):
        _close(getattr(ekf, key)[np.isfinite(getattr(kf, key))], getattr(kf, key)[np.isfinite(getattr(kf, key))], 1e-12)
    np.testing.assert_array_equal(ekf.corrected, kf.corrected)
    assert ekf_est.health.nonfinite_measurements == int(np.isnan(y).sum())


@pytest.mark.parametrize("name,model,options,std", cases())
def test_ekf_fused_steps_equal_correct_then_predict(name: str, model: StateSpaceModel, options: dict,
                                                   std: float) -> None:
    """The EKF's fused full-measurement steps (default linear model: JosephStep; user functions with
    their exact Jacobians: JosephCovariance) give the numbers of separate correct() + predict() calls,
    N != 0 included, to the problem's rounding sensitivity: ~1e-15 relative on linsys2 and the
    correlated model, ~4e-10 on the ill-conditioned UAV model, where both are that far from a
    long-double recursion."""
    u, y = _record(model, 400, 12, std, holes=False)
    s = ExtendedKalmanFilter(model, **options).system

    def user() -> ExtendedKalmanFilter:
        return ExtendedKalmanFilter(model, f=lambda x, u: s.A @ x + s.B @ u, h=lambda x, u: s.C @ x + s.D @ u,
                                    F_jacobian=lambda x, u: s.A, H_jacobian=lambda x, u: s.C, **options)

    linear, general, split = ExtendedKalmanFilter(model, **options), user(), user()
    assert linear._joseph is not None and general._joseph is None
    rel = 2e-9 if name == "uav" else 1e-12
    keys = ("x", "y_pred", "y_corr", "S", "innovation", "nis", "P")
    got: dict = {(i, key): [] for i in range(3) for key in keys + ("x+", "P+")}
    for k in range(len(u)):
        ref = split.correct(y[k], u[k])
        split.predict(u[k])
        for i, (est, r) in enumerate(((linear, linear.step(u[k], y[k])), (general, general.step(u[k], y[k])),
                                      (split, ref))):
            for key in keys:
                got[i, key].append(np.copy(getattr(r, key)))
            got[i, "x+"].append(est.x.copy())
            got[i, "P+"].append(est.P.copy())
            if i < 2:
                np.testing.assert_array_equal(r.P, r.P.T)
                np.testing.assert_array_equal(est.P, est.P.T)
    for key in keys + ("x+", "P+"):
        for i in range(2):
            _close(np.array(got[i, key]), np.array(got[2, key]), rel)


@pytest.mark.parametrize("name,model,options,std", cases())
def test_ukf_equals_kf_on_linear_models(name: str, model: StateSpaceModel, options: dict, std: float) -> None:
    """Including the correlated-noise (augmented sigma point) path and the singular covariance of the
    innovations model (P -> 0, Cholesky fails, pivoted Cholesky square root)."""
    u, y = _record(model, 500, 12, std, holes=True)
    kf = run(KalmanFilter(model, freeze_tol=0.0, **options), u, y)
    ukf = run(UnscentedKalmanFilter(model, **options), u, y)
    for key in ("x", "y_pred", "y_corr", "P_diag", "S"):
        _close(getattr(ukf, key), getattr(kf, key), 1e-9)
    ok = np.isfinite(kf.nis)
    np.testing.assert_allclose(ukf.nis[ok], kf.nis[ok], rtol=1e-6, atol=1e-9)


def test_ukf_with_matlab_alpha_is_still_exact_on_a_linear_model_but_less_accurate() -> None:
    """alpha = 1e-3 (MATLAB's default) is exact in theory; rounding costs digits (why alpha = 1 is our default)."""
    m = correlated_model()
    u, y = _record(m, 200, 13, 1.0, holes=False)
    kf = run(KalmanFilter(m, freeze_tol=0.0), u, y)
    ukf = run(UnscentedKalmanFilter(m, alpha=1e-3), u, y)
    _close(ukf.x, kf.x, 1e-5)
    W = sigma_weights(7, 1e-3, 2.0, 0.0)[0]
    assert W[0] < -1e5      # the huge negative centre weight


def test_numerical_jacobians_of_user_functions() -> None:
    """User f/h without Jacobians: central differences; on linear functions the EKF is still the KF."""
    m = correlated_model()
    A, B, C, D = m.A, m.B, m.C, m.D
    J = numerical_jacobian(lambda x, u: A @ x + B @ u, np.array([1.0, -2.0, 3.0]), np.zeros(1), 3)
    np.testing.assert_allclose(J, A, atol=1e-9)
    u, y = _record(m, 300, 14, 1.0, holes=False)
    kf = run(KalmanFilter(m, freeze_tol=0.0), u, y)
    ekf = run(ExtendedKalmanFilter(m, f=lambda x, u: A @ x + B @ u, h=lambda x, u: C @ x + D @ u), u, y)
    _close(ekf.x, kf.x, 1e-7)


def pendulum_model(Ts: float = 0.05) -> StateSpaceModel:
    """Noise description and sizes of the nonlinear pendulum below (its linear part is unused)."""
    return StateSpaceModel(A=np.eye(2), B=np.zeros((2, 1)), C=np.zeros((1, 2)), D=np.zeros((1, 1)), Ts=Ts,
                           Q=np.diag([1e-5, 4e-4]), R=np.array([[0.01]]), x0=np.array([0.8, 0.0]),
                           P0=np.diag([0.05, 0.05]), name="pendulum")


def pendulum(Ts: float = 0.05):
    def f(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.array([x[0] + Ts * x[1], x[1] - Ts * (9.81 * np.sin(x[0]) + 0.3 * x[1]) + Ts * u[0]])

    def h(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.array([np.sin(x[0])])

    return f, h


@pytest.mark.parametrize("kind", ["ekf", "ukf"])
def test_nonlinear_pendulum_known_truth(kind: str) -> None:
    """Known-truth nonlinear simulation: the filter's error is small against the measurement noise and
    its NIS is consistent (mean within the chi-square 99% band for p = 1)."""
    model = pendulum_model()
    f, h = pendulum()
    rng = np.random.default_rng(21)
    T = 600
    x = np.array([1.0, 0.0])
    X, Y = np.empty((T, 2)), np.empty((T, 1))
    u = 0.5 * np.sin(np.arange(T) * 0.05)[:, None]
    for k in range(T):
        X[k] = x
        Y[k] = h(x, u[k]) + 0.1 * rng.standard_normal(1)
        x = f(x, u[k]) + rng.standard_normal(2) * np.sqrt([1e-5, 4e-4])
    est = ExtendedKalmanFilter(model, f=f, h=h) if kind == "ekf" else UnscentedKalmanFilter(model, f=f, h=h)
    tr = run(est, u, Y)
    err = tr.x[100:, 0] - X[100:, 0]
    assert np.sqrt(np.mean(err ** 2)) < 0.05            # angle error well below the 0.1 sensor noise
    mean_nis = float(np.mean(tr.nis[100:]))
    band = 2.58 * np.sqrt(2.0 / (T - 100))             # 99% band of the mean of chi2(1) / 1
    assert abs(mean_nis - 1.0) < band, mean_nis
    # x in the 3-sigma band most of the time
    inside = np.abs(tr.x[100:] - X[100:]) < 3 * np.sqrt(tr.P_diag[100:])
    assert inside.mean() > 0.97


def test_robust_sqrt_on_singular_and_zero_covariances() -> None:
    v = np.array([1.0, -2.0, 0.5])
    for P in (np.outer(v, v), np.zeros((3, 3)), np.diag([1.0, 0.0, 2.0])):
        L = robust_sqrt(P)
        np.testing.assert_allclose(L @ L.T, P, atol=1e-12)
    rng = np.random.default_rng(3)
    for k in (1, 2, 5, 10):
        for r in range(k + 1):
            V = rng.standard_normal((k, r)) * 10.0 ** rng.uniform(-2, 2, r)   # rank r, spread scales
            P = V @ V.T
            L = robust_sqrt(P)
            np.testing.assert_allclose(L @ L.T, P, rtol=0, atol=1e-13 * max(np.abs(P).max(), 1e-300))
            if r == k:      # positive definite: the Cholesky factor itself
                np.testing.assert_allclose(L, np.linalg.cholesky(P), rtol=0, atol=1e-13 * np.abs(L).max())
            else:           # singular: r columns above rounding size (Cholesky may succeed on rounding)
                col = np.linalg.norm(L, axis=0)
                assert int(np.count_nonzero(col > 1e-6 * col.max(initial=1e-300))) == r
    # indefinite by rounding (the innovations model's P(k|k-1) ~ 0): no exception, rounding-size error
    P = 1e-16 * np.outer(rng.standard_normal(9), rng.standard_normal(9))
    P = P + P.T
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.cholesky(P)
    L = robust_sqrt(P)
    lam = np.linalg.eigvalsh(P)
    assert np.abs(L @ L.T - P).max() <= 1.0001 * np.abs(lam).max()
    for bad in (np.array([[1.0, np.nan], [np.nan, 1.0]]), np.diag([1.0, np.inf]), np.diag([1.0, -np.inf]),
                np.array([[0.0, np.nan], [np.nan, 0.0]])):
        assert not np.isfinite(robust_sqrt(bad)).all()     # for the caller's non-finite guard
    Wm, Wc, c = sigma_weights(3, 1.0, 2.0, 0.0)
    X = sigma_points(np.ones(3), np.outer(v, v), c)
    np.testing.assert_allclose(Wm @ X, np.ones(3), atol=1e-12)
    d = X - 1.0
    np.testing.assert_allclose((d.T * Wc) @ d, np.outer(v, v), atol=1e-12)


@pytest.mark.parametrize("rank", [None, 3], ids=["dare_prior", "rank3_prior"])
def test_ukf_on_the_innovations_model_with_singular_covariances(rank: int | None) -> None:
    """The shipped robot-arm model (innovations form, process noise K R K' of rank 1) from the default
    P0 (the DARE prior, ~ 0) or a rank-3 P0: P(k|k-1) is singular or indefinite by rounding, Cholesky
    fails on many steps and the pivoted factor is used; the UKF still equals the KF, partial and
    skipped corrections included."""
    from scipy.linalg import lapack

    model = seed_model("robot_arm_demo")
    V = np.random.default_rng(17).standard_normal((model.n, rank or 1))
    options = {} if rank is None else {"P0": 0.01 * V @ V.T}
    u, y = _record(model, 600, 15, 1.0, holes=True)
    kf = run(KalmanFilter(model, freeze_tol=0.0, **options), u, y)
    est = UnscentedKalmanFilter(model, **options)
    failed = 0
    for k in range(200):
        failed += lapack.dpotrf(est.P, lower=1)[1] != 0
        est.step(u[k], y[k])
    assert failed > 20
    ukf = run(UnscentedKalmanFilter(model, **options), u, y)
    for key in ("x", "y_pred", "y_corr", "S"):
        _close(getattr(ukf, key), getattr(kf, key), 1e-9)
    np.testing.assert_allclose(ukf.P_diag, kf.P_diag, rtol=0, atol=1e-12 * np.abs(kf.S).max())
    ok = np.isfinite(kf.nis)
    np.testing.assert_allclose(ukf.nis[ok], kf.nis[ok], rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("name,model,options,std", cases())
def test_ukf_results_are_not_overwritten_by_later_steps(name: str, model: StateSpaceModel, options: dict,
                                                        std: float) -> None:
    """The UKF reuses its sigma-point buffers: what a step returned (and x, P read between steps) must
    stay as it was after the following steps; forecast() between correct() and predict() equals the
    forecast after predict() (linear model: the propagated mean)."""
    u, y = _record(model, 60, 16, std, holes=True)
    est = UnscentedKalmanFilter(model, **options)
    kept, copies = [], []
    for k in range(len(u)):
        r = est.step(u[k], y[k])
        x, P = est.x, est.P
        kept.append((r, x, P))
        copies.append(({key: np.copy(getattr(r, key)) for key in ("y_pred", "innovation", "S", "y_corr", "x", "P")},
                       x.copy(), P.copy()))
    for (r, x, P), (c, xc, Pc) in zip(kept, copies):
        for key, value in c.items():
            np.testing.assert_array_equal(getattr(r, key), value)
        np.testing.assert_array_equal(x, xc)
        np.testing.assert_array_equal(P, Pc)
    k = len(u) - 1
    est.correct(np.nan_to_num(y[k]), u[k])
    before = est.forecast(u[k], 4)
    est.predict(u[k])
    after = est.forecast(u[k], 4)
    _close(before, after, 1e-12)


@pytest.mark.parametrize("vectorized", [False, True], ids=["per_point", "vectorized"])
def test_ukf_user_functions_equal_the_default_linear_ones(vectorized: bool) -> None:
    """The model's own f, h given as user functions (one point, or all points at once) on the
    correlated model (augmented [x; w] propagation through the user f): the default UKF's numbers."""
    m = correlated_model()
    s = UnscentedKalmanFilter(m).system
    if vectorized:
        f, h = (lambda X, u: X @ s.A.T + s.B @ u), (lambda X, u: X @ s.C.T + s.D @ u)
    else:
        f, h = (lambda x, u: s.A @ x + s.B @ u), (lambda x, u: s.C @ x + s.D @ u)
    u, y = _record(m, 300, 18, 1.0, holes=True)
    ref = run(UnscentedKalmanFilter(m), u, y)
    got = run(UnscentedKalmanFilter(m, f=f, h=h, vectorized=vectorized), u, y)
    for key in ("x", "y_pred", "y_corr", "P_diag", "S"):
        _close(getattr(got, key), getattr(ref, key), 1e-12)
